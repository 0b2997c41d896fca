"""`xvo label` on broken datasets, teachers and options."""

from __future__ import annotations

import json

import numpy as np
import pytest

from xvo import layout

from .corpus import (
    BINARY,
    Workspace,
    build_seq,
    check_rejected,
    copy_checkpoint,
    nan_checkpoint,
    params,
)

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



@pytest.mark.parametrize("case", params(_label_cases()))
def test_label_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)

