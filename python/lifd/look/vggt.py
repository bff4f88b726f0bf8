"""GeoVGGT: our implementation of the VGGT architecture, state-dict compatible with VGGT-1B.

``GeoVGGT(config)`` has exactly the keys, shapes and dtypes of the official checkpoint for the
``paper`` preset (``aggregator``, ``camera_head``, ``depth_head``, ``point_head``,
``track_head``), so :func:`lifd.look.weights.load_vggt_weights` loads it strictly.
Shapes: B batch, S frames, H x W images (multiples of the patch size), N query points.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, fields

import torch
from torch import Tensor, nn

from lifd.config import EncoderConfig
from lifd.errors import InvalidDtypeError, NonFiniteError, ShapeError
from lifd.look.aggregator import Aggregator
from lifd.look.camera_head import CameraHead
from lifd.look.dpt import DPTHead
from lifd.look.tracker import Tracker

__all__ = ["HEADS", "GeoVGGT", "GeometryOutput", "TrackHead", "check_images"]

HEADS = ("camera", "depth", "point", "track")


class TrackHead(nn.Module):
    """VGGT's track head: a DPT feature extractor at half resolution and the point tracker.

    Args:
        config: encoder sizes (``track_*``, ``dpt_out_channels``, ``dpt_layers``).
    """

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.iters = config.track_iters
        self.feature_extractor = DPTHead(
            dim_in=2 * config.embed_dim,
            patch_size=config.patch_size,
            features=config.track_features,
            out_channels=config.dpt_out_channels,
            layers=config.dpt_layers,
            pos_embed=False,
            feature_only=True,
            down_ratio=2,
        )
        self.tracker = Tracker(
            latent_dim=config.track_features,
            hidden_size=config.track_hidden,
            corr_levels=config.track_corr_levels,
            corr_radius=config.track_corr_radius,
        )

    def forward(
        self, layers: list[Tensor], image_hw: tuple[int, int], patch_start: int, queries: Tensor
    ) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Track query points of frame 0 through every frame.

        Args:
            layers: aggregator outputs, each (B, S, P, 2C).
            image_hw: (H, W).
            patch_start: first patch token index.
            queries: (B, N, 2) pixel (x, y) positions in frame 0.

        Returns:
            (tracks per iteration, each (B, S, N, 2) pixels; visibility (B, S, N); confidence
            (B, S, N) or None).
        """
        fmaps = self.feature_extractor(layers, image_hw, patch_start)  # (B, S, F, H/2, W/2)
        tracks: tuple[list[Tensor], Tensor, Tensor | None] = self.tracker(
            queries, fmaps, iters=self.iters
        )
        return tracks


@dataclass
class GeometryOutput:
    """Everything :class:`GeoVGGT` predicts; heads that did not run leave their fields None.

    Attributes:
        layers: aggregator outputs, each (B, S, P, 2C).
        pose_enc_list: pose encodings per refinement iteration, each (B, S, 9).
        depth: (B, S, H, W, 1) metric depth along the optical axis.
        depth_conf: (B, S, H, W) depth confidence (> 1).
        world_points: (B, S, H, W, 3) points in the first camera's frame.
        world_points_conf: (B, S, H, W) point confidence (> 1).
        track_list: tracks per iteration, each (B, S, N, 2) pixels.
        vis: (B, S, N) visibility in [0, 1].
        conf: (B, S, N) track confidence in [0, 1].
    """

    layers: list[Tensor]
    pose_enc_list: list[Tensor] | None = None
    depth: Tensor | None = None
    depth_conf: Tensor | None = None
    world_points: Tensor | None = None
    world_points_conf: Tensor | None = None
    track_list: list[Tensor] | None = None
    vis: Tensor | None = None
    conf: Tensor | None = None

    @property
    def pose_enc(self) -> Tensor | None:
        """(B, S, 9) the final pose encoding."""
        return None if self.pose_enc_list is None else self.pose_enc_list[-1]

    @property
    def track(self) -> Tensor | None:
        """(B, S, N, 2) the final tracks."""
        return None if self.track_list is None else self.track_list[-1]

    def as_dict(self) -> dict[str, Tensor]:
        """The predicted tensors under VGGT's output names (pose_enc, depth, ..., track)."""
        out = {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if isinstance(getattr(self, f.name), Tensor)
        }
        if self.pose_enc is not None:
            out["pose_enc"] = self.pose_enc
        if self.track is not None:
            out["track"] = self.track
        return out


def check_images(images: Tensor, patch_size: int, name: str = "images") -> Tensor:
    """Validate an image batch and give it a frame axis.

    Args:
        images: (S, 3, H, W) or (B, S, 3, H, W) floating point in [0, 1].
        patch_size: H and W must be multiples of it.
        name: argument name for error messages.

    Returns:
        (B, S, 3, H, W), the same tensor (a view when a batch axis was added).

    Raises:
        InvalidDtypeError: not floating point.
        ShapeError: wrong rank, not 3 channels, empty, or H/W not multiples of the patch size.
        NonFiniteError: NaN or inf values.
    """
    if not isinstance(images, Tensor):
        raise InvalidDtypeError(f"{name} must be a torch.Tensor, got {type(images).__name__}")
    if not images.is_floating_point():
        raise InvalidDtypeError(f"{name} must be floating point in [0, 1], got {images.dtype}")
    if images.ndim == 4:
        images = images[None]
    if images.ndim != 5 or images.shape[2] != 3:
        raise ShapeError(
            f"{name} must be (S, 3, H, W) or (B, S, 3, H, W), got {tuple(images.shape)}"
        )
    if images.numel() == 0:
        raise ShapeError(f"{name} is empty: {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if height % patch_size or width % patch_size:
        raise ShapeError(
            f"{name} height and width must be multiples of the patch size {patch_size}, "
            f"got {height}x{width}"
        )
    if images.device.type != "meta" and not bool(torch.isfinite(images).all()):
        raise NonFiniteError(f"{name} holds NaN or inf")
    return images


class GeoVGGT(nn.Module):
    """The VGGT network: aggregator plus camera, depth, point-map and track heads.

    Args:
        config: sizes (``lifd.config.EncoderConfig``; presets tiny/base/paper).
        heads: which heads to build, a subset of :data:`HEADS` (all by default).
    """

    def __init__(self, config: EncoderConfig, heads: Collection[str] = HEADS) -> None:
        super().__init__()
        unknown = set(heads) - set(HEADS)
        if unknown:
            raise ValueError(f"unknown heads {sorted(unknown)}; valid: {', '.join(HEADS)}")
        self.config = config
        dim_in = 2 * config.embed_dim
        self.aggregator = Aggregator(
            img_size=config.pos_embed_size or config.image_size,
            patch_size=config.patch_size,
            dim=config.embed_dim,
            depth=config.depth,
            num_heads=config.num_heads,
            mlp_ratio=config.mlp_ratio,
            num_register_tokens=config.num_register_tokens,
            patch_embed_depth=config.patch_embed_depth,
        )
        self.camera_head = (
            CameraHead(
                dim_in=dim_in, trunk_depth=config.camera_trunk_depth, num_heads=config.num_heads
            )
            if "camera" in heads
            else None
        )

        def dense(output_dim: int, activation: str) -> DPTHead:
            return DPTHead(
                dim_in=dim_in,
                patch_size=config.patch_size,
                features=config.dpt_features,
                out_channels=config.dpt_out_channels,
                layers=config.dpt_layers,
                output_dim=output_dim,
                activation=activation,
            )

        self.point_head = dense(4, "inv_log") if "point" in heads else None
        self.depth_head = dense(2, "exp") if "depth" in heads else None
        self.track_head = TrackHead(config) if "track" in heads else None

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> GeometryOutput:
        """Predict cameras, depth, point maps and (with query points) tracks.

        Args:
            images: (S, 3, H, W) or (B, S, 3, H, W) in [0, 1]; frame 0 defines the world frame.
            query_points: (N, 2) or (B, N, 2) pixel (x, y) positions in frame 0 to track.

        Returns:
            A :class:`GeometryOutput`; fields of heads not built (or tracks without queries)
            are None.
        """
        images = check_images(images, self.config.patch_size)
        b = images.shape[0]
        queries = None
        if self.track_head is not None and query_points is not None:
            queries = _check_queries(query_points, b, images.dtype)
        hw = (images.shape[-2], images.shape[-1])
        layers = self.aggregator(images)
        start = self.aggregator.patch_start_idx
        out = GeometryOutput(layers=layers)
        if self.camera_head is not None:
            out.pose_enc_list = self.camera_head(layers)
        if self.depth_head is not None:
            pred = self.depth_head(layers, hw, start)  # (B, S, H, W, 2)
            out.depth, out.depth_conf = pred[..., :1], pred[..., 1]
        if self.point_head is not None:
            pred = self.point_head(layers, hw, start)  # (B, S, H, W, 4)
            out.world_points, out.world_points_conf = pred[..., :3], pred[..., 3]
        if self.track_head is not None and queries is not None:
            out.track_list, out.vis, out.conf = self.track_head(layers, hw, start, queries)
        return out


def _check_queries(query_points: Tensor, batch: int, dtype: torch.dtype) -> Tensor:
    """(N, 2) or (B, N, 2) finite pixel positions -> (B, N, 2)."""
    if query_points.ndim == 2:
        query_points = query_points[None].expand(batch, -1, -1)
    if query_points.ndim != 3 or query_points.shape[-1] != 2 or query_points.shape[0] != batch:
        raise ShapeError(
            f"query_points must be (N, 2) or (B={batch}, N, 2), got {tuple(query_points.shape)}"
        )
    if query_points.shape[1] == 0:
        raise ShapeError("query_points is empty: pass at least one point or None")
    if not bool(torch.isfinite(query_points).all()):
        raise NonFiniteError("query_points holds NaN or inf")
    return query_points.to(dtype)
