"""Typed configuration: dataclasses loaded from YAML and overridden from the command line.

>>> from dataclasses import dataclass, field
>>> @dataclass
... class Opt:
...     lr: float = 1e-3
...     tasks: list[str] = field(default_factory=list)
>>> apply_overrides(Opt(), ["lr=5e-4", "tasks=[audio, seg]"])
Opt(lr=0.0005, tasks=['audio', 'seg'])
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import InputError

T = TypeVar("T")

# YAML 1.1 (PyYAML) reads 5e-4, 1E3 and -2e-3 as strings (its floats need a dot and a signed
# exponent), so number fields also take strings written as decimal literals.
_FLOAT = re.compile(r"[-+]?(?:\d[\d_]*\.?[\d_]*|\.\d[\d_]*)(?:[eE][-+]?\d+)?")
_INT = re.compile(r"[-+]?\d[\d_]*")


def check_range(name: str, value: float | int | None, low: float, high: float = math.inf, *,
                low_open: bool = False, optional: bool = False) -> None:
    """Raise :class:`InputError` naming ``name`` unless ``value`` is a finite number in [low, high]
    (``(low, high]`` with ``low_open``; None allowed with ``optional``): NaN, infinities and absurd
    magnitudes stop a config when it is built, not as a traceback or a silent no-op later."""
    if value is None and optional:
        return
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bound = f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]"
        raise InputError(f"{name} must be a finite number in {bound}, got {value!r}")



def check_int(name: str, value: int, low: int, high: int) -> None:
    """``value`` an integer in [low, high] (a bool or a float is not one)."""
    check_range(name, value, low, high)
    if not isinstance(value, int):
        raise InputError(f"{name} must be an integer, got {value!r}")


def check_ints(name: str, values, low: int, high: int) -> None:
    """Every entry of the sequence ``values`` an integer in [low, high], named ``name[k]``."""
    for k, v in enumerate(values):
        check_int(f"{name}[{k}]", v, low, high)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except InputError:
                continue
        raise InputError(f"{where}: {value!r} does not fit {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise InputError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise InputError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args, strict=True))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, where) for v in value]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{where}: expected a mapping, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_coerce(k, kt, where): _coerce(v, vt, where) for k, v in value.items()}
    return _coerce_scalar(value, tp, where)


def _coerce_scalar(value: Any, tp: Any, where: str) -> Any:
    """``value`` as a bool, float, int, str or Path (numbers may come as text: a CLI override)."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise InputError(f"{where}: expected true or false, got {value!r}")
    if tp is float:
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            return float(value.strip().replace("_", ""))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, str) and _INT.fullmatch(value.strip()):
            return int(value.strip().replace("_", ""))
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from a (nested) mapping; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - names
    if unknown:
        raise InputError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> dict[str, Any]:
    """Dataclass -> plain nested dict (for YAML / JSON)."""
    return dataclasses.asdict(obj)


def apply_overrides(cfg: T, overrides: list[str]) -> T:
    """Apply ``key.sub=value`` overrides (values parsed as YAML) to a dataclass instance."""
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise InputError(f"override {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        node = data
        parts = key.strip().split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise InputError(f"override {item!r}: {p!r} is not a section")
            node = node[p]
        if parts[-1] not in node:
            raise InputError(f"override {item!r}: unknown key {parts[-1]!r}; known: {sorted(node)}")
        node[parts[-1]] = value
    return from_dict(type(cfg), data)


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """Defaults of ``cls``, updated by the YAML file at ``path``, then by ``overrides``."""
    cfg = cls()
    if path is not None:
        merged = deep_update(to_dict(cfg), read_yaml(path))
        cfg = from_dict(cls, merged, where=str(path))
    return apply_overrides(cfg, overrides or [])


def read_yaml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The top-level mapping of the YAML file ``path`` (empty file: ``{}``).

    A missing or unreadable file, invalid YAML or another top level is an :class:`InputError`
    of one line naming the file (and the line of a syntax error)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such {what} file", path)
    from .fileio import read_text

    text = read_text(path, f"YAML {what}")
    try:
        data = yaml.safe_load(text) or {}
    except RecursionError:
        raise InputError("YAML nested too deeply", path) from None
    except yaml.YAMLError as e:
        message, line = _yaml_problem(e)
        raise InputError(message, path, line) from None
    if not isinstance(data, dict):
        raise InputError("expected a mapping at the top level", path)
    return data


def _yaml_problem(e: yaml.YAMLError) -> tuple[str, int | None]:
    """(one-line message, 1-based line) of a YAML error; str(e) spans several lines."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None)
    if problem is None:
        return "invalid YAML: " + " ".join(str(e).split()), None
    context = getattr(e, "context", None)
    where = "" if mark is None else f", column {mark.column + 1}"
    return f"invalid YAML: {problem}{f' ({context})' if context else ''}{where}", None if mark is None else mark.line + 1


def deep_update(base: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``new`` merged in, recursively for mappings (neither is modified).

    >>> deep_update({"optim": {"lr": 1, "name": "sgd"}, "seed": 0}, {"optim": {"lr": 2}})
    {'optim': {'lr': 2, 'name': 'sgd'}, 'seed': 0}
    """
    out = dict(base)
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_update(out[k], v)
        else:
            out[k] = v
    return out
