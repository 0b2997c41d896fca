"""Weights files of the auxiliary labellers: where they are looked up, how they are read, and
what identifies them.

Lookup (:func:`find_weights`): the file the user names (``--weights FILE``), else torchvision's
own cache (``torch.hub.get_dir()/checkpoints/<torchvision's file name>``, where
``torchvision.models`` puts what it downloads). Nothing is downloaded unless the caller asks for
it (``xvo label --download``). A file that is absent is a :class:`MissingFileError` naming the
file and how to get it.

Reading (:func:`load_state_dict`): ``.safetensors`` through safetensors, anything else through
``torch.load(weights_only=True)``, which rebuilds tensors and containers and refuses every other
object: an untrusted file cannot run code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ...errors import InputError, MissingFileError
from ...model.safeload import check_torch_archive


def file_sha256(path: str | Path, what: str = "weights file") -> str:
    """``sha256:<hex>`` of a file: what identifies a teacher or a labeller's weights; an
    unreadable file is an :class:`InputError` naming it and ``what`` it is."""
    from ...fileio import file_sha256 as hex_sha256

    return "sha256:" + hex_sha256(path, what)


def hub_cache_dir() -> Path:
    """torchvision's download cache: ``torch.hub.get_dir()/checkpoints``."""
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints"


def find_weights(explicit: str | Path | None, cache_name: str, url: str, what: str, download: bool = False) -> Path:
    """The weights file of labeller ``what``: ``explicit`` when given, else ``cache_name`` in
    :func:`hub_cache_dir`; ``download=True`` fetches ``url`` into the cache when it is absent."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_file():
            raise MissingFileError(f"{path}: {what} weights file not found")
        return path
    cached = hub_cache_dir() / cache_name
    if cached.is_file():
        return cached
    if download:
        import torch

        cached.parent.mkdir(parents=True, exist_ok=True)
        from ...fileio import atomic_path

        with atomic_path(cached) as tmp:
            torch.hub.download_url_to_file(url, str(tmp), progress=True)
        return cached
    raise MissingFileError(f"{cached}: {what} weights not found; pass --weights FILE, put {cache_name} "
                           f"(from {url}) in {cached.parent}, or add --download to fetch it")


def load_state_dict(path: str | Path, what: str) -> dict[str, Any]:
    """A weights file -> its ``{name: tensor}`` (a ``{"model"|"state_dict": {...}}`` wrapper is
    unwrapped, a DataParallel ``module.`` prefix removed); errors name the file."""
    import torch

    path = Path(path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd: Any = load_file(str(path))
        else:
            check_torch_archive(path)
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except InputError:
        raise
    except Exception as e:  # a truncated, foreign or unsafe file: one line, never a traceback
        reason = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise InputError(f"not a {what} weights file ({reason})", path) from None
    for key in ("model", "state_dict"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise InputError(f"not a {what} weights file (expected a dictionary of tensors)", path)
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def load_into(module: Any, path: str | Path, what: str) -> None:
    """Load ``path`` into ``module`` strictly; a key or shape mismatch names the file and the
    first few keys that differ."""
    sd = load_state_dict(path, what)
    own = module.state_dict()
    missing = [k for k in own if k not in sd]
    extra = [k for k in sd if k not in own]
    shapes = [k for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
        if extra:
            parts.append(f"{len(extra)} unexpected (e.g. {extra[:3]})")
        if shapes:
            k = shapes[0]
            parts.append(f"{len(shapes)} of another shape (e.g. {k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)})")
        raise InputError(f"does not hold {what} weights: " + "; ".join(parts), path)
    module.load_state_dict(sd, strict=True)


def require_torchvision(what: str) -> Any:
    """``import torchvision``, or a one-line error saying how to install it."""
    try:
        import torchvision
    except Exception as e:  # absent, or built for another torch (an operator-registration error)
        raise InputError(f"the {what} labeller needs torchvision ({type(e).__name__}: {str(e).splitlines()[0][:120]}); "
                         "install it with: pip install 'xvo[labellers]' (a torchvision built for your torch)") from None
    return torchvision
