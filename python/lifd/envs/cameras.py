"""Cameras of the simulated worlds: the seven-view rig, intrinsics, extrinsics, projection.

Conventions (one set, used by every world, the stored data and the Look encoder's losses):

- **Extrinsics** ``E`` are OpenCV **camera-from-world** ``[R | t]`` of shape ``(..., 3, 4)``: a
  world point ``X`` has camera coordinates ``x = R X + t`` with x right, y down, z forward (the
  Look encoder's convention, :mod:`lifd.look.geometry`). :func:`world_from_camera` gives the
  inverse as a 4x4 (the "world-from-camera 4x4" of docs/design.md §8).
  MuJoCo's camera frame is x right, y *up*, looking along *-z*; ``data.cam_xmat`` holds its axes
  as columns in world coordinates, so ``R^T = cam_xmat @ diag(1, -1, -1)`` and
  ``t = -R cam_xpos``.
- **Intrinsics** ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, in **pixel-index
  coordinates**: pixel ``(row i, column j)`` of a rendered image (row 0 at the top) has its centre
  at ``(u, v) = (j, i)``. For a MuJoCo ``fovy`` camera rendered at ``W x H``:
  ``fy = fx = (H / 2) / tan(fovy / 2)``, ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``
  (checked against ray casts of the renderer: ``cx = W / 2`` is off by half a pixel).
- **Relation to the Look encoder** (:mod:`lifd.look.synthetic`, :mod:`lifd.look.geometry`): it
  uses *continuous* image coordinates where pixel ``(i, j)`` covers ``[j, j + 1) x [i, i + 1)``
  (centre ``(j + 0.5, i + 0.5)``) and a principal point ``(W / 2, H / 2)``. That is the same
  physical camera: ``u_look = u + 0.5``, ``v_look = v + 0.5``, ``cx_look = cx + 0.5 = W / 2``,
  ``cy_look = cy + 0.5 = H / 2``; focal lengths are identical. :func:`to_look_pixels` and
  :func:`to_look_intrinsics` convert exactly; tracks stored for the Look encoder are
  ``pixel index + 0.5``.
- **Depth** is metric distance along the optical axis (camera ``z``), not the ray length.
- **Quaternions** are MuJoCo's ``[w, x, y, z]``; a camera quaternion rotates the *MuJoCo* camera
  frame (y up, -z forward) into its parent frame (the world for every rig camera).

The rig (:func:`default_rig`) places the seven training views of paper appendix B around a table
centre: ``front`` (the anchor, the policy's camera), ``top``, ``back``, ``left``, ``right``,
``front_left``, ``front_right``. ``left``/``right`` are the front camera's left and right as seen
in its image. The D435i-like policy camera option is documented at :data:`D435I_COLOR_FOV_DEG`.

Everything here is NumPy; MuJoCo objects (``MjSpec``, ``MjModel``, ``MjData``) are only read or
written, so this module imports without MuJoCo.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from lifd.errors import InvalidInputError, ShapeError

__all__ = [
    "ANCHOR_VIEW",
    "D435I_COLOR_FOV_DEG",
    "VIEW_NAMES",
    "CameraRig",
    "CameraSpec",
    "camera_from_world",
    "camera_id",
    "check_resolution",
    "d435i_intrinsics",
    "data_extrinsics",
    "default_rig",
    "extrinsics_from_mujoco",
    "intrinsics_from_fovy",
    "look_at_quat",
    "mat_to_quat",
    "model_intrinsics",
    "pixel_grid",
    "project",
    "quat_mul",
    "quat_to_mat",
    "set_camera_pose",
    "to_look_intrinsics",
    "to_look_pixels",
    "unproject",
    "world_from_camera",
]

FloatArray = npt.NDArray[np.float64]

# MuJoCo ships no type information, so its objects are typed by name only.
MjSpec: TypeAlias = Any
"""A ``mujoco.MjSpec``."""
MjModel: TypeAlias = Any
"""A compiled ``mujoco.MjModel``."""
MjData: TypeAlias = Any
"""A ``mujoco.MjData``."""

VIEW_NAMES: tuple[str, ...] = ("front", "top", "back", "left", "right", "front_left", "front_right")
"""The seven training views of paper appendix B, anchor first (== ``TeacherConfig.view_names``)."""

ANCHOR_VIEW = "front"
"""The anchor view: the policy camera."""

D435I_COLOR_FOV_DEG: tuple[float, float] = (69.0, 42.0)
"""Intel RealSense D435i colour-sensor field of view (horizontal, vertical), degrees, +-1 degree.

Source: Intel RealSense D400 Series Product Family Datasheet (document 337029), "RGB sensor FOV
(H x V): 69 x 42" for the 1920x1080 (16:9) colour stream. MuJoCo renders square pixels
(``fx == fy``), so the simulated camera keeps the **vertical** FoV, ``fovy = 42``; the
horizontal FoV then follows from the aspect ratio: ``2 atan(W / H * tan(21 deg))`` = 68.6 degrees
at 16:9 (e.g. 320x180, 640x360: within the datasheet's +-1 degree), and 42 degrees at a square
resolution such as 224x224, which is the centre crop of the colour stream a 224x224 policy
input is cut from. See :func:`d435i_intrinsics`.
"""

_MJ_TO_CV = np.diag(
    [1.0, -1.0, -1.0]
)  # MuJoCo camera axes (y up, -z fwd) -> OpenCV (y down, z fwd)


# --------------------------------------------------------------------------------------------
# Small rotation helpers (MuJoCo's [w, x, y, z] quaternions).
# --------------------------------------------------------------------------------------------


def _vec(name: str, value: npt.ArrayLike, size: int) -> FloatArray:
    """A finite float64 vector of ``size`` entries, or :class:`InvalidInputError`."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ShapeError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def quat_to_mat(quat: npt.ArrayLike) -> FloatArray:
    """Rotation matrices from (not necessarily unit) ``[w, x, y, z]`` quaternions.

    Args:
        quat: ``(..., 4)`` quaternions; each is normalised first.

    Returns:
        ``(..., 3, 3)`` rotation matrices.

    Raises:
        ShapeError: The last axis is not 4.
        InvalidInputError: A quaternion has zero norm.
    """
    q = np.asarray(quat, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ShapeError(f"quat must have shape (..., 4), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise InvalidInputError("quat must have a non-zero norm")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def mat_to_quat(mat: npt.ArrayLike) -> FloatArray:
    """The unit ``[w, x, y, z]`` quaternion (``w >= 0``) of a rotation matrix.

    Args:
        mat: ``(3, 3)`` rotation matrix (orthonormal, determinant +1).

    Returns:
        ``(4,)`` quaternion.

    Raises:
        ShapeError: ``mat`` is not 3x3.
        InvalidInputError: ``mat`` is not a rotation (to 1e-6).
    """
    m = np.asarray(mat, dtype=np.float64)
    if m.shape != (3, 3):
        raise ShapeError(f"mat must have shape (3, 3), got {m.shape}")
    if not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise InvalidInputError("mat must be a rotation matrix (orthonormal, det +1)")
    # Pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 as the pivot, for numerical stability.
    trace = float(np.trace(m))
    diag = np.diag(m)
    pivots = (trace, *(2 * diag - trace))
    k = int(np.argmax(pivots))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array(
            [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    else:
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3  # noqa: E741
        s = 2.0 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[l, l], 0.0))
        q = np.empty(4)
        q[0] = (m[l, j] - m[j, l]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + l] = (m[l, i] + m[i, l]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_mul(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` of ``[w, x, y, z]`` quaternions (apply ``b`` first, then ``a``).

    Args:
        a: ``(..., 4)``.
        b: ``(..., 4)``, broadcast against ``a``.

    Returns:
        ``(..., 4)``.
    """
    qa, qb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if qa.shape[-1:] != (4,) or qb.shape[-1:] != (4,):
        raise ShapeError(f"quaternions must have shape (..., 4), got {qa.shape} and {qb.shape}")
    w1, x1, y1, z1 = np.moveaxis(qa, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(qb, -1, 0)
    return np.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        axis=-1,
    )


def look_at_quat(
    pos: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0.0, 0.0, 1.0)
) -> FloatArray:
    """MuJoCo camera quaternion for a camera at ``pos`` looking at ``target``.

    The image's up direction is the projection of ``up`` (world z by default) onto the image
    plane.

    Args:
        pos: ``(3,)`` camera position (parent frame).
        target: ``(3,)`` point to look at.
        up: ``(3,)`` up hint; must not be parallel to the viewing direction.

    Returns:
        ``(4,)`` ``[w, x, y, z]`` quaternion of the MuJoCo camera frame.

    Raises:
        InvalidInputError: ``pos == target`` or ``up`` is parallel to the viewing direction.
    """
    p, t, u = _vec("pos", pos, 3), _vec("target", target, 3), _vec("up", up, 3)
    forward = t - p
    if np.linalg.norm(forward) < 1e-9:
        raise InvalidInputError(f"camera position and target coincide: {p.tolist()}")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, u)
    if np.linalg.norm(right) < 1e-6 * max(float(np.linalg.norm(u)), 1e-12):
        raise InvalidInputError(
            f"up hint {u.tolist()} is parallel to the viewing direction {forward.tolist()}; "
            "pass another up vector"
        )
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    # Columns: the MuJoCo camera's x (right), y (up), z (backward) axes in the parent frame.
    return mat_to_quat(np.stack((right, cam_up, -forward), axis=1))


# --------------------------------------------------------------------------------------------
# Intrinsics.
# --------------------------------------------------------------------------------------------


def check_resolution(width: int, height: int) -> tuple[int, int]:
    """``(width, height)`` as ints; raises InvalidInputError unless both are positive integers."""
    if (
        isinstance(width, bool)
        or isinstance(height, bool)
        or int(width) != width
        or int(height) != height
        or width <= 0
        or height <= 0
    ):
        raise InvalidInputError(
            f"resolution must be two positive integers, got {width!r} x {height!r}"
        )
    return int(width), int(height)


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> FloatArray:
    """Pinhole intrinsics of a MuJoCo ``fovy`` camera rendered at ``width x height``.

    Args:
        fovy_deg: vertical field of view in degrees, in (0, 180).
        width: image width W in pixels.
        height: image height H in pixels.

    Returns:
        ``(3, 3)`` ``K`` with ``fx = fy = (H / 2) / tan(fovy / 2)``, ``cx = (W - 1) / 2``,
        ``cy = (H - 1) / 2`` (pixel-index coordinates; see the module docstring).

    Raises:
        InvalidInputError: ``fovy`` outside (0, 180) or a non-positive resolution.
    """
    w, h = check_resolution(width, height)
    if not 0.0 < fovy_deg < 180.0:
        raise InvalidInputError(f"fovy must be in (0, 180) degrees, got {fovy_deg!r}")
    f = 0.5 * h / math.tan(math.radians(fovy_deg) / 2)
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def d435i_intrinsics(width: int, height: int) -> FloatArray:
    """Intrinsics of the D435i-like policy camera at ``width x height``.

    ``fovy = 42`` degrees (the colour sensor's vertical FoV, :data:`D435I_COLOR_FOV_DEG`) with
    square pixels. Examples: 224x224 gives ``fx = fy = 291.8`` px (42 x 42 degrees); 320x180
    gives ``fx = fy = 234.5`` px (68.6 x 42 degrees); 640x360, ``468.9`` px.

    Args:
        width: W in pixels.
        height: H in pixels.

    Returns:
        ``(3, 3)`` ``K`` (pixel-index coordinates).
    """
    return intrinsics_from_fovy(D435I_COLOR_FOV_DEG[1], width, height)


def model_intrinsics(model: MjModel, cam_id: int, width: int, height: int) -> FloatArray:
    """Intrinsics of camera ``cam_id`` of a compiled ``mujoco.MjModel`` rendered at ``W x H``.

    ``fovy`` cameras follow :func:`intrinsics_from_fovy`. Cameras that set ``sensorsize``
    ``(s_w, s_h)`` and ``focal``/``principal`` ``(f_x, f_y, p_x, p_y)`` (lengths) are rendered with
    the sensor stretched over the viewport, so pixels are square only when ``W / H`` matches the
    sensor: ``fx = W f_x / s_w``, ``fy = H f_y / s_h``, ``cx = (W - 1) / 2 - W p_x / s_w``,
    ``cy = (H - 1) / 2 - H p_y / s_h`` (MuJoCo's principal y points up). Measured against the
    renderer (sphere centroids and ray casts), not taken from MuJoCo's documentation.

    Args:
        model: ``mujoco.MjModel``.
        cam_id: camera index.
        width: W of the rendered image in pixels.
        height: H of the rendered image in pixels.

    Returns:
        ``(3, 3)`` ``K`` (pixel-index coordinates).

    Raises:
        InvalidInputError: Unknown camera index, orthographic camera or bad resolution.
    """
    w, h = check_resolution(width, height)
    if not 0 <= cam_id < int(model.ncam):
        raise InvalidInputError(f"camera index {cam_id} out of range (model has {model.ncam})")
    if int(model.cam_projection[cam_id]) != 0:  # mjPROJ_PERSPECTIVE == 0
        raise InvalidInputError(
            f"camera {cam_id} is orthographic; only pinhole cameras are supported"
        )
    sensor_w, sensor_h = (float(v) for v in model.cam_sensorsize[cam_id])
    if sensor_h <= 0:
        return intrinsics_from_fovy(float(model.cam_fovy[cam_id]), w, h)
    f_x, f_y, p_x, p_y = (float(v) for v in model.cam_intrinsic[cam_id])
    fx, fy = w * f_x / sensor_w, h * f_y / sensor_h
    cx = (w - 1) / 2 - w * p_x / sensor_w
    cy = (h - 1) / 2 - h * p_y / sensor_h
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def to_look_intrinsics(intrinsics: npt.ArrayLike) -> FloatArray:
    """Intrinsics in the Look encoder's continuous pixel coordinates (principal point + 0.5).

    Args:
        intrinsics: ``(..., 3, 3)`` in pixel-index coordinates.

    Returns:
        ``(..., 3, 3)`` with ``cx + 0.5`` and ``cy + 0.5`` (``(W/2, H/2)`` for a centred camera).
    """
    k = np.array(intrinsics, dtype=np.float64)
    if k.shape[-2:] != (3, 3):
        raise ShapeError(f"intrinsics must have shape (..., 3, 3), got {k.shape}")
    k[..., 0, 2] += 0.5
    k[..., 1, 2] += 0.5
    return k


def to_look_pixels(uv: npt.ArrayLike) -> FloatArray:
    """Pixel-index coordinates to the Look encoder's continuous coordinates: ``uv + 0.5``.

    Args:
        uv: ``(..., 2)`` ``(u, v)`` with pixel centres at integers.

    Returns:
        ``(..., 2)`` with pixel centres at ``index + 0.5``.
    """
    arr = np.asarray(uv, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 2:
        raise ShapeError(f"uv must have shape (..., 2), got {arr.shape}")
    return arr + 0.5


# --------------------------------------------------------------------------------------------
# Extrinsics.
# --------------------------------------------------------------------------------------------


def extrinsics_from_mujoco(cam_xpos: npt.ArrayLike, cam_xmat: npt.ArrayLike) -> FloatArray:
    """OpenCV camera-from-world extrinsics from a MuJoCo camera pose.

    Args:
        cam_xpos: ``(..., 3)`` camera positions in the world (``data.cam_xpos``).
        cam_xmat: ``(..., 9)`` or ``(..., 3, 3)`` camera frames (``data.cam_xmat``; columns are
            the MuJoCo camera axes in world coordinates).

    Returns:
        ``(..., 3, 4)`` ``[R | t]``.
    """
    pos = np.asarray(cam_xpos, dtype=np.float64)
    mat = np.asarray(cam_xmat, dtype=np.float64)
    if mat.shape[-1:] == (9,):
        mat = mat.reshape(*mat.shape[:-1], 3, 3)
    if pos.shape[-1:] != (3,) or mat.shape[-2:] != (3, 3) or mat.shape[:-2] != pos.shape[:-1]:
        raise ShapeError(
            f"cam_xpos (..., 3) and cam_xmat (..., 9 or 3, 3) must match, got {pos.shape}, "
            f"{mat.shape}"
        )
    rot = np.swapaxes(mat @ _MJ_TO_CV, -1, -2)  # (..., 3, 3) camera-from-world rotation
    trans = -(rot @ pos[..., None])  # (..., 3, 1)
    return np.concatenate((rot, trans), axis=-1)


def data_extrinsics(data: MjData, cam_ids: int | Sequence[int]) -> FloatArray:
    """Extrinsics of model cameras from a ``mujoco.MjData`` after ``mj_forward``/``mj_step``.

    Args:
        data: ``mujoco.MjData`` (``cam_xpos``/``cam_xmat`` must be current; tracking cameras move).
        cam_ids: one camera index, or V of them.

    Returns:
        ``(3, 4)`` for one index, ``(V, 3, 4)`` for a sequence.
    """
    ids = np.asarray(cam_ids, dtype=np.int64)
    return extrinsics_from_mujoco(data.cam_xpos[ids], data.cam_xmat[ids])


def world_from_camera(extrinsics: npt.ArrayLike) -> FloatArray:
    """Invert camera-from-world ``[R | t]`` into a 4x4 world-from-camera transform.

    Args:
        extrinsics: ``(..., 3, 4)`` camera-from-world.

    Returns:
        ``(..., 4, 4)`` ``[[R^T, -R^T t], [0, 0, 0, 1]]`` (the camera pose in the world).
    """
    e = np.asarray(extrinsics, dtype=np.float64)
    if e.shape[-2:] != (3, 4):
        raise ShapeError(f"extrinsics must have shape (..., 3, 4), got {e.shape}")
    rot_t = np.swapaxes(e[..., :3], -1, -2)
    out = np.zeros((*e.shape[:-2], 4, 4))
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ e[..., 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def camera_from_world(world_from_cam: npt.ArrayLike) -> FloatArray:
    """Invert a 4x4 world-from-camera pose into camera-from-world ``[R | t]``.

    Args:
        world_from_cam: ``(..., 4, 4)``.

    Returns:
        ``(..., 3, 4)``.
    """
    t = np.asarray(world_from_cam, dtype=np.float64)
    if t.shape[-2:] != (4, 4):
        raise ShapeError(f"world_from_cam must have shape (..., 4, 4), got {t.shape}")
    rot = np.swapaxes(t[..., :3, :3], -1, -2)
    return np.concatenate((rot, -(rot @ t[..., :3, 3:])), axis=-1)


# --------------------------------------------------------------------------------------------
# Projection.
# --------------------------------------------------------------------------------------------


def _check_k_e(k: FloatArray, e: FloatArray) -> None:
    if k.shape[-2:] != (3, 3):
        raise ShapeError(f"intrinsics must have shape (..., 3, 3), got {k.shape}")
    if e.shape[-2:] != (3, 4):
        raise ShapeError(f"extrinsics must have shape (..., 3, 4), got {e.shape}")


def project(
    points_world: npt.ArrayLike, intrinsics: npt.ArrayLike, extrinsics: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Project world points into cameras.

    Leading dimensions broadcast: ``(N, 3)`` points with ``(V, 3, 3)``/``(V, 3, 4)`` cameras give
    ``(V, N, 2)``.

    Args:
        points_world: ``(..., N, 3)`` world points.
        intrinsics: ``(..., 3, 3)`` ``K`` (pixel-index coordinates).
        extrinsics: ``(..., 3, 4)`` camera-from-world.

    Returns:
        ``uv``: ``(..., N, 2)`` pixel coordinates ``(u, v)`` (column, row; centres at integers),
        NaN for points with ``z <= 0``; ``z``: ``(..., N)`` depth along the optical axis.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    e = np.asarray(extrinsics, dtype=np.float64)
    if pts.ndim < 2 or pts.shape[-1] != 3:
        raise ShapeError(f"points_world must have shape (..., N, 3), got {pts.shape}")
    _check_k_e(k, e)
    rot, trans = e[..., None, :, :3], e[..., None, :, 3]  # (..., 1, 3, 3), (..., 1, 3)
    cam = (rot @ pts[..., None])[..., 0] + trans  # (..., N, 3)
    z = cam[..., 2]
    pix = (k[..., None, :, :] @ cam[..., None])[..., 0]  # (..., N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pix[..., :2] / z[..., None]
    uv = np.where((z > 0)[..., None], uv, np.nan)
    return uv, z


def pixel_grid(height: int, width: int) -> FloatArray:
    """Pixel-centre coordinates of an image.

    Args:
        height: H.
        width: W.

    Returns:
        ``(H, W, 2)`` with ``[i, j] = (j, i)`` = ``(u, v)``.
    """
    w, h = check_resolution(width, height)
    v, u = np.meshgrid(
        np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij"
    )
    return np.stack((u, v), axis=-1)


def unproject(
    depth: npt.ArrayLike, intrinsics: npt.ArrayLike, extrinsics: npt.ArrayLike
) -> FloatArray:
    """World point map of depth images (the surface point seen through every pixel centre).

    Pixels with depth 0 (invalid) map to the camera centre; mask them with the ``valid`` array.

    Args:
        depth: ``(..., H, W)`` metric depth along the optical axis.
        intrinsics: ``(..., 3, 3)`` ``K`` (pixel-index coordinates), broadcast with ``depth``'s
            leading dims.
        extrinsics: ``(..., 3, 4)`` camera-from-world.

    Returns:
        ``(..., H, W, 3)`` world points.
    """
    d = np.asarray(depth, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    e = np.asarray(extrinsics, dtype=np.float64)
    if d.ndim < 2:
        raise ShapeError(f"depth must have shape (..., H, W), got {d.shape}")
    _check_k_e(k, e)
    h, w = d.shape[-2:]
    grid = pixel_grid(h, w)  # (H, W, 2)
    pix = np.concatenate((grid, np.ones((h, w, 1))), axis=-1)  # (H, W, 3)
    k_inv = np.linalg.inv(k)[..., None, None, :, :]  # (..., 1, 1, 3, 3)
    rays = (k_inv @ pix[..., None])[..., 0]  # (..., H, W, 3), camera frame, z = 1
    cam = rays * d[..., None]
    rot = e[..., None, None, :, :3]  # (..., 1, 1, 3, 3)
    trans = e[..., None, None, :, 3]  # (..., 1, 1, 3)
    # X = R^T (x - t); (x - t) @ R applies R^T row-wise.
    return (np.swapaxes(rot, -1, -2) @ (cam - trans)[..., None])[..., 0]


# --------------------------------------------------------------------------------------------
# The rig.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraSpec:
    """A fixed pinhole camera in its parent frame (the world, for rig cameras).

    Attributes:
        name: camera name in the MuJoCo model.
        pos: ``(3,)`` position.
        quat: ``(4,)`` MuJoCo ``[w, x, y, z]`` orientation of the MuJoCo camera frame.
        fovy: vertical field of view in degrees.
        width: image width W in pixels.
        height: image height H in pixels.
    """

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    fovy: float = 45.0
    width: int = 224
    height: int = 224

    def __post_init__(self) -> None:
        """Validate every field."""
        if not self.name:
            raise InvalidInputError("camera name must not be empty")
        pos = _vec(f"{self.name}.pos", self.pos, 3)
        quat = _vec(f"{self.name}.quat", self.quat, 4)
        if np.linalg.norm(quat) < 1e-9:
            raise InvalidInputError(f"{self.name}.quat must have a non-zero norm")
        check_resolution(self.width, self.height)
        if not 0.0 < self.fovy < 180.0:
            raise InvalidInputError(f"{self.name}.fovy must be in (0, 180), got {self.fovy!r}")
        object.__setattr__(self, "pos", tuple(float(v) for v in pos))
        object.__setattr__(self, "quat", tuple(float(v) for v in quat / np.linalg.norm(quat)))

    @classmethod
    def looking_at(
        cls,
        name: str,
        pos: Sequence[float],
        target: Sequence[float],
        *,
        up: Sequence[float] = (0.0, 0.0, 1.0),
        fovy: float = 45.0,
        width: int = 224,
        height: int = 224,
    ) -> CameraSpec:
        """A camera at ``pos`` facing ``target`` (see :func:`look_at_quat`)."""
        quat = look_at_quat(pos, target, up)
        return cls(
            name,
            (float(pos[0]), float(pos[1]), float(pos[2])),
            (float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
            fovy,
            width,
            height,
        )

    @property
    def resolution(self) -> tuple[int, int]:
        """``(W, H)``."""
        return self.width, self.height

    def intrinsics(self) -> FloatArray:
        """``(3, 3)`` ``K`` at the camera's own resolution."""
        return intrinsics_from_fovy(self.fovy, self.width, self.height)

    def extrinsics(self) -> FloatArray:
        """``(3, 4)`` camera-from-world, valid when the parent is the world body."""
        return extrinsics_from_mujoco(np.asarray(self.pos), quat_to_mat(self.quat))

    def with_pose(self, pos: Sequence[float], quat: Sequence[float]) -> CameraSpec:
        """A copy at another pose (e.g. after a camera-extrinsic shift)."""
        return replace(
            self,
            pos=(float(pos[0]), float(pos[1]), float(pos[2])),
            quat=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
        )

    def add_to_spec(self, spec: MjSpec) -> Any:  # noqa: ANN401 (an MjsCamera)
        """Add this camera to the world body of a ``mujoco.MjSpec`` (before ``compile``).

        Returns:
            The new ``mujoco.MjsCamera``.

        Raises:
            InvalidInputError: The spec already has a camera with this name.
        """
        if any(c.name == self.name for c in spec.cameras):
            raise InvalidInputError(f"the spec already has a camera named {self.name!r}")
        return spec.worldbody.add_camera(
            name=self.name,
            pos=list(self.pos),
            quat=list(self.quat),
            fovy=self.fovy,
            resolution=[self.width, self.height],
        )


@dataclass(frozen=True)
class CameraRig:
    """An ordered set of cameras; the first is the anchor (policy) view.

    Attributes:
        cameras: the cameras, anchor first; names are unique.
    """

    cameras: tuple[CameraSpec, ...]

    def __post_init__(self) -> None:
        """Check that there is a camera and that names are unique."""
        if not self.cameras:
            raise InvalidInputError("a camera rig needs at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise InvalidInputError(f"camera names must be unique, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        """Camera names in rig order."""
        return tuple(c.name for c in self.cameras)

    def __len__(self) -> int:
        """Number of cameras V."""
        return len(self.cameras)

    def __iter__(self) -> Iterator[CameraSpec]:
        """The cameras in rig order."""
        return iter(self.cameras)

    def __getitem__(self, name: str) -> CameraSpec:
        """The camera called ``name``."""
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise InvalidInputError(f"no camera {name!r} in the rig; cameras are {list(self.names)}")

    def replace_camera(self, camera: CameraSpec) -> CameraRig:
        """A rig with the camera of the same name replaced."""
        self[camera.name]  # raises for an unknown name
        return CameraRig(tuple(camera if c.name == camera.name else c for c in self.cameras))

    def add_to_spec(self, spec: MjSpec) -> None:
        """Add every camera to ``spec.worldbody`` (a ``mujoco.MjSpec``, before ``compile``)."""
        for cam in self.cameras:
            cam.add_to_spec(spec)

    def camera_ids(self, model: MjModel) -> npt.NDArray[np.int64]:
        """``(V,)`` indices of the rig's cameras in a compiled ``mujoco.MjModel``."""
        return np.array([camera_id(model, n) for n in self.names], dtype=np.int64)

    def apply_to_model(self, model: MjModel, data: MjData | None = None) -> None:
        """Write every camera's pose into ``model.cam_pos``/``cam_quat`` (``set_camera_pose``)."""
        for cam in self.cameras:
            set_camera_pose(model, cam.name, cam.pos, cam.quat)
        if data is not None:
            _update_cameras(model, data)


# Azimuth of each side view relative to the front camera, degrees counter-clockwise seen from
# above. The front camera's image-right points to azimuth +90 (camera at azimuth a looks along
# -(cos a, sin a); right = forward x z), so its left side is at -90.
_SIDE_AZIMUTH: dict[str, float] = {
    "front": 0.0,
    "front_left": -45.0,
    "left": -90.0,
    "back": 180.0,
    "right": 90.0,
    "front_right": 45.0,
}


def default_rig(
    table_center: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    front_azimuth_deg: float = -90.0,
    radius: float = 1.0,
    elevation: float = 0.6,
    top_height: float = 1.2,
    fovy: float = 45.0,
    resolution: tuple[int, int] = (224, 224),
    policy_camera: Literal["generic", "d435i"] = "generic",
    policy_resolution: tuple[int, int] | None = None,
    front_radius: float | None = None,
    front_elevation: float | None = None,
) -> CameraRig:
    """The seven training views around a table centre, in :data:`VIEW_NAMES` order.

    Six cameras sit on a circle of ``radius`` around ``table_center``, ``elevation`` above it,
    each looking at the centre: ``front`` at ``front_azimuth_deg`` (counter-clockwise from world
    +x, seen from above; the default -90 puts it on the -y side looking along +y), ``front_left``
    and ``left`` 45 and 90 degrees towards the front camera's left, ``front_right``/``right`` to
    its right, ``back`` opposite. ``top`` is ``top_height`` above the centre looking straight
    down, its image up pointing from the front camera towards the back (so it reads like the
    front view). MetaWorld's table centre is ``(0, 0.65, 0.05)`` with the robot at ``y = 0``; a
    front camera facing the robot is ``front_azimuth_deg=90``.

    Args:
        table_center: ``(3,)`` point every camera looks at.
        front_azimuth_deg: azimuth of the front camera, degrees.
        radius: horizontal distance of the side cameras from the centre, metres.
        elevation: height of the side cameras above the centre, metres.
        top_height: height of the top camera above the centre, metres.
        fovy: vertical field of view of the training views, degrees.
        resolution: ``(W, H)`` of the training views.
        policy_camera: ``"generic"`` (the front view is like the others) or ``"d435i"`` (the
            front view gets the D435i colour FoV, ``fovy = 42``; :data:`D435I_COLOR_FOV_DEG`).
        policy_resolution: ``(W, H)`` of the front view; defaults to ``resolution`` (use e.g.
            ``(320, 180)`` for the D435i's 16:9, 69 x 42 degree image).
        front_radius: horizontal distance of the front camera from the centre; defaults to
            ``radius`` (a policy camera closer than the ring frames the workspace tighter).
        front_elevation: height of the front camera above the centre; defaults to
            ``elevation``.

    Returns:
        The rig, front camera first.

    Raises:
        InvalidInputError: A non-positive distance or bad resolution.
    """
    center = _vec("table_center", table_center, 3)
    front_radius = radius if front_radius is None else front_radius
    front_elevation = elevation if front_elevation is None else front_elevation
    for name, value in (
        ("radius", radius),
        ("elevation", elevation),
        ("top_height", top_height),
        ("front_radius", front_radius),
        ("front_elevation", front_elevation),
    ):
        if not value > 0:
            raise InvalidInputError(f"{name} must be positive, got {value!r}")
    if policy_camera not in ("generic", "d435i"):
        raise InvalidInputError(
            f"policy_camera must be 'generic' or 'd435i', got {policy_camera!r}"
        )
    width, height = check_resolution(*resolution)
    pw, ph = check_resolution(*(policy_resolution or resolution))
    front_fovy = D435I_COLOR_FOV_DEG[1] if policy_camera == "d435i" else fovy

    def side(name: str) -> CameraSpec:
        az = math.radians(front_azimuth_deg + _SIDE_AZIMUTH[name])
        is_front = name == ANCHOR_VIEW
        r, h = (front_radius, front_elevation) if is_front else (radius, elevation)
        pos = center + np.array([r * math.cos(az), r * math.sin(az), h])
        return CameraSpec.looking_at(
            name,
            pos.tolist(),
            center.tolist(),
            fovy=front_fovy if is_front else fovy,
            width=pw if is_front else width,
            height=ph if is_front else height,
        )

    az0 = math.radians(front_azimuth_deg)
    toward_back = (-math.cos(az0), -math.sin(az0), 0.0)
    top = CameraSpec.looking_at(
        "top",
        (center + np.array([0.0, 0.0, top_height])).tolist(),
        center.tolist(),
        up=toward_back,
        fovy=fovy,
        width=width,
        height=height,
    )
    cams = {name: side(name) for name in _SIDE_AZIMUTH} | {"top": top}
    return CameraRig(tuple(cams[n] for n in VIEW_NAMES))


# --------------------------------------------------------------------------------------------
# Model access.
# --------------------------------------------------------------------------------------------


def camera_id(model: MjModel, camera: int | str) -> int:
    """Index of a camera of a compiled ``mujoco.MjModel``, by name or index.

    Raises:
        InvalidInputError: No such camera (the message lists the model's cameras).
    """
    ncam = int(model.ncam)
    if isinstance(camera, str):
        try:
            return int(model.camera(camera).id)
        except KeyError:
            names = [model.camera(i).name for i in range(ncam)]
            raise InvalidInputError(
                f"no camera named {camera!r} in the model; cameras are {names}"
            ) from None
    if isinstance(camera, bool) or not 0 <= int(camera) < ncam:
        raise InvalidInputError(f"camera index {camera!r} out of range (model has {ncam})")
    return int(camera)


def _update_cameras(model: MjModel, data: MjData) -> None:
    import mujoco  # type: ignore[import-untyped]  # imported here: this module needs no MuJoCo

    mujoco.mj_camlight(model, data)


def set_camera_pose(
    model: MjModel,
    camera: int | str,
    pos: Sequence[float] | npt.NDArray[np.float64],
    quat: Sequence[float] | npt.NDArray[np.float64],
    data: MjData | None = None,
) -> None:
    """Move a camera at run time, without recompiling (camera-extrinsic shifts).

    Writes ``model.cam_pos``/``model.cam_quat``, which are relative to the camera's parent body
    (the world for rig cameras) and apply to ``mode="fixed"`` cameras. ``data.cam_xpos/cam_xmat``
    change at the next ``mj_forward``/``mj_step``, or right away when ``data`` is given (its body
    poses must be current).

    Args:
        model: ``mujoco.MjModel``.
        camera: camera name or index.
        pos: ``(3,)`` position in the parent frame.
        quat: ``(4,)`` ``[w, x, y, z]``, normalised here.
        data: optional ``mujoco.MjData`` to update now.
    """
    cid = camera_id(model, camera)
    p, q = _vec("pos", pos, 3), _vec("quat", quat, 4)
    if np.linalg.norm(q) < 1e-9:
        raise InvalidInputError("quat must have a non-zero norm")
    model.cam_pos[cid] = p
    model.cam_quat[cid] = q / np.linalg.norm(q)
    if data is not None:
        _update_cameras(model, data)
