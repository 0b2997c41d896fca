import numpy as np
import pytest

from xvo.geometry import euler_to_rotation


def frames(h, w, n=None, seed=0):
    rng = np.random.default_rng(seed)
    shape = (h, w, 3) if n is None else (n, h, w, 3)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


@pytest.mark.parametrize("h, w", [(37, 61), (96, 160), (375, 1242)])
def test_predict_pair_any_size(small_student, h, w):
    p = small_student.predict_pair(frames(h, w, seed=1), frames(h, w, seed=2))
    assert p.pose.shape == (4, 4) and p.translation.shape == (3,) and p.euler.shape == (3,)
    assert p.fisher.shape == (3, 3) and p.entropy.shape == () and p.spread.shape == (3,)
    np.testing.assert_allclose(p.pose[:3, :3], euler_to_rotation(p.euler, degrees=True), atol=1e-12)
    np.testing.assert_allclose(p.pose[:3, 3], p.translation)
    np.testing.assert_array_equal(p.pose[3], [0, 0, 0, 1])
    assert p.entropy <= 1e-9  # relative to the uniform distribution: never positive
    assert np.all(p.spread > 0) and p.aux == {}


def test_aux_on_request(small_student):
    p = small_student.predict_pair(frames(50, 70), frames(50, 70, seed=3), aux=True)
    assert set(p.aux) == {"audio", "seg", "flow", "depth"}
    assert p.aux["audio"].shape == (2, 4410) and p.aux["seg"].shape == (2, 24, 40)


def test_batched_equals_single_and_restores_mode(small_teacher):
    a, b = frames(40, 60, n=5, seed=4), frames(40, 60, n=5, seed=5)
    small_teacher.train()
    many = small_teacher.predict_pairs(a, b, batch_size=2)
    assert small_teacher.training
    small_teacher.eval()
    assert len(many) == 5 and many.pose.shape == (5, 4, 4) and many.entropy.shape == (5,)
    one = small_teacher.predict_pair(a[3], b[3])
    np.testing.assert_allclose(many[3].pose, one.pose, atol=1e-5)
    np.testing.assert_allclose(many[3].entropy, one.entropy, rtol=1e-4, atol=1e-5)
    lst = small_teacher.predict_pairs(list(a), list(b))
    np.testing.assert_allclose(lst.euler, many.euler, atol=1e-5)


def test_bad_frames_are_explained(small_teacher):
    with pytest.raises(ValueError, match="uint8"):
        small_teacher.predict_pair(frames(20, 20).astype(np.float32), frames(20, 20))
    with pytest.raises(ValueError, match="differ in shape"):
        small_teacher.predict_pair(frames(20, 20), frames(21, 20))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        small_teacher.predict_pair(frames(20, 20)[..., :2], frames(20, 20)[..., :2])


def test_resize_is_whole_frame(small_teacher):
    """A frame already at the input size is passed through untouched (no crop, no resampling)."""
    a = frames(96, 160, seed=6)
    x = small_teacher.prepare(a, a)
    np.testing.assert_array_equal((x[0, :3].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), a)
    big = np.repeat(np.repeat(a, 2, axis=0), 2, axis=1)  # 2x nearest enlargement: area resize inverts it
    y = small_teacher.prepare(big, big)
    np.testing.assert_allclose(y.numpy(), x.numpy(), atol=1 / 255 + 1e-6)
