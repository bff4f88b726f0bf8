"""Temporal memory: a token-wise GRU and memory-to-LST attention (paper eq. 3).

Shapes: B batch, N LST tokens, d width. ``T_t`` is the current view's LST (B, N, d).

::

    m_t     = GRU(T_t, m_{t-1})          (B, N, d), one GRU cell shared by the N tokens
    m_bar_t = Attn(m_t, T_t, T_t)        (B, N, d), queries from memory, keys/values from T_t

Our readings, where the paper leaves room (docs/design.md §2):

- The memory has one state per LST token, ``m_t in R^{N x d}``: token i of the state is updated
  from token i of ``T_t`` by one ``GRUCell(d, d)`` whose weights all tokens share (docs/design.md
  §2's table). The state starts at zero and is zeroed again on :meth:`TokenMemory.reset` (new
  episode, or the memory-zeroing diagnostic).
- ``Attn(Q, K, V)`` is multi-head attention with learned query/key/value/output projections
  (``imagine.memory_heads`` heads). The memory is the *query* side, as eq. 3's argument order
  says: each memory token reads the current view, which is how the paper's "memory-to-LST
  attention aligns its state with current-view features". Eq. 3 is used as written, with no
  residual and no norm: ``m_bar_t`` is the attention readout itself; the memory state enters
  through where it attends.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lifd.errors import ShapeError
from lifd.imagine._shapes import check_tokens
from lifd.imagine.dit import CrossAttention

__all__ = ["TokenMemory"]


class TokenMemory(nn.Module):
    """Token-wise GRU memory with memory-to-LST attention.

    Args:
        dim: d, the LST width (also the state width).
        num_tokens: N, LST tokens per view; the state has one row per token.
        num_heads: heads of the memory-to-LST attention; must divide d.
    """

    def __init__(self, dim: int, num_tokens: int, num_heads: int) -> None:
        super().__init__()
        self.dim = dim
        self.num_tokens = num_tokens
        self.cell = nn.GRUCell(dim, dim)
        self.attn = CrossAttention(dim, num_heads)

    def initial_state(
        self,
        batch: int,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> Tensor:
        """The zero state ``m_0`` that starts every episode.

        Args:
            batch: B.
            device: defaults to the parameters' device.
            dtype: defaults to the parameters' dtype.

        Returns:
            (B, N, d) zeros.
        """
        weight = self.cell.weight_ih
        return torch.zeros(
            batch,
            self.num_tokens,
            self.dim,
            device=weight.device if device is None else device,
            dtype=weight.dtype if dtype is None else dtype,
        )

    def reset(self, memory: Tensor, mask: Tensor | None = None) -> Tensor:
        """Zero the state of the episodes that restart (or of all of them).

        Args:
            memory: (B, N, d) state.
            mask: (B,) bool, True where the state is zeroed; None zeroes every row.

        Returns:
            (B, N, d) new state (the input is not modified).
        """
        b = check_tokens("memory", memory, tokens=self.num_tokens, dim=self.dim)
        if mask is None:
            return torch.zeros_like(memory)
        if mask.shape != (b,) or mask.dtype != torch.bool:
            raise ShapeError(f"mask must be a (B={b},) bool tensor, got {tuple(mask.shape)}")
        return memory.masked_fill(mask[:, None, None], 0.0)

    def update(self, lst: Tensor, memory: Tensor | None = None) -> Tensor:
        """``m_t = GRU(T_t, m_{t-1})``, token by token with one shared cell.

        Args:
            lst: (B, N, d) current LST ``T_t``.
            memory: (B, N, d) previous state ``m_{t-1}``; None means the zero state.

        Returns:
            (B, N, d) new state ``m_t``.
        """
        b = check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        if memory is None:
            memory = self.initial_state(b, device=lst.device, dtype=lst.dtype)
        check_tokens("memory", memory, tokens=self.num_tokens, dim=self.dim, batch=b)
        n, d = self.num_tokens, self.dim
        state: Tensor = self.cell(lst.reshape(b * n, d), memory.reshape(b * n, d))  # (B*N, d)
        return state.reshape(b, n, d)

    def read(self, memory: Tensor, lst: Tensor) -> Tensor:
        """``m_bar_t = Attn(m_t, T_t, T_t)``: memory queries attend over the current LST.

        Args:
            memory: (B, N, d) state ``m_t``.
            lst: (B, N, d) current LST ``T_t``.

        Returns:
            (B, N, d) aligned memory ``m_bar_t``.
        """
        b = check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        check_tokens("memory", memory, tokens=self.num_tokens, dim=self.dim, batch=b)
        out: Tensor = self.attn(memory, lst)
        return out

    def forward(self, lst: Tensor, memory: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One environment step of eq. 3.

        Args:
            lst: (B, N, d) current LST ``T_t``.
            memory: (B, N, d) previous state, or None for the zero state.

        Returns:
            ``(m_t, m_bar_t)``, each (B, N, d).
        """
        state = self.update(lst, memory)
        return state, self.read(state, lst)
