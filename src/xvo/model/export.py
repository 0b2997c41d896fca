"""ONNX export of the teacher, checked against PyTorch with onnxruntime (docs/inference.md).

The default graph (``preprocess=True``) carries the preprocessing and the uncertainty:

    inputs   image1, image2   uint8 (N, H, W, 3) RGB frames, any H x W (N, H, W dynamic)
    inside   /255, bilinear resize (antialiased when shrinking) to the config's input size
    outputs  translation (N, 3) m, euler (N, 3) deg (x, y, z; R = Rz Ry Rx), pose (N, 4, 4)
             T_rel, fisher (N, 3, 3) matrix-Fisher A, entropy (N,) nats (float64)

The entropy is :func:`xvo.fisher.entropy` rebuilt from ops ONNX has (it has no SVD and no
Bessel functions): the singular values of A from a Jacobi eigen-decomposition of A^T A (fixed
sweeps), the same Gauss-Legendre quadrature with a fixed panel count, and Chebyshev fits of
the scaled Bessel functions i0e / i1e; in float64, within ~1e-9 nats of the reference.

``preprocess=False`` writes the bare network: ``pair`` (N, 6, H, W) float32 in [0, 1] at the
input size -> translation, euler, fisher. Both graphs carry metadata (``metadata_props``):
``xvo_version``, ``config`` (JSON), ``input_size``, ``graph`` and ``outputs``.

The in-graph resize is PyTorch's bilinear (antialiased) one, not OpenCV's area averaging of
:meth:`xvo.model.XVO.prepare`: on frames that need resizing the two inputs differ by a few
grey levels (docs/inference.md gives the effect on the pose); at the input size they agree.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..fileio import atomic_path

OUTPUTS = ("translation", "euler", "fisher")
"""Outputs of the bare (``preprocess=False``) graph."""
FULL_OUTPUTS = ("translation", "euler", "pose", "fisher", "entropy")
"""Outputs of the default graph."""

# ----------------------------------------------------------------------------- entropy in ONNX ops
_JACOBI_SWEEPS = 5  # cyclic sweeps over the 3 off-diagonal pairs: converged to float64 (1e-11) by 5
_LEVELS = 12  # quadrature panels as xvo.fisher._nodes(m): exact for s1 + s2 <= 4^12 / 8 = 2e6
_CHEB_DEGREE = 24  # relative error 6e-14 on [0, 200]
_SPLIT = 8.0  # Chebyshev fit of i(x) on [0, 8] and of sqrt(x) i(x) in u = 8 / x on (0, 1]


def _chebyshev(fn, lo: float, hi: float) -> np.ndarray:
    from numpy.polynomial import chebyshev as C

    return C.Chebyshev.interpolate(fn, _CHEB_DEGREE, domain=[lo, hi]).coef


def _bessel_fits() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(near, far) Chebyshev coefficients of i0e and i1e (fitted to torch.special in float64)."""
    fits = {}
    for name, fn in (("i0e", torch.special.i0e), ("i1e", torch.special.i1e)):
        def near(x, fn=fn):
            return fn(torch.from_numpy(np.asarray(x, np.float64))).numpy()

        def far(u, fn=fn):
            u = np.clip(np.asarray(u, np.float64), 1e-300, None)
            x = _SPLIT / u
            return (fn(torch.from_numpy(x)) * torch.from_numpy(np.sqrt(x))).numpy()

        fits[name] = (_chebyshev(near, 0.0, _SPLIT), _chebyshev(far, 0.0, 1.0))
    return fits


def _clenshaw(coef: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """sum_k coef[k] T_k(u) for u in [-1, 1] (Clenshaw's recurrence, plain ops)."""
    b1 = torch.zeros_like(u)
    b2 = torch.zeros_like(u)
    for k in range(coef.shape[0] - 1, 0, -1):
        b1, b2 = 2.0 * u * b1 - b2 + coef[k], b1
    return u * b1 - b2 + coef[0]


class GraphEntropy(nn.Module):
    """Entropy of MF(A) (nats, as :func:`xvo.fisher.entropy`) from ONNX-exportable ops: (B, 3, 3) -> (B,) float64."""

    def __init__(self):
        super().__init__()
        from .. import fisher as mf

        fits = _bessel_fits()
        for name, (near, far) in fits.items():
            self.register_buffer(f"{name}_near", torch.from_numpy(near))
            self.register_buffer(f"{name}_far", torch.from_numpy(far))
        t, tc, w = mf._nodes(_LEVELS, torch.float64, torch.device("cpu"))
        self.register_buffer("t", t.clone())
        self.register_buffer("tc", tc.clone())
        self.register_buffer("w", w.clone())
        self.cap = mf._EXP_CAP[torch.float64]
        self.x0, terms = mf._Q_SWITCH[torch.float64]
        self.q_series = mf._Q_SERIES[:terms]

    def _bessel(self, name: str, x: torch.Tensor) -> torch.Tensor:
        near = _clenshaw(getattr(self, f"{name}_near"), torch.clamp(x, max=_SPLIT) * (2.0 / _SPLIT) - 1.0)
        xf = torch.clamp(x, min=_SPLIT)
        far = _clenshaw(getattr(self, f"{name}_far"), (_SPLIT / xf) * 2.0 - 1.0) / torch.sqrt(xf)
        return torch.where(x <= _SPLIT, near, far)

    def _q(self, x: torch.Tensor, i0e_x: torch.Tensor) -> torch.Tensor:
        direct = 1.0 - self._bessel("i1e", x) / i0e_x
        y = 1.0 / torch.clamp(x, min=self.x0)
        series = torch.zeros_like(y) + self.q_series[-1]
        for c in reversed(self.q_series[:-1]):
            series = series * y + c
        return torch.where(x < self.x0, direct, series * y)

    @staticmethod
    def singular_values(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Proper singular values (s1 >= s2 >= |s3|, s3 with the sign of det A), each (B,)."""
        M = A.transpose(1, 2) @ A
        e = [M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]]  # diagonal
        o = {(0, 1): M[:, 0, 1], (0, 2): M[:, 0, 2], (1, 2): M[:, 1, 2]}  # upper triangle
        tiny = 1e-300
        for _ in range(_JACOBI_SWEEPS):
            for p, q in ((0, 1), (0, 2), (1, 2)):
                r = 3 - p - q
                apq = o[(p, q)]
                nonzero = torch.abs(apq) > tiny
                safe = torch.where(nonzero, apq, torch.ones_like(apq))
                theta = (e[q] - e[p]) / (2.0 * safe)
                sgn = torch.where(theta >= 0, torch.ones_like(theta), -torch.ones_like(theta))
                t = torch.where(nonzero, sgn / (torch.abs(theta) + torch.sqrt(theta * theta + 1.0)), torch.zeros_like(theta))
                c = 1.0 / torch.sqrt(t * t + 1.0)
                s = t * c
                arp, arq = o[tuple(sorted((r, p)))], o[tuple(sorted((r, q)))]
                e[p], e[q] = e[p] - t * apq, e[q] + t * apq
                o[(p, q)] = torch.zeros_like(apq)
                o[tuple(sorted((r, p)))] = c * arp - s * arq
                o[tuple(sorted((r, q)))] = s * arp + c * arq
        sv = [torch.sqrt(torch.clamp(v, min=0.0)) for v in e]
        s1 = torch.maximum(torch.maximum(sv[0], sv[1]), sv[2])
        s3 = torch.minimum(torch.minimum(sv[0], sv[1]), sv[2])
        s2 = sv[0] + sv[1] + sv[2] - s1 - s3
        det = (A[:, 0, 0] * (A[:, 1, 1] * A[:, 2, 2] - A[:, 1, 2] * A[:, 2, 1])
               - A[:, 0, 1] * (A[:, 1, 0] * A[:, 2, 2] - A[:, 1, 2] * A[:, 2, 0])
               + A[:, 0, 2] * (A[:, 1, 0] * A[:, 2, 1] - A[:, 1, 1] * A[:, 2, 0]))
        s3 = torch.where(det < 0, -s3, s3)
        return s1, s2, s3

    def forward(self, A: torch.Tensor) -> torch.Tensor:
        A = A.double()
        s1, s2, s3 = self.singular_values(A)
        lam = torch.clamp(s1 + s3, min=0.0)
        a = torch.clamp(s2 - s3, min=0.0)
        b = torch.clamp(s2 + s3, min=0.0)
        t, tc, w = self.t, self.tc, self.w
        alpha = (0.5 * a)[:, None] * t
        beta = (0.5 * b)[:, None] * tc
        i0a, i0b = self._bessel("i0e", alpha), self._bessel("i0e", beta)
        g = i0a * i0b * torch.exp(-torch.clamp(lam[:, None] * t, max=self.cap))
        m0 = g @ w
        log_z = torch.log(0.5 * m0)
        e_t = (g @ (w * t)) / m0
        e_a = ((g * self._q(alpha, i0a)) @ (0.5 * w * t)) / m0
        e_b = ((g * self._q(beta, i0b)) @ (0.5 * w * tc)) / m0
        return log_z + lam * e_t + a * e_a + b * e_b


# ----------------------------------------------------------------------------- graphs
def _pose(translation: torch.Tensor, euler_deg: torch.Tensor) -> torch.Tensor:
    """(N, 3) m, (N, 3) deg -> (N, 4, 4), R = Rz Ry Rx (as xvo.geometry), built from plain ops."""
    a = euler_deg * (math.pi / 180.0)
    cx, cy, cz = torch.cos(a[:, 0]), torch.cos(a[:, 1]), torch.cos(a[:, 2])
    sx, sy, sz = torch.sin(a[:, 0]), torch.sin(a[:, 1]), torch.sin(a[:, 2])
    rows = [
        torch.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx, translation[:, 0]], 1),
        torch.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx, translation[:, 1]], 1),
        torch.stack([-sy, cy * sx, cy * cx, translation[:, 2]], 1),
    ]
    last = torch.zeros_like(rows[0]) + torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=translation.dtype)
    return torch.stack([*rows, last], 1)


class TeacherGraph(nn.Module):
    """The bare exported function: pair -> (translation, euler in degrees, A)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, pair: torch.Tensor):
        out = self.model(pair, aux=False)
        return out.translation, out.euler, out.fisher


class FullGraph(nn.Module):
    """uint8 frames of any size -> (translation, euler, pose, fisher, entropy): the default export."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.size = tuple(model.config.input_size)
        self.entropy = GraphEntropy()

    def preprocess(self, image: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, 3, h, w) float32 in [0, 1] at the input size."""
        x = image.permute(0, 3, 1, 2).float() * (1.0 / 255.0)
        return F.interpolate(x, size=self.size, mode="bilinear", align_corners=False, antialias=True)

    def forward(self, image1: torch.Tensor, image2: torch.Tensor):
        pair = torch.cat((self.preprocess(image1), self.preprocess(image2)), 1)
        out = self.model(pair, aux=False)
        t, e = out.translation, out.euler
        return t, e, _pose(t, e), out.fisher, self.entropy(out.fisher)


def _resize_aa_symbolic(g, x, output_size, align_corners, *scales):
    """aten::_upsample_bilinear2d_aa -> ONNX Resize (opset 18, antialias=1, half-pixel): the
    TorchScript exporter has no symbolic for PyTorch's antialiased resize."""
    from torch.onnx import symbolic_helper as sh

    size = sh._maybe_get_const(output_size, "is")
    shape = g.op("Shape", x)
    nc = g.op("Slice", shape, g.op("Constant", value_t=torch.tensor([0])), g.op("Constant", value_t=torch.tensor([2])))
    sizes = g.op("Concat", nc, g.op("Constant", value_t=torch.tensor(list(size), dtype=torch.int64)), axis_i=0)
    empty = g.op("Constant", value_t=torch.tensor([], dtype=torch.float32))
    return g.op("Resize", x, empty, empty, sizes, antialias_i=1, mode_s="linear",
                coordinate_transformation_mode_s="half_pixel")


def _legacy_exporter() -> dict:
    # torch >= 2.5 has a `dynamo` switch (and may default to it later); 2.4 only has the tracer.
    return {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}


def graph_metadata(model: nn.Module, preprocess: bool) -> dict[str, str]:
    """The ``metadata_props`` written into the graph."""
    from .. import __version__

    h, w = model.config.input_size
    outputs = FULL_OUTPUTS if preprocess else OUTPUTS
    return {
        "xvo_version": __version__,
        "config": json.dumps(dataclasses.asdict(model.config), sort_keys=True),
        "input_size": f"{h}x{w}",
        "graph": ("image1, image2: uint8 (N, H, W, 3) RGB, any size; /255 and bilinear antialiased resize to "
                  f"{h}x{w} inside" if preprocess else f"pair: float32 (N, 6, {h}, {w}) RGB in [0, 1], frame 1 then 2"),
        "outputs": ", ".join(outputs),
    }


def export_onnx(model: nn.Module, path: str | Path, opset: int = 18, batch: int = 1, preprocess: bool = True) -> Path:
    """Write the graph of ``model`` (the default: with preprocessing and entropy; ``preprocess=False``:
    the bare network) to ``path`` atomically, with its metadata; returns the path."""
    import onnx

    from ..errors import InputError

    path = Path(path)
    if model.config.cnn.input == "flow":
        raise InputError("this model reads OpenCV's DIS optical flow, which ONNX cannot express; run it with "
                         "xvo run or xvo.stream.Odometry (export works for the xvo and plain-cnn networks)")
    if preprocess and model.config.input_fit != "stretch":
        raise InputError("the exported preprocessing resizes whole frames; this model takes their centred band "
                         "(input_fit: crop): export it with preprocess=False and crop frames yourself")
    h, w = model.config.input_size
    if preprocess:
        graph = FullGraph(model).eval()
        g = torch.Generator().manual_seed(0)
        example = tuple(torch.randint(0, 256, (batch, h + 7, w + 5, 3), dtype=torch.uint8, generator=g) for _ in range(2))
        names, outputs = ["image1", "image2"], FULL_OUTPUTS
        axes = {n: {0: "batch", 1: "height", 2: "width"} for n in names}
    else:
        graph = TeacherGraph(model).eval()
        example = (torch.rand(batch, 6, h, w),)
        names, outputs = ["pair"], OUTPUTS
        axes = {"pair": {0: "batch"}}
    if preprocess:
        if opset < 18:
            raise ValueError(f"export_onnx: the preprocessing graph needs opset 18 or newer (antialiased Resize), got {opset}")
        torch.onnx.register_custom_op_symbolic("aten::_upsample_bilinear2d_aa", _resize_aa_symbolic, 18)
    with atomic_path(path) as tmp, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings on shape-dependent Python ints
        torch.onnx.export(
            graph, example, str(tmp), opset_version=opset, input_names=names,
            output_names=list(outputs), dynamic_axes={**axes, **{o: {0: "batch"} for o in outputs}},
            **_legacy_exporter(),
        )
        proto = onnx.load(str(tmp))
        for key, value in graph_metadata(model, preprocess).items():
            proto.metadata_props.add(key=key, value=value)
        onnx.save(proto, str(tmp))
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of an exported graph."""
    import onnx

    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def check_onnx(model: nn.Module, path: str | Path, batch: int = 2, seed: int = 0) -> float:
    """Largest absolute difference between onnxruntime and PyTorch outputs on a random batch
    (frames of another size than the input's when the graph resizes; the entropy against
    :func:`xvo.fisher.entropy` of PyTorch's A)."""
    import onnxruntime as ort

    from .. import fisher as mf

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    h, w = model.config.input_size
    g = torch.Generator().manual_seed(seed)
    if names == ["pair"]:
        x = torch.rand(batch, 6, h, w, generator=g)
        with torch.no_grad():
            ref = [t.numpy() for t in TeacherGraph(model).eval()(x)]
        got = sess.run(list(OUTPUTS), {"pair": x.numpy()})
    else:
        ims = [torch.randint(0, 256, (batch, h * 3 // 2, w * 3 // 2, 3), dtype=torch.uint8, generator=g) for _ in range(2)]
        full = FullGraph(model).eval()
        with torch.no_grad():
            t, e, pose, A, _ = full(*ims)
            ref = [t.numpy(), e.numpy(), pose.numpy(), A.numpy(), mf.entropy(A.double()).numpy()]
        got = sess.run(list(FULL_OUTPUTS), {"image1": ims[0].numpy(), "image2": ims[1].numpy()})
    return float(max(np.abs(a - b).max() for a, b in zip(ref, got, strict=True)))


__all__ = ["FULL_OUTPUTS", "FullGraph", "GraphEntropy", "OUTPUTS", "TeacherGraph", "check_onnx", "export_onnx",
           "graph_metadata", "read_metadata"]
