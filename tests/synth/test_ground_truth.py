"""Ground truth of the renderer: flow vs depth reprojection, mask, photometric consistency."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xvo.geometry import invert_pose
from xvo.layout import read_calib, read_depth, read_flow, read_image, read_mask
from xvo.synth.sensor import to_uint8, tone

from .conftest import reproject_static


def _rel(poses: np.ndarray, i: int) -> np.ndarray:
    return invert_pose(poses[i]) @ poses[i + 1]


@pytest.mark.parametrize("i", [0, 1, 2])
def test_flow_equals_depth_reprojection_on_static_pixels(busy_scene, busy_frames, i):
    fr = busy_frames[i]
    depth = fr.depth.double().numpy()
    flow = fr.flow.double().numpy()
    static = (fr.mask.numpy() == 0) & (depth > 0) & fr.flow_valid.numpy()
    assert static.mean() > 0.3
    rep, _ = reproject_static(depth, busy_scene.settings.K, _rel(busy_scene.path.poses, i))
    err = np.abs(rep - flow)[static].max()
    assert err < 0.05, f"max |flow - reprojection| on static pixels {err:.4f} px"
    assert np.abs(flow[static]).max() > 1.0  # the camera moves: the test is not vacuous


def test_composed_flow_of_a_two_frame_gap_equals_depth_reprojection(busy_scene, busy_frames):
    """The exact flow of a pair two frames apart (a training stride of 2) is the two consecutive
    flows composed: it must equal frame 0's depth reprojected through the two-frame motion."""
    from xvo.data.augment import compose_flow

    f0, f1 = busy_frames[0], busy_frames[1]
    flow, valid = compose_flow(f0.flow.numpy(), f0.flow_valid.numpy(), f1.flow.numpy(), f1.flow_valid.numpy())
    depth = f0.depth.double().numpy()
    poses = busy_scene.path.poses
    rep, _ = reproject_static(depth, busy_scene.settings.K, invert_pose(poses[0]) @ poses[2])
    static = (f0.mask.numpy() == 0) & (depth > 0) & valid
    assert static.mean() > 0.3
    err = np.linalg.norm(rep - flow, axis=-1)[static]
    # bilinear reads across depth edges give a few outliers; the bulk is sub-pixel exact
    assert np.median(err) < 0.02 and np.percentile(err, 95) < 0.2, (np.median(err), np.percentile(err, 95))
    single = np.linalg.norm(f0.flow.double().numpy(), axis=-1)[static]
    assert np.median(np.linalg.norm(rep, axis=-1)[static]) > 1.5 * np.median(single)  # two steps, not one


def test_mask_covers_exactly_the_moving_objects(busy_scene, busy_frames):
    for i, fr in enumerate(busy_frames[:3]):
        mask = fr.mask.numpy()
        assert set(np.unique(mask)) <= {0, 1, 2}
        moving = fr.moving.numpy()
        np.testing.assert_array_equal(mask > 0, moving)
        pid = fr.prim.numpy()
        w = busy_scene.world
        on_prim = pid >= 0
        groups = np.where(on_prim, w.prim_group[np.clip(pid, 0, None)], 0)
        expect = np.where(on_prim & w.group_moving[groups], w.group_class[groups], 0)
        np.testing.assert_array_equal(mask, expect)
        # Every masked pixel really moves: its flow differs from the static reprojection.
        rep, _ = reproject_static(fr.depth.double().numpy(), busy_scene.settings.K, _rel(busy_scene.path.poses, i))
        sel = moving & fr.flow_valid.numpy()
        assert sel.sum() > 50
        gap = np.linalg.norm(rep - fr.flow.double().numpy(), axis=-1)[sel]
        assert (gap > 0.05).mean() > 0.95
    # Parked cars are vehicles but do not move: not in the mask.
    from xvo.synth.world import M_CAR

    w = busy_scene.world
    parked = (w.prim_mat == M_CAR) & (w.prim_group == 0)
    assert parked.any()
    seen = [np.isin(fr.prim.numpy(), np.nonzero(parked)[0]) for fr in busy_frames]
    assert any(s.any() for s in seen) and not any((fr.mask.numpy()[s] > 0).any() for fr, s in zip(busy_frames, seen, strict=True))


def _warp(img: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Backward warp: out(x) = img(x + flow(x)) (bilinear)."""
    import cv2

    h, w = flow.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(img, u + flow[..., 0].astype(np.float32), v + flow[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def photometric_error(scene, frames, i: int) -> tuple[float, float, int]:
    """Mean |I_t - warp(I_t+1, flow)| on static, unoccluded pixels (0-255), the same without
    the flow, and the pixel count."""
    a = to_uint8(tone(frames[i].linear)).astype(np.float32)
    b = to_uint8(tone(frames[i + 1].linear)).astype(np.float32)
    fr, nx = frames[i], frames[i + 1]
    flow = fr.flow.numpy()
    h, w = flow.shape[:2]
    depth = fr.depth.double().numpy()
    _, z_next = reproject_static(depth, scene.settings.K, _rel(scene.path.poses, i))
    d_next = _warp(nx.depth.numpy().astype(np.float32), flow)
    v, u = np.mgrid[0:h, 0:w]
    inside = (u + flow[..., 0] > 1) & (u + flow[..., 0] < w - 2) & (v + flow[..., 1] > 1) & (v + flow[..., 1] < h - 2)
    unocc = np.abs(d_next - z_next) < 0.02 * z_next
    static = (fr.mask.numpy() == 0) & (depth > 0) & fr.flow_valid.numpy() & inside & unocc
    # Skip the outline of objects, where bilinear sampling mixes two surfaces.
    import cv2

    edges = cv2.dilate((np.abs(cv2.Laplacian(depth.astype(np.float32), cv2.CV_32F)) > 0.05 * depth).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    static &= ~edges
    warped = _warp(b, flow)
    err = np.abs(warped - a).mean(-1)[static].mean()
    base = np.abs(b - a).mean(-1)[static].mean()
    return float(err), float(base), int(static.sum())


def test_warping_next_frame_by_flow_reproduces_frame(busy_scene, busy_frames):
    for i in range(3):
        err, base, n = photometric_error(busy_scene, busy_frames, i)
        assert n > 2000
        assert err < 4.0, f"photometric error {err:.2f} / 255"
        assert err < 0.35 * base, (err, base)


def test_written_png_labels_reproject(tmp_path):
    from xvo.synth import generate_sequence

    generate_sequence("kitti", 3, 0.1, 5, tmp_path, "00", sensor=False, time_of_day="day", weather="clear")
    seq = tmp_path / "sequences" / "00"
    K = read_calib(seq / "calib.txt")
    from xvo.trajectory import read_kitti

    poses = read_kitti(tmp_path / "poses" / "00.txt")
    for i in range(2):
        depth, dv = read_depth(seq / "depth" / f"{i:06d}.png")
        flow, fv = read_flow(seq / "flow" / f"{i:06d}.png")
        mask = read_mask(seq / "mask" / f"{i:06d}.png")
        img = read_image(seq / "image_2" / f"{i:06d}.png")
        assert img.shape[:2] == depth.shape == mask.shape == flow.shape[:2] == (38, 124)
        rep, _ = reproject_static(depth.astype(np.float64), K, _rel(poses, i))
        sel = dv & fv & (mask == 0) & (depth < 60)
        err = np.abs(rep - flow)[sel]
        # Quantisation: depth 1/256 m, flow 1/64 px.
        assert err.max() < 0.1 and np.median(err) < 0.02, (err.max(), np.median(err))


def test_exact_npy_match_pngs(tmp_path):
    from xvo.synth import generate_sequence

    generate_sequence("kitti", 2, 0.05, 2, tmp_path, "00", exact=True, audio=False)
    seq = tmp_path / "sequences" / "00"
    d_png, valid = read_depth(seq / "depth" / "000000.png")
    d = np.load(seq / "depth" / "000000.npy")
    assert d.dtype == np.float32
    np.testing.assert_array_equal(d > 0, valid)
    assert np.abs(d - d_png)[valid].max() <= 0.5 / 256 + 1e-6
    f_png, fv = read_flow(seq / "flow" / "000000.png")
    f = np.load(seq / "flow" / "000000.npy")
    np.testing.assert_array_equal(np.isfinite(f).all(-1), fv)
    assert np.abs(f - f_png)[fv].max() <= 0.5 / 64 + 1e-6
    assert not (seq / "flow" / "000001.png").exists()  # N - 1 flows


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_primitive_intersections_against_closed_form(dtype):
    from xvo.synth.render import _hit_box, _hit_cylinder, _hit_sphere

    o = torch.tensor([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0], [0.0, 0.0, 0.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=dtype)
    h = torch.tensor([[1.0, 2.0, 1.0]] * 3, dtype=dtype)
    tb = _hit_box(o, d, h)
    assert tb[0] == pytest.approx(4.0) and torch.isinf(tb[1]) and torch.isinf(tb[2])  # inside: no hit
    tc = _hit_cylinder(o, d, h)
    assert tc[0] == pytest.approx(4.0) and torch.isinf(tc[1])
    # A ray down the axis hits the cap.
    tcap = _hit_cylinder(torch.tensor([[0.0, -5.0, 0.0]], dtype=dtype), torch.tensor([[0.0, 1.0, 0.0]], dtype=dtype), h[:1])
    assert tcap[0] == pytest.approx(3.0)
    ts = _hit_sphere(o, d, h)
    assert ts[0] == pytest.approx(4.0) and torch.isinf(ts[1])


def test_height_field_ground_of_a_climbing_trajectory():
    """Regression: a real trajectory that climbs uses the height-field ground; labels stay exact."""
    from realdata import shared_file
    from xvo.synth import build_scene
    from xvo.trajectory import read_kitti

    poses = read_kitti(shared_file("trajectories/kitti/00.txt"))[2000:2006]
    sc = build_scene("kitti", None, 0.1, seed=1, trajectory=poses, sensor=False, time_of_day="day", weather="clear")
    assert sc.world.ground.flat is None
    frames = [sc.renderer.render(i) for i in range(3)]
    for i in range(2):
        fr = frames[i]
        depth = fr.depth.double().numpy()
        static = (fr.mask.numpy() == 0) & (depth > 0) & fr.flow_valid.numpy()
        rep, _ = reproject_static(depth, sc.settings.K, _rel(poses, i))
        assert np.abs(rep - fr.flow.double().numpy())[static].max() < 0.05
        err, base, n = photometric_error(sc, frames, i)
        assert n > 500 and err < 4.0 and err < 0.35 * base, (err, base)


def test_dusk_street_lamps_keep_photometric_consistency():
    """Regression: lamp light is a static world-space map, so lit scenes still warp exactly."""
    from xvo.synth import build_scene

    sc = build_scene("nuscenes", 4, 0.1, seed=2, sensor=False, time_of_day="dusk", weather="clear")
    assert sc.renderer.lamp_map is not None and float(sc.renderer.lamp_map.max()) > 0
    frames = [sc.renderer.render(i) for i in range(3)]
    for i in range(2):
        err, base, n = photometric_error(sc, frames, i)
        assert n > 1000 and err < 4.0 and err < 0.35 * base, (err, base)


def test_fast_remainder_equals_torch_remainder_bit_for_bit():
    from xvo.synth.render import _mod_exact

    g = torch.Generator().manual_seed(0)
    x = torch.cat([(torch.rand(20000, generator=g) - 0.5) * 4000, torch.tensor([0.0, -0.0, -1e-7, 256.0, -256.0])])
    for m in (1.0, 256.0):
        assert torch.equal(_mod_exact(x, m), torch.remainder(x, m))
    seeds = torch.arange(0, 997, dtype=torch.float32)
    for m in (3.0, 5.0, 7.0):
        assert torch.equal(_mod_exact(seeds, m), torch.remainder(seeds, m))
