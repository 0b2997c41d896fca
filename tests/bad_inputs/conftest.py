"""The checkpoint every bad-input case of a model command starts from."""

from __future__ import annotations

from pathlib import Path

import pytest

from .corpus import TINY_MODEL


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    import torch

    from xvo.model import build_model, model_config

    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=TINY_MODEL)).eval()
    return net.save(tmp_path_factory.mktemp("ckpt") / "teacher.safetensors")


