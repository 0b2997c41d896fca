"""Reading PyTorch pickle checkpoints (``torch.save`` files) without running anything in them.

A ``torch.save`` file is a pickle, and unpickling can call any function the file names
(``os.system`` included). ``torch.load(weights_only=True)`` is safe but refuses the released
XVO checkpoints, which pickle a whole ``StepLR`` scheduler object. :func:`load_checkpoint`
uses a restricted unpickler instead:

- tensors, storages and plain containers are rebuilt with the few torch and standard-library
  functions that do only that (:data:`REBUILDERS`);
- objects of training-state classes (``torch.optim.*`` optimisers and schedulers, NumPy
  scalars) become inert :class:`Opaque` records: their class is never imported or called;
- any other global (``os.system``, ``builtins.eval``, ``subprocess.Popen``, ...) makes the load
  fail with :class:`UnsafeCheckpointError`, before anything of it has run.

A zip file is first checked for the plain ``torch.save`` layout (:func:`check_torch_archive`):
``torch.load`` hands a TorchScript archive to ``torch.jit.load``, which runs the archive's own
code (a scripted ``__setstate__``) and never asks the unpickler, so such archives are refused
before ``torch.load`` sees them.
"""

from __future__ import annotations

import _compat_pickle
import collections
import pickle
import types
import zipfile
from pathlib import Path
from typing import Any

from ..errors import InputError

REBUILDERS: frozenset[str] = frozenset({
    "torch._utils._rebuild_tensor", "torch._utils._rebuild_tensor_v2", "torch._utils._rebuild_tensor_v3",
    "torch._utils._rebuild_parameter", "torch._utils._rebuild_parameter_with_state",
    "torch.Size", "torch.device", "torch.serialization._get_layout",
    "collections.OrderedDict", "collections.defaultdict",
    "builtins.dict", "builtins.list", "builtins.set", "builtins.frozenset", "builtins.tuple", "builtins.complex",
    "builtins.bytearray", "_codecs.encode",
})
"""Globals a checkpoint may call: they build tensors and containers and do nothing else."""

INERT_MODULES: tuple[str, ...] = ("torch.optim", "numpy")
"""Modules whose classes and functions a checkpoint may name as data: they load as :class:`Opaque`."""

_TORCH_DTYPES = {"float32", "float64", "float16", "bfloat16", "int64", "int32", "int16", "int8", "uint8", "bool",
                 "strided", "contiguous_format", "preserve_format"}


class UnsafeCheckpointError(InputError):
    """The file names a global outside the allow-list: it is refused, nothing of it ran."""


class Opaque:
    """Stands for an object of a class the checkpoint names (e.g. a pickled ``StepLR``).

    Its class was neither imported nor called; the pickled arguments and state are kept as
    data in ``args`` and ``state``."""

    qualname = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> Opaque:
        obj = object.__new__(cls)
        obj.args, obj.state, obj.items = args, None, []
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def append(self, item: Any) -> None:
        self.items.append(item)

    def extend(self, items: Any) -> None:
        self.items.extend(items)

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items.append((key, value))

    def __repr__(self) -> str:
        return f"<opaque {self.qualname}>"


def _opaque_type(qualname: str) -> type:
    return type(qualname.rsplit(".", 1)[-1], (Opaque,), {"qualname": qualname})


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`REBUILDERS`, torch dtypes and inert names."""

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (``__builtin__.dict``: protocol 2, torch's default) as pickle maps them
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        qualname = f"{module}.{name}"
        if qualname in REBUILDERS or (module == "torch" and name in _TORCH_DTYPES):
            import importlib

            return getattr(importlib.import_module(module), name)
        if any(module == m or module.startswith(m + ".") for m in INERT_MODULES):
            return _opaque_type(qualname)
        raise UnsafeCheckpointError(
            f"refused: the file asks to run {qualname!r}, which a checkpoint has no reason to call "
            "(nothing of it was executed); if the file is yours and trusted, re-save its state dict with "
            "torch.save(checkpoint['model_state_dict'], ...) or as safetensors")


def _load(file: Any, **kwargs: Any) -> Any:
    return RestrictedUnpickler(file, **kwargs).load()


restricted_pickle = types.ModuleType("xvo_restricted_pickle")
"""A ``pickle``-like module for ``torch.load(pickle_module=...)``."""
restricted_pickle.Unpickler = RestrictedUnpickler  # type: ignore[attr-defined]
restricted_pickle.load = _load  # type: ignore[attr-defined]
restricted_pickle.__name__ = "xvo_restricted_pickle"


# The members of a ``torch.save`` zip below its one top-level folder: the pickle, its tensors'
# storages, and bookkeeping records. A TorchScript archive adds ``constants.pkl`` and ``code/``.
_ARCHIVE_RECORDS = frozenset({"data.pkl", "byteorder", "version", ".format_version", ".storage_alignment",
                              "serialization_id"})
_ARCHIVE_FOLDERS = ("data/", ".data/")


def check_torch_archive(path: str | Path) -> None:
    """Refuse a zip file at ``path`` that is not a plain ``torch.save`` archive (nothing else to do
    for a file that is no zip: the restricted unpickler or ``weights_only`` reads those).

    A TorchScript archive (``torch.jit.save``: ``constants.pkl``, ``code/``) or any zip with other
    members is an :class:`UnsafeCheckpointError` naming the file and the first odd member; a zip
    that cannot be read is an :class:`~xvo.errors.InputError`. Nothing of the file runs.
    """
    path = Path(path)
    try:
        if not zipfile.is_zipfile(path):
            with path.open("rb") as f:
                truncated = f.read(4) == b"PK\x03\x04"  # a zip's first member, but no directory at its end
            names = None
        else:
            with zipfile.ZipFile(path) as archive:
                names = archive.namelist()
    except (OSError, zipfile.BadZipFile, ValueError) as e:
        raise InputError(f"not a readable PyTorch checkpoint (a damaged zip: {e})", path) from None
    if names is None:
        if truncated:
            raise InputError("not a readable PyTorch checkpoint: a truncated zip (its directory at the end is "
                             "missing; download or copy it again)", path)
        return
    tops = {n.split("/", 1)[0] for n in names}
    pickles = [n for n in names if n.count("/") == 1 and n.endswith("/data.pkl")]
    if len(tops) != 1 or len(pickles) != 1:
        raise UnsafeCheckpointError("refused: a zip without the plain torch.save layout (one folder holding "
                                    "data.pkl); nothing of it was run", path)
    top = pickles[0].split("/", 1)[0] + "/"
    for name in names:
        rest = name[len(top):]
        if rest in _ARCHIVE_RECORDS or (rest.startswith(_ARCHIVE_FOLDERS) and "/" not in rest.split("/", 1)[1]):
            continue
        kind = "a TorchScript archive, which runs its own code when loaded" if (
            rest in ("constants.pkl", "bytecode.pkl") or rest.startswith("code/")) else "not a plain torch.save archive"
        raise UnsafeCheckpointError(f"refused: {kind} (member {name!r}); nothing of it was run. Re-save its "
                                    "state dict with torch.save(model.state_dict(), ...) or as safetensors", path)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Any:
    """The object in a ``torch.save`` file, rebuilt by :class:`RestrictedUnpickler`.

    Raises :class:`UnsafeCheckpointError` for a file that names a global outside the allow-list,
    :class:`~xvo.errors.InputError` for a missing or unreadable file.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint file not found", path)
    check_torch_archive(path)
    try:
        return torch.load(str(path), map_location=map_location, pickle_module=restricted_pickle, weights_only=False)
    except UnsafeCheckpointError as e:
        raise UnsafeCheckpointError(str(e), path) from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, TypeError, OSError) as e:
        raise InputError(f"not a readable PyTorch checkpoint ({type(e).__name__}: {e})", path) from None


def plain_state_dict(obj: Any, where: str | Path) -> dict[str, Any]:
    """``obj`` as a flat {name: tensor} dict: a state dict, or a training checkpoint's
    ``model_state_dict`` / ``state_dict``; a ``module.`` prefix (DataParallel) is removed."""
    import torch

    if isinstance(obj, dict):
        for key in ("model_state_dict", "state_dict", "model"):
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise InputError("expected a state dict (name -> tensor), or a checkpoint dict with 'model_state_dict'", where)
    state = collections.OrderedDict(obj)
    if all(k.startswith("module.") for k in state):
        state = collections.OrderedDict((k[len("module."):], v) for k, v in state.items())
    return state


__all__ = ["INERT_MODULES", "Opaque", "REBUILDERS", "RestrictedUnpickler", "UnsafeCheckpointError",
           "check_torch_archive", "load_checkpoint", "plain_state_dict", "restricted_pickle"]
