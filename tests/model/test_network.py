import itertools
import math

import pytest
import torch

from xvo.errors import InputError
from xvo.model import AUX_TASKS, build_model, load_model, model_config
from xvo.model.decoders import upsampling_schedule

SUBSETS = [list(c) for r in range(len(AUX_TASKS) + 1) for c in itertools.combinations(AUX_TASKS, r)]


@pytest.mark.parametrize("aux", SUBSETS, ids=lambda a: "+".join(a) or "teacher")
def test_small_forward_backward_every_task_subset(aux):
    torch.manual_seed(0)
    net = build_model(model_config("small", aux=aux))
    x = torch.rand(2, 6, 96, 160)
    out = net(x)
    assert out.translation.shape == (2, 3) and out.euler.shape == (2, 3) and out.fisher.shape == (2, 3, 3)
    for task in AUX_TASKS:
        assert (getattr(out, task) is not None) == (task in aux)
    if "audio" in aux:
        assert out.audio.shape == (2, 2, 4410)
    for task in ("seg", "flow", "depth"):
        if task in aux:
            assert getattr(out, task).shape == (2, 2, 24, 40)
    if "seg" in aux:
        assert 0 <= out.seg.min().item() and out.seg.max().item() <= 1
    loss = out.pose.square().mean() + out.fisher.square().mean()
    loss = loss + sum(getattr(out, t).square().mean() for t in aux)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, f"parameters without a finite gradient: {missing[:5]}"


def test_aux_false_skips_decoders(small_student):
    with torch.no_grad():
        out = small_student(torch.rand(1, 6, 96, 160), aux=False)
    assert out.seg is None and out.audio is None


def test_paper_shapes_and_parameter_counts():
    """2x3x384x640 -> encoder 102x96x160 -> 80x256 tokens; teacher 31.5 M +- 10 %."""
    from xvo.model.summary import model_summary

    s = model_summary(model_config("paper", aux=list(AUX_TASKS)))
    shapes = dict((k, v) for k, v in s["shapes"])
    assert shapes["encoder (output)"] == [1, 102, 96, 160]
    assert shapes["transformer (tokens)"] == [1, 80, 256]
    assert shapes["head.pose / head.fisher"] == [[1, 6], [1, 3, 3]]
    assert shapes["decoder.audio"] == [1, 2, 4410]
    for t in ("seg", "flow", "depth"):
        assert shapes[f"decoder.{t}"] == [1, 2, 96, 160]
    n = s["parameters"]
    assert abs(n["teacher"] - 31.5e6) <= 0.1 * 31.5e6, n
    assert abs(n["transformer"] - 8.2e6) < 0.1e6 and abs(n["head"] - 2.6e6) < 0.1e6
    assert n["total"] < 80e6


def test_input_shape_error_names_expected(small_teacher):
    with pytest.raises(ValueError, match=r"\(B, 6, 96, 160\)"):
        small_teacher(torch.rand(1, 6, 64, 64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_model(dtype):
    net = build_model(model_config("small")).to(dtype).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 6, 96, 160, dtype=dtype))
    assert out.pose.dtype == dtype and out.fisher.dtype == dtype


def test_euler_unit_rad_reports_degrees():
    net = build_model(model_config("small", overrides=["euler_unit=rad"])).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 6, 96, 160))
    torch.testing.assert_close(out.euler, out.pose[:, 3:] * 180 / math.pi)


def test_batch_independence(small_teacher):
    x = torch.rand(3, 6, 96, 160)
    with torch.no_grad():
        full = small_teacher(x).pose
        one = small_teacher(x[1:2]).pose
    torch.testing.assert_close(full[1:2], one, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "override, match",
    [
        (["input_size=[100,160]"], "does not tile"),
        (["aux=[audio, speech]"], "unknown task"),
        (["aux=[seg, seg]"], "repeated"),
        (["dense.out_size=[50,40]"], "integer multiple"),
        (["transformer.heads=3"], "multiple of heads"),
        (["pair_stem=[16,32,64]"], "two stage widths"),
        # sizes that build no network, or one of terabytes, and weights that mean nothing
        (["input_size=[0,160]"], r"model.input_size\[0\] must be a finite number in \[8, 8192\]"),
        (["input_size=[-96,160]"], r"model.input_size\[0\]"),
        (["input_size=[96,160,3]"], "input_size: expected 2 items, got 3"),
        (["transformer.patch=[0,8]"], r"model.transformer.patch\[0\]"),
        (["transformer.heads=0"], "model.transformer.heads"),
        (["transformer.heads=-4"], "model.transformer.heads"),
        (["transformer.width=1000000000"], r"model.transformer.width must be a finite number in \[1, 65536\]"),
        (["transformer.depth=-1"], "model.transformer.depth"),
        (["transformer.dropout=1.0"], "model.transformer.dropout must be below 1"),
        (["transformer.dropout=-0.1"], "model.transformer.dropout"),
        (["transformer.norm_eps=-1e-5"], "model.transformer.norm_eps"),
        (["encoder.pyramid=[16,-32,64,96,128,196]"], r"model.encoder.pyramid\[1\]"),
        (["cnn.channels=[8,0]"], r"model.cnn.channels\[1\]"),
        (["head.hidden=0"], "model.head.hidden"),
        (["loss.lambda_u=-1"], "model.loss.lambda_u"),
        (["loss.step_eps=0"], "model.loss.step_eps"),
        (["audio.length=0"], "model.audio.length"),
        (["input_size=[96,a]"], "input_size: expected an integer"),
        (["transformer.dropout=nan"], "transformer.dropout: expected a number"),
    ],
)
def test_config_errors(override, match):
    with pytest.raises(InputError, match=match):
        model_config("small", overrides=override)


def test_checkpoint_sidecar_with_an_impossible_width_is_one_error_naming_the_field(tmp_path):
    """A sidecar's configuration is validated before a single tensor is allocated (a width of 1e9
    asked for terabytes)."""
    import json

    from xvo.model import build_model

    net = build_model(model_config("plain-cnn", overrides=["cnn.channels=[4,4,4,4]"]))
    path = net.save(tmp_path / "m.safetensors")
    side = path.with_suffix(".json")
    meta = json.loads(side.read_text())
    meta["config"]["cnn"]["channels"] = [4, 1_000_000_000, 4, 4]
    side.write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"model.cnn.channels\[1\]"):
        load_model(path)


@pytest.mark.parametrize("widths", [[16, 32, 64, 128], [8, 16]])
def test_plain_cnn_stage_widths_come_from_the_config(widths):
    torch.manual_seed(0)
    net = build_model(model_config("plain-cnn", overrides=[f"cnn.channels={widths}", "input_size=[48,80]"])).eval()
    convs = [m for m in net.body.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [w for w in widths for _ in range(2)]
    x = torch.rand(3, 6, 48, 80)
    with torch.no_grad():
        pose = net(x).pose
    assert pose.shape == (3, 6) and torch.isfinite(pose).all()
    assert pose.std(0).min() > 1e-6  # it reads its input


@pytest.mark.parametrize("widths", ["[]", "[16, 0]"])
def test_plain_cnn_rejects_empty_or_zero_widths(widths):
    with pytest.raises(InputError, match="cnn.channels"):
        model_config("plain-cnn", overrides=[f"cnn.channels={widths}"])


def test_config_yaml_with_base(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("base: small\naux: [depth, audio]\ntransformer:\n  depth: 2\n")
    cfg = model_config(p)
    assert cfg.name == "small" and cfg.aux == ["audio", "depth"] and cfg.transformer.depth == 2
    p.write_text("base: small\ntransformer:\n  deepth: 2\n")
    with pytest.raises(InputError, match="deepth"):
        model_config(p)
    with pytest.raises(InputError, match="unknown model config"):
        model_config("huge")


@pytest.mark.parametrize("text, match", [
    ("base: small\naux: [depth\n", r"m\.yaml:3: invalid YAML: expected ',' or '\]'"),
    ("base: small\n  transformer: {depth: 2}\n", r"m\.yaml:2: invalid YAML: mapping values are not allowed"),
    ("- small\n", r"m\.yaml: expected a mapping at the top level"),
    ("transformer:\n  width: 5e-4\n", r"m\.yaml\.transformer\.width: expected an integer"),
])
def test_malformed_model_yaml_is_one_line_naming_the_file(tmp_path, text, match):
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        model_config(p)
    assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="no such model config file"):
        model_config(tmp_path / "missing.yaml")


def test_model_yaml_numbers_in_every_form(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("base: small\nloss:\n  lambda_u: 1E-1\n  rho: 1_025e-3\ntransformer:\n  mlp: 1_024\n")
    cfg = model_config(p)
    assert (cfg.loss.lambda_u, cfg.loss.rho, cfg.transformer.mlp) == (0.1, 1.025, 1024)


def test_dense_decoder_custom_out_size():
    net = build_model(model_config("small", aux=["flow"], overrides=["dense.out_size=[48,80]"])).eval()
    with torch.no_grad():
        assert net(torch.rand(1, 6, 96, 160)).flow.shape == (1, 2, 48, 80)


@pytest.mark.parametrize("grid, out", [((8, 10), (96, 160)), ((4, 5), (24, 40)), ((8, 10), (8, 10)), ((3, 3), (63, 18))])
def test_upsampling_schedule_reaches_size(grid, out):
    strides = upsampling_schedule(grid, out, 11)
    assert len(strides) == 11
    assert math.prod(s[0] for s in strides) * grid[0] == out[0]
    assert math.prod(s[1] for s in strides) * grid[1] == out[1]


def test_audio_decoder_is_deterministic(small_student):
    x = torch.rand(1, 6, 96, 160)
    with torch.no_grad():
        a, b = small_student(x).audio, small_student(x).audio
    assert torch.equal(a, b)


def test_shipped_model_configs_load():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[2] / "configs" / "model").glob("*.yaml"))
    assert files
    for f in files:
        model_config(f)


def test_pair_stem_joins_the_encoder_map_and_the_output_reads_it():
    """The early-fusion branch's map is concatenated to the flow encoder's: changing only what the
    branch sees (its weights) changes the pose, so the head reads it."""
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=["input_size=[48,80]", "pair_stem=[8,16]"])).eval()
    assert net.pair_stem.out_channels == 16 and net.parameter_counts()["pair_stem"] > 0
    x = torch.rand(2, 6, 48, 80)
    with torch.no_grad():
        before = net(x).pose.clone()
        net.pair_stem.body[0].weight.mul_(3.0)
        after = net(x).pose
    assert (before - after).abs().max() > 1e-4


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("stride, groups_of", [(1, (5, 3)), (2, (4, 2, 2)), (1, (8,))])
def test_conv_on_parts_equals_the_convolution_of_the_concatenation(dtype, stride, groups_of):
    from xvo.model.transformer import conv_on_parts

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(sum(groups_of), 6, 3, stride, 1).to(dtype)
    parts = tuple(torch.randn(3, c, 10, 12, dtype=dtype, requires_grad=True) for c in groups_of)
    joint = conv(torch.cat(parts, 1))
    split = conv_on_parts(conv, parts)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(split, joint, atol=tol, rtol=tol)
    g_joint = torch.autograd.grad(joint.square().sum(), (conv.weight, conv.bias, *parts))
    g_split = torch.autograd.grad(split.square().sum(), (conv.weight, conv.bias, *parts))
    for a, b in zip(g_split, g_joint, strict=True):
        torch.testing.assert_close(a, b, atol=10 * tol, rtol=10 * tol)


def test_conv_on_parts_rejects_parts_of_the_wrong_width():
    from xvo.model.transformer import conv_on_parts

    with pytest.raises(ValueError, match="7 channels, the convolution takes 8"):
        conv_on_parts(torch.nn.Conv2d(8, 4, 1), (torch.zeros(1, 4, 2, 2), torch.zeros(1, 3, 2, 2)))


def test_frozen_encoder_map_gets_no_input_gradient_and_the_stem_trains():
    """The token encoder reads the frozen encoder's map and the branch's map as parts: the same
    pose as reading their concatenation, and the branch and the token encoder still get gradients."""
    torch.manual_seed(0)
    net = build_model(model_config("small", overrides=["input_size=[48,80]", "pair_stem=[8,16]"])).train()
    for p in net.encoder.parameters():
        p.requires_grad_(False)
    x = torch.rand(4, 6, 48, 80)
    maps = net._with_stem(net.encoder(x), x)
    assert isinstance(maps, tuple) and not maps[0].requires_grad and maps[1].requires_grad
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(net.transformer(maps), net.transformer(torch.cat(maps, 1)))
    net.train()
    net(x, aux=False).pose.square().sum().backward()
    assert net.pair_stem.body[0].weight.grad.abs().sum() > 0
    assert net.transformer.body[0].weight.grad.abs().sum() > 0
