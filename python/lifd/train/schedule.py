"""Learning-rate schedule shared by the training stages."""

from __future__ import annotations

import math
from collections.abc import Callable

from lifd.config import LifdConfig

__all__ = ["warmup_cosine"]


def warmup_cosine(config: LifdConfig, steps: int) -> Callable[[int], float]:
    """LR factor per step for ``LambdaLR``: linear warm-up, then cosine decay to 0.

    The warm-up lasts ``config.train.warmup_steps`` but at most a tenth of the run, so short
    runs still spend most of their steps at a useful rate.

    Args:
        config: reads ``train.warmup_steps``.
        steps: total optimiser steps of the run.

    Returns:
        ``step -> factor`` in (0, 1].
    """
    warmup = min(config.train.warmup_steps, max(steps // 10, 1))

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(steps - warmup, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return factor
