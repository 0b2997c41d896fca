"""Every experiment config under configs/ loads into the typed TrainConfig and builds its model."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from xvo.config import load_config
from xvo.errors import InputError
from xvo.model import model_config
from xvo.train.config import TrainConfig

ALL_CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))
# experiment_*.yaml are `xvo experiment` grids (RecipeConfig); every other file is one training run
EXPERIMENTS = [p for p in ALL_CONFIGS if p.stem.startswith("experiment_")]
CONFIGS = [p for p in ALL_CONFIGS if p not in EXPERIMENTS]


def test_there_is_one_config_per_experiment():
    names = {p.stem for p in CONFIGS}
    assert {"teacher_kitti", "teacher_nuscenes", "student", "student_audio", "student_no_filter", "student_all"} <= names


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_experiment_grid_loads_and_its_rows_name_shipped_training_configs(path):
    from xvo.train.recipe_config import load_recipe_config

    grid = load_recipe_config(str(path))
    shipped = {p.stem for p in CONFIGS}
    assert grid.rows and all(row.config in shipped for row in grid.rows.values()), grid.rows


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_loads(path):
    cfg = load_config(TrainConfig, path)
    assert cfg.name == path.stem
    assert cfg.data and all(s.root for s in cfg.data)
    mc = model_config(cfg.model, aux=cfg.aux, overrides=cfg.model_overrides)
    assert set(mc.aux) == set(cfg.aux)
    if cfg.name.startswith("student"):
        assert cfg.init and "teacher" in cfg.init


# Numbers that cannot be right: each is refused when the config is built, naming the field
# (xvo train then exits 2 with that one line before anything is read or written).
IMPOSSIBLE_TRAIN_SETTINGS = [
    ("log_every=0", "log_every"), ("val_every=0", "val_every"), ("max_bad_steps=0", "max_bad_steps"),
    ("optim.lr=nan", "optim.lr"), ("optim.lr=inf", "optim.lr"), ("optim.lr=-1e-3", "optim.lr"),
    ("optim.lr=1e300", "optim.lr"), ("optim.lr_decay=inf", "optim.lr_decay"),
    ("optim.grad_clip=nan", "optim.grad_clip"), ("optim.warmup_steps=-1", "optim.warmup_steps"),
    ("seed=-1", "seed"), ("workers=-1", "workers"), ("max_steps=0", "max_steps"),
    ("time_budget_s=-5", "time_budget_s"), ("ckpt_every=-1", "ckpt_every"), ("keep_every_s=nan", "keep_every_s"),
    ("collapse_threshold=nan", "collapse_threshold"), ("exact_flow_prob=2", "exact_flow_prob"),
    ("flow_depth_jitter=0.5", "flow_depth_jitter"), ("flow_depth_jitter=nan", "flow_depth_jitter"),
]


@pytest.mark.parametrize("override, field_name", IMPOSSIBLE_TRAIN_SETTINGS)
def test_impossible_training_numbers_are_refused_naming_the_field(override, field_name):
    from xvo.train.config import TrainConfig

    with pytest.raises(InputError, match=re.escape(field_name)) as e:
        load_config(TrainConfig, None, [override])
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("text", [".nan", ".inf", "-.inf"])
def test_non_finite_numbers_in_a_yaml_file_are_refused(tmp_path, text):
    from xvo.train.config import TrainConfig

    cfg = tmp_path / "t.yaml"
    cfg.write_text(f"optim: {{lr: {text}}}\n")
    with pytest.raises(InputError, match="optim.lr must be a finite number"):
        load_config(TrainConfig, cfg)


def test_a_zero_stride_in_the_data_is_refused(tmp_path, capsys):
    from xvo.cli import main

    cfg = tmp_path / "t.yaml"
    cfg.write_text(f"data: [{{root: {tmp_path}, stride: 0}}]\nout: {tmp_path / 'run'}\n")
    assert main(["train", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "data.stride must be" in err and not (tmp_path / "run").exists()
