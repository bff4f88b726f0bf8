"""Per-element standardisation statistics of token tensors (the scene and LST normalisers).

Shapes: S samples, then any element shape E (for tokens, (N, d) or (M, d)).

The LST and the teacher's scene tokens are a large per-token pattern every scene shares plus a
small part that differs between scenes (where the block is). Linear probes see the small part
only once each element is standardised; so do the networks that read these tokens
(:meth:`lifd.imagine.model.Imagine.set_condition_statistics`,
:meth:`lifd.focus.slots.SceneReadout.set_scene_statistics`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lifd.errors import InvalidInputError

__all__ = ["SPREAD_FLOOR", "element_statistics"]

SPREAD_FLOOR = 0.01
"""A spread below this fraction of the mean spread is raised to it, so that elements which
barely vary between samples are not blown up into noise."""


@torch.no_grad()
def element_statistics(samples: Tensor, what: str = "samples") -> tuple[Tensor, Tensor]:
    """The mean and the floored spread of every element over the samples.

    Args:
        samples: (S, *E) with S >= 2, all finite.
        what: how errors name the input.

    Returns:
        ``(mean, spread)``, each (*E) float64: the population standard deviation, raised to
        :data:`SPREAD_FLOOR` times its mean where smaller.

    Raises:
        InvalidInputError: fewer than 2 samples or a non-finite value.
    """
    if samples.ndim < 1 or samples.shape[0] < 2 or not bool(torch.isfinite(samples).all()):
        raise InvalidInputError(f"{what} statistics need >= 2 finite samples")
    x = samples.to(torch.float64)
    spread = x.std(0, correction=0)
    floor = max(SPREAD_FLOOR * float(spread.mean()), 1e-12)
    return x.mean(0), spread.clamp(min=floor)
