"""Pose encoding (absT_quaR_FoV), quaternion conversions, rotation angles, relative poses."""

from __future__ import annotations

import math

import pytest
import torch

from lifd.errors import InvalidInputError, ShapeError
from lifd.look.geometry import (
    extrinsics_intrinsics_to_pose_encoding,
    invert_extrinsics,
    pose_encoding_to_extrinsics_intrinsics,
    quaternion_to_rotation_matrix,
    relative_to_first,
    rotation_angle_deg,
    rotation_matrix_to_quaternion,
)

F64 = torch.float64


def axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, written independently of the module under test."""
    axis = axis / axis.norm(dim=-1, keepdim=True)
    k = torch.zeros((*axis.shape[:-1], 3, 3), dtype=axis.dtype)
    k[..., 0, 1], k[..., 0, 2] = -axis[..., 2], axis[..., 1]
    k[..., 1, 0], k[..., 1, 2] = axis[..., 2], -axis[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -axis[..., 1], axis[..., 0]
    eye = torch.eye(3, dtype=axis.dtype).expand_as(k)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    return eye + s * k + (1 - c) * (k @ k)


def random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=F64)
    return quaternion_to_rotation_matrix(q)


def near_half_turns(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axes = torch.cat(
        (torch.eye(3, dtype=F64), torch.randn(20, 3, generator=g, dtype=F64)), dim=0
    )  # the coordinate axes hit each off-w branch exactly
    angles = torch.full((axes.shape[0],), math.pi, dtype=F64)
    angles[3::2] -= 1e-7
    return axis_angle(axes, angles)


def test_random_rotations_are_orthonormal():
    r = random_rotations(100)
    eye = torch.eye(3, dtype=F64).expand_as(r)
    torch.testing.assert_close(r.transpose(-1, -2) @ r, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(100, dtype=F64))


def test_quaternion_matches_rodrigues():
    # Rotation about z by theta: q = (0, 0, sin(theta/2), cos(theta/2)).
    theta = torch.tensor(0.7, dtype=F64)
    q = torch.stack(
        (
            torch.zeros((), dtype=F64),
            torch.zeros((), dtype=F64),
            (theta / 2).sin(),
            (theta / 2).cos(),
        )
    )
    expected = axis_angle(torch.tensor([0.0, 0.0, 1.0], dtype=F64), theta)
    torch.testing.assert_close(quaternion_to_rotation_matrix(q), expected)
    # Unnormalised quaternions mean the same rotation (divided by |q|^2).
    torch.testing.assert_close(quaternion_to_rotation_matrix(3.5 * q), expected)


@pytest.mark.parametrize("kind", ["random", "half_turn", "identity"])
def test_rotation_quaternion_round_trip(kind: str):
    if kind == "random":
        r = random_rotations(200)
    elif kind == "half_turn":
        r = near_half_turns()
    else:
        r = torch.eye(3, dtype=F64)[None]
    q = rotation_matrix_to_quaternion(r)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(q.shape[0], dtype=F64))
    assert (q[..., 3] >= 0).all()
    torch.testing.assert_close(quaternion_to_rotation_matrix(q), r, atol=1e-10, rtol=0)


def test_quaternion_sign_canonical():
    g = torch.Generator().manual_seed(3)
    q = torch.randn(50, 4, generator=g, dtype=F64)
    q = q / q.norm(dim=-1, keepdim=True)
    back = rotation_matrix_to_quaternion(quaternion_to_rotation_matrix(q))
    expected = torch.where(q[:, 3:] < 0, -q, q)
    torch.testing.assert_close(back, expected, atol=1e-12, rtol=0)


def test_rotation_to_quaternion_float32_gradients_finite():
    r = near_half_turns().to(torch.float32).requires_grad_(True)
    q = rotation_matrix_to_quaternion(r)
    q.sum().backward()
    assert r.grad is not None
    assert torch.isfinite(r.grad).all()


def test_pose_encoding_round_trip():
    n = 30
    g = torch.Generator().manual_seed(1)
    rot = torch.cat((random_rotations(n - 5), near_half_turns()[:5]))
    trans = torch.randn(n, 3, 1, generator=g, dtype=F64)
    ext = torch.cat((rot, trans), dim=-1).reshape(2, 15, 3, 4)
    h, w = 294, 518
    fx = torch.rand(2, 15, generator=g, dtype=F64) * 400 + 200
    fy = torch.rand(2, 15, generator=g, dtype=F64) * 400 + 200
    k = torch.zeros(2, 15, 3, 3, dtype=F64)
    k[..., 0, 0], k[..., 1, 1] = fx, fy
    k[..., 0, 2], k[..., 1, 2], k[..., 2, 2] = w / 2, h / 2, 1.0
    enc = extrinsics_intrinsics_to_pose_encoding(ext, k, (h, w))
    assert enc.shape == (2, 15, 9)
    ext2, k2 = pose_encoding_to_extrinsics_intrinsics(enc, (h, w))
    torch.testing.assert_close(ext2, ext, atol=1e-10, rtol=0)
    torch.testing.assert_close(k2, k, atol=1e-9, rtol=0)
    # And encoding -> decoding -> encoding is stable too (quaternion sign included).
    torch.testing.assert_close(
        extrinsics_intrinsics_to_pose_encoding(ext2, k2, (h, w)), enc, atol=1e-10, rtol=0
    )


def test_known_fov():
    # f = W/2 gives a 90-degree horizontal field of view; f = H/(2 tan(30deg)) a 60-degree one.
    h, w = 300, 400
    fy = (h / 2) / math.tan(math.radians(30))
    k = torch.tensor([[w / 2, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], dtype=F64)
    ext = torch.cat((torch.eye(3, dtype=F64), torch.tensor([[1.0], [2.0], [3.0]], dtype=F64)), 1)
    enc = extrinsics_intrinsics_to_pose_encoding(ext, k, (h, w))
    expected = torch.tensor(
        [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, math.radians(60), math.radians(90)], dtype=F64
    )
    torch.testing.assert_close(enc, expected)
    ext2, k2 = pose_encoding_to_extrinsics_intrinsics(expected, (h, w))
    torch.testing.assert_close(k2, k)
    torch.testing.assert_close(ext2, ext)


def test_principal_point_is_image_centre():
    enc = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1.0, 1.2])
    _, k = pose_encoding_to_extrinsics_intrinsics(enc, (100, 60))
    assert k[0, 2].item() == 30.0
    assert k[1, 2].item() == 50.0


def test_rotation_angle():
    r = random_rotations(10)
    torch.testing.assert_close(
        rotation_angle_deg(r, r), torch.zeros(10, dtype=F64), atol=1e-6, rtol=0
    )
    z90 = axis_angle(torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.tensor(math.pi / 2, dtype=F64))
    torch.testing.assert_close(
        rotation_angle_deg(r, r @ z90), torch.full((10,), 90.0, dtype=F64), atol=1e-9, rtol=0
    )
    half = near_half_turns()
    angles = rotation_angle_deg(torch.eye(3, dtype=F64), half)
    expected = torch.full_like(angles, 180.0)
    expected[3::2] -= math.degrees(1e-7)
    torch.testing.assert_close(angles, expected, atol=1e-9, rtol=0)
    # A random angle about a random axis.
    g = torch.Generator().manual_seed(5)
    axes = torch.randn(20, 3, generator=g, dtype=F64)
    theta = torch.rand(20, generator=g, dtype=F64) * math.pi
    torch.testing.assert_close(
        rotation_angle_deg(axis_angle(axes, theta), torch.eye(3, dtype=F64)), theta.rad2deg()
    )


def test_relative_to_first():
    g = torch.Generator().manual_seed(2)
    rot = random_rotations(8, seed=4).reshape(2, 4, 3, 3)
    trans = torch.randn(2, 4, 3, 1, generator=g, dtype=F64)
    ext = torch.cat((rot, trans), dim=-1)
    rel = relative_to_first(ext)
    eye34 = torch.cat((torch.eye(3, dtype=F64), torch.zeros(3, 1, dtype=F64)), dim=-1)
    torch.testing.assert_close(rel[:, 0], eye34.expand(2, 3, 4), atol=1e-12, rtol=0)
    # A world point maps to the same camera coordinates when first expressed in camera 0.
    x_world = torch.randn(2, 3, 1, generator=g, dtype=F64)
    for b in range(2):
        x_cam0 = rot[b, 0] @ x_world[b] + trans[b, 0]
        for i in range(4):
            direct = rot[b, i] @ x_world[b] + trans[b, i]
            via = rel[b, i, :, :3] @ x_cam0 + rel[b, i, :, 3:]
            torch.testing.assert_close(via, direct, atol=1e-12, rtol=0)


def test_invert_extrinsics():
    g = torch.Generator().manual_seed(7)
    rot = random_rotations(5)
    ext = torch.cat((rot, torch.randn(5, 3, 1, generator=g, dtype=F64)), dim=-1)
    inv = invert_extrinsics(ext)
    x = torch.randn(5, 3, 1, generator=g, dtype=F64)
    cam = ext[..., :3] @ x + ext[..., 3:]
    torch.testing.assert_close(inv[..., :3] @ cam + inv[..., 3:], x, atol=1e-12, rtol=0)


def test_shape_and_input_errors():
    with pytest.raises(ShapeError, match="pose_encoding"):
        pose_encoding_to_extrinsics_intrinsics(torch.zeros(2, 8), (10, 10))
    with pytest.raises(ShapeError, match="extrinsics"):
        extrinsics_intrinsics_to_pose_encoding(torch.zeros(2, 4, 4), torch.zeros(2, 3, 3), (8, 8))
    with pytest.raises(ShapeError, match="leading dims"):
        extrinsics_intrinsics_to_pose_encoding(torch.zeros(2, 3, 4), torch.zeros(3, 3, 3), (8, 8))
    with pytest.raises(InvalidInputError, match="image_hw"):
        pose_encoding_to_extrinsics_intrinsics(torch.zeros(9), (0, 10))
    with pytest.raises(ShapeError, match="rotation"):
        rotation_matrix_to_quaternion(torch.zeros(3, 4))
    with pytest.raises(ShapeError, match=r"\(B, S, 3, 4\)"):
        relative_to_first(torch.zeros(3, 3, 4))
