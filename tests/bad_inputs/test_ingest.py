"""`xvo ingest` on broken videos and bad options."""

from __future__ import annotations

import pytest

from xvo import layout

from .corpus import (
    BINARY,
    Workspace,
    build_seq,
    check_rejected,
    params,
)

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



@pytest.mark.parametrize("case", params(_ingest_cases()))
def test_ingest_bad_input(case, tmp_path, capsys):
    pytest.importorskip("av")
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)

