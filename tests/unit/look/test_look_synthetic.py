"""Procedural multi-view scenes: their ground truth must be exact for stage 1 to learn."""

from __future__ import annotations

import pytest
import torch

from lifd.errors import InvalidInputError
from lifd.look.geometry import pose_encoding_to_extrinsics_intrinsics
from lifd.look.synthetic import synthetic_scenes

B, S, H, W = 2, 3, 42, 56


@pytest.fixture(scope="module")
def batch():
    return synthetic_scenes(B, S, (H, W), num_tracks=12, seed=7)


def test_shapes_and_ranges(batch):
    assert batch.images.shape == (B, S, 3, H, W)
    assert batch.depth.shape == batch.valid.shape == (B, S, H, W)
    assert batch.world_points.shape == (B, S, H, W, 3)
    assert batch.extrinsics.shape == (B, S, 3, 4)
    assert batch.tracks.shape == (B, S, 12, 2)
    assert 0.0 <= float(batch.images.min()) <= float(batch.images.max()) <= 1.0
    assert batch.valid.float().mean() > 0.3  # the table fills much of every view
    assert (batch.depth[batch.valid] > 0.1).all()
    assert (batch.depth[~batch.valid] == 0).all()


def test_first_camera_is_the_world_frame(batch):
    eye = torch.eye(3, 4).expand(B, 3, 4)
    torch.testing.assert_close(batch.extrinsics[:, 0], eye, atol=1e-5, rtol=0)


def test_world_points_project_to_their_pixel_centres_at_their_depth(batch):
    jj, ii = torch.meshgrid(torch.arange(W) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    centres = torch.stack((jj, ii), dim=-1)  # (H, W, 2)
    for s in range(S):
        rot, trans = batch.extrinsics[:, s, :, :3], batch.extrinsics[:, s, :, 3]
        cam = batch.world_points[:, s] @ rot.transpose(-1, -2)[:, None] + trans[:, None, None]
        uvw = cam @ batch.intrinsics[:, s].transpose(-1, -2)[:, None]
        uv = uvw[..., :2] / uvw[..., 2:]
        valid = batch.valid[:, s]
        torch.testing.assert_close(uv[valid], centres.expand(B, H, W, 2)[valid], atol=2e-3, rtol=0)
        torch.testing.assert_close(cam[..., 2][valid], batch.depth[:, s][valid], atol=1e-4, rtol=0)


def test_tracks_start_at_the_queries_and_visible_ones_match_the_depth_map(batch):
    torch.testing.assert_close(batch.tracks[:, 0], batch.query_points)
    assert batch.track_visible[:, 0].all()
    assert batch.track_visible[:, 1:].any()
    # A visible track lands on a pixel whose surface point is the query's surface point.
    q = batch.query_points.floor().long()
    anchor = batch.world_points[torch.arange(B)[:, None], 0, q[..., 1], q[..., 0]]  # (B, N, 3)
    for s in range(1, S):
        for b in range(B):
            for n in torch.nonzero(batch.track_visible[b, s]).flatten().tolist():
                u, v = batch.tracks[b, s, n].floor().long().tolist()
                seen = batch.world_points[b, s, v, u]
                assert float((seen - anchor[b, n]).norm()) < 0.05


def test_pose_encoding_round_trips_to_the_cameras(batch):
    ext, intr = pose_encoding_to_extrinsics_intrinsics(batch.pose_enc, (H, W))
    torch.testing.assert_close(ext, batch.extrinsics, atol=1e-4, rtol=0)
    torch.testing.assert_close(intr, batch.intrinsics, atol=1e-3, rtol=0)


def test_targets_use_the_loss_names(batch):
    t = batch.targets()
    assert set(t) == {"pose_enc", "depth", "world_points", "valid", "track", "track_visible"}
    assert t["depth"].shape == (B, S, H, W, 1)


def test_same_seed_same_scenes_other_seed_other_scenes():
    a = synthetic_scenes(1, 2, 28, seed=3)
    b = synthetic_scenes(1, 2, 28, seed=3)
    c = synthetic_scenes(1, 2, 28, seed=4)
    assert torch.equal(a.images, b.images)
    assert torch.equal(a.tracks, b.tracks)
    assert not torch.equal(a.images, c.images)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"batch": 0, "views": 2, "image_size": 28},
        {"batch": 1, "views": 0, "image_size": 28},
        {"batch": 1, "views": 2, "image_size": (0, 28)},
        {"batch": 1, "views": 2, "image_size": 28, "num_tracks": 0},
    ],
)
def test_bad_arguments_raise(kwargs):
    with pytest.raises(InvalidInputError):
        synthetic_scenes(**kwargs)
