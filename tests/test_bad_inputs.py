"""Bad inputs for every command, in the spirit of a fuzzing corpus.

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
import json
import os
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from xvo import layout
from xvo.cli import main, one_line
from xvo.geometry import make_pose

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data.test_convert import write_av2_log, write_kitti, write_nuscenes  # noqa: E402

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


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    import torch

    from xvo.model import XVO, model_config

    torch.manual_seed(0)
    net = XVO(model_config("small", overrides=TINY_MODEL)).eval()
    return net.save(tmp_path_factory.mktemp("ckpt") / "teacher.safetensors")


def nan_checkpoint(ws: Workspace, good: Path) -> Path:
    import torch

    from xvo.model import XVO

    net = XVO.from_pretrained(good)
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    return net.save(ws.p("nan.safetensors"))


def copy_checkpoint(ws: Workspace, good: Path, name: str = "teacher") -> Path:
    dst = ws.p(f"{name}.safetensors")
    shutil.copy(good, dst)
    shutil.copy(good.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def nus(ws: Workspace, edit: Callable[[dict], None] | None = None, raw: dict[str, bytes] | None = None) -> list[str]:
    """A two-scene nuScenes tree with ``edit`` applied to its tables (or ``raw`` bytes written)."""
    tables = write_nuscenes(ws.p("nus"))
    if edit is not None:
        edit(tables)
        for name, recs in tables.items():
            (ws.p("nus/v1.0-mini") / f"{name}.json").write_text(json.dumps(recs))
    for name, data in (raw or {}).items():
        (ws.p("nus/v1.0-mini") / f"{name}.json").write_bytes(data)
    return ["convert", "nuscenes", "--dataroot", str(ws.p("nus")), "--version", "v1.0-mini", "--out", str(ws.out), "--quiet"]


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


def scene(k: int, **fields):
    def edit(t: dict) -> None:
        t["scene"][k].update(fields)
    return edit


def first_cam_front(t: dict) -> dict:
    return next(r for r in t["sample_data"] if r["calibrated_sensor_token"] == "c_cf")


# --------------------------------------------------------------------------- convert nuscenes

BINARY = b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe binary"


def _nus_cases() -> list:
    def traversal_scene(ws):
        # scene-0001 named so that out/sequences/<name> is ws/victim: it must not be touched
        return nus(ws, scene(0, name="../../victim")), ["scene.json", "record 0: field 'name'", "../../victim"]

    def empty_scene(ws):
        build_seq(ws.out, "unrelated")  # a sequence of another dataset that must survive
        return nus(ws, scene(0, name="")), ["scene.json", "record 0: field 'name'", "empty name"]

    def dot_scene(ws):
        build_seq(ws.out, "unrelated")
        return nus(ws, scene(1, name=".")), ["scene.json", "record 1: field 'name'"]

    def slash_scene(ws):
        return nus(ws, scene(0, name="a/b")), ["scene.json", "path separator"]

    def hidden_scene(ws):
        return nus(ws, scene(0, name=".ingest-tmp")), ["scene.json", "starts with '.'"]

    def nonstring_scene(ws):
        return nus(ws, scene(0, name=7)), ["scene.json", "record 0: field 'name' must be a string"]

    def duplicate_scene(ws):
        return nus(ws, scene(1, name="scene-0001")), ["scene.json", "scene-0001", "one folder each"]

    def absolute_filename(ws):
        secret = ws.p("outside/keep.txt")

        def edit(t):
            first_cam_front(t)["filename"] = str(secret)
        return nus(ws, edit), ["sample_data.json", "field 'filename'", "relative path inside --dataroot"]

    def dotdot_filename(ws):
        def edit(t):
            first_cam_front(t)["filename"] = "samples/../../outside/keep.txt"
        return nus(ws, edit), ["sample_data.json", "field 'filename'", ".."]

    def backslash_filename(ws):
        def edit(t):
            first_cam_front(t)["filename"] = "..\\outside\\keep.txt"
        return nus(ws, edit), ["sample_data.json", "field 'filename'"]

    def rotation_abc(ws):
        def edit(t):
            t["ego_pose"][0]["rotation"] = "abc"
        return nus(ws, edit), ["ego_pose.json", "record 0: field 'rotation' must be a list of 4 finite numbers", "'abc'"]

    def rotation_short(ws):
        def edit(t):
            t["calibrated_sensor"][0]["rotation"] = [1, 0, 0]
        return nus(ws, edit), ["calibrated_sensor.json", "record 0: field 'rotation'"]

    def translation_huge(ws):
        def edit(t):
            for r in t["ego_pose"]:
                r["translation"] = [1e300, 0, 0]
        return nus(ws, edit), ["ego_pose.json", "translation within"]

    def timestamp_soon(ws):
        def edit(t):
            t["sample_data"][0]["timestamp"] = "soon"
        return nus(ws, edit), ["sample_data.json", "field 'timestamp' must be an integer", "'soon'"]

    def timestamp_bool(ws):
        def edit(t):
            t["sample"][0]["timestamp"] = True
        return nus(ws, edit), ["sample.json", "record 0: field 'timestamp'"]

    def timestamp_huge(ws):
        def edit(t):
            t["sample_data"][0]["timestamp"] = 10**30
        return nus(ws, edit), ["sample_data.json", "field 'timestamp'"]

    def intrinsic_ragged(ws):
        def edit(t):
            t["calibrated_sensor"][0]["camera_intrinsic"] = [[1266.4, 0.0], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
        return nus(ws, edit), ["calibrated_sensor.json", "record 0: field 'camera_intrinsic'"]

    def intrinsic_zero(ws):
        def edit(t):
            t["calibrated_sensor"][0]["camera_intrinsic"] = [[0.0, 0, 0], [0, 0, 0], [0, 0, 1.0]]
        return nus(ws, edit), ["calibrated_sensor.json", "camera_intrinsic", "fx, fy > 0"]

    def token_number(ws):
        def edit(t):
            t["sensor"][0]["token"] = 5
        return nus(ws, edit), ["sensor.json", "record 0: field 'token' must be a string"]

    def key_frame_string(ws):
        def edit(t):
            t["sample_data"][0]["is_key_frame"] = "yes"
        return nus(ws, edit), ["sample_data.json", "field 'is_key_frame' must be true or false"]

    def width_string(ws):
        def edit(t):
            t["sample_data"][0]["width"] = "wide"
        return nus(ws, edit), ["sample_data.json", "field 'width' must be an integer"]

    def record_not_object(ws):
        def edit(t):
            t["log"].append(42)
        return nus(ws, edit), ["log.json", "record 2: expected a JSON object"]

    def table_binary(ws):
        return nus(ws, raw={"scene": BINARY}), ["scene.json:1", "not UTF-8"]

    def table_object(ws):
        return nus(ws, raw={"sample": b'{"token": "x"}'}), ["sample.json", "expected a JSON array"]

    def table_truncated(ws):
        return nus(ws, raw={"ego_pose": b'[{"token": "ego1_0", "timestamp": 15'}), ["ego_pose.json:1", "invalid JSON"]

    def table_nested(ws):
        return nus(ws, raw={"log": b"[" * 100000}), ["log.json", "nested too deeply"]

    def table_empty(ws):
        return nus(ws, raw={"sensor": b""}), ["sensor.json", "invalid JSON"]

    def out_is_file(ws):
        argv = nus(ws)
        ws.out.write_text("a file\n")
        return argv, [str(ws.out), "must be a folder"]

    def out_under_file(ws):
        argv = nus(ws)
        ws.p("afile").write_text("x")
        argv[argv.index("--out") + 1] = str(ws.p("afile/out"))
        return argv, ["afile", "is a file"]

    def foreign_sequence(ws):
        build_seq(ws.out, "scene-0001")  # same name, not written by the converter: never deleted
        return nus(ws), ["scene-0001", "not written by xvo convert nuscenes", "refusing to delete"]

    def foreign_pose_file(ws):
        ws.p("out/poses").mkdir(parents=True)
        ws.p("out/poses/scene-0001.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
        return nus(ws), ["poses/scene-0001.txt", "without its sequence"]

    def meta_binary(ws):
        build_seq(ws.out, "scene-0001")
        layout.SequencePaths(ws.out, "scene-0001").meta.write_bytes(BINARY)
        return nus(ws), ["scene-0001/meta.json:1", "not UTF-8"]

    def meta_not_object(ws):
        build_seq(ws.out, "scene-0001")
        layout.SequencePaths(ws.out, "scene-0001").meta.write_text("[1, 2]\n")
        return nus(ws), ["scene-0001/meta.json", "expected a JSON object"]

    return [traversal_scene, empty_scene, dot_scene, slash_scene, hidden_scene, nonstring_scene, duplicate_scene,
            absolute_filename, dotdot_filename, backslash_filename, rotation_abc, rotation_short, translation_huge,
            timestamp_soon, timestamp_bool, timestamp_huge, intrinsic_ragged, intrinsic_zero, token_number,
            key_frame_string, width_string, record_not_object, table_binary, table_object, table_truncated,
            table_nested, table_empty, out_is_file, out_under_file, foreign_sequence, foreign_pose_file,
            meta_binary, meta_not_object]


# --------------------------------------------------------------------------- convert kitti


def _kitti_cases() -> list:
    def traversal_seqs(ws):
        return kitti(ws, "--seqs", "../../victim"), ["--seqs", "../../victim", "path separator"]

    def empty_seqs(ws):
        build_seq(ws.out, "unrelated")
        return kitti(ws, "--seqs", ""), ["--seqs", "empty name"]

    def dotdot_seqs(ws):
        return kitti(ws, "--seqs", ".."), ["--seqs", "'..'"]

    def camera_traversal(ws):
        return kitti(ws, "--camera", "../../../outside"), ["--camera", "path separator"]

    def calib_binary(ws):
        return kitti(ws, calib=BINARY), ["00/calib.txt:1", "not UTF-8"]

    def calib_garbage_text(ws):
        return kitti(ws, calib=b"hello world\nthis is not a calibration\n"), ["00/calib.txt:1", "KEY: numbers"]

    def calib_words(ws):
        return kitti(ws, calib=b"P0: a b c\n"), ["00/calib.txt:1", "not numbers after P0"]

    def calib_short(ws):
        return kitti(ws, calib=b"P2: 1 0 0 0 0 1 0 0 0 0 1\n"), ["00/calib.txt:1", "P2 needs 12 numbers, found 11"]

    def calib_nan(ws):
        return kitti(ws, calib=b"P2: nan 0 0 0 0 1 0 0 0 0 1 0\n"), ["00/calib.txt:1", "NaN or infinite"]

    def calib_zero_focal(ws):
        return kitti(ws, calib=b"P2: 0 0 0 0 0 0 0 0 0 0 0 0\n"), ["00/calib.txt:1", "not a camera matrix"]

    def calib_no_p(ws):
        return kitti(ws, calib=b"Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n"), ["00/calib.txt", "no P2 (or P0) line"]

    def times_binary(ws):
        return kitti(ws, times=b"0.0\n\xff\xfe\n"), ["00/times.txt:2", "not UTF-8"]

    def times_word(ws):
        return kitti(ws, times=b"0.0\nsoon\n0.2\n0.3\n"), ["00/times.txt:2", "not a time"]

    def times_backwards(ws):
        return kitti(ws, times=b"0.0\n0.2\n0.1\n0.3\n"), ["00/times.txt:3", "not strictly increasing"]

    def times_inf(ws):
        return kitti(ws, times=b"0.0\ninf\n0.2\n0.3\n"), ["00/times.txt:2", "NaN or infinite"]

    def pose_binary(ws):
        return kitti(ws, pose=BINARY), ["poses/00.txt", "not a text file"]

    def pose_count(ws):
        return kitti(ws, poses=3), ["00.txt", "3 poses for 4 frames"]

    def pose_nan(ws):
        return kitti(ws, pose=b"1 0 0 0 0 1 0 0 0 0 1 nan\n" * 4), ["poses/00.txt:1", "NaN or infinite"]

    def out_is_file(ws):
        argv = kitti(ws)
        ws.out.write_text("x")
        return argv, [str(ws.out), "must be a folder"]

    def foreign_sequence(ws):
        build_seq(ws.out, "00")
        return kitti(ws), ["out/sequences/00", "not written by xvo convert kitti", "refusing to delete"]

    def unknown_seq(ws):
        return kitti(ws, "--seqs", "99"), ["no such KITTI sequence(s) ['99']"]

    return [traversal_seqs, empty_seqs, dotdot_seqs, camera_traversal, calib_binary, calib_garbage_text, calib_words,
            calib_short, calib_nan, calib_zero_focal, calib_no_p, times_binary, times_word, times_backwards, times_inf,
            pose_binary, pose_count, pose_nan, out_is_file, foreign_sequence, unknown_seq]


# --------------------------------------------------------------------------- convert argoverse2


def _av2(ws: Workspace, *extra: str) -> list[str]:
    pytest.importorskip("pyarrow")
    write_av2_log(ws.p("av2"))
    return ["convert", "argoverse2", "--dataroot", str(ws.p("av2")), "--out", str(ws.out), "--quiet", *extra]


def _av2_cases() -> list:
    def traversal_logs(ws):
        return _av2(ws, "--logs", "../../victim"), ["--logs", "../../victim", "path separator"]

    def empty_logs(ws):
        build_seq(ws.out, "unrelated")
        return _av2(ws, "--logs", ""), ["--logs", "empty name"]

    def dotdot_logs(ws):
        return _av2(ws, "--logs", ".."), ["--logs", "'..'"]

    def out_is_file(ws):
        argv = _av2(ws)
        ws.out.write_text("x")
        return argv, [str(ws.out), "must be a folder"]

    def feather_garbage(ws):
        argv = _av2(ws)
        next(ws.p("av2/test").iterdir()).joinpath("city_SE3_egovehicle.feather").write_bytes(BINARY)
        return argv, ["city_SE3_egovehicle.feather", "unreadable feather table"]

    def foreign_sequence(ws):
        argv = _av2(ws)
        build_seq(ws.out, next(ws.p("av2/test").iterdir()).name)
        return argv, ["not written by xvo convert argoverse2", "refusing to delete"]

    return [traversal_logs, empty_logs, dotdot_logs, out_is_file, feather_garbage, foreign_sequence]


# --------------------------------------------------------------------------- ingest


def _ingest_cases() -> list:
    def video(ws):
        from data.conftest import encode_video

        return encode_video(ws.p("v.mp4"), n=5, fps=10)

    def argv(ws, src):
        return ["ingest", str(src), "--out", str(ws.out), "--quiet"]

    def out_is_file(ws):
        a = argv(ws, video(ws))
        ws.out.write_text("x")
        return a, [str(ws.out), "must be a folder"]

    def out_under_file(ws):
        a = argv(ws, video(ws))
        ws.p("afile").write_text("x")
        a[a.index("--out") + 1] = str(ws.p("afile/out"))
        return a, ["afile", "is a file"]

    def text_as_video(ws):
        ws.p("notes.mp4").write_text("this is not a video\n")
        return argv(ws, ws.p("notes.mp4")), ["notes.mp4", "cannot open video"]

    def empty_video(ws):
        ws.p("empty.mp4").write_bytes(b"")
        return argv(ws, ws.p("empty.mp4")), ["empty.mp4"]

    def foreign_sequence(ws):
        src = video(ws)
        build_seq(ws.out, "v")  # the user's own sequence of that name, no meta.json
        return argv(ws, src), ["sequences/v", "not written by xvo ingest"]

    def meta_binary(ws):
        src = video(ws)
        build_seq(ws.out, "v")
        layout.SequencePaths(ws.out, "v").meta.write_bytes(BINARY)
        return argv(ws, src), ["v/meta.json:1", "not UTF-8"]

    def meta_not_object(ws):
        src = video(ws)
        build_seq(ws.out, "v")
        layout.SequencePaths(ws.out, "v").meta.write_text('"complete"\n')
        return argv(ws, src), ["v/meta.json", "expected a JSON object at the top level, got a string"]

    def missing_input(ws):
        return argv(ws, ws.p("nothere.mp4")), ["nothere.mp4", "no such video file or folder"]

    return [out_is_file, out_under_file, text_as_video, empty_video, foreign_sequence, meta_binary,
            meta_not_object, missing_input]


# --------------------------------------------------------------------------- synth


def _traj(ws: Workspace, name: str, rows: list[list[float]]) -> Path:
    p = ws.p(name)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    return p


def _pose_row(z: float) -> list[float]:
    return [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, z]


def _synth_cases() -> list:
    def argv(ws, *extra):
        return ["synth", "--preset", "kitti", "--scale", "0.05", "--out", str(ws.out), "--quiet", *extra]

    def trajectory_1e300(ws):
        t = _traj(ws, "big.txt", [_pose_row(0), _pose_row(1e300), _pose_row(2e300)])
        return argv(ws, "--trajectory", str(t)), ["big.txt", "pose 1", "beyond"]

    def trajectory_jump(ws):
        t = _traj(ws, "jump.txt", [_pose_row(0), _pose_row(1.0), _pose_row(20_000.0)])
        return argv(ws, "--trajectory", str(t)), ["jump.txt", "pose 1 -> 2", "jumps"]

    def trajectory_too_long(ws):
        t = _traj(ws, "long.txt", [_pose_row(40.0 * k) for k in range(600)])
        return argv(ws, "--trajectory", str(t)), ["long.txt", "km long"]

    def trajectory_dotdot_name(ws):
        # a file named '...txt' has the stem '..': as a sequence name it would be --out itself
        _traj(ws, "trajs/...txt", [_pose_row(0), _pose_row(1)])
        return argv(ws, "--trajectory", str(ws.p("trajs"))), ["...txt", "sequence name", "'..'"]

    def trajectory_binary(ws):
        ws.p("bin.txt").write_bytes(BINARY)
        return argv(ws, "--trajectory", str(ws.p("bin.txt"))), ["bin.txt", "not a text file"]

    def trajectory_nan(ws):
        t = _traj(ws, "nan.txt", [_pose_row(0), _pose_row(float("nan"))])
        return argv(ws, "--trajectory", str(t)), ["nan.txt:2", "NaN or infinite"]

    def device_foo(ws):
        return argv(ws, "--frames", "2", "--device", "foo"), ["--device 'foo'", "unknown device"]

    def device_mps(ws):
        return argv(ws, "--frames", "2", "--device", "meta"), ["--device 'meta'"]

    def out_is_file(ws):
        ws.out.write_text("x")
        return argv(ws, "--frames", "2"), [str(ws.out), "must be a folder"]

    def frames_one(ws):
        return argv(ws, "--frames", "1"), ["--frames must lie in 2-1000000, got 1"]

    def sequences_zero(ws):
        return argv(ws, "--frames", "2", "--sequences", "0"), ["--sequences must be at least 1"]

    def preset_unknown(ws):
        a = argv(ws, "--frames", "2")
        a[a.index("kitti")] = "mars"
        return a, ["mars"]

    def foreign_sequence(ws):
        build_seq(ws.out, "00")
        return argv(ws, "--frames", "2", "--no-audio"), ["sequences/00", "not written by xvo synth"]

    return [trajectory_1e300, trajectory_jump, trajectory_too_long, trajectory_dotdot_name, trajectory_binary,
            trajectory_nan, device_foo, device_mps, out_is_file, frames_one, sequences_zero, preset_unknown,
            foreign_sequence]


# --------------------------------------------------------------------------- label


def _label_cases() -> list:
    def data(ws):
        build_seq(ws.out, "00", poses=False)
        build_seq(ws.out, "01", poses=False)
        return ws.out

    def argv(ws, model, *extra):
        return ["label", "--model", str(model), "--data", str(ws.out), "--device", "cpu", *extra]

    def nan_weights(ws, ckpt):
        data(ws)
        return argv(ws, nan_checkpoint(ws, ckpt)), ["nan.safetensors", "NaN or infinite"]

    def no_sidecar(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").unlink()
        return argv(ws, m), ["teacher.json", "sidecar (model configuration) is missing", "teacher.safetensors are there"]

    def sidecar_binary(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").write_bytes(BINARY)
        return argv(ws, m), ["teacher.json:1", "not UTF-8"]

    def sidecar_list(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").write_text("[]\n")
        return argv(ws, m), ["teacher.json", "expected a JSON object"]

    def sidecar_foreign(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").write_text('{"format": "something else"}\n')
        return argv(ws, m), ["teacher.json", "not an xvo checkpoint sidecar"]

    def weights_truncated(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.write_bytes(m.read_bytes()[:1000])
        return argv(ws, m), ["teacher.safetensors", "cannot read safetensors"]

    def weights_text(ws, ckpt):
        data(ws)
        m = copy_checkpoint(ws, ckpt)
        m.write_text("not weights\n")
        return argv(ws, m), ["teacher.safetensors", "cannot read safetensors"]

    def no_checkpoint(ws, ckpt):
        data(ws)
        return argv(ws, ws.p("absent.safetensors")), ["absent.safetensors", "checkpoint file not found"]

    def batch_zero(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--batch", "0"), ["--batch must be at least 1"]

    def tau_nan(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--tau", "nan"), ["--tau must be a finite number"]

    def keep_two(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--keep", "2"), ["--keep must lie in (0, 1]"]

    def device_foo(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--device", "foo"), ["unknown device 'foo'"]

    def traversal_seqs(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--seqs", "../../victim"), ["sequence name '../../victim'", "path separator"]

    def empty_seqs(ws, ckpt):
        data(ws)
        return argv(ws, ckpt, "--seqs", ""), ["sequence name ''", "empty name"]

    def marker_binary(ws, ckpt):
        data(ws)
        ws.p("out/pseudo").mkdir()
        ws.p("out/pseudo/teacher.json").write_bytes(BINARY)
        return argv(ws, ckpt), ["pseudo/teacher.json:1", "not UTF-8"]

    def marker_list(ws, ckpt):
        data(ws)
        ws.p("out/pseudo").mkdir()
        ws.p("out/pseudo/teacher.json").write_text("[]")
        return argv(ws, ckpt), ["pseudo/teacher.json", "expected a JSON object"]

    def marker_number(ws, ckpt):
        data(ws)
        ws.p("out/pseudo").mkdir()
        ws.p("out/pseudo/teacher.json").write_text('{"teacher": 5}')
        return argv(ws, ckpt), ["pseudo/teacher.json", "field 'teacher' must be a string"]

    def _resume_file(ws, ckpt, content: bytes):
        from xvo.train.label import teacher_fingerprint

        data(ws)
        ws.p("out/pseudo/00").mkdir(parents=True)
        ws.p("out/pseudo/teacher.json").write_text(json.dumps({"teacher": teacher_fingerprint(ckpt)}))
        ws.p("out/pseudo/00/labels.npz").write_bytes(content)
        return argv(ws, ckpt), ["pseudo/00/labels.npz", "unreadable pseudo-label archive"]

    def labels_truncated(ws, ckpt):
        import io

        buf = io.BytesIO()
        np.savez(buf, pairs=np.zeros((3, 2), np.int64), pose=np.zeros((3, 6)), fisher=np.zeros((3, 9)), entropy=np.zeros(3))
        return _resume_file(ws, ckpt, buf.getvalue()[:200])

    def labels_text(ws, ckpt):
        return _resume_file(ws, ckpt, b"these are not labels\n")

    def labels_empty(ws, ckpt):
        return _resume_file(ws, ckpt, b"")

    def data_missing(ws, ckpt):
        return argv(ws, ckpt), ["not a dataset root"]

    def data_meta_not_object(ws, ckpt):
        data(ws)
        layout.SequencePaths(ws.out, "01").meta.write_text("3\n")
        return argv(ws, ckpt), ["01/meta.json", "expected a JSON object at the top level, got a number"]

    def data_times_binary(ws, ckpt):
        data(ws)
        layout.SequencePaths(ws.out, "00").times.write_bytes(b"\xff\n")
        return argv(ws, ckpt), ["00/times.txt:1", "not UTF-8"]

    def data_image_corrupt(ws, ckpt):
        data(ws)
        (layout.SequencePaths(ws.out, "00").image_dir / "000001.png").write_bytes(b"garbage")
        return argv(ws, ckpt), ["000001.png", "unreadable or corrupt image"]

    return [nan_weights, no_sidecar, sidecar_binary, sidecar_list, sidecar_foreign, weights_truncated, weights_text,
            no_checkpoint, batch_zero, tau_nan, keep_two, device_foo, traversal_seqs, empty_seqs, marker_binary,
            marker_list, marker_number, labels_truncated, labels_text, labels_empty, data_missing,
            data_meta_not_object, data_times_binary, data_image_corrupt]


# --------------------------------------------------------------------------- export, train


def _export_cases() -> list:
    def argv(ws, model):
        return ["export", "--model", str(model), "--out", str(ws.out / "m.onnx"), "--no-check"]

    def nan_weights(ws, ckpt):
        return argv(ws, nan_checkpoint(ws, ckpt)), ["nan.safetensors", "NaN or infinite"]

    def no_sidecar(ws, ckpt):
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").unlink()
        return argv(ws, m), ["teacher.json", "sidecar (model configuration) is missing"]

    def sidecar_binary(ws, ckpt):
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").write_bytes(BINARY)
        return argv(ws, m), ["teacher.json:1", "not UTF-8"]

    def out_is_folder(ws, ckpt):
        (ws.out / "m.onnx").mkdir(parents=True)
        return argv(ws, ckpt), ["m.onnx", "a folder is there"]

    def out_under_file(ws, ckpt):
        ws.out.write_text("x")
        return argv(ws, ckpt), [str(ws.out), "must be a folder"]

    return [nan_weights, no_sidecar, sidecar_binary, out_is_folder, out_under_file]


def _train_cases() -> list:
    def argv(ws, cfg, *extra):
        return ["train", "--config", str(cfg), "--no-progress", f"out={ws.out}", *extra]

    def config_binary(ws):
        ws.p("c.yaml").write_bytes(BINARY)
        return argv(ws, ws.p("c.yaml")), ["c.yaml:1", "not UTF-8"]

    def config_list(ws):
        ws.p("c.yaml").write_text("- a\n- b\n")
        return argv(ws, ws.p("c.yaml")), ["c.yaml", "expected a mapping"]

    def config_bad_yaml(ws):
        ws.p("c.yaml").write_text("a: [1, 2\nb: 3\n")
        return argv(ws, ws.p("c.yaml")), ["c.yaml", "invalid YAML"]

    def config_missing(ws):
        return argv(ws, ws.p("none.yaml")), ["none.yaml", "no such config file"]

    def config_folder(ws):
        ws.p("c.yaml").mkdir()
        return argv(ws, ws.p("c.yaml")), ["c.yaml"]

    return [config_binary, config_list, config_bad_yaml, config_missing, config_folder]


# --------------------------------------------------------------------------- evaluate and run


def _kitti_traj(ws: Workspace, name: str, zs: list[float]) -> Path:
    return _traj(ws, name, [_pose_row(z) for z in zs])


def _tum(ws: Workspace, name: str, times: list[float]) -> Path:
    p = ws.p(name)
    p.write_text("".join(f"{t} 0 0 {k} 0 0 0 1\n" for k, t in enumerate(times)))
    return p


def _evaluate_cases() -> list:
    def argv(ws, gt, pred):
        return ["evaluate", "--gt", str(gt), "--pred", str(pred), "--out", str(ws.out)]

    def gt_binary(ws):
        ws.p("gt.txt").write_bytes(BINARY)
        return argv(ws, ws.p("gt.txt"), _kitti_traj(ws, "pred.txt", [0, 1, 2])), ["gt.txt", "not a text file"]

    def out_is_file(ws):
        ws.out.write_text("x")
        zs = [0.0, 1.0, 2.0, 3.0]
        return argv(ws, _kitti_traj(ws, "gt.txt", zs), _kitti_traj(ws, "pred.txt", zs)), [str(ws.out)]

    def pred_huge(ws):
        return (argv(ws, _kitti_traj(ws, "gt.txt", [0, 1, 2, 3]), _kitti_traj(ws, "pred.txt", [0, 1e300, 2e300, 3e300])),
                ["pred.txt"])

    def tum_unsorted(ws):
        return argv(ws, _tum(ws, "gt.tum", [0.0, 0.2, 0.1, 0.3]), _tum(ws, "pred.tum", [0.0, 0.1, 0.2, 0.3])), ["gt.tum:3"]

    def tum_duplicate(ws):
        return argv(ws, _tum(ws, "gt.tum", [0.0, 0.1, 0.1, 0.3]), _tum(ws, "pred.tum", [0.0, 0.1, 0.2, 0.3])), ["gt.tum:3"]

    def seqs_traversal(ws):
        # --seqs ../victim/x: reading gt/../victim/x.txt is the user's business, but the per-sequence
        # outputs (plots) must not land in OUT/../victim
        zs = [0.0, 1.0, 2.0, 3.0]
        for d in ("gt", "pred"):
            _kitti_traj(ws, f"{d}/a.txt", zs)
        _kitti_traj(ws, "victim/x.txt", zs)
        a = argv(ws, ws.p("gt"), ws.p("pred")) + ["--seqs", "../victim/x", "--plot"]
        return a, ["../victim/x", "missing from ground truth"]

    return [gt_binary, out_is_file, seqs_traversal, pred_huge, tum_unsorted, tum_duplicate]


def _run_cases() -> list:
    def frames(ws):
        build_seq(ws.p("data"), "00")
        return layout.SequencePaths(ws.p("data"), "00").dir

    def argv(ws, src, model, *extra):
        return ["run", str(src), "--model", str(model), "--out", str(ws.out), "--no-plot", "--device", "cpu", *extra]

    def out_is_file(ws, ckpt):
        src = frames(ws)
        ws.out.write_text("x")
        return argv(ws, src, ckpt), [str(ws.out)]

    def device_foo(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--device", "foo"), ["unknown device 'foo'"]

    def no_sidecar(ws, ckpt):
        m = copy_checkpoint(ws, ckpt)
        m.with_suffix(".json").unlink()
        return argv(ws, frames(ws), m), ["teacher.json", "sidecar (model configuration) is missing"]

    def nan_weights(ws, ckpt):
        return argv(ws, frames(ws), nan_checkpoint(ws, ckpt)), ["nan.safetensors", "NaN or infinite"]

    def batch_zero(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--batch", "0"), ["--batch"]

    def gt_checked_first(ws, ckpt):
        def nothing_predicted():  # a missing --gt is found before the whole prediction runs
            assert not list(ws.out.glob("*.txt")), sorted(ws.out.iterdir())
        return argv(ws, frames(ws), ckpt, "--gt", str(ws.p("nothere.txt"))), ["nothere.txt"], nothing_predicted

    def name_traversal(ws, ckpt):
        return argv(ws, frames(ws), ckpt, "--name", "../victim/x"), ["--name", "../victim/x"]

    def seqs_traversal(ws, ckpt):
        frames(ws)
        return argv(ws, ws.p("data"), ckpt, "--seqs", "../../victim"), ["../../victim"]

    return [out_is_file, device_foo, name_traversal, seqs_traversal, no_sidecar, nan_weights, batch_zero,
            gt_checked_first]


def _params(cases: list) -> list:
    out = []
    for c in cases:
        if isinstance(c, type(pytest.param(None))):
            out.append(pytest.param(*c.values, marks=c.marks, id=c.values[0].__name__))
        else:
            out.append(pytest.param(c, id=c.__name__))
    return out


# --------------------------------------------------------------------------- the tests


@pytest.mark.parametrize("case", _params(_nus_cases()))
def test_convert_nuscenes_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_kitti_cases()))
def test_convert_kitti_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_av2_cases()))
def test_convert_argoverse2_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_ingest_cases()))
def test_ingest_bad_input(case, tmp_path, capsys):
    pytest.importorskip("av")
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_synth_cases()))
def test_synth_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_label_cases()))
def test_label_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_export_cases()))
def test_export_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_train_cases()))
def test_train_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_evaluate_cases()))
def test_evaluate_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", _params(_run_cases()))
def test_run_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect, *post = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)
    for check in post:
        check()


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
        from xvo.errors import InputError

        raise InputError("unreadable or corrupt image", self.path)


def test_dataloader_worker_error_is_unwrapped_to_one_line(tmp_path):
    from torch.utils.data import DataLoader

    from xvo.errors import InputError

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
