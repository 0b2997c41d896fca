"""benchmarks/fixed_outputs.py: the refactor check ignores where and how long a run took, and
nothing else."""

from __future__ import annotations

import json

import pytest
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


@pytest.mark.parametrize("seconds_b, weight_b, rc, said", [
    (7.0, 0.25, 0, ["3 files identical, 0 differ"]),  # another folder, another duration: the same run
    (1.5, 0.5, 1, ["differs: state.pt", "differs: trajectory.txt"]),  # a changed tensor and trajectory
])
def test_only_what_a_run_computed_counts_as_a_difference(tmp_path, capsys, seconds_b, weight_b, rc, said):
    a = _run_folder(tmp_path / "a", 1.5, 0.25)
    b = _run_folder(tmp_path / "b", seconds_b, weight_b)
    for d in (a, b):
        fixed.write_manifest(d)
    assert fixed.compare(a, b) == rc
    out = capsys.readouterr().out
    assert all(s in out for s in said), out
