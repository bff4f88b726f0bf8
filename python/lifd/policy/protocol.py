"""What evaluation and deployment ask of a policy: ``reset`` and ``act``.

A `Policy` is anything with ``reset(instruction=None)`` and ``act(observation) -> action``. The
observation is ``{"rgb": (H, W, 3) uint8, "proprio": (P,) float32, "instruction": str}`` (plus,
from the simulated UR5e's camera only, ``"scene"``: the world's state); the action is ``(A,)``
in the demo store's units (UR5e: the absolute TCP target ``[x, y, z, rx, ry, rz, gripper]``),
or a ``(K, A)`` chunk where the caller accepts one. Optional parts, used when present:

- ``seed(int)``: called with the episode's reset seed before ``reset``, so a stochastic policy
  draws the same noise for the same episode in every arm of a comparison;
- ``zero_memory()``: the memory-zeroing intervention;
- ``diagnostics``: a mapping (or object) holding the last generated scene tokens ``Ŝ_t``
  ``(M, d)`` as ``scene`` (`lifd.policy.agent.PolicyDiagnostics`; see `scene_tokens`), read
  for the SCI.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from lifd.errors import ShapeError

__all__ = ["Action", "Observation", "Policy", "scene_tokens"]

Observation = dict[str, Any]
"""One step's observation (see the module docstring)."""
Action = npt.NDArray[np.float32]
"""(A,) one action, in the demo store's units."""


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy (see the module docstring for the optional parts)."""

    def reset(self, instruction: str | None = None) -> None:
        """Start an episode (clears memory)."""
        ...

    def act(self, observation: Observation) -> Any:  # noqa: ANN401 - (A,) or (K, A), array or tensor
        """(A,) the action for one observation (or a (K, A) chunk)."""
        ...


_TOKEN_KEYS = ("scene", "scene_tokens", "s_hat", "generated")


def scene_tokens(policy: object) -> npt.NDArray[np.float32] | None:
    """The last generated scene tokens ``Ŝ_t`` of a policy, ``(M, d)`` float32, if it has them.

    Looks at ``policy.diagnostics``: a mapping with one of the keys ``scene`` (what
    `lifd.policy.agent.PolicyDiagnostics` has), ``scene_tokens``, ``s_hat``, ``generated``, or an
    object with such an attribute; torch tensors are detached and moved to
    the CPU, a leading batch axis of 1 is dropped.

    Returns:
        ``(M, d)`` float32, or None when the policy exposes no tokens.

    Raises:
        ShapeError: tokens that are not ``(M, d)`` (or ``(1, M, d)``).
    """
    diag = getattr(policy, "diagnostics", None)
    if diag is None:
        return None
    value: Any = None
    for key in _TOKEN_KEYS:
        value = diag.get(key) if isinstance(diag, Mapping) else getattr(diag, key, None)
        if value is not None:
            break
    if value is None:
        return None
    if hasattr(value, "detach"):
        value = value.detach().float().cpu().numpy()
    arr = np.asarray(value, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ShapeError(f"policy.diagnostics scene tokens must be (M, d), got {arr.shape}")
    return arr
