"""``xvo experiment recipe``, the XVO recipe as one resumable experiment.

The toy grid runs end to end (render, ingest a real dashcam clip into the pool where
../shared/data has it, teacher, label, students, evaluate, report); the report's structure is
checked, the filter keeps pseudo-labels of lower error than it drops (on the pool's rendered
drives, whose truth is known), a rerun does nothing, and the teacher beats the constant-motion
baseline on its own domain (a model that ignores its input scores about 1.0x the baseline)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from realdata import SHARED_DATA
from xvo.errors import InputError
from xvo.train.recipe import Paths, plan, run_recipe
from xvo.train.recipe_config import RecipeConfig, RowSpec, load_recipe_config
from xvo.train.recipe_report import effect_verdict

REAL_CLIP = SHARED_DATA / "real" / "dashcam" / "solidWhiteRight.mp4"
TOY = [f"pool_real.videos=[{REAL_CLIP}]"] if REAL_CLIP.is_file() else []
"""The toy grid's overrides here: a real dashcam clip (8.8 s, real audio) joins its pool."""


REAL_GRID_DATA = [SHARED_DATA / "real" / "dashcam" / "vankata11__road.mp4", SHARED_DATA / "real" / "kitti07"]


@pytest.mark.parametrize("grid", ["toy", "quick", "real", "paper"])
def test_every_shipped_grid_loads_and_plans(grid):
    if grid == "real" and not all(p.exists() for p in REAL_GRID_DATA):
        pytest.skip(f"the real grid's videos are not there ({REAL_GRID_DATA[0].parent})")
    cfg = load_recipe_config(grid, [f"data_dir={SHARED_DATA}"] if grid == "real" else None)
    if grid == "real":  # a real pool, the given teacher, a second round of the next teacher alone
        assert cfg.pool_real.videos and cfg.teacher_model == "default" and cfg.real["kitti07crop"].crop == 0.6
    steps = plan(cfg)
    names = [s.name for s in steps]
    assert len(names) == len(set(names))
    assert names[-1] == "report"
    seen: set[str] = set()
    for s in steps:  # dependencies come first: the plan runs in order with one job
        assert set(s.deps) <= seen, s.name
        seen.add(s.name)
    for k in range(cfg.seeds):
        assert f"train:teacher:s{k}" in names and f"label:r1:s{k}" in names
        assert all(f"eval:{r}:s{k}" in names for r in cfg.rows)
    if grid == "real":
        assert {n.split(":")[1] for n in names if n.startswith("train:") and "@r2" in n} == {"student_audio@r2"}


def test_later_rounds_train_only_the_next_round_rows():
    cfg = load_recipe_config("toy", ["rounds=2", "seeds=1", "next_round_rows=[student]"])
    names = [s.name for s in plan(cfg)]
    assert "train:student@r2:s0" in names and "train:student_audio@r2:s0" in names  # the next teacher always
    assert "train:student_no_filter@r2:s0" not in names and "eval:student_no_filter@r2:s0" not in names
    with pytest.raises(InputError, match="next_round_rows"):
        load_recipe_config("toy", ["rounds=2", "next_round_rows=[teacher]"])


def test_a_given_teacher_is_every_seeds_teacher_and_a_source_only_row_trains_from_it(tmp_path):
    import yaml

    from xvo.model.checkpoint import checkpoint_paths
    from xvo.model.default import default_model_path
    from xvo.train.recipe import step_train, train_config
    from xvo.train.recipe_config import grid_path

    grid = yaml.safe_load(grid_path("toy").read_text())
    grid["rows"]["source_only"] = {"config": "student", "labels": "none"}
    (tmp_path / "grid.yaml").write_text(yaml.safe_dump(grid))
    cfg = load_recipe_config(str(tmp_path / "grid.yaml"), ["teacher_model=default"])
    paths = Paths(tmp_path / "out")
    for seed in (0, 1):
        rec = step_train(cfg, paths, "teacher", seed, 1, progress=False)
        assert rec["steps"] == 0
        for mine, shipped in zip(checkpoint_paths(paths.model("teacher", 1, seed)), checkpoint_paths(default_model_path()),
                                 strict=True):
            assert mine.read_bytes() == shipped.read_bytes()
    tcfg = train_config(cfg, paths, "source_only", 1, 1)
    assert [d.root for d in tcfg.data] == [str(paths.domain("source"))]  # no pseudo-labelled pool
    assert tcfg.init == str(paths.model("teacher", 1, 1))
    assert "source_only" in [s.name.split(":")[1] for s in plan(cfg) if s.kind == "train"]
    with pytest.raises(InputError, match="teacher_model: no such checkpoint"):
        load_recipe_config("toy", [f"teacher_model={tmp_path}/gone.safetensors"])


def test_textured_domains_draw_a_contrast_per_sequence_and_plain_ones_stay_plain():
    from xvo.train.recipe import domain_jobs

    plain = domain_jobs(load_recipe_config("toy"), "source")
    textured = domain_jobs(load_recipe_config("toy", ["source.texture=[1.0, 3.0]"]), "source")
    assert all(j.texture == 0.0 for j in plain)
    tex = np.array([j.texture for j in textured])
    assert tex.min() >= 1.0 and tex.max() <= 3.0 and tex.std() > 0.2
    assert [j.seed for j in plain] == [j.seed for j in textured]  # the same worlds otherwise
    with pytest.raises(InputError, match="texture"):
        load_recipe_config("toy", ["source.texture=[3.0, 1.0]"])


def test_a_slice_drawn_twice_from_a_short_trajectory_is_two_sequences_not_a_name_clash(tmp_path):
    """A 64-sequence source over KITTI's 04 (271 poses) drew one start twice: rendering stopped with
    "sequence 04_00072 exists with other settings"."""
    from xvo.train.recipe import domain_jobs
    from xvo.trajectory import write_kitti

    (tmp_path / "traj").mkdir()
    poses = np.tile(np.eye(4), (12, 1, 1))
    poses[:, 2, 3] = np.arange(12.0)
    write_kitti(tmp_path / "traj" / "short.txt", poses)
    cfg = load_recipe_config("toy", [f"data_dir={tmp_path}", "source.trajectories=traj", "source.frames=10",
                                     "source.sequences=8"])
    jobs = domain_jobs(cfg, "source")
    assert len({j.name for j in jobs}) == 8 and len({j.seed for j in jobs}) == 8
    assert all(j.name.startswith("short_0000") for j in jobs)


@pytest.mark.skipif(not (SHARED_DATA / "real" / "kitti07").is_dir(), reason="../shared/data/real/kitti07 is absent")
def test_a_real_column_can_be_a_centre_crop():
    from xvo.train.recipe_config import RealSpec, real_frames

    spec = {"images": str(SHARED_DATA / "real" / "kitti07" / "image_0"),
            "poses": str(SHARED_DATA / "trajectories" / "kitti" / "07.txt"), "frames": 3}
    cfg = RecipeConfig(real={"whole": RealSpec(**spec), "crop": RealSpec(**spec, crop=0.6)})
    (whole, gt), (crop, gt_crop) = real_frames(cfg, "whole"), real_frames(cfg, "crop")
    h, w = whole[0].shape[:2]
    assert crop[0].shape[:2] == (round(0.6 * h), round(0.6 * w)) and len(crop) == 3
    y0, x0 = (h - crop[0].shape[0]) // 2, (w - crop[0].shape[1]) // 2
    np.testing.assert_array_equal(crop[1], whole[1][y0 : y0 + crop[0].shape[0], x0 : x0 + crop[0].shape[1]])
    np.testing.assert_array_equal(gt, gt_crop)
    with pytest.raises(InputError, match="crop"):
        load_recipe_config("toy", ["real={k: {images: a, poses: b, crop: 0}}"])


def test_second_round_relabels_with_the_next_teacher():
    cfg = load_recipe_config("toy", ["rounds=2", "seeds=2"])
    steps = {s.name: s for s in plan(cfg)}
    assert "train:student_audio:s1" in steps["label:r2:s1"].deps
    assert "label:r2:s0" in steps["train:student@r2:s0"].deps
    assert "eval:student@r2:s1" in steps


def test_grid_mistakes_are_one_line_errors(tmp_path):
    with pytest.raises(InputError, match="teacher"):
        RecipeConfig(rows={"student": RowSpec(config="student")}, targets={"a": load_recipe_config("toy").targets["kitti"]}).validate()
    with pytest.raises(InputError, match="unknown key"):
        load_recipe_config("toy", ["nonsense=1"])
    with pytest.raises(InputError, match=r"targets.kitti.crossings_per_km must be in \[0, 50\]"):
        load_recipe_config("toy", ["targets.kitti.crossings_per_km=-1"])
    assert load_recipe_config("toy", ["targets.kitti.crossings_per_km=4"]).targets["kitti"].crossings_per_km == 4.0
    with pytest.raises(InputError, match="--rows"):
        plan(load_recipe_config("toy"), ["student_sound"])
    bad = tmp_path / "grid.yaml"
    bad.write_text("rows: [1, 2\n")
    r = subprocess.run([sys.executable, "-m", "xvo", "experiment", "recipe", "--out", str(tmp_path / "o"),
                        "--grid", str(bad), "--plan"], capture_output=True, text=True)
    assert r.returncode == 2 and "grid.yaml" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("row", ["../../victim/x", "/abs/path", ".."])
def test_a_grid_row_name_that_escapes_out_is_refused_before_anything_runs(tmp_path, row):
    import yaml

    from xvo.train.recipe_config import grid_path

    grid = yaml.safe_load(grid_path("toy").read_text())
    grid["rows"][row] = grid["rows"].pop(next(n for n in grid["rows"] if n != "teacher"))
    bad = tmp_path / "grid.yaml"
    bad.write_text(yaml.safe_dump(grid))
    out = tmp_path / "deep" / "er" / "o"
    r = subprocess.run([sys.executable, "-m", "xvo", "experiment", "recipe", "--out", str(out),
                        "--grid", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "cannot be used as a folder name" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "deep" / "victim").exists() and not out.exists()


def test_effect_verdicts_follow_the_spread():
    assert effect_verdict([1.0, 1.1, 0.9], [0.5, 0.6, 0.45])["verdict"] == "there"
    assert effect_verdict([0.5, 0.6, 0.45], [1.0, 1.1, 0.9])["verdict"] == "there, the other way"
    assert effect_verdict([1.0, 0.5, 0.9], [0.9, 0.7, 0.8])["verdict"] == "within noise"
    one = effect_verdict([1.0], [0.5])
    assert one["n"] == 1 and one["std"] is None and "one seed" in one["verdict"]


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """The toy grid run once for the tests below (report, seconds of the first run)."""
    out = tmp_path_factory.mktemp("recipe") / "toy"
    t = time.perf_counter()
    report = run_recipe(load_recipe_config("toy", TOY), out, progress=False, say=lambda *_: None)
    return out, report, time.perf_counter() - t


@pytest.mark.slow
def test_toy_recipe_runs_end_to_end_and_resumes(toy_run):
    out, report, first_s = toy_run
    cfg = load_recipe_config("toy", TOY)

    # the report's structure: every row, every target, every metric, the baseline
    rows = ["teacher", "student_no_filter", "student", "student_audio"]
    assert report["rows"] == rows and report["domains"] == ["nuscenes", "kitti"]
    for row in rows:
        for d in report["domains"]:
            cell = report["table"][row][d]
            for key in ("t_rel", "r_rel", "ate", "scale_error", "trans_err"):
                assert set(cell[key]) == {"mean", "std", "n"}
            assert cell["ate"]["n"] == cfg.seeds and cell["ate"]["mean"] > 0
    for d in report["domains"]:
        assert report["constant"][d]["ate"] > 0
    # the pseudo-labels, checked against the pool's hidden poses
    (lab,) = report["pseudo_labels"].values()
    assert lab["pairs"] == cfg.pool.sequences * (cfg.pool.frames - 1)
    kept = lab["kept_fraction"] * lab["pairs"] + lab["real_kept"]
    assert kept / (lab["pairs"] + lab["real_pairs"]) == pytest.approx(cfg.filter.fraction, abs=0.05)
    if TOY:  # the real clip was ingested into the pool and labelled with it, apart from the check
        assert lab["real_pairs"] == 88 and 0 < lab["real_kept"] <= lab["real_pairs"]
    # the filter works where the truth is known: the kept pseudo-labels are better than the dropped
    # (consistency-fraction measured 0.25 against 0.69 m; the entropy's kept half is no better)
    assert cfg.filter.rule == "consistency-fraction" and lab["filter_score"] == "fb_t"
    assert lab["trans_err_kept"] < lab["trans_err_dropped"], lab
    assert lab["spearman_filter_trans_err"] > 0, lab
    assert sum(lab["entropy_histogram"]["counts"]) == lab["pairs"]
    assert lab["trans_err_all"] > 0 and lab["trans_err_kept"] is not None
    pool_poses = out / "data" / "pool" / "poses"
    assert not pool_poses.exists() or not any(pool_poses.iterdir())  # the pool is unlabelled for training
    assert len(list((out / "data" / "pool-gt" / "poses").glob("*.txt"))) == cfg.pool.sequences
    every = out / "labels" / "r1" / "s0" / "all" / "pseudo"
    with np.load(next(every.glob("*/labels.npz"))) as z:
        assert z["keep"].all()
    effects = {(e["effect"], e["domain"]) for e in report["effects"]}
    for what in ("student vs teacher", "filter vs no filter", "audio vs no audio"):
        assert {(what, d) for d in report["domains"]} <= effects
    md = (out / "report.md").read_text()
    for heading in ("## ATE (m)", "## t_rel (%)", "## scale error", "## Pseudo-labels against the pool's hidden ground truth",
                    "## Effects", "constant motion", "Teacher on its own domain"):
        assert heading in md
    if TOY:  # every model's reading of the real pool video, a median speed and its largest jump
        (video,) = {v for per in report["real_pool"].values() for v in per}
        assert set(report["real_pool"]) == set(rows) and video == "solidWhiteRight"
        assert all(0 <= per[video]["median"]["mean"] < 60 for per in report["real_pool"].values())
        assert "## The real pool videos: speed read (m/s)" in md and "Real videos in the pool: 1 (89 frames)" in md
    for fig in report["figures"].values():
        assert (out / fig).stat().st_size > 1000
    assert json.loads((out / "report.json").read_text())["home"] == report["home"]
    # the teacher learns motion: it beats constant motion on its own camera's held-out drives, in
    # ATE and per pair (measured 0.35-0.66x the baseline over seeds and thread counts; a model
    # that ignores its input scores about 1.0x)
    home = report["home"]
    assert home["domain"] == "nuscenes" and home["metric"] == "ate" and home["constant"] > 0
    assert home["beats_constant"] and home["teacher"] < 0.85 * home["constant"], home
    assert home["teacher_trans_err"] < 0.85 * home["constant_trans_err"], home
    assert "beats the constant-motion baseline" in md

    # a rerun does nothing: every step is marked done, no output is rewritten
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    said: list[str] = []
    t = time.perf_counter()
    run_recipe(load_recipe_config("toy", TOY), out, progress=False, say=said.append)
    assert time.perf_counter() - t < 0.2 * first_s + 10
    assert "0 to run" in said[0]
    changed = [p for p, m in stamps.items() if p.stat().st_mtime_ns != m and p.name != "recipe.yaml"]
    assert not changed, changed[:5]

    # a lost step is redone alone (the evaluation of one model), and the report follows
    Paths(out).marker("eval:student:s0").unlink()
    said.clear()
    run_recipe(load_recipe_config("toy", TOY), out, progress=False, say=said.append)
    assert "2 to run" in said[0]
    assert Paths(out).marker("eval:student:s0").is_file()
    # other settings in the same folder are refused
    with pytest.raises(InputError, match="other settings"):
        run_recipe(load_recipe_config("toy", [*TOY, "source.sequences=3"]), out, progress=False, say=lambda *_: None)


# A plan that could never run is refused before it is printed (it printed and exited 0).
RECIPE_NEVER_RUNS = [
    ("--out is a file", lambda tmp: ["--out", str(tmp / "afile")], "--out must be a folder, but a file is there"),
    ("a train override that is no key=value", lambda tmp: ["--out", str(tmp / "e"), "train=[garbage]"],
     "rows.teacher (config teacher_nuscenes, the grid's train overrides): override 'garbage': expected key=value"),
    ("an unknown training key", lambda tmp: ["--out", str(tmp / "e"), "train=[max_stepz=3]"], "max_stepz"),
    ("an impossible step count", lambda tmp: ["--out", str(tmp / "e"), "train=[max_steps=-3]"],
     "max_steps must be a finite number"),
    ("a student override that is wrong", lambda tmp: ["--out", str(tmp / "e"), "student_train=[optim.lr=nan]"],
     "rows.student"),
    ("a real pool video that is not there", lambda tmp: ["--out", str(tmp / "e"), f"pool_real.videos=[{tmp}/gone.mp4]"],
     "pool_real.videos: no such video file"),
]


@pytest.mark.parametrize("args, fragment", [c[1:] for c in RECIPE_NEVER_RUNS], ids=[c[0] for c in RECIPE_NEVER_RUNS])
def test_a_recipe_that_could_never_run_is_one_line_before_its_plan(tmp_path, capsys, args, fragment):
    from xvo.cli import main

    (tmp_path / "afile").write_text("mine\n")
    assert main(["experiment", "recipe", "--grid", "toy", "--plan", *args(tmp_path)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and fragment in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_the_pseudo_label_figure_plots_the_filters_own_score_and_its_threshold_on_that_axis(tmp_path, monkeypatch):
    """A consistency filter's threshold (metres of disagreement) was drawn on the entropy axis."""
    from xvo.train import plots

    figures = []
    monkeypatch.setattr(plots, "save_figure_atomic", lambda fig, out, *a, **k: figures.append(fig) or out)
    rng = np.random.default_rng(0)
    check = {"entropy": rng.uniform(-6, -5, 40), "fb_t": rng.uniform(0.0, 1.0, 40), "trans_err": rng.uniform(0, 1, 40),
             "rot_err": rng.uniform(0, 1, 40), "keep": np.arange(40) < 20}
    plots.plot_pseudo_label_check({"r1/s0": check}, {"r1/s0": 0.5}, tmp_path / "p.png", score="fb_t")
    ax_h = figures[0].axes[0]
    assert ax_h.get_xlabel() == "forward-backward disagreement (m)"
    (line,) = [ln for ln in ax_h.get_lines() if ln.get_linestyle() == "--"]
    assert line.get_xdata()[0] == 0.5 and 0.0 <= ax_h.get_xlim()[0] < 0.5 < ax_h.get_xlim()[1] <= 1.1
    plots.plot_pseudo_label_check({"r1/s0": check}, {}, tmp_path / "q.png", score="fb_t")  # per sequence: no line
    assert not [ln for ln in figures[1].axes[0].get_lines() if ln.get_linestyle() == "--"]
