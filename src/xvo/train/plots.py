"""Training curves from a run's ``log.jsonl``: every loss term and the validation figures."""

from __future__ import annotations

from pathlib import Path

from ..fileio import read_jsonl, save_figure_atomic


def plot_training_log(log: str | Path, out: str | Path) -> Path | None:
    """Write a PNG of the loss terms against the step (and validation metrics where logged).

    Returns the figure's path, or None when the log holds no training record yet."""
    # a Figure on its own Agg canvas, not pyplot: a notebook's backend and figures stay as they are
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = [r for r in read_jsonl(log) if isinstance(r.get("step"), int | float)]  # a torn line is skipped
    train = [r for r in records if "loss/total" in r]
    val = [r for r in records if any(k.startswith("val/") for k in r)]
    if not train:
        return None
    terms = sorted({k for r in train for k in r if k.startswith("loss/")})
    val_keys = [k for k in ("val/t_rel", "val/ate", "val/scale_error") if any(k in r for r in val)]
    ncols = 2 if val_keys else 1
    fig = Figure(figsize=(6.5 * ncols, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)
    ax = axes[0, 0]
    steps = [r["step"] for r in train]
    for k in terms:
        ax.plot(steps, [r.get(k, float("nan")) for r in train], label=k.split("/", 1)[1], lw=1.2)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("training losses (the Fisher NLL goes below 0 as it concentrates)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if val_keys:
        ax = axes[0, 1]
        for k in val_keys:
            pts = [(r["step"], r[k]) for r in val if r.get(k) is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), "o-", label=k.split("/", 1)[1])
        ax.set_xlabel("step")
        ax.set_title("validation")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure_atomic(fig, out, "png", dpi=110)


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


SCORE_LABELS = {"entropy": "entropy H (nats)", "fb_t": "forward-backward disagreement (m)",
                "sigma_t": "translation sigma (m)"}
"""Axis labels of the scores a pseudo-label filter ranks by (``check.npz`` columns)."""


def plot_pseudo_label_check(checks: dict[str, dict], threshold: dict[str, float], out: str | Path,
                            score: str = "entropy") -> Path:
    """The pseudo-labels against the pool's hidden ground truth: the histogram of the score the
    filter ranks by (``entropy``, ``fb_t`` or ``sigma_t``) of each teacher, its threshold dashed
    (teachers without one in ``threshold``: no line), and translation / rotation error against
    that score (every pair a dot, kept ones dark; the median of each score decile as a line).

    ``checks``: name -> arrays ``score``, ``trans_err``, ``rot_err``, ``keep``."""
    import numpy as np

    label = SCORE_LABELS.get(score, score)
    fig = _figure(15, 4.2)
    ax_h, ax_t, ax_r = fig.subplots(1, 3)
    for k, (name, c) in enumerate(checks.items()):
        color = f"C{k}"
        h = np.asarray(c[score])
        ax_h.hist(h, bins=30, histtype="step", color=color, label=name)
        if name in threshold:
            ax_h.axvline(threshold[name], color=color, ls="--", lw=1)
        keep = np.asarray(c["keep"], bool)
        for ax, key in ((ax_t, "trans_err"), (ax_r, "rot_err")):
            e = np.asarray(c[key])
            ax.scatter(h[~keep], e[~keep], s=4, color=color, alpha=0.15)
            ax.scatter(h[keep], e[keep], s=4, color=color, alpha=0.6)
            edges = np.quantile(h, np.linspace(0, 1, 11))
            idx = np.clip(np.searchsorted(edges, h, side="right") - 1, 0, 9)
            mids = [float(np.median(h[idx == b])) for b in range(10) if (idx == b).any()]
            meds = [float(np.median(e[idx == b])) for b in range(10) if (idx == b).any()]
            ax.plot(mids, meds, "-o", color=color, ms=3, label=f"{name}: decile medians")
    ax_h.set_xlabel(label)
    ax_h.set_ylabel("pairs")
    ax_h.set_title("the filter's score of the pseudo-labels (dashed: threshold)")
    ax_t.set_xlabel(label)
    ax_t.set_ylabel("translation error (m)")
    ax_t.set_title("pseudo-label error vs the filter's score (dark: kept)")
    ax_r.set_xlabel(label)
    ax_r.set_ylabel("rotation error (deg)")
    ax_r.set_title("rotation error vs the filter's score")
    for ax in (ax_h, ax_t, ax_r):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure_atomic(fig, out, "png", dpi=110)


def plot_recipe_rows(table: dict[str, dict[str, dict]], metric: str, label: str, baseline: dict[str, float | None],
                     out: str | Path) -> Path:
    """Bars of one metric per row and target (mean, error bar: std over seeds); the
    constant-motion baseline as a black tick. ``table``: row -> target -> {mean, std}."""
    import numpy as np

    rows = list(table)
    targets = sorted({t for r in table.values() for t in r})
    fig = _figure(max(6.0, 1.2 * len(targets) * max(1, len(rows)) / 3 + 3), 4.2)
    ax = fig.subplots()
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(targets))
    for k, row in enumerate(rows):
        means = [table[row].get(t, {}).get("mean") for t in targets]
        stds = [table[row].get(t, {}).get("std") or 0.0 for t in targets]
        ax.bar(x + k * width, [m if m is not None else np.nan for m in means], width, yerr=stds, capsize=2,
               label=row, color=f"C{k}")
    for i, t in enumerate(targets):
        if baseline.get(t) is not None:
            ax.plot([i - width / 2, i + 0.8 - width / 2], [baseline[t]] * 2, color="k", lw=1.5,
                    label="constant motion" if i == 0 else None)
    ax.set_xticks(x + 0.4 - width / 2)
    ax.set_xticklabels(targets)
    ax.set_ylabel(label)
    ax.set_title(f"{label} per target domain (mean and std over seeds)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure_atomic(fig, out, "png", dpi=110)
