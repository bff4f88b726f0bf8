"""Camera geometry for the Look encoder: VGGT's 9-d pose encoding, rotations, relative poses.

Conventions (those of VGGT, so official weights keep their meaning):

- Extrinsics are camera-from-world ``[R | t]`` of shape ``(..., 3, 4)`` in OpenCV axes (x right,
  y down, z forward): a world point ``X`` has camera coordinates ``R X + t``.
- Intrinsics ``K`` are ``(..., 3, 3)`` pinhole matrices ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
  in pixels.
- The pose encoding "absT_quaR_FoV" is ``(..., 9)``: ``[t (3), q (4), fov_h, fov_w]`` with the
  quaternion scalar-last (XYZW) and the fields of view in radians, ``fov_h = 2 atan(H / (2 fy))``
  and ``fov_w = 2 atan(W / (2 fx))``. Decoding puts the principal point at ``(W/2, H/2)``.
- The world frame of a VGGT prediction is the first camera (:func:`relative_to_first`).

Every function is batched over leading dimensions and differentiable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from lifd.errors import InvalidInputError, ShapeError

__all__ = [
    "extrinsics_intrinsics_to_pose_encoding",
    "invert_extrinsics",
    "pose_encoding_to_extrinsics_intrinsics",
    "quaternion_to_rotation_matrix",
    "relative_to_first",
    "rotation_angle_deg",
    "rotation_matrix_to_quaternion",
]


def _check_trailing(name: str, x: torch.Tensor, trailing: tuple[int, ...]) -> None:
    """Raise :class:`ShapeError` unless ``x`` ends with the dims ``trailing``."""
    n = len(trailing)
    if x.dim() < n or tuple(x.shape[-n:]) != trailing:
        want = "(..., " + ", ".join(str(d) for d in trailing) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def _image_hw(image_hw: Sequence[int]) -> tuple[int, int]:
    """Validate ``(H, W)``: two positive integers."""
    if len(image_hw) != 2:
        raise InvalidInputError(f"image_hw must be (H, W), got {tuple(image_hw)!r}")
    h, w = (int(v) for v in image_hw)
    if h <= 0 or w <= 0 or (h, w) != tuple(image_hw):
        raise InvalidInputError(f"image_hw must be two positive integers, got {tuple(image_hw)!r}")
    return h, w


def quaternion_to_rotation_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from (not necessarily unit) scalar-last quaternions.

    The quaternion is used as ``q / |q|``: the products are divided by ``|q|^2``, as VGGT does for
    its camera head's unnormalised output. A zero quaternion gives the identity.

    Args:
        quaternion: ``(..., 4)`` ``[x, y, z, w]``.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    _check_trailing("quaternion", quaternion, (4,))
    x, y, z, w = quaternion.unbind(-1)
    norm2 = (quaternion * quaternion).sum(-1)
    # s = 2 / |q|^2; a zero quaternion would divide by zero, its rotation part is then 0 anyway.
    s = 2.0 / torch.where(norm2 > 0, norm2, torch.ones_like(norm2))
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1 - s * (yy + zz),
        s * (xy - wz),
        s * (xz + wy),
        s * (xy + wz),
        1 - s * (xx + zz),
        s * (yz - wx),
        s * (xz - wy),
        s * (yz + wx),
        1 - s * (xx + yy),
    )
    return torch.stack(rows, dim=-1).reshape(*quaternion.shape[:-1], 3, 3)  # (..., 3, 3)


def rotation_matrix_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """Unit scalar-last quaternions of rotation matrices, with the sign fixed to ``w >= 0``.

    Robust for every rotation (Shepperd's method): each of the four components can be solved
    for from the diagonal and the others from off-diagonal sums or differences; per matrix the
    branch whose square root argument is largest is used (it is >= 1, since the four arguments
    sum to 4), so nothing is divided by a small number, also near 180-degree rotations where
    ``w`` is about 0.

    Args:
        rotation: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` ``[x, y, z, w]``, unit norm, ``w >= 0``.
    """
    _check_trailing("rotation", rotation, (3, 3))
    r = rotation
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z.
    args = torch.stack(
        (
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ),
        dim=-1,
    )  # (..., 4)
    # Clamped so that the unused branches stay finite (and their gradients zero, not NaN).
    roots = torch.sqrt(args.clamp_min(0.25))  # (..., 4) = 2 |q_i| on the chosen branch
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01  # 4 w x, 4 w y, 4 w z
    s01, s02, s12 = m01 + m10, m02 + m20, m12 + m21  # 4 x y, 4 x z, 4 y z
    # Each candidate is 4 q_i q (scalar-last), divided by 2 * root = 4 |q_i|.
    cand = torch.stack(
        (
            torch.stack((d21, d02, d10, args[..., 0]), dim=-1),  # w branch
            torch.stack((args[..., 1], s01, s02, d21), dim=-1),  # x branch
            torch.stack((s01, args[..., 2], s12, d02), dim=-1),  # y branch
            torch.stack((s02, s12, args[..., 3], d10), dim=-1),  # z branch
        ),
        dim=-2,
    ) / (2 * roots[..., None])  # (..., 4 branches, 4 components)
    best = args.argmax(dim=-1, keepdim=True)  # (..., 1)
    q = torch.take_along_dim(cand, best[..., None], dim=-2).squeeze(-2)  # (..., 4)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def extrinsics_intrinsics_to_pose_encoding(
    extrinsics: torch.Tensor, intrinsics: torch.Tensor, image_hw: Sequence[int]
) -> torch.Tensor:
    """Encode cameras as VGGT's 9-d "absT_quaR_FoV" vector.

    The principal point of ``intrinsics`` is not encoded (VGGT assumes the image centre).

    Args:
        extrinsics: ``(..., 3, 4)`` camera-from-world ``[R | t]``, OpenCV axes.
        intrinsics: ``(..., 3, 3)`` pinhole matrices in pixels (same leading dims).
        image_hw: ``(H, W)`` of the images in pixels.

    Returns:
        ``(..., 9)`` ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]``, fov in radians,
        quaternion unit with ``q_w >= 0``.

    Raises:
        ShapeError: wrong trailing shapes or different leading dims.
        InvalidInputError: ``image_hw`` is not two positive integers.
    """
    _check_trailing("extrinsics", extrinsics, (3, 4))
    _check_trailing("intrinsics", intrinsics, (3, 3))
    if extrinsics.shape[:-2] != intrinsics.shape[:-2]:
        raise ShapeError(
            f"extrinsics {tuple(extrinsics.shape)} and intrinsics {tuple(intrinsics.shape)} "
            "must share their leading dims"
        )
    h, w = _image_hw(image_hw)
    quat = rotation_matrix_to_quaternion(extrinsics[..., :3, :3])  # (..., 4)
    trans = extrinsics[..., :3, 3]  # (..., 3)
    fov_h = 2 * torch.atan((h / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((w / 2) / intrinsics[..., 0, 0])
    return torch.cat((trans, quat, fov_h[..., None], fov_w[..., None]), dim=-1)  # (..., 9)


def pose_encoding_to_extrinsics_intrinsics(
    pose_encoding: torch.Tensor, image_hw: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Decode VGGT's 9-d pose encoding into extrinsics and intrinsics.

    Args:
        pose_encoding: ``(..., 9)`` ``[t (3), q XYZW (4, any non-zero norm), fov_h, fov_w]``.
        image_hw: ``(H, W)`` of the images in pixels.

    Returns:
        ``extrinsics``: ``(..., 3, 4)`` camera-from-world ``[R | t]``, OpenCV axes;
        ``intrinsics``: ``(..., 3, 3)`` with ``fy = H / (2 tan(fov_h / 2))``,
        ``fx = W / (2 tan(fov_w / 2))`` and the principal point at ``(W/2, H/2)``.

    Raises:
        ShapeError: the last dim is not 9.
        InvalidInputError: ``image_hw`` is not two positive integers.
    """
    _check_trailing("pose_encoding", pose_encoding, (9,))
    h, w = _image_hw(image_hw)
    trans = pose_encoding[..., :3]
    rot = quaternion_to_rotation_matrix(pose_encoding[..., 3:7])  # (..., 3, 3)
    extrinsics = torch.cat((rot, trans[..., None]), dim=-1)  # (..., 3, 4)
    fy = (h / 2) / torch.tan(pose_encoding[..., 7] / 2)
    fx = (w / 2) / torch.tan(pose_encoding[..., 8] / 2)
    zero = torch.zeros_like(fx)
    one = torch.ones_like(fx)
    intrinsics = torch.stack(
        (fx, zero, zero + w / 2, zero, fy, zero + h / 2, zero, zero, one), dim=-1
    ).reshape(*fx.shape, 3, 3)  # (..., 3, 3)
    return extrinsics, intrinsics


def rotation_angle_deg(rotation_pred: torch.Tensor, rotation_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, in degrees.

    The angle of ``M = R_pred^T R_gt`` from ``atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)``, which
    stays accurate near 0 and 180 degrees (``acos`` of the trace loses precision at both). An
    evaluation metric: its gradient is undefined at exactly identical rotations.

    Args:
        rotation_pred: ``(..., 3, 3)`` rotation matrices.
        rotation_gt: ``(..., 3, 3)`` rotation matrices (broadcastable with ``rotation_pred``).

    Returns:
        ``(...)`` angles in ``[0, 180]``.
    """
    _check_trailing("rotation_pred", rotation_pred, (3, 3))
    _check_trailing("rotation_gt", rotation_gt, (3, 3))
    m = rotation_pred.transpose(-1, -2) @ rotation_gt  # (..., 3, 3)
    cos2 = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2] - 1  # 2 cos(theta)
    axis = torch.stack(
        (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]),
        dim=-1,
    )
    sin2 = torch.linalg.vector_norm(axis, dim=-1)  # 2 sin(theta)
    return torch.atan2(sin2, cos2) * (180.0 / math.pi)


def invert_extrinsics(extrinsics: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms: camera-from-world ``[R | t]`` to world-from-camera.

    Args:
        extrinsics: ``(..., 3, 4)`` ``[R | t]`` with ``R`` a rotation.

    Returns:
        ``(..., 3, 4)`` ``[R^T | -R^T t]``.
    """
    _check_trailing("extrinsics", extrinsics, (3, 4))
    rot_t = extrinsics[..., :3, :3].transpose(-1, -2)  # (..., 3, 3)
    trans = -(rot_t @ extrinsics[..., :3, 3:])  # (..., 3, 1)
    return torch.cat((rot_t, trans), dim=-1)


def relative_to_first(extrinsics: torch.Tensor) -> torch.Tensor:
    """Re-express every camera of a sequence in the first camera's frame (VGGT's world).

    With ``E_i`` the camera-from-world transform of view ``i``, the result is
    ``E_i E_0^{-1}`` (camera ``i`` from camera 0): view 0 becomes ``[I | 0]`` and the relative
    poses between views are unchanged.

    Args:
        extrinsics: ``(B, S, 3, 4)`` camera-from-world ``[R | t]``, view 0 first.

    Returns:
        ``(B, S, 3, 4)``: ``R_i' = R_i R_0^T``, ``t_i' = t_i - R_i' t_0``.

    Raises:
        ShapeError: not ``(B, S, 3, 4)`` or ``S = 0``.
    """
    if extrinsics.dim() != 4 or tuple(extrinsics.shape[-2:]) != (3, 4):
        raise ShapeError(f"extrinsics must have shape (B, S, 3, 4), got {tuple(extrinsics.shape)}")
    if extrinsics.shape[1] == 0:
        raise ShapeError("extrinsics must hold at least one view (S >= 1)")
    rot = extrinsics[..., :3, :3]  # (B, S, 3, 3)
    trans = extrinsics[..., :3, 3:]  # (B, S, 3, 1)
    rot0 = rot[:, :1]  # (B, 1, 3, 3)
    trans0 = trans[:, :1]  # (B, 1, 3, 1)
    rel_rot = rot @ rot0.transpose(-1, -2)  # (B, S, 3, 3)
    rel_trans = trans - rel_rot @ trans0  # (B, S, 3, 1)
    return torch.cat((rel_rot, rel_trans), dim=-1)
