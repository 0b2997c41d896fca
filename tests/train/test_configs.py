"""Every experiment config under configs/ loads into the typed TrainConfig and builds its model."""

from __future__ import annotations

from pathlib import Path

import pytest

from xvo.config import load_config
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
