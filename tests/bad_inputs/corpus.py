"""The bad-input corpus's contract and its shared helpers: every command's cases, one
table per command in the test_<command>.py beside this file.

Every case builds a small workspace, breaks one thing, runs the command in-process and checks
the contract of docs/robustness.md:

- exit status 2, no traceback, exactly one line on stderr (``xvo CMD: error: ...``) that names
  the offending file (and its line or field where there is one);
- nothing outside ``--out`` is written: no file appears outside it;
- nothing is deleted or changed that the command did not create: every file and folder that
  existed before (sentinels beside and inside ``--out``, the inputs) is still there, unchanged.

A case waiting for a fix may be marked ``xfail(strict=True)`` with the module named: it starts
failing (XPASS) as soon as the fix lands, so the mark must go.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from data.test_convert import write_kitti
from xvo import layout
from xvo.cli import main
from xvo.geometry import make_pose
from xvo.model import load_model

TINY_MODEL = ["input_size=[48,80]"]
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


# --------------------------------------------------------------------------- the workspace


@dataclass
class Workspace:
    """``root`` holds the inputs, the command's ``out`` and sentinels that must survive."""

    root: Path
    out: Path = field(init=False)

    def __post_init__(self) -> None:
        self.out = self.root / "out"
        for name in ("outside", "victim"):
            (self.root / name).mkdir()
            (self.root / name / "keep.txt").write_text("not yours\n")

    def p(self, rel: str) -> Path:
        return self.root / rel


def snapshot(root: Path) -> dict[str, str]:
    """relative path -> content digest (files), 'dir' (folders) or the target (links)."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                with open(p, "rb") as f:
                    out[rel] = hashlib.sha1(f.read()).hexdigest()
    return out


def error_lines(err: str) -> list[str]:
    """stderr without progress bars (tqdm draws with \\r and '%|')."""
    return [seg for seg in re.split(r"[\r\n]", err) if seg.strip() and "%|" not in seg]


def check_rejected(ws: Workspace, argv: list[str], expect: list[str], capsys, out: Path | None = None) -> str:
    out = ws.out if out is None else out
    before = snapshot(ws.root)
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    lines = error_lines(err)
    assert "Traceback" not in err, err
    assert rc == 2, f"exit {rc}; stderr: {err}"
    assert len(lines) == 1, f"expected one line, got {lines}"
    line = lines[0]
    assert line.startswith(f"xvo {argv[0]}: error: "), line
    for text in expect:
        assert text in line, f"{text!r} not in {line!r}"
    after = snapshot(ws.root)
    changed = sorted(k for k, v in before.items() if after.get(k) != v)
    assert not changed, f"changed or removed what the command did not create: {changed}"
    out_rel = str(out.relative_to(ws.root))
    outside = sorted(k for k in set(after) - set(before) if not (k == out_rel or k.startswith(out_rel + os.sep)))
    assert not outside, f"written outside {out_rel}: {outside}"
    return line


# --------------------------------------------------------------------------- builders


def build_seq(root: Path, seq: str = "00", n: int = 4, poses: bool = True) -> layout.SequencePaths:
    rng = np.random.default_rng(0)
    sp = layout.SequencePaths(root, seq)
    for i in range(n):
        layout.write_image(sp.image_dir / layout.frame_name(i), rng.integers(0, 256, (40, 64, 3), dtype=np.uint8))
    layout.write_times(sp.times, np.arange(n) / 10)
    if poses:
        layout.write_poses(root, seq, make_pose(np.tile(np.eye(3), (n, 1, 1)), np.stack([np.zeros(n)] * 2 + [np.arange(n) * 1.0], 1)))
    return sp



def nan_checkpoint(ws: Workspace, good: Path) -> Path:


    net = load_model(good)
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    return net.save(ws.p("nan.safetensors"))


def copy_checkpoint(ws: Workspace, good: Path, name: str = "teacher") -> Path:
    dst = ws.p(f"{name}.safetensors")
    shutil.copy(good, dst)
    shutil.copy(good.with_suffix(".json"), dst.with_suffix(".json"))
    return dst



BINARY = b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe binary"


def kitti(ws: Workspace, *extra: str, calib: bytes | None = None, times: bytes | None = None,
          pose: bytes | None = None, poses: int | None = None) -> list[str]:
    write_kitti(ws.p("kitti"), poses=poses)
    sp = layout.SequencePaths(ws.p("kitti"), "00")
    if calib is not None:
        sp.calib.write_bytes(calib)
    if times is not None:
        sp.times.write_bytes(times)
    if pose is not None:
        sp.poses.write_bytes(pose)
    return ["convert", "kitti", "--dataroot", str(ws.p("kitti")), "--out", str(ws.out), *extra]


def traj(ws: Workspace, name: str, rows: list[list[float]]) -> Path:
    p = ws.p(name)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    return p


def pose_row(z: float) -> list[float]:
    return [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, z]


def params(cases: list) -> list:
    out = []
    for c in cases:
        if isinstance(c, type(pytest.param(None))):
            out.append(pytest.param(*c.values, marks=c.marks, id=c.values[0].__name__))
        else:
            out.append(pytest.param(c, id=c.__name__))
    return out



__all__ = ["BINARY", "kitti", "traj", "pose_row", "TINY_MODEL", "ROOT", "Workspace", "snapshot", "error_lines", "check_rejected", "build_seq", "nan_checkpoint", "copy_checkpoint", "params"]
