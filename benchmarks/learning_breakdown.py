"""Where does a learning-benchmark model's error come from? Per held-out drive and per speed.

    .venv/bin/python benchmarks/learning_breakdown.py out/bench-learning/runs/xvo-b16-600-zen3-split
    .venv/bin/python benchmarks/learning_breakdown.py RUN [RUN ...] --train-sample 12

For each trained run (a folder of ``benchmarks/learning.py`` with ``model.safetensors``): per
held-out drive, the per-pair translation, step-length and yaw errors with the drive's true and
predicted step length (mean +- std, the mean bias, and their correlation); then the translation
error and bias of all held-out pairs binned by their true step length (stops, slow, cruising,
fast); the same over a fixed random sample of training drives (how much is generalisation);
and what the model reads into pairs that hold no motion (``--probe DRIVE:FRAME``, default a
stop of the slow nuScenes drive and a cruising frame of three others): the predicted step
length for the real pair (frame, frame + 1), for the frame twice, for the frame and a noisy copy
(Gaussian sigma 2 grey levels), and for the frame and a 3 % brighter copy. A model that reads
motion from the pixels predicts ~0 m for the last three. With ``--worlds N``, the world probe:
N training drives (moving ones, evenly spread over speed) driven again through worlds the
model has never seen (a fresh world seed) and through the world of another training drive of
very different speed (the slowest paired with the fastest): seen world against new world is
how much of the model's accuracy is memorised scenery, and the partner's world shows whether a
world's appearance carries its drive's speed (a shortcut: a slow drive read faster in a fast
drive's world). With ``--traffic F [F ...]``, the traffic probe: every held-out drive again in
its own world along its own trajectory with F times the moving traffic (vehicles and
pedestrians; 0: only the car ahead and people on zebra crossings): how much of a drive's error
is other road users' motion read as the camera's. With ``--held-worlds K``, every held-out
drive along its own trajectory through K worlds no drive of the benchmark has: whether a
drive's error belongs to its trajectory (its speeds and turns) or to the scenery along it.
Written to ``<run>/breakdown.json`` and printed. Needs the benchmark's rendered data (the
probes render their drives once into ``<data>/world-probe`` and ``<data>/held-out-probe``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PROBES = ("h_n703:160", "h_k09:100", "h_n741:100", "h_n802:100")  # (drive:frame): a stop, and cruising
BINS = ((0.0, 0.1), (0.1, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 10.0))  # true step length (m)


def drive_figures(pred_rel: np.ndarray, gt_rel: np.ndarray) -> dict:
    """Pair errors of one drive plus its true / predicted step length, bias and correlation."""
    from xvo.eval.pairs import pair_errors

    lp, lg = (np.linalg.norm(x[:, :3, 3], axis=1) for x in (pred_rel, gt_rel))
    corr = float(np.corrcoef(lp, lg)[0, 1]) if lg.std() > 1e-9 and lp.std() > 1e-9 else None
    return {**pair_errors(pred_rel, gt_rel), "gt_step": float(lg.mean()), "gt_step_std": float(lg.std()),
            "pred_step": float(lp.mean()), "pred_step_std": float(lp.std()), "bias": float((lp - lg).mean()),
            "corr": corr}


def speed_bins(pred_rel: np.ndarray, gt_rel: np.ndarray) -> list[dict]:
    """Translation error and step-length bias of the pairs in each true-step-length bin."""
    lp, lg = (np.linalg.norm(x[:, :3, 3], axis=1) for x in (pred_rel, gt_rel))
    err = np.linalg.norm(pred_rel[:, :3, 3] - gt_rel[:, :3, 3], axis=1)
    out = []
    for lo, hi in BINS:
        s = (lg >= lo) & (lg < hi)
        if s.any():
            out.append({"from_m": lo, "to_m": hi, "pairs": int(s.sum()), "trans_err": float(err[s].mean()),
                        "bias": float((lp - lg)[s].mean())})
    return out


def still_pairs(model, root: Path, probes: list[str]) -> dict[str, dict[str, float]]:
    """Predicted step length (m) of pairs that hold no motion, per ``drive:frame`` of ``root``."""
    from xvo.infer import predict_frames, sequence_frames
    from xvo.layout import read_image

    rng = np.random.default_rng(0)
    out = {}
    for probe in probes:
        drive, frame = probe.rsplit(":", 1)
        files, _ = sequence_frames(root, drive)
        k = int(frame)
        if not 0 <= k < len(files) - 1:
            raise SystemExit(f"error: --probe {probe}: drive {drive} has frames 0-{len(files) - 1}")
        a, b = read_image(files[k]), read_image(files[k + 1])
        noisy = np.clip(a + rng.normal(0.0, 2.0, a.shape), 0, 255).astype(np.uint8)
        brighter = np.clip(a * 1.03, 0, 255).astype(np.uint8)
        pairs = {"real pair": (a, b), "same frame": (a, a), "noisy copy": (a, noisy), "3 % brighter": (a, brighter)}
        out[probe] = {name: float(np.linalg.norm(predict_frames(model, list(p), batch_size=1).relative[0, :3, 3]))
                      for name, p in pairs.items()}
    return out


def predict_drive(model, root: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, true) (N-1, 4, 4) relative poses of one rendered drive."""
    from xvo.geometry import relative_poses
    from xvo.infer import predict_sequence
    from xvo.layout import read_sequence

    return (predict_sequence(model, root, name, batch_size=32).relative,
            relative_poses(read_sequence(root, name).poses))


def mean_step(poses: np.ndarray) -> float:
    """Mean step length (m) of (N, 4, 4) camera-to-world poses."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).mean())


def world_probe_jobs(count: int) -> tuple[list, list[tuple[str, str, str]]]:
    """Jobs to render and (seen-world name, new-world name, partner-world name) per probed drive.

    ``count`` moving training drives (mean step >= 0.1 m) evenly spread over their speed ranks; the
    i-th slowest is paired with the i-th fastest for the partner's world."""
    from learning import recipe

    from xvo.synth.generate import sequence_seed
    from xvo.synth.jobs import SequenceJob

    train, _, _ = recipe()
    speed = np.array([mean_step(j.trajectory) for j in train])
    moving = [i for i in np.argsort(speed, kind="stable") if speed[i] >= 0.1]
    picked = [moving[k] for k in np.linspace(0, len(moving) - 1, min(count, len(moving))).round().astype(int)]
    jobs, triples = [], []
    for rank, i in enumerate(picked):
        partner = train[picked[len(picked) - 1 - rank]]
        drive = train[i]
        new, other = f"{drive.name}_new_world", f"{drive.name}_world_of_{partner.name}"
        jobs += [SequenceJob(new, drive.preset, None, sequence_seed(4242, int(i)), drive.trajectory),
                 SequenceJob(other, drive.preset, None, partner.seed, drive.trajectory)]
        triples.append((drive.name, new, other))
    return jobs, triples


def world_probe(model, data: Path, count: int, workers: int = 2) -> dict:
    """Translation error and step-length bias of the probed drives in their own (seen) world, in
    a new world and in the world of a drive of very different speed; split into the slower and
    the faster half of the drives."""
    from learning import SCALE  # benchmarks/learning.py, beside this script

    from xvo.synth.jobs import render_jobs

    jobs, triples = world_probe_jobs(count)
    probe_root = data / "world-probe"
    render_jobs(jobs, probe_root, SCALE, workers=workers, progress=False)
    worlds = ("seen world", "new world", "partner's world")
    rows = {w: [] for w in worlds}
    for names in triples:
        for world, root, name in zip(worlds, (data / "train", probe_root, probe_root), names, strict=True):
            rows[world].append(drive_figures(*predict_drive(model, root, name)))
    half = len(triples) // 2
    out = {}
    for world, figs in rows.items():
        for part, sel in (("slower half", figs[:half]), ("faster half", figs[half:])):
            out[f"{world}, {part}"] = {"drives": len(sel), "gt_step": float(np.mean([f["gt_step"] for f in sel])),
                                       "trans_err": float(np.mean([f["trans_err"] for f in sel])),
                                       "bias": float(np.mean([f["bias"] for f in sel]))}
    return out


def held_out_probe_jobs(traffic: list[float], worlds: int) -> list:
    """The held-out drives again along their own trajectories: in their own worlds with each of
    ``traffic`` times the moving traffic (``<drive>_traffic<F>``), and through ``worlds`` worlds no
    drive of the benchmark has (``<drive>_world<k>``)."""
    from learning import recipe

    from xvo.synth.generate import sequence_seed
    from xvo.synth.jobs import SequenceJob

    _, held, _ = recipe()
    jobs = [SequenceJob(f"{j.name}_traffic{f:g}", j.preset, j.frames, j.seed, j.trajectory, j.focal_scale, float(f))
            for f in traffic for j in held]
    jobs += [SequenceJob(f"{j.name}_world{k}", j.preset, j.frames, sequence_seed(5151, k * len(held) + i),
                         j.trajectory, j.focal_scale) for k in range(worlds) for i, j in enumerate(held)]
    return jobs


def held_out_probe(model, data: Path, held: dict[str, dict], traffic: list[float], worlds: int,
                   workers: int = 2) -> dict:
    """Translation error and step-length bias (m) of every held-out drive as it is (``held``: its
    :func:`drive_figures`; ``x1`` in ``traffic``, ``own`` in ``worlds``), with other amounts of
    traffic, and through new worlds."""
    from learning import SCALE

    from xvo.synth.jobs import render_jobs

    jobs = held_out_probe_jobs(traffic, worlds)
    probe_root = data / "held-out-probe"
    render_jobs(jobs, probe_root, SCALE, workers=workers, progress=False)

    def short(f: dict) -> dict:
        return {"trans_err": f["trans_err"], "bias": f["bias"]}

    def figures(root: Path, name: str) -> dict:
        return short(drive_figures(*predict_drive(model, root, name)))

    own = {n: short(f) for n, f in held.items()}
    out: dict[str, dict] = {}
    if traffic:
        out["traffic"] = {d: {"1": f} for d, f in own.items()}
        for j in jobs[: len(traffic) * len(own)]:
            out["traffic"][j.name.rsplit("_traffic", 1)[0]][f"{j.traffic_scale:g}"] = figures(probe_root, j.name)
        for d in out["traffic"]:
            out["traffic"][d] = dict(sorted(out["traffic"][d].items(), key=lambda kv: float(kv[0])))
    if worlds:
        out["worlds"] = {d: {"own": f, "new": []} for d, f in own.items()}
        for j in jobs[len(traffic) * len(own):]:
            out["worlds"][j.name.rsplit("_world", 1)[0]]["new"].append(figures(probe_root, j.name))
        for w in out["worlds"].values():
            w["new_mean"] = {k: float(np.mean([f[k] for f in w["new"]])) for k in ("trans_err", "bias")}
    return out


def breakdown(run: Path, data: Path, train_sample: int, probes: tuple[str, ...] = PROBES, worlds: int = 0,
              traffic: list[float] | None = None, held_worlds: int = 0) -> dict:
    from xvo.layout import list_sequences
    from xvo.model import load_model

    model = load_model(run / "model.safetensors").eval()

    def predict(root: Path, names: list[str]) -> tuple[dict, np.ndarray, np.ndarray]:
        per, P, G = {}, [], []
        for n in names:
            p, g = predict_drive(model, root, n)
            per[n] = drive_figures(p, g)
            P.append(p)
            G.append(g)
        return per, np.concatenate(P), np.concatenate(G)

    held, P, G = predict(data / "held-out", list_sequences(data / "held-out"))
    res = {"run": str(run), "held_out": held, "held_out_all": drive_figures(P, G), "held_out_bins": speed_bins(P, G),
           "still_pairs": still_pairs(model, data / "held-out", list(probes))}
    names = list_sequences(data / "train")
    if train_sample:
        sample = sorted(np.random.default_rng(0).choice(names, min(train_sample, len(names)), replace=False).tolist())
        train, TP, TG = predict(data / "train", sample)
        res.update(train_sample=train, train_all=drive_figures(TP, TG), train_bins=speed_bins(TP, TG))
    if worlds:
        res["world_probe"] = world_probe(model, data, worlds)
    if traffic or held_worlds:
        res["held_out_probe"] = held_out_probe(model, data, held, list(traffic or []), held_worlds)
    return res


def print_breakdown(res: dict) -> None:
    print(f"== {res['run']}")
    for part in [p for p in ("held_out", "train_sample") if p in res]:
        for name, f in res[part].items():
            corr = "-" if f["corr"] is None else f"{f['corr']:.2f}"
            print(f"  {name:12s} trans {f['trans_err']:.3f} m  step {100 * f['step_err']:5.1f} %  yaw {f['yaw_err']:.3f} deg"
                  f"  true step {f['gt_step']:.2f} +- {f['gt_step_std']:.2f}  predicted {f['pred_step']:.2f} +- "
                  f"{f['pred_step_std']:.2f}  bias {f['bias']:+.3f}  corr {corr}")
        tag = "held_out_all" if part == "held_out" else "train_all"
        a = res[tag]
        print(f"  {'ALL ' + part:12s} trans {a['trans_err']:.3f} m  step {100 * a['step_err']:5.1f} %  yaw {a['yaw_err']:.3f} deg")
        for b in res["held_out_bins" if part == "held_out" else "train_bins"]:
            print(f"    true step [{b['from_m']:.1f}, {b['to_m']:.1f}) m: {b['pairs']:4d} pairs, trans {b['trans_err']:.3f} m,"
                  f" bias {b['bias']:+.3f} m")


def print_still_pairs(res: dict) -> None:
    print("  predicted step (m) of pairs without motion:")
    for probe, f in res.get("still_pairs", {}).items():
        print(f"    {probe:12s} " + "  ".join(f"{name} {v:.2f}" for name, v in f.items()))


def print_world_probe(res: dict) -> None:
    if "world_probe" not in res:
        return
    print("  world probe (the same training trajectories through other worlds):")
    for name, f in res["world_probe"].items():
        print(f"    {name:30s} {f['drives']:3d} drives, true step {f['gt_step']:.2f} m: trans {f['trans_err']:.3f} m,"
              f" bias {f['bias']:+.3f} m")


def print_held_out_probe(res: dict) -> None:
    probe = res.get("held_out_probe", {})
    if "traffic" in probe:
        print("  traffic probe (each held-out drive in its own world with F times the moving traffic):")
        for drive, by_scale in probe["traffic"].items():
            print(f"    {drive:10s} " + "  ".join(f"x{s}: trans {f['trans_err']:.3f} m, bias {f['bias']:+.3f}"
                                                   for s, f in by_scale.items()))
    if "worlds" in probe:
        print("  held-out world probe (each held-out drive along its own trajectory through new worlds):")
        for drive, w in probe["worlds"].items():
            new = ", ".join(f"{f['trans_err']:.3f}" for f in w["new"])
            print(f"    {drive:10s} own world trans {w['own']['trans_err']:.3f} m, bias {w['own']['bias']:+.3f};"
                  f" new worlds {new} m (mean {w['new_mean']['trans_err']:.3f}, bias {w['new_mean']['bias']:+.3f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders of benchmarks/learning.py")
    ap.add_argument("--data", type=Path, default=REPO / "out" / "bench-learning" / "data")
    ap.add_argument("--train-sample", type=int, default=12, help="training drives to predict (default 12; 0: none)")
    ap.add_argument("--probe", nargs="+", default=list(PROBES), metavar="DRIVE:FRAME",
                    help="held-out frames whose motion-free pairs are probed (default: %(default)s)")
    ap.add_argument("--worlds", type=int, default=0, metavar="N",
                    help="world probe over N moving training drives (renders 2 N drives once; default 0: off)")
    ap.add_argument("--traffic", nargs="+", type=float, default=[], metavar="F",
                    help="traffic probe: the held-out drives again with F times the moving traffic (e.g. 0 3)")
    ap.add_argument("--held-worlds", type=int, default=0, metavar="K",
                    help="held-out world probe: every held-out drive through K new worlds (default 0: off)")
    args = ap.parse_args(argv)
    if args.held_worlds < 0:
        ap.error("--held-worlds must be >= 0")
    if any(not 0.0 <= f <= 10.0 or f == 1.0 for f in args.traffic):
        ap.error("--traffic scales must be in [0, 10] and not 1 (1 is the held-out drive itself)")
    if args.train_sample < 0:
        ap.error("--train-sample must be >= 0")
    if args.worlds < 0 or args.worlds == 1:
        ap.error("--worlds must be 0 (off) or at least 2 (a slower and a faster half)")
    for d in (args.data / "held-out", args.data / "train"):
        if not d.is_dir():
            print(f"error: {d} is missing: render the benchmark's data first (benchmarks/learning.py --render-only)",
                  file=sys.stderr)
            return 2
    for run in args.runs:
        if not (run / "model.safetensors").is_file():
            print(f"error: {run / 'model.safetensors'} is missing: not a finished benchmark run", file=sys.stderr)
            return 2
    import torch

    torch.set_num_threads(1)
    from xvo.fileio import write_json_atomic as write_json

    for run in args.runs:
        res = breakdown(run, args.data, args.train_sample, args.probe, args.worlds, args.traffic, args.held_worlds)
        write_json(run / "breakdown.json", res)
        print_breakdown(res)
        print_still_pairs(res)
        print_world_probe(res)
        print_held_out_probe(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
