"""benchmarks/inference.py (the CPU / GPU benchmark) runs on the CPU at CI size: one JSON line per setting."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_inference_benchmark_ci_mode(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "inference.py"), "--ci", "--device", "cpu",
                          "--json", str(tmp_path / "rows.jsonl")], capture_output=True, text=True, env=env,
                         timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert rows[0]["info"] and rows[0]["device"] == "cpu" and rows[0]["input_size"] == [48, 80]
    settings = rows[1:]
    names = {r["setting"] for r in settings}
    assert {"eager-nchw", "pairs", "sequence", "sequence-bf16"} <= names
    assert len(settings) == 4 * 2  # four settings at batches 1 and 2
    for r in settings:
        assert "error" not in r, r
        assert r["pairs_per_s"] > 0 and r["latency_ms"] > 0 and r["batch"] in (1, 2) and r["threads"] == 1
        tol = 1e-2 if r["precision"] == "bf16" else 1e-5
        assert r["max_abs_translation_m"] <= tol and r["max_abs_euler_deg"] <= tol, r
    ref = [r for r in settings if r["setting"] == "eager-nchw"]
    assert all(r["max_abs_translation_m"] == 0 for r in ref)
    # bf16 is a different computation: its difference from float32 is measured, not zero
    assert all(r["max_abs_translation_m"] > 0 for r in settings if r["precision"] == "bf16")
    assert (tmp_path / "rows.jsonl").read_text().count("\n") == len(rows)
