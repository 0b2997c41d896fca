"""Pseudo-labelling and the confidence filter, end to end into the student's dataset."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from xvo.data.dataset import SequenceDataset
from xvo.data.pseudo import pseudo_path, read_pseudo_labels
from xvo.errors import InputError
from xvo.model import build_model, model_config
from xvo.train.label import pseudo_label

from .conftest import TINY_MODEL


@pytest.fixture()
def unlabelled(tiny_dataset, tmp_path):
    root = tmp_path / "pool"
    shutil.copytree(tiny_dataset, root)
    shutil.rmtree(root / "poses")  # unlabelled video: frames, times, audio only
    return root


@pytest.fixture(scope="module")
def teacher():
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=TINY_MODEL)).eval()
    with torch.no_grad():  # a concentrated Fisher head, so the entropies spread around a threshold
        net.head.fisher.bias.copy_(torch.tensor([8.0, 0, 0, 0, 8.0, 0, 0, 0, 8.0]))
    return net


def test_fraction_rule_keeps_the_most_confident_pairs(teacher, unlabelled):
    s = pseudo_label(teacher, unlabelled, rule="fraction", fraction=0.5, progress=False, teacher_id="t")
    assert s.pairs == 14 and s.sequences == 2
    assert s.kept == 7
    every = np.concatenate([read_pseudo_labels(pseudo_path(unlabelled, q)).entropy for q in ("00", "01")])
    kept = np.concatenate([read_pseudo_labels(pseudo_path(unlabelled, q)).keep for q in ("00", "01")])
    assert every[kept].max() <= every[~kept].min()
    summary = json.loads((unlabelled / "pseudo" / "summary.json").read_text())
    assert summary["kept"] == 7 and summary["rule"] == "fraction"


@pytest.fixture(scope="module")
def sigma_teacher():
    torch.manual_seed(0)
    return build_model(model_config("small", overrides=[*TINY_MODEL, "head.translation_sigma=true"])).eval()


def test_sigma_fraction_keeps_the_pairs_of_smallest_translation_sigma(sigma_teacher, unlabelled):
    s = pseudo_label(sigma_teacher, unlabelled, rule="sigma-fraction", fraction=0.5, progress=False, teacher_id="t")
    labels = [read_pseudo_labels(pseudo_path(unlabelled, q)) for q in ("00", "01")]
    sigma = np.concatenate([lab.translation_sigma for lab in labels])
    kept = np.concatenate([lab.keep for lab in labels])
    assert s.kept == 7 and len(np.unique(sigma)) > 1
    assert sigma[kept].max() <= sigma[~kept].min()
    summary = json.loads((unlabelled / "pseudo" / "summary.json").read_text())
    assert summary["rule"] == "sigma-fraction" and "translation_sigma_quantiles" in summary
    # a second run resumes from the archives (their sigma) and keeps the same pairs
    again = pseudo_label(sigma_teacher, unlabelled, rule="sigma-fraction", fraction=0.5, progress=False, teacher_id="t")
    assert again.kept == 7 and again.threshold == s.threshold


def test_sigma_fraction_needs_a_teacher_with_a_translation_sigma(teacher, unlabelled):
    with pytest.raises(InputError, match="no translation sigma"):
        pseudo_label(teacher, unlabelled, rule="sigma-fraction", progress=False)
    assert not (unlabelled / "pseudo").exists()


def test_entropy_rule_and_the_student_dataset_sees_kept_labels(teacher, unlabelled):
    probe = pseudo_label(teacher, unlabelled, rule="fraction", fraction=1.0, progress=False, teacher_id="t")
    h = np.sort(np.concatenate([read_pseudo_labels(pseudo_path(unlabelled, q)).entropy for q in ("00", "01")]))
    tau = float((h[4] + h[5]) / 2)  # between the 5th and 6th most confident pair
    s = pseudo_label(teacher, unlabelled, rule="entropy", tau=tau, progress=False, teacher_id="t")
    assert probe.pairs == s.pairs and s.kept == 5
    ds = SequenceDataset(unlabelled, size=(48, 80), audio_len=0, labels=())
    items = [ds[i] for i in range(len(ds))]
    assert sum(bool(it["pseudo_valid"]) for it in items) == 5
    assert not any(bool(it["pose_valid"]) for it in items)
    kept = next(it for it in items if it["pseudo_valid"])
    assert float(kept["entropy"]) < tau


def test_labels_of_another_teacher_are_not_mixed(teacher, unlabelled):
    pseudo_label(teacher, unlabelled, rule="fraction", fraction=0.5, progress=False, teacher_id="a")
    with pytest.raises(InputError, match="another teacher"):
        pseudo_label(teacher, unlabelled, progress=False, teacher_id="b")


def test_bad_fraction(teacher, unlabelled):
    with pytest.raises(InputError, match="keep fraction"):
        pseudo_label(teacher, unlabelled, rule="fraction", fraction=0.0, progress=False)


@pytest.mark.parametrize("kw, msg", [(dict(tau=float("nan")), "tau must be a finite number of nats"),
                                     (dict(batch_size=0), "batch_size must be at least 1, got 0")])
def test_library_errors_name_the_parameters(teacher, unlabelled, kw, msg):
    """A Python caller is told about pseudo_label's parameters; the CLI checks --tau / --batch itself."""
    with pytest.raises(InputError, match=msg) as e:
        pseudo_label(teacher, unlabelled, progress=False, **kw)
    assert "--" not in str(e.value)


@pytest.mark.parametrize("sigma, match", [
    (np.array([0.1, -0.2]), "'sigma_t' must be positive"),
    (np.array([0.1, np.nan]), "'sigma_t' holds NaN"),
    (np.array([0.1, 0.2, 0.3]), r"'sigma_t' must have shape \(2,\)"),
])
def test_a_bad_translation_sigma_in_an_archive_is_one_error_naming_the_file(tmp_path, sigma, match):
    path = tmp_path / "labels.npz"
    np.savez(path, pairs=np.array([[0, 1], [1, 2]]), pose=np.zeros((2, 6)), fisher=np.zeros((2, 9)),
             entropy=np.zeros(2), sigma_t=sigma)
    with pytest.raises(InputError, match=match) as e:
        read_pseudo_labels(path)
    assert "labels.npz" in str(e.value)


def test_label_cli_ranks_by_sigma_with_keep(sigma_teacher, unlabelled, tmp_path, capsys):
    from xvo.cli import main

    model = sigma_teacher.save(tmp_path / "teacher.safetensors")
    args = ["label", "--model", str(model), "--data", str(unlabelled), "--device", "cpu", "--quiet"]
    assert main([*args, "--rank-by", "sigma"]) == 2
    assert "give --keep" in capsys.readouterr().err
    assert main([*args, "--keep", "0.5", "--rank-by", "sigma"]) == 0
    assert "kept 7 (50.0 %) with translation sigma <=" in capsys.readouterr().out
    assert json.loads((unlabelled / "pseudo" / "summary.json").read_text())["rule"] == "sigma-fraction"


def test_consistency_fraction_keeps_the_pairs_that_agree_with_their_reversal(teacher, unlabelled):
    from xvo.geometry import forward_backward_disagreement, vector_to_pose
    from xvo.infer import predict_frames, read_frames, sequence_frames

    s = pseudo_label(teacher, unlabelled, rule="consistency-fraction", fraction=0.5, progress=False, teacher_id="t")
    labels = {q: read_pseudo_labels(pseudo_path(unlabelled, q)) for q in ("00", "01")}
    fb = np.concatenate([lab.reversal_disagreement for lab in labels.values()])
    kept = np.concatenate([lab.keep for lab in labels.values()])
    assert s.kept == 7 and fb[kept].max() <= fb[~kept].min()
    # the stored disagreement is that of the teacher's own predictions, forwards and backwards
    files = sequence_frames(unlabelled, "00")[0]
    back = predict_frames(teacher, read_frames(files[::-1])).relative[::-1]
    expect = forward_backward_disagreement(vector_to_pose(labels["00"].pose, degrees=True), back)
    np.testing.assert_allclose(labels["00"].reversal_disagreement, expect, atol=1e-5)


def test_per_sequence_keeps_the_fraction_of_each_sequence_where_a_pool_wide_cut_keeps_one_whole(teacher, unlabelled):
    from xvo.train.label.pose import _apply_filter

    pseudo_label(teacher, unlabelled, rule="fraction", fraction=0.5, progress=False, teacher_id="t")
    slow, fast = 0.1 * np.arange(7.0), 1.0 + 0.1 * np.arange(7.0)  # one video's scores all below the other's
    whole = _apply_filter(unlabelled, {"00": slow, "01": fast}, "consistency-fraction", 0.0, 0.5, "t")
    keep = {q: read_pseudo_labels(pseudo_path(unlabelled, q)).keep for q in ("00", "01")}
    assert whole.kept == 7 and keep["00"].all() and not keep["01"].any()
    each = _apply_filter(unlabelled, {"00": slow, "01": fast}, "consistency-fraction", 0.0, 0.5, "t", per_sequence=True)
    keep = {q: read_pseudo_labels(pseudo_path(unlabelled, q)).keep for q in ("00", "01")}
    assert each.kept == 8 and keep["00"].tolist() == keep["01"].tolist() == [True] * 4 + [False] * 3
    assert json.loads((unlabelled / "pseudo" / "summary.json").read_text())["per_sequence"] is True


def test_label_cli_ranks_by_consistency(teacher, unlabelled, tmp_path, capsys):
    from xvo.cli import main

    model = teacher.save(tmp_path / "teacher.safetensors")
    args = ["label", "--model", str(model), "--data", str(unlabelled), "--device", "cpu", "--quiet"]
    assert main([*args, "--keep", "0.5", "--rank-by", "consistency"]) == 0
    assert "with reversal disagreement <=" in capsys.readouterr().out
    summary = json.loads((unlabelled / "pseudo" / "summary.json").read_text())
    assert summary["rule"] == "consistency-fraction" and "reversal_disagreement_quantiles" in summary
    assert main([*args, "--per-sequence"]) == 2 and "give --keep Q" in capsys.readouterr().err
