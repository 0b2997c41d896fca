import json

import pytest
import torch

from xvo.errors import InputError, MissingFileError
from xvo.model import build_model, load_model, model_config
from xvo.model.checkpoint import load_weights, read_sidecar


def test_round_trip_identical_outputs_and_provenance(tmp_path, small_student):
    path = small_student.save(tmp_path / "ck" / "student.safetensors", training={"epochs": 3, "data": "kitti"})
    assert path.is_file() and path.with_suffix(".json").is_file()
    meta = read_sidecar(path)
    assert meta["training"] == {"epochs": 3, "data": "kitti"}
    prov = meta["provenance"]
    assert prov["torch_version"] == torch.__version__ and prov["xvo_version"] and prov["date"]
    assert prov["parameters"] == sum(v.numel() for v in small_student.state_dict().values())
    loaded = load_model(path)
    assert loaded.config == small_student.config and not loaded.training
    x = torch.rand(1, 6, 96, 160)
    with torch.no_grad():
        a, b = small_student(x), loaded(x)
    for k in ("pose", "fisher", "audio", "seg", "flow", "depth"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    # the sidecar, the stem and the folder name the same checkpoint
    assert load_model(path.with_suffix(".json")).config == loaded.config
    assert load_model(tmp_path / "ck" / "student").config == loaded.config


def test_folder_with_model_files(tmp_path, small_teacher):
    small_teacher.save(tmp_path / "model.safetensors")
    assert load_model(tmp_path).config.aux == []


def test_requested_config_mismatch_lists_keys(tmp_path, small_teacher):
    path = small_teacher.save(tmp_path / "t.safetensors")
    other = model_config("small", aux=["audio"], overrides=["transformer.depth=2"])
    with pytest.raises(InputError) as e:
        load_model(path, config=other)
    msg = str(e.value)
    assert "aux" in msg and "transformer.depth" in msg and str(path.with_suffix(".json")) in msg
    assert load_model(path, config=model_config("small")).config.name == "small"


def test_loading_into_other_model_is_an_error_never_partial(tmp_path, small_teacher):
    path = small_teacher.save(tmp_path / "t.safetensors")
    other = build_model(model_config("small", overrides=["transformer.depth=3", "head.hidden=32"]))
    before = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(InputError) as e:
        load_weights(other, path)
    msg = str(e.value)
    assert "transformer.depth" in msg and "head.hidden" in msg
    assert "unexpected" in msg and "transformer." in msg and "shape mismatch" in msg
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())  # untouched


def test_student_from_teacher_needs_explicit_allow_missing(tmp_path, small_teacher):
    path = small_teacher.save(tmp_path / "t.safetensors")
    student = build_model(model_config("small", aux=["seg"]))
    with pytest.raises(InputError, match="missing"):
        load_weights(student, path)
    load_weights(student, path, allow_missing=("decoders.",))
    assert torch.equal(student.head.pose.weight, small_teacher.head.pose.weight)


def test_missing_file_says_how_to_get_weights(tmp_path):
    with pytest.raises(MissingFileError) as e:
        load_model(tmp_path / "nothing.safetensors")
    assert "nothing.safetensors" in str(e.value) and "train" in str(e.value) and "download" in str(e.value)


def test_corrupt_sidecar_and_weights(tmp_path, small_teacher):
    path = small_teacher.save(tmp_path / "t.safetensors")
    side = path.with_suffix(".json")
    side.write_text("{not json")
    with pytest.raises(InputError, match=r"t\.json:1: invalid JSON"):
        load_model(path)
    side.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="not an xvo checkpoint"):
        load_model(path)
    small_teacher.save(path)
    path.write_bytes(b"\0" * 20)
    with pytest.raises(InputError, match="safetensors"):
        load_model(path)


def test_checkpoint_files_get_ordinary_permissions(tmp_path, small_teacher):
    """Regression: safetensors' save_file reset the atomic writer's mode to 0600, so other users
    could not read a shared model."""
    import os

    umask = os.umask(0)
    os.umask(umask)
    path = small_teacher.save(tmp_path / "t.safetensors")
    for p in (path, path.with_suffix(".json")):
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p
