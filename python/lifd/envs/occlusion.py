"""Evaluation perturbations: square occluders, a fixed gray ROI mask, camera-extrinsic shifts.

The perturbations of the evaluation protocol (docs/design.md §6) and of the paper's physical
study (the long-horizon family's camera shifts):

- **Square occluders** (:func:`square_mask`, :func:`occlude_squares`): random axis-aligned squares
  covering a set fraction (0-60 %) of each image, filled with gray or uniform noise, reproducible
  from a seed. The covered fraction is exact to a stated tolerance (see :func:`square_mask`).
- **ROI mask** (:class:`RoiMask`): a fixed gray rectangle over the policy image at chosen steps
  (default steps 12-24 inclusive).
- **Camera-extrinsic shifts** (:func:`sample_camera_shift`, :class:`CameraShift`): a random
  translation of 2-10 cm and rotation of 5-20 degrees of a rig camera (the long-horizon
  relocation family).

Images are ``(..., H, W, C)`` (channels last, the default) or ``(..., C, H, W)`` arrays of
uint8 (gray = 128, noise in 0-255) or floats in [0, 1] (gray = 0.5, noise in [0, 1)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from lifd.envs.cameras import CameraSpec, MjData, MjModel, quat_mul, set_camera_pose
from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError

__all__ = [
    "MAX_OCCLUDED_FRACTION",
    "CameraShift",
    "OcclusionResult",
    "RoiMask",
    "default_tolerance",
    "occlude_squares",
    "sample_camera_shift",
    "square_mask",
]

MAX_OCCLUDED_FRACTION = 0.6
"""The largest fraction :func:`square_mask` accepts (the paper's sweep goes to 60 %)."""

_CANDIDATES = 64  # random placements tried per square
_ATTEMPTS = 8  # fresh draws before giving up on a tolerance

Seed = int | np.random.Generator


def _rng(seed: Seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InvalidInputError(f"seed must be an int or a numpy Generator, got {seed!r}")
    return np.random.default_rng(int(seed))


def _check_fraction(fraction: float) -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.floating)):
        raise InvalidInputError(f"fraction must be a number, got {fraction!r}")
    f = float(fraction)
    # A little slack so that sweeps written as 0.1 * k (0.6000000000000001) are accepted.
    if not -1e-9 <= f <= MAX_OCCLUDED_FRACTION + 1e-9:
        raise InvalidInputError(
            f"fraction must be in [0, {MAX_OCCLUDED_FRACTION}] (the occlusion sweep's range), "
            f"got {fraction!r}"
        )
    return min(max(f, 0.0), MAX_OCCLUDED_FRACTION)


def default_tolerance(height: int, width: int, fraction: float) -> float:
    """Default accuracy of :func:`square_mask`, as a fraction of the image.

    ``max(0.005, (sqrt(target) + 1) / (H W))`` with ``target = round(fraction * H * W)`` pixels:
    half a percent of the image, or, on small images, one step of a single square's side
    (``(s + 1)^2 - s^2 ~ 2 s`` pixels, half of it at the nearest side).
    """
    target = round(fraction * height * width)
    return max(0.005, (math.sqrt(target) + 1.0) / (height * width))


def _box_sums(
    sat: npt.NDArray[np.int64],
    y0: npt.NDArray[np.int64],
    x0: npt.NDArray[np.int64],
    s: npt.NDArray[np.int64],
) -> npt.NDArray[np.int64]:
    """Sums of the mask over squares ``[y0, y0 + s) x [x0, x0 + s)`` from its summed-area table."""
    out: npt.NDArray[np.int64] = (
        sat[y0 + s, x0 + s] - sat[y0, x0 + s] - sat[y0 + s, x0] + sat[y0, x0]
    )
    return out


def _place(
    mask: npt.NDArray[np.bool_],
    rng: np.random.Generator,
    sizes: npt.NDArray[np.int64],
    covered: int,
    target: int,
    final: bool,
) -> int:
    """Add one square to ``mask`` in place; return the new covered pixel count.

    Candidate centres are drawn uniformly; for each candidate and each side in ``sizes`` the new
    coverage is computed exactly from a summed-area table. A non-final square takes the
    placement with the least overlap (its size is fixed), the final one the (centre, size) whose
    coverage is closest to ``target``.
    """
    h, w = mask.shape
    sat = np.zeros((h + 1, w + 1), dtype=np.int64)
    sat[1:, 1:] = mask.cumsum(0).cumsum(1)
    centres = rng.random((_CANDIDATES, 2)) * np.array([h, w])  # (C, 2) continuous (y, x)
    s = sizes[None, :]  # (1, S)
    y0 = np.clip(np.round(centres[:, :1] - s / 2).astype(np.int64), 0, h - s)  # (C, S)
    x0 = np.clip(np.round(centres[:, 1:] - s / 2).astype(np.int64), 0, w - s)  # (C, S)
    new = covered + s * s - _box_sums(sat, y0, x0, s)  # (C, S) coverage after adding
    score = np.abs(new - target) if final else (s * s + covered - new)  # error, or overlap
    c, k = np.unravel_index(int(np.argmin(score)), score.shape)
    side = int(sizes[k])
    mask[y0[c, k] : y0[c, k] + side, x0[c, k] : x0[c, k] + side] = True
    return int(new[c, k])


def square_mask(
    height: int,
    width: int,
    fraction: float,
    *,
    num_squares: int = 1,
    seed: Seed = 0,
    atol: float | None = None,
) -> npt.NDArray[np.bool_]:
    """A mask of ``num_squares`` random squares covering ``fraction`` of an ``H x W`` image.

    Squares lie fully inside the image and may overlap. The first ``num_squares - 1`` get equal
    sides ``~ sqrt(remaining / squares left)`` placed to overlap little; the last one's side and
    place are chosen so that the covered pixel count is as close to ``round(fraction * H * W)``
    as possible. The result is guaranteed: ``|mask.mean() - fraction| <= atol``, or the call
    raises.

    Args:
        height: H in pixels.
        width: W in pixels.
        fraction: covered fraction in ``[0, 0.6]``.
        num_squares: number of squares (at least 1; 0 only covers nothing).
        seed: seed or ``numpy.random.Generator`` (reproducible: same seed, same mask).
        atol: tolerance on the covered fraction; default :func:`default_tolerance` (0.5 % of the
            image, more on small images).

    Returns:
        ``(H, W)`` bool, True where occluded.

    Raises:
        InvalidInputError: ``fraction`` outside ``[0, 0.6]``, a bad size, too few squares for the
            fraction (each square is at most ``min(H, W)`` wide), or a tolerance not met.
    """
    if isinstance(height, bool) or isinstance(width, bool) or height <= 0 or width <= 0:
        raise InvalidInputError(f"image size must be positive, got {height!r} x {width!r}")
    h, w = int(height), int(width)
    f = _check_fraction(fraction)
    if isinstance(num_squares, bool) or int(num_squares) != num_squares or num_squares < 1:
        raise InvalidInputError(f"num_squares must be a positive integer, got {num_squares!r}")
    n = int(num_squares)
    tol = default_tolerance(h, w, f) if atol is None else float(atol)
    if not tol >= 0:
        raise InvalidInputError(f"atol must be non-negative, got {atol!r}")
    rng = _rng(seed)
    target = round(f * h * w)
    smax = min(h, w)
    if target > n * smax * smax:
        raise InvalidInputError(
            f"{n} square(s) of at most {smax}x{smax} px cannot cover {f:.0%} of a {h}x{w} image; "
            "use more squares"
        )
    mask = np.zeros((h, w), dtype=bool)
    if target == 0:
        return mask
    all_sizes = np.arange(1, smax + 1, dtype=np.int64)
    best, best_err = mask, math.inf
    for _ in range(_ATTEMPTS):
        mask = np.zeros((h, w), dtype=bool)
        covered = 0
        for k in range(n):
            left = n - k
            remaining = target - covered
            if remaining <= 0:
                break
            if left > 1:
                side = min(max(round(math.sqrt(remaining / left)), 1), smax)
                sizes = np.array([side], dtype=np.int64)
                covered = _place(mask, rng, sizes, covered, target, final=False)
            else:
                covered = _place(mask, rng, all_sizes, covered, target, final=True)
        err = abs(covered - target) / (h * w)
        if err < best_err:
            best, best_err = mask, err
        if abs(covered / (h * w) - f) <= tol:
            return mask
    raise InvalidInputError(
        f"could not cover {f:.1%} of a {h}x{w} image with {n} square(s) to within {tol:.2%} "
        f"(best {best.mean():.2%}); use more squares or a larger atol"
    )


def _image_axes(images: npt.NDArray[Any], channels_last: bool) -> tuple[int, int]:
    if images.ndim < 3:
        layout = "(..., H, W, C)" if channels_last else "(..., C, H, W)"
        raise ShapeError(f"images must have shape {layout}, got {images.shape}")
    if 0 in images.shape:
        raise ShapeError(f"images must not have an empty axis, got {images.shape}")
    if channels_last:
        return int(images.shape[-3]), int(images.shape[-2])
    return int(images.shape[-2]), int(images.shape[-1])


def _fill_values(
    dtype: np.dtype[Any], shape: tuple[int, ...], fill: str, rng: np.random.Generator
) -> npt.NDArray[Any]:
    if fill == "gray":
        return np.full(shape, 128 if dtype == np.uint8 else 0.5, dtype=dtype)
    if dtype == np.uint8:
        return rng.integers(0, 256, size=shape, dtype=np.uint8)
    return rng.random(shape).astype(dtype)


def _check_images(images: npt.ArrayLike, fill: str) -> npt.NDArray[Any]:
    arr = np.asarray(images)
    if not (arr.dtype == np.uint8 or np.issubdtype(arr.dtype, np.floating)):
        raise InvalidDtypeError(f"images must be uint8 or float in [0, 1], got dtype {arr.dtype}")
    if fill not in ("gray", "noise"):
        raise InvalidInputError(f"fill must be 'gray' or 'noise', got {fill!r}")
    return arr


@dataclass(frozen=True)
class OcclusionResult:
    """Occluded images and what was covered.

    Attributes:
        images: same shape and dtype as the input, a new array.
        mask: ``(..., H, W)`` bool, True where occluded.
        fraction: ``(...)`` float64 covered fraction of each image.
    """

    images: npt.NDArray[Any]
    mask: npt.NDArray[np.bool_]
    fraction: npt.NDArray[np.float64]


def occlude_squares(
    images: npt.ArrayLike,
    fraction: float,
    *,
    num_squares: int = 1,
    fill: Literal["gray", "noise"] = "gray",
    seed: Seed = 0,
    same_mask: bool = False,
    channels_last: bool = True,
    atol: float | None = None,
) -> OcclusionResult:
    """Cover ``fraction`` of every image with random squares (:func:`square_mask`).

    Each image of the batch gets its own mask (drawn in C order of the leading dims from one
    generator), unless ``same_mask``. Noise is drawn after the masks, from the same generator.

    Args:
        images: ``(..., H, W, C)`` (or ``(..., C, H, W)`` with ``channels_last=False``) uint8 or
            float in [0, 1].
        fraction: covered fraction of each image, in ``[0, 0.6]``.
        num_squares: squares per image.
        fill: ``"gray"`` (128 / 0.5) or ``"noise"`` (uniform per pixel and channel).
        seed: seed or ``numpy.random.Generator``.
        same_mask: one mask for every image of the batch.
        channels_last: the layout of ``images``.
        atol: tolerance on each image's covered fraction (see :func:`square_mask`).

    Returns:
        :class:`OcclusionResult`; the input is not modified.

    Raises:
        ShapeError: Fewer than 3 dims or an empty axis.
        InvalidDtypeError: Neither uint8 nor floating point.
        InvalidInputError: A bad fraction, fill or number of squares.
    """
    arr = _check_images(images, fill)
    h, w = _image_axes(arr, channels_last)
    lead = arr.shape[:-3]
    rng = _rng(seed)
    count = 1 if same_mask else math.prod(lead)
    masks = np.stack(
        [
            square_mask(h, w, fraction, num_squares=num_squares, seed=rng, atol=atol)
            for _ in range(count)
        ]
    )  # (count, H, W)
    mask = np.broadcast_to(masks[0], (*lead, h, w)) if same_mask else masks.reshape(*lead, h, w)
    out = arr.copy()
    pix_mask = mask[..., None] if channels_last else mask[..., None, :, :]
    pix_mask = np.broadcast_to(pix_mask, arr.shape)
    fill_values = _fill_values(arr.dtype, arr.shape, fill, rng)
    out[pix_mask] = fill_values[pix_mask]
    return OcclusionResult(out, np.ascontiguousarray(mask), mask.mean(axis=(-2, -1)))


@dataclass(frozen=True)
class RoiMask:
    """A fixed gray rectangle over the policy image during a range of steps.

    Attributes:
        box: ``(x0, y0, x1, y1)`` in relative image coordinates in ``[0, 1]`` (x to the right,
            y down); a pixel is covered when its centre lies in ``[x0, x1) x [y0, y1)``. The
            default, the central quarter of the image, is ours (the paper does not place it).
        first_step: first masked step (docs/design.md §6: 12).
        last_step: last masked step, inclusive (24).
    """

    box: tuple[float, float, float, float] = (0.25, 0.25, 0.75, 0.75)
    first_step: int = 12
    last_step: int = 24

    def __post_init__(self) -> None:
        """Validate the box and the steps."""
        if len(self.box) != 4:
            raise InvalidInputError(f"box must be (x0, y0, x1, y1), got {self.box!r}")
        x0, y0, x1, y1 = (float(v) for v in self.box)
        if not (0.0 <= x0 < x1 <= 1.0 and 0.0 <= y0 < y1 <= 1.0):
            raise InvalidInputError(
                f"box must satisfy 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1, got {self.box!r}"
            )
        if not 0 <= self.first_step <= self.last_step:
            raise InvalidInputError(
                f"steps must satisfy 0 <= first_step <= last_step, got {self.first_step}, "
                f"{self.last_step}"
            )
        object.__setattr__(self, "box", (x0, y0, x1, y1))

    def active(self, step: int) -> bool:
        """Whether the mask applies at ``step``."""
        return self.first_step <= step <= self.last_step

    def mask(self, height: int, width: int) -> npt.NDArray[np.bool_]:
        """``(H, W)`` bool, True inside the box."""
        if height <= 0 or width <= 0:
            raise InvalidInputError(f"image size must be positive, got {height} x {width}")
        x0, y0, x1, y1 = self.box
        u = (np.arange(width) + 0.5) / width
        v = (np.arange(height) + 0.5) / height
        cols = (u >= x0) & (u < x1)
        rows = (v >= y0) & (v < y1)
        return rows[:, None] & cols[None, :]

    def apply(
        self, images: npt.ArrayLike, step: int, *, channels_last: bool = True
    ) -> npt.NDArray[Any]:
        """Gray out the box at an active step.

        Args:
            images: ``(..., H, W, C)`` (or ``(..., C, H, W)``) uint8 or float in [0, 1].
            step: the episode step of these images.
            channels_last: the layout of ``images``.

        Returns:
            A new array with the box gray (128 / 0.5) when ``step`` is active, otherwise the
            input as an array, unchanged.
        """
        arr = _check_images(images, "gray")
        h, w = _image_axes(arr, channels_last)
        if not self.active(step):
            return arr
        m = self.mask(h, w)
        m = m[:, :, None] if channels_last else m[None]
        out = arr.copy()
        out[np.broadcast_to(m, arr.shape)] = 128 if arr.dtype == np.uint8 else 0.5
        return out


@dataclass(frozen=True)
class CameraShift:
    """A rigid perturbation of a camera's pose.

    Attributes:
        translation: ``(3,)`` metres, in the camera's parent frame (the world for rig cameras).
        axis: ``(3,)`` unit rotation axis in the camera's own (MuJoCo) frame.
        angle_deg: rotation angle about ``axis``, degrees (about the camera's optical centre).
    """

    translation: tuple[float, float, float]
    axis: tuple[float, float, float]
    angle_deg: float

    @property
    def distance(self) -> float:
        """Length of the translation, metres."""
        return float(np.linalg.norm(self.translation))

    def delta_quat(self) -> npt.NDArray[np.float64]:
        """``(4,)`` ``[w, x, y, z]`` rotation in the camera frame."""
        half = math.radians(self.angle_deg) / 2
        axis = np.asarray(self.axis, dtype=np.float64)
        return np.concatenate(([math.cos(half)], math.sin(half) * axis))

    def apply(self, camera: CameraSpec) -> CameraSpec:
        """The shifted camera: ``pos + translation``, orientation ``quat * delta``."""
        pos = np.asarray(camera.pos) + np.asarray(self.translation)
        quat = quat_mul(camera.quat, self.delta_quat())
        return camera.with_pose(pos.tolist(), quat.tolist())

    def apply_to_model(
        self, model: MjModel, camera: CameraSpec, data: MjData | None = None
    ) -> CameraSpec:
        """Move the model's camera ``camera.name`` to ``camera`` shifted (no recompile).

        ``camera`` is the unshifted pose (keep it to undo the shift with
        :func:`lifd.envs.cameras.set_camera_pose`). Returns the shifted camera.
        """
        moved = self.apply(camera)
        set_camera_pose(model, moved.name, moved.pos, moved.quat, data)
        return moved


def _range(name: str, value: Sequence[float]) -> tuple[float, float]:
    if len(value) != 2:
        raise InvalidInputError(f"{name} must be (low, high), got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not 0.0 <= lo <= hi or not math.isfinite(hi):
        raise InvalidInputError(f"{name} must satisfy 0 <= low <= high, got {value!r}")
    return lo, hi


def sample_camera_shift(
    seed: Seed = 0,
    *,
    translation_m: Sequence[float] = (0.02, 0.10),
    rotation_deg: Sequence[float] = (5.0, 20.0),
) -> CameraShift:
    """Draw a camera-extrinsic shift (the long-horizon family: 2-10 cm, 5-20 degrees).

    The translation's direction is uniform on the sphere and its length uniform in
    ``translation_m``; the rotation's axis is uniform on the sphere (camera frame) and its angle
    uniform in ``rotation_deg``.

    Args:
        seed: seed or ``numpy.random.Generator``.
        translation_m: ``(low, high)`` translation length, metres.
        rotation_deg: ``(low, high)`` rotation angle, degrees (``high <= 180``).

    Returns:
        The shift.

    Raises:
        InvalidInputError: A range that is not ``0 <= low <= high`` (or an angle over 180).
    """
    t_lo, t_hi = _range("translation_m", translation_m)
    r_lo, r_hi = _range("rotation_deg", rotation_deg)
    if r_hi > 180.0:
        raise InvalidInputError(f"rotation_deg must be at most 180, got {rotation_deg!r}")
    rng = _rng(seed)

    def direction() -> npt.NDArray[np.float64]:
        while True:
            v = rng.normal(size=3)
            norm = float(np.linalg.norm(v))
            if norm > 1e-9:
                return v / norm

    t = direction() * rng.uniform(t_lo, t_hi)
    axis = direction()
    angle = float(rng.uniform(r_lo, r_hi))
    return CameraShift(
        (float(t[0]), float(t[1]), float(t[2])),
        (float(axis[0]), float(axis[1]), float(axis[2])),
        angle,
    )
