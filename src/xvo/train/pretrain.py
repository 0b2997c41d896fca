"""Flow pre-training of the encoder: the role MaskFlownet's weights play for the paper's model.

The paper's encoder starts from MaskFlownet trained on optical flow (FlyingChairs, then KITTI
flow); XVO then learns pose on top of features that already match pixels between frames.
Trained from scratch on six pose numbers a pair, the flow encoder does not learn to match
within a CPU budget (it regresses the mean step). This module trains the encoder on dense
optical flow first, with the synthetic world's exact flow as the label (it plays
FlyingChairs' role):

    loss = EPE(stage-1 flow) + EPE(stage-1 flow + stage-2 residual) + mean over coarse levels of EPE

both at the encoder's 1/4 grid, in pixels of that grid, over the pixels whose flow is valid
(visible in both frames). The data is rendered by the command itself: procedural drives of
the kitti, nuscenes and argoverse2 presets (three cameras, day / dusk / night, weather), with
the paper's crop augmentation (other fields of view) and mirrored flips.

``xvo pretrain-encoder --out FILE`` writes the encoder weights (safetensors, ``encoder.*``
names, + a JSON sidecar with the config, data and final EPE). The ``small`` weights shipped in
``xvo/weights/`` are the output of ``xvo pretrain-encoder --preset small`` with its defaults;
``init_encoder: builtin`` in a training config starts from them.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from ..errors import InputError
from .config import PretrainConfig  # torch-free, so `xvo --help` does not import torch

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
BUILTIN = {"small": "small-flow-encoder.safetensors"}

# Procedural drives of three camera presets (scale: ~100-pixel-high frames, the small model's
# input). Not ``youtube``: at its frame rate and speeds a tenth of its pixels move more than 40
# pixels of the 1/4 grid between frames, beyond what the 1/4-resolution encoder can match.
PRETRAIN_PRESETS = (("kitti", 0.26), ("nuscenes", 0.12), ("argoverse2", 0.1))


def builtin_encoder_path(model_config) -> Path:
    """The shipped flow-pretrained encoder for ``model_config``'s encoder (an error if none fits)."""
    from ..model.config import model_config as preset

    def key(enc) -> dict:  # a one-stage encoder loads the first stage of a two-stage file
        return {k: v for k, v in dataclasses.asdict(enc).items() if k != "stages"}

    for name, file in BUILTIN.items():
        if key(preset(name).encoder) == key(model_config.encoder):
            path = WEIGHTS_DIR / file
            if not path.is_file():
                raise InputError(f"the built-in {name} encoder weights are missing from the installation; "
                                 f"recreate them with `xvo pretrain-encoder --preset {name} --out {path}`", path)
            return path
    raise InputError(f"init_encoder: builtin: no shipped encoder matches model {model_config.name!r}'s encoder "
                     f"(shipped: {', '.join(BUILTIN)}); train one with `xvo pretrain-encoder`")


def load_encoder(model, path: str | Path) -> None:
    """Load ``encoder.*`` tensors of ``path`` into ``model.encoder`` (strict: names and shapes)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise InputError("encoder weights not found (write them with `xvo pretrain-encoder`)", path)
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise InputError(f"not a readable safetensors file: {e}", path) from None
    enc = {k[len("encoder."):]: v for k, v in tensors.items() if k.startswith("encoder.")}
    own = model.encoder.state_dict()
    # A two-stage model may start from a one-stage file: its stage 2 keeps its initialisation.
    one_stage_file = not any(k.startswith("stage2.") for k in enc)
    fresh = {k for k in own if k.startswith("stage2.")} if one_stage_file else set()
    missing = sorted(set(own) - set(enc) - fresh)
    bad = sorted(k for k in own if k in enc and tuple(enc[k].shape) != tuple(own[k].shape))
    if missing or bad:
        detail = (f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}; " if missing else "") + \
                 (f"shape differs {bad[:5]}" if bad else "")
        raise InputError(f"encoder weights do not fit this model's encoder: {detail}", path)
    # A one-stage encoder takes the first stage of a two-stage file; nothing else is left out.
    model.encoder.load_state_dict({k: v for k, v in enc.items() if k in own}, strict=not fresh)


def flow_outputs(encoder, pair: torch.Tensor, level_flows: list[torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 6, H, W) -> stage-1 flow and stage-1 + stage-2 flow, each (B, 2, H/4, W/4).

    The encoder map ends with [..., stage-2 residual flow, stage-1 flow] (2 channels each); a
    one-stage encoder has the stage-1 flow only (returned twice). ``level_flows`` receives the
    coarser levels' flows (see :meth:`~xvo.model.encoder.Stage1.forward`)."""
    m = encoder(pair, level_flows)
    s1 = m[:, -2:]
    return (s1, s1) if encoder.stages == 1 else (s1, s1 + m[:, -4:-2])


def _epe(flow: torch.Tensor, label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    err = (flow - label).pow(2).sum(1).add(1e-6).sqrt()
    v = valid.to(err.dtype)
    return (err * v).sum() / v.sum().clamp_min(1.0)


def pyramid_epe(flows: list[torch.Tensor], label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean EPE of coarse levels' flows (B, 2, h_l, w_l) against the 1/4 label (B, 2, h, w).

    The label is averaged over the valid pixels of each coarse cell and rescaled to that
    level's pixels (PWC-Net's multi-scale loss, each level in its own pixels): without it the
    coarse levels learn only through the fine one, and the coarse-to-fine search starts from
    noise."""
    v = valid[:, None].to(label.dtype)
    total = label.new_zeros(())
    for f in flows:
        size = tuple(f.shape[-2:])
        vs = F.adaptive_avg_pool2d(v, size)
        lab = F.adaptive_avg_pool2d(label * v, size) / vs.clamp_min(1e-6)
        scale = torch.tensor([size[1] / label.shape[-1], size[0] / label.shape[-2]], dtype=label.dtype,
                             device=label.device).view(1, 2, 1, 1)
        total = total + _epe(f, lab * scale, vs[:, 0] > 0.5)
    return total / max(1, len(flows))


def render_pretrain_data(cfg: PretrainConfig, progress: bool = True) -> list[str]:
    from ..synth.jobs import procedural_jobs, render_jobs

    names = []
    for k, (preset, scale) in enumerate(PRETRAIN_PRESETS):
        jobs = procedural_jobs(f"{preset}-", cfg.sequences_per_preset, cfg.frames, cfg.seed * 100 + k, preset)
        names += render_jobs(jobs, Path(cfg.data) / preset, scale, workers=cfg.workers, progress=progress)
    return names


def _fit_flow(cfg: PretrainConfig, encoder: torch.nn.Module, loader, progress: bool) -> tuple[int, list[tuple]]:
    """The pre-training loop (AdamW, one-cycle schedule) for ``cfg.steps`` or ``cfg.time_budget_s``;
    returns the steps taken and each step's (stage-1 EPE, EPE, zero-flow EPE)."""
    from tqdm import tqdm

    from .targets import model_input

    opt = torch.optim.AdamW(encoder.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.15)
    bar = tqdm(total=cfg.steps, unit="step", desc="flow pre-training", disable=not progress)
    step, epoch, hist = 0, 0, []
    t_train = time.perf_counter()
    while step < cfg.steps:
        loader.sampler.set_epoch(epoch)
        for batch in loader:
            x = model_input(batch)
            y = batch["flow"].float()
            v = batch["flow_mask"] & batch["flow_valid"][:, None, None]
            coarse: list[torch.Tensor] = []
            f1, f2 = flow_outputs(encoder, x, coarse)
            e1, e2 = _epe(f1, y, v), _epe(f2, y, v)
            loss = e1 + e2 + cfg.coarse_weight * pyramid_epe(coarse[:-1], y, v)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(encoder.parameters(), 10.0)
            opt.step()
            sched.step()
            step += 1
            zero = _epe(torch.zeros_like(y), y, v)
            hist.append((float(e1.detach()), float(e2.detach()), float(zero)))
            bar.update(1)
            bar.set_postfix(epe=f"{float(e2):.3f}", zero=f"{float(zero):.3f}")
            done = step >= cfg.steps or (cfg.time_budget_s is not None
                                         and time.perf_counter() - t_train >= cfg.time_budget_s)
            if done:
                break
        epoch += 1
        if cfg.time_budget_s is not None and time.perf_counter() - t_train >= cfg.time_budget_s:
            break
    bar.close()
    return step, hist


def pretrain_encoder(cfg: PretrainConfig, progress: bool = True) -> dict[str, Any]:
    """Render (or reuse) the flow data, train the encoder on flow, write ``cfg.out``; returns the summary."""
    from safetensors.torch import save_file

    from ..data.augment import AugmentConfig
    from ..data.dataset import ConcatPairs, SequenceDataset, make_loader
    from ..fileio import atomic_path, write_text_atomic
    from ..model import model_config

    mcfg = model_config(cfg.preset)
    if mcfg.encoder.variant == "maskflownet":  # its map holds MaskFlownet-unit (dy, dx) flows
        raise InputError(f"preset {cfg.preset!r} uses the released MaskFlownet encoder: start it from MaskFlownet's "
                         "own weights (`xvo import maskflownet`), not from flow pre-training")
    t0 = time.perf_counter()
    render_pretrain_data(cfg, progress)
    t_data = time.perf_counter() - t0
    torch.manual_seed(cfg.seed)
    # The stages the preset uses (the paper's MaskFlownet: two; ``small``: one, 30 % cheaper).
    from ..model.encoder import FlowEncoder

    encoder = FlowEncoder(mcfg.encoder)
    aug = AugmentConfig(crop_prob=0.7, crop_min=0.7, crop_max=1.0, flip_prob=0.5)
    parts = [SequenceDataset(Path(cfg.data) / p, size=tuple(mcfg.input_size), augment=aug, audio_len=0,
                             labels=["flow"], label_size=mcfg.encoder_size, seed=cfg.seed, uint8_images=True)
             for p, _ in PRETRAIN_PRESETS]
    ds = ConcatPairs(parts)
    loader = make_loader(ds, cfg.batch_size, workers=cfg.workers, shuffle=True, seed=cfg.seed)
    t_train = time.perf_counter()
    step, hist = _fit_flow(cfg, encoder, loader, progress)
    tail = hist[-max(1, len(hist) // 10):]
    mean = [sum(h[k] for h in tail) / len(tail) for k in range(3)]
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"encoder.{k}": v.detach().contiguous() for k, v in encoder.state_dict().items()}
    summary = {"format": "xvo-encoder-1", "preset": cfg.preset, "encoder": dataclasses.asdict(mcfg.encoder),
               "config": dataclasses.asdict(cfg), "steps": step, "pairs": len(ds),
               "render_s": round(t_data, 1), "train_s": round(time.perf_counter() - t_train, 1),
               "epe_stage1": mean[0], "epe": mean[1], "epe_zero_flow": mean[2],
               "note": "EPE in pixels of the 1/4 grid, mean of the last 10 % of steps (training batches)"}
    with atomic_path(out) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "xvo-encoder-1", "preset": cfg.preset})
    out.chmod(0o644)
    write_text_atomic(out.with_suffix(".json"), json.dumps(summary, indent=2) + "\n")
    return summary


__all__ = ["BUILTIN", "PretrainConfig", "builtin_encoder_path", "flow_outputs", "load_encoder", "pretrain_encoder"]
