"""Procedural multi-view scenes with exact geometry, ray cast in torch: data for stage 1 tests.

Each scene is a checkered ground plane with a few textured, yawed boxes on it, seen by S cameras
on a ring around the origin, all looking at the scene centre. Every pixel's depth, world point
and every track is exact (no renderer approximations), so the encoder's losses and metrics can be
checked without the simulator. The simulated UR5e and MetaWorld worlds produce the same
:class:`GeometryBatch` with their own renders.

Conventions match :mod:`lifd.look.geometry`: OpenCV camera axes, camera-from-world extrinsics,
principal point at (W/2, H/2), pixel ``(i, j)`` covering ``[j, j+1) x [i, i+1)`` in continuous
image coordinates (its centre at ``(j + 0.5, i + 0.5)``), and everything expressed in the first
camera's frame, VGGT's world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from lifd.errors import InvalidInputError
from lifd.look.geometry import extrinsics_intrinsics_to_pose_encoding

__all__ = ["GeometryBatch", "synthetic_scenes"]

_SKY = (0.75, 0.85, 0.95)


@dataclass(frozen=True)
class GeometryBatch:
    """Multi-view images with their ground-truth geometry, in the first camera's frame.

    Attributes:
        images: (B, S, 3, H, W) float in [0, 1].
        depth: (B, S, H, W) metric depth along the optical axis (0 where ``valid`` is False).
        world_points: (B, S, H, W, 3) the surface point of every pixel, in camera-0 coordinates.
        valid: (B, S, H, W) bool, pixels that see a surface (not the sky).
        extrinsics: (B, S, 3, 4) camera-from-world (world = camera 0, so frame 0 is [I | 0]).
        intrinsics: (B, S, 3, 3) pinhole matrices in pixels.
        query_points: (B, N, 2) pixel (x, y) positions in frame 0 that see a surface.
        tracks: (B, S, N, 2) where each query's surface point projects in every frame.
        track_visible: (B, S, N) bool, projected inside the image and not occluded.
    """

    images: Tensor
    depth: Tensor
    world_points: Tensor
    valid: Tensor
    extrinsics: Tensor
    intrinsics: Tensor
    query_points: Tensor
    tracks: Tensor
    track_visible: Tensor

    @property
    def pose_enc(self) -> Tensor:
        """(B, S, 9) ground-truth pose encodings (VGGT's absT_quaR_FoV)."""
        hw = self.images.shape[-2:]
        return extrinsics_intrinsics_to_pose_encoding(self.extrinsics, self.intrinsics, hw)

    def targets(self) -> dict[str, Tensor]:
        """The ground truth under the names :func:`lifd.look.losses.encoder_loss` reads."""
        return {
            "pose_enc": self.pose_enc,
            "depth": self.depth[..., None],
            "world_points": self.world_points,
            "valid": self.valid,
            "track": self.tracks,
            "track_visible": self.track_visible,
        }


def _look_at(eye: Tensor, target: Tensor) -> Tensor:
    """(B, S, 3, 4) OpenCV camera-from-world extrinsics for cameras at ``eye`` facing ``target``."""
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(forward)
    right = torch.nn.functional.normalize(torch.cross(forward, up, dim=-1), dim=-1)
    down = torch.cross(forward, right, dim=-1)
    rot = torch.stack((right, down, forward), dim=-2)  # rows: camera x, y, z in world
    trans = -(rot @ eye[..., None])[..., 0]
    return torch.cat((rot, trans[..., None]), dim=-1)


def _checker(u: Tensor, v: Tensor, scale: Tensor) -> Tensor:
    """1.0 / 0.0 checker pattern over surface coordinates (u, v) with cells of ``scale``."""
    return ((torch.floor(u / scale) + torch.floor(v / scale)) % 2 == 0).to(u.dtype)


def synthetic_scenes(
    batch: int,
    views: int,
    image_size: int | tuple[int, int],
    *,
    num_tracks: int = 16,
    num_boxes: int = 4,
    seed: int = 0,
) -> GeometryBatch:
    """Render ``batch`` random scenes from ``views`` cameras each.

    Args:
        batch: B scenes.
        views: S cameras per scene; camera 0 defines the world frame.
        image_size: H = W, or (H, W).
        num_tracks: N query points per scene (frame-0 pixels that see a surface).
        num_boxes: boxes per scene.
        seed: all randomness comes from it; the same seed gives the same scenes.

    Returns:
        A :class:`GeometryBatch`.

    Raises:
        InvalidInputError: a non-positive count or size.
    """
    height, width = (image_size, image_size) if isinstance(image_size, int) else image_size
    for name, value in (("batch", batch), ("views", views), ("height", height), ("width", width)):
        if value <= 0:
            raise InvalidInputError(f"{name} must be > 0, got {value}")
    if num_tracks <= 0 or num_boxes < 0:
        raise InvalidInputError(
            f"need num_tracks > 0 and num_boxes >= 0, got {num_tracks}, {num_boxes}"
        )
    gen = torch.Generator().manual_seed(seed)

    def rand(*shape: int, lo: float = 0.0, hi: float = 1.0) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=gen)

    # Cameras on an arc of 120 degrees in front of the scene (like the seven training views
    # around a table), at varying height and distance; camera 0 sits at a random place on it.
    base = rand(batch, 1, hi=2 * math.pi)
    arc = torch.randperm(views, generator=gen)[None] * (2 * math.pi / 3) / max(views - 1, 1)
    azimuth = base + arc + rand(batch, views, lo=-0.1, hi=0.1)
    radius, height_m = rand(batch, views, lo=1.3, hi=1.8), rand(batch, views, lo=0.7, hi=1.2)
    eye = torch.stack((radius * azimuth.cos(), radius * azimuth.sin(), height_m), dim=-1)
    target = torch.cat((rand(batch, views, 2, lo=-0.1, hi=0.1), rand(batch, views, 1, hi=0.15)), -1)
    world_from = _look_at(eye, target)  # (B, S, 3, 4) camera-from-scene
    focal = 0.5 * width / math.tan(math.radians(30.0))  # 60 degree horizontal field of view
    k = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    intrinsics = k.expand(batch, views, 3, 3).clone()

    # Rays through pixel centres, in scene coordinates (direction scaled so camera z = 1).
    jj, ii = torch.meshgrid(torch.arange(width) + 0.5, torch.arange(height) + 0.5, indexing="xy")
    pix = torch.stack((jj, ii, torch.ones_like(jj)), dim=-1).reshape(-1, 3)  # (HW, 3)
    dirs_cam = pix @ torch.linalg.inv(k).T  # (HW, 3), z = 1
    rot, trans = world_from[..., :3], world_from[..., 3]
    dirs = dirs_cam @ rot  # (B, S, HW, 3): R^T d for each row d
    origin = -(rot.transpose(-1, -2) @ trans[..., None])[..., 0][:, :, None]  # (B, S, 1, 3)

    inf = torch.full(dirs.shape[:-1], math.inf)
    t_hit, color = inf.clone(), torch.empty(*dirs.shape[:-1], 3)
    color[:] = torch.tensor(_SKY)
    light = torch.nn.functional.normalize(torch.tensor([0.4, 0.3, 1.0]), dim=0)

    # Ground plane z = 0 with a checker of random colours.
    t_ground = torch.where(dirs[..., 2] < -1e-6, -origin[..., 2] / dirs[..., 2], inf)
    hit = origin + t_ground.clamp(max=1e6)[..., None] * dirs
    # A finite table top (2 m x 2 m): beyond it the rays see the background, so depth stays
    # bounded and the scale of every scene is similar.
    on_table = (hit[..., 0].abs() < 1.0) & (hit[..., 1].abs() < 1.0)
    t_ground = torch.where(on_table, t_ground, inf)
    c1, c2 = rand(batch, 1, 1, 3, lo=0.2, hi=0.9), rand(batch, 1, 1, 3, lo=0.2, hi=0.9)
    check = _checker(hit[..., 0], hit[..., 1], rand(batch, 1, 1, lo=0.08, hi=0.2))[..., None]
    ground_color = (check * c1 + (1 - check) * c2) * (0.4 + 0.6 * light[2])  # (B, S, HW, 3)
    better = t_ground < t_hit
    t_hit = torch.where(better, t_ground, t_hit)
    color = torch.where(better[..., None], ground_color, color)

    # Boxes standing on the ground, yawed about z.
    for _ in range(num_boxes):
        half = torch.cat((rand(batch, 2, lo=0.04, hi=0.15), rand(batch, 1, lo=0.04, hi=0.2)), -1)
        centre = torch.cat((rand(batch, 2, lo=-0.35, hi=0.35), half[:, 2:]), -1)
        yaw = rand(batch, hi=math.pi)
        cy, sy = yaw.cos()[:, None, None], yaw.sin()[:, None, None]  # (B, 1, 1)

        def to_local(v: Tensor, cy: Tensor = cy, sy: Tensor = sy) -> Tensor:
            # R_z(yaw)^T v, written out: the boxes only turn about the vertical axis.
            x, y = v[..., 0], v[..., 1]
            return torch.stack((cy * x + sy * y, -sy * x + cy * y, v[..., 2]), dim=-1)

        o_local = to_local(origin - centre[:, None, None])  # (B, S, 1, 3)
        d_local = to_local(dirs)  # (B, S, HW, 3)
        safe = torch.where(d_local.abs() < 1e-9, torch.full_like(d_local, 1e-9), d_local)
        h = half[:, None, None]
        t1, t2 = (-h - o_local) / safe, (h - o_local) / safe
        t_near, axis = torch.minimum(t1, t2).max(dim=-1)
        t_far = torch.maximum(t1, t2).min(dim=-1).values
        ok = (t_far >= t_near) & (t_near > 1e-4)
        t_box = torch.where(ok, t_near, inf)
        local = o_local + t_box.clamp(max=1e6)[..., None] * d_local
        normal_local = torch.nn.functional.one_hot(axis, 3).to(local.dtype) * torch.sign(
            local.gather(-1, axis[..., None])
        )
        nx, ny = normal_local[..., 0], normal_local[..., 1]
        normal = torch.stack((cy * nx - sy * ny, sy * nx + cy * ny, normal_local[..., 2]), -1)
        shade = 0.35 + 0.65 * (normal @ light).clamp(min=0.0)
        # Stripes across the face so that matching points have texture to match.
        other = local.sum(-1) - local.gather(-1, axis[..., None])[..., 0]
        stripe = 0.75 + 0.25 * torch.cos(other * rand(batch, 1, 1, lo=40.0, hi=90.0))
        box_color = rand(batch, 1, 1, 3, lo=0.1, hi=1.0) * (shade * stripe)[..., None]
        better = t_box < t_hit
        t_hit = torch.where(better, t_box, t_hit)
        color = torch.where(better[..., None], box_color, color)

    valid_flat = torch.isfinite(t_hit)
    t_safe = torch.where(valid_flat, t_hit, torch.zeros_like(t_hit))
    scene_points = origin + t_safe[..., None] * dirs  # (B, S, HW, 3)
    # Depth along the optical axis equals t because the ray direction has camera z = 1.
    depth = t_safe.reshape(batch, views, height, width)
    valid = valid_flat.reshape(batch, views, height, width)
    images = color.clamp(0, 1).reshape(batch, views, height, width, 3).permute(0, 1, 4, 2, 3)

    # Re-express everything in camera 0's frame.
    r0, t0 = rot[:, :1], trans[:, :1]  # (B, 1, 3, 3), (B, 1, 3)
    points0 = (scene_points @ r0.transpose(-1, -2) + t0[:, :, None]) * valid_flat[..., None]
    rel_rot = rot @ r0.transpose(-1, -2)
    rel_trans = trans - (rel_rot @ t0[..., None])[..., 0]
    extrinsics = torch.cat((rel_rot, rel_trans[..., None]), dim=-1)

    # Tracks: frame-0 pixels that see a surface, projected into every frame.
    weights = valid_flat[:, 0].to(torch.float32) + 1e-12
    idx = torch.multinomial(weights, num_tracks, replacement=False, generator=gen)  # (B, N)
    query = pix[idx][..., :2]  # (B, N, 2)
    anchor = points0[:, 0].gather(1, idx[..., None].expand(-1, -1, 3))  # (B, N, 3)
    cam = anchor[:, None] @ rel_rot.transpose(-1, -2) + rel_trans[:, :, None]  # (B, S, N, 3)
    z = cam[..., 2]
    proj = cam @ intrinsics.transpose(-1, -2)
    uv = proj[..., :2] / z.clamp(min=1e-6)[..., None]
    inside = (z > 1e-3) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0)
    inside &= uv[..., 1] < height
    col = uv[..., 0].floor().clamp(0, width - 1).long()
    row = uv[..., 1].floor().clamp(0, height - 1).long()
    seen = depth.reshape(batch, views, -1).gather(2, row * width + col)
    query_valid = valid_flat[:, 0].gather(1, idx)  # (B, N); False only if the view is mostly sky
    visible = inside & ((seen - z).abs() < 0.02 * z + 0.01) & query_valid[:, None]
    tracks = torch.where(inside[..., None], uv, torch.zeros_like(uv))
    tracks[:, 0] = query
    visible[:, 0] = query_valid
    return GeometryBatch(
        images=images.contiguous(),
        depth=depth,
        world_points=points0.reshape(batch, views, height, width, 3),
        valid=valid,
        extrinsics=extrinsics,
        intrinsics=intrinsics,
        query_points=query,
        tracks=tracks,
        track_visible=visible,
    )
