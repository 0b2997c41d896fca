"""Tiny synthetic datasets (the real common layout, written by xvo synth) for the training tests."""

from __future__ import annotations

import pytest

from xvo.synth.generate import generate_sequence

TINY_MODEL = ["input_size=[48,80]"]  # the small network at a quarter of its input: same structure, fast


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Root with sequences 00, 01 (poses, depth, flow, mask, audio), 8 frames each, ~124 x 38 px."""
    root = tmp_path_factory.mktemp("tiny") / "data"
    for k, name in enumerate(["00", "01"]):
        generate_sequence("kitti", 8, scale=0.1, seed=k, out_root=root, seq_name=name)
    return root
