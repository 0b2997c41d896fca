"""benchmarks/inference.py (the CPU / GPU benchmark) runs on the CPU at CI size: one JSON line per setting."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path, *args: str) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "inference.py"), "--device", "cpu", *args],
                         capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def test_inference_benchmark_ci_mode(tmp_path):
    rows = _run(tmp_path, "--ci", "--json", str(tmp_path / "rows.jsonl"))
    assert rows[0]["info"] and rows[0]["device"] == "cpu" and rows[0]["input_size"] == [48, 80]
    assert "(" in rows[0]["cpu"]  # the CPU's model and its bf16 / AMX flags
    settings = rows[1:]
    names = {r["setting"] for r in settings}
    assert {"eager-nchw", "default", "pairs", "sequence", "sequence-bf16"} == names  # no released at 48 x 80
    assert len(settings) == 5 * 2  # five settings at batches 1 and 2
    # at 48 x 80 the default path is float32 on every CPU (bf16 only pays from 128 x 128)
    assert all(r["precision"] == "float32" for r in settings if r["setting"] == "default")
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


def test_inference_benchmark_times_the_released_architecture_beside_the_default_path(tmp_path):
    rows = _run(tmp_path, "--only", "released", "default", "--frames", "2", "--batches", "1", "--threads", "1",
                "--repeats", "1")
    by_name = {r["setting"]: r for r in rows[1:]}
    assert set(by_name) == {"eager-nchw", "released", "default"}
    assert "error" not in by_name["released"] and by_name["released"]["seconds_per_pair"] > 0
    assert "max_abs_translation_m" not in by_name["released"]  # another network: no accuracy against ours
    for name in ("eager-nchw", "default"):
        r = by_name[name]
        assert r["speedup_vs_released"] == round(by_name["released"]["seconds_per_pair"] / r["seconds_per_pair"], 3)
