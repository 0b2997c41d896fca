"""`xvo convert nuscenes | kitti | argoverse2` on broken datasets."""

from __future__ import annotations

import json
from collections.abc import Callable

import pytest

from data.test_convert import write_av2_log, write_nuscenes
from xvo import layout

from .corpus import (
    BINARY,
    Workspace,
    build_seq,
    check_rejected,
    kitti,
    params,
)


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



def scene(k: int, **fields):
    def edit(t: dict) -> None:
        t["scene"][k].update(fields)
    return edit


def first_cam_front(t: dict) -> dict:
    return next(r for r in t["sample_data"] if r["calibrated_sensor_token"] == "c_cf")



# --------------------------------------------------------------------------- convert nuscenes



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



@pytest.mark.parametrize("case", params(_nus_cases()))
def test_convert_nuscenes_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", params(_kitti_cases()))
def test_convert_kitti_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)


@pytest.mark.parametrize("case", params(_av2_cases()))
def test_convert_argoverse2_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)

