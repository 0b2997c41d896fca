"""Every module's doctests run here, so an example in a docstring cannot silently go stale."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import xvo

# __main__ runs the CLI on import; everything else is importable without side effects
MODULES = sorted(m.name for m in pkgutil.walk_packages(xvo.__path__, "xvo.") if not m.name.endswith("__main__"))


def test_every_module_is_found():
    # guards the discovery itself: a broken walk would make the test below vacuous
    assert {"xvo.config", "xvo.fisher", "xvo.eval.metrics", "xvo.model.xvo", "xvo.synth.generate"} <= set(MODULES)
    assert len(MODULES) > 40


@pytest.mark.parametrize("name", ["xvo", *MODULES])
def test_doctests(name):
    # import_module, not attribute access: xvo.eval.align the attribute is the function
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS, report=False)
    # the failing examples are printed above (captured stdout)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {name} failed"
