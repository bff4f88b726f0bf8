"""VGGT-compatible point tracker: the iterative refiner of VGGT's track head.

Given query points in the first frame and dense track features for every frame (from the track
head's DPT feature extractor), the tracker starts every frame's estimate at the query location and
refines it ``iters`` times. Each refinement looks up a multi-scale local correlation around the
current estimate, embeds the motion so far, and lets a transformer that alternates attention over
time (per track) and over tracks (through a small set of learned "virtual" tracks) predict a
position update and a feature update.

The module tree and parameter names follow the official implementation, so
``Tracker.state_dict()`` has exactly the keys of ``track_head.tracker.*`` in the VGGT checkpoint
(with that prefix removed), including the upstream spelling ``virual_tracks``.

Conventions: B batch, S frames, N query points, C = ``latent_dim``, H x W the feature-map size
(half the image size for VGGT), D = 3C + 4 the transformer input width, Dh = ``hidden_size``.
Coordinates are pixel (x, y); inside the tracker they are in feature-map pixels (image / stride).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the universal torch alias)
from torch import Tensor, nn

from lifd.errors import (
    ConfigError,
    InvalidDtypeError,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
)

__all__ = ["Tracker"]

# The flow embedding ends with the raw flow (feature-map pixels) divided by this constant. It is a
# fixed number (VGGT's 518 px training resolution), not the size of the current image: on the
# tiny reference case (84 x 126 images, 42 x 63 feature maps) 518 reproduces `track` bit for bit,
# while 126, 84 or 63 leave 4-8e-6 errors. That case moves its points by well under a pixel, so
# the term is small there; on real motion the difference grows with the flow.
_FLOW_SCALE = 518.0

# Frequency scales of the two sin/cos embeddings (flow: CoTracker style; query position: the
# MAE-style 2-D table over the feature-map grid, whose cells are integer feature-map pixels).
_FLOW_FREQ = 1000.0
_POS_BASE = 10000.0


class _Mlp(nn.Module):
    """Two-layer perceptron with exact GELU: ``fc2(gelu(fc1(x)))``.

    Args:
        dim_in: Input width.
        dim_hidden: Hidden width.
        dim_out: Output width.
    """

    def __init__(self, dim_in: int, dim_hidden: int, dim_out: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim_in, dim_hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(dim_hidden, dim_out)

    def forward(self, x: Tensor) -> Tensor:
        """Apply the MLP.

        Args:
            x: (..., dim_in).

        Returns:
            (..., dim_out).
        """
        out: Tensor = self.fc2(self.act(self.fc1(x)))
        return out


class _SelfAttnBlock(nn.Module):
    """Self-attention block whose residuals are added to the *normalised* input.

    Unlike a standard pre-norm block, ``norm1`` replaces x before the residual sum:
    ``y = norm1(x); y = y + attn(y); y = y + mlp(norm2(y))``. That is how the upstream weights
    were trained, so the usual form would not reproduce them.

    Args:
        dim: Token width.
        num_heads: Attention heads (``dim`` must divide evenly).
        mlp_ratio: Hidden width of the MLP relative to ``dim``.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: Tensor) -> Tensor:
        """Attend within each sequence.

        Args:
            x: (M, L, dim) tokens, M independent sequences of length L.

        Returns:
            (M, L, dim).
        """
        x = self.norm1(x)
        attended, _ = self.attn(x, x, x, need_weights=False)
        x = x + attended
        out: Tensor = x + self.mlp(self.norm2(x))
        return out


class _CrossAttnBlock(nn.Module):
    """Cross-attention block (queries x, keys/values context), residuals on the normalised x.

    Args:
        dim: Token width of both x and the context.
        num_heads: Attention heads.
        mlp_ratio: Hidden width of the MLP relative to ``dim``.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        """Let x attend to the context.

        Args:
            x: (M, Lq, dim) queries.
            context: (M, Lk, dim) keys and values.

        Returns:
            (M, Lq, dim).
        """
        x = self.norm1(x)
        context = self.norm_context(context)
        attended, _ = self.cross_attn(x, context, context, need_weights=False)
        x = x + attended
        out: Tensor = x + self.mlp(self.norm2(x))
        return out


class _UpdateFormer(nn.Module):
    """Transformer that predicts per-track, per-frame updates (upstream EfficientUpdateFormer).

    Each round runs time attention along every track (points and virtual tracks alike), then
    exchanges information across tracks frame by frame through the virtual tracks only
    (virtual <- points, virtual <-> virtual, points <- virtual), which keeps the cost linear in N.

    Args:
        dim_in: Input token width D.
        hidden_size: Working width Dh.
        dim_out: Output width (2 + C: position delta, feature delta).
        num_heads: Attention heads in every block.
        depth: Number of rounds.
        num_virtual_tracks: Learned tracks that carry information between points.
    """

    def __init__(
        self,
        *,
        dim_in: int,
        hidden_size: int,
        dim_out: int,
        num_heads: int,
        depth: int,
        num_virtual_tracks: int,
    ) -> None:
        super().__init__()
        self.num_virtual_tracks = num_virtual_tracks
        # Upstream spelling; the checkpoint key is `updateformer.virual_tracks`.
        self.virual_tracks = nn.Parameter(torch.empty(1, num_virtual_tracks, 1, hidden_size))
        self.input_norm = nn.LayerNorm(dim_in)
        self.input_transform = nn.Linear(dim_in, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size)
        self.flow_head = nn.Linear(hidden_size, dim_out)
        self.time_blocks = nn.ModuleList(
            _SelfAttnBlock(hidden_size, num_heads) for _ in range(depth)
        )
        self.space_virtual_blocks = nn.ModuleList(
            _SelfAttnBlock(hidden_size, num_heads) for _ in range(depth)
        )
        self.space_point2virtual_blocks = nn.ModuleList(
            _CrossAttnBlock(hidden_size, num_heads) for _ in range(depth)
        )
        self.space_virtual2point_blocks = nn.ModuleList(
            _CrossAttnBlock(hidden_size, num_heads) for _ in range(depth)
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform linear weights, zero biases, unit-normal virtual tracks.

        The flow head starts near zero (std 1e-3) so an untrained tracker leaves the estimates
        almost where they are instead of throwing them across the image.
        """
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.flow_head.weight, std=1e-3)
        nn.init.normal_(self.virual_tracks)

    def forward(self, x: Tensor) -> Tensor:
        """Predict updates for every track and frame.

        Args:
            x: (B, N, S, D) input tokens.

        Returns:
            (B, N, S, dim_out).
        """
        b, n, s, _ = x.shape
        v = self.num_virtual_tracks
        init_tokens = self.input_transform(self.input_norm(x))  # (B, N, S, Dh)
        virtual = self.virual_tracks.expand(b, v, s, -1)  # (B, V, S, Dh)
        tokens = torch.cat([init_tokens, virtual], dim=1)  # (B, N+V, S, Dh)
        dh = tokens.shape[-1]
        for time_block, v2p, virt, p2v in zip(
            self.time_blocks,
            self.space_virtual2point_blocks,
            self.space_virtual_blocks,
            self.space_point2virtual_blocks,
            strict=True,
        ):
            # Time attention: one sequence per track.
            tokens = time_block(tokens.reshape(b * (n + v), s, dh)).reshape(b, n + v, s, dh)
            # Space attention: one set of tracks per frame.
            space = tokens.transpose(1, 2).reshape(b * s, n + v, dh)  # (B*S, N+V, Dh)
            points, virtual_s = space[:, :n], space[:, n:]
            virtual_s = v2p(virtual_s, points)
            virtual_s = virt(virtual_s)
            points = p2v(points, virtual_s)
            space = torch.cat([points, virtual_s], dim=1)
            tokens = space.reshape(b, s, n + v, dh).transpose(1, 2)  # (B, N+V, S, Dh)
        tokens = tokens[:, :n] + init_tokens  # (B, N, S, Dh)
        out: Tensor = self.flow_head(self.output_norm(tokens))
        return out


def _sample_border(fmap: Tensor, points: Tensor) -> Tensor:
    """Bilinear lookup of a feature map at pixel positions, clamped at the border.

    Args:
        fmap: (B, C, H, W).
        points: (B, N, 2) pixel (x, y); pixel centres at integers (align_corners=True).

    Returns:
        (B, N, C).
    """
    grid = _normalise(points, fmap.shape[-2], fmap.shape[-1]).unsqueeze(2)  # (B, N, 1, 2)
    sampled = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return sampled.squeeze(-1).transpose(1, 2)  # (B, C, N, 1) -> (B, N, C)


def _normalise(points: Tensor, height: int, width: int) -> Tensor:
    """Map pixel (x, y) to grid_sample's [-1, 1] range for align_corners=True.

    A one-pixel axis uses a unit denominator (as upstream does) so it stays finite.

    Args:
        points: (..., 2) pixel (x, y).
        height: Map height H.
        width: Map width W.

    Returns:
        (..., 2) normalised (x, y).
    """
    scale = points.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return points * scale - 1.0


def _flow_embedding(flow: Tensor, dim: int) -> Tensor:
    """Sin/cos embedding of a 2-D flow, ``dim`` channels per axis, sin and cos interleaved.

    Args:
        flow: (..., 2) flow (x, y) in feature-map pixels.
        dim: Channels per axis (even).

    Returns:
        (..., 2 * dim): [x channels | y channels]; channel 2k is sin, 2k+1 is cos of
        ``flow * 2k * 1000 / dim``.
    """
    freqs = torch.arange(0, dim, 2, device=flow.device, dtype=flow.dtype) * (_FLOW_FREQ / dim)
    angles = flow.unsqueeze(-1) * freqs  # (..., 2, dim/2)
    # stack(..., -1) then flatten interleaves sin and cos: [sin0, cos0, sin1, cos1, ...].
    emb = torch.stack([angles.sin(), angles.cos()], dim=-1)  # (..., 2, dim/2, 2)
    return emb.flatten(-3)


def _axis_table(length: int, dim: int, device: torch.device) -> Tensor:
    """1-D sin/cos table over integer positions 0..length-1.

    Args:
        length: Number of positions.
        dim: Channels (divisible by 2): [sin | cos] of ``pos * 10000**(-i/(dim/2))``.
        device: Where to build it.

    Returns:
        (length, dim) float32.
    """
    # Built in float64 and rounded once, like the upstream table.
    half = dim // 2
    omega = _POS_BASE ** (-torch.arange(half, device=device, dtype=torch.float64) / half)
    angles = torch.arange(length, device=device, dtype=torch.float64).unsqueeze(1) * omega
    return torch.cat([angles.sin(), angles.cos()], dim=1).to(torch.float32)


def _lerp_border(table: Tensor, pos: Tensor) -> Tensor:
    """Linear interpolation of a 1-D table at fractional positions, clamped at the ends.

    Args:
        table: (L, K).
        pos: (...) fractional indices.

    Returns:
        (..., K).
    """
    last = table.shape[0] - 1
    pos = pos.clamp(0.0, float(last))
    lo = pos.floor().clamp(max=max(last - 1, 0))
    frac = (pos - lo).unsqueeze(-1)
    lo_idx = lo.long()
    hi_idx = (lo_idx + 1).clamp(max=last)
    out: Tensor = table[lo_idx] * (1.0 - frac) + table[hi_idx] * frac
    return out


class Tracker(nn.Module):
    """VGGT's point tracker (upstream BaseTrackerPredictor), state_dict compatible.

    Args:
        latent_dim: Track-feature width C (128 for VGGT-1B); divisible by 4.
        hidden_size: Transformer width Dh (384 for VGGT-1B).
        corr_levels: Levels of the correlation pyramid (7 for VGGT-1B).
        corr_radius: Correlation window radius r; the window is (2r+1)^2 (4 for VGGT-1B).
        stride: Image pixels per feature-map pixel.
        num_heads: Attention heads in the update transformer.
        depth: Rounds of time + space attention in the update transformer.
        num_virtual_tracks: Learned tracks used for attention across tracks.
        predict_conf: Whether to build the confidence head (``conf_predictor``).
    """

    _window: Tensor  # ((2r+1)^2, 2) window offsets, a non-persistent buffer

    def __init__(
        self,
        *,
        latent_dim: int,
        hidden_size: int,
        corr_levels: int,
        corr_radius: int,
        stride: int = 2,
        num_heads: int = 8,
        depth: int = 6,
        num_virtual_tracks: int = 64,
        predict_conf: bool = True,
    ) -> None:
        """Build the modules (arguments as documented on the class).

        Raises:
            ConfigError: Sizes the architecture cannot be built with.
        """
        super().__init__()
        _check_config(
            latent_dim=latent_dim,
            hidden_size=hidden_size,
            corr_levels=corr_levels,
            corr_radius=corr_radius,
            stride=stride,
            num_heads=num_heads,
            depth=depth,
            num_virtual_tracks=num_virtual_tracks,
        )
        self.latent_dim = latent_dim
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.stride = stride
        self.predict_conf = predict_conf
        window = 2 * corr_radius + 1
        # Transformer input: flow embedding (C + 4), correlation embedding (C), track feature (C).
        self.transformer_dim = 3 * latent_dim + 4

        # Registration order follows the upstream state_dict order.
        self.query_ref_token = nn.Parameter(torch.empty(1, 2, self.transformer_dim))
        self.corr_mlp = _Mlp(corr_levels * window * window, hidden_size, latent_dim)
        self.updateformer = _UpdateFormer(
            dim_in=self.transformer_dim,
            hidden_size=hidden_size,
            dim_out=latent_dim + 2,
            num_heads=num_heads,
            depth=depth,
            num_virtual_tracks=num_virtual_tracks,
        )
        self.fmap_norm = nn.LayerNorm(latent_dim)
        self.ffeat_norm = nn.GroupNorm(1, latent_dim)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent_dim, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(latent_dim, 1)) if predict_conf else None

        self.reset_buffers()
        nn.init.normal_(self.query_ref_token)

    def reset_buffers(self) -> None:
        """(Re)build the window-offset table (not in the checkpoint), e.g. after a meta build."""
        # Window offsets, index k = a * window + b with x offset a - r (the slow index) and
        # y offset b - r; the flattening order is part of what corr_mlp was trained on.
        device = self.query_ref_token.device
        device = torch.device("cpu") if device.type == "meta" else device
        r = self.corr_radius
        steps = torch.arange(-r, r + 1, dtype=torch.float32, device=device)
        off_x, off_y = torch.meshgrid(steps, steps, indexing="ij")
        self.register_buffer(
            "_window", torch.stack([off_x, off_y], dim=-1).reshape(-1, 2), persistent=False
        )

    def forward(
        self, query_points: Tensor, fmaps: Tensor, iters: int = 4
    ) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Track the query points through every frame.

        Args:
            query_points: (B, N, 2) pixel (x, y) in the input image (frame 0).
            fmaps: (B, S, C, H, W) track features, H x W = image size / stride.
            iters: Refinement iterations (at least 1).

        Returns:
            A tuple ``(coords, vis, conf)``: ``coords`` holds one (B, S, N, 2) estimate per
            iteration, in image pixels (frame 0 is always the query itself); ``vis`` (B, S, N)
            visibility in [0, 1]; ``conf`` (B, S, N) confidence in [0, 1], or None when the
            tracker was built with ``predict_conf=False``.

        Raises:
            ShapeError: A wrong rank, mismatched batch or channel count, or an empty axis.
            InvalidDtypeError: Inputs that are not floating point.
            NonFiniteError: NaN or inf among the query points.
            InvalidInputError: ``iters`` below 1.
        """
        self._check_inputs(query_points, fmaps, iters)
        b, n, _ = query_points.shape
        _, s, c, h, w = fmaps.shape
        query_points = query_points.to(device=fmaps.device, dtype=fmaps.dtype)

        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        pyramid = self._pyramid(fmaps)  # corr_levels x (B*S, C, H_l, W_l)

        query = query_points / self.stride  # (B, N, 2) feature-map pixels
        coords = query.unsqueeze(1).expand(b, s, n, 2)  # (B, S, N, 2)
        # Every frame's track feature starts as the query's feature in frame 0.
        feats = _sample_border(fmaps[:, 0], query).unsqueeze(1).expand(b, s, n, c)

        # Constant over iterations: query position embedding and the frame-0 / other-frame token.
        pos = self._position_embedding(query, h, w).unsqueeze(2)  # (B, N, 1, D)
        ref = torch.cat(
            [self.query_ref_token[:, :1], self.query_ref_token[:, 1:].expand(1, s - 1, -1)], dim=1
        ).unsqueeze(1)  # (1, 1, S, D)

        history: list[Tensor] = []
        for _ in range(iters):
            # Gradients do not flow through the estimate into the next lookup (RAFT style).
            coords = coords.detach()
            corr = self._correlate(pyramid, feats, coords)  # (B, S, N, L*K)
            corr_emb = self.corr_mlp(corr.transpose(1, 2))  # (B, N, S, C)
            flow = (coords - coords[:, :1]).transpose(1, 2)  # (B, N, S, 2)
            flow_scaled = flow / _FLOW_SCALE
            flow_emb = torch.cat([_flow_embedding(flow, c // 2), flow_scaled, flow_scaled], dim=-1)
            feats_t = feats.transpose(1, 2)  # (B, N, S, C)
            x = torch.cat([flow_emb, corr_emb, feats_t], dim=-1)  # (B, N, S, D)
            x = x + pos + ref

            delta = self.updateformer(x)  # (B, N, S, 2 + C)
            delta_xy, delta_feat = delta[..., :2], delta[..., 2:]
            # GroupNorm with one group on (rows, C) = per-row normalisation, per-channel affine.
            feat_update = self.ffeat_updater(self.ffeat_norm(delta_feat.reshape(-1, c)))
            feats = (feats_t + feat_update.reshape(b, n, s, c)).transpose(1, 2)  # (B, S, N, C)
            coords = coords + delta_xy.transpose(1, 2)
            # Frame 0 is the query by definition; its estimate is reset every iteration.
            coords = torch.cat([query.unsqueeze(1), coords[:, 1:]], dim=1)
            history.append(coords * self.stride)

        vis = torch.sigmoid(self.vis_predictor(feats).squeeze(-1))  # (B, S, N)
        conf = (
            torch.sigmoid(self.conf_predictor(feats).squeeze(-1))
            if self.conf_predictor is not None
            else None
        )
        return history, vis, conf

    def _pyramid(self, fmaps: Tensor) -> list[Tensor]:
        """Correlation pyramid: the maps, then successive 2x2 average pools (odd sizes floor).

        Args:
            fmaps: (B, S, C, H, W) normalised features.

        Returns:
            ``corr_levels`` tensors (B*S, C, H_l, W_l).
        """
        level = fmaps.flatten(0, 1)
        levels = [level]
        for _ in range(self.corr_levels - 1):
            level = F.avg_pool2d(level, kernel_size=2, stride=2)
            levels.append(level)
        return levels

    def _correlate(self, pyramid: list[Tensor], feats: Tensor, coords: Tensor) -> Tensor:
        """Correlation of each track feature with its window at every pyramid level.

        Upstream builds the full (H x W) correlation volume and samples it. Bilinear sampling is
        linear and zero padding contributes zeros either way, so sampling the feature map at the
        window positions first and taking the dot product after gives the same values without
        the O(N * H * W) volume.

        Args:
            pyramid: ``corr_levels`` tensors (B*S, C, H_l, W_l).
            feats: (B, S, N, C) current track features.
            coords: (B, S, N, 2) current estimates in feature-map pixels.

        Returns:
            (B, S, N, corr_levels * (2r+1)^2), level-major, window index as in ``_window``.
        """
        b, s, n, c = feats.shape
        targets = feats.reshape(b * s, n, c)
        window = self._window.to(coords.dtype)  # (K, 2)
        out = []
        for lvl, fmap in enumerate(pyramid):
            centres = coords.reshape(b * s, n, 1, 2) / (2**lvl)
            points = centres + window  # (B*S, N, K, 2)
            grid = _normalise(points, fmap.shape[-2], fmap.shape[-1])
            sampled = F.grid_sample(
                fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=True
            )  # (B*S, C, N, K)
            out.append(torch.einsum("zcnk,znc->znk", sampled, targets))
        corr = torch.cat(out, dim=-1) / math.sqrt(c)
        return corr.reshape(b, s, n, -1)

    def _position_embedding(self, query: Tensor, height: int, width: int) -> Tensor:
        """Fixed 2-D sin/cos embedding of the query location (D channels).

        Upstream tabulates the embedding on the H x W integer grid of the feature map and samples
        it bilinearly (border padding). The x half depends only on x and the y half only on y, so
        that equals linear interpolation of two 1-D tables, which is what this computes.

        Args:
            query: (B, N, 2) query (x, y) in feature-map pixels.
            height: Feature-map height H.
            width: Feature-map width W.

        Returns:
            (B, N, D): [x half | y half], each [sin | cos].
        """
        half = self.transformer_dim // 2
        table_x = _axis_table(width, half, query.device)
        table_y = _axis_table(height, half, query.device)
        emb = torch.cat(
            [_lerp_border(table_x, query[..., 0]), _lerp_border(table_y, query[..., 1])], dim=-1
        )
        return emb.to(query.dtype)

    def _check_inputs(self, query_points: Tensor, fmaps: Tensor, iters: int) -> None:
        """Validate shapes, dtypes and values before any torch op can fail obscurely."""
        _require_tensor("query_points", query_points)
        _require_tensor("fmaps", fmaps)
        if query_points.ndim != 3 or query_points.shape[-1] != 2:
            raise ShapeError(
                f"query_points must be (B, N, 2), got shape {tuple(query_points.shape)}"
            )
        if fmaps.ndim != 5:
            raise ShapeError(f"fmaps must be (B, S, C, H, W), got shape {tuple(fmaps.shape)}")
        if fmaps.shape[2] != self.latent_dim:
            raise ShapeError(
                f"fmaps must have C = latent_dim = {self.latent_dim} channels (dim 2), "
                f"got shape {tuple(fmaps.shape)}"
            )
        if query_points.shape[0] != fmaps.shape[0]:
            raise ShapeError(
                f"query_points batch {query_points.shape[0]} does not match "
                f"fmaps batch {fmaps.shape[0]}"
            )
        if 0 in query_points.shape or 0 in fmaps.shape:
            raise ShapeError(
                f"query_points {tuple(query_points.shape)} and fmaps {tuple(fmaps.shape)} "
                "must have no empty axis"
            )
        if not fmaps.is_floating_point() or not query_points.is_floating_point():
            raise InvalidDtypeError(
                f"query_points and fmaps must be floating point, got "
                f"{query_points.dtype} and {fmaps.dtype}"
            )
        if not bool(torch.isfinite(query_points).all()):
            raise NonFiniteError("query_points contains NaN or inf")
        if iters < 1:
            raise InvalidInputError(f"iters must be at least 1, got {iters}")


def _require_tensor(name: str, value: object) -> None:
    """Raise InvalidDtypeError naming the argument when ``value`` is not a torch tensor."""
    if not isinstance(value, Tensor):
        raise InvalidDtypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")


def _check_config(**sizes: int) -> None:
    """Reject sizes the architecture cannot be built with.

    Args:
        **sizes: The integer constructor arguments of :class:`Tracker`, by name.

    Raises:
        ConfigError: A size below its minimum or a width that does not split as required.
    """
    for name, value in sizes.items():
        least = 0 if name == "corr_radius" else 1  # radius 0 is a 1 x 1 window
        if value < least:
            raise ConfigError(f"{name} must be at least {least}, got {value}")
    if sizes["latent_dim"] % 4:
        # C/2 flow channels per axis come in sin/cos pairs, and D = 3C + 4 splits into 4 parts.
        raise ConfigError(f"latent_dim must be divisible by 4, got {sizes['latent_dim']}")
    if sizes["hidden_size"] % sizes["num_heads"]:
        raise ConfigError(
            f"hidden_size ({sizes['hidden_size']}) must be divisible by "
            f"num_heads ({sizes['num_heads']})"
        )
