"""Training resumes safely: the resume point is atomic as a whole, a changed resume is refused before
anything of the run is rewritten, log.jsonl survives a kill, a finished run says so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from xvo.errors import InputError
from xvo.model import load_model
from xvo.train import resume, setup
from xvo.train.config import OptimConfig, SplitConfig, TrainConfig
from xvo.train.trainer import train

from .conftest import TINY_MODEL

STEPS = 6  # 7 pairs, batch 2: 3 steps an epoch; checkpoints at steps 2, 3 (epoch end), 4 and 6


class Killed(BaseException):
    """What a kill looks like to the code after it: nothing more runs (not caught as an Exception)."""


def _cfg(root, out, **kw) -> TrainConfig:
    base = dict(name="t", out=str(out), model="small", model_overrides=TINY_MODEL,
                data=[SplitConfig(root=str(root), seqs=["00"])], optim=OptimConfig(name="adamw", lr=3e-4),
                epochs=50, batch_size=2, workers=0, log_every=1, ckpt_every=2, device="cpu", max_steps=STEPS)
    base.update(kw)
    return TrainConfig(**base)


def _steps(out: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()
            if "loss/total" in json.loads(line)]


def _assert_same_model(a: Path, b: Path) -> None:
    sa, sb = load_model(a).state_dict(), load_model(b).state_dict()
    assert sa.keys() == sb.keys()
    differ = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not differ, f"tensors differ from the uninterrupted run's: {differ[:5]}"


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


@pytest.fixture(scope="module")
def uninterrupted(tiny_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    res = train(_cfg(tiny_dataset, out), progress=False)
    assert res.steps == STEPS
    return res.model_path


def test_kill_between_checkpoint_halves_resumes_cleanly(tiny_dataset, tmp_path, monkeypatch, uninterrupted):
    """Killed after the weights of step 4 were written but before its optimiser state: the
    previous complete checkpoint (step 3) stays the resume point, and the resumed run ends with
    the very model of an uninterrupted run."""
    out = tmp_path / "run"
    real = resume.write_state

    def kill_at_step_4(state, path):
        if state["global_step"] == 4:
            raise Killed
        real(state, path)

    monkeypatch.setattr(resume, "write_state", kill_at_step_4)
    with pytest.raises(Killed):
        train(_cfg(tiny_dataset, out), progress=False)
    monkeypatch.undo()
    assert _manifest(out / "last")["global_step"] == 3
    halves = list(out.glob(".last.*.part"))
    assert len(halves) == 1 and (halves[0] / "model.safetensors").is_file() and not (halves[0] / "state.pt").exists()

    res = train(_cfg(tiny_dataset, out), progress=False)
    assert res.steps == STEPS and res.trained_steps == STEPS - 3
    _assert_same_model(res.model_path, uninterrupted)
    assert not list(out.glob(".last.*"))  # the torn half is cleared by the next save
    assert _steps(out) == list(range(1, STEPS + 1))  # steps 4 (logged before the kill) not repeated


def test_kill_between_the_two_renames_resumes_from_the_newer_complete_folder(
        tiny_dataset, tmp_path, monkeypatch, uninterrupted):
    """Killed after last/ was moved aside and before the new folder took its place: no last/,
    two complete folders; the newer (step 4) is taken, verified by its manifest."""
    out = tmp_path / "run"
    real = resume.os.rename

    def kill_before_swap(src, dst):
        src, dst = Path(src), Path(dst)
        if dst.name == "last" and _manifest(src)["global_step"] == 4:
            raise Killed
        real(src, dst)

    monkeypatch.setattr(resume.os, "rename", kill_before_swap)
    with pytest.raises(Killed):
        train(_cfg(tiny_dataset, out), progress=False)
    monkeypatch.undo()
    assert not (out / "last").exists()
    assert sorted(_manifest(p)["global_step"] for p in out.glob(".last.*")) == [3, 4]

    res = train(_cfg(tiny_dataset, out), progress=False)
    assert res.trained_steps == STEPS - 4
    _assert_same_model(res.model_path, uninterrupted)
    assert (out / "last").is_dir() and not list(out.glob(".last.*"))


def test_damaged_resume_point_is_a_clear_error_and_keeps_config_yaml(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(tiny_dataset, out, max_steps=2), progress=False)
    state = out / "last" / "state.pt"
    state.write_bytes(state.read_bytes()[:100])  # truncated after the save (a disk, a copy)
    config = (out / "config.yaml").read_bytes()
    with pytest.raises(InputError) as info:
        train(_cfg(tiny_dataset, out, max_steps=4, log_every=2), progress=False)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(out / "last"))
    assert "state.pt: its SHA-256 differs from the manifest's" in msg and "resume=false" in msg
    assert (out / "config.yaml").read_bytes() == config
    assert train(_cfg(tiny_dataset, out, max_steps=2, resume=False), progress=False).steps == 2


def test_truncated_or_foreign_training_state_is_one_line_naming_the_file(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"optimizer": {}, "epoch": 0, "step_in_epoch": 0, "global_step": 0}, good)
    cases = {"truncated.pt": good.read_bytes()[:50], "empty.pt": b"", "text.pt": b"not a checkpoint\n"}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError) as info:
            resume.load_state(tmp_path / name, "cpu")
        msg = str(info.value)
        assert msg.startswith(f"{tmp_path / name}: cannot read the training state") and "\n" not in msg, msg
    torch.save({"epoch": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match=r"other\.pt: not a training state of xvo train \(missing optimizer"):
        resume.load_state(tmp_path / "other.pt", "cpu")


def test_changed_batch_size_on_resume_is_refused_unless_forced(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(tiny_dataset, out, max_steps=2), progress=False)
    config = (out / "config.yaml").read_bytes()
    with pytest.raises(InputError) as info:
        train(_cfg(tiny_dataset, out, max_steps=4, batch_size=3, optim=OptimConfig(name="adamw", lr=1e-4)),
              progress=False)
    msg = str(info.value)
    assert "batch_size (2 -> 3)" in msg and "optim.lr (0.0003 -> 0.0001)" in msg and "resume=force" in msg
    assert (out / "config.yaml").read_bytes() == config  # the run's record still matches its weights
    # what only says where, how long or how often to log may change
    res = train(_cfg(tiny_dataset, out, max_steps=3, log_every=2, workers=1, ckpt_every=5), progress=False)
    assert res.steps == 3 and res.trained_steps == 1
    res = train(_cfg(tiny_dataset, out, max_steps=4, batch_size=3, resume="force"), progress=False)
    assert res.trained_steps == 1
    assert "batch_size: 3" in (out / "config.yaml").read_text()


def test_torn_log_line_neither_crashes_the_plot_nor_is_appended_to(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(tiny_dataset, out, max_steps=4), progress=False)  # checkpoint at step 4
    log = out / "log.jsonl"
    # killed later: step 5 logged past the checkpoint, step 6 torn mid-line
    rec = json.loads(log.read_text().splitlines()[-1])
    with open(log, "a") as f:
        f.write(json.dumps({**rec, "step": 5}) + "\n" + json.dumps({**rec, "step": 6})[:25])
    from xvo.train.plots import plot_training_log

    assert plot_training_log(log, tmp_path / "p.png") == tmp_path / "p.png"
    train(_cfg(tiny_dataset, out), progress=False)
    lines = log.read_text().splitlines()
    assert all(json.loads(line) for line in lines)  # no record glued onto a torn one
    assert _steps(out) == list(range(1, STEPS + 1))
    assert (out / "training.png").is_file()


def test_epoch_count_when_max_steps_stops_a_run(tiny_dataset, tmp_path):
    res = train(_cfg(tiny_dataset, tmp_path / "a", max_steps=4), progress=False)
    assert (res.epochs, res.epoch_steps) == (1, 1)  # 3 steps an epoch: one complete, one step into the next
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert (summary["epochs"], summary["epoch_steps"]) == (1, 1)
    res = train(_cfg(tiny_dataset, tmp_path / "b", max_steps=3), progress=False)
    assert (res.epochs, res.epoch_steps) == (1, 0)


def test_rerun_of_a_finished_run_says_it_is_complete(tiny_dataset, tmp_path, capsys):
    from xvo.cli import main

    out = tmp_path / "run"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"name: t\nout: {out}\nmodel: small\nmodel_overrides: ['input_size=[48,80]']\n"
                   f"data: [{{root: {tiny_dataset}, seqs: ['00']}}]\noptim: {{name: adamw, lr: 3.0e-4}}\n"
                   "max_steps: 2\nbatch_size: 2\nworkers: 0\nlog_every: 1\ndevice: cpu\n")
    assert main(["train", "--config", str(cfg), "--no-progress"]) == 0
    model_json, summary = (out / "model.json").read_bytes(), (out / "summary.json").read_bytes()
    capsys.readouterr()
    assert main(["train", "--config", str(cfg), "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "nan" not in said and f"already complete (2 steps, 0 epochs + 2 steps); model: {out / 'model.safetensors'}" in said
    assert (out / "model.json").read_bytes() == model_json and (out / "summary.json").read_bytes() == summary


def test_missing_tensorboard_is_said_once(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails as when not installed
    monkeypatch.setattr(setup, "_TB_NOTICE_SHOWN", False)
    for _ in range(2):
        assert setup._Logger(tmp_path, True).tb is None
    said = capsys.readouterr().out
    assert said.count("TensorBoard logging is off") == 1 and "pip install 'xvo[tensorboard]'" in said
