"""The training loop: it learns, it resumes where it was killed, it initialises students from teachers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo.errors import InputError
from xvo.model import build_model, load_model, model_config
from xvo.train.config import OptimConfig, SplitConfig, TrainConfig
from xvo.train.setup import load_init
from xvo.train.targets import loss_targets
from xvo.train.trainer import train

from .conftest import TINY_MODEL


def _cfg(root, out, **kw) -> TrainConfig:
    base = dict(name="t", out=str(out), model="small", model_overrides=TINY_MODEL,
                data=[SplitConfig(root=str(root), seqs=["00"])], optim=OptimConfig(name="adamw", lr=3e-4),
                epochs=50, batch_size=2, workers=0, log_every=1, ckpt_every=2, device="cpu")
    base.update(kw)
    return TrainConfig(**base)


def _log(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_training_reduces_the_loss_and_writes_a_loadable_model(tiny_dataset, tmp_path):
    res = train(_cfg(tiny_dataset, tmp_path / "run", max_steps=12), progress=False)
    assert res.steps == 12
    log = _log(tmp_path / "run")
    vo = [r["loss/vo"] for r in log if "loss/vo" in r]
    assert np.mean(vo[-3:]) < np.mean(vo[:3])
    model = load_model(res.model_path)
    assert model.config.input_size == (48, 80)
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    assert meta["training"]["global_step"] == 12
    assert (tmp_path / "run" / "training.png").stat().st_size > 10_000


def test_a_killed_run_resumes_from_its_last_checkpoint(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    first = train(_cfg(tiny_dataset, out, max_steps=4), progress=False)
    assert first.steps == 4
    state = torch.load(out / "last" / "state.pt", weights_only=True)
    assert state["global_step"] == 4
    # the same command with a larger budget continues at step 5, it does not start over
    second = train(_cfg(tiny_dataset, out, max_steps=7), progress=False)
    assert second.steps == 7
    steps = [r["step"] for r in _log(out) if "loss/total" in r]
    assert steps == [1, 2, 3, 4, 5, 6, 7]


def test_a_checkpoint_from_before_a_setting_existed_resumes_at_the_settings_default(tiny_dataset, tmp_path):
    """A training setting added after a checkpoint was written is absent from its stored config: at
    its default (the behaviour the run had) it is no change; set otherwise, it is one."""
    from xvo.errors import InputError

    out = tmp_path / "run"
    train(_cfg(tiny_dataset, out, max_steps=4), progress=False)
    manifest = out / "last" / "manifest.json"
    m = json.loads(manifest.read_text())
    del m["config"]["exact_flow_use"]  # as a checkpoint written before the setting existed
    manifest.write_text(json.dumps(m))
    with pytest.raises(InputError, match=r"exact_flow_use \(None -> 'rescale'\)"):
        train(_cfg(tiny_dataset, out, max_steps=7, exact_flow_use="rescale"), progress=False)
    assert train(_cfg(tiny_dataset, out, max_steps=7), progress=False).steps == 7


def test_resume_false_starts_over(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(tiny_dataset, out, max_steps=4), progress=False)
    # a resumed run would begin at step 4 (>= its budget of 2) and train nothing
    res = train(_cfg(tiny_dataset, out, max_steps=2, resume=False), progress=False)
    assert res.steps == 2 and np.isfinite(res.first_loss)
    assert torch.load(out / "last" / "state.pt", weights_only=True)["global_step"] == 2
    assert json.loads((out / "model.json").read_text())["training"]["global_step"] == 2
    steps = [r["step"] for r in _log(out) if "loss/total" in r]
    assert steps[-2:] == [1, 2]


def test_student_starts_from_the_teacher(tiny_dataset, tmp_path):
    teacher = train(_cfg(tiny_dataset, tmp_path / "teacher", max_steps=1), progress=False)
    student = build_model(model_config("small", aux=["seg", "depth"], overrides=TINY_MODEL))
    fresh = load_init(student, teacher.model_path)
    assert fresh and all(k.startswith("decoders.") for k in fresh)
    t = load_model(teacher.model_path)
    for k, v in t.state_dict().items():
        assert torch.equal(student.state_dict()[k], v)
    res = train(_cfg(tiny_dataset, tmp_path / "student", aux=["seg", "flow", "depth", "audio"],
                     init=str(teacher.model_path), max_steps=2), progress=False)
    log = _log(tmp_path / "student")
    assert {"loss/seg", "loss/flow", "loss/depth", "loss/audio"} <= set(log[-1])
    assert all(np.isfinite(v) for k, v in log[-1].items() if k.startswith("loss/"))
    assert res.steps == 2


def test_init_from_another_configuration_is_refused(tiny_dataset, tmp_path):
    teacher = train(_cfg(tiny_dataset, tmp_path / "teacher", max_steps=1), progress=False)
    other = build_model(model_config("small"))  # 96 x 160 input: other token count, other head shape
    with pytest.raises(InputError, match="does not fit this model"):
        load_init(other, teacher.model_path)


def test_validation_evaluates_and_keeps_the_best(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    res = train(_cfg(tiny_dataset, out, max_steps=2, epochs=1, val=[SplitConfig(root=str(tiny_dataset), seqs=["01"])]),
                progress=False)
    assert res.val is not None and res.val["sequences"]["01"]["frames"] == 8
    assert (out / "best.safetensors").is_file()
    assert any("val/ate" in r for r in _log(out))


def test_no_labels_is_a_clear_error(tmp_path):
    from xvo.synth.generate import generate_sequence

    root = tmp_path / "data"
    generate_sequence("kitti", 4, scale=0.1, seed=0, out_root=root, seq_name="00")
    (root / "poses" / "00.txt").unlink()
    with pytest.raises(InputError, match="no pair of the training data has a pose label"):
        train(_cfg(root, tmp_path / "run", max_steps=1), progress=False)


def test_loss_targets_translate_dataset_keys():
    B, h, w = 2, 3, 4
    mask = torch.zeros(B, 2, h, w, dtype=torch.int64)
    mask[0, 0, 0, 0] = 1
    mask[0, 0, 0, 1] = 2
    mask[0, 0, 0, 2] = 255
    batch = {
        "translation": torch.tensor([[0.0, 0.0, 1.0], [9.0, 9.0, 9.0]]),
        "euler": torch.zeros(B, 3),
        "pose_valid": torch.tensor([True, False]),
        "pseudo_translation": torch.tensor([[5.0, 5.0, 5.0], [0.0, 0.0, 2.0]]),
        "pseudo_euler": torch.ones(B, 3),
        "pseudo_valid": torch.tensor([True, True]),
        "mask": mask, "mask_valid": torch.tensor([True, False]),
        "flow": torch.ones(B, 2, h, w), "flow_mask": torch.ones(B, h, w, dtype=torch.bool),
        "flow_valid": torch.tensor([True, False]),
        "depth": torch.ones(B, 2, h, w), "depth_mask": torch.ones(B, 2, h, w, dtype=torch.bool),
        "depth_valid": torch.tensor([False, True]),
    }
    t = loss_targets(batch)
    # ground truth wins where present; the pseudo-label fills in where it is not
    assert t["translation"].tolist() == [[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]
    assert t["euler"].tolist() == [[0.0] * 3, [1.0] * 3]
    assert t["pose_valid"].tolist() == [True, True]
    assert t["seg"][0, 0, 0, :3].tolist() == [1.0, 1.0, 0.0]
    assert not t["seg_valid"][0, 0, 0, 2] and t["seg_valid"][0, 0, 0, 0] and not t["seg_valid"][1].any()
    assert t["flow_valid"].shape == (B, 2, h, w) and t["flow_valid"][0].all() and not t["flow_valid"][1].any()
    assert not t["depth_valid"][0].any() and t["depth_valid"][1].all()


@pytest.mark.parametrize("replicas", [1, 3])
def test_sampler_skip_continues_the_same_permutation(replicas):
    from xvo.data.dataset import PairSampler

    for rank in range(replicas):
        full = PairSampler(20, seed=4, num_replicas=replicas, rank=rank)
        full.set_epoch(2)
        resumed = PairSampler(20, seed=4, num_replicas=replicas, rank=rank)
        resumed.set_epoch(2, skip=4)
        assert list(resumed) == list(full)[4:] and len(resumed) == len(full) - 4


@pytest.mark.slow
def test_torchrun_two_processes_on_cpu(tiny_dataset, tmp_path):
    """Distributed data parallel with gloo: two ranks share each epoch, rank 0 logs and saves."""
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if torchrun is None:
        pytest.skip("torchrun not found beside the Python interpreter")
    cfg = tmp_path / "ddp.yaml"
    cfg.write_text(
        f"name: ddp\nout: {tmp_path / 'run'}\nmodel: small\nmodel_overrides: ['input_size=[48,80]']\n"
        f"data: [{{root: {tiny_dataset}}}]\noptim: {{name: adamw, lr: 3.0e-4}}\nepochs: 2\n"
        "batch_size: 2\nworkers: 0\nlog_every: 1\ndevice: cpu\n"
    )
    out = subprocess.run([torchrun, "--nproc-per-node", "2", "-m", "xvo", "train", "--config", str(cfg),
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.count("trained 6 steps") == 1  # 14 pairs / 2 ranks / batch 2 = 3 steps per epoch
    steps = [r["step"] for r in _log(tmp_path / "run") if "loss/total" in r]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert load_model(tmp_path / "run" / "model.safetensors").config.input_size == (48, 80)


def test_missing_dataset_leaves_no_empty_run_folder(tmp_path):
    """Regression: train() made runs/<name>/ before checking the data."""
    from xvo.errors import MissingFileError

    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match="not a dataset root"):
        train(_cfg(tmp_path / "empty", tmp_path / "run", max_steps=1), progress=False)
    assert not (tmp_path / "run").exists()


def test_channels_last_training_follows_the_default_layout(tiny_dataset, tmp_path):
    """The faster CPU layout (``channels_last: auto``) trains the same model as the default one:
    the same first loss and, after an SGD step, the same weights, to float32 summation-order
    noise (later steps drift apart as any two summation orders do)."""
    from safetensors.torch import load_file

    runs = {}
    for setting in ("on", "off"):
        out = tmp_path / setting
        # float32: the layouts compared alone (bf16 keeps XVO's dilated convolutions in the default layout)
        train(_cfg(tiny_dataset, out, max_steps=1, channels_last=setting, precision="float32",
                   optim=OptimConfig(name="sgd", lr=1e-2)), progress=False)
        runs[setting] = ([r["loss/vo"] for r in _log(out) if "loss/vo" in r], load_file(str(out / "model.safetensors")))
        assert json.loads((out / "summary.json").read_text())["channels_last"] == (setting == "on")
    (loss_on, w_on), (loss_off, w_off) = runs["on"], runs["off"]
    assert loss_on == pytest.approx(loss_off, rel=1e-5)
    assert w_on.keys() == w_off.keys()
    for k in w_on:
        assert w_on[k].is_contiguous()  # checkpoints are written in the default layout
        torch.testing.assert_close(w_on[k], w_off[k], rtol=1e-4, atol=1e-6, msg=k)


def test_channels_last_auto_means_the_cpu():
    from xvo.model.runtime import train_channels_last

    assert train_channels_last("auto", "cpu") and not train_channels_last("auto", "cuda:0")
    assert train_channels_last("on", "cuda:0") and not train_channels_last("off", "cpu")
    with pytest.raises(InputError, match="auto, on or off"):
        train_channels_last("yes", "cpu")


@pytest.mark.parametrize("text, fragment", [("{not json", "invalid JSON"), ('{"score": "low"}', "field 'score'"),
                                            ('{"score": NaN}', "field 'score'"), ("[1]", "expected a JSON object")])
def test_damaged_best_score_is_one_line_naming_the_file(tmp_path, text, fragment):
    """best_score.json is read through the checked JSON reader (it was json.loads: a traceback)."""
    from xvo.train.validate import _best_score

    path = tmp_path / "best_score.json"
    path.write_text(text)
    with pytest.raises(InputError, match="best_score.json") as e:
        _best_score(path)
    assert fragment in str(e.value) and "\n" not in str(e.value)
    assert _best_score(tmp_path / "none.json") is None
