"""The wheel a user installs: built from a clean clone, it holds py.typed, the shipped
experiment configs and the bundled weights (docs/architecture.md, "Packaging")."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_from_a_clean_clone_ships_configs_weights_and_py_typed(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and a git checkout")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=300)
    # the venv's setuptools builds it where there is one: no download of the build requirements
    isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(clone), "--no-deps", "-q", *isolation,
                    "-w", str(tmp_path / "wheel")], check=True, timeout=900, cwd=tmp_path)
    (wheel,) = (tmp_path / "wheel").glob("xvo-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "xvo/py.typed" in names
    assert "xvo/cli/__init__.py" in names and "xvo/train/trainer.py" in names
    configs = {f"xvo/configs/{p.relative_to(clone / 'configs').as_posix()}" for p in (clone / "configs").rglob("*.yaml")}
    assert "xvo/configs/teacher_kitti.yaml" in configs
    assert configs <= names, f"configs missing from the wheel: {sorted(configs - names)}"
    weights = {f"xvo/weights/{p.name}" for p in (clone / "src/xvo/weights").iterdir() if p.is_file()}
    assert weights and weights <= names, f"weights missing from the wheel: {sorted(weights - names)}"
    assert not any(n.startswith(("tests/", "benchmarks/")) for n in names)


def test_the_readme_two_commands_are_make_targets_and_ci_runs_the_test_one():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    quick = root.joinpath("README.md").read_text().split("## Quick start", 1)[1].split("```")[1]
    commands = re.findall(r"^(make \w+)", quick, re.M)
    assert commands == ["make demo", "make test"]
    targets = re.findall(r"^(\w+):", root.joinpath("Makefile").read_text(), re.M)
    assert {"demo", "test"} <= set(targets)
    assert re.search(r"^make test$", root.joinpath(".ci", "run").read_text(), re.M)
