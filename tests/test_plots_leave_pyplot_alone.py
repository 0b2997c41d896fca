"""The library's figures leave the caller's matplotlib alone: no backend switch, no pyplot."""

from __future__ import annotations

import subprocess
import sys

PROBE = """
import json, sys
from pathlib import Path
import matplotlib
matplotlib.use("svg")  # a notebook user's choice, say
import numpy as np
from xvo.infer import TrajectoryPrediction, plot_prediction
from xvo.train.plots import plot_training_log
out = Path(sys.argv[1])
n = 5
rel = np.tile(np.eye(4), (n - 1, 1, 1)); rel[:, 2, 3] = 1.0
poses = np.tile(np.eye(4), (n, 1, 1)); poses[:, 2, 3] = np.arange(n)
pred = TrajectoryPrediction(poses, rel, np.tile(np.eye(3), (n - 1, 1, 1)), np.full(n - 1, -5.0), np.ones((n - 1, 3)))
plot_prediction(pred, out / "p.png")
(out / "log.jsonl").write_text(json.dumps({"step": 1, "loss/total": 1.0}) + "\\n")
plot_training_log(out / "log.jsonl", out / "t.png")
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""


def test_plotting_keeps_the_callers_backend(tmp_path):
    r = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path)], capture_output=True, text=True, timeout=600)  # imports torch: slow on a busy machine
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["svg", "False"]
    assert (tmp_path / "p.png").stat().st_size > 1000 and (tmp_path / "t.png").stat().st_size > 1000
