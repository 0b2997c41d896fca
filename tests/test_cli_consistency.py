"""Every subcommand speaks the same dialect: help for every option, ``--quiet`` for a progress bar,
``--out`` where it writes, and a mistyped flag answered with that subcommand's usage."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import pytest

from xvo.cli import build_parser, main

# Commands that draw a progress bar.
PROGRESS = ["train", "run", "label", "synth", "ingest", "pretrain-encoder", "convert nuscenes", "convert argoverse2", "demo",
            "experiment recipe"]
# Commands that write files, all into --out. (xvo label writes DATA/pseudo/, where training reads it.)
WRITES = ["train", "run", "synth", "ingest", "pretrain-encoder", "evaluate", "export", "import", "demo",
          "convert kitti", "convert nuscenes", "convert argoverse2", "experiment recipe"]


def _commands(parser: argparse.ArgumentParser, prefix: str = "") -> dict[str, argparse.ArgumentParser]:
    """Every leaf (sub)command, by its name without ``xvo``: ``run``, ``convert kitti``, ..."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {prefix: parser}
    out = {}
    for name, sub in subs[0].choices.items():
        out.update(_commands(sub, f"{prefix} {name}".strip()))
    return out


COMMANDS = _commands(build_parser())


def _options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]


def test_the_walk_finds_every_command():
    assert {"train", "run", "convert kitti", "model summary"} <= set(COMMANDS)
    assert set(PROGRESS) | set(WRITES) <= set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_has_help(name):
    missing = [a.option_strings or [a.dest] for a in _options(COMMANDS[name]) if not a.help]
    assert not missing, f"xvo {name}: options without help text: {missing}"


def test_every_command_has_a_one_line_help():
    def walk(parser):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for choice in action._choices_actions:
                    assert choice.help, f"{parser.prog} {choice.dest}: no help line"
                for sub in action.choices.values():
                    walk(sub)

    walk(build_parser())


@pytest.mark.parametrize("name", PROGRESS)
def test_a_progress_bar_is_turned_off_with_quiet(name):
    flags = {s: a.dest for a in _options(COMMANDS[name]) for s in a.option_strings}
    assert flags.get("--quiet") == "quiet", f"xvo {name} has no --quiet"


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_there_is_one_progress_switch(name):
    # another spelling may remain only as an alias of --quiet (train's --no-progress)
    for a in _options(COMMANDS[name]):
        if any("progress" in s or "quiet" in s or "silent" in s for s in a.option_strings):
            assert "--quiet" in a.option_strings, f"xvo {name}: {a.option_strings} is not --quiet"


@pytest.mark.parametrize("name", WRITES)
def test_a_command_that_writes_takes_out(name):
    assert any("--out" in a.option_strings for a in _options(COMMANDS[name])), f"xvo {name} has no --out"


@pytest.mark.parametrize("argv, usage", [
    (["run", "video.mp4", "--model", "m.safetensors", "--out", "o", "--bogus"], "usage: xvo run "),
    (["run", "--bogus"], "usage: xvo run "),
    (["convert", "kitti", "--dataroot", "d", "--bogus"], "usage: xvo convert kitti "),
    (["model", "summary", "m.safetensors", "--bogus"], "usage: xvo model summary "),
    (["train", "--bogus"], "usage: xvo train "),
    (["--bogus"], "usage: xvo ["),
])
def test_a_mistyped_flag_prints_the_subcommands_usage(argv, usage, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage), err
    assert "--bogus" in err or "required" in err


def test_train_out_and_quiet_reach_the_trainer(monkeypatch, tmp_path, capsys):
    import xvo.train.trainer as trainer

    seen = {}

    def fake_train(cfg, progress=True):
        seen.update(out=cfg.out, run_dir=cfg.run_dir, progress=progress)
        return SimpleNamespace(trained_steps=0, steps=0, epochs=0, epoch_steps=0, model_path=tmp_path / "m")

    monkeypatch.setattr(trainer, "train", fake_train)
    assert main(["train", "name=t", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert seen == {"out": str(tmp_path / "r"), "run_dir": str(tmp_path / "r"), "progress": False}
    assert main(["train", f"out={tmp_path / 'o'}", "--no-progress"]) == 0  # the older spelling still works
    assert seen["out"] == str(tmp_path / "o") and seen["progress"] is False
    assert main(["train", f"out={tmp_path / 'o'}"]) == 0
    assert seen["progress"] is True
