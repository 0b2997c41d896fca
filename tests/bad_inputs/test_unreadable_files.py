"""Files the OS will not read, broken image headers, and errors raised in DataLoader workers: one line each."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from xvo import layout
from xvo.cli import main, one_line
from xvo.errors import InputError

from .corpus import (
    ROOT,
    Workspace,
    check_rejected,
    error_lines,
    kitti,
)

# --------------------------------------------------------------------------- unreadable files


def test_broken_png_header_is_one_line_without_opencvs_own_log(tmp_path, capfd, monkeypatch):
    """The bug: OpenCV wrote "[ WARN:0@0.3] ... PNG input buffer is incomplete" and "[ERROR:0@0.3]
    ... readHeader" to the terminal (fd 2, past Python's sys.stderr) before the project's line."""
    from cv2.utils import logging as cv_logging

    monkeypatch.delenv("OPENCV_LOG_LEVEL", raising=False)
    cv_logging.setLogLevel(cv_logging.LOG_LEVEL_WARNING)  # OpenCV's default, as a fresh process has it
    seq = tmp_path / "ds" / "sequences" / "00"
    for i in range(3):
        layout.write_image(seq / "image_2" / layout.frame_name(i), np.full((16, 24, 3), 40 * i, np.uint8))
    (seq / "times.txt").write_text("0\n0.1\n0.2\n")
    (seq / "image_2" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR")
    capfd.readouterr()
    assert main(["label", "--data", str(tmp_path / "ds"), "--aux", "flow", "--quiet"]) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "000001.png: unreadable or corrupt image" in err and "WARN" not in err, err


@pytest.mark.skipif(ROOT, reason="file permissions do not stop root")
def test_unreadable_input_file_is_one_line(tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv = kitti(ws)
    calib = layout.SequencePaths(ws.p("kitti"), "00").calib
    calib.chmod(0)
    try:
        check_rejected(ws, argv, ["00/calib.txt", "permission denied"], capsys)
    finally:
        calib.chmod(0o644)


def test_permission_denied_anywhere_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    """As root (CI containers) permissions cannot be revoked: the OS error is injected where the
    file is opened, the path every command's reads go through."""
    ws = Workspace(tmp_path)
    argv = kitti(ws)
    calib = layout.SequencePaths(ws.p("kitti"), "00").calib
    real = Path.read_bytes

    def read_bytes(self):
        if self == calib:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    check_rejected(ws, argv, ["00/calib.txt", "permission denied"], capsys)


def test_os_error_outside_checked_reads_is_one_line(tmp_path, capsys, monkeypatch):
    """An OSError on a named file that no reader checked (here: linking a frame into --out)
    still ends as one line naming the file, exit 2."""
    import xvo.data.convert as conv

    ws = Workspace(tmp_path)
    argv = kitti(ws)

    def symlink(src, dst, *a, **k):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(conv.os, "symlink", symlink)
    check_rejected(ws, argv, ["out/sequences/00/image_2/000000.png", "permission denied"], capsys)


# --------------------------------------------------------------------------- DataLoader worker errors


class _BrokenDataset:
    def __init__(self, path: str):
        self.path = path

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int):

        raise InputError("unreadable or corrupt image", self.path)


def test_dataloader_worker_error_is_unwrapped_to_one_line(tmp_path):
    from torch.utils.data import DataLoader


    loader = DataLoader(_BrokenDataset(str(tmp_path / "000003.png")), batch_size=2, num_workers=1)
    with pytest.raises(InputError) as info:
        next(iter(loader))
    wrapped = str(info.value)
    assert "DataLoader worker" in wrapped and "\n" in wrapped  # what torch re-raises
    assert one_line(wrapped) == f"{tmp_path / '000003.png'}: unreadable or corrupt image"


def test_dataloader_worker_error_through_the_cli(tmp_path, capsys, monkeypatch):
    """The top level prints the worker's one line, not its traceback."""
    from torch.utils.data import DataLoader

    import xvo.cli.train as train_cli

    def fake_train(args):
        next(iter(DataLoader(_BrokenDataset(str(tmp_path / "bad.png")), batch_size=2, num_workers=1)))

    monkeypatch.setattr(train_cli, "run", fake_train)
    assert main(["train", "--config", "x.yaml"]) == 2
    err = capsys.readouterr().err
    assert error_lines(err) == [f"xvo train: error: {tmp_path / 'bad.png'}: unreadable or corrupt image"], err
