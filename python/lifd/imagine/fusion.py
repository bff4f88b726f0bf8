"""Visible-feature anchoring: FiLM fusion of the current view and memory with alpha(u) (eq. 4).

Shapes: B batch, N LST tokens, d width, K a batch of flow-progress values (B during training,
J Euler steps when the sampler tabulates them).

::

    FiLM_x(A) = (1 + gamma_x(u)) * (W_x A) + b_x(u)                 x in {vis, mem}
    C_t(u)    = alpha(u) FiLM_vis(T_t) + (1 - alpha(u)) FiLM_mem(m_bar_t)
    alpha(u)  = alpha_min + u (alpha_max - alpha_min)

Our readings (docs/design.md §2-3):

- ``W_x`` is a bias-free linear map d -> d (the shift is ``b_x(u)``); ``gamma_x(u)`` and
  ``b_x(u)`` are d-vectors from one linear head on the shared flow-time features
  (:class:`lifd.imagine.dit.TimeEmbedding`), broadcast over the N tokens. Both streams have N
  tokens, so the blend is token-wise. The head starts near zero, so FiLM starts near ``W_x A``.
- Ablations act through alpha's bounds (:attr:`lifd.config.LifdConfig.alpha_bounds`):
  ``no_anchor`` gives alpha = 0 (AGCA sees memory only), ``no_memory`` alpha = 1 (current view
  only). The stream whose weight is identically 0 is not evaluated at all.
- Both streams' projections get the same fixed patch-position code
  (:func:`lifd.look.teacher.patch_position_code` times ``position_scale``): ``P_x = W_x A_x +
  s * pos``. The AGCA keys of the DiT are otherwise permutation-blind over the N tokens (the
  encoder's tokens carry position only through RoPE), and the teacher's targets are spatial (its
  keys carry the same code), so the scene tokens could not say where an object is. Inside the
  projections it is exact under every blending path below (a constant of each ``P_x``).
- Condition dropout (p_drop) replaces the whole condition ``C_t(u)`` of a dropped sample by one
  learned null condition ``C_null`` (N, d), shared by all samples and all u. Because it depends
  on neither u nor the observation, the sampler computes its AGCA keys and values once.
- :meth:`ConditionFusion.coefficients` rewrites eq. 4 as ``a_vis(u) * P_vis + a_mem(u) * P_mem +
  c(u)`` with ``P_x = W_x A_x`` projected once per observation; the algebra and what it allows
  the sampler to precompute are in :mod:`lifd.imagine.dit`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from lifd.errors import ShapeError
from lifd.imagine._shapes import check_batch_vector, check_tokens
from lifd.look.teacher import patch_position_code

__all__ = ["ConditionFusion", "FusionCoefficients", "StreamProjections"]


class StreamProjections(NamedTuple):
    """``P_vis = W_vis T_t`` and ``P_mem = W_mem m_bar_t``, each (B, N, d) or None if unused."""

    vis: Tensor | None
    mem: Tensor | None


class FusionCoefficients(NamedTuple):
    """Eq. 4 as ``C(u) = a_vis * P_vis + a_mem * P_mem + offset``; each field (K, d).

    ``vis = alpha (1 + gamma_vis)``, ``mem = (1 - alpha)(1 + gamma_mem)``, ``offset = alpha b_vis +
    (1 - alpha) b_mem``; a stream with weight identically 0 is None.
    """

    vis: Tensor | None
    mem: Tensor | None
    offset: Tensor


class ConditionFusion(nn.Module):
    """FiLM fusion ``C_t(u)`` of the LST and the aligned memory, with the learned null condition.

    Args:
        dim: d.
        num_tokens: N (the null condition has N rows).
        time_dim: width of the time features that feed the FiLM head.
        alpha_bounds: ``(alpha_min, alpha_max)`` after the ablations, with
            ``0 <= alpha_min <= alpha_max <= 1``.
        position_scale: amplitude of the patch-position code added to both projections (0: none).
    """

    def __init__(
        self,
        dim: int,
        num_tokens: int,
        time_dim: int,
        alpha_bounds: tuple[float, float],
        position_scale: float = 0.0,
    ) -> None:
        super().__init__()
        lo, hi = (float(a) for a in alpha_bounds)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"alpha_bounds must satisfy 0 <= min <= max <= 1, got {alpha_bounds}")
        self.dim = dim
        self.num_tokens = num_tokens
        self.alpha_min = lo
        self.alpha_max = hi
        self.proj_vis = nn.Linear(dim, dim, bias=False)
        self.proj_mem = nn.Linear(dim, dim, bias=False)
        # Rows: gamma_vis, b_vis, gamma_mem, b_mem.
        self.film = nn.Linear(time_dim, 4 * dim)
        nn.init.normal_(self.film.weight, std=0.02)
        nn.init.zeros_(self.film.bias)
        self.null = nn.Parameter(torch.randn(num_tokens, dim) * 0.02)
        code = position_scale * patch_position_code(num_tokens, dim)
        self.position: Tensor
        self.register_buffer("position", code, persistent=False)

    def _project(self, proj: nn.Module, tokens: Tensor) -> Tensor:
        out: Tensor = proj(tokens) + self.position.to(tokens.dtype)
        return out

    @property
    def uses_vis(self) -> bool:
        """False when alpha is identically 0 (``no_anchor``): FiLM_vis(T_t) is never evaluated."""
        return self.alpha_max > 0.0

    @property
    def uses_mem(self) -> bool:
        """False when alpha is identically 1 (``no_memory``): FiLM_mem is never evaluated."""
        return self.alpha_min < 1.0

    def alpha(self, u: Tensor) -> Tensor:
        """``alpha(u) = alpha_min + u (alpha_max - alpha_min)``, elementwise, same shape as u."""
        return self.alpha_min + u * (self.alpha_max - self.alpha_min)

    def film_params(self, temb: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``gamma_vis, b_vis, gamma_mem, b_mem``, each (K, d), from (K, time_dim) time features."""
        g_vis, b_vis, g_mem, b_mem = self.film(temb).unflatten(-1, (4, self.dim)).unbind(-2)
        return g_vis, b_vis, g_mem, b_mem

    def forward(self, lst: Tensor, readout: Tensor, u: Tensor, temb: Tensor) -> Tensor:
        """Eq. 4 as written: FiLM each stream, then blend with alpha(u).

        Args:
            lst: (B, N, d) current LST ``T_t``.
            readout: (B, N, d) aligned memory ``m_bar_t``.
            u: (B,) flow progress of each sample.
            temb: (B, time_dim) time features of ``u``.

        Returns:
            (B, N, d) condition ``C_t(u)``.
        """
        b = self._check_inputs(lst, readout)
        check_batch_vector("u", u, b)
        g_vis, b_vis, g_mem, b_mem = self.film_params(temb)
        alpha = self.alpha(u)[:, None, None]  # (B, 1, 1)
        vis: Tensor | None = None
        mem: Tensor | None = None
        if self.uses_vis:
            vis = (1.0 + g_vis[:, None]) * self._project(self.proj_vis, lst) + b_vis[:, None]
        if self.uses_mem:
            mem = (1.0 + g_mem[:, None]) * self._project(self.proj_mem, readout) + b_mem[:, None]
        if mem is None:
            assert vis is not None  # alpha == 1 here, and the bounds keep one stream in use
            return vis
        if vis is None:
            return mem
        return alpha * vis + (1.0 - alpha) * mem

    def project(self, lst: Tensor, readout: Tensor) -> StreamProjections:
        """The u-independent part of FiLM: ``P_vis = W_vis T_t``, ``P_mem = W_mem m_bar_t``.

        Args:
            lst: (B, N, d) current LST.
            readout: (B, N, d) aligned memory.

        Returns:
            Both projections, (B, N, d) each; an unused stream is None.
        """
        self._check_inputs(lst, readout)
        return StreamProjections(
            self._project(self.proj_vis, lst) if self.uses_vis else None,
            self._project(self.proj_mem, readout) if self.uses_mem else None,
        )

    def coefficients(self, u: Tensor, temb: Tensor) -> FusionCoefficients:
        """The u-dependent d-vectors of eq. 4 rewritten around ``P_vis`` and ``P_mem``.

        Args:
            u: (K,) flow progress.
            temb: (K, time_dim) time features of ``u``.

        Returns:
            ``a_vis = alpha (1 + gamma_vis)``, ``a_mem = (1 - alpha)(1 + gamma_mem)`` and
            ``offset = alpha b_vis + (1 - alpha) b_mem``, each (K, d); an unused stream's scale
            is None and contributes nothing to the offset.
        """
        g_vis, b_vis, g_mem, b_mem = self.film_params(temb)
        alpha = self.alpha(u)[:, None]  # (K, 1)
        a_vis = a_mem = None
        offset = torch.zeros_like(b_vis)
        if self.uses_vis:
            a_vis = alpha * (1.0 + g_vis)
            offset = offset + alpha * b_vis
        if self.uses_mem:
            a_mem = (1.0 - alpha) * (1.0 + g_mem)
            offset = offset + (1.0 - alpha) * b_mem
        return FusionCoefficients(a_vis, a_mem, offset)

    @staticmethod
    def combine(
        projections: StreamProjections,
        a_vis: Tensor | None,
        a_mem: Tensor | None,
        offset: Tensor | None = None,
    ) -> Tensor:
        """``a_vis * P_vis + a_mem * P_mem (+ offset)``, the condition from precomputed parts.

        Args:
            projections: (B, N, d) stream projections from :meth:`project`.
            a_vis: (B, d) or (1, d) scale of the visual stream (None if unused).
            a_mem: (B, d) or (1, d) scale of the memory stream (None if unused).
            offset: (B, d) or (1, d), or None to leave it out (the sampler folds it into the
                AGCA bias instead).

        Returns:
            (B, N, d); with the offset, exactly ``C_t(u)``.
        """
        out: Tensor | None = None
        for p, a in ((projections.vis, a_vis), (projections.mem, a_mem)):
            if p is None or a is None:
                continue
            out = p * a[:, None] if out is None else torch.addcmul(out, p, a[:, None])
        if out is None:
            raise ValueError("combine needs at least one stream with its scale")
        return out if offset is None else out + offset[:, None]

    def null_condition(self, batch: int) -> Tensor:
        """The learned null condition broadcast to (B, N, d) (a view, no copy)."""
        return self.null.expand(batch, -1, -1)

    def drop(self, cond: Tensor, mask: Tensor) -> Tensor:
        """Condition dropout: replace the rows of ``cond`` selected by ``mask`` by ``C_null``.

        Args:
            cond: (B, N, d) conditions.
            mask: (B,) bool, True for the samples whose condition is dropped.

        Returns:
            (B, N, d): row b is ``C_null`` where ``mask[b]``, else ``cond[b]`` unchanged.
        """
        b = check_tokens("cond", cond, tokens=self.num_tokens, dim=self.dim)
        if mask.shape != (b,) or mask.dtype != torch.bool:
            raise ShapeError(f"drop mask must be a (B={b},) bool tensor, got {tuple(mask.shape)}")
        return torch.where(mask[:, None, None], self.null.to(cond.dtype), cond)

    def _check_inputs(self, lst: Tensor, readout: Tensor) -> int:
        b = check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        check_tokens("readout", readout, tokens=self.num_tokens, dim=self.dim, batch=b)
        return b
