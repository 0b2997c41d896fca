"""Numbers on the command line that cannot be right: each is one line naming the flag, exit 2,
before anything is read, written or started (no traceback, no hang, no silent success)."""

from __future__ import annotations

import pytest

from xvo.cli import main

# (feature, arguments, what the error line says); every command is refused before its work starts
CASES = [
    ("run: an infinite frame rate", ["run", "clip.mp4", "--out", "{tmp}/o", "--fps", "inf"], "--fps must be"),
    ("run: a NaN frame rate", ["run", "clip.mp4", "--out", "{tmp}/o", "--fps", "nan"], "--fps must be"),
    ("synth: a trillion frames (a hang)", ["synth", "--preset", "kitti", "--frames", "1000000000000",
                                           "--out", "{tmp}/s"], "--frames must lie in"),
    ("demo: a NaN budget (a hang)", ["demo", "--budget", "nan", "--out", "{tmp}/d"], "--budget in (0, 1e6]"),
    ("demo: an infinite budget", ["demo", "--budget", "inf", "--out", "{tmp}/d"], "--budget in (0, 1e6]"),
    ("ingest: no workers", ["ingest", "x.mp4", "--out", "{tmp}/i", "--workers", "0"], "--workers must be at least 1"),
    ("ingest: negative workers", ["ingest", "x.mp4", "--out", "{tmp}/i", "--workers", "-3"], "--workers must be at least 1"),
    ("export: an opset from the future", ["export", "--model", "m.safetensors", "--out", "{tmp}/m.onnx",
                                          "--opset", "99999"], "--opset 99999"),
    ("export: a negative tolerance", ["export", "--model", "m.safetensors", "--out", "{tmp}/m.onnx",
                                      "--tolerance", "-1"], "--tolerance must be"),
    ("export: a NaN tolerance", ["export", "--model", "m.safetensors", "--out", "{tmp}/m.onnx",
                                 "--tolerance", "nan"], "--tolerance must be"),
    ("evaluate: an infinite RPE delta", ["evaluate", "--gt", "{tmp}/gt", "--pred", "{tmp}/pr", "--delta", "inf"],
     "RPE delta must be > 0"),
    ("convert argoverse2: a NaN frame rate", ["convert", "argoverse2", "--dataroot", "{tmp}/av2", "--out", "{tmp}/o",
                                             "--fps", "nan"], "fps must be a finite rate in (0, 1000], got nan"),
    ("convert argoverse2: an infinite frame rate", ["convert", "argoverse2", "--dataroot", "{tmp}/av2", "--out",
                                                   "{tmp}/o", "--fps", "inf"], "fps must be a finite rate"),
    ("synth: a negative seed", ["synth", "--preset", "kitti", "--frames", "3", "--seed", "-1", "--out", "{tmp}/s"],
     "seed must be an integer in [0, 2**63), got -1"),
    ("pretrain-encoder: negative workers", ["pretrain-encoder", "--workers", "-2", "--out", "{tmp}/e.safetensors"],
     "--workers (workers) must be a finite number in [0, 1024], got -2"),
    ("pretrain-encoder: no steps", ["pretrain-encoder", "--steps", "0", "--out", "{tmp}/e.safetensors"],
     "--steps (steps) must be a finite number in [1, 1e+12], got 0"),
    ("pretrain-encoder: a zero batch names the flag", ["pretrain-encoder", "--batch", "0", "--out", "{tmp}/e.safetensors"],
     "--batch (batch_size) must be a finite number in [1, 65536], got 0"),
    ("pretrain-encoder: no sequences names the flag", ["pretrain-encoder", "--sequences", "0", "--out",
                                                       "{tmp}/e.safetensors"], "--sequences (sequences_per_preset) must be"),
    ("label: a 40-gigabyte label size", ["label", "--data", "{tmp}", "--aux", "flow", "--label-size", "100000x100000"],
     "--label-size '100000x100000': both sides must lie in"),
]


@pytest.mark.parametrize("args, fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_an_impossible_number_is_one_line_and_exit_2(tmp_path, capsys, args, fragment):
    assert main([a.replace("{tmp}", str(tmp_path)) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing was written


def test_an_unknown_label_preset_names_the_flag(tmp_path, capsys):
    assert main(["label", "--data", str(tmp_path), "--aux", "flow", "--preset", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: --preset: unknown model config 'nope'" in err, err
