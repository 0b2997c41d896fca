"""Figures of an evaluation (matplotlib, Agg, no pyplot state): one per sequence and a summary.

One method (:class:`Evaluation`) or several overlaid (:class:`Comparison`):

- ``<seq>.<fmt>``: the top-down path (ground truth and every method), the ATE of every
  frame, and the KITTI segment errors against segment length and against speed (the
  devkit's four error plots);
- ``summary.<fmt>``: t_rel, r_rel and ATE RMSE per sequence (a bar per method), and the
  pooled errors against segment length.

:func:`plot_prediction` draws what ``xvo run`` predicted (no ground truth needed): the path
coloured by rotation entropy, and entropy and step length against frame.

The top-down view leaves out the camera's up axis: y for KITTI cameras (x right, y down,
z forward), so the view is x-z; pass ``up="z"`` for z-up worlds. It does not guess from
the data: a straight path has no "flattest" axis. Formats: png (150 dpi), pdf, svg.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..errors import InputError
from ..fileio import save_figure_atomic
from ..geometry import rebase
from .metrics import SegmentErrors
from .pipeline import Comparison, Evaluation, SequenceResult

if TYPE_CHECKING:
    from ..infer import TrajectoryPrediction

_AXES = "xyz"
PLOT_FORMATS: tuple[str, ...] = ("png", "pdf", "svg")
_GT_STYLE = {"color": "0.2", "lw": 1.6, "label": "ground truth"}
_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
FRAME_PERIOD_S = 0.1
"""Frame period assumed for segment speeds when a sequence has no timestamps (KITTI: 10 Hz)."""


def top_down_axes(up: str | int = "y") -> tuple[int, int]:
    """The two axes (i, j), i < j, of the top-down view: all but the camera's ``up`` axis.

    >>> top_down_axes("y"), top_down_axes("z")
    ((0, 2), (0, 1))
    """
    k = _AXES.index(up) if isinstance(up, str) else int(up)
    if k not in (0, 1, 2):
        raise InputError(f"up axis must be x, y or z, got {up!r}")
    i, j = (a for a in range(3) if a != k)
    return i, j


def _save(fig: Figure, path: Path, fmt: str) -> Path:
    if fmt not in PLOT_FORMATS:
        raise InputError(f"unknown figure format {fmt!r} (expected one of: {', '.join(PLOT_FORMATS)})")
    FigureCanvasAgg(fig)
    return save_figure_atomic(fig, path, fmt, dpi=150)


def _plain(ax) -> None:
    """No offset or scientific notation on the tick labels (``1e-6+2.2e-2`` nobody can read)."""
    for axis in (ax.xaxis, ax.yaxis):
        fmt = axis.get_major_formatter()
        if hasattr(fmt, "set_useOffset"):
            fmt.set_useOffset(False)


def segment_speeds(result: SequenceResult) -> np.ndarray:
    """Speed (M,) in m/s of each KITTI segment: length / time from its first to its last frame.

    Timestamps where the sequence has them; else the devkit's rule, length / (0.1 s x frames)."""
    seg = result.segments
    if result.times is not None:
        dt = result.times[seg.last] - result.times[seg.first]
    else:
        dt = FRAME_PERIOD_S * (seg.last - seg.first + 1)
    return seg.length / np.maximum(dt, 1e-9)


def _by_speed(speed: np.ndarray, err: np.ndarray, bins: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Mean error per speed bin: (bin centres, means), empty bins dropped."""
    if len(speed) == 0:
        return np.zeros(0), np.zeros(0)
    edges = np.linspace(speed.min(), speed.max() + 1e-9, bins + 1)
    k = np.clip(np.searchsorted(edges, speed, side="right") - 1, 0, bins - 1)
    counts = np.bincount(k, minlength=bins)
    sums = np.bincount(k, err, minlength=bins)
    ok = counts > 0
    return (0.5 * (edges[:-1] + edges[1:]))[ok], sums[ok] / counts[ok]


def _label_errors(ax, what: str, x: str) -> None:
    ax.set_xlabel(x)
    ax.set_ylabel(what)
    ax.grid(alpha=0.3)
    _plain(ax)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def plot_sequence(
    path: str | Path, results: SequenceResult | dict[str, SequenceResult], fmt: str = "png", up: str = "y"
) -> Path:
    """Write the figure of one sequence to ``path``: one method or ``{name: result}`` overlaid."""
    runs = results if isinstance(results, dict) else {"prediction": results}
    first = next(iter(runs.values()))
    fig = Figure(figsize=(15, 8.5))
    grid = fig.add_gridspec(2, 3, width_ratios=[1.3, 1, 1])
    ax_path, ax_ate = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_tl, ax_rl = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[0, 2])
    ax_ts, ax_rs = fig.add_subplot(grid[1, 1]), fig.add_subplot(grid[1, 2])
    i, j = top_down_axes(up)
    g = first.gt[:, :3, 3]
    ax_path.plot(g[:, i], g[:, j], **_GT_STYLE)
    ax_path.plot(g[0, i], g[0, j], "ks", ms=6, label="start")
    any_segment = False
    for k, (name, r) in enumerate(runs.items()):
        c = _COLOURS[k % len(_COLOURS)]
        p = r.pred[:, :3, 3]
        ax_path.plot(p[:, i], p[:, j], color=c, lw=1.2, label=name)
        x = r.times - r.times[0] if r.times is not None else np.arange(len(p))
        if r.errors is not None:
            ax_ate.plot(x, r.errors.ate, color=c, lw=1.0, label=name)
        L, t, rr, counts = r.segments.by_length()
        ok = counts > 0
        any_segment |= bool(ok.any())
        ax_tl.plot(L[ok], t[ok], "o-", color=c, label=name)
        ax_rl.plot(L[ok], rr[ok], "o-", color=c, label=name)
        v = segment_speeds(r) * 3.6
        vs, ts = _by_speed(v, r.segments.t_err * 100.0)
        _, rs = _by_speed(v, r.segments.r_err * 180.0 / np.pi * 100.0)
        ax_ts.plot(vs, ts, "o-", color=c, label=name)
        ax_rs.plot(vs, rs, "o-", color=c, label=name)
    ax_path.set_xlabel(f"{_AXES[i]} [m]")
    ax_path.set_ylabel(f"{_AXES[j]} [m]")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.grid(alpha=0.3)
    _plain(ax_path)
    ax_path.legend(loc="best", fontsize=8)
    _label_errors(ax_ate, "ATE [m]", "time [s]" if first.times is not None else "frame")
    _label_errors(ax_tl, "translation error [%]", "segment length [m]")
    _label_errors(ax_rl, "rotation error [deg/100 m]", "segment length [m]")
    _label_errors(ax_ts, "translation error [%]", "speed [km/h]")
    _label_errors(ax_rs, "rotation error [deg/100 m]", "speed [km/h]")
    if not any_segment:
        for ax in (ax_tl, ax_rl, ax_ts, ax_rs):
            ax.text(0.5, 0.5, "no segment\n(path < 100 m)", ha="center", va="center", transform=ax.transAxes)
    if len(runs) > 1:
        ax_tl.legend(fontsize=8)
        fig.suptitle(f"{first.seq}: {len(runs)} methods ({first.metrics['frames']} frames, "
                     f"{first.metrics['length_m']:.0f} m)")
    else:
        m = first.metrics
        fig.suptitle(
            f"{first.seq}: t_rel {_fmt(m['t_rel'], '.2f')} %, r_rel {_fmt(m['r_rel'], '.2f')} deg/100 m, "
            f"ATE rmse {_fmt(m['ate'], '.2f')} m, se {_fmt(m['scale_error'], '.3f')}  "
            f"({m['frames']} frames, {m['length_m']:.0f} m)"
        )
    fig.tight_layout()
    return _save(fig, Path(path), fmt)


def _as_comparison(evaluation: Evaluation | Comparison) -> dict[str, Evaluation]:
    return evaluation.methods if isinstance(evaluation, Comparison) else {evaluation.name: evaluation}


def plot_summary(path: str | Path, evaluation: Evaluation | Comparison, fmt: str = "png") -> Path:
    """Write the summary figure (all sequences, a bar per method) to ``path``."""
    methods = _as_comparison(evaluation)
    first = next(iter(methods.values()))
    seqs = list(dict.fromkeys(s for e in methods.values() for s in e.sequences))
    fig = Figure(figsize=(13, 8))
    axes = fig.subplots(2, 2)
    x = np.arange(len(seqs))
    width = 0.8 / len(methods)
    bars = (("t_rel", "t_rel [%]"), ("r_rel", "r_rel [deg/100 m]"), ("ate", "ATE rmse [m]"))
    for ax, (key, label) in zip(axes.flat[:3], bars, strict=True):
        for k, (name, ev) in enumerate(methods.items()):
            vals = np.array([np.nan if s not in ev.sequences or ev.sequences[s].metrics[key] is None
                             else ev.sequences[s].metrics[key] for s in seqs], dtype=float)
            c = _COLOURS[k % len(_COLOURS)]
            ax.bar(x - 0.4 + width * (k + 0.5), np.nan_to_num(vals), width, color=c, label=name)
            mean = ev.metrics["mean"][key]
            if mean is not None:
                ax.axhline(mean, color=c, ls="--", lw=1, label=f"{name} mean {mean:.3g}")
        ax.legend(fontsize=8)
        ax.set_xticks(x, seqs, rotation=90 if len(seqs) > 16 else 0, fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
        _plain(ax)
    ax_len = axes.flat[3]
    for k, (name, ev) in enumerate(methods.items()):
        L, t, r, counts = SegmentErrors.concat([sr.segments for sr in ev.sequences.values()]).by_length()
        ok = counts > 0
        c = _COLOURS[k % len(_COLOURS)]
        ax_len.plot(L[ok], t[ok], "o-", color=c, label=f"{name} translation [%]")
        ax_len.plot(L[ok], r[ok], "s--", color=c, label=f"{name} rotation [deg/100 m]")
    ax_len.set_xlabel("segment length [m] (all segments pooled)")
    ax_len.set_ylabel("error [%] and [deg/100 m]")
    ax_len.grid(alpha=0.3)
    _plain(ax_len)
    ax_len.legend(fontsize=8, loc="best")
    fig.suptitle(f"{len(seqs)} sequences, {len(methods)} method(s), protocol {first.protocol}, align {first.align}")
    fig.tight_layout()
    return _save(fig, Path(path), fmt)


def plot_evaluation(
    out_dir: str | Path, evaluation: Evaluation, seqs: Sequence[str] | None = None, fmt: str = "png", up: str = "y"
) -> list[Path]:
    """Write ``<seq>.<fmt>`` for each sequence and ``summary.<fmt>`` into ``out_dir``."""
    out = Path(out_dir)
    written = [plot_sequence(out / f"{s}.{fmt}", evaluation.sequences[s], fmt, up)
               for s in (seqs or evaluation.sequences)]
    written.append(plot_summary(out / f"summary.{fmt}", evaluation, fmt))
    return written


def plot_comparison(
    out_dir: str | Path, comparison: Comparison | Evaluation, fmt: str = "png", up: str = "y"
) -> list[Path]:
    """Like :func:`plot_evaluation` for several methods: their paths and errors overlaid."""
    methods = _as_comparison(comparison)
    out = Path(out_dir)
    seqs = list(dict.fromkeys(s for e in methods.values() for s in e.sequences))
    written = [plot_sequence(out / f"{s}.{fmt}", {n: e.sequences[s] for n, e in methods.items() if s in e.sequences},
                             fmt, up) for s in seqs]
    written.append(plot_summary(out / f"summary.{fmt}", comparison, fmt))
    return written


def plot_prediction(pred: TrajectoryPrediction, path: str | Path, gt: np.ndarray | None = None, title: str = "",
                    fmt: str = "png") -> None:
    """Top-down path (x-z: the camera's y axis is up) coloured by entropy, and entropy and step
    length against frame. Tick labels and the colour bar use plain numbers, never an offset."""
    from matplotlib.ticker import ScalarFormatter

    if fmt not in ("png", "pdf", "svg"):
        raise InputError(f"unknown figure format {fmt!r} (expected png, pdf or svg)")

    fig = Figure(figsize=(12, 5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1]})
    ax = axes[0]
    p = pred.poses[:, :3, 3]
    if gt is not None:
        g = rebase(gt)[:, :3, 3]  # the prediction starts at the identity
        ax.plot(g[:, 0], g[:, 2], "k--", lw=1.2, label="ground truth")
    ax.plot(p[:, 0], p[:, 2], color="0.6", lw=0.8)
    sc = ax.scatter(p[1:, 0], p[1:, 2], c=pred.entropy, s=8, cmap="viridis_r", label="prediction")
    cbar = fig.colorbar(sc, ax=ax, label="rotation entropy (nats)")
    plain = ScalarFormatter(useOffset=False)
    plain.set_scientific(False)
    cbar.formatter = plain
    cbar.update_ticks()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(title or "trajectory")
    ax2 = axes[1]
    k = np.arange(1, len(pred))
    ax2.plot(k, pred.entropy, label="entropy (nats)")
    ax2.set_xlabel("frame")
    ax2.set_ylabel("entropy (nats)")
    ax3 = ax2.twinx()
    ax3.plot(k, np.linalg.norm(pred.relative[:, :3, 3], axis=1), color="tab:orange", lw=0.8)
    ax3.set_ylabel("step length (m)", color="tab:orange")
    ax2.set_title("uncertainty and speed")
    for a in (ax, ax2, ax3):
        for axis in (a.xaxis, a.yaxis):
            f = axis.get_major_formatter()
            if hasattr(f, "set_useOffset"):
                f.set_useOffset(False)
    fig.tight_layout()
    save_figure_atomic(fig, path, fmt, dpi=150)


def flow_to_rgb(flow: np.ndarray, valid: np.ndarray | None = None, max_norm: float | None = None) -> np.ndarray:
    """Flow (H, W, 2) in pixels -> (H, W, 3) uint8: hue the direction, saturation the length
    (relative to ``max_norm``, default the 99th percentile of the valid lengths); invalid black."""
    import cv2

    f = np.nan_to_num(np.asarray(flow, np.float32))
    ok = np.ones(f.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    mag = np.linalg.norm(f, axis=-1)
    top = max_norm if max_norm is not None else (float(np.percentile(mag[ok], 99)) if ok.any() else 1.0)
    hsv = np.zeros(f.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = ((np.arctan2(f[..., 1], f[..., 0]) + np.pi) / (2 * np.pi) * 179).astype(np.uint8)
    hsv[..., 1] = np.clip(mag / max(top, 1e-6) * 255, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~ok] = 0
    return rgb


def plot_flow_label(path: str | Path, im1: np.ndarray, im2: np.ndarray, flow: np.ndarray, valid: np.ndarray,
                    title: str = "", fmt: str = "png") -> Path:
    """One labelled pair: both frames (H, W, 3), the flow label (h, w, 2) in pixels of its own grid
    (colour wheel) and the arrows of that flow over frame 1 (scaled back to frame pixels)."""
    fig = Figure(figsize=(10, 6.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    H, W = im1.shape[:2]
    h, w = flow.shape[:2]
    for ax, img, name in ((axes[0, 0], im1, "frame i"), (axes[0, 1], im2, "frame i + 1")):
        ax.imshow(img)
        ax.set_title(name, fontsize=9)
    axes[1, 0].imshow(flow_to_rgb(flow, valid), interpolation="nearest")
    axes[1, 0].set_title(f"flow label {h} x {w} (hue: direction, saturation: length)", fontsize=9)
    axes[1, 1].imshow(im1)
    step = max(1, w // 24)
    ys, xs = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    sx, sy = W / w, H / h
    u, v = flow[ys, xs, 0] * sx, flow[ys, xs, 1] * sy
    ok = valid[ys, xs]
    axes[1, 1].quiver((xs[ok] + 0.5) * sx, (ys[ok] + 0.5) * sy, u[ok], v[ok], color="yellow", angles="xy",
                      scale_units="xy", scale=0.25, width=0.003)
    axes[1, 1].set_title("its vectors x 4, in frame pixels", fontsize=9)
    for ax in axes.ravel():
        _plain(ax)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(path), fmt)
