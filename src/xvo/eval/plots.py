"""Figures of an evaluation (matplotlib, Agg, no pyplot state): one PNG per sequence and a summary.

- ``<seq>.png``: the top-down path, ground truth against prediction, and the translation
  and rotation errors against segment length;
- ``summary.png``: t_rel, r_rel and ATE per sequence, and the pooled errors against
  segment length.

The top-down view drops the axis along which the ground truth extends least (the
vertical one for driving: y for KITTI cameras, z for z-up worlds).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..fileio import atomic_path
from .metrics import SegmentErrors
from .pipeline import Evaluation, SequenceResult

_AXES = "xyz"
_GT_STYLE = {"color": "0.2", "lw": 1.6, "label": "ground truth"}
_PRED_STYLE = {"color": "tab:red", "lw": 1.2, "label": "prediction"}


def top_down_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes (i, j), i < j, of positions (N, 3) that span the top-down view."""
    up = int(np.argmin(np.ptp(positions, axis=0)))
    i, j = (a for a in range(3) if a != up)
    return i, j


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return path


def _errors_by_length(ax_t, ax_r, seg: SegmentErrors, label: str | None = None) -> None:
    L, t, r, counts = seg.by_length()
    ok = counts > 0
    ax_t.plot(L[ok], t[ok], "o-", label=label)
    ax_r.plot(L[ok], r[ok], "o-", label=label)
    for ax, what in ((ax_t, "translation error [%]"), (ax_r, "rotation error [deg/100 m]")):
        ax.set_xlabel("segment length [m]")
        ax.set_ylabel(what)
        ax.grid(alpha=0.3)
        if not ok.any():
            ax.text(0.5, 0.5, "no segment\n(path < 100 m)", ha="center", va="center", transform=ax.transAxes)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def plot_sequence(path: str | Path, result: SequenceResult) -> Path:
    """Write the figure of one evaluated sequence to ``path`` (PNG)."""
    fig = Figure(figsize=(14, 4.6))
    ax_path, ax_t, ax_r = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.3, 1, 1]})
    g, p = result.gt[:, :3, 3], result.pred[:, :3, 3]
    i, j = top_down_axes(g)
    ax_path.plot(g[:, i], g[:, j], **_GT_STYLE)
    ax_path.plot(p[:, i], p[:, j], **_PRED_STYLE)
    ax_path.plot(g[0, i], g[0, j], "ks", ms=6, label="start")
    ax_path.set_xlabel(f"{_AXES[i]} [m]")
    ax_path.set_ylabel(f"{_AXES[j]} [m]")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.grid(alpha=0.3)
    ax_path.legend(loc="best", fontsize=8)
    _errors_by_length(ax_t, ax_r, result.segments)
    m = result.metrics
    fig.suptitle(
        f"{result.seq}: t_rel {_fmt(m['t_rel'], '.2f')} %, r_rel {_fmt(m['r_rel'], '.2f')} deg/100 m, "
        f"ATE {_fmt(m['ate'], '.2f')} m, se {_fmt(m['scale_error'], '.3f')}  "
        f"({m['frames']} frames, {m['length_m']:.0f} m)"
    )
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_summary(path: str | Path, evaluation: Evaluation) -> Path:
    """Write the summary figure of an evaluation (all sequences) to ``path`` (PNG)."""
    seqs = list(evaluation.sequences)
    rows = [evaluation.sequences[s].metrics for s in seqs]
    fig = Figure(figsize=(13, 8))
    axes = fig.subplots(2, 2)
    x = np.arange(len(seqs))
    bars = (("t_rel", "t_rel [%]"), ("r_rel", "r_rel [deg/100 m]"), ("ate", "ATE [m]"))
    for ax, (key, label) in zip(axes.flat[:3], bars, strict=True):
        vals = np.array([np.nan if r[key] is None else r[key] for r in rows], dtype=float)
        ax.bar(x, np.nan_to_num(vals), color="tab:blue")
        mean = evaluation.metrics["mean"][key]
        if mean is not None:
            ax.axhline(mean, color="tab:red", ls="--", lw=1, label=f"mean {mean:.3g}")
            ax.legend(fontsize=8)
        ax.set_xticks(x, seqs, rotation=90 if len(seqs) > 16 else 0, fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    ax_len = axes.flat[3]
    ax_r = ax_len.twinx()
    L, t, r, counts = SegmentErrors.concat([evaluation.sequences[s].segments for s in seqs]).by_length()
    ok = counts > 0
    ax_len.plot(L[ok], t[ok], "o-", color="tab:blue", label="translation [%]")
    ax_r.plot(L[ok], r[ok], "s--", color="tab:orange", label="rotation [deg/100 m]")
    ax_len.set_xlabel("segment length [m] (all segments pooled)")
    ax_len.set_ylabel("translation error [%]")
    ax_r.set_ylabel("rotation error [deg/100 m]")
    ax_len.grid(alpha=0.3)
    handles = ax_len.get_lines() + ax_r.get_lines()
    ax_len.legend(handles, [h.get_label() for h in handles], fontsize=8, loc="best")
    fig.suptitle(f"{len(seqs)} sequences, protocol {evaluation.protocol}, align {evaluation.align}")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_evaluation(out_dir: str | Path, evaluation: Evaluation, seqs: Sequence[str] | None = None) -> list[Path]:
    """Write ``<seq>.png`` for each sequence and ``summary.png`` into ``out_dir``."""
    out = Path(out_dir)
    written = [plot_sequence(out / f"{s}.png", evaluation.sequences[s]) for s in (seqs or evaluation.sequences)]
    written.append(plot_summary(out / "summary.png", evaluation))
    return written
