"""Data safety: regression tests, each named after the bug it pins (data loss, silent reuse, wrong
answers with exit 0). The bad-input corpus is in bad_inputs/."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from xvo import layout
from xvo.cli import main
from xvo.errors import InputError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bad_inputs.corpus import TINY_MODEL, build_seq  # noqa: E402
from data.test_convert import write_kitti, write_nuscenes  # noqa: E402


def _rename_scene(nus: Path, index: int, name: str) -> None:
    path = nus / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    scenes[index]["name"] = name
    path.write_text(json.dumps(scenes))


def _convert_nus(nus: Path, out: Path) -> int:
    return main(["convert", "nuscenes", "--dataroot", str(nus), "--version", "v1.0-mini", "--out", str(out), "--quiet"])


# --------------------------------------------------------------------------- path traversal, per converter


def test_nuscenes_scene_named_dotdot_victim_deletes_nothing_outside_out(tmp_path):
    victim = tmp_path / "victim"  # out/sequences/../../victim
    victim.mkdir()
    (victim / "thesis.tex").write_text("years of work\n")
    write_nuscenes(tmp_path / "nus")
    _rename_scene(tmp_path / "nus", 0, "../../victim")
    assert _convert_nus(tmp_path / "nus", tmp_path / "out") == 2
    assert (victim / "thesis.tex").read_text() == "years of work\n"
    assert not (tmp_path / "out" / "sequences").exists()  # refused before anything was written


def test_nuscenes_scene_named_empty_does_not_wipe_other_sequences(tmp_path):
    out = tmp_path / "out"
    build_seq(out, "unrelated")
    write_nuscenes(tmp_path / "nus")
    _rename_scene(tmp_path / "nus", 0, "")
    assert _convert_nus(tmp_path / "nus", out) == 2
    assert layout.read_sequence(out, "unrelated").num_frames == 4


def test_nuscenes_filename_outside_dataroot_is_not_followed(tmp_path):
    secret = tmp_path / "secret.jpg"
    layout.write_image(secret, np.zeros((32, 48, 3), np.uint8))
    tables = write_nuscenes(tmp_path / "nus")
    for r in tables["sample_data"]:
        if r["calibrated_sensor_token"] == "c_cf":
            r["filename"] = "samples/../../secret.jpg"
    (tmp_path / "nus/v1.0-mini/sample_data.json").write_text(json.dumps(tables["sample_data"]))
    assert _convert_nus(tmp_path / "nus", tmp_path / "out") == 2
    links = [p for p in (tmp_path / "out").rglob("*") if p.is_symlink()]
    assert all(p.resolve() != secret.resolve() for p in links)


def test_nuscenes_sequence_not_written_by_the_converter_is_not_deleted(tmp_path):
    out = tmp_path / "out"
    build_seq(out, "scene-0001")  # e.g. the user's own data under that name, no meta.json
    write_nuscenes(tmp_path / "nus")
    assert _convert_nus(tmp_path / "nus", out) == 2
    assert layout.read_sequence(out, "scene-0001").num_frames == 4


def test_nuscenes_interrupted_conversion_is_redone(tmp_path):
    """The converter marks a started sequence (incomplete meta.json): a rerun redoes it."""
    from xvo.data.convert import start_sequence
    from xvo.data.convert.nuscenes import PRODUCER

    write_nuscenes(tmp_path / "nus")
    sp = start_sequence(tmp_path / "out", "scene-0001", PRODUCER, "nuscenes:v1.0-mini:scn1")
    (sp.image_dir / "000000.jpg").write_bytes(b"half a frame")  # killed here
    assert _convert_nus(tmp_path / "nus", tmp_path / "out") == 0
    info = layout.read_sequence(tmp_path / "out", "scene-0001")
    assert info.num_frames == 4 and info.meta["complete"] is True


def test_kitti_seqs_dotdot_victim_deletes_nothing_outside_out(tmp_path):
    write_kitti(tmp_path / "kitti")
    victim = tmp_path / "victim"
    (victim / "image_2").mkdir(parents=True)  # kitti/sequences/../../victim has a camera folder
    (victim / "keep.txt").write_text("mine\n")
    rc = main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "out"),
               "--seqs", "../../victim"])
    assert rc == 2 and (victim / "keep.txt").read_text() == "mine\n"


def test_kitti_view_over_a_foreign_sequence_is_refused(tmp_path):
    write_kitti(tmp_path / "kitti")
    build_seq(tmp_path / "out", "00")
    with pytest.raises(InputError, match="not written by xvo convert kitti"):
        from xvo.data.convert.kitti import convert_kitti

        convert_kitti(tmp_path / "kitti", tmp_path / "out")
    assert layout.read_sequence(tmp_path / "out", "00").num_frames == 4


def test_kitti_garbage_calib_is_rejected(tmp_path, capsys):
    write_kitti(tmp_path / "kitti")
    layout.SequencePaths(tmp_path / "kitti", "00").calib.write_text("lorem ipsum dolor\nsit amet\n")
    rc = main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti"), "--out", str(tmp_path / "out")])
    assert rc == 2 and "calib.txt:1" in capsys.readouterr().err
    assert main(["convert", "kitti", "--dataroot", str(tmp_path / "kitti")]) == 2  # validation in place too


def test_argoverse2_log_named_dotdot_victim_is_refused(tmp_path):
    pytest.importorskip("pyarrow")
    from data.test_convert import write_av2_log
    from xvo.data.convert.argoverse2 import convert_argoverse2

    write_av2_log(tmp_path / "av2")
    with pytest.raises(InputError, match="path separator"):
        convert_argoverse2(tmp_path / "av2", tmp_path / "out", logs=["../../victim"])


def test_sequence_paths_refuse_a_name_that_escapes_the_root(tmp_path):
    for bad in ("", ".", "..", "../x", "a/b", "a\\b", ".hidden", "x\x00y", " pad"):
        with pytest.raises(InputError, match="cannot be used as a folder name"):
            layout.SequencePaths(tmp_path, bad)
    assert layout.SequencePaths(tmp_path, "scene-0061").dir == tmp_path / "sequences" / "scene-0061"


# --------------------------------------------------------------------------- ingest


def test_killed_ingest_scratch_folders_are_removed_by_the_rerun(tmp_path):
    av = pytest.importorskip("av")
    del av
    from data.conftest import encode_video
    from xvo.data.ingest import TMP_DIR, ingest_video

    src = encode_video(tmp_path / "v.mp4", n=5, fps=10)
    scratch = tmp_path / "out" / TMP_DIR
    stale = [scratch / "v.k3j2x9ab.part", scratch / "v.q1w2e3r4"]  # new and old naming
    for d in stale:
        (d / "sequences" / "v" / "image_2").mkdir(parents=True)
        (d / "sequences" / "v" / "image_2" / "000000.jpg").write_bytes(b"\xff" * 1000)
    other = scratch / "v.b.abcdefgh.part"  # another sequence's ('v.b') scratch is left alone
    other.mkdir()
    assert ingest_video(src, tmp_path / "out").status == "done"
    assert not any(d.exists() for d in stale) and other.is_dir()


def test_ingest_names_from_video_stems_stay_inside_out(tmp_path):
    from xvo.data.ingest import sequence_names

    names = sequence_names([tmp_path / "..mp4", tmp_path / "...mp4", tmp_path / ".hidden.mp4", tmp_path / "a b.mp4"])
    assert all(layout.name_problem(n) is None for n in names)


def test_ingest_overwrite_of_a_foreign_sequence_is_refused(tmp_path):
    pytest.importorskip("av")
    from data.conftest import encode_video
    from xvo.data.ingest import ingest_video

    src = encode_video(tmp_path / "v.mp4", n=5, fps=10)
    build_seq(tmp_path / "out", "v")
    with pytest.raises(InputError, match="not written by xvo ingest"):
        ingest_video(src, tmp_path / "out", overwrite=True)
    assert layout.read_sequence(tmp_path / "out", "v").num_frames == 4


# --------------------------------------------------------------------------- label: the teacher by content


@pytest.fixture()
def teacher_files(tmp_path):
    import torch

    from xvo.model import build_model, model_config

    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=TINY_MODEL)).eval()
    a = net.save(tmp_path / "a" / "teacher.safetensors")
    with torch.no_grad():
        next(net.parameters()).add_(0.5)
    b = net.save(tmp_path / "b" / "teacher.safetensors")
    pool = tmp_path / "pool"
    build_seq(pool, "00", poses=False)
    return a, b, pool


def _label(model: Path, pool: Path) -> int:
    return main(["label", "--model", str(model), "--data", str(pool), "--device", "cpu", "--keep", "0.5"])


def test_label_same_teacher_under_another_path_reuses_its_labels(teacher_files, tmp_path, monkeypatch):
    a, _, pool = teacher_files
    assert _label(a, pool) == 0
    labels = pool / "pseudo" / "00" / "labels.npz"
    first = labels.read_bytes()
    copy = tmp_path / "elsewhere" / "t.safetensors"
    copy.parent.mkdir()
    shutil.copy(a, copy)
    shutil.copy(a.with_suffix(".json"), copy.with_suffix(".json"))
    monkeypatch.chdir(copy.parent)
    assert _label(Path("./t.safetensors"), pool) == 0  # the same teacher: not refused
    assert labels.read_bytes() == first


def test_label_teacher_replaced_at_the_same_path_is_not_silently_reused(teacher_files, capsys):
    a, b, pool = teacher_files
    assert _label(a, pool) == 0
    shutil.copy(b, a)  # new weights at the same path
    shutil.copy(b.with_suffix(".json"), a.with_suffix(".json"))
    capsys.readouterr()
    assert _label(a, pool) == 2
    assert "pseudo-labels of another teacher" in capsys.readouterr().err


def test_label_files_carry_the_teacher_fingerprint(teacher_files):
    from xvo.data.pseudo import pseudo_path, read_pseudo_labels
    from xvo.train.label import teacher_fingerprint

    a, _, pool = teacher_files
    assert _label(a, pool) == 0
    fp = teacher_fingerprint(a)
    assert fp.startswith("sha256:") and read_pseudo_labels(pseudo_path(pool, "00")).teacher == fp
    assert json.loads((pool / "pseudo" / "teacher.json").read_text())["teacher"] == fp


def test_label_checkpoint_without_sidecar_is_not_reported_as_not_found(teacher_files, capsys):
    a, _, pool = teacher_files
    a.with_suffix(".json").unlink()
    assert _label(a, pool) == 2
    err = capsys.readouterr().err
    assert "sidecar (model configuration) is missing" in err and "not found" not in err


def test_label_nan_teacher_outputs_name_the_checkpoint(teacher_files, monkeypatch):
    """Finite weights whose outputs are not finite (an overflow): caught, with the file named."""
    from xvo.model import load_model
    from xvo.train import label as label_mod

    a, _, pool = teacher_files
    model = load_model(a)
    real = label_mod.pseudo_label

    import xvo.infer as infer

    orig = infer.predict_sequence

    def nan_predict(*args, **kwargs):
        pred = orig(*args, **kwargs)
        pred.entropy[0] = np.nan
        return pred

    monkeypatch.setattr(infer, "predict_sequence", nan_predict)
    with pytest.raises(InputError, match=r"teacher\.safetensors: .*non-finite entropy on sequence 00, pair 0"):
        real(model, pool, progress=False, teacher_id="x", teacher_source=str(a))


# --------------------------------------------------------------------------- synth


def test_synth_without_sequences_makes_one_as_help_says(tmp_path, capsys):
    rc = main(["synth", "--preset", "kitti", "--frames", "2", "--scale", "0.05", "--out", str(tmp_path / "o"),
               "--quiet", "--no-audio", "--no-sensor"])
    assert rc == 0, capsys.readouterr().err
    assert layout.list_sequences(tmp_path / "o") == ["00"]
