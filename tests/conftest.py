"""Shared fixtures. Real data lives in ../shared/data beside the repository (never copied in)."""

from __future__ import annotations

from pathlib import Path

import pytest

from realdata import SHARED_DATA, shared_file  # noqa: F401  (re-exported for old imports)


def _keep_tests_light() -> None:
    # Two cores shared with xdist workers: one thread per worker avoids oversubscription.
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


_keep_tests_light()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; tests using it skip with a clear reason where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA} (set XVO_SHARED_DATA or place ../shared/data)")
    return SHARED_DATA


def pytest_collection_modifyitems(config, items):
    """The tests marked ``slow`` (minutes each) run first: under ``pytest -n 2`` each worker
    starts on a long one and the short tests fill in around them, instead of one worker
    finishing a long test alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: order kept otherwise
