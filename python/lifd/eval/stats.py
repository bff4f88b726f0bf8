"""Success (or any per-rollout score) as mean ± standard error, per task and per suite.

docs/design.md §6 and paper appendix B: results are mean ± SE over S seeds x N rollouts per
task, and a suite's average is the mean of its task means. Our readings, where the paper leaves
room:

- **Task mean** is the mean over all ``S * N`` rollouts (with equal N per seed this is also the
  mean of the per-seed rates).
- **Task SE**, with ``S >= 2`` seeds: the standard error of the per-seed means,
  ``std(r_s, ddof=1) / sqrt(S)`` (the paper's "SE across three seeds"). With one seed it falls
  back to the rollout-level SE ``std(x, ddof=1) / sqrt(N)``; with a single rollout it is
  undefined (NaN, ``null`` in JSON).
- **Suite average**: the mean of the task means. Its SE, with ``S >= 2``: per seed, average the
  task means of that seed equally, then take the SE of those S values. With one seed: the task
  SEs combined as independent, ``sqrt(sum se_k^2) / K``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lifd.errors import InvalidInputError, NonFiniteError

__all__ = ["MeanSE", "mean_se", "suite_average", "task_stat"]

Scored = Sequence[tuple[int, float]]
"""``(seed index, value)`` per rollout; success is 1.0 or 0.0."""


@dataclass(frozen=True)
class MeanSE:
    """A mean with its standard error.

    Attributes:
        mean: the mean.
        se: the standard error (NaN when undefined, e.g. one sample).
        n: the number of rollouts behind the mean.
        per_seed: ``{seed index: mean of that seed}``, ascending seeds.
    """

    mean: float
    se: float
    n: int
    per_seed: dict[int, float]

    def to_json(self) -> dict[str, object]:
        """``{"mean", "se", "n", "per_seed"}`` with NaN written as None."""
        return {
            "mean": _finite_or_none(self.mean),
            "se": _finite_or_none(self.se),
            "n": self.n,
            "per_seed": {str(k): _finite_or_none(v) for k, v in self.per_seed.items()},
        }

    def text(self, scale: float = 100.0, digits: int = 1) -> str:
        """``"mean ± se"`` after multiplying by ``scale`` (percent by default)."""
        m = f"{self.mean * scale:.{digits}f}"
        return m if math.isnan(self.se) else f"{m} ± {self.se * scale:.{digits}f}"


def _finite_or_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1) / sqrt(n)`` of a sample.

    Args:
        values: n >= 1 finite numbers.

    Returns:
        ``(mean, se)``; se is NaN when n == 1.

    Raises:
        InvalidInputError: an empty sample.
        NonFiniteError: NaN or inf in it.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise InvalidInputError(f"mean_se needs a non-empty 1-d sample, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise NonFiniteError(f"mean_se: the sample holds NaN or inf: {x.tolist()}")
    if x.size == 1:
        return float(x[0]), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))


def _per_seed(scored: Scored) -> dict[int, list[float]]:
    groups: dict[int, list[float]] = {}
    for seed, value in scored:
        groups.setdefault(int(seed), []).append(float(value))
    return dict(sorted(groups.items()))


def task_stat(scored: Scored) -> MeanSE:
    """One task's mean ± SE (see the module docstring for the SE rule).

    Args:
        scored: ``(seed index, value)`` per rollout.

    Returns:
        The task's :class:`MeanSE`.

    Raises:
        InvalidInputError: no rollouts.
        NonFiniteError: a NaN or inf value.
    """
    if not scored:
        raise InvalidInputError("task_stat needs at least one rollout")
    groups = _per_seed(scored)
    everything = [v for vs in groups.values() for v in vs]
    mean, rollout_se = mean_se(everything)
    per_seed = {s: float(np.mean(vs)) for s, vs in groups.items()}
    se = mean_se(list(per_seed.values()))[1] if len(groups) >= 2 else rollout_se
    return MeanSE(mean=mean, se=se, n=len(everything), per_seed=per_seed)


def suite_average(per_task: Mapping[str, MeanSE]) -> MeanSE:
    """The mean of task means, with the SE of the module docstring.

    Args:
        per_task: ``{task: its MeanSE}`` (from :func:`task_stat`), at least one.

    Returns:
        A :class:`MeanSE` whose ``per_seed`` holds the task-balanced mean of each seed that
        every task has.

    Raises:
        InvalidInputError: no tasks.
    """
    if not per_task:
        raise InvalidInputError("suite_average needs at least one task")
    stats = list(per_task.values())
    mean = float(np.mean([s.mean for s in stats]))
    n = sum(s.n for s in stats)
    shared = sorted(set.intersection(*(set(s.per_seed) for s in stats)))
    per_seed = {k: float(np.mean([s.per_seed[k] for s in stats])) for k in shared}
    if len(shared) >= 2:
        se = mean_se(list(per_seed.values()))[1]
    else:
        ses = np.array([s.se for s in stats])
        se = float(math.sqrt(float(np.sum(ses**2))) / len(stats))
    return MeanSE(mean=mean, se=se, n=n, per_seed=per_seed)
