"""The model the package ships: what ``xvo run``, ``xvo label``, :class:`xvo.stream.Odometry` and
:func:`xvo.model.load_model` use when no model is named.

It is the ``flow-cnn`` network (a plain CNN on OpenCV's DIS optical flow) trained in the synthetic
world along real driving trajectories; docs/model-card.md says what it was trained on, its
figures on synthetic and real frames, and where it fails. One command rebuilds it:

    .venv/bin/python benchmarks/default_model.py --install

>>> default_model_path().name
'default-vo.safetensors'
"""

from __future__ import annotations

from pathlib import Path

from ..errors import MissingFileError

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
DEFAULT_NAME = "default-vo"
REBUILD = "benchmarks/default_model.py --install (in the xvo repository; about 30 minutes on 2 CPU cores)"


def default_model_path(check: bool = False) -> Path:
    """The shipped checkpoint (``xvo/weights/default-vo.safetensors`` and its ``.json``).

    ``check``: raise :class:`~xvo.errors.MissingFileError` naming the file and how to rebuild it
    when the weights or their sidecar are missing (a trimmed install, a source tree without them).
    """
    path = WEIGHTS_DIR / f"{DEFAULT_NAME}.safetensors"
    if check:
        for p in (path, path.with_suffix(".json")):
            if not p.is_file():
                raise MissingFileError(f"{p}: the default model's file is missing from this install; rebuild it "
                                       f"with {REBUILD}, or name a checkpoint with --model")
    return path


__all__ = ["DEFAULT_NAME", "REBUILD", "WEIGHTS_DIR", "default_model_path"]
