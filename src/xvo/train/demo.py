"""``xvo demo``: the whole pipeline in miniature on a fixed synthetic recipe, with a verdict.

It renders procedural drives, trains the plain-CNN peer (or XVO ``small``) on them, predicts a
held-out drive and compares every per-pair error with the constant-motion baseline: a model that
ignores its input predicts one motion for every pair, and the best such model is the training
set's mean step (:mod:`xvo.eval.pairs`). Where a real clip with ground truth is at hand, its
figures are printed under the synthetic ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..eval.pairs import constant_prediction, pair_errors
from ..fileio import write_json_atomic
from ..geometry import integrate_relative, relative_poses
from ..synth.jobs import procedural_jobs, render_jobs


def ratio_verdict(model: dict[str, float], baseline: dict[str, float]) -> str:
    """One line comparing a model's per-pair errors with the constant baseline's."""
    parts = []
    for k, unit in (("trans_err", "m"), ("step_err", ""), ("yaw_err", "deg")):
        m, b = model[k], baseline[k]
        fmt = (lambda v: f"{100 * v:.1f} %") if k == "step_err" else (lambda v, u=unit: f"{v:.3f} {u}")
        parts.append(f"{k} {fmt(m)} vs {fmt(b)} ({m / b:.2f}x)" if b > 0 else f"{k} {fmt(m)}")
    return "; ".join(parts)


@dataclass
class DemoConfig:
    """``xvo demo``: procedural drives (speed changing within and between them) of the kitti
    preset, a pose network trained on them for a fixed time, one long held-out drive.
    ``quick()`` is the CI-sized variant (48 short drives, 500 steps at 64 x 112).

    The default model is the ``plain-cnn`` peer: on this CPU budget it is the most accurate on
    held-out drives; ``model="small"`` trains the XVO ``small`` teacher from the shipped
    flow-pretrained encoder, which matches the peer in translation at the same budget and is
    behind it in yaw (docs/benchmarks.md, "Learning benchmark")."""

    out: str = "out/demo"
    train_sequences: int = 64
    frames: int = 40
    test_frames: int = 320
    """Frames of the held-out drive: long enough (over 100 m) for t_rel / r_rel."""
    scale: float = 0.26
    budget_s: float | None = 600.0
    """Training seconds (None: ``steps`` decides)."""
    steps: int | None = None
    """Training steps (the quick variant: the same work on any machine, so CI is deterministic)."""
    batch_size: int = 32
    lr: float = 2e-3
    crop_prob: float = 0.7
    """Probability of the paper's random-crop augmentation (simulated intrinsics)."""
    model: str = "plain-cnn"
    input_size: tuple[int, int] | None = None
    """Network input (rows, cols); None: the preset's (96 x 160)."""
    model_overrides: list[str] = field(default_factory=list)
    """More ``key=value`` model overrides (the quick variant: a half-width CNN)."""
    seed: int = 0
    device: str = "auto"
    workers: int = 2
    real_clip: str | None = None
    """A real clip to predict as well: a folder of frames (10 fps) whose ground truth is ``real_gt``.
    None: the real KITTI 07 frames of ``../shared/data`` when that folder is there (:func:`find_real_clip`)."""
    real_gt: str | None = None
    """The clip's ground-truth trajectory (KITTI or TUM file; its first poses are the clip's)."""

    @classmethod
    def quick(cls, **kw) -> DemoConfig:
        # 64 x 112 input and a half-width CNN (a quarter of the work per step) so 500 steps fit
        # the CI budget; 48 short drives (more speeds and turns) matter more than resolution
        # here (docs/benchmarks.md)
        return cls(**{"train_sequences": 48, "frames": 24, "test_frames": 100, "scale": 0.2, "budget_s": None,
                      "steps": 500, "input_size": (64, 112), "model_overrides": ["cnn.channels=[16,32,64,128]"], **kw})


def train_config_for(cfg: DemoConfig, root: Path, seqs: list[str], run: Path):
    """The teacher recipe of the demo and the learning benchmark (AdamW, cosine, standardised
    targets, flow-pretrained encoder with its first stage fixed and its second at 0.3x the
    learning rate, crops and mirrored flips)."""
    from ..data.augment import AugmentConfig
    from .config import OptimConfig, SplitConfig, TrainConfig

    xvo = cfg.model != "plain-cnn"
    return TrainConfig(
        name=f"demo-{cfg.model}", out=str(run), model=cfg.model, data=[SplitConfig(root=str(root), seqs=seqs)],
        model_overrides=([f"input_size=[{cfg.input_size[0]},{cfg.input_size[1]}]"] if cfg.input_size else [])
        + cfg.model_overrides,
        init_encoder="builtin" if xvo else None, freeze=["encoder.stage1"] if xvo else [],
        augment=AugmentConfig(crop_prob=cfg.crop_prob, crop_min=0.7, crop_max=1.0, flip_prob=0.5),
        optim=OptimConfig(name="adamw", lr=cfg.lr, schedule="cosine", warmup_steps=30, grad_clip=5.0,
                          weight_decay=1e-4, encoder_lr_scale=0.3 if xvo else 1.0),
        epochs=100_000, time_budget_s=cfg.budget_s, max_steps=cfg.steps, batch_size=cfg.batch_size, workers=cfg.workers,
        seed=cfg.seed, device=cfg.device, log_every=10, ckpt_every=100, unc_start_step=100)


REAL_KITTI07 = ("real/kitti07/image_0", "trajectories/kitti/07.txt")
"""Where the real KITTI 07 frames and their ground truth lie below a ``shared/data`` folder."""


def find_real_clip(cfg: DemoConfig) -> tuple[Path, Path] | None:
    """(frame folder, ground truth) of the demo's real clip: the configured one, else the real
    KITTI 07 frames of ``../shared/data`` (beside the current folder) when present, else None."""
    from ..errors import InputError

    if cfg.real_clip or cfg.real_gt:
        if not (cfg.real_clip and cfg.real_gt):
            raise InputError("a real clip needs both its frames (--real-clip FOLDER) and its ground truth (--real-gt FILE)")
        return Path(cfg.real_clip), Path(cfg.real_gt)
    data = Path.cwd().parent / "shared" / "data"
    frames, gt = data / REAL_KITTI07[0], data / REAL_KITTI07[1]
    return (frames, gt) if frames.is_dir() and gt.is_file() else None


def real_clip_report(models: dict, folder: Path, gt_file: Path, train_rel: np.ndarray) -> dict:
    """{name: :func:`xvo.eval.pairs.real_clip_figures`} of each model on a real clip (metric, no
    alignment; the baseline is the training mean step)."""
    from ..errors import InputError
    from ..eval.pairs import real_clip_figures
    from ..infer import image_folder_frames, predict_frames, read_frames
    from ..trajectory import read_trajectory

    files = image_folder_frames(folder)
    gt = read_trajectory(gt_file).poses
    if len(gt) < len(files):
        raise InputError(f"the ground truth has {len(gt)} poses for the clip's {len(files)} frames", gt_file)
    gt_rel = relative_poses(gt[: len(files)])
    base = constant_prediction(train_rel, len(gt_rel))
    return {name: real_clip_figures(predict_frames(m, read_frames(files), batch_size=16).relative, gt_rel, base)
            for name, m in models.items()}


def _real_line(name: str, f: dict) -> str:
    return (f"  {name:22s} translation {f['trans_err']:.3f} m a pair ({f['trans_ratio']:.2f}x constant motion), "
            f"step length {100 * f['step_err']:.0f} % off, scale {f['scale']:.2f}, yaw {f['yaw_err']:.3f} deg "
            f"a pair ({f['yaw_ratio']:.2f}x predicting no rotation)")


def _render(cfg: DemoConfig, data: Path, say, progress: bool) -> tuple[list[str], str]:
    """Stage 1: the training drives and the held-out drive; returns their sequence names."""
    train_jobs = procedural_jobs("train", cfg.train_sequences, cfg.frames, cfg.seed)
    test_jobs = procedural_jobs("test", 1, cfg.test_frames, cfg.seed + 1)
    say(f"[1/4] rendering {len(train_jobs)} training drives of {cfg.frames} frames and one held-out drive "
        f"of {cfg.test_frames} frames into {data}")
    train_seqs = render_jobs(train_jobs, data, cfg.scale, workers=cfg.workers, progress=progress)
    (test_seq,) = render_jobs(test_jobs, data, cfg.scale, workers=1, progress=progress)
    return train_seqs, test_seq


def _train(cfg: DemoConfig, data: Path, train_seqs: list[str], out: Path, say, progress: bool):
    """Stage 2: the model trained on the training drives (resumable); returns the TrainResult."""
    from .trainer import train

    tcfg = train_config_for(cfg, data, train_seqs, out / "teacher")
    length = f"{cfg.budget_s:.0f} s" if cfg.budget_s else f"{cfg.steps} steps"
    say(f"[2/4] training the {cfg.model} model for {length} on {len(train_seqs)} drives "
        f"({'flow-pretrained encoder, ' if cfg.model != 'plain-cnn' else ''}resumable: rerun to continue)")
    trained = train(tcfg, progress=progress)
    if trained.health and trained.health.get("collapse"):
        say("      the health monitor flagged a collapse (see the warning above)")
    return trained


def _evaluate_held_out(out: Path, gt: np.ndarray, pred, test_seq: str, train_rel: np.ndarray) -> tuple:
    """Stage 4: metrics and plots of the held-out drive, and the per-pair errors of the model and of
    the constant baseline: (result, model errors, constant errors, constant trajectory metrics)."""
    from ..eval import evaluate_detailed
    from ..eval.plots import plot_evaluation
    from ..eval.report import write_metrics

    result = evaluate_detailed({test_seq: gt}, {test_seq: pred.poses}, align="none", protocol="xvo")
    write_metrics(out / "eval", result.metrics)
    plot_evaluation(out / "eval", result)
    gt_rel = relative_poses(gt)
    const = constant_prediction(train_rel, len(gt_rel))
    model_err, const_err = pair_errors(pred.relative, gt_rel), pair_errors(const, gt_rel)
    const_metrics = evaluate_detailed({test_seq: gt}, {test_seq: integrate_relative(const)}, align="none",
                                      protocol="xvo").metrics["mean"]
    return result, model_err, const_err, const_metrics


def _say_results(say, summary: dict, clip, test_seq: str, paths: dict, out: Path) -> None:
    say(f"held-out drive {test_seq}, {summary['test_pairs']} pairs: "
        f"{ratio_verdict(summary['model'], summary['constant'])}")
    if clip is not None:
        say(f"real frames {clip[0]} (metric, no alignment):")
        for name, f in summary["real"]["models"].items():
            say(_real_line(name, f))
    else:
        say("real frames: none found (../shared/data/real/kitti07 is absent; name a clip with --real-clip and --real-gt)")
    say(f"VERDICT: {summary['verdict']}")
    say("times: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in summary["times"].items()))
    say(f"trajectory {paths['kitti']}, uncertainty {paths['uncertainty']}, plots {paths['plot']} and {out / 'eval'}")


def _verdict(model_err: dict, const_err: dict) -> tuple[bool, str]:
    """Whether the model reads motion (per-pair translation error under half the constant
    baseline's, yaw error under 0.4 of it), and the sentence that says so."""
    reads = model_err["trans_err"] < 0.5 * const_err["trans_err"] and model_err["yaw_err"] < 0.4 * const_err["yaw_err"]
    return bool(reads), ("the model reads motion from the pixels: per-pair error below half of the constant-motion "
                         "baseline's" if reads else
                         "the model is NOT clearly better than predicting the mean step for every pair")


def _real_clip_summary(cfg: DemoConfig, clip: tuple[Path, Path], model, train_rel: np.ndarray) -> dict:
    """The real clip's figures with the demo's model and, where it is installed, the shipped one."""
    from ..device import resolve_device
    from ..model import load_model
    from ..model.default import default_model_path

    models = {f"demo {cfg.model}": model}
    if default_model_path().is_file():
        models["shipped default model"] = load_model().to(resolve_device(cfg.device)).eval()
    return {"frames": str(clip[0]), "gt": str(clip[1]), "models": real_clip_report(models, clip[0], clip[1], train_rel)}


def run_demo(cfg: DemoConfig, say=print, progress: bool = True) -> dict:
    """Render, train, predict the held-out drive, evaluate, compare with the constant baseline.

    Returns (and writes to ``<out>/verdict.json``) the figures and the verdict; ``progress=False``
    draws no progress bars (``say`` still reports the stages)."""
    import time

    from ..device import resolve_device
    from ..eval.report import format_table
    from ..infer import predict_sequence, write_prediction
    from ..layout import read_sequence
    from ..model import load_model

    out = Path(cfg.out)
    data = out / "data"
    clip = find_real_clip(cfg)  # a half-named clip fails here, before the long work
    times: dict[str, float] = {}
    t = time.perf_counter()
    train_seqs, test_seq = _render(cfg, data, say, progress)
    times["render_s"] = time.perf_counter() - t

    t = time.perf_counter()
    trained = _train(cfg, data, train_seqs, out, say, progress)
    times["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    say(f"[3/4] predicting held-out drive {test_seq}")
    model = load_model(trained.model_path).to(resolve_device(cfg.device)).eval()
    pred = predict_sequence(model, data, test_seq, progress=progress)
    gt = read_sequence(data, test_seq).poses
    paths = write_prediction(pred, out / "prediction", name=test_seq, gt=gt)
    times["predict_s"] = time.perf_counter() - t

    t = time.perf_counter()
    say("[4/4] evaluating against the ground truth (no alignment: metric scale)")
    train_rel = np.concatenate([relative_poses(read_sequence(data, s).poses) for s in train_seqs])
    result, model_err, const_err, const_metrics = _evaluate_held_out(out, gt, pred, test_seq, train_rel)
    times["evaluate_s"] = time.perf_counter() - t
    say(format_table(result.metrics))
    reads, verdict = _verdict(model_err, const_err)
    mean = result.metrics["mean"]
    summary = {
        "verdict": verdict, "reads_motion": reads,
        "model": {**model_err, "t_rel": mean.get("t_rel"), "r_rel": mean.get("r_rel"), "ate": mean.get("ate")},
        "constant": {**const_err, "t_rel": const_metrics.get("t_rel"), "r_rel": const_metrics.get("r_rel"),
                     "ate": const_metrics.get("ate")},
        "train_pairs": int(len(train_rel)), "test_pairs": int(len(gt) - 1), "steps": trained.steps,
        "collapsed": bool(trained.health and trained.health.get("collapse")), "times": times,
        "config": {k: v for k, v in vars(cfg).items()},
    }
    if clip is not None:
        t = time.perf_counter()
        summary["real"] = _real_clip_summary(cfg, clip, model, train_rel)
        times["real_s"] = time.perf_counter() - t
    write_json_atomic(out / "verdict.json", summary, allow_nan=False)
    _say_results(say, summary, clip, test_seq, paths, out)
    return summary


__all__ = ["DemoConfig", "find_real_clip", "ratio_verdict", "real_clip_report", "run_demo", "train_config_for"]
