"""VGGT's camera head: iterative refinement of a 9-d pose encoding per frame.

The encoding is ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]`` (camera-from-world,
OpenCV axes, scalar-last quaternion, field of view in radians); see :mod:`lifd.look.geometry`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lifd.layers.attention import Block, Mlp

__all__ = ["POSE_DIM", "CameraHead"]

POSE_DIM = 9


class CameraHead(nn.Module):
    """Camera head over the camera token of the last aggregator layer.

    Every iteration embeds the previous (detached) estimate, modulates the normalised camera
    tokens with it (adaptive LayerNorm: shift, scale, gate), runs a trunk of attention blocks
    across the frames of each sequence, and adds a predicted delta to the estimate.

    Args:
        dim_in: token width 2C of the aggregator output.
        trunk_depth: trunk blocks (VGGT-1B: 4).
        num_heads: trunk attention heads.
        mlp_ratio: trunk MLP width multiple.
        init_values: LayerScale init of the trunk.
    """

    def __init__(
        self,
        *,
        dim_in: int,
        trunk_depth: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
    ) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            *(
                Block(dim_in, num_heads, mlp_ratio=mlp_ratio, init_values=init_values)
                for _ in range(trunk_depth)
            )
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_DIM))
        self.embed_pose = nn.Linear(POSE_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, eps=1e-6, elementwise_affine=False)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_DIM)

    def forward(self, layers: list[Tensor], iters: int = 4) -> list[Tensor]:
        """Estimate the camera of every frame.

        Args:
            layers: aggregator outputs, each (B, S, P, 2C); only the last is read.
            iters: refinement iterations (VGGT: 4).

        Returns:
            ``iters`` pose encodings, each (B, S, 9); the last is the final estimate. The
            field-of-view entries pass through a ReLU, translation and quaternion are linear.
        """
        tokens = self.token_norm(layers[-1][:, :, 0])  # (B, S, 2C): the camera token
        b, s, _ = tokens.shape
        raw: Tensor | None = None
        emitted = []
        for _ in range(iters):
            prev = self.empty_pose_tokens.expand(b, s, -1) if raw is None else raw.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(prev)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))  # (B, S, 9)
            raw = delta if raw is None else raw + delta
            emitted.append(torch.cat((raw[..., :7], F.relu(raw[..., 7:])), dim=-1))
        return emitted
