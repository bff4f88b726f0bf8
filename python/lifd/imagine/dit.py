"""The velocity field v_theta: DiT blocks with AdaLN(u) and Anchor-Guided Cross-Attention.

Shapes: B batch, M scene tokens (the teacher's query count), N condition tokens (LST count),
d token width, L blocks, H heads, J Euler steps.

One block (paper eq. 5 and 14)::

    H <- H + SelfAttn(AdaLN_u(H))                   AdaLN_u(H) = gamma(u) * LN(H) + b(u)
    H <- H + MHA(LN(H), W_K C_t(u), W_V C_t(u))     Anchor-Guided Cross-Attention (AGCA)
    H <- H + FFN(AdaLN_u(H))                        pointwise feed-forward

Our readings, where the paper leaves room:

- ``f_time`` is a sinusoidal embedding of ``1000 u`` followed by a two-layer SiLU MLP
  (:class:`TimeEmbedding`, shared with the FiLM heads of :mod:`lifd.imagine.fusion`) and one
  linear head that emits every block's ``[gamma_1, b_1, gamma_2, b_2]`` plus the output norm's
  ``[gamma, b]`` at once; one fused head is the same map as one head per block.
- AdaLN modulates the norms before self-attention and before the feed-forward. AGCA keeps the
  plain (affine) LN that eq. 5 writes. Eq. 14 is used as written, ``gamma * LN(H) + b`` (not
  ``1 + gamma``); the head's bias starts at gamma = 1, b = 0, so AdaLN starts as LN.
- The M noisy tokens get a learned position embedding: the targets ``S*_t`` are ordered (token m
  comes from teacher query m), and a permutation-equivariant field could not tell, at u = 0,
  which token a noise vector should become. Output: AdaLN, then a linear map to d.
- Keys and values of eq. 5 are projections of C_t(u) itself, with no per-block norm, so every
  block projects the same tensor; that is what lets the sampler stack all blocks' projections.

Exact K/V blending (docs/design.md §2), the algebra
-----------------------------------------------
Write ``P_x = W_x A_x`` for the FiLM input projections (``A_vis = T_t``, ``A_mem = m_bar_t``;
they do not depend on u) and ``FiLM_x(u) = (1 + gamma_x(u)) * P_x + b_x(u)`` with the d-vectors
``gamma_x(u)``, ``b_x(u)`` broadcast over the N tokens. Then eq. 4 is::

    C(u) = alpha(u) FiLM_vis(u) + (1 - alpha(u)) FiLM_mem(u)
         = a_vis(u) * P_vis + a_mem(u) * P_mem + c(u),
    a_vis = alpha (1 + gamma_vis),   a_mem = (1 - alpha)(1 + gamma_mem),
    c = alpha b_vis + (1 - alpha) b_mem                              (all d-vectors of u only)

and block l's keys (values alike, with W_V, beta_V) are::

    K_l(u) = W_K C(u) + beta_K = W_K [a_vis(u) * P_vis + a_mem(u) * P_mem] + (W_K c(u) + beta_K)

What is exact and what it buys:

1. The identity ``W_K C(u) = alpha W_K F_vis + (1 - alpha) W_K F_mem`` (docs/design.md §2)
   holds at every u (linearity; the bias folds because ``alpha + (1 - alpha) = 1``). But F_x depends
   on u through ``gamma_x(u)`` and ``b_x(u)``, so ``W_K F_x`` cannot be computed once per
   observation: ``W_K F_x(u) = W_K P_x + W_K (gamma_x(u) * P_x) + W_K b_x(u)``. The first term is
   per observation and the third per step (one d-vector), but the middle one,
   ``W_K diag(gamma_x(u)) P_x``, is a full (N x d)(d x d) product at every step:
   ``W_K diag(gamma)`` is a multiple of ``W_K`` only when gamma is the same on every channel, and
   expanding it over any basis of gamma costs at least the product itself. Blending per-stream
   projections would therefore cost two products per step where projecting C(u) costs one, so
   we do not do it. (Were the FiLM scales u-independent, ``K_l(u) = alpha(u) K_vis +
   (1 - alpha(u)) K_mem + k_0(u)`` with both K_x per observation would be exact and cheaper;
   the once-per-observation reading holds in that case only.)
2. What *is* precomputed, all exact up to floating-point summation order:
   ``P_vis`` and ``P_mem`` once per observation; for the Euler grid ``u_j = j / J``, the time
   features, every AdaLN parameter, ``a_vis(u_j)``, ``a_mem(u_j)`` and the token-independent
   offsets ``W_K c(u_j) + beta_K`` of every block (one (J, d)(d, 2Ld) product); the null
   condition's keys and values, which depend on neither u nor the observation, once per call.
   Per step there remain one elementwise combination ``a_vis * P_vis + a_mem * P_mem`` and ONE
   product against the stacked ``[W_K,1; W_V,1; ...; W_K,L; W_V,L]`` (:meth:`DiT.stacked_kv`).
3. The conditional and unconditional fields run as one batch of 2B rows: the same tokens and u,
   keys and values ``[K_cond; K_null]``.
4. Under ``no_anchor`` (alpha = 0) and ``no_memory`` (alpha = 1) the stream with weight 0 is not
   computed at all, so the output does not depend on it even through NaN * 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from lifd.layers.attention import Attention, Mlp, attention

__all__ = [
    "CrossAttention",
    "DiT",
    "DiTBlock",
    "TimeEmbedding",
    "modulate",
    "sinusoidal_features",
]

# Per block, the f_time head emits [gamma_1, b_1, gamma_2, b_2] (self-attention, FFN norms);
# the output norm adds [gamma, b].
_ROWS_PER_BLOCK = 4
_OUTPUT_ROWS = 2


def sinusoidal_features(u: Tensor, dim: int, *, scale: float = 1000.0) -> Tensor:
    """Sinusoidal features of the flow progress, ``[cos(s u f_k), sin(s u f_k)]``.

    Args:
        u: (K,) flow progress in [0, 1].
        dim: even feature width.
        scale: multiplies u first, so the frequencies (``10000^(-k/(dim/2))``, as transformer
            position encodings) resolve [0, 1] as finely as DiT's integer timesteps in [0, 1000].

    Returns:
        (K, dim) in the dtype of ``u`` (float32 for integer input).
    """
    half = dim // 2
    dtype = u.dtype if u.is_floating_point() else torch.float32
    k = torch.arange(half, device=u.device, dtype=torch.float32)
    freqs = torch.exp(-math.log(10000.0) * k / half)  # (dim/2,)
    args = (scale * u.to(torch.float32))[:, None] * freqs[None]  # (K, dim/2)
    return torch.cat((args.cos(), args.sin()), dim=-1).to(dtype)


class TimeEmbedding(nn.Module):
    """The shared trunk of ``f_time``: sinusoidal features of u, then a SiLU MLP.

    The output already went through SiLU, so the AdaLN and FiLM heads that read it are plain
    linear maps (DiT's ``SiLU -> Linear`` modulation).

    Args:
        freq_dim: sinusoidal feature width (``imagine.time_embed_dim``, even).
        dim: output width (we use d).
    """

    def __init__(self, freq_dim: int, dim: int) -> None:
        super().__init__()
        if freq_dim % 2:
            raise ValueError(f"freq_dim must be even, got {freq_dim}")
        self.freq_dim = freq_dim
        self.fc1 = nn.Linear(freq_dim, dim)
        self.fc2 = nn.Linear(dim, dim)
        self.act = nn.SiLU()

    def forward(self, u: Tensor) -> Tensor:
        """Embed flow progress.

        Args:
            u: (K,) flow progress in [0, 1].

        Returns:
            (K, dim) time features.
        """
        feats = sinusoidal_features(u, self.freq_dim).to(self.fc1.weight.dtype)
        out: Tensor = self.act(self.fc2(self.act(self.fc1(feats))))
        return out


def modulate(h: Tensor, gamma: Tensor, shift: Tensor) -> Tensor:
    """``gamma * h + shift`` with per-sample vectors broadcast over tokens (eq. 14).

    Args:
        h: (B, T, d) normalised tokens.
        gamma: (B, d) or (1, d) scale.
        shift: (B, d) or (1, d) shift.

    Returns:
        (B, T, d).
    """
    return torch.addcmul(shift[:, None], gamma[:, None], h)


class CrossAttention(nn.Module):
    """Multi-head attention from queries to a separate key/value sequence.

    Keys and values come from one fused linear map ``kv`` whose output is laid out
    ``[k | v]``, each head-major, so that the sampler can stack several blocks' maps.

    Args:
        dim: width d of queries, context and output.
        num_heads: H; must divide d.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def split_kv(self, kv: Tensor) -> tuple[Tensor, Tensor]:
        """Split projected context into heads.

        Args:
            kv: (B, N, 2d), the output of ``self.kv`` (or the same layout computed elsewhere).

        Returns:
            keys and values, each (B, H, N, d/H) (views, not copies).
        """
        b, n, _ = kv.shape
        parts = kv.reshape(b, n, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return parts[0], parts[1]

    def project_kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """``W_K C``, ``W_V C`` split into heads: (B, N, d) to two (B, H, N, d/H)."""
        return self.split_kv(self.kv(context))

    def attend(self, x: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Attend from (B, M, d) queries to (B, H, N, d/H) keys and values; returns (B, M, d)."""
        b, m, d = x.shape
        q = self.q(x).reshape(b, m, self.num_heads, self.head_dim).transpose(1, 2)  # (B,H,M,dh)
        out = attention(q, k, v).transpose(1, 2).reshape(b, m, d)  # (B, M, d)
        projected: Tensor = self.proj(out)
        return projected

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        """Attend from (B, M, d) queries to (B, N, d) context; returns (B, M, d)."""
        return self.attend(x, *self.project_kv(context))


class DiTBlock(nn.Module):
    """AdaLN self-attention, AGCA (eq. 5) and an AdaLN feed-forward, each with a residual.

    Args:
        dim: d.
        num_heads: H for both attentions.
        mlp_ratio: feed-forward hidden width as a multiple of d.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        # AdaLN norms carry no affine parameters of their own: gamma(u), b(u) replace them.
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross = CrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, mod: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """One block.

        Args:
            x: (B, M, d) hidden tokens H.
            mod: (B, 4, d) or (1, 4, d): ``[gamma_1, b_1, gamma_2, b_2]`` of this block.
            k: (B, H, N, d/H) AGCA keys ``W_K C_t(u)``.
            v: (B, H, N, d/H) AGCA values ``W_V C_t(u)``.

        Returns:
            (B, M, d).
        """
        g1, b1, g2, b2 = mod.unbind(1)  # each (B, d)
        x = x + self.attn(modulate(self.norm1(x), g1, b1))
        x = x + self.cross.attend(self.norm_cross(x), k, v)
        out: Tensor = x + self.mlp(modulate(self.norm2(x), g2, b2))
        return out


class DiT(nn.Module):
    """The velocity field ``v_theta(X, u, C)`` over M scene tokens.

    Args:
        dim: d.
        num_tokens: M, the number of scene tokens.
        depth: L blocks.
        num_heads: H.
        mlp_ratio: feed-forward width multiple.
        time_dim: width of the :class:`TimeEmbedding` output this field reads.
    """

    def __init__(
        self,
        dim: int,
        num_tokens: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        time_dim: int,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.num_tokens = num_tokens
        self.depth = depth
        self.pos = nn.Parameter(torch.randn(num_tokens, dim) * 0.02)
        self.inp = nn.Linear(dim, dim)
        self.blocks = nn.ModuleList(DiTBlock(dim, num_heads, mlp_ratio) for _ in range(depth))
        rows = _ROWS_PER_BLOCK * depth + _OUTPUT_ROWS
        self.modulation = nn.Linear(time_dim, rows * dim)
        self.norm_out = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.out = nn.Linear(dim, dim)
        # Small weights and gamma = 1, b = 0 biases: every AdaLN starts close to a plain LN.
        nn.init.normal_(self.modulation.weight, std=0.02)
        with torch.no_grad():
            bias = self.modulation.bias.view(rows, dim)
            bias.zero_()
            bias[0 : _ROWS_PER_BLOCK * depth : 2] = 1.0  # gamma_1 and gamma_2 of each block
            bias[_ROWS_PER_BLOCK * depth] = 1.0  # the output gamma

    def modulations(self, temb: Tensor) -> Tensor:
        """All AdaLN parameters ``[gamma(u), b(u)] = f_time(u)`` (eq. 14) at once.

        Args:
            temb: (K, time_dim) time features.

        Returns:
            (K, 4L + 2, d): rows ``4l .. 4l + 3`` are block l's ``gamma_1, b_1, gamma_2, b_2``,
            the last two the output norm's ``gamma, b``.
        """
        out: Tensor = self.modulation(temb).unflatten(-1, (-1, self.dim))
        return out

    def forward(self, x: Tensor, temb: Tensor, cond: Tensor) -> Tensor:
        """The reference field: every block projects its own keys and values from ``cond``.

        Args:
            x: (B, M, d) noisy tokens X(u).
            temb: (B, time_dim) or (1, time_dim) time features of u.
            cond: (B, N, d) condition C_t(u) (or the null condition, broadcast to B).

        Returns:
            (B, M, d) velocity.
        """
        kv = [blk.cross.project_kv(cond) for blk in self._block_list()]
        return self.forward_kv(x, self.modulations(temb), kv)

    def forward_kv(self, x: Tensor, mods: Tensor, kv: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        """The field with AdaLN parameters and AGCA keys/values given.

        Args:
            x: (B, M, d) noisy tokens.
            mods: (B, 4L + 2, d) or (1, 4L + 2, d), from :meth:`modulations`.
            kv: L pairs of (B, H, N, d/H) keys and values, one per block.

        Returns:
            (B, M, d) velocity.
        """
        h = self.inp(x) + self.pos
        for i, (blk, (k, v)) in enumerate(zip(self.blocks, kv, strict=True)):
            h = blk(h, mods[:, _ROWS_PER_BLOCK * i : _ROWS_PER_BLOCK * (i + 1)], k, v)
        last = _ROWS_PER_BLOCK * self.depth
        h = modulate(self.norm_out(h), mods[:, last], mods[:, last + 1])
        out: Tensor = self.out(h)
        return out

    def stacked_kv(self) -> tuple[Tensor, Tensor]:
        """Every block's AGCA key/value map stacked into one, for one product per step.

        Returns:
            weight (2Ld, d) and bias (2Ld,): rows ``2d l .. 2d (l + 1)`` are block l's
            ``[W_K; W_V]``, so ``C @ weight.T + bias`` is the concatenation of the blocks'
            ``kv(C)`` along the last axis (split it with :meth:`split_stacked_kv`).
        """
        crosses = [blk.cross for blk in self._block_list()]
        weight = torch.cat([c.kv.weight for c in crosses])
        bias = torch.cat([c.kv.bias for c in crosses])
        return weight, bias

    def split_stacked_kv(self, kv: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Split (B, N, 2Ld) stacked keys/values into L per-block (B, H, N, d/H) pairs (views)."""
        two_d = 2 * self.dim
        return [
            blk.cross.split_kv(kv[..., two_d * i : two_d * (i + 1)])
            for i, blk in enumerate(self._block_list())
        ]

    def _block_list(self) -> list[DiTBlock]:
        return [cast(DiTBlock, blk) for blk in self.blocks]
