"""The paper's numbers that more than one layer uses, in one place.

Plain Python (no torch), so the CLI's help can show them without importing torch.
:mod:`xvo.fisher` re-exports both.
"""

from __future__ import annotations

TAU_U = -5.668
"""The paper's entropy threshold for pseudo-labels (nats; the uniform distribution is 0): the
entropy of an isotropic matrix-Fisher with singular values 20.56, about 9 degrees per axis."""

RHO = 1.025
"""Over-regularisation of log c in the rotation loss: rho > 1 caps the concentration a
confident prediction can reach (docs/fisher.md, "The loss" and "The threshold tau_u")."""

AUDIO_RATE = 44100
"""Sample rate (Hz) of every sequence's audio.wav; a pair's window is 0.1 s of it (4,410 samples)."""
