"""The Look teacher A_phi: learned queries over anchor-containing view subsets (eq. 1-2, 12-13).

It is trained by symmetric self-distillation against an EMA target.

Shapes: B scenes, V views (anchor first), N LST tokens per view, d token width, M queries.

Our readings, where the paper leaves room (docs/design.md §2):

- Aggregation blocks are exactly eq. 12: pre-norm cross-attention from the queries to the
  encoded views, then pre-norm self-attention among the queries, each with a residual; no
  feed-forward layer.
- The view tokens get a learned *view-type* embedding, one vector for the anchor and one for the
  support views, so that the queries can tell the shared anchor (the "common visual reference")
  from support views; the tokens of one subset are concatenated into one key/value sequence.
- The *keys* (not the values) of the cross-attention also get a fixed sine-cosine code of each
  token's patch position in its view (:func:`patch_position_code`, scaled by
  ``key_position_scale``). VGGT-style tokens carry position only through RoPE inside the encoder,
  so without it a query's attention over the K x N view tokens starts close to uniform and its
  output is a global average in which one object's few patches vanish under the whole image's
  lighting; without the code, probes of S* found no more of the block's position than the mean
  (docs/experiments.md).
  Values stay position-free, so the tokens' content is the views' content.
- ``D`` is the mean over the M token pairs of ``1 - cos``; the loss is
  ``D(h(S_online(C_A)), sg S_target(C_B)) + D(h(S_online(C_B)), sg S_target(C_A))``.
- EMA ``phi' <- beta phi' + (1 - beta) phi`` with ``beta`` rising from ``ema_beta_start`` to
  ``ema_beta_end`` on a cosine schedule over training (BYOL's form); only the aggregator has an
  EMA copy, the predictor ``h_phi`` has none.
- The view curriculum (eq. 13) raises the subset size k linearly from 2 to n over training; both
  subsets of a step have the same k and independently drawn support views. The half-blind
  ablation aggregates the anchor alone (k = 1 for every subset and for the targets).
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lifd.config import TeacherConfig
from lifd.errors import ShapeError
from lifd.layers.attention import attention

__all__ = [
    "SceneAggregator",
    "Teacher",
    "collapse_metrics",
    "cosine_distance",
    "curriculum_level",
    "ema_beta",
    "patch_position_code",
    "sample_subsets",
]


class _MultiHeadAttention(nn.Module):
    """Multi-head attention with separate query and key/value inputs (no mask, no dropout)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor, key_code: Tensor | None = None) -> Tensor:
        """Attend from (B, Nq, d) queries to (B, Nk, d) context; returns (B, Nq, d).

        ``key_code`` (Nk, d), when given, is added to the context before the key projection
        only (the values do not see it).
        """
        b, nq, d = x.shape
        h = self.num_heads
        q = self.q(x).reshape(b, nq, h, d // h).transpose(1, 2)  # (B, h, Nq, d/h)
        kv = self.kv(context)
        if key_code is not None:
            kv = kv + F.pad(F.linear(key_code, self.kv.weight[:d]), (0, d))
        k, v = kv.reshape(b, -1, 2, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        out = attention(q, k, v).transpose(1, 2).reshape(b, nq, d)
        projected: Tensor = self.proj(out)
        return projected


class _AggregationBlock(nn.Module):
    """Eq. 12: ``U~ = U + MHA(LN(U), F, F)``; ``U' = U~ + MHA(LN(U~), U~, U~)``."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm_cross = nn.LayerNorm(dim)
        self.cross = _MultiHeadAttention(dim, num_heads)
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = _MultiHeadAttention(dim, num_heads)

    def forward(self, queries: Tensor, views: Tensor, key_code: Tensor | None = None) -> Tensor:
        """Update (B, M, d) queries from (B, K, d) view tokens (``key_code``: (K, d) or None)."""
        u = queries + self.cross(self.norm_cross(queries), views, key_code)
        # Keys and values are projections of the un-normalised U~, as eq. 12 writes them.
        out: Tensor = u + self.self_attn(self.norm_self(u), u)
        return out


class SceneAggregator(nn.Module):
    """``S(C) = A_phi({E(I) : I in C})``: M learned queries read a subset of encoded views.

    Args:
        dim: token width d.
        num_queries: M.
        depth: L_agg blocks.
        num_heads: attention heads.
        key_position_scale: amplitude of the patch-position code added to the cross-attention
            keys (0: none).
    """

    def __init__(
        self,
        dim: int,
        num_queries: int,
        depth: int,
        num_heads: int,
        key_position_scale: float = 0.0,
    ) -> None:
        super().__init__()
        self.key_position_scale = key_position_scale
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * dim**-0.5)
        # Row 0: the anchor view; row 1: every support view.
        self.view_type = nn.Parameter(torch.zeros(2, dim))
        self.blocks = nn.ModuleList(_AggregationBlock(dim, num_heads) for _ in range(depth))

    def forward(self, views: Tensor) -> Tensor:
        """Aggregate a subset.

        Args:
            views: (B, K, N, d) encoded views of one subset, the anchor at index 0.

        Returns:
            (B, M, d) scene tokens.
        """
        if views.ndim != 4:
            raise ShapeError(f"views must be (B, K, N, d), got {tuple(views.shape)}")
        b, k, n, d = views.shape
        kinds = torch.ones(k, dtype=torch.long, device=views.device)
        kinds[0] = 0
        tokens = (views + self.view_type[kinds][None, :, None]).reshape(b, k * n, d)
        code = None
        if self.key_position_scale:
            one = patch_position_code(n, d).to(device=views.device, dtype=views.dtype)
            code = (self.key_position_scale * one).repeat(k, 1)
        u = self.queries.expand(b, -1, -1)
        for block in self.blocks:
            u = block(u, tokens, code)
        return u


def patch_position_code(n: int, dim: int) -> Tensor:
    """A fixed sine-cosine code of each token's patch position in its view.

    N tokens that form a square grid (``N = g * g``, row-major as the encoder lays out patches)
    get a 2-D code: a quarter of the channels each for ``sin``/``cos`` of the column and of the
    row at ``dim / 4`` frequencies from one period over the grid up to eight; any other N is
    coded as one row. Channels past the last multiple of four stay zero.

    Args:
        n: tokens per view N.
        dim: token width d.

    Returns:
        (N, d) float32 in [-1, 1].
    """
    side = math.isqrt(n)
    index = torch.arange(n, dtype=torch.float32)
    if side * side == n:
        col, row, span = index % side, torch.div(index, side, rounding_mode="floor"), side
    else:
        col, row, span = index, torch.zeros(n), n
    quarter = dim // 4
    freqs = (2 * math.pi / span) * 2.0 ** (3 * torch.arange(quarter) / max(quarter, 1))
    parts = [f(axis[:, None] * freqs) for axis in (col, row) for f in (torch.sin, torch.cos)]
    code = torch.zeros(n, dim)
    code[:, : 4 * quarter] = torch.cat(parts, dim=-1)
    return code


def cosine_distance(p: Tensor, z: Tensor) -> Tensor:
    """``D``: mean over token pairs of ``1 - cos(p_m, z_m)``.

    Args:
        p: (B, M, d) predictions.
        z: (B, M, d) targets (corresponding tokens).

    Returns:
        () scalar.
    """
    return (1.0 - F.cosine_similarity(p, z, dim=-1, eps=1e-8)).mean()


def ema_beta(step: int, total: int, start: float, end: float) -> float:
    """EMA coefficient at ``step`` of ``total``: cosine rise from ``start`` to ``end``."""
    progress = min(max(step / max(total, 1), 0.0), 1.0)
    return end - (end - start) * (math.cos(math.pi * progress) + 1.0) / 2.0


def curriculum_level(step: int, total: int, num_views: int) -> int:
    """Subset size k at ``step`` of ``total`` (eq. 13): rises linearly from 2 to ``num_views``."""
    if num_views < 2:
        return 1
    progress = min(max(step / max(total, 1), 0.0), 1.0)
    return min(2 + int(progress * (num_views - 1)), num_views)


def sample_subsets(
    num_views: int, k: int, generator: torch.Generator | None = None
) -> tuple[list[int], list[int]]:
    """Two anchor-containing subsets of size k (eq. 13), support views drawn independently.

    Args:
        num_views: n, the anchor is view 0.
        k: subset size, 1 <= k <= n.
        generator: randomness source.

    Returns:
        Two index lists, each starting with the anchor 0.
    """
    if not 1 <= k <= num_views:
        raise ValueError(f"subset size k must be in [1, {num_views}], got {k}")

    def one() -> list[int]:
        support = (torch.randperm(num_views - 1, generator=generator)[: k - 1] + 1).tolist()
        return [0, *sorted(support)]

    return one(), one()


def collapse_metrics(tokens: Tensor) -> dict[str, float]:
    """Signs of representational collapse in scene tokens.

    Args:
        tokens: (B, M, d) scene tokens of B different scenes.

    Returns:
        ``scene_std``: std across scenes of the L2-normalised tokens, averaged over tokens and
        channels (about ``1/sqrt(d)`` for spread-out tokens, 0 when every scene gives the same
        tokens); ``effective_rank``: ``exp`` of the entropy of the normalised singular values of
        the (B*M, d) token matrix (1 when collapsed onto one direction, up to ``min(B*M, d)``).
    """
    if tokens.ndim != 3:
        raise ShapeError(f"tokens must be (B, M, d), got {tuple(tokens.shape)}")
    unit = F.normalize(tokens.detach().float(), dim=-1)
    scene_std = float(unit.std(dim=0).mean()) if unit.shape[0] > 1 else 0.0
    flat = unit.reshape(-1, unit.shape[-1])
    sv = torch.linalg.svdvals(flat - flat.mean(dim=0))
    prob = sv / sv.sum().clamp(min=1e-12)
    entropy = -(prob * prob.clamp(min=1e-12).log()).sum()
    return {"scene_std": scene_std, "effective_rank": float(entropy.exp())}


class Teacher(nn.Module):
    """A_phi with its online predictor h_phi and EMA target A_phi'.

    Args:
        config: teacher sizes and EMA schedule.
        dim: token width d (the encoder's ``lst_dim``).
        half_blind: the half-blind ablation: aggregate the anchor view only.
    """

    def __init__(self, config: TeacherConfig, dim: int, *, half_blind: bool = False) -> None:
        super().__init__()
        self.config = config
        self.half_blind = half_blind
        self.online = SceneAggregator(
            dim, config.num_queries, config.depth, config.num_heads, config.key_position_scale
        )
        self.predictor = nn.Sequential(
            nn.Linear(dim, config.predictor_hidden),
            nn.LayerNorm(config.predictor_hidden),
            nn.GELU(),
            nn.Linear(config.predictor_hidden, dim),
        )
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)

    def distillation_loss(self, views: Tensor, subset_a: list[int], subset_b: list[int]) -> Tensor:
        """Eq. 2: symmetric cosine self-distillation between two subsets.

        Args:
            views: (B, V, N, d) encoded views of each scene, anchor first.
            subset_a: view indices of C_A (anchor first).
            subset_b: view indices of C_B (anchor first).

        Returns:
            () ``D(p_A, z_B) + D(p_B, z_A)``; gradients reach the online aggregator and the
            predictor only.
        """
        _check_views(views)
        if self.half_blind:
            subset_a = subset_b = [0]
        view_a, view_b = views[:, subset_a], views[:, subset_b]
        p_a = self.predictor(self.online(view_a))
        p_b = self.predictor(self.online(view_b))
        with torch.no_grad():
            z_a, z_b = self.target(view_a), self.target(view_b)
        return cosine_distance(p_a, z_b) + cosine_distance(p_b, z_a)

    @torch.no_grad()
    def update_target(self, beta: float) -> None:
        """EMA step ``phi' <- beta phi' + (1 - beta) phi`` over every aggregator parameter."""
        for tgt, src in zip(self.target.parameters(), self.online.parameters(), strict=True):
            tgt.lerp_(src.detach(), 1.0 - beta)

    @torch.no_grad()
    def targets(self, views: Tensor) -> Tensor:
        """S*_t: the EMA aggregator on every view (the anchor alone when half-blind).

        Args:
            views: (B, V, N, d) encoded views, anchor first.

        Returns:
            (B, M, d) scene-token targets.
        """
        _check_views(views)
        out: Tensor = self.target(views[:, :1] if self.half_blind else views)
        return out


def _check_views(views: Tensor) -> None:
    if views.ndim != 4 or views.shape[1] == 0 or views.shape[2] == 0:
        raise ShapeError(f"views must be (B, V, N, d) with V, N > 0, got {tuple(views.shape)}")
