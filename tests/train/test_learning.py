"""Issue 9: the network reads motion from pixels, and a run whose output ignores its input is flagged.

The learning test trains the demo's model (``xvo demo --quick``: rendered drives whose speed
changes within and between them, 500 steps at 64 x 112) and requires its held-out per-pair errors to be
well below the constant-motion baseline's: a model that ignores its input cannot pass it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xvo.eval.pairs import constant_prediction, pair_errors
from xvo.geometry import euler_to_rotation, make_pose
from xvo.train.config import OptimConfig, SplitConfig, TrainConfig
from xvo.train.demo import DemoConfig, run_demo
from xvo.train.monitor import HealthMonitor, TanhSaturation, pose_spread
from xvo.train.setup import pose_statistics
from xvo.train.trainer import train

from .conftest import TINY_MODEL


def _poses(t: np.ndarray, yaw_deg: np.ndarray) -> np.ndarray:
    e = np.stack([np.zeros_like(yaw_deg), yaw_deg, np.zeros_like(yaw_deg)], 1)
    return make_pose(euler_to_rotation(e, degrees=True), t)


@pytest.mark.parametrize("n", [1, 7])
def test_pair_errors_measure_translation_step_length_and_yaw(n):
    t = np.tile([0.0, 0.0, 1.0], (n, 1))
    gt = _poses(t, np.zeros(n))
    pred = _poses(t * 1.1 + [0.05, 0.0, 0.0], np.full(n, 0.2))
    e = pair_errors(pred, gt)
    assert e["trans_err"] == pytest.approx(np.hypot(0.05, 0.1))
    assert e["step_err"] == pytest.approx(np.hypot(0.05, 1.1) - 1.0)
    assert e["yaw_err"] == pytest.approx(0.2)
    assert e["pairs"] == n


def test_constant_baseline_is_the_training_mean_step_and_scores_its_spread():
    rng = np.random.default_rng(0)
    speeds = rng.uniform(0.0, 1.5, 200)
    gt = _poses(np.stack([np.zeros(200), np.zeros(200), speeds], 1), rng.normal(0, 0.5, 200))
    const = constant_prediction(gt, 200)
    assert np.allclose(const[:, 2, 3], speeds.mean())
    e = pair_errors(const, gt)
    assert e["trans_err"] == pytest.approx(np.abs(speeds - speeds.mean()).mean(), rel=1e-9)
    assert e["step_err"] > 0.3  # standing still and 1.5 m steps both get the mean


def test_pair_errors_reject_mismatched_shapes():
    with pytest.raises(ValueError, match="equal"):
        pair_errors(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pose_spread_is_zero_for_an_input_blind_prediction_and_one_for_the_labels(dtype):
    y = torch.randn(32, 6, dtype=dtype)
    assert pose_spread(y.mean(0).expand(32, 6), y) == pytest.approx(0.0, abs=1e-12)
    assert pose_spread(y, y) == pytest.approx(1.0)
    assert pose_spread(0.5 * y, y) == pytest.approx(0.5)
    assert np.isnan(pose_spread(y[:1], y[:1]))


def test_tanh_saturation_counts_saturated_units():
    net = torch.nn.Sequential(torch.nn.Linear(4, 4), torch.nn.Tanh())
    with torch.no_grad():
        net[0].weight.fill_(0.0)
        net[0].bias.copy_(torch.tensor([10.0, -10.0, 0.0, 0.1]))
    sat = TanhSaturation(net)
    net(torch.randn(5, 4))
    assert sat.pop() == pytest.approx(0.5)
    assert sat.pop() == 0.0
    sat.remove()


def test_monitor_waits_for_patience_windows_after_the_start_step():
    model = torch.nn.Linear(2, 2)
    mon = HealthMonitor(model, threshold=0.05, patience=2, start_step=10)
    y = torch.randn(16, 6)
    for step in (5, 10):
        mon.observe(y.mean(0).expand(16, 6), y)
        mon.record(step)
    assert mon.collapse is None  # step 5 is before the start: one low window so far
    mon.observe(y.mean(0).expand(16, 6), y)
    mon.record(15)
    assert mon.collapse["step"] == 15 and "no longer depend on the input" in mon.warning()


def _cfg(root, out, **kw) -> TrainConfig:
    base = dict(name="t", out=str(out), model="small", model_overrides=TINY_MODEL,
                data=[SplitConfig(root=str(root), seqs=["00", "01"])], optim=OptimConfig(name="adamw", lr=1e-3),
                epochs=1000, batch_size=4, workers=0, log_every=2, ckpt_every=0, device="cpu",
                collapse_start_step=4)
    base.update(kw)
    return TrainConfig(**base)


def test_collapsed_run_is_flagged(tiny_dataset, tmp_path, monkeypatch, capsys):
    """Regression: a model whose output ignores its input is reported, in one warning
    line and in the run summary. The collapse is forced: the network sees a blank pair."""
    from xvo.model import XVO

    real = XVO.features
    monkeypatch.setattr(XVO, "features", lambda self, pair: real(self, torch.zeros_like(pair)))
    res = train(_cfg(tiny_dataset, tmp_path / "run", max_steps=12), progress=False)
    assert res.health["collapse"] is not None and res.health["collapse"]["health/spread"] < 0.05
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "WARNING" in ln]
    assert len(lines) == 1 and "no longer depend on the input" in lines[0] and "spread" in lines[0]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["collapsed"] is True and summary["health"]["collapse"]["step"] >= 4
    log = [json.loads(r) for r in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all("health/spread" in r and "health/grad/head" in r for r in log if "loss/total" in r)


def test_standardised_head_starts_at_the_training_mean_step(tiny_dataset, tmp_path):
    from xvo.model import load_model
    from xvo.train.setup import build_dataset

    cfg = _cfg(tiny_dataset, tmp_path / "run", max_steps=1, optim=OptimConfig(name="adamw", lr=1e-9))
    model = load_model(train(cfg, progress=False).model_path)
    mean, std = pose_statistics(build_dataset(cfg.data, model.config, cfg, True))
    assert np.allclose(model.head.pose_std.numpy(), np.maximum(std, 0.01), rtol=1e-5)
    out = model.eval()(torch.rand(3, 6, 48, 80))
    assert torch.allclose(out.pose[:, 2], torch.tensor(mean[2], dtype=torch.float32), atol=0.3 * std[2])


@pytest.mark.slow
def test_quick_demo_reads_motion_from_pixels(tmp_path):
    """The CI learning test: `xvo demo --quick` (500 steps of the half-width plain-CNN peer at
    64 x 112 on 48 short drives, through the trainer, data loader, inference and evaluation)
    beats the constant-motion baseline on a held-out drive by clear margins. A model that
    ignores its input scores ~1.0x the baseline on both figures. Measured: 0.44x / 0.29x
    (docs/benchmarks.md, "The demo")."""
    s = run_demo(DemoConfig.quick(out=str(tmp_path / "demo"), device="cpu"), say=lambda *_: None, progress=False)
    m, c = s["model"], s["constant"]
    assert m["trans_err"] < 0.5 * c["trans_err"], s
    assert m["yaw_err"] < 0.4 * c["yaw_err"], s
    assert not s["collapsed"]
    assert (tmp_path / "demo" / "prediction" / "test00.png").is_file()
    assert (tmp_path / "demo" / "eval" / "metrics.json").is_file()
    if (Path.cwd().parent / "shared" / "data" / "real" / "kitti07").is_dir():  # the real clip beside the repo
        real = s["real"]["models"]
        assert set(real) == {"demo plain-cnn", "shipped default model"}
        # the shipped model reads the real turns; the demo's procedural drives barely turn
        assert real["shipped default model"]["yaw_ratio"] < 0.5 * real["demo plain-cnn"]["yaw_ratio"], real


def test_demo_real_clip_needs_its_ground_truth_before_any_work(tmp_path):
    from xvo.errors import InputError

    with pytest.raises(InputError, match="--real-gt"):
        run_demo(DemoConfig.quick(out=str(tmp_path / "demo"), real_clip=str(tmp_path)), say=lambda *_: None)
    assert not (tmp_path / "demo").exists()


def test_freeze_fixes_the_named_parameters_and_rejects_unknown_prefixes():
    from xvo.errors import InputError
    from xvo.model import build_model, model_config
    from xvo.train.setup import freeze

    net = build_model(model_config("small", overrides=TINY_MODEL))
    names = freeze(net, ["encoder.stage1"])
    assert names and all(n.startswith("encoder.stage1.") for n in names)
    assert all(p.requires_grad for n, p in net.named_parameters() if not n.startswith("encoder.stage1."))
    with pytest.raises(InputError, match="freeze: no parameter"):
        freeze(net, ["encoder.stage9"])


def test_init_encoder_on_a_network_without_a_flow_encoder_is_one_error_not_an_attribute_error():
    from xvo.errors import InputError
    from xvo.model import build_model, model_config
    from xvo.train.setup import load_encoder_init

    with pytest.raises(InputError, match="plain-cnn architecture has no flow encoder"):
        load_encoder_init(build_model(model_config("plain-cnn")), "builtin")


def test_encoder_weights_load_strictly_with_clear_errors(tmp_path):
    from safetensors.torch import save_file

    from xvo.errors import InputError
    from xvo.model import build_model, model_config
    from xvo.train.pretrain import builtin_encoder_path, load_encoder

    src = build_model(model_config("small"))
    path = tmp_path / "enc.safetensors"
    save_file({f"encoder.{k}": v.contiguous() for k, v in src.encoder.state_dict().items()}, str(path))
    dst = build_model(model_config("small"))
    load_encoder(dst, path)
    for k, v in src.encoder.state_dict().items():
        assert torch.equal(v, dst.encoder.state_dict()[k])
    with pytest.raises(InputError, match="shape differs"):
        load_encoder(build_model(model_config("paper")), path)
    with pytest.raises(InputError, match="not found"):
        load_encoder(dst, tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(InputError, match="safetensors"):
        load_encoder(dst, tmp_path / "junk.safetensors")
    with pytest.raises(InputError, match="no shipped encoder"):
        builtin_encoder_path(model_config("paper"))


def test_builtin_small_encoder_is_shipped_and_computes_flow(tmp_path):
    """The shipped weights load into `small`, and on a drive it never saw (another seed) its flow
    is far closer to the exact flow than zero flow is."""
    from xvo.data.dataset import SequenceDataset
    from xvo.model import build_model, model_config
    from xvo.synth.generate import generate_sequence
    from xvo.train.pretrain import _epe, builtin_encoder_path, flow_outputs, load_encoder

    net = build_model(model_config("small")).eval()
    load_encoder(net, builtin_encoder_path(net.config))
    generate_sequence("kitti", 6, scale=0.26, seed=4242, out_root=tmp_path, seq_name="00", audio=False)
    ds = SequenceDataset(tmp_path, size=(96, 160), audio_len=0, labels=["flow"], label_size=(24, 40))
    x = torch.stack([torch.cat((ds[i]["img1"], ds[i]["img2"])) for i in range(len(ds))])
    y = torch.stack([ds[i]["flow"] for i in range(len(ds))])
    v = torch.stack([ds[i]["flow_mask"] for i in range(len(ds))])
    with torch.no_grad():
        _, flow = flow_outputs(net.encoder, x)
    assert _epe(flow, y, v) < 0.6 * _epe(torch.zeros_like(y), y, v)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pyramid_epe_is_zero_on_the_label_pyramid_and_trains_every_level(dtype):
    """Each coarse level is scored against the label averaged over its cells and rescaled to its
    own pixels: the label's own pyramid scores ~0, and every level gets a gradient."""
    import torch.nn.functional as F

    from xvo.train.pretrain import pyramid_epe

    g = torch.Generator().manual_seed(0)
    label = torch.randn(2, 2, 24, 40, generator=g, dtype=dtype)
    valid = torch.ones(2, 24, 40, dtype=torch.bool)
    sizes = [(1, 2), (3, 5), (6, 10), (12, 20)]
    exact = [F.adaptive_avg_pool2d(label, s) * torch.tensor([s[1] / 40, s[0] / 24], dtype=dtype).view(1, 2, 1, 1)
             for s in sizes]
    assert float(pyramid_epe(exact, label, valid)) < 2e-3  # the EPE floor is sqrt(1e-6)
    flows = [torch.zeros(2, 2, *s, dtype=dtype, requires_grad=True) for s in sizes]
    loss = pyramid_epe(flows, label, valid)
    assert float(loss.detach()) > 0.1
    loss.backward()
    assert all(float(f.grad.abs().sum()) > 0 for f in flows)
    # Invalid pixels do not count: garbage there changes nothing.
    valid[:, :, 20:] = False
    noisy = label.clone()
    noisy[..., 20:] = 1e3
    assert torch.allclose(pyramid_epe(flows, label, valid), pyramid_epe(flows, noisy, valid))


def test_two_stage_model_starts_from_a_one_stage_encoder_file(tmp_path):
    from safetensors.torch import save_file

    from xvo.model import build_model, model_config
    from xvo.train.pretrain import load_encoder

    one = build_model(model_config("small"))
    path = tmp_path / "enc.safetensors"
    save_file({f"encoder.{k}": v.contiguous() for k, v in one.encoder.state_dict().items()}, str(path))
    two = build_model(model_config("small", overrides=["encoder.stages=2"]))
    before = {k: v.clone() for k, v in two.encoder.state_dict().items() if k.startswith("stage2.")}
    load_encoder(two, path)
    state = two.encoder.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in one.encoder.state_dict().items())
    assert all(torch.equal(v, state[k]) for k, v in before.items())
