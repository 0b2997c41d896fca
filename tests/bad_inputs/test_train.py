"""`xvo train` on bad configs, overrides and data."""

from __future__ import annotations

import pytest

from .corpus import (
    BINARY,
    Workspace,
    check_rejected,
    params,
)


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



@pytest.mark.parametrize("case", params(_train_cases()))
def test_train_bad_input(case, tmp_path, capsys):
    ws = Workspace(tmp_path)
    argv, expect = case(ws)
    check_rejected(ws, argv, expect, capsys)

