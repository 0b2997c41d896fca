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
