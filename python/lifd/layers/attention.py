"""Pre-norm transformer blocks with fused-qkv attention, optional qk-norm and 2-D RoPE.

The parameter names (``norm1``, ``attn.qkv``, ``attn.q_norm``, ``attn.proj``, ``ls1.gamma``,
``norm2``, ``mlp.fc1``, ``mlp.fc2``, ``ls2.gamma``) are VGGT's and DINOv2's, so their checkpoints
load into these modules strictly. Attention runs through PyTorch's scaled-dot-product attention;
:func:`set_naive_attention` switches every block to a plain softmax(QK^T)V implementation, the
baseline the encoder benchmark compares against.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

__all__ = [
    "Attention",
    "Block",
    "LayerScale",
    "Mlp",
    "attention",
    "rope_2d",
    "set_naive_attention",
]

_NAIVE = False


def set_naive_attention(enabled: bool) -> None:
    """Route every :class:`Attention` through the naive implementation (for benchmarks only).

    Args:
        enabled: True for softmax(QK^T / sqrt(d)) V in plain tensor ops, False (the default)
            for ``torch.nn.functional.scaled_dot_product_attention``.
    """
    global _NAIVE  # a process-wide benchmark switch, read on every call
    _NAIVE = enabled


def attention(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """Scaled dot-product attention without mask or dropout.

    Args:
        q: (..., Nq, D) queries.
        k: (..., Nk, D) keys.
        v: (..., Nk, Dv) values.

    Returns:
        (..., Nq, Dv), softmax(q k^T / sqrt(D)) v.
    """
    if _NAIVE:
        scores = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(q.shape[-1]))  # (..., Nq, Nk)
        return scores.softmax(dim=-1) @ v
    return F.scaled_dot_product_attention(q, k, v)


def rope_2d(x: Tensor, positions: Tensor, base: float) -> Tensor:
    """Rotate query or key vectors by their 2-D grid position (VGGT's RoPE).

    The head vector is split in two halves: the first half is rotated by the row (y) position,
    the second by the column (x) position. Within a half of size ``h`` the frequencies are
    ``base ** (-2j / h)`` for ``j < h / 2``, and the rotation is the "rotate half" form
    ``v cos + rot(v) sin`` with ``rot([a, b]) = [-b, a]`` (no interleaving).

    Args:
        x: (B, heads, N, D) with D divisible by 4.
        positions: (B, N, 2) integer or float (y, x) positions; (0, 0) is the identity.
        base: the frequency base (VGGT: 100).

    Returns:
        (B, heads, N, D), same dtype as ``x``.
    """
    half = x.shape[-1] // 2
    freqs = base ** (-torch.arange(0, half, 2, device=x.device, dtype=torch.float32) / half)
    rotated = []
    for axis, part in enumerate((x[..., :half], x[..., half:])):
        # Angles in float32, cast to the activation dtype before cos/sin (as VGGT does).
        angles = (positions[..., axis].to(torch.float32)[..., None] * freqs).to(
            x.dtype
        )  # (B,N,h/2)
        angles = torch.cat((angles, angles), dim=-1)[:, None]  # (B, 1, N, h)
        a, b = part.chunk(2, dim=-1)
        rotated.append(part * angles.cos() + torch.cat((-b, a), dim=-1) * angles.sin())
    return torch.cat(rotated, dim=-1)


class Mlp(nn.Module):
    """Two linear layers with an exact (erf) GELU between them.

    Args:
        dim: input width.
        hidden: hidden width.
        out: output width (default ``dim``).
        bias: whether both layers have a bias.
    """

    def __init__(self, dim: int, hidden: int, out: int | None = None, *, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim if out is None else out, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        """Map (..., dim) to (..., out)."""
        out: Tensor = self.fc2(self.act(self.fc1(x)))
        return out


class LayerScale(nn.Module):
    """A learned per-channel scale (``gamma``) on a residual branch.

    Args:
        dim: channel count.
        init: initial value of every entry (VGGT's aggregator 0.01, DINOv2 1.0).
    """

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        """Scale (..., dim) channel-wise."""
        return x * self.gamma


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection, optional qk-norm and 2-D RoPE.

    Args:
        dim: token width C.
        num_heads: heads; C must be divisible by it.
        qkv_bias: bias on the qkv projection.
        proj_bias: bias on the output projection.
        qk_norm: LayerNorm (eps 1e-5, affine) over each head's query and key vectors.
        rope_base: 2-D RoPE frequency base, or None for no rotary embedding.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        rope_base: float | None = None,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.rope_base = rope_base
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        """Attend over the N tokens of each sequence.

        Args:
            x: (B, N, C) tokens.
            positions: (B, N, 2) (y, x) grid positions for RoPE; ignored without ``rope_base``.

        Returns:
            (B, N, C).
        """
        b, n, c = x.shape
        # The 3C axis is laid out [q | k | v], each head-major.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each (B, heads, N, head_dim)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope_base is not None and positions is not None:
            q = rope_2d(q, positions, self.rope_base)
            k = rope_2d(k, positions, self.rope_base)
        out = attention(q, k, v).transpose(1, 2).reshape(b, n, c)  # (B, N, C)
        projected: Tensor = self.proj(out)
        return projected


class Block(nn.Module):
    """Pre-norm transformer block: ``x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))``.

    Args:
        dim: token width C.
        num_heads: attention heads.
        mlp_ratio: MLP hidden width as a multiple of C.
        init_values: LayerScale initial value.
        qk_norm: per-head LayerNorm on queries and keys.
        rope_base: 2-D RoPE base, or None.
        norm_eps: epsilon of the two LayerNorms (VGGT 1e-5, DINOv2 1e-6).
        bias: bias on the qkv, output and MLP projections.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        qk_norm: bool = False,
        rope_base: float | None = None,
        norm_eps: float = 1e-5,
        bias: bool = True,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(
            dim, num_heads, qkv_bias=bias, proj_bias=bias, qk_norm=qk_norm, rope_base=rope_base
        )
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), bias=bias)
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        """Map (B, N, C) tokens (and optional (B, N, 2) RoPE positions) to (B, N, C)."""
        x = x + self.ls1(self.attn(self.norm1(x), positions))
        out: Tensor = x + self.ls2(self.mlp(self.norm2(x)))
        return out
