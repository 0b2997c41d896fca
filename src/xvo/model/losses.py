"""Training losses (docs/method.md, "The losses"), with per-sample / per-pixel masks for missing
labels.

L = L_vo + lambda_step L_step + lambda_u L_unc + lambda_t L_unc_t + lambda_a L_audio + lambda_s L_seg + lambda_f L_flow + lambda_d L_depth

Label conventions (the ``batch`` mapping, every tensor batch first):

=================  ================  =====================================================
key                shape             meaning
=================  ================  =====================================================
``translation``    (B, 3)            metres, frame 2 in frame-1 coordinates
``euler``          (B, 3)            degrees (x, y, z), R = Rz @ Ry @ Rx
``pose_valid``     (B,)              optional; False = no pose label (e.g. filtered out)
``translation_valid`` (B,)           optional; False = rotation label only (a crop: :mod:`xvo.data.augment`)
``audio``          (B, 2, L)         stereo waveform in [-1, 1]
``audio_valid``    (B,)              optional; False = the clip has no audio
``seg``            (B, 2, h, w)      1 = dynamic object, 0 = background, per frame
``seg_valid``      (B,) or (B,*,h,w) optional; per-sample or per-pixel (mask id 255 = unknown)
``flow``           (B, 2, h, w)      (u, v) in pixels of the decoder output grid
``flow_valid``     (B,) or (B,*,h,w) optional
``depth``          (B, 2, h, w)      metres (0 or non-finite = invalid)
``depth_valid``    (B,) or (B,*,h,w) optional; combined with depth > 0
=================  ================  =====================================================

A task whose label is absent from the batch contributes 0 (it is still reported). Masked
entries are excluded from sums and counts (never a sentinel value). Every mean is over the
valid entries of the batch, so a batch with half its audio missing weighs the other half fully.
The audio spectral term compares STFT MAGNITUDES (phase-invariant: the complex difference
would be, by Parseval, a re-weighted copy of the waveform MSE).
"""

from __future__ import annotations

import math

import torch

from .config import LossConfig
from .xvo import XVOOutput


def _valid(batch: dict, key: str, like: torch.Tensor) -> torch.Tensor:
    """The ``key`` mask broadcast to ``like`` as float (all ones when absent)."""
    v = batch.get(key)
    if v is None:
        return torch.ones_like(like)
    v = torch.as_tensor(v, device=like.device)
    if v.dim() == 1:
        v = v.view(-1, *([1] * (like.dim() - 1)))
    return v.to(like.dtype).expand_as(like)


def _masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    err = torch.where(mask > 0, err, torch.zeros_like(err))  # drops NaN/inf of invalid labels too
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def vo_loss(pred: torch.Tensor, translation: torch.Tensor, euler: torch.Tensor, cfg: LossConfig,
            euler_unit: str = "deg", scale: torch.Tensor | None = None,
            translation_valid: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) squared pose error; ``pred`` (B, 6) in metres / ``euler_unit``, labels in metres / degrees.

    ``scale`` (6,): per-axis label std of a standardising head; errors are then in z-scores.
    ``translation_valid`` (B,): 0 drops a pair's translation terms (its rotation's stay)."""
    target_e = euler if euler_unit == "deg" else euler * (math.pi / 180.0)
    d = pred - torch.cat((translation, target_e), 1)
    if scale is not None:
        d = d / scale.to(d.dtype)
    dt2 = d[:, :3] ** 2
    if translation_valid is not None:
        dt2 = torch.where(translation_valid[:, None] > 0, dt2, torch.zeros_like(dt2))
    err = torch.cat((dt2, cfg.lambda_theta * d[:, 3:] ** 2), 1)
    return err.mean(1) if cfg.vo_reduction == "mean" else err.sum(1)


def log_step_loss(pred_translation: torch.Tensor, translation: torch.Tensor, eps: float) -> torch.Tensor:
    """(B,) squared log ratio of the step lengths, (log(|t_pred| + eps) - log(|t| + eps))^2.

    Shapes: both (B, 3) in metres. Scale-relative: a 20 % error costs the same at any speed
    above ``eps``.

    >>> t = torch.tensor([[0.0, 0.0, 1.0]])
    >>> round(float(log_step_loss(1.2 * t, t, eps=0.0)), 4)  # log(1.2)^2
    0.0332
    """
    # The norm's gradient is NaN at exactly zero (a still prediction): add a tiny floor inside.
    pred_len = (pred_translation.square().sum(1) + 1e-12).sqrt()
    true_len = translation.norm(dim=1)
    return (torch.log(pred_len + eps) - torch.log(true_len + eps)).square()


def dice_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """(B,) squared-form Dice loss 1 - (2 sum S S^ + s) / (sum S^2 + sum S^^2 + s) over valid pixels."""
    target = torch.where(valid > 0, target, torch.zeros_like(target))
    dims = tuple(range(1, pred.dim()))
    inter = (valid * pred * target).sum(dims)
    denom = (valid * pred**2).sum(dims) + (valid * target**2).sum(dims)
    return 1.0 - (2.0 * inter + smooth) / (denom + smooth)


def stft_magnitude(x: torch.Tensor, n_fft: int, hop: int) -> torch.Tensor:
    """(B, C, L) -> (B, C, F, T) STFT magnitude (Hann window, orthonormal scaling)."""
    b, c, length = x.shape
    n_fft = min(n_fft, length)
    hop = min(hop, n_fft)
    window = torch.hann_window(n_fft, dtype=x.dtype, device=x.device)
    s = torch.stft(x.reshape(b * c, length), n_fft, hop_length=hop, window=window, center=True,
                   normalized=True, return_complex=True)
    # sqrt(|S|^2 + eps): bounded gradient at |S| = 0.
    mag = torch.sqrt(s.real**2 + s.imag**2 + 1e-12)
    return mag.view(b, c, *mag.shape[-2:])


def _pose_terms(out: XVOOutput, batch: dict, cfg: LossConfig, zero: torch.Tensor) -> dict[str, torch.Tensor]:
    """``vo``, ``step``, ``unc`` (the matrix-Fisher NLL) and ``unc_t`` (the translation NLL, with a
    sigma output) over the pairs with a valid pose label."""
    from .. import fisher
    from ..geometry import euler_to_rotation

    pose, A = out.pose, out.fisher
    if "translation" not in batch or "euler" not in batch:
        return {"vo": zero, "unc": zero, "step": zero, "unc_t": zero}
    t = torch.as_tensor(batch["translation"], device=pose.device).to(pose.dtype)
    e = torch.as_tensor(batch["euler"], device=pose.device).to(pose.dtype)
    if t.shape != pose[:, :3].shape or e.shape != pose[:, 3:].shape:
        raise ValueError(f"pose labels: expected translation and euler of shape {tuple(pose[:, :3].shape)}, "
                         f"got {tuple(t.shape)} and {tuple(e.shape)}")
    pv = _valid(batch, "pose_valid", pose[:, 0])
    # Invalid rows may hold anything (NaN included): zero them so no NaN reaches the gradient.
    t = torch.where(pv[:, None] > 0, t, torch.zeros_like(t))
    e = torch.where(pv[:, None] > 0, e, torch.zeros_like(e))
    tv = pv * _valid(batch, "translation_valid", pose[:, 0])
    terms = {"vo": _masked_mean(vo_loss(pose, t, e, cfg, out.euler_unit, out.pose_scale, tv), pv),
             "step": _masked_mean(log_step_loss(pose[:, :3], t, cfg.step_eps), tv)}
    R = euler_to_rotation(e.to(A.dtype), degrees=True)
    terms["unc"] = _masked_mean(fisher.nll(A, R, rho=cfg.rho), pv.to(A.dtype)).to(pose.dtype)
    terms["unc_t"] = zero if out.translation_log_sigma is None else \
        _masked_mean(translation_nll(out.translation_log_sigma, pose[:, :3].detach(), t), tv)
    return terms


def translation_nll(log_sigma: torch.Tensor, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B,) NLL, up to a constant, of the (B, 3) translation ``target`` under an isotropic Gaussian
    about ``pred`` of std exp(``log_sigma``) (B,): 3 log sigma + |target - pred|^2 / (2 sigma^2).
    Its minimum over sigma is at sigma^2 = |error|^2 / 3.

    >>> e = torch.tensor([[0.3, 0.0, 0.0]])
    >>> best = torch.log(torch.tensor([0.3 / 3**0.5]))
    >>> bool(translation_nll(best, torch.zeros(1, 3), e) < translation_nll(best + 0.5, torch.zeros(1, 3), e))
    True
    """
    err2 = (target - pred).pow(2).sum(1)
    return 3.0 * log_sigma + 0.5 * err2 * torch.exp(-2.0 * log_sigma)


def _audio_terms(out: XVOOutput, batch: dict, cfg: LossConfig, zero: torch.Tensor) -> dict[str, torch.Tensor]:
    """``audio`` = ``audio_mse`` + stft_weight ``audio_stft`` over the pairs with a valid window."""
    if "audio" not in batch:
        return {"audio": zero, "audio_mse": zero, "audio_stft": zero}
    y = torch.as_tensor(batch["audio"], device=out.pose.device).to(out.audio.dtype)
    if y.shape != out.audio.shape:
        raise ValueError(f"audio label shape {tuple(y.shape)} != prediction {tuple(out.audio.shape)}")
    av = _valid(batch, "audio_valid", out.audio[:, 0, 0])
    y = torch.where(av[:, None, None] > 0, y, torch.zeros_like(y))
    mse = ((out.audio - y) ** 2).mean((1, 2))
    spec = ((stft_magnitude(out.audio, cfg.stft_n_fft, cfg.stft_hop)
             - stft_magnitude(y, cfg.stft_n_fft, cfg.stft_hop)) ** 2).mean((1, 2, 3))
    terms = {"audio_mse": _masked_mean(mse, av), "audio_stft": _masked_mean(spec, av)}
    terms["audio"] = terms["audio_mse"] + cfg.stft_weight * terms["audio_stft"]
    return terms


def _seg_term(out: XVOOutput, batch: dict, cfg: LossConfig) -> torch.Tensor:
    y = _label(batch, "seg", out.seg)
    v = _valid(batch, "seg_valid", out.seg) * torch.isfinite(y).to(y.dtype)
    per = dice_loss(out.seg, y, v, cfg.dice_smooth)
    has = (v.flatten(1).sum(1) > 0).to(per.dtype)
    return _masked_mean(per, has)


def _flow_term(out: XVOOutput, batch: dict, cfg: LossConfig) -> torch.Tensor:
    y = _label(batch, "flow", out.flow)
    v = _valid(batch, "flow_valid", out.flow) * torch.isfinite(y).to(y.dtype)
    y = torch.where(v > 0, y, torch.zeros_like(y))
    return _masked_mean((out.flow - y) ** 2, v)


def _depth_term(out: XVOOutput, batch: dict, cfg: LossConfig) -> torch.Tensor:
    y = _label(batch, "depth", out.depth)
    v = _valid(batch, "depth_valid", out.depth) * (torch.isfinite(y) & (y > 0)).to(y.dtype)
    log_y = torch.log(torch.where(v > 0, y, torch.ones_like(y)))
    return _masked_mean((out.depth - log_y) ** 2, v)


_DENSE_TERMS = {"seg": _seg_term, "flow": _flow_term, "depth": _depth_term}


def xvo_loss(out: XVOOutput, batch: dict, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Every loss term of the enabled tasks (``vo``, ``step``, ``unc``, ``unc_t``, ``audio``, ``audio_mse``,
    ``audio_stft``, ``seg``, ``flow``, ``depth``) and their weighted sum ``total``; all scalars. A
    task the model predicts but the batch has no label for contributes a zero term."""
    zero = out.pose.sum() * 0.0
    terms = _pose_terms(out, batch, cfg, zero)
    total = terms["vo"] + cfg.lambda_u * terms["unc"] + cfg.lambda_t * terms["unc_t"]
    if cfg.lambda_step:
        total = total + cfg.lambda_step * terms["step"]
    if out.audio is not None:
        terms.update(_audio_terms(out, batch, cfg, zero))
        total = total + cfg.lambda_a * terms["audio"]
    for task, weight in (("seg", cfg.lambda_s), ("flow", cfg.lambda_f), ("depth", cfg.lambda_d)):
        if getattr(out, task) is not None:
            terms[task] = _DENSE_TERMS[task](out, batch, cfg) if task in batch else zero
            total = total + weight * terms[task]
    terms["total"] = total
    return terms


def _label(batch: dict, key: str, pred: torch.Tensor) -> torch.Tensor:
    y = torch.as_tensor(batch[key], device=pred.device).to(pred.dtype)
    if y.shape != pred.shape:
        raise ValueError(f"{key} label shape {tuple(y.shape)} != prediction {tuple(pred.shape)}: "
                         f"resize dense labels to the decoder output size")
    return y


__all__ = ["dice_loss", "stft_magnitude", "vo_loss", "xvo_loss"]
