"""benchmarks/fixed_outputs.py: the refactor check ignores where and how long a run took, and
nothing else."""

from __future__ import annotations

import json

import torch

from realdata import benchmark_module

fixed = benchmark_module("fixed_outputs")


def _run_folder(root, seconds: float, weight: float):
    root.mkdir()
    (root / "summary.json").write_text(json.dumps({"out": str(root / "model.safetensors"), "trained_s": seconds,
                                                  "steps": 6}))
    (root / "trajectory.txt").write_text(f"1 0 0 0 0 1 0 0 0 0 1 {weight}\n")
    torch.save({"step": 6, "model": {"w": torch.full((2, 2), weight)}, "out": str(root)}, root / "state.pt")
    (root / "train.log").write_text(f"took {seconds} s\n")  # logs are not compared
    return root


def test_runs_that_differ_only_in_folder_and_duration_compare_equal(tmp_path, capsys):
    a = _run_folder(tmp_path / "a", 1.5, 0.25)
    b = _run_folder(tmp_path / "b", 7.0, 0.25)
    for d in (a, b):
        fixed.write_manifest(d)
    assert fixed.compare(a, b) == 0
    assert "3 files identical, 0 differ" in capsys.readouterr().out


def test_a_changed_tensor_or_trajectory_is_a_difference(tmp_path, capsys):
    a = _run_folder(tmp_path / "a", 1.5, 0.25)
    b = _run_folder(tmp_path / "b", 1.5, 0.5)
    for d in (a, b):
        fixed.write_manifest(d)
    assert fixed.compare(a, b) == 1
    out = capsys.readouterr().out
    assert "differs: state.pt" in out and "differs: trajectory.txt" in out
