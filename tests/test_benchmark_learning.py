"""benchmarks/learning.py's report: rows recorded before a test set was added sit beside newer ones."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from realdata import benchmark_module

ROOT = Path(__file__).resolve().parents[1]


def _learning():
    return benchmark_module("learning")


@pytest.fixture
def recipe_learning():
    """benchmarks/learning.py, for tests of its data recipe (skipped without the real trajectories)."""
    learning = _learning()
    if not (learning.SHARED / "trajectories").is_dir():
        pytest.skip(f"{learning.SHARED} (the real trajectories) is absent")
    return learning


def _figures(trans: float) -> dict:
    return {"trans_err": trans, "step_err": 0.2, "yaw_err": 0.1, "t_rel": 10.0, "r_rel": 5.0, "ate": 3.0}


def _row(sets: dict[str, float], mirror: bool = False) -> dict:
    ev = {tag: {"model": _figures(t), "constant": _figures(0.283)} for tag, t in sets.items()}
    return {"eval": ev, **({"eval_mirror": ev} if mirror else {})}


def test_report_of_rows_without_the_validation_set():
    learning = _learning()
    old, new = _row({"held-out": 0.15}), _row({"held-out": 0.13, "validation": 0.11}, mirror=True)
    table = learning.markdown({"seeds": {"cnn": [old], "xvo": [old, new]}}).splitlines()
    cells = {tuple(c.strip() for c in line.strip("|").split("|")[:4]) for line in table[2:]}
    assert ("constant motion", "-", "held-out", "0.283") in cells
    assert ("constant motion", "-", "validation", "0.283") in cells  # under the first row that has the set
    assert ("xvo", "2", "held-out", "0.140 +- 0.010") in cells
    assert ("xvo", "1", "validation", "0.110") in cells  # only the run evaluated on it
    assert ("xvo + mirror", "1", "validation", "0.110") in cells
    assert not any(c[0] == "cnn" and c[2] == "validation" for c in cells)
    assert sum(c[0] == "constant motion" for c in cells) == 2


def test_validation_drives_touch_neither_training_nor_held_out_frames(recipe_learning):
    learning = recipe_learning
    train, held, sets = learning.recipe(drives=4)
    val = sets["validation"]
    assert len(val) == 5 and all(len(j.trajectory) == learning.HELD_FRAMES for j in val)
    # no validation pose appears in a training slice or a held-out drive (same trajectory, same frame);
    # the origin is left out: nuScenes drives start there
    def poses(jobs):
        return {p.tobytes() for j in jobs for p in j.trajectory[:, :3, :].round(6) if abs(p[:, 3]).max() > 1e-6}

    assert poses(val) and not poses(val) & poses([*train, *held])
    assert len({j.seed for j in val} | {j.seed for j in held}) == len(val) + len(held)


def test_larger_recipes_keep_the_smaller_ones_and_give_every_slice_its_own_world(recipe_learning):
    learning = recipe_learning
    recipes = {d: learning.recipe(drives=d) for d in (1, 2, 4)}
    sizes = [len(recipes[d][0]) for d in (1, 2, 4)]
    assert sizes == [289, 578, 1156]
    big = recipes[4][0]
    assert len({j.name for j in big}) == len({j.seed for j in big}) == len(big)

    def same(jobs_a, jobs_b):
        return all((a.name, a.seed, a.focal_scale, a.traffic_scale) == (b.name, b.seed, b.focal_scale, b.traffic_scale)
                   and (a.trajectory == b.trajectory).all() for a, b in zip(jobs_a, jobs_b, strict=False))

    for d in (1, 2):  # cached renders of a smaller recipe stay valid: same names, seeds, poses
        assert same(recipes[d][0], big)
        assert same(recipes[d][1], recipes[4][1])  # the held-out drives
        assert all(same(recipes[d][2][tag], jobs) for tag, jobs in recipes[4][2].items())


def test_busy_traffic_recipe_changes_only_the_training_traffic(recipe_learning):
    learning = recipe_learning
    plain, busy, busy4 = learning.recipe(1), learning.recipe(1, busy_traffic=True), learning.recipe(4, busy_traffic=True)
    for a, b in zip(plain[0], busy[0], strict=True):  # the same slices in the same worlds, more traffic
        assert (a.name, a.seed, a.traffic_scale) == (b.name, b.seed, 1.0) and (a.trajectory == b.trajectory).all()
    scales = np.array([j.traffic_scale for j in busy[0]])
    lo, hi = learning.BUSY_TRAFFIC
    assert lo <= scales.min() and scales.max() <= hi and scales.std() > 0.5
    assert [j.traffic_scale for j in busy4[0][: len(busy[0])]] == scales.tolist()  # the larger recipe keeps them
    for jobs in (busy[1], *busy[2].values(), busy4[1]):  # every test drive at the preset's own traffic
        assert all(j.traffic_scale == 1.0 for j in jobs)
    assert [j.seed for j in busy[1]] == [j.seed for j in plain[1]]


def test_even_crossings_recipe_changes_only_the_training_worlds(recipe_learning):
    learning = recipe_learning
    plain, even = learning.recipe(4), learning.recipe(4, even_crossings=True)
    for a, b in zip(plain[0], even[0], strict=True):  # the same slices, seeds and traffic
        assert (a.name, a.seed, a.traffic_scale, a.crossings_per_km) == (b.name, b.seed, b.traffic_scale, None)
        assert (a.trajectory == b.trajectory).all() and b.crossings_per_km == learning.EVEN_CROSSINGS_PER_KM
    for plain_jobs, even_jobs in ((plain[1], even[1]), *((plain[2][t], even[2][t]) for t in plain[2])):
        assert [(j.name, j.seed, j.crossings_per_km) for j in even_jobs] == [(j.name, j.seed, None) for j in plain_jobs]


def _breakdown(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # learning_breakdown imports learning from there
    spec = importlib.util.spec_from_file_location("bench_breakdown", ROOT / "benchmarks" / "learning_breakdown.py")
    breakdown = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(breakdown)
    return breakdown


def test_held_out_probe_changes_the_traffic_or_the_world_and_keeps_the_trajectory(monkeypatch, recipe_learning):
    learning = recipe_learning
    jobs = _breakdown(monkeypatch).held_out_probe_jobs([0.0, 3.0], worlds=2)
    train, held, sets = learning.recipe(4)
    n = len(held)
    assert len(jobs) == 4 * n
    for f, part in ((0.0, jobs[:n]), (3.0, jobs[n : 2 * n])):  # its own world, other traffic
        for j, h in zip(part, held, strict=True):
            assert j.name == f"{h.name}_traffic{f:g}" and j.traffic_scale == f
            assert (j.seed, j.preset, j.focal_scale) == (h.seed, h.preset, h.focal_scale) and (j.trajectory == h.trajectory).all()
    known = {j.seed for j in [*train, *held, *(j for js in sets.values() for j in js)]}
    new = jobs[2 * n :]
    for k in range(2):  # a world no benchmark drive has, the preset's traffic
        for j, h in zip(new[k * n : (k + 1) * n], held, strict=True):
            assert j.name == f"{h.name}_world{k}" and j.traffic_scale == 1.0 and (j.trajectory == h.trajectory).all()
    assert len({j.seed for j in new}) == 2 * n and not {j.seed for j in new} & known


def test_world_probe_drives_new_worlds_and_pairs_slow_with_fast(monkeypatch, recipe_learning):
    learning = recipe_learning
    breakdown = _breakdown(monkeypatch)
    jobs, triples = breakdown.world_probe_jobs(8)
    train = {j.name: j for j in learning.recipe()[0]}
    by_name = {j.name: j for j in jobs}
    assert len(triples) == 8 and len(jobs) == 16

    speeds = [breakdown.mean_step(train[seen].trajectory) for seen, _, _ in triples]
    assert speeds == sorted(speeds) and speeds[0] >= 0.1 and speeds[-1] > 2 * speeds[0]
    train_seeds = {j.seed for j in train.values()}
    for rank, (seen, new, other) in enumerate(triples):
        # the same trajectory through a world no training drive has, and through the world of the
        # drive at the mirrored speed rank
        assert (by_name[new].trajectory == train[seen].trajectory).all()
        assert (by_name[other].trajectory == train[seen].trajectory).all()
        assert by_name[new].seed not in train_seeds
        assert by_name[other].seed == train[triples[-1 - rank][0]].seed != train[seen].seed


def test_every_row_is_a_valid_training_config():
    """A typo in a row's settings (an unknown key, a probability out of range) fails here, not
    half an hour into a benchmark; the still rows train still pairs, the others none."""
    from xvo.config import from_dict
    from xvo.train.config import TrainConfig

    learning = _learning()
    rows = learning.ROWS
    for row in rows:
        cfg = from_dict(TrainConfig, learning.row_config(row, Path("unused"), None), where=row)
        assert (cfg.augment.still_prob > 0) == ("still" in row), row
    assert rows["xvo-no-crop-wd-still"][1]["augment"]["crop_prob"] == 0.0


def test_init_run_needs_a_finished_run(tmp_path):
    learning = _learning()
    assert learning.init_weights(tmp_path, None) is None
    with pytest.raises(SystemExit, match=r"--init-run lead: .*runs/lead/model.safetensors .*not found"):
        learning.init_weights(tmp_path, "lead")
    run = tmp_path / "runs" / "lead"
    run.mkdir(parents=True)
    (run / "model.safetensors").write_bytes(b"")
    with pytest.raises(SystemExit, match="summary.json"):  # weights of a run that never finished
        learning.init_weights(tmp_path, "lead")
    (run / "summary.json").write_text("{}")
    assert learning.init_weights(tmp_path, "lead") == run / "model.safetensors"


def test_finetune_rows_are_their_rows_at_a_quarter_of_the_learning_rate():
    rows = _learning().ROWS
    for row in ("xvo-no-crop-wd-still-aux10", "xvo-no-crop-wd-still-aux10-logstep03"):
        (preset, base), (ft_preset, ft) = rows[row], rows[f"{row}-ft"]
        assert preset == ft_preset and {k: v for k, v in ft.items() if k != "optim"} == {
            k: v for k, v in base.items() if k != "optim"}
        assert ft["optim"] == {**base["optim"], "lr": base["optim"]["lr"] / 4}


def test_soup_row_counts_every_member_and_their_shared_start_once(tmp_path, monkeypatch):
    import json

    import torch

    from xvo.model import build_model, model_config

    learning = _learning()
    monkeypatch.setattr(learning, "evaluate_model", lambda model, sets, train_rel, mirror=False: _row(
        {"held-out": 0.07 if mirror else 0.08})["eval"])
    from xvo.eval.pairs import constant_prediction, real_clip_figures

    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, 2, 3] = [0.5, 1.0, 1.5]
    real = {"kitti07": real_clip_figures(gt, gt, constant_prediction(gt, 3))}
    monkeypatch.setattr(learning, "real_benchmark", lambda model, out: real)
    start = {"run": "lead-7200", "steps": 4720, "trained_s": 7200.0}
    for name, steps, seconds in (("ft-a", 2225, 3600.0), ("ft-b", 1072, 1800.0)):
        torch.manual_seed(steps)
        build_model(model_config("small")).save(tmp_path / "runs" / name / "model.safetensors")
        (tmp_path / "runs" / name / "summary.json").write_text(json.dumps({"steps": steps, "trained_s": seconds}))
        (tmp_path / "rows").mkdir(exist_ok=True)
        (tmp_path / "rows" / f"{name}.json").write_text(json.dumps(
            {"preset": "small", "settings": {}, "recipe": {"drives": 4}, "init": start}))
    rec = learning.average_row("soup", ["ft-a", "ft-b"], tmp_path, {}, np.zeros((0, 4, 4)))
    assert rec["steps"] == 2225 + 1072 + 4720 and rec["trained_s"] == 3600 + 1800 + 7200
    assert rec["averaged_from"] == ["ft-a", "ft-b"] and rec["starts"] == ["lead-7200"]
    assert rec["eval"]["held-out"]["model"]["trans_err"] == 0.08
    assert rec["eval_mirror"]["held-out"]["model"]["trans_err"] == 0.07
    assert rec["real"] is real  # every row reports the real benchmark
    assert json.loads((tmp_path / "rows" / "soup.json").read_text())["steps"] == rec["steps"]
    assert learning.init_weights(tmp_path, "soup") == tmp_path / "runs" / "soup" / "model.safetensors"
    with pytest.raises(SystemExit, match=r"--average ft-c: .*not found"):
        learning.average_row("soup2", ["ft-a", "ft-c"], tmp_path, {}, np.zeros((0, 4, 4)))


def test_texture_recipe_changes_only_the_training_surfaces(recipe_learning):
    learning = recipe_learning
    plain, tex = learning.recipe(1), learning.recipe(1, texture=True)
    for a, b in zip(plain[0], tex[0], strict=True):  # the same slices, worlds and traffic
        assert (a.name, a.seed, a.traffic_scale, a.texture) == (b.name, b.seed, b.traffic_scale, 0.0)
        assert (a.trajectory == b.trajectory).all()
    values = np.array([j.texture for j in tex[0]])
    lo, hi = learning.TEXTURE
    assert lo <= values.min() and values.max() <= hi and values.std() > 0.3
    copies = tex[2].pop("held-out-texture")  # the held-out drives again, in textured worlds
    assert set(tex[2]) == set(plain[2]) and "held-out-texture" not in plain[2]
    for jobs in (tex[1], *tex[2].values()):  # every other test drive in the plain world
        assert all(j.texture == 0.0 for j in jobs)
    assert [(j.name, j.seed) for j in copies] == [(j.name, j.seed) for j in tex[1]]
    assert all((a.trajectory == b.trajectory).all() for a, b in zip(copies, tex[1], strict=True))
    shades = np.array([j.texture for j in copies])
    assert lo <= shades.min() and shades.max() <= hi and shades.std() > 0.3


def test_rows_with_strides_train_on_every_gap(tmp_path):
    learning = _learning()
    cfg = learning.row_config("flow-cnn-exact50-speed3", tmp_path, ["a", "b"])
    assert [(d["stride"], d["seqs"]) for d in cfg["data"]] == [(1, ["a", "b"]), (2, ["a", "b"]), (3, ["a", "b"])]
    assert "strides" not in cfg and cfg["model"] == "flow-cnn"
    plain = learning.row_config("flow-cnn", tmp_path, ["a"], extra=[(tmp_path / "y", ["c"])])
    assert [(d["root"], d["stride"]) for d in plain["data"]] == [(str(tmp_path), 1), (str(tmp_path / "y"), 1)]
