"""Argument shape checks shared by the Imagine modules (private)."""

from __future__ import annotations

from torch import Tensor

from lifd.errors import ShapeError


def check_tokens(
    name: str,
    x: Tensor,
    *,
    tokens: int | None,
    dim: int,
    batch: int | None = None,
    tokens_symbol: str = "N",
) -> int:
    """Raise :class:`ShapeError` unless ``x`` is ``(B, tokens, dim)``; return ``B``.

    Args:
        name: the argument's name, quoted in the message.
        x: the tensor to check.
        tokens: the required token count, or None for any positive count.
        dim: the required width d.
        batch: the required batch size, or None for any positive size.
        tokens_symbol: how the message names the token axis (``N`` or ``M``).

    Returns:
        The batch size B.
    """
    want_tokens = tokens_symbol if tokens is None else f"{tokens_symbol}={tokens}"
    want_batch = "B" if batch is None else f"B={batch}"
    want = f"({want_batch}, {want_tokens}, d={dim})"
    shape = tuple(x.shape)
    ok = (
        x.ndim == 3
        and shape[0] > 0
        and shape[1] > 0
        and (tokens is None or shape[1] == tokens)
        and shape[2] == dim
        and (batch is None or shape[0] == batch)
    )
    if not ok:
        raise ShapeError(f"{name} must be {want}, got {shape}")
    return int(shape[0])


def check_batch_vector(name: str, x: Tensor, batch: int) -> None:
    """Raise :class:`ShapeError` unless ``x`` is ``(B,)`` with ``B == batch``."""
    if x.ndim != 1 or x.shape[0] != batch:
        raise ShapeError(f"{name} must be (B={batch},), got {tuple(x.shape)}")
