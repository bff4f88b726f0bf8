"""Geometry metrics of the Look encoder on held-out multi-view batches, as VGGT reports them.

- **Depth**: AbsRel (mean ``|d_hat - d| / d`` over valid pixels) and delta<1.25 (the share of
  valid pixels with ``max(d_hat / d, d / d_hat) < 1.25``), metric depth, no scale alignment
  (the scenes are metric and the model predicts metric depth).
- **Point maps**: the median Euclidean error of the predicted points over valid pixels, in the
  scene's units (metres), in the anchor camera's frame.
- **Cameras**: over every ordered pair ``i < j`` of a scene's frames, the relative rotation
  error (geodesic angle of ``R_j R_i^T``, degrees) and the relative translation error (the
  angle between the predicted and true directions of ``t_ij``, degrees: the direction only,
  as VGGT's RTA); their medians, and AUC@30: the mean over thresholds 1..30 degrees of the
  share of pairs whose ``max(rotation, translation)`` error is under the threshold (VGGT's
  pose AUC).
- **Tracks**: the mean pixel error of the final tracks on visible points of frames 1..S-1
  (frame 0 holds the queries themselves).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from lifd.look.geometry import pose_encoding_to_extrinsics_intrinsics, rotation_angle_deg
from lifd.look.synthetic import GeometryBatch
from lifd.look.vggt import GeometryOutput

__all__ = ["GEOMETRY_METRICS", "geometry_metrics", "relative_pose_errors"]

GEOMETRY_METRICS: tuple[str, ...] = (
    "depth_abs_rel",
    "depth_delta_1_25",
    "pmap_median_error",
    "rotation_median_deg",
    "translation_median_deg",
    "pose_auc_30",
    "track_error_px",
)
"""The keys :func:`geometry_metrics` returns (those whose heads ran)."""


def _direction_angle_deg(a: Tensor, b: Tensor) -> Tensor:
    """Angle in degrees between vectors (..., 3); 0 when both are zero."""
    cross = torch.linalg.vector_norm(torch.linalg.cross(a, b), dim=-1)
    dot = (a * b).sum(-1)
    return torch.atan2(cross, dot) * (180.0 / math.pi)


def relative_pose_errors(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Relative rotation and translation-direction errors of every ordered frame pair.

    Args:
        pred: (B, S, 3, 4) camera-from-world extrinsics, predicted.
        target: (B, S, 3, 4) the ground truth.

    Returns:
        ``(rotation, translation)``: each (B * S * (S - 1) / 2,) degrees.
    """
    s = pred.shape[1]
    i, j = torch.triu_indices(s, s, offset=1)

    def relative(e: Tensor) -> tuple[Tensor, Tensor]:
        r, t = e[..., :3], e[..., 3]
        r_ij = r[:, j] @ r[:, i].transpose(-1, -2)  # (B, P, 3, 3)
        t_ij = t[:, j] - (r_ij @ t[:, i, :, None])[..., 0]  # (B, P, 3)
        return r_ij, t_ij

    r_pred, t_pred = relative(pred.double())
    r_true, t_true = relative(target.double())
    rotation = rotation_angle_deg(r_pred, r_true).reshape(-1)
    translation = _direction_angle_deg(t_pred, t_true).reshape(-1)
    return rotation.float(), translation.float()


def geometry_metrics(out: GeometryOutput, batch: GeometryBatch) -> dict[str, float]:
    """VGGT-style geometry metrics of one forward pass against its batch's ground truth.

    Args:
        out: the encoder's output on ``batch.images`` (and ``batch.query_points``).
        batch: (B, S, ...) ground truth (:class:`GeometryBatch`).

    Returns:
        The :data:`GEOMETRY_METRICS` of the heads that ran (see the module docstring).
    """
    metrics: dict[str, float] = {}
    valid = batch.valid
    if out.depth is not None and bool(valid.any()):
        pred, true = out.depth[..., 0].float()[valid], batch.depth[valid]
        metrics["depth_abs_rel"] = float(((pred - true).abs() / true.clamp(min=1e-6)).mean())
        ratio = torch.maximum(pred / true.clamp(min=1e-6), true / pred.clamp(min=1e-6))
        metrics["depth_delta_1_25"] = float((ratio < 1.25).float().mean())
    if out.world_points is not None and bool(valid.any()):
        err = torch.linalg.vector_norm(out.world_points.float() - batch.world_points, dim=-1)
        metrics["pmap_median_error"] = float(err[valid].median())
    if out.pose_enc is not None and batch.images.shape[1] > 1:
        pred_e, _ = pose_encoding_to_extrinsics_intrinsics(
            out.pose_enc.float(), batch.images.shape[-2:]
        )
        rot, trans = relative_pose_errors(pred_e, batch.extrinsics)
        metrics["rotation_median_deg"] = float(rot.median())
        metrics["translation_median_deg"] = float(trans.median())
        worst = torch.maximum(rot, trans)
        thresholds = torch.arange(1, 31, dtype=worst.dtype)
        metrics["pose_auc_30"] = float((worst[None] < thresholds[:, None]).float().mean())
    if out.track_list is not None:
        visible = batch.track_visible[:, 1:]
        if bool(visible.any()):
            err = torch.linalg.vector_norm(out.track_list[-1].float() - batch.tracks, dim=-1)
            metrics["track_error_px"] = float(err[:, 1:][visible].mean())
    return metrics
