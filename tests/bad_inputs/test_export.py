"""`xvo export` of bad checkpoints and options."""

from __future__ import annotations

import pytest

from .corpus import (
    BINARY,
    Workspace,
    check_rejected,
    copy_checkpoint,
    nan_checkpoint,
    params,
)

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



@pytest.mark.parametrize("case", params(_export_cases()))
def test_export_bad_input(case, tmp_path, capsys, checkpoint):
    ws = Workspace(tmp_path)
    argv, expect = case(ws, checkpoint)
    check_rejected(ws, argv, expect, capsys)

