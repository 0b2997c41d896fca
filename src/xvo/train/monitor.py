"""Training health: does the network's output still depend on its input?

A pose network can settle on the training set's mean step and stop reading the pixels (a
collapse: a saturated tanh head passes no gradient, the encoder never learns, and
every pair gets the same prediction). The loss alone hides it: a constant mean prediction has
a small, flat loss. Three figures, logged with the losses, show it:

- ``health/spread``: std over the batch of each predicted pose number divided by the std of
  its label, averaged over the 6 numbers (1: predictions vary as much as the labels; 0: the
  output ignores the input);
- ``health/saturated``: fraction of the head's tanh units with |y| > 0.99 (0 for other
  activations);
- ``health/grad/<module>``: gradient norm of each top-level module (encoder, transformer,
  head, decoders, body).

:class:`HealthMonitor` warns once, in one line with the figures, when the spread stays below
``threshold`` for ``patience`` logging windows after ``start_step``.

>>> import torch
>>> labels = torch.randn(16, 6)
>>> round(pose_spread(labels.mean(0).expand(16, 6), labels), 3)  # a constant prediction
0.0
>>> round(pose_spread(labels, labels), 3)
1.0
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn as nn


def pose_spread(pred: torch.Tensor, labels: torch.Tensor) -> float:
    """Mean over the 6 pose numbers of std_batch(pred) / std_batch(labels); (B, 6) each."""
    p, y = pred.detach().double(), labels.detach().double()
    if len(p) < 2:
        return float("nan")
    sy = y.std(0)
    ok = sy > 1e-9
    if not bool(ok.any()):
        return float("nan")
    return float((p.std(0)[ok] / sy[ok]).mean())


class TanhSaturation:
    """Forward hooks on every ``nn.Tanh`` of a module: the fraction of outputs with |y| > 0.99."""

    def __init__(self, module: nn.Module, level: float = 0.99):
        self.level = level
        self.count = self.total = 0
        self.handles = [m.register_forward_hook(self._hook) for m in module.modules() if isinstance(m, nn.Tanh)]

    def _hook(self, _module, _inputs, output: torch.Tensor) -> None:
        with torch.no_grad():
            self.count += int((output.detach().abs() > self.level).sum())
            self.total += output.numel()

    def pop(self) -> float:
        """Saturated fraction since the last call (0 when the module has no tanh)."""
        frac = self.count / self.total if self.total else 0.0
        self.count = self.total = 0
        return frac

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def grad_norms(model: nn.Module) -> dict[str, float]:
    """L2 norm of the gradients of each top-level child module (``decoders`` per task)."""
    out: dict[str, float] = {}
    children = list(model.named_children())
    for name, child in children:
        parts = child.named_children() if name == "decoders" else [(name, child)]
        for sub, m in parts:
            sq = [p.grad.detach().double().pow(2).sum() for p in m.parameters() if p.grad is not None]
            if sq:
                key = f"decoder.{sub}" if name == "decoders" else sub
                out[key] = float(torch.stack(sq).sum().sqrt())
    return out


@dataclass
class HealthMonitor:
    """Accumulates the health figures between log steps and detects a collapse."""

    model: nn.Module
    threshold: float = 0.05
    """Collapse: prediction spread below this fraction of the labels' spread ..."""
    patience: int = 3
    """... for this many consecutive logging windows ..."""
    start_step: int = 100
    """... counted from this step (a fresh standardised head starts at the mean step)."""
    spreads: list[float] = field(default_factory=list)
    grads: dict[str, list[float]] = field(default_factory=dict)
    low_windows: int = 0
    collapse: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.saturation = TanhSaturation(self.model)

    def observe(self, pred: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor | None = None) -> None:
        """One training step's predicted and label poses (B, 6), rows with ``valid`` (B,) only."""
        if valid is not None:
            pred, labels = pred[valid], labels[valid]
        s = pose_spread(pred, labels)
        if s == s:  # not NaN
            self.spreads.append(s)

    def observe_grads(self) -> None:
        """Per-module gradient norms, right after ``backward`` (before clipping)."""
        for k, v in grad_norms(self.model).items():
            self.grads.setdefault(k, []).append(v)

    def record(self, step: int) -> dict[str, float]:
        """Figures of the window since the last call (to log), and the collapse check."""
        rec: dict[str, float] = {}
        if self.spreads:
            rec["health/spread"] = sum(self.spreads) / len(self.spreads)
        rec["health/saturated"] = self.saturation.pop()
        for k, v in self.grads.items():
            rec[f"health/grad/{k}"] = sum(v) / len(v)
        self.spreads, self.grads = [], {}
        spread = rec.get("health/spread")
        if spread is not None and step >= self.start_step:
            self.low_windows = self.low_windows + 1 if spread < self.threshold else 0
            if self.low_windows >= self.patience and self.collapse is None:
                self.collapse = {"step": step, **rec}
        return rec

    def warning(self) -> str:
        """The one-line warning for a detected collapse."""
        c = self.collapse or {}
        grads = ", ".join(f"{k.split('/')[-1]} {v:.2g}" for k, v in c.items() if k.startswith("health/grad/"))
        return (f"WARNING: the predictions no longer depend on the input (step {c.get('step')}): "
                f"their spread over the batch is {100 * c.get('health/spread', 0.0):.1f} % of the labels' "
                f"(threshold {100 * self.threshold:.0f} %), {100 * c.get('health/saturated', 0.0):.1f} % of "
                f"the head's tanh units are saturated" + (f", gradient norms: {grads}" if grads else "")
                + ". The model predicts about the same motion for every pair; see docs/training.md "
                "('When the model ignores its input').")

    def close(self) -> None:
        self.saturation.remove()


__all__ = ["HealthMonitor", "TanhSaturation", "grad_norms", "pose_spread"]
