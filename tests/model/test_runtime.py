"""The default path's runtime choices (xvo.model.runtime): precision picked from the hardware, the
float32 head under autocast."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.errors import InputError
from xvo.model import build_model, model_config, runtime

EPYC_FLAGS = frozenset("fpu sse avx2 avx512f avx512bw avx512_vnni avx512_bf16".split())
XEON_AVX512_FLAGS = frozenset("fpu sse avx2 avx512f avx512bw avx512_vnni".split())
SAPPHIRE_RAPIDS_FLAGS = frozenset("fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile amx_int8".split())


@pytest.fixture
def flags(monkeypatch):
    """Set the CPU flags the runtime sees."""

    def set_flags(value: frozenset[str]) -> None:
        monkeypatch.setattr(runtime, "cpu_flags", lambda: value)

    return set_flags


@pytest.mark.parametrize(("cpu", "expected"), [(EPYC_FLAGS, "bf16"), (SAPPHIRE_RAPIDS_FLAGS, "bf16"),
                                               (XEON_AVX512_FLAGS, "float32"), (frozenset(), "float32")])
def test_auto_precision_follows_native_bf16_flags(flags, cpu, expected):
    flags(cpu)
    assert runtime.resolve_precision("auto", "cpu", (384, 640)) == expected
    assert runtime.resolve_precision("auto", "cpu") == expected


def test_auto_precision_keeps_float32_for_small_inputs_on_a_bf16_cpu(flags):
    flags(EPYC_FLAGS)
    assert runtime.resolve_precision("auto", "cpu", (96, 160)) == "float32"  # small: measured no faster
    assert runtime.resolve_precision("auto", "cpu", (96, 320)) == "bf16"  # the shipped flow CNN: 1.36x


def test_explicit_precisions_are_kept_whatever_the_cpu(flags):
    for cpu in (EPYC_FLAGS, frozenset()):
        flags(cpu)
        assert runtime.resolve_precision("float32", "cpu", (384, 640)) == "float32"
        assert runtime.resolve_precision("bf16", "cpu", (48, 80)) == "bf16"
    with pytest.raises(InputError, match="precision must be one of auto, float32, bf16"):
        runtime.resolve_precision("fp8")


@pytest.mark.parametrize(("capability", "expected"), [((9, 0), "bf16"), ((8, 0), "bf16"), ((7, 5), "float32")])
def test_auto_precision_on_cuda_follows_the_compute_capability(monkeypatch, capability, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    assert runtime.resolve_precision("auto", "cuda", (96, 160)) == expected


def test_cpu_flags_read_from_proc_cpuinfo_or_nothing():
    flags = runtime.cpu_flags()
    assert isinstance(flags, frozenset)
    if (path := __import__("pathlib").Path("/proc/cpuinfo")).is_file() and "flags" in path.read_text():
        assert "fpu" in flags or "fp" in flags  # every x86 CPU has an FPU; ARM says "fp"
    assert runtime.cpu_model() and "(" in runtime.cpu_description()


def test_cpu_description_names_the_bf16_and_amx_flags(flags, monkeypatch):
    monkeypatch.setattr(runtime, "cpu_model", lambda: "AMD EPYC")
    flags(EPYC_FLAGS)
    assert runtime.cpu_description() == "AMD EPYC (avx2 avx512f avx512_bf16 avx512_vnni; no AMX)"
    flags(SAPPHIRE_RAPIDS_FLAGS)
    assert runtime.cpu_description() == "AMD EPYC (avx2 avx512f avx512_bf16 amx_bf16 amx_tile)"


@pytest.mark.parametrize("batch", [1, 3])
def test_head_runs_in_float32_under_bf16_autocast(batch):
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=["input_size=[48,80]"])).eval()
    x = torch.rand(batch, 6, 48, 80)
    with torch.inference_mode():
        ref = net(x, aux=False)
        tokens = net.features(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(x, aux=False)
            head_pose, head_fisher, _ = net.head(tokens.bfloat16())
    assert out.pose.dtype == out.fisher.dtype == torch.float32
    assert head_pose.dtype == torch.float32
    # the head's float32 on bf16-rounded tokens: only the input rounding remains
    exact_pose, exact_fisher, _ = net.head(tokens.bfloat16().float())
    torch.testing.assert_close(head_pose, exact_pose, rtol=0, atol=0)
    torch.testing.assert_close(head_fisher, exact_fisher.view_as(head_fisher), rtol=0, atol=0)
    # the whole network in bf16 stays near float32 (random init: outputs of order 0.1)
    assert float((out.pose - ref.pose).abs().max()) < 2e-2


def test_head_outside_autocast_is_unchanged():
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=["input_size=[48,80]"])).eval()
    tokens = torch.randn(2, *net.features(torch.rand(1, 6, 48, 80)).shape[1:], dtype=torch.float64)
    pose, _, _ = net.head.double()(tokens)
    assert pose.dtype == torch.float64  # no cast to float32 outside autocast


def test_pair_stream_takes_bf16_on_a_bf16_cpu_for_large_inputs(flags):
    from xvo.stream import PairStream

    flags(EPYC_FLAGS)
    big = build_model(model_config("flow-cnn")).eval()
    small = build_model(model_config("small", overrides=["input_size=[48,80]"])).eval()
    assert PairStream(big).precision == "bf16"
    assert PairStream(small).precision == "float32"
    assert PairStream(big, "float32").precision == "float32"
    flags(XEON_AVX512_FLAGS)
    assert PairStream(big).precision == "float32"
    frames = np.random.default_rng(0).integers(0, 255, (3, 96, 320, 3), dtype=np.uint8)
    flags(EPYC_FLAGS)
    a = PairStream(big, "float32").push(frames)
    b = PairStream(big).push(frames)
    assert np.abs(a.translation - b.translation).max() < 5e-3  # bf16 moves the pose little


def test_training_precision_takes_bf16_wherever_it_is_native(flags):
    flags(EPYC_FLAGS)
    assert runtime.train_precision("auto", "cpu") == "bf16"  # any input size: a batch has the work
    flags(XEON_AVX512_FLAGS)
    assert runtime.train_precision("auto", "cpu") == "float32"
    assert runtime.train_precision("bf16", "cpu") == "bf16"
    assert runtime.train_precision("float32", "cpu") == "float32"
    with pytest.raises(InputError, match="fp16 needs a CUDA device"):
        runtime.train_precision("fp16", "cpu")
    with pytest.raises(InputError, match="precision must be one of auto, float32, bf16, fp16"):
        runtime.train_precision("half", "cpu")


def test_a_bf16_run_of_xvo_records_its_precision_and_trains_finite_steps(flags, tmp_path):
    """summary.json says what ``auto`` chose; bf16 training steps update the weights like float32's."""
    import json

    from xvo.config import from_dict
    from xvo.synth.generate import generate_sequence
    from xvo.train.config import TrainConfig
    from xvo.train.trainer import train

    generate_sequence("kitti", 6, 0.2, 0, tmp_path / "data", "00", audio=False)
    flags(EPYC_FLAGS)
    runs = {}
    for precision in ("auto", "float32"):
        cfg = from_dict(TrainConfig, {"model": "small", "model_overrides": ["input_size=[144,160]"],
                                      "data": [{"root": str(tmp_path / "data")}], "epochs": 1, "max_steps": 2,
                                      "batch_size": 2, "workers": 0, "precision": precision,
                                      "out": str(tmp_path / precision), "name": precision})
        train(cfg, progress=False)
        runs[precision] = json.loads((tmp_path / precision / "summary.json").read_text())
    assert runs["auto"]["precision"] == "bf16" and runs["float32"]["precision"] == "float32"
    assert abs(runs["auto"]["last_loss"] - runs["float32"]["last_loss"]) < 0.05 * abs(runs["float32"]["last_loss"]) + 0.05


def test_bf16_training_keeps_dilated_convolutions_out_of_channels_last():
    """oneDNN's bf16 channels-last weight gradient of a dilated convolution is NaN (or a crash), so
    a model with one (XVO's context network) trains in the default layout in bf16 on the CPU."""
    xvo_net = build_model(model_config("small", overrides=["input_size=[48,80]"]))
    cnn = build_model(model_config("flow-cnn"))
    assert runtime.has_dilated_convolution(xvo_net) and not runtime.has_dilated_convolution(cnn)
    assert not runtime.train_channels_last("auto", "cpu", "bf16", xvo_net)
    assert runtime.train_channels_last("auto", "cpu", "bf16", cnn)  # no dilation: channels-last stays
    assert runtime.train_channels_last("auto", "cpu", "float32", xvo_net)
    assert runtime.train_channels_last("off", "cpu", "bf16", xvo_net) is False
    with pytest.raises(InputError, match="channels_last: on with precision bf16"):
        runtime.train_channels_last("on", "cpu", "bf16", xvo_net)


@pytest.mark.parametrize("preset", ["small", "flow-cnn"])
def test_lower_precision_weights_give_what_autocast_gives_and_come_back(preset):
    from xvo.model.runtime import lower_precision_weights

    torch.manual_seed(0)
    net = build_model(model_config(preset, overrides=["input_size=[48,80]"] if preset == "small" else None)).eval()
    h, w = net.config.input_size
    x = torch.rand(2, 6, h, w)
    before = {n: p.data for n, p in net.named_parameters()}
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        reference = net(x, aux=False)
        with lower_precision_weights(net):
            dtypes = {n: p.dtype for n, p in net.named_parameters()}
            out = net(x, aux=False)
    assert torch.equal(out.pose, reference.pose) and torch.equal(out.fisher, reference.fisher)
    assert all(dtypes[n] == torch.float32 for n in dtypes if n.startswith("head."))  # the float32 block
    assert any(d == torch.bfloat16 for d in dtypes.values())
    # the very float32 storage again, not a copy cast back
    assert all(p.data_ptr() == before[n].data_ptr() and p.dtype == torch.float32 for n, p in net.named_parameters())


def test_a_bf16_stream_gives_the_weights_back_in_float32_when_closed():
    from xvo.stream import PairStream

    net = build_model(model_config("small", overrides=["input_size=[48,80]"])).eval()
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    stream = PairStream(net, "bf16")
    frames = np.random.default_rng(0).integers(0, 256, (3, 60, 100, 3), dtype=np.uint8)
    assert len(stream.push(frames)) == 2
    assert any(p.dtype == torch.bfloat16 for p in net.parameters())  # held for the stream's life
    stream.close()
    for n, p in net.named_parameters():
        assert p.dtype == torch.float32 and torch.equal(p, before[n]), n
