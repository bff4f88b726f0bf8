"""Matched episodes: the same (seed, task, rollout) gives the same episode to every method.

The paper compares methods on the same evaluation episodes (a matched control arm: the memory
zeroing runs, the ablations and Staged vs Joint differ from their control only in the thing
tested). An episode is named by ``(base seed s, task, rollout index i)``; its reset seed is a
hash of the three, so it does not depend on how many tasks or rollouts a run has, on the
order in which workers pick episodes up, or on Python's per-process string hashing.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from lifd.errors import ConfigError

__all__ = ["EpisodeKey", "episode_plan", "episode_seed"]

_SEED_BITS = 31


def _check_count(name: str, value: object, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        kind = "positive" if low > 0 else "non-negative"
        raise ConfigError(f"{name} must be a {kind} integer, got {value!r}")


def episode_seed(base_seed: int, task: str, index: int) -> int:
    """The reset seed of rollout ``index`` of ``task`` under base seed ``base_seed``.

    Args:
        base_seed: the evaluation seed ``s`` (``0 .. seeds - 1`` in a run).
        task: the task name (case-sensitive, e.g. ``"OM"``).
        index: the rollout number within ``(s, task)``, from 0.

    Returns:
        An int in ``[0, 2**31)``: the first 31 bits of BLAKE2b over ``"s/task/index"``.

    Raises:
        ConfigError: a negative seed or index, or an empty task name.
    """
    _check_count("base_seed", base_seed, 0)
    _check_count("index", index, 0)
    name: object = task
    if not isinstance(name, str) or not name:
        raise ConfigError(f"task must be a non-empty string, got {task!r}")
    digest = hashlib.blake2b(f"{base_seed}/{task}/{index}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << _SEED_BITS) - 1)


@dataclass(frozen=True)
class EpisodeKey:
    """One evaluation episode.

    Attributes:
        task: task name.
        seed_index: the base seed ``s``.
        rollout: the rollout index ``i`` within ``(s, task)``.
        seed: the environment's reset seed, :func:`episode_seed` of the three.
    """

    task: str
    seed_index: int
    rollout: int
    seed: int

    @property
    def name(self) -> str:
        """A file-name-safe label, e.g. ``"OM_s0_r3"``."""
        return f"{self.task}_s{self.seed_index}_r{self.rollout}"


def episode_plan(tasks: Sequence[str], seeds: int, rollouts: int) -> list[EpisodeKey]:
    """Every episode of a run, ordered by task, then seed, then rollout.

    Args:
        tasks: task names (distinct).
        seeds: number of base seeds S (seeds ``0 .. S-1``).
        rollouts: rollouts N per task and seed.

    Returns:
        ``len(tasks) * S * N`` :class:`EpisodeKey` s.

    Raises:
        ConfigError: no task, repeated tasks, or a count below 1.
    """
    if not tasks:
        raise ConfigError("at least one task is needed")
    if len(set(tasks)) != len(tasks):
        raise ConfigError(f"tasks must be distinct, got {list(tasks)}")
    _check_count("seeds", seeds, 1)
    _check_count("rollouts", rollouts, 1)
    return [
        EpisodeKey(task, s, i, episode_seed(s, task, i))
        for task in tasks
        for s in range(seeds)
        for i in range(rollouts)
    ]
