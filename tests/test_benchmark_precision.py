"""benchmarks/precision.py (bf16 against float32) and benchmarks/uncertainty.py (does the entropy rank
the errors) on the real frames, at a small size."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from realdata import shared_file

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, tmp_path: Path, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--out", str(tmp_path / "o"), *args],
                         capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads((tmp_path / "o" / "results.json").read_text())


def test_bf16_moves_the_shipped_models_real_poses_by_millimetres(tmp_path):
    shared_file("real/kitti07/image_0")
    res = _run("precision.py", tmp_path, "--frames", "12", "--threads", "1")
    kitti = res["sets"]["kitti07"]
    assert kitti["pairs"] == 11 and "(" in res["cpu"]
    assert 0 < kitti["translation_mean_m"] < 5e-3 and kitti["rotation_mean_deg"] < 5e-3  # a different sum, close
    assert kitti["ate_percent"] < 1.0 and (tmp_path / "o" / "results.md").is_file()


def test_the_uncertainty_benchmark_ranks_real_errors_and_plots_them(tmp_path):
    shared_file("real/kitti07/image_0")
    res = _run("uncertainty.py", tmp_path)
    kitti = res["sets"]["real KITTI 07"]
    assert kitti["pairs"] == 159 and -1 <= kitti["spearman_trans"] <= 1 and len(kitti["trans_median_by_bin"]) == 10
    # the rotation's entropy need not rank translation errors; the forward-backward disagreement does
    # there, more weakly through the shipped model's test-time mirror (0.18, 0.72; each pair read once: 0.34, 0.69)
    assert res["mirror"] is True
    assert kitti["reversal"]["spearman_trans"] > 0.1 and kitti["reversal"]["trans_kept_over_dropped"] < 0.8, kitti
    assert (tmp_path / "o" / "reliability.png").stat().st_size > 10_000
