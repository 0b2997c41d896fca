"""``xvo experiment recipe``: the XVO recipe as one resumable experiment (the paper's Table 4
in miniature).

The steps form a graph (:func:`plan`)::

    render:source  render:pool  render:target:<name> ...
    ingest:pool                               (real videos into the pool, with ``pool_real``)
    train:teacher:s<k>                        (source; or a copy of ``teacher_model``)  per seed k
    label:r1:s<k>                             (the teacher labels the pool; the labels are
                                               checked against the pool's hidden poses)
    train:<row>:s<k>                          (init from the teacher, source + pseudo-labels;
                                               a row with ``labels: none``: the source alone)
    eval:<row>:s<k>                           (every target, every real recording)
    report                                    (report.md, report.json, figures/)

with ``label:r<r>:s<k>`` and ``train:<row>@r<r>:s<k>`` for further rounds (``rounds``; the rows
of ``next_round_rows``). Each step writes into its own folder, atomically where it is one file,
and last a marker ``steps/<step>.json``; a rerun skips every marked step. A killed training resumes from its
checkpoint (the trainer's own resume), a killed labelling from its last labelled sequence, a
killed rendering from its last complete sequence. Steps whose inputs are there run in
parallel processes (``jobs``), one torch thread each.

Layout of ``out/``::

    recipe.yaml            the resolved grid (a rerun with other settings is refused)
    data/<domain>/         rendered domains (common layout); data/pool-gt/poses: hidden poses
    labels/r<r>/s<k>/filter, all   pool roots with the kept / every pseudo-label; check.npz
    runs/<row>[@r<r>]/s<k>/        training runs (the trainer's run folders)
    eval/<row>[@r<r>]/s<k>.json    per target: t_rel, r_rel, ATE, scale error, per-pair errors
    steps/<step>.json      done markers
    report.md, report.json, figures/
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fileio import read_json, write_json_atomic, write_text_atomic
from .recipe_config import DomainSpec, RecipeConfig, model_tag, real_frames
from .recipe_report import score, write_report

RESUME_MAY_DIFFER = ("seeds", "rows", "device", "workers", "render_workers", "label_batch", "eval_batch")
"""Grid keys a rerun may change: more seeds or rows add steps; the rest do not change results."""


@dataclass
class Step:
    name: str
    kind: str
    deps: list[str]
    args: dict


def plan(cfg: RecipeConfig, rows: list[str] | None = None) -> list[Step]:
    """Every step of the grid, dependencies first. ``rows``: only these rows (and the teacher)."""
    chosen = [r for r in cfg.rows if rows is None or r in rows or r == "teacher"]
    if rows is not None:
        unknown = sorted(set(rows) - set(cfg.rows))
        if unknown:
            raise InputError(f"--rows: unknown row(s) {unknown}; the grid's rows: {list(cfg.rows)}")
    students = [r for r in chosen if r != "teacher"]
    if cfg.rounds > 1 and cfg.next_teacher not in chosen:
        chosen.append(cfg.next_teacher)
        students.append(cfg.next_teacher)
    steps = [Step("render:source", "render", [], {"domain": "source"}),
             Step("render:pool", "render", [], {"domain": "pool"})]
    pool_ready = ["render:pool"]
    if cfg.pool_real.videos:
        steps.append(Step("ingest:pool", "ingest", ["render:pool"], {}))
        pool_ready.append("ingest:pool")
    steps += [Step(f"render:target:{t}", "render", [], {"domain": t}) for t in cfg.targets]
    targets = [s.name for s in steps if s.name.startswith("render:target:")]
    models = []
    for k in range(cfg.seeds):
        teacher = f"train:teacher:s{k}"
        steps.append(Step(teacher, "train", ["render:source"], {"row": "teacher", "seed": k, "round": 1}))
        models.append(("teacher", 1, k, teacher))
        prev = teacher
        for rnd in range(1, cfg.rounds + 1):
            label = f"label:r{rnd}:s{k}"
            steps.append(Step(label, "label", [prev, *pool_ready], {"seed": k, "round": rnd}))
            for row in cfg.rows_of_round(rnd, students):
                tag = model_tag(row, rnd)
                name = f"train:{tag}:s{k}"
                steps.append(Step(name, "train", [label, "render:source", prev],
                                  {"row": row, "seed": k, "round": rnd}))
                models.append((row, rnd, k, name))
            prev = f"train:{model_tag(cfg.next_teacher, rnd)}:s{k}"
    for row, rnd, k, train_step in models:
        steps.append(Step(f"eval:{model_tag(row, rnd)}:s{k}", "eval", [train_step, *targets],
                          {"row": row, "seed": k, "round": rnd}))
    steps.append(Step("report", "report", [s.name for s in steps if s.kind in ("eval", "label")] + ["render:source"], {}))
    return steps


# --------------------------------------------------------------------------- paths


class Paths:
    def __init__(self, out: str | Path):
        self.out = Path(out)

    def domain(self, name: str) -> Path:
        return self.out / "data" / name

    @property
    def pool_gt(self) -> Path:
        return self.out / "data" / "pool-gt"

    def labels(self, rnd: int, seed: int) -> Path:
        return self.out / "labels" / f"r{rnd}" / f"s{seed}"

    def run(self, row: str, rnd: int, seed: int) -> Path:
        return self.out / "runs" / model_tag(row, rnd) / f"s{seed}"

    def model(self, row: str, rnd: int, seed: int) -> Path:
        return self.run(row, rnd, seed) / "model.safetensors"

    def eval(self, row: str, rnd: int, seed: int) -> Path:
        return self.out / "eval" / model_tag(row, rnd) / f"s{seed}.json"

    def marker(self, step: str) -> Path:
        return self.out / "steps" / (step.replace(":", "_").replace("@", "-") + ".json")


# --------------------------------------------------------------------------- rendering


def domain_spec(cfg: RecipeConfig, name: str) -> DomainSpec:
    return cfg.source if name == "source" else cfg.pool if name == "pool" else cfg.targets[name]


def domain_jobs(cfg: RecipeConfig, name: str) -> list:
    """The sequences of one domain: procedural drives, or slices of real trajectory files."""
    from ..synth.generate import sequence_seed
    from ..synth.jobs import SequenceJob
    from ..trajectory import read_trajectory

    d = domain_spec(cfg, name)
    # a draw of its own: the plain worlds' jobs (texture [0, 0]) are those of a grid without the key
    texture = np.random.default_rng([d.seed, 2028]).uniform(*d.texture, d.sequences).tolist()
    if d.trajectories is None:
        return [SequenceJob(f"{i:03d}", d.preset, d.frames, sequence_seed(d.seed, i), None, d.focal_scale,
                            d.traffic_scale, d.crossings_per_km, texture[i])
                for i in range(d.sequences)]
    folder = cfg.data_path(d.trajectories)
    if not folder.is_dir():
        raise InputError(f"{name}: trajectories folder not found (set data_dir or the domain's trajectories)", folder)
    files = sorted(p for p in folder.glob("*.txt") if p.stem not in d.exclude)
    if d.regions or d.exclude_regions:
        regions = read_json(folder / "regions.json", "regions file (region -> file stems)", expect=dict)
        unknown = sorted(set(d.regions + d.exclude_regions) - set(regions))
        if unknown:
            raise InputError(f"{name}: unknown region(s) {unknown}; known: {sorted(regions)}", folder / "regions.json")
        keep = {s for r in d.regions for s in regions[r]} if d.regions else {p.stem for p in files}
        keep -= {s for r in d.exclude_regions for s in regions[r]}
        files = [p for p in files if p.stem in keep]
    poses = [(p, read_trajectory(p).poses) for p in files]
    poses = [(p, T) for p, T in poses if len(T) >= d.frames]
    if not poses:
        raise InputError(f"{name}: no trajectory file with at least {d.frames} poses", folder)
    rng = np.random.default_rng(d.seed)
    jobs = []
    for i in range(d.sequences):
        # evenly spread over the files; a file used again gets another slice
        p, T = poses[(i * len(poses)) // d.sequences] if d.sequences <= len(poses) else poses[i % len(poses)]
        start = int(rng.integers(0, len(T) - d.frames + 1))
        name = f"{p.stem}_{start:05d}"
        if any(j.name == name for j in jobs):  # the same slice drawn again: another world of its own
            name = f"{name}_{i:03d}"
        jobs.append(SequenceJob(name, d.preset, None, sequence_seed(d.seed, i),
                                T[start:start + d.frames], d.focal_scale, d.traffic_scale, d.crossings_per_km,
                                texture[i]))
    return jobs


def step_render(cfg: RecipeConfig, paths: Paths, domain: str, progress: bool) -> dict:
    from ..synth.jobs import render_jobs

    d = domain_spec(cfg, domain)
    root = paths.domain(domain)
    names = render_jobs(domain_jobs(cfg, domain), root, d.scale, workers=cfg.render_workers, progress=progress,
                        audio=d.audio)
    if domain == "pool":  # the pool is unlabelled video: its poses go where no dataset reads them
        hidden = paths.pool_gt / "poses"
        hidden.mkdir(parents=True, exist_ok=True)
        for n in names:
            src = root / "poses" / f"{n}.txt"
            if src.is_file():
                os.replace(src, hidden / f"{n}.txt")
        missing = [n for n in names if not (hidden / f"{n}.txt").is_file()]
        if missing:
            raise InputError(f"pool: hidden poses missing for {missing[:3]}; remove {root} to render it again", hidden)
    return {"sequences": names}


REAL_PREFIX = "real-"
"""Sequence names of the real pool videos start with it (no rendered drive's name does)."""


def step_ingest_pool(cfg: RecipeConfig, paths: Paths, progress: bool) -> dict:
    """Decode the real pool videos into the pool's root, beside the rendered drives."""
    from ..data.ingest import IngestOptions, ingest_video, sequence_names

    spec = cfg.pool_real
    options = IngestOptions(fps=spec.fps, max_side=spec.max_side)
    videos = [cfg.data_path(v) for v in spec.videos]
    # one at a time and resumable: a complete sequence of the same source is skipped
    results = [ingest_video(v, paths.domain("pool"), REAL_PREFIX + n, options)
               for v, n in zip(videos, sequence_names(videos), strict=True)]
    return {"sequences": [r.seq for r in results], "frames": {r.seq: r.frames for r in results},
            "silent_audio": sorted(r.seq for r in results if (r.meta or {}).get("audio_silent"))}


# --------------------------------------------------------------------------- training


def train_config(cfg: RecipeConfig, paths: Paths, row: str, seed: int, rnd: int):
    """The row's TrainConfig: its YAML from configs/, the grid's overrides, this recipe's data,
    init and run folder."""
    from ..config import apply_overrides, load_config
    from .config import SplitConfig, TrainConfig, experiment_path

    spec = cfg.rows[row]
    tcfg = load_config(TrainConfig, experiment_path(spec.config), cfg.row_overrides(row))
    sources = [SplitConfig(root=str(paths.domain("source")))]
    if row == "teacher":
        tcfg.data, tcfg.init = sources, None
    elif spec.labels == "none":  # more source training from the teacher: what the student gets without labels
        tcfg.data, tcfg.init = sources, str(paths.model("teacher", 1, seed))
    else:
        labels = paths.labels(rnd, seed) / ("all" if spec.labels == "all" else "filter")
        tcfg.data = sources + [SplitConfig(root=str(labels), pseudo=True)]
        prev = ("teacher", 1) if rnd == 1 else (cfg.next_teacher, rnd - 1)
        tcfg.init = str(paths.model(prev[0], prev[1], seed))
    tcfg.val = []
    tcfg = apply_overrides(tcfg, [f"seed={seed}", f"device={cfg.device}", f"workers={cfg.workers}"])
    tcfg.name, tcfg.out = f"{model_tag(row, rnd)}-s{seed}", str(paths.run(row, rnd, seed))
    return tcfg


def step_train(cfg: RecipeConfig, paths: Paths, row: str, seed: int, rnd: int, progress: bool) -> dict:
    from .trainer import train

    if row == "teacher" and cfg.teacher_model is not None:
        return _copy_teacher(cfg.teacher_path(), paths.model("teacher", 1, seed))
    res = train(train_config(cfg, paths, row, seed, rnd), progress=progress)
    return {"model": str(res.model_path), "steps": res.steps,
            "collapsed": bool(res.health and res.health.get("collapse"))}


def _copy_teacher(src: Path, dst: Path) -> dict:
    """``teacher_model``: the given checkpoint (weights and sidecar) as this seed's teacher."""
    import shutil

    from ..fileio import atomic_path
    from ..model.checkpoint import checkpoint_paths

    dst.parent.mkdir(parents=True, exist_ok=True)
    for a, b in zip(checkpoint_paths(src), checkpoint_paths(dst), strict=True):
        with atomic_path(b) as tmp:
            shutil.copyfile(a, tmp)
    return {"model": str(dst), "steps": 0, "collapsed": False, "copied_from": str(src)}


# --------------------------------------------------------------------------- pseudo-labels


def _link_sequences(root: Path, target: Path) -> None:
    root.mkdir(parents=True, exist_ok=True)
    link = root / "sequences"
    if not link.is_symlink() and not link.exists():
        rel = os.path.relpath(target, root)
        tmp = root / ".sequences.tmp"
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(rel, target_is_directory=True)
        os.replace(tmp, link)


def step_label(cfg: RecipeConfig, paths: Paths, seed: int, rnd: int, progress: bool) -> dict:
    """Label the pool with this round's teacher, write the unfiltered copy, check both against
    the hidden poses (``check.npz``: per pair entropy, errors, kept flags)."""
    from ..device import resolve_device
    from ..model import load_model
    from .label import pseudo_label, teacher_fingerprint

    teacher = paths.model("teacher", 1, seed) if rnd == 1 else paths.model(cfg.next_teacher, rnd - 1, seed)
    pool = paths.domain("pool") / "sequences"
    base = paths.labels(rnd, seed)
    filt, every = base / "filter", base / "all"
    _link_sequences(filt, pool)
    _link_sequences(every, pool)
    model = load_model(teacher).to(resolve_device(cfg.device)).eval()  # either architecture: one head
    summary = pseudo_label(model, filt, rule=cfg.filter.rule, tau=cfg.filter.tau, fraction=cfg.filter.fraction,
                           per_sequence=cfg.filter.per_sequence, batch_size=cfg.label_batch,
                           teacher_id=teacher_fingerprint(teacher), progress=progress, teacher_source=str(teacher))
    real = _check_labels(cfg, paths, filt, every, base / "check.npz")
    return {"teacher": str(teacher), "pairs": summary.pairs, "kept": summary.kept,
            "kept_fraction": summary.kept_fraction, "threshold": summary.threshold, "rule": summary.rule, **real}


def _check_labels(cfg: RecipeConfig, paths: Paths, filt: Path, every: Path, check: Path) -> dict:
    """Write the unfiltered copy of every label, and ``check``: per synthetic pair its entropy,
    errors against the hidden poses and kept flags. Real pool videos have no hidden poses: the
    result counts their pairs and the share the filter kept."""
    from ..data.pseudo import pseudo_path, read_pseudo_labels, save_pseudo_labels
    from ..fileio import atomic_path
    from ..fisher import TAU_U
    from ..geometry import relative_poses, rotation_angle, vector_to_pose
    from ..layout import list_sequences
    from ..trajectory import read_trajectory

    rows = {k: [] for k in ("entropy", "trans_err", "rot_err", "step_err", "keep", "keep_tau", "gt_step")}
    real_pairs = real_kept = 0
    for seq in list_sequences(filt):
        lab = read_pseudo_labels(pseudo_path(filt, seq))
        if not pseudo_path(every, seq).is_file():
            save_pseudo_labels(every, seq, dataclasses.replace(lab, keep=np.ones(len(lab.pairs), bool)))
        if seq.startswith(REAL_PREFIX):
            real_pairs, real_kept = real_pairs + len(lab.keep), real_kept + int(lab.keep.sum())
            continue
        gt_rel = relative_poses(read_trajectory(paths.pool_gt / "poses" / f"{seq}.txt").poses)[lab.pairs[:, 0]]
        pred = vector_to_pose(lab.pose, degrees=True)
        t_p, t_g = pred[:, :3, 3], gt_rel[:, :3, 3]
        rows["entropy"].append(lab.entropy)
        rows["trans_err"].append(np.linalg.norm(t_p - t_g, axis=1))
        rows["step_err"].append(np.abs(np.linalg.norm(t_p, axis=1) - np.linalg.norm(t_g, axis=1)))
        rows["gt_step"].append(np.linalg.norm(t_g, axis=1))
        rows["rot_err"].append(np.degrees(rotation_angle(np.einsum("nji,njk->nik", pred[:, :3, :3], gt_rel[:, :3, :3]))))
        rows["keep"].append(lab.keep)
        rows["keep_tau"].append(lab.entropy < (TAU_U if cfg.filter.tau is None else cfg.filter.tau))
        for key, values in lab.scores.items():
            rows.setdefault(key, []).append(values)
    with atomic_path(check) as tmp, open(tmp, "wb") as f:
        np.savez(f, **{k: np.concatenate(v) for k, v in rows.items()})
    return {"real_pairs": real_pairs, "real_kept": real_kept}


# --------------------------------------------------------------------------- evaluation


def step_eval(cfg: RecipeConfig, paths: Paths, row: str, seed: int, rnd: int, progress: bool) -> dict:
    from ..device import resolve_device
    from ..infer import predict_frames, predict_sequence
    from ..layout import list_sequences, read_sequence
    from ..model import load_model

    model = load_model(paths.model(row, rnd, seed)).to(resolve_device(cfg.device)).eval()
    result: dict = {"row": row, "round": rnd, "seed": seed, "targets": {}, "absent": {}}
    for t in cfg.targets:
        root = paths.domain(t)
        gts, preds = {}, {}
        for seq in list_sequences(root):
            gts[seq] = read_sequence(root, seq).poses
            preds[seq] = predict_sequence(model, root, seq, batch_size=cfg.eval_batch).poses
        result["targets"][t] = score(gts, preds)
    for name in cfg.real:
        data = real_frames(cfg, name)
        if data is None:
            result["absent"][name] = f"{cfg.data_path(cfg.real[name].images)} not found"
            continue
        frames, gt = data
        pred = predict_frames(model, frames, batch_size=cfg.eval_batch).poses
        result["targets"][name] = score({name: gt}, {name: pred})
    result["real_pool"] = _real_pool_speeds(model, paths.domain("pool"), cfg.eval_batch)
    write_json_atomic(paths.eval(row, rnd, seed), result)
    return {"eval": str(paths.eval(row, rnd, seed))}


def _real_pool_speeds(model, pool: Path, batch_size: int) -> dict[str, dict]:
    """The plausibility of the model's reading of each real pool video (no ground truth): its
    speed's median, range, largest jump and backward share (:func:`xvo.eval.pairs.speed_figures`).
    The students trained on these videos, so this is not a held-out figure."""
    from ..eval.pairs import speed_figures
    from ..infer import predict_sequence
    from ..layout import list_sequences

    out = {}
    if not (pool / "sequences").is_dir():
        return out
    for seq in list_sequences(pool):
        if seq.startswith(REAL_PREFIX):
            pred = predict_sequence(model, pool, seq, batch_size=batch_size)
            out[seq[len(REAL_PREFIX):]] = speed_figures(pred.relative, pred.times)
    return out


# --------------------------------------------------------------------------- running


def run_step(cfg_data: dict, out: str, step: dict, progress: bool, threads: int | None = None) -> dict:
    """Run one step (in this process or a worker) and write its marker; returns the marker."""
    from ..config import from_dict

    if threads:
        import torch

        torch.set_num_threads(threads)
    cfg = from_dict(RecipeConfig, cfg_data)
    paths = Paths(out)
    kind, a = step["kind"], step["args"]
    t = time.perf_counter()
    if kind == "render":
        info = step_render(cfg, paths, a["domain"], progress)
    elif kind == "train":
        info = step_train(cfg, paths, a["row"], a["seed"], a["round"], progress)
    elif kind == "ingest":
        info = step_ingest_pool(cfg, paths, progress)
    elif kind == "label":
        info = step_label(cfg, paths, a["seed"], a["round"], progress)
    elif kind == "eval":
        info = step_eval(cfg, paths, a["row"], a["seed"], a["round"], progress)
    elif kind == "report":
        info = write_report(cfg, paths, rows=step["args"].get("rows"))
    else:  # pragma: no cover - plan() makes only these
        raise ValueError(kind)
    marker = {"step": step["name"], "seconds": round(time.perf_counter() - t, 2), **info}
    if kind == "report":
        marker["inputs"] = step["args"].get("inputs", [])
    write_json_atomic(paths.marker(step["name"]), marker)
    return marker


def _check_resume(cfg: RecipeConfig, out: Path) -> None:
    """Refuse a rerun into ``out`` whose grid differs in what changes the results."""
    import yaml

    from ..config import read_yaml, to_dict

    saved_path = out / "recipe.yaml"
    now = to_dict(cfg)
    if saved_path.is_file():
        old = read_yaml(saved_path, "recipe record")
        diffs = [k for k in sorted(set(old) | set(now)) if k not in RESUME_MAY_DIFFER and old.get(k) != now.get(k)]
        diffs += [f"rows.{r}" for r in sorted(set(old.get("rows", {})) & set(now["rows"]))
                  if old["rows"][r] != now["rows"][r]]
        if diffs:
            raise InputError(f"this folder holds a recipe run with other settings ({', '.join(diffs)}); "
                             "use another --out, or the same grid and overrides", saved_path)
        merged = {**now, "seeds": max(now["seeds"], old.get("seeds", 0)), "rows": {**old.get("rows", {}), **now["rows"]}}
    else:
        merged = now
    write_text_atomic(saved_path, yaml.safe_dump(merged, sort_keys=False))


def run_recipe(cfg: RecipeConfig, out: str | Path, rows: list[str] | None = None, jobs: int = 1,
               progress: bool = True, say: Callable[[str], None] = print) -> dict:
    """Run (or resume) every step of the grid; returns the report's summary."""
    out = Path(out)
    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    _check_resume(cfg, out)
    steps = plan(cfg, rows)
    report = steps[-1]
    report.args = {"rows": [r for r in cfg.rows if rows is None or r in rows or r == "teacher"],
                   "inputs": sorted(report.deps)}
    paths = Paths(out)
    done: set[str] = set()
    for s in steps:
        m = paths.marker(s.name)
        if m.is_file():
            rec = read_json(m, "step marker", expect=dict)
            if s.kind != "report" or rec.get("inputs") == report.args["inputs"]:
                done.add(s.name)
    if any(s.name not in done for s in steps[:-1]):
        done.discard(report.name)  # the report follows whatever is (re)done
    todo = [s for s in steps if s.name not in done]
    say(f"recipe {cfg.name}: {len(steps)} steps, {len(done)} done, {len(todo)} to run (out {out}, jobs {jobs})")
    cfg_data = dataclasses.asdict(cfg)
    step_dicts = {s.name: dataclasses.asdict(s) for s in steps}
    t0 = time.perf_counter()
    n = 0
    if jobs <= 1:
        for s in todo:
            n += 1
            say(f"[{n}/{len(todo)}] {s.name} ...")
            rec = run_step(cfg_data, str(out), step_dicts[s.name], progress)
            say(f"[{n}/{len(todo)}] {s.name} done in {rec['seconds']:.0f} s")
    else:
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        pending = list(todo)
        running: dict = {}
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
            while pending or running:
                for s in [s for s in pending if all(d in done for d in s.deps)][: jobs - len(running)]:
                    pending.remove(s)
                    n += 1
                    say(f"[{n}/{len(todo)}] {s.name} ...")
                    running[ex.submit(run_step, cfg_data, str(out), step_dicts[s.name], False, 1)] = s
                if not running:
                    raise RuntimeError(f"recipe: steps waiting on unknown steps: {[s.name for s in pending]}")
                finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for f in finished:
                    s = running.pop(f)
                    rec = f.result()  # a failed step stops the run; the done ones stay done
                    done.add(s.name)
                    say(f"      {s.name} done in {rec['seconds']:.0f} s")
    summary = read_json(out / "report.json", "recipe report", expect=dict)
    say(f"recipe done in {time.perf_counter() - t0:.0f} s: {out / 'report.md'}")
    return summary
