"""Square occluders, the ROI mask and camera-extrinsic shifts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lifd.envs import cameras as cams
from lifd.envs import occlusion as occ
from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError


def _squares(mask):
    """Connected components are unions of axis-aligned squares: check each placed region."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    return rows, cols


@pytest.mark.parametrize("size", [(224, 224), (64, 64), (48, 80)])
@pytest.mark.parametrize("num_squares", [1, 3])
def test_covered_fraction_within_tolerance(size, num_squares):
    h, w = size
    for fraction in np.arange(0.0, 0.61, 0.1):  # the sweep of docs/design.md §6
        for seed in range(3):
            mask = occ.square_mask(h, w, fraction, num_squares=num_squares, seed=seed)
            assert mask.shape == (h, w)
            assert mask.dtype == bool
            tol = occ.default_tolerance(h, w, fraction)
            assert abs(mask.mean() - fraction) <= tol, (size, num_squares, fraction, seed)
    assert occ.default_tolerance(224, 224, 0.6) == 0.005


def test_single_square_is_a_square():
    mask = occ.square_mask(100, 120, 0.25, seed=4)
    rows, cols = _squares(mask)
    assert len(rows) == len(cols)
    assert mask[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1].all()
    assert mask.sum() == len(rows) ** 2


def test_masks_are_reproducible_and_vary_with_seed():
    a = occ.square_mask(64, 64, 0.3, num_squares=2, seed=7)
    b = occ.square_mask(64, 64, 0.3, num_squares=2, seed=7)
    c = occ.square_mask(64, 64, 0.3, num_squares=2, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not occ.square_mask(64, 64, 0.0, seed=1).any()


def test_occlude_batched_uint8_gray_and_noise():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(2, 3, 32, 40, 3), dtype=np.uint8)
    res = occ.occlude_squares(images, 0.4, seed=5, num_squares=2)
    assert res.images.shape == images.shape
    assert res.images.dtype == np.uint8
    assert res.mask.shape == (2, 3, 32, 40)
    assert res.fraction.shape == (2, 3)
    assert np.all(np.abs(res.fraction - 0.4) <= occ.default_tolerance(32, 40, 0.4))
    assert np.all(res.images[res.mask] == 128)
    np.testing.assert_array_equal(res.images[~res.mask], images[~res.mask])
    assert not np.array_equal(res.mask[0, 0], res.mask[0, 1])  # one mask per image
    assert images.max() > 0
    assert not np.shares_memory(res.images, images)
    again = occ.occlude_squares(images, 0.4, seed=5, num_squares=2)
    np.testing.assert_array_equal(again.images, res.images)
    noisy = occ.occlude_squares(images, 0.4, seed=5, num_squares=2, fill="noise")
    np.testing.assert_array_equal(noisy.mask, res.mask)  # noise is drawn after the masks
    assert noisy.images[noisy.mask].std() > 50
    same = occ.occlude_squares(images, 0.2, seed=1, same_mask=True)
    assert (same.mask == same.mask[0, 0]).all()


def test_occlude_float_channels_first():
    images = np.zeros((4, 3, 24, 24), dtype=np.float32)
    res = occ.occlude_squares(images, 0.5, seed=0, channels_last=False)
    assert res.mask.shape == (4, 24, 24)
    covered = np.broadcast_to(res.mask[:, None], images.shape)
    assert np.all(res.images[covered] == 0.5)
    assert np.all(res.images[~covered] == 0.0)
    noisy = occ.occlude_squares(images, 0.5, seed=0, channels_last=False, fill="noise")
    vals = noisy.images[covered]
    assert vals.min() >= 0.0
    assert vals.max() < 1.0
    assert vals.std() > 0.2


def test_bad_arguments():
    img = np.zeros((16, 16, 3), dtype=np.uint8)
    for bad in (-0.1, 0.61, 1.0):
        with pytest.raises(InvalidInputError, match=r"fraction must be in \[0, 0.6\]"):
            occ.occlude_squares(img, bad)
    with pytest.raises(InvalidInputError, match="fraction must be a number"):
        occ.square_mask(8, 8, "0.2")  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match=r"\(\.\.\., H, W, C\)"):
        occ.occlude_squares(np.zeros((16, 16), dtype=np.uint8), 0.2)
    with pytest.raises(ShapeError, match="empty axis"):
        occ.occlude_squares(np.zeros((0, 16, 16, 3), dtype=np.uint8), 0.2)
    with pytest.raises(InvalidDtypeError, match="uint8 or float"):
        occ.occlude_squares(np.zeros((16, 16, 3), dtype=np.int32), 0.2)
    with pytest.raises(InvalidInputError, match="fill"):
        occ.occlude_squares(img, 0.2, fill="black")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="num_squares"):
        occ.square_mask(16, 16, 0.2, num_squares=0)
    with pytest.raises(InvalidInputError, match="use more squares"):
        occ.square_mask(16, 64, 0.6, num_squares=1)  # one 16x16 square covers at most 25 %
    with pytest.raises(InvalidInputError, match="seed"):
        occ.square_mask(16, 16, 0.2, seed=1.5)  # type: ignore[arg-type]


def test_roi_mask_over_steps():
    roi = occ.RoiMask()
    assert (roi.first_step, roi.last_step) == (12, 24)
    assert [s for s in range(40) if roi.active(s)] == list(range(12, 25))
    img = np.full((2, 8, 8, 3), 200, dtype=np.uint8)
    assert roi.apply(img, 11) is img
    out = roi.apply(img, 12)
    m = roi.mask(8, 8)
    assert m.sum() == 16
    assert m[2:6, 2:6].all()
    assert np.all(out[:, m] == 128)
    assert np.all(out[:, ~m] == 200)
    assert np.all(img == 200)  # input untouched
    chw = roi.apply(np.ones((3, 8, 8)), 24, channels_last=False)
    assert np.all(chw[:, m] == 0.5)
    custom = occ.RoiMask(box=(0.0, 0.5, 1.0, 1.0), first_step=0, last_step=0)
    assert custom.mask(4, 4).sum() == 8
    assert custom.mask(4, 4)[2:].all()


def test_roi_mask_bad_arguments():
    with pytest.raises(InvalidInputError, match="box must satisfy"):
        occ.RoiMask(box=(0.5, 0.0, 0.4, 1.0))
    with pytest.raises(InvalidInputError, match="box must satisfy"):
        occ.RoiMask(box=(0.0, 0.0, 1.2, 1.0))
    with pytest.raises(InvalidInputError, match="first_step <= last_step"):
        occ.RoiMask(first_step=24, last_step=12)
    with pytest.raises(ShapeError):
        occ.RoiMask().apply(np.zeros((8, 8), dtype=np.uint8), 12)


def test_camera_shift_ranges_and_application():
    cam = cams.default_rig()["front"]
    for seed in range(50):
        shift = occ.sample_camera_shift(seed)
        assert 0.02 <= shift.distance <= 0.10
        assert 5.0 <= shift.angle_deg <= 20.0
        assert np.linalg.norm(shift.axis) == pytest.approx(1.0)
        moved = shift.apply(cam)
        assert np.linalg.norm(np.subtract(moved.pos, cam.pos)) == pytest.approx(shift.distance)
        r0, r1 = cams.quat_to_mat(cam.quat), cams.quat_to_mat(moved.quat)
        angle = math.degrees(math.acos(np.clip((np.trace(r0.T @ r1) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(shift.angle_deg, abs=1e-6)
    assert occ.sample_camera_shift(3) == occ.sample_camera_shift(3)
    assert occ.sample_camera_shift(3) != occ.sample_camera_shift(4)
    with pytest.raises(InvalidInputError, match="translation_m"):
        occ.sample_camera_shift(0, translation_m=(0.1, 0.02))
    with pytest.raises(InvalidInputError, match="rotation_deg"):
        occ.sample_camera_shift(0, rotation_deg=(-5.0, 20.0))


def test_camera_shift_on_a_model():
    mujoco = pytest.importorskip("mujoco")
    rig = cams.default_rig()
    spec = mujoco.MjSpec.from_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 .1"/></worldbody></mujoco>'
    )
    rig.add_to_spec(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    shift = occ.sample_camera_shift(11)
    moved = shift.apply_to_model(model, rig["front"], data)
    cid = model.camera("front").id
    np.testing.assert_allclose(cams.data_extrinsics(data, cid), moved.extrinsics(), atol=1e-6)
    np.testing.assert_allclose(data.cam_xpos[cid], moved.pos, atol=1e-12)
