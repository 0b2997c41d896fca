"""`xvo synth` on bad trajectories and options; what it may delete."""

from __future__ import annotations

import json

import pytest

from xvo import layout

from .corpus import (
    BINARY,
    Workspace,
    build_seq,
    check_rejected,
    params,
    pose_row,
    traj,
)

# --------------------------------------------------------------------------- synth



def _synth_cases() -> list:
    def argv(ws, *extra):
        return ["synth", "--preset", "kitti", "--scale", "0.05", "--out", str(ws.out), "--quiet", *extra]

    def trajectory_1e300(ws):
        t = traj(ws, "big.txt", [pose_row(0), pose_row(1e300), pose_row(2e300)])
        return argv(ws, "--trajectory", str(t)), ["big.txt", "pose 1", "beyond"]

    def trajectory_jump(ws):
        t = traj(ws, "jump.txt", [pose_row(0), pose_row(1.0), pose_row(20_000.0)])
        return argv(ws, "--trajectory", str(t)), ["jump.txt", "pose 1 -> 2", "jumps"]

    def trajectory_too_long(ws):
        t = traj(ws, "long.txt", [pose_row(40.0 * k) for k in range(600)])
        return argv(ws, "--trajectory", str(t)), ["long.txt", "km long"]

    def trajectory_dotdot_name(ws):
        # a file named '...txt' has the stem '..': as a sequence name it would be --out itself
        traj(ws, "trajs/...txt", [pose_row(0), pose_row(1)])
        return argv(ws, "--trajectory", str(ws.p("trajs"))), ["...txt", "sequence name", "'..'"]

    def trajectory_binary(ws):
        ws.p("bin.txt").write_bytes(BINARY)
        return argv(ws, "--trajectory", str(ws.p("bin.txt"))), ["bin.txt", "not a text file"]

    def trajectory_nan(ws):
        t = traj(ws, "nan.txt", [pose_row(0), pose_row(float("nan"))])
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



@pytest.mark.parametrize("case", params(_synth_cases()))
def test_synth_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)



def test_synth_does_not_delete_a_pose_file_it_did_not_write(tmp_path, capsys):
    """poses/<seq>.txt beside no sequence (or an empty folder) is someone else's: refused, kept."""


    ws = Workspace(tmp_path)
    poses = ws.out / "poses" / "00.txt"
    poses.parent.mkdir(parents=True)
    poses.write_text("the user's own poses\n")
    (ws.out / "sequences" / "00").mkdir(parents=True)  # empty: not evidence that synth owns 00
    argv = ["synth", "--preset", "kitti", "--frames", "2", "--scale", "0.05", "--out", str(ws.out), "--no-audio"]
    check_rejected(ws, argv, [str(poses), "xvo synth did not write"], capsys)
    assert poses.read_text() == "the user's own poses\n"


def test_synth_redoes_its_own_interrupted_sequence_with_its_pose_file(tmp_path):
    from xvo.synth.generate import generate_sequence

    sp = layout.SequencePaths(tmp_path, "00")
    generate_sequence("kitti", 2, scale=0.05, out_root=tmp_path, seq_name="00", audio=False)
    meta = json.loads(sp.meta.read_text())
    sp.meta.write_text(json.dumps({**meta, "complete": False}))  # killed before the final meta.json
    generate_sequence("kitti", 2, scale=0.05, out_root=tmp_path, seq_name="00", audio=False)
    assert json.loads(sp.meta.read_text())["complete"] and sp.poses.is_file()
