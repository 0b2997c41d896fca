"""Typed YAML configuration with CLI overrides, and the command-line dispatcher."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from typing import Literal

import pytest

from xvo.cli import build_parser
from xvo.config import apply_overrides, load_config
from xvo.errors import InputError


@dataclass
class Inner:
    width: int = 8
    mode: Literal["a", "b"] = "a"


@dataclass
class Outer:
    lr: float = 1e-3
    name: str = "x"
    tasks: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)
    seed: int | None = None


def test_yaml_then_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("lr: 0.01\ninner:\n  width: 16\n")
    cfg = load_config(Outer, p, ["inner.mode=b", "tasks=[audio, seg]", "seed=3"])
    assert cfg == Outer(lr=0.01, tasks=["audio", "seg"], inner=Inner(16, "b"), seed=3)


def test_int_is_accepted_for_float():
    assert apply_overrides(Outer(), ["lr=1"]).lr == 1.0


NUMBERS = [("5e-4", 5e-4), ("1E3", 1e3), (".5", 0.5), ("1_000", 1000.0), ("-2e-3", -2e-3),
           ("1.0e3", 1e3), ("+1.5E-2", 1.5e-2), ("3", 3.0)]


@pytest.mark.parametrize("text, value", NUMBERS)
def test_float_forms_parse_in_overrides_and_files(tmp_path, text, value):
    # YAML 1.1 reads several of these as strings; a float field must still take them
    assert apply_overrides(Outer(), [f"lr={text}"]).lr == value
    p = tmp_path / "c.yaml"
    p.write_text(f"lr: {text}\n")
    cfg = load_config(Outer, p)
    assert cfg.lr == value and isinstance(cfg.lr, float)


@pytest.mark.parametrize("text, value", [("1_000", 1000), ("-12", -12), ("+7", 7)])
def test_int_forms_parse_in_overrides_and_files(tmp_path, text, value):
    assert apply_overrides(Outer(), [f"inner.width={text}"]).inner.width == value
    p = tmp_path / "c.yaml"
    p.write_text(f"inner:\n  width: {text}\n")
    assert load_config(Outer, p).inner.width == value


@pytest.mark.parametrize("text", ["fast", "1e", "e3", "1.2.3", "nan?", "''"])
def test_non_numbers_are_still_rejected(text):
    with pytest.raises(InputError, match="expected a number"):
        apply_overrides(Outer(), [f"lr={text}"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("nope=1", "unknown key 'nope'"),
        ("inner.width=wide", "expected an integer"),
        ("inner.mode=c", "is not one of"),
        ("lr", "expected key=value"),
        ("lr.x=1", "is not a section"),
    ],
)
def test_bad_overrides_are_clear(override, message):
    with pytest.raises(InputError, match=message):
        apply_overrides(Outer(), [override])


def test_bad_yaml_names_the_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("lr: [1\n")
    with pytest.raises(InputError, match="c.yaml"):
        load_config(Outer, p)
    p.write_text("bogus: 1\n")
    with pytest.raises(InputError, match=r"unknown key\(s\) \['bogus'\]"):
        load_config(Outer, p)
    with pytest.raises(InputError, match="no such config file"):
        load_config(Outer, tmp_path / "missing.yaml")


def test_cli_help_lists_commands_and_is_fast():
    import pkgutil

    import xvo.cli

    parser = build_parser()
    assert parser.prog == "xvo"
    out = subprocess.run([sys.executable, "-m", "xvo", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "COMMAND" in out.stdout
    # every subcommand module is listed, each on a line of its own
    keyword_named = {"importer": "import"}  # `import` is a Python keyword: its module is importer.py
    commands = {keyword_named.get(m.name, m.name).replace("_", "-")
                for m in pkgutil.iter_modules(xvo.cli.__path__) if not m.name.startswith("_")}
    listed = {line.split()[0] for line in out.stdout.splitlines() if line.startswith("    ") and line.split()}
    assert len(commands) >= 10 and commands <= listed, sorted(commands - listed)
    # fast: wall-clock bounds are flaky on a loaded machine, so check the cause instead: parsing
    # the help imports none of the heavy libraries (torch alone takes seconds to import)
    probe = ("import sys\nfrom xvo.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in ('torch', 'cv2', 'matplotlib', 'scipy', 'av') if m in sys.modules), file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr.strip() == "[]", out.stderr


def test_cli_without_command_exits_2():
    out = subprocess.run([sys.executable, "-m", "xvo"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
