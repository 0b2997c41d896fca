"""Loading a checkpoint: a missing or binary sidecar and non-finite weights are named, by every loader."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from xvo.errors import InputError, MissingFileError
from xvo.model import build_model, load_model, model_config

from .corpus import (
    TINY_MODEL,
)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return build_model(model_config("small", overrides=TINY_MODEL)).eval().save(tmp_path_factory.mktemp("c") / "m.safetensors")



def test_checkpoint_without_sidecar_says_the_sidecar_is_missing(tiny_checkpoint, tmp_path):
    from xvo.model.checkpoint import read_sidecar

    w = tmp_path / "m.safetensors"
    w.write_bytes(tiny_checkpoint.read_bytes())
    with pytest.raises(MissingFileError) as info:
        read_sidecar(w)
    msg = str(info.value)
    assert msg.startswith(str(tmp_path / "m.json")) and "sidecar (model configuration) is missing" in msg
    assert "not found" not in msg


def test_binary_sidecar_is_named(tiny_checkpoint, tmp_path):
    from xvo.model.checkpoint import read_sidecar

    w = tmp_path / "m.safetensors"
    w.write_bytes(tiny_checkpoint.read_bytes())
    (tmp_path / "m.json").write_bytes(b"\x89PNG\xff\x00")
    with pytest.raises(InputError, match=r"m\.json:1: not UTF-8 text"):
        read_sidecar(w)


def test_nan_weights_are_refused_by_every_load(tiny_checkpoint, tmp_path):
    """load_weights itself checks: load_model, resume and init all go through it."""
    from xvo.model.checkpoint import load_weights

    net = load_model(tiny_checkpoint)
    with torch.no_grad():
        net.head.pose_std.fill_(float("inf"))
    bad = net.save(tmp_path / "bad.safetensors")
    with pytest.raises(InputError, match=r"bad\.safetensors: the weights hold NaN or infinite values in head\.pose_std"):
        load_model(bad)
    with pytest.raises(InputError, match="NaN or infinite"):
        load_weights(build_model(model_config("small", overrides=TINY_MODEL)), bad)

