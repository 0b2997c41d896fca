"""Augmentation: the same crop on both frames and every dense label, label geometry kept right."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from xvo.data import (
    AugmentConfig,
    SequenceDataset,
    Window,
    photometric,
    sample_window,
    warp_flow,
    warp_image,
    warp_nearest,
)


def photometric_residual(img1: np.ndarray, img2: np.ndarray, flow: np.ndarray, valid: np.ndarray) -> float:
    """Mean |img1(p) - img2(p + flow(p))| over valid pixels whose target lies inside img2."""
    import cv2

    H, W = valid.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    mx, my = xx + flow[..., 0], yy + flow[..., 1]
    warped = cv2.remap(img2.astype(np.float32), mx, my, cv2.INTER_LINEAR)
    inside = valid & (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    assert inside.sum() > 0.3 * H * W
    return float(np.abs(warped - img1.astype(np.float32)).mean(-1)[inside].mean())


def _plane_texture(X: np.ndarray) -> np.ndarray:
    """Band-limited RGB texture on a plane (wavelengths >= ~1 m, i.e. >= ~12 px here)."""
    u, v = X[..., 0], X[..., 1]
    chans = [0.5 + 0.2 * np.sin(2.0 * u + 0.7 * v + p) + 0.15 * np.sin(5.0 * v - 3.0 * u + 2 * p) + 0.1 * np.sin(6.0 * u + p)
             for p in (0.0, 1.0, 2.0)]
    return np.clip(np.stack(chans, -1), 0, 1)


def write_plane_scene(root, H: int = 90, W: int = 160) -> None:
    """Two views of a textured tilted plane z = 8 + 0.05 x + 0.4 y (camera 1 coordinates), the
    second camera moved 0.6 m forward, 0.2 m right and turned 3 degrees; exact forward flow."""
    from xvo import layout
    from xvo.geometry import euler_to_rotation, make_pose

    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    a, b, z0 = 0.05, 0.4, 8.0
    R = euler_to_rotation(np.array([0.0, 3.0, 0.5]), degrees=True)
    t = np.array([0.2, 0.0, 0.6])
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([xx, yy, np.ones_like(xx)], -1) @ np.linalg.inv(K).T

    def hit(origin, dirs):  # (origin + s d).z = z0 + a x + b y
        s = (z0 + a * origin[0] + b * origin[1] - origin[2]) / (dirs[..., 2] - a * dirs[..., 0] - b * dirs[..., 1])
        return origin + s[..., None] * dirs

    X1 = hit(np.zeros(3), rays)
    X2 = hit(t, rays @ R.T)
    img1, img2 = (np.round(_plane_texture(X) * 255).astype(np.uint8) for X in (X1, X2))
    P2 = (X1 - t) @ R  # R^T (X - t), row vectors
    p2 = P2 @ K.T
    p2 = p2[..., :2] / p2[..., 2:]
    flow = p2 - np.stack([xx, yy], -1)
    sp = layout.SequencePaths(root, "plane")
    layout.write_image(sp.image_dir / "000000.png", img1)
    layout.write_image(sp.image_dir / "000001.png", img2)
    layout.write_times(sp.times, [0.0, 0.1])
    layout.write_flow(sp.flow_dir / "000000.png", flow)
    d = X1[..., 2]
    for i in range(2):
        layout.write_depth(sp.depth_dir / layout.frame_name(i), d)
        m = np.zeros((H, W), np.uint8)
        m[10:30, 20:50] = 1
        layout.write_mask(sp.mask_dir / layout.frame_name(i), m)
    layout.write_poses(root, "plane", np.stack([np.eye(4), make_pose(R, t)]))
    layout.write_calib(sp.calib, K)


@pytest.fixture(scope="module", params=["handmade", "synth"])
def scene_root(request, tmp_path_factory):
    """A pair with exact ground-truth flow: the hand-made plane, and the synthetic world."""
    root = tmp_path_factory.mktemp(request.param)
    if request.param == "handmade":
        write_plane_scene(root)
        return root
    gen = pytest.importorskip("xvo.synth.generate")
    if not hasattr(gen, "generate_sequence"):
        pytest.skip("xvo.synth.generate_sequence not available")
    try:
        gen.generate_sequence("kitti", 2, scale=0.2, seed=1, out_root=root, seq_name="00", sensor=False, audio=False)
    except Exception as e:  # the synthetic world is developed separately; its own tests cover it
        pytest.skip(f"xvo.synth could not generate a scene ({type(e).__name__}: {e})")
    return root


def _np(it, key):
    return it[key].numpy().transpose(1, 2, 0)


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("k", [0.7, 0.85])
def test_ground_truth_flow_still_warps_after_crop_resize(scene_root, flip, k):
    """Warping frame 2 by the augmented flow reproduces frame 1 as well as
    before augmentation; the same crop with unscaled (wrong) flow does clearly worse."""
    base = SequenceDataset(scene_root, size=None, audio_len=0, labels=("flow", "mask", "depth"))
    it0 = base[0]
    H, W = it0["img1"].shape[1:]
    ref = photometric_residual(_np(it0, "img1"), _np(it0, "img2"), _np(it0, "flow"), it0["flow_mask"].numpy())
    no_flow = photometric_residual(_np(it0, "img1"), _np(it0, "img2"), 0 * _np(it0, "flow"), it0["flow_mask"].numpy())
    assert ref < 0.5 * no_flow  # the check has power on this scene

    size = (int(H * 1.25), int(W * 1.4))  # another scale and aspect ratio, as to 384 x 640
    win = Window(top=(1 - k) * 0.3, left=(1 - k) * 0.8, height=k, width=k, flip=flip)
    ds = SequenceDataset(scene_root, size=size, audio_len=0, labels=("flow", "mask", "depth"))
    it = ds._build(ds.seqs[0], 0, 1, win)
    img1, img2, flow, valid = _np(it, "img1"), _np(it, "img2"), _np(it, "flow"), it["flow_mask"].numpy()
    aug = photometric_residual(img1, img2, flow, valid)
    assert aug < 1.3 * ref + 0.01
    # the pose label is unchanged by crop and resize (and mirrored by the flip)
    sign = np.array([-1, 1, 1]) if flip else 1
    np.testing.assert_allclose(it["translation"].numpy(), it0["translation"].numpy() * sign, atol=1e-6)
    # negative controls: flow not rescaled, or not mirrored, breaks the warp
    _, _, ch, cw = win.pixels(H, W)
    wrong = flow / np.array([size[1] / cw, size[0] / ch], np.float32)
    if flip:
        wrong = wrong * np.array([-1, 1], np.float32)
    assert photometric_residual(img1, img2, wrong, valid) > 1.5 * aug
    # masks and depth: same window, nearest values only (no blended class ids or depths)
    orig_mask = it0["mask"].numpy()
    assert set(np.unique(it["mask"].numpy())) <= set(np.unique(orig_mask))
    d = it["depth"].numpy()[it["depth_mask"].numpy()]
    assert np.isin(d, it0["depth"].numpy()).all()


def test_dense_labels_follow_the_image_pixels():
    """Coordinate maps through crop + resize: every label lands where the image pixel lands."""
    H, W = 60, 90
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    win = Window(top=0.1, left=0.2, height=0.75, width=0.75)
    size = (48, 64)
    y0, x0, ch, cw = win.pixels(H, W)
    coords = warp_nearest(np.stack([yy, xx], -1), win, size)
    oy, ox = np.mgrid[0 : size[0], 0 : size[1]].astype(np.float64)
    # pixel-centre alignment: source of output p is (p + 0.5) * crop / out - 0.5, nearest pixel
    np.testing.assert_allclose(coords[..., 0], y0 + (oy + 0.5) * ch / size[0] - 0.5, atol=0.5 + 1e-9)
    np.testing.assert_allclose(coords[..., 1], x0 + (ox + 0.5) * cw / size[1] - 0.5, atol=0.5 + 1e-9)
    # a smooth image (a ramp) resized with the same window agrees with the nearest coordinates
    ramp = np.dstack([xx] * 3).astype(np.float32)
    img = warp_image(ramp, win, size)
    np.testing.assert_allclose(img[..., 0], x0 + (ox + 0.5) * cw / size[1] - 0.5, atol=1e-3)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_flow_vectors_scaled_to_output_pixels(dtype):
    """An affine flow u = a x + b, v = c y + d keeps its meaning in output-grid pixels."""
    H, W = 40, 80
    yy, xx = np.mgrid[0:H, 0:W].astype(dtype)
    flow = np.stack([0.05 * xx + 3.0, -0.1 * yy + 1.0], -1)
    valid = np.ones((H, W), bool)
    valid[20, 40] = False
    win = Window(top=0.2, left=0.1, height=0.8, width=0.8)
    size = (32, 100)  # shrink vertically, enlarge horizontally
    f, v = warp_flow(flow, valid, win, size)
    y0, x0, ch, cw = win.pixels(H, W)
    sx, sy = size[1] / cw, size[0] / ch
    src = warp_nearest(np.stack([yy, xx], -1), win, size)
    np.testing.assert_allclose(f[..., 0], np.where(v, (0.05 * src[..., 1] + 3.0) * sx, 0), rtol=1e-5)
    np.testing.assert_allclose(f[..., 1], np.where(v, (-0.1 * src[..., 0] + 1.0) * sy, 0), rtol=1e-5)
    assert f.dtype == np.float32 and v.dtype == bool
    assert (~v).sum() >= 1 and not f[~v].any()


def test_sample_window_statistics():
    rng = np.random.default_rng(0)
    cfg = AugmentConfig(crop_prob=0.7, flip_prob=0.5)
    wins = [sample_window(rng, cfg) for _ in range(4000)]
    cropped = [w for w in wins if w.height < 1]
    assert 0.67 < len(cropped) / len(wins) < 0.73
    ks = np.array([w.height for w in cropped])
    assert ks.min() >= 0.7 and ks.max() <= 1.0 and all(w.height == w.width for w in cropped)
    assert all(w.top + w.height <= 1 + 1e-12 and w.left + w.width <= 1 + 1e-12 for w in cropped)
    assert 0.47 < np.mean([w.flip for w in wins]) < 0.53
    assert sample_window(rng, None) == Window()


@pytest.mark.parametrize("kwargs", [dict(crop_prob=1.5), dict(crop_min=0.0), dict(crop_min=0.9, crop_max=0.8)])
def test_bad_config(kwargs):
    with pytest.raises(ValueError):
        AugmentConfig(**kwargs)


def test_both_frames_share_the_window(tmp_path, make_sequence):
    """Frame 2 is frame 1 shifted by 3 px: after any augmentation, still a pure 3 px * scale shift."""
    from xvo import layout

    H, W = 40, 64
    rng = np.random.default_rng(1)
    big = rng.integers(0, 256, (H, W + 3, 3), dtype=np.uint8)
    sp = layout.SequencePaths(tmp_path, "s")
    layout.write_image(sp.image_dir / "000000.png", np.ascontiguousarray(big[:, 3:]))
    layout.write_image(sp.image_dir / "000001.png", np.ascontiguousarray(big[:, :-3]))
    layout.write_times(sp.times, [0.0, 0.1])
    flow = np.zeros((H, W, 2))
    flow[..., 0] = 3.0
    layout.write_flow(sp.flow_dir / "000000.png", flow)
    ds = SequenceDataset(tmp_path, size=(40, 64), audio_len=0, labels=("flow",), augment=AugmentConfig(crop_prob=1, flip_prob=0.5))
    for idx in range(6):
        it = ds[(0, idx)]
        u = it["flow"][0][it["flow_mask"]]
        assert torch.allclose(u, u[0]) and abs(abs(u[0].item()) - 3.0) < 1.3
        res = photometric_residual(_np(it, "img1") * 255, _np(it, "img2") * 255, _np(it, "flow"), it["flow_mask"].numpy())
        assert res < 40  # random texture: a wrong window would give ~85


# ---------------------------------------------------------------- the second camera's rotation


def _reprojected_flow(depth1: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flow (H, W, 2) and new-camera depth (H, W) of frame-1 pixels at ``depth1`` moved by T."""
    H, W = depth1.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    X = depth1[..., None] * (np.stack([xx, yy, np.ones_like(xx)], -1) @ np.linalg.inv(K).T)
    Xn = (X - T[:3, 3]) @ T[:3, :3]  # R^T (X - t) as rows
    q = Xn @ K.T
    return q[..., :2] / q[..., 2:] - np.stack([xx, yy], -1), Xn[..., 2]


@pytest.mark.parametrize("rotation", [(1.5, 0.0), (-2.0, 0.4), (0.0, -0.5)])
def test_camera_rotation_keeps_images_flow_and_pose_consistent(scene_root, rotation):
    """The turned second frame, its flow label and its pose label describe one camera: the flow
    still warps frame 2 onto frame 1, and reprojecting frame 1 by the new pose gives the new flow."""
    from xvo.layout import read_calib

    ds = SequenceDataset(scene_root, size=None, audio_len=0, labels=("flow", "mask", "depth"))
    it0 = ds[0]
    it = ds._build(ds.seqs[0], 0, 1, Window(rotation=rotation))
    img1, img2, flow, valid = _np(it, "img1"), _np(it, "img2"), _np(it, "flow"), it["flow_mask"].numpy()
    ref = photometric_residual(_np(it0, "img1"), _np(it0, "img2"), _np(it0, "flow"), it0["flow_mask"].numpy())
    assert photometric_residual(img1, img2, flow, valid) < 1.3 * ref + 0.01
    # negative control: the old flow on the turned frame misses by fx * angle (>= 0.9 px here)
    assert photometric_residual(img1, img2, _np(it0, "flow"), valid) > 1.5 * photometric_residual(img1, img2, flow, valid)
    # the pose label: T R_d, translation unchanged
    K = read_calib(ds.seqs[0].info.paths.calib)
    T0, T = it0["T"].numpy().astype(np.float64), it["T"].numpy().astype(np.float64)
    np.testing.assert_allclose(T[:3, 3], T0[:3, 3], atol=1e-6)
    angle = np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert abs(angle - np.hypot(*rotation)) < 0.01
    # the new flow is the reprojection of frame 1 by the new pose (static pixels, where depth is exact)
    depth1 = it["depth"][0].numpy().astype(np.float64)
    ok = valid & it["depth_mask"][0].numpy() & (it["mask"][0].numpy() == 0)
    geo, z_new = _reprojected_flow(depth1, K, T)
    assert np.median(np.linalg.norm(geo - flow, axis=-1)[ok]) < 0.05
    if scene_root.name.startswith("synth"):  # exact depth of frame 2 too: re-expressed along the new axis
        H, W = depth1.shape
        yy, xx = np.mgrid[0:H, 0:W]
        qx, qy = np.rint(xx + flow[..., 0]).astype(int), np.rint(yy + flow[..., 1]).astype(int)
        inside = ok & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H)
        d2, v2 = it["depth"][1].numpy(), it["depth_mask"][1].numpy()
        sel = inside.copy()
        sel[inside] = v2[qy[inside], qx[inside]]
        rel = np.abs(d2[qy[sel], qx[sel]] / z_new[sel] - 1)
        assert sel.sum() > 0.3 * H * W and np.median(rel) < 0.01


def test_camera_rotation_pose_matches_an_ideal_turned_camera():
    """On the plane scene rendered directly with the extra turn, the dataset's image and label agree."""
    from xvo.data.augment import CameraRotation
    from xvo.geometry import euler_to_rotation

    K = np.array([[100.0, 0, 80], [0, 100, 45], [0, 0, 1]])
    rot = CameraRotation(K, (2.0, -0.5))
    np.testing.assert_allclose(rot.R, euler_to_rotation(np.array([-0.5, 2.0, 0.0]), degrees=True))
    # a point straight ahead of the old camera appears left of centre after turning right (yaw > 0
    # turns +z towards +x): the homography maps the new centre pixel to an old pixel right of centre
    p_old = rot.H @ np.array([80.0, 45.0, 1.0])
    assert p_old[0] / p_old[2] > 80 + 100 * np.tan(np.radians(2.0)) - 0.05
    A = np.diag([3.0, 2.0, 1.0])
    R = euler_to_rotation(np.array([0.1, 0.3, -0.2]), degrees=True)
    assert np.isclose(np.trace(A.T @ R), np.trace(rot.fisher(A).T @ rot.pose(np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))[:3, :3]))


def test_sample_window_rotation_draws():
    """rotate_prob of the pairs turn, uniformly within the limits; crops and flips are drawn as without it."""
    cfg = AugmentConfig(crop_prob=0.7, flip_prob=0.5, rotate_prob=0.4, rotate_yaw_deg=1.5, rotate_pitch_deg=0.2)
    plain = AugmentConfig(crop_prob=0.7, flip_prob=0.5)
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    wins = [sample_window(r1, cfg) for _ in range(4000)]
    base = [sample_window(r2, plain) for _ in range(4000)]
    turned = np.array([w.rotation for w in wins if w.rotates])
    assert 0.37 < len(turned) / len(wins) < 0.43
    assert np.abs(turned[:, 0]).max() <= 1.5 and np.abs(turned[:, 1]).max() <= 0.2
    assert abs(turned[:, 0].mean()) < 0.1 and np.abs(turned[:, 0]).max() > 1.4
    assert all((w.top, w.height, w.flip) == (b.top, b.height, b.flip) for w, b in zip(wins, base, strict=True))
    assert not any(b.rotates for b in base)
    with pytest.raises(ValueError, match="rotate"):
        AugmentConfig(rotate_prob=1.2)
    with pytest.raises(ValueError, match="rotate_yaw_deg"):
        AugmentConfig(rotate_yaw_deg=-1.0)


def test_camera_rotation_skips_sequences_without_intrinsics(tmp_path):
    """No calib.txt: the pair is not turned (the homography needs K), everything else as usual."""
    write_plane_scene(tmp_path)
    (tmp_path / "sequences" / "plane" / "calib.txt").unlink()
    ds = SequenceDataset(tmp_path, size=None, audio_len=0, labels=("flow",))
    it0, it = ds[0], ds._build(ds.seqs[0], 0, 1, Window(rotation=(2.0, 0.0)))
    assert torch.equal(it["T"], it0["T"]) and torch.equal(it["img2"], it0["img2"])
    assert torch.equal(it["flow"], it0["flow"])


def test_camera_rotation_mask_border_is_unknown(scene_root):
    ds = SequenceDataset(scene_root, size=None, audio_len=0, labels=("mask",))
    it = ds._build(ds.seqs[0], 0, 1, Window(rotation=(3.0, 0.0)))
    m2 = it["mask"][1].numpy()
    assert (m2[:, -1] == 255).all() and (m2[:, 0] != 255).any()  # turned right: new pixels enter on the right


# ---------------------------------------------------------------- photometric jitter


def test_sample_window_photo_draws():
    """photo_prob of the pairs get a (gain, gamma) per frame, independent between the frames and
    within +-photo_gain / +-photo_gamma (log-uniform); the other draws are as without it."""
    cfg = AugmentConfig(crop_prob=0.7, flip_prob=0.5, rotate_prob=0.4, photo_prob=0.6, photo_gain=0.2, photo_gamma=0.05)
    plain = AugmentConfig(crop_prob=0.7, flip_prob=0.5, rotate_prob=0.4)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    wins = [sample_window(r1, cfg) for _ in range(4000)]
    base = [sample_window(r2, plain) for _ in range(4000)]
    jittered = np.array([w.photo for w in wins if w.photo != Window().photo])  # (n, 2 frames, 2)
    assert 0.57 < len(jittered) / len(wins) < 0.63
    gain, gamma = jittered[..., 0], jittered[..., 1]
    assert gain.min() >= 1 / 1.2 - 1e-12 and gain.max() <= 1.2 + 1e-12 and gain.max() > 1.19
    assert gamma.min() >= 1 / 1.05 - 1e-12 and gamma.max() <= 1.05 + 1e-12
    assert abs(np.log(gain).mean()) < 0.01  # centred on no change
    assert abs(np.corrcoef(gain[:, 0], gain[:, 1])[0, 1]) < 0.06  # each frame its own exposure
    assert all((w.top, w.height, w.flip, w.rotation) == (b.top, b.height, b.flip, b.rotation)
               for w, b in zip(wins, base, strict=True))
    assert all(b.photo == Window().photo for b in base)


@pytest.mark.parametrize("kwargs", [dict(photo_prob=-0.1), dict(photo_gain=1.5), dict(photo_gamma=-0.2)])
def test_bad_photo_config(kwargs):
    with pytest.raises(ValueError, match="photo"):
        AugmentConfig(**kwargs)


@pytest.mark.parametrize("gain, gamma", [(1.0, 1.0), (1.1, 1.0), (0.9, 1.0), (1.0, 1.1), (1.05, 0.92)])
@pytest.mark.parametrize("shape", [(5, 7, 3), (5, 7)])
def test_photometric_is_the_exposure_curve(gain, gamma, shape):
    img = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    out = photometric(img, gain, gamma)
    want = np.clip(255.0 * gain * (img / 255.0) ** gamma, 0, 255)
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert np.abs(out.astype(float) - want).max() <= 0.5 + 1e-9
    if (gain, gamma) == (1.0, 1.0):
        assert out is img  # no copy when nothing changes


def test_photometric_jitter_changes_pixels_only(tmp_path):
    """Each frame gets its own exposure; pose, flow and every other label stay as they were."""
    write_plane_scene(tmp_path)
    ds = SequenceDataset(tmp_path, size=None, audio_len=0, labels=("flow",), uint8_images=True)
    plain = ds._build(ds.seqs[0], 0, 1, Window())
    photo = ((1.12, 0.95), (0.9, 1.04))
    it = ds._build(ds.seqs[0], 0, 1, Window(photo=photo))
    for key, (g, c) in zip(("img1", "img2"), photo, strict=True):
        want = photometric(plain[key].permute(1, 2, 0).numpy().copy(), g, c)
        assert np.array_equal(it[key].permute(1, 2, 0).numpy(), want)
        assert not torch.equal(it[key], plain[key])
    for key in ("T", "euler", "flow", "flow_mask"):
        assert torch.equal(it[key], plain[key])


# ---------------------------------------------------------------- still pairs (one frame twice)


def windows_with_and_without(seed: int, n: int = 4000, **extra) -> tuple[list[Window], list[Window]]:
    """``n`` windows drawn with the settings ``extra`` added, and the same draws without them."""
    common = {"crop_prob": 0.7, "flip_prob": 0.5, "rotate_prob": 0.4, "photo_prob": 0.6}
    with_, without = np.random.default_rng(seed), np.random.default_rng(seed)
    cfg, plain = AugmentConfig(**common, **extra), AugmentConfig(**common)
    return [sample_window(with_, cfg) for _ in range(n)], [sample_window(without, plain) for _ in range(n)]


def test_sample_window_still_draws():
    """still_prob of the pairs are still, independent of the other draws, which stay as without it."""
    wins, base = windows_with_and_without(9, still_prob=0.2)
    still = np.array([w.still for w in wins])
    assert 0.18 < still.mean() < 0.22 and not any(b.still for b in base)
    assert all((w.top, w.height, w.flip, w.rotation, w.photo) == (b.top, b.height, b.flip, b.rotation, b.photo)
               for w, b in zip(wins, base, strict=True))
    assert abs(np.corrcoef(still, [w.flip for w in wins])[0, 1]) < 0.05


@pytest.mark.parametrize("flip", [False, True])
def test_still_pair_is_one_frame_twice_labelled_no_motion(scene_root, flip):
    """The second frame is the first (through the same window), the pose is the identity, the flow
    zero and valid everywhere, mask and depth the first frame's twice."""
    ds = SequenceDataset(scene_root, size=(48, 80), audio_len=0, labels=("flow", "mask", "depth"))
    moving = ds._build(ds.seqs[0], 0, 1, Window(top=0.1, left=0.05, height=0.8, width=0.8, flip=flip))
    it = ds._build(ds.seqs[0], 0, 0, Window(top=0.1, left=0.05, height=0.8, width=0.8, flip=flip, still=True))
    assert torch.equal(it["img1"], it["img2"]) and torch.equal(it["img1"], moving["img1"])
    assert torch.equal(it["T"], torch.eye(4)) and it["pose_valid"]
    assert float(moving["translation"].norm()) > 0.1  # the same pair moving, for contrast
    assert not it["flow"].any() and it["flow_mask"].all() and it["flow_valid"]
    for key in ("mask", "depth", "depth_mask"):
        assert torch.equal(it[key][1], it[key][0]) and torch.equal(it[key][0], moving[key][0])


def test_still_pair_with_a_camera_rotation_is_a_pure_rotation(scene_root):
    """A still pair whose second camera is turned: the label is that turn and no translation, and the
    flow is the turn's homography (the second image warped back by it matches the first)."""
    ds = SequenceDataset(scene_root, size=None, audio_len=0, labels=("flow",))
    it = ds._build(ds.seqs[0], 0, 0, Window(rotation=(1.5, 0.3), still=True))
    from xvo.geometry import rotation_to_euler

    assert float(it["translation"].abs().max()) < 1e-6
    np.testing.assert_allclose(rotation_to_euler(it["R"].double().numpy(), degrees=True), [0.3, 1.5, 0.0], atol=1e-4)
    f = it["flow"].numpy().transpose(1, 2, 0)
    assert np.abs(f[..., 0]).mean() > 1.0  # 1.5 deg at f = 100 px moves pixels ~2.6 px
    img1, img2, valid = _np(it, "img1"), _np(it, "img2"), it["flow_mask"].numpy()
    # the flow warps the turned frame back onto the first; no flow (a still pair unturned) does not
    assert photometric_residual(img1, img2, f, valid) < 0.5 * photometric_residual(img1, img2, 0 * f, valid)


def test_still_pair_labels_sequences_without_poses_and_drops_audio(tmp_path, make_sequence):
    """The still label is exact: a sequence without ground truth (student data) gets it too; the
    audio window is dropped (a standing car's sound is unknown)."""
    make_sequence(tmp_path, poses=False, audio=True)
    ds = SequenceDataset(tmp_path, size=None, audio_len=800, augment=AugmentConfig(crop_prob=0.0, still_prob=1.0))
    moving = SequenceDataset(tmp_path, size=None, audio_len=800, augment=None)
    it, m = ds[1], moving[1]
    assert (it["i"], it["j"]) == (1, 1) and (m["i"], m["j"]) == (1, 2)
    assert it["pose_valid"] and not m["pose_valid"] and torch.equal(it["T"], torch.eye(4))
    assert m["audio_valid"] and not it["audio_valid"] and not it["audio"].any()
    assert torch.equal(it["img1"], it["img2"]) and torch.equal(it["img1"], m["img1"])


def test_bad_still_config():
    with pytest.raises(ValueError, match="still_prob"):
        AugmentConfig(still_prob=1.2)


# ---------------------------------------------------------------- reversed pairs (frames swapped)


def test_sample_window_reverse_draws():
    """reverse_prob of the non-still pairs are reversed; the other draws stay as without it."""
    wins, base = windows_with_and_without(4, still_prob=0.2, reverse_prob=0.5)
    rev, still = np.array([w.reverse for w in wins]), np.array([w.still for w in wins])
    assert not (rev & still).any() and not any(b.reverse for b in base)
    assert 0.47 < rev[~still].mean() < 0.53 and 0.18 < still.mean() < 0.22
    assert all((w.top, w.height, w.flip, w.rotation, w.photo) == (b.top, b.height, b.flip, b.rotation, b.photo)
               for w, b in zip(wins, base, strict=True))


@pytest.mark.parametrize("flip", [False, True])
def test_reversed_pair_swaps_frames_and_inverts_the_motion(scene_root, flip):
    """Frames, masks and depths swap; the pose is the inverse of the forward pair's (mirrored with
    it); there is no flow label (only forward flow is rendered)."""
    from xvo.geometry import invert_pose

    ds = SequenceDataset(scene_root, size=(48, 80), audio_len=0, labels=("flow", "mask", "depth"))
    win = Window(top=0.1, left=0.05, height=0.8, width=0.8, flip=flip)
    fwd = ds._build(ds.seqs[0], 0, 1, win)
    rev = ds._build(ds.seqs[0], 1, 0, Window(top=0.1, left=0.05, height=0.8, width=0.8, flip=flip, reverse=True))
    assert torch.equal(rev["img1"], fwd["img2"]) and torch.equal(rev["img2"], fwd["img1"])
    np.testing.assert_allclose(rev["T"].double().numpy(), invert_pose(fwd["T"].double().numpy()), atol=1e-5)
    assert float(rev["translation"].norm()) > 0.1 and rev["pose_valid"]
    assert not rev["flow_valid"] and not rev["flow_mask"].any() and fwd["flow_valid"]
    for key in ("mask", "depth", "depth_mask"):
        assert torch.equal(rev[key][0], fwd[key][1]) and torch.equal(rev[key][1], fwd[key][0])


def test_reversed_pairs_from_the_sampler_drop_audio(tmp_path, make_sequence):
    """Every pair reversed: index k shows frames (k + 1, k) with the inverse ground truth and no audio."""
    from xvo.geometry import invert_pose

    make_sequence(tmp_path, audio=True)
    ds = SequenceDataset(tmp_path, size=None, audio_len=800, augment=AugmentConfig(crop_prob=0.0, reverse_prob=1.0))
    fwd = SequenceDataset(tmp_path, size=None, audio_len=800, augment=None)
    it, m = ds[1], fwd[1]
    assert (it["i"], it["j"]) == (2, 1) and (m["i"], m["j"]) == (1, 2)
    np.testing.assert_allclose(it["T"].double().numpy(), invert_pose(m["T"].double().numpy()), atol=1e-5)
    assert m["audio_valid"] and not it["audio_valid"] and not it["audio"].any()
    assert torch.equal(it["img1"], m["img2"])


def test_reversed_pair_inverts_its_pseudo_label(tmp_path, make_sequence):
    """A reversed pair reads the pseudo-label of its forward pair, inverted: (T, A) -> (T^-1, A^T),
    which keeps the matrix-Fisher density: tr(A^T R) = tr((A^T)^T R^T)."""
    from xvo.data.pseudo import write_pseudo_labels
    from xvo.geometry import invert_pose

    make_sequence(tmp_path, n=4, poses=False)
    A = np.diag([5.0, 6.0, 7.0]) + np.array([[0, 1, 2], [3, 0, 4], [5, 6, 0]])
    write_pseudo_labels(tmp_path, "00", [[0, 1], [1, 2], [2, 3]], [[0.1, 0, 1, 1, 2, 3]] * 3, [A.ravel()] * 3,
                        [-6.0, -5.0, -7.0], keep=[True, False, True])
    fwd = SequenceDataset(tmp_path, size=(20, 32), audio_len=0)
    rev = SequenceDataset(tmp_path, size=(20, 32), audio_len=0, augment=AugmentConfig(crop_prob=0, reverse_prob=1))
    f, r = fwd[0], rev[0]
    assert (r["i"], r["j"]) == (1, 0) and r["pseudo_valid"] and not r["pose_valid"]
    np.testing.assert_allclose(r["pseudo_T"].double().numpy(), invert_pose(f["pseudo_T"].double().numpy()), atol=1e-5)
    np.testing.assert_allclose(r["fisher"].numpy(), A.T, atol=1e-6)
    assert np.trace(r["fisher"].double().numpy().T @ r["pseudo_R"].double().numpy()) == pytest.approx(
        np.trace(A.T @ f["pseudo_R"].double().numpy()), rel=1e-5)
    assert r["entropy"].item() == -6.0
    assert not rev[1]["pseudo_valid"]  # the forward pair was filtered out: so is its reverse


def test_bad_reverse_config():
    with pytest.raises(ValueError, match="reverse_prob"):
        AugmentConfig(reverse_prob=-0.1)


@pytest.mark.parametrize("win", [Window(), Window(top=0.1, left=0.2, height=0.7, width=0.7),
                                 Window(flip=True), Window(top=0.05, left=0.1, height=0.8, width=0.75, flip=True)],
                         ids=["full", "crop", "flip", "crop-flip"])
def test_window_intrinsics_project_points_where_the_warped_image_shows_them(win):
    """A blob at the projection of 3-D points, drawn into the stored frame and warped as training
    warps it, lies where the window's intrinsics project the same points (mirrored, x -> -x, when
    the window flips: a flipped pair is the same drive through the mirrored world)."""
    from xvo.data.augment import window_intrinsics

    K = np.array([[150.0, 0.0, 161.3], [0.0, 148.0, 50.2], [0.0, 0.0, 1.0]])
    H, W, size = 100, 330, (48, 160)
    Kw = window_intrinsics(K, win, (H, W), size)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    for X in ([1.0, 0.3, 8.0], [-0.8, -0.2, 5.0], [0.2, 0.5, 12.0]):
        u, v, z = K @ np.array(X)
        blob = np.exp(-((xx - u / z) ** 2 + (yy - v / z) ** 2) / (2 * 4.0**2))
        img = np.repeat((255 * blob).astype(np.uint8)[..., None], 3, -1)
        out = warp_image(img, win, size)[..., 0].astype(np.float64)
        oy, ox = np.mgrid[0 : size[0], 0 : size[1]]
        centroid = np.array([(ox * out).sum(), (oy * out).sum()]) / out.sum()
        up, vp, zp = Kw @ (np.array(X) * ([-1, 1, 1] if win.flip else 1))
        np.testing.assert_allclose(centroid, [up / zp, vp / zp], atol=0.15)


@pytest.mark.parametrize("fit", ["stretch", "crop"])
def test_crop_translation_off_marks_exactly_the_cropped_pairs(scene_root, fit):
    """With ``crop_translation`` False a pair's translation label is marked unused exactly when its
    window is a crop; the band a frame of another shape is read through (``fit="crop"``) is not a
    crop, and nothing else about the pair changes."""
    cfg = AugmentConfig(crop_prob=0.5, flip_prob=0.5, crop_translation=False)
    ds = SequenceDataset(scene_root, size=(48, 80), audio_len=0, augment=cfg, fit=fit, seed=3)
    same = SequenceDataset(scene_root, size=(48, 80), audio_len=0, fit=fit, seed=3,
                           augment=dataclasses.replace(cfg, crop_translation=True))
    flags, crops = [], []
    for index in range(min(len(ds), 4)):
        for epoch in range(6):
            it, ref = ds.item(index, epoch), same.item(index, epoch)
            win = sample_window(np.random.default_rng([3, epoch, index]), cfg)
            flags.append(bool(it["translation_valid"]))
            crops.append(win.crops)
            assert bool(ref["translation_valid"])
            assert torch.equal(it["img1"], ref["img1"]) and torch.equal(it["translation"], ref["translation"])
    assert flags == [not c for c in crops] and any(crops) and not all(crops)
