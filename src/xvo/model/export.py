"""ONNX export of the teacher (pose + matrix-Fisher A), checked against PyTorch with onnxruntime.

The graph takes ``pair`` (N, 6, H, W) float32 RGB in [0, 1] at the config's input size (the
batch axis is dynamic) and returns ``translation`` (N, 3) metres, ``euler`` (N, 3) degrees and
``fisher`` (N, 3, 3). Resizing frames to (H, W) is left to the caller, as in
:meth:`xvo.model.XVO.prepare`.
"""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..fileio import atomic_path

OUTPUTS = ("translation", "euler", "fisher")


class TeacherGraph(nn.Module):
    """The exported function: pair -> (translation, euler in degrees, A)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, pair: torch.Tensor):
        out = self.model(pair, aux=False)
        return out.translation, out.euler, out.fisher


def _legacy_exporter() -> dict:
    # torch >= 2.5 has a `dynamo` switch (and may default to it later); 2.4 only has the tracer.
    return {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}


def export_onnx(model: nn.Module, path: str | Path, opset: int = 17, batch: int = 1) -> Path:
    """Write the teacher graph of ``model`` to ``path`` (atomically); returns the path."""
    path = Path(path)
    graph = TeacherGraph(model).eval()
    h, w = model.config.input_size
    example = torch.rand(batch, 6, h, w)
    with atomic_path(path) as tmp, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings on shape-dependent Python ints
        torch.onnx.export(
            graph, (example,), str(tmp), opset_version=opset, input_names=["pair"],
            output_names=list(OUTPUTS), dynamic_axes={"pair": {0: "batch"}, **{o: {0: "batch"} for o in OUTPUTS}},
            **_legacy_exporter(),
        )
    return path


def check_onnx(model: nn.Module, path: str | Path, batch: int = 2, seed: int = 0) -> float:
    """Largest absolute difference between onnxruntime and PyTorch outputs on a random batch."""
    import onnxruntime as ort

    h, w = model.config.input_size
    x = torch.rand(batch, 6, h, w, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        ref = [t.numpy() for t in TeacherGraph(model).eval()(x)]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(OUTPUTS), {"pair": x.numpy()})
    return float(max(np.abs(a - b).max() for a, b in zip(ref, got, strict=True)))


__all__ = ["TeacherGraph", "check_onnx", "export_onnx"]
