"""The ``flow-cnn`` network: a plain CNN on DIS optical flow (and pixel coordinates)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.errors import InputError
from xvo.model import build_model, load_model, model_config
from xvo.model.dis import dis_flow, rgb_to_grey
from xvo.model.peer import FLOW_UNIT, flow_input

SMALL = ["input_size=[48,160]", "cnn.channels=[8,16,16,16,16]"]


def _textured_pair(shift: int, h: int = 48, w: int = 160, seed: int = 0) -> torch.Tensor:
    """(1, 6, h, w): a smooth random texture and the same texture moved ``shift`` px to the right."""
    import cv2

    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 255, (h, w + 40, 3)).astype(np.uint8), (5, 5), 1.5)
    a = big[:, 20 : 20 + w]
    b = big[:, 20 - shift : 20 - shift + w]
    pair = np.concatenate([a, b], -1).astype(np.float32) / 255.0
    return torch.from_numpy(pair).permute(2, 0, 1)[None]


@pytest.mark.parametrize("shift", [0, 2, -3])
def test_flow_input_reads_the_motion_of_the_picture(shift):
    x = flow_input(_textured_pair(shift))
    assert x.shape == (1, 4, 48, 160)
    dx = x[0, 0, 8:-8, 8:-8] * FLOW_UNIT
    assert float(dx.median()) == pytest.approx(shift, abs=0.25)
    assert float(x[0, 1, 8:-8, 8:-8].abs().median()) < 0.1  # no vertical motion
    # coordinates: x from -1 (left) to 1 (right), y from -1 (top) to 1 (bottom)
    assert float(x[0, 2, 0, 0]) == -1.0 and float(x[0, 2, 0, -1]) == 1.0 and float(x[0, 3, -1, 0]) == 1.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 3])
def test_flow_cnn_predicts_a_pose_per_pair_and_trains_its_body(dtype, batch):
    torch.manual_seed(0)
    net = build_model(model_config("flow-cnn", overrides=SMALL)).to(dtype)
    assert type(net).__name__ == "PlainCNN" and net.config.cnn.input == "flow"
    pair = torch.cat([_textured_pair(k, seed=k) for k in range(batch)]).to(dtype)
    out = net(pair)
    assert out.pose.shape == (batch, 6) and out.pose.dtype == dtype
    out.pose.sum().backward()
    assert net.body[0].weight.grad is not None and net.body[0].weight.grad.abs().sum() > 0
    assert net.body[0].weight.shape[1] == 4  # flow (2) + coordinates (2)


def test_flow_cnn_sees_the_motion_not_the_picture():
    """Two different textures moved alike give one input; one texture moved differently does not."""
    a, b, c = flow_input(_textured_pair(2, seed=1)), flow_input(_textured_pair(2, seed=2)), flow_input(_textured_pair(-2, seed=1))
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))
    assert float((a - b)[inner].abs().mean()) < 0.1 < float((a - c)[inner].abs().mean())


def test_the_preset_is_kittis_aspect_and_flow_belongs_to_the_cnn():
    cfg = model_config("flow-cnn")
    assert cfg.input_size == (96, 320) and cfg.cnn.input == "flow" and cfg.architecture == "plain-cnn"
    with pytest.raises(InputError, match="cnn.input"):
        model_config("small", overrides=["cnn.input=flow"])
    with pytest.raises(InputError, match="cnn.input"):
        model_config("plain-cnn", overrides=["cnn.input=pixels"])


def test_dis_flow_checks_its_input_and_labeller_grey_is_opencvs():
    import cv2

    with pytest.raises(ValueError, match="uint8"):
        dis_flow(np.zeros((1, 8, 8), np.float32), np.zeros((1, 8, 8), np.float32))
    rgb = np.random.default_rng(0).integers(0, 255, (2, 9, 11, 3), dtype=np.uint8)
    np.testing.assert_array_equal(rgb_to_grey(rgb)[1], cv2.cvtColor(rgb[1], cv2.COLOR_RGB2GRAY))
    with pytest.raises(InputError, match="DIS preset"):
        from xvo.model.dis import dis_instance

        dis_instance("slowest")


def test_export_of_a_flow_model_is_one_clear_error(tmp_path):
    from xvo.model.export import export_onnx

    with pytest.raises(InputError, match="DIS optical flow, which ONNX cannot express"):
        export_onnx(build_model(model_config("flow-cnn", overrides=SMALL)), tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("shape", [(90, 160), (370, 1226), (60, 400)])
def test_input_fit_crop_keeps_pixels_square_in_training_and_inference_alike(tmp_path, shape):
    """A frame of another aspect ratio enters through its centred band of the input's ratio; the
    training dataset and `prepare` cut the same band."""
    from xvo.data.augment import FULL, fit_window
    from xvo.data.dataset import SequenceDataset
    from xvo.synth.generate import generate_sequence

    win = fit_window(FULL, *shape, (96, 320))
    band_h, band_w = win.height * shape[0], win.width * shape[1]
    assert band_w / band_h == pytest.approx(320 / 96, rel=0.02) or (win.height == 1.0 and win.width == 1.0)
    assert win.top == pytest.approx((1 - win.height) / 2) and win.left == pytest.approx((1 - win.width) / 2)

    root = tmp_path / "data"
    generate_sequence("youtube", 3, scale=0.1, seed=0, out_root=root, seq_name="00")  # 128 x 72: 16:9
    net = build_model(model_config("flow-cnn", overrides=[*SMALL, "input_fit=crop"])).eval()
    ds = SequenceDataset(root, size=net.config.input_size, audio_len=0, labels=(), fit="crop")
    item = ds[0]
    from xvo.layout import read_image, read_sequence

    frame = read_image(read_sequence(root, "00").frame_path(0))
    ours = net.prepare(frame, frame)[0, :3]
    assert item["img1"].shape == ours.shape
    assert float((item["img1"] - ours).abs().mean()) < 0.02  # the same band (interpolation aside)
    stretched = build_model(model_config("flow-cnn", overrides=SMALL)).eval().prepare(frame, frame)[0, :3]
    assert float((stretched - ours).abs().mean()) > 0.02  # a squashed frame is another input


def test_exact_flow_replaces_dis_where_given_and_only_there():
    pair = _textured_pair(2)
    exact = torch.full((1, 2, 48, 160), float("nan"))
    exact[:, :, :24] = 5.0  # the top half: a given flow of 5 px
    x, dis = flow_input(pair, exact), flow_input(pair)
    assert torch.all(x[:, :2, :24] == 5.0 / FLOW_UNIT)
    torch.testing.assert_close(x[:, :, 24:], dis[:, :, 24:])
    net = build_model(model_config("flow-cnn", overrides=SMALL)).eval()
    assert not torch.allclose(net(pair, flow=exact).pose, net(pair).pose)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("gain", [0.5, 0.8, 1.25])
def test_rescale_to_exact_gives_dis_the_exact_gain_pair_by_pair(dtype, gain):
    from xvo.model.peer import rescale_to_exact

    g = torch.Generator().manual_seed(0)
    exact = (torch.randn(3, 2, 12, 20, generator=g) * 4).to(dtype)
    noise = 0.05 * torch.randn(exact.shape, generator=g).to(dtype)
    dis = gain * exact + noise
    dis[:, :, :3] = 0.0  # a hole, as DIS leaves on a flat patch: kept, not filled
    exact[2] = float("nan")  # a pair that reads DIS as it is
    out = rescale_to_exact(dis, exact)
    assert out.dtype == dtype
    torch.testing.assert_close(out[2], dis[2])
    assert torch.all(out[:2, :, :3] == 0.0)
    ratio = (out[:2, :, 3:] / exact[:2, :, 3:]).median()
    assert abs(float(ratio) - 1.0) < 0.03
    tiny = torch.full((1, 2, 4, 4), 0.1, dtype=dtype)  # no pixel with enough motion to measure the gain
    torch.testing.assert_close(rescale_to_exact(0.3 * tiny, tiny), 0.3 * tiny)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rescale_by_row_makes_up_a_shortfall_that_grows_down_the_frame(dtype):
    """DIS reading the lower rows shorter (the near road's large motion): one gain per pair leaves
    the bottom short and the top long; a gain per row band gets both right, keeps DIS's holes and
    gives a band without enough motion the whole frame's gain."""
    from xvo.model.peer import ROW_BANDS, rescale_to_exact

    g = torch.Generator().manual_seed(1)
    H = 6 * ROW_BANDS
    exact = (torch.randn(2, 2, H, 20, generator=g) * 4).to(dtype)
    share = torch.linspace(0.95, 0.6, H, dtype=dtype).view(1, 1, H, 1)  # DIS's share of the motion, by row
    dis = share * exact
    dis[:, :, :, :2] = 0.0  # a hole, kept
    exact[1, :, : H // ROW_BANDS] = 0.1  # the top band of pair 1: too little motion to measure
    whole, rows = rescale_to_exact(dis, exact), rescale_to_exact(dis, exact, bands=ROW_BANDS)

    def ratio(out, r0, r1, b=0):
        return float((out[b, :, r0:r1, 2:] / exact[b, :, r0:r1, 2:]).median())

    assert ratio(whole, H - 3, H) < 0.85 and ratio(whole, 0, 3) > 1.15
    for r0 in range(0, H, 3):
        assert abs(ratio(rows, r0, r0 + 3) - 1.0) < 0.05
    assert torch.all(rows[:, :, :, :2] == 0.0) and rows.dtype == dtype
    torch.testing.assert_close(rows[1, :, 0], whole[1, :, 0])  # the unmeasured top band: the frame's gain


def test_dis_gain_by_row_needs_rescaled_dis():
    from xvo.train.config import TrainConfig

    with pytest.raises(InputError, match="dis_gain_by_row"):
        TrainConfig(dis_gain_by_row=True)
    assert TrainConfig(dis_gain_by_row=True, exact_flow_prob=0.5, exact_flow_use="replace-rescale").dis_gain_by_row


def test_rescaled_dis_is_what_a_flow_network_reads_when_asked():
    pair = _textured_pair(2)
    exact = 2.0 * flow_input(pair)[:, :2] * FLOW_UNIT  # DIS would read half of this motion
    x = flow_input(pair, exact, rescale_dis=True)
    torch.testing.assert_close(x[:, :2], 2.0 * flow_input(pair)[:, :2], atol=1e-5, rtol=1e-5)
    with pytest.raises(InputError, match="exact_flow_use must be replace, rescale or replace-rescale"):
        from xvo.train.config import TrainConfig

        TrainConfig(exact_flow_use="blend")


def test_a_mask_of_pairs_reads_rescaled_dis_and_the_others_the_exact_flow():
    """``exact_flow_use: replace-rescale``: no pair of the batch reads DIS at its own gain."""
    pair = torch.cat((_textured_pair(2), _textured_pair(3, seed=1)))
    dis = flow_input(pair)[:, :2] * FLOW_UNIT
    exact = 2.0 * dis  # DIS would read half of this motion
    x = flow_input(pair, exact, rescale_dis=torch.tensor([True, False]))
    torch.testing.assert_close(x[0, :2], 2.0 * dis[0] / FLOW_UNIT, atol=1e-5, rtol=1e-5)  # DIS, its gain made right
    torch.testing.assert_close(x[1, :2], exact[1] / FLOW_UNIT)  # the exact flow itself
    assert not torch.allclose(x[0, :2], x[1, :2])


def test_exact_flow_prob_is_a_probability_for_flow_networks_only(tmp_path):
    from xvo.train.config import SplitConfig, TrainConfig
    from xvo.train.setup import build_dataset

    with pytest.raises(InputError, match="exact_flow_prob"):
        TrainConfig(exact_flow_prob=1.5)
    with pytest.raises(InputError, match="cnn.input: flow"):
        build_dataset([SplitConfig(root=str(tmp_path))], model_config("small"), TrainConfig(exact_flow_prob=0.5),
                      train=True)


def test_texture_channel_marks_where_flow_can_be_read():
    """cnn.texture: a fifth channel, high on texture, zero on a flat patch and along a straight
    edge (the aperture problem), before the coordinates; the body reads five channels."""
    pair = _textured_pair(2)
    flat = pair.clone()
    flat[:, :, :, :80] = 0.5  # the left half flat in both frames
    x = flow_input(flat, texture=True)
    assert x.shape == (1, 5, 48, 160)
    tex = x[0, 2]
    assert float(tex[8:-8, 8:70].max()) == 0.0 and float(tex[8:-8, 90:-8].median()) > 0.3
    edge = torch.zeros(1, 6, 48, 160)
    edge[:, :, :, 80:] = 1.0  # one vertical edge: texture in one direction only
    assert float(flow_input(edge, texture=True)[0, 2].max()) < 0.05
    assert torch.equal(x[:, :2], flow_input(flat)[:, :2]) and torch.equal(x[:, 3:], flow_input(flat)[:, 2:])
    net = build_model(model_config("flow-cnn", overrides=[*SMALL, "cnn.texture=true"])).eval()
    assert net.body[0].weight.shape[1] == 5 and net(pair).pose.shape == (1, 6)
    with pytest.raises(InputError, match="cnn.texture"):
        model_config("plain-cnn", overrides=["cnn.texture=true"])


def test_texture_channel_model_saves_and_loads(tmp_path):
    torch.manual_seed(0)
    net = build_model(model_config("flow-cnn", overrides=[*SMALL, "cnn.texture=true"])).eval()
    net.save(tmp_path / "m.safetensors")
    back = load_model(tmp_path / "m.safetensors").eval()
    pair = _textured_pair(1)
    assert back.config.cnn.texture and torch.equal(back(pair).pose, net(pair).pose)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_flow_cnn_with_audio_predicts_the_pair_window_from_its_pooled_cells(dtype, tmp_path):
    """The self-training recipe's audio student of the shipped network: XVO's audio decoder reads
    the 3 x 5 pooled cells as tokens; its loss trains the body, and the model saves and loads."""
    torch.manual_seed(0)
    net = build_model(model_config("flow-cnn", aux=["audio"], overrides=[*SMALL, "cnn.texture=true"])).to(dtype)
    pair = torch.cat([_textured_pair(k, seed=k) for k in (1, 2)]).to(dtype)
    out = net(pair)
    assert out.audio.shape == (2, 2, net.config.audio.length) and out.audio.dtype == dtype
    out.audio.square().mean().backward()
    assert net.body[0].weight.grad.abs().sum() > 0  # the audio task shapes the features the pose reads
    assert net.head.pose.weight.grad is None or net.head.pose.weight.grad.abs().sum() == 0
    assert net(pair, aux=False).audio is None
    net.eval().save(tmp_path / "m.safetensors")
    back = load_model(tmp_path / "m.safetensors").to(dtype).eval()
    assert back.config.aux == ["audio"] and torch.allclose(back(pair).audio, net(pair).audio, atol=1e-5)
    with pytest.raises(InputError, match="only the audio decoder"):
        model_config("flow-cnn", aux=["audio", "depth"])
