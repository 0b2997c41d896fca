"""Where the real data of ../shared/data lives, and how tests skip when it is absent.

Import from here (``from realdata import shared_file``), not from ``conftest``: test
sub-packages have conftest modules of their own.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("XVO_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_file(relative: str) -> Path:
    """A file under ../shared/data, or skip naming the missing file."""
    p = SHARED_DATA / relative
    if not p.exists():
        pytest.skip(f"real data file not found: {p}")
    return p


def benchmark_module(name: str):
    """``benchmarks/<name>.py`` loaded as a module (the scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"bench_{name}", REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
