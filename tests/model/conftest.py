"""Fixtures of the model tests: small networks built once per session (building is cheap,
but the tests stay independent of each other's parameter updates by building fresh ones
where they train)."""

from __future__ import annotations

import pytest
import torch

from xvo.model import XVO, build_model, model_config


@pytest.fixture(scope="module")
def small_teacher() -> XVO:
    torch.manual_seed(0)
    return build_model(model_config("small")).eval()


@pytest.fixture(scope="module")
def small_student() -> XVO:
    torch.manual_seed(0)
    return build_model(model_config("small", aux=["audio", "seg", "flow", "depth"])).eval()
