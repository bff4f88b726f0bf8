"""The Scene Contradiction Index (paper eq. 19, docs/design.md §4), computed by the Rust core.

``c_t = (1/M) Σ_m cos(ŝ_{t,Π_t(m)}, s*_{t,m})`` with ``Π_t`` the Hungarian assignment of teacher
tokens to generated tokens that minimises total cosine distance, and
``SCI = 1 - mean_{t ≥ W} c_t`` (0-based steps; the paper's 1-based ``t = W+1..H``), ``W = 10``.

With ``M_gen != M_teacher`` the smaller set is matched into the larger and ``c_t`` averages the
``min(M_gen, M_teacher)`` matched pairs (our reading; the paper uses equal counts).

Inputs are numpy arrays read in place (any strides, float32 or float64; torch CPU tensors go
through ``np.asarray`` without a copy). A batch that does not fit in memory streams episode by
episode through :func:`stream_scene_contradiction`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from lifd import _core
from lifd.errors import InvalidInputError, ShapeError

__all__ = [
    "DEFAULT_WARMUP",
    "EpisodeSci",
    "MaskProtocol",
    "MaskSummary",
    "TaskMean",
    "linear_sum_assignment",
    "mask_summary",
    "scene_contradiction",
    "scene_contradiction_batch",
    "stream_scene_contradiction",
    "task_mean",
]

DEFAULT_WARMUP = 10
"""The paper's warm-up ``W``: steps before it are left out of the SCI."""


@dataclass(frozen=True)
class EpisodeSci:
    """The SCI of one episode.

    Attributes:
        c: (H,) float64 matched cosine ``c_t`` per step.
        sci: ``1 - mean(c[warmup:])``.
        warmup: the ``W`` used.
        permutation: (H, M_teacher) int64, the generated token matched to each teacher token
            (-1 where unmatched), when asked for; else None.
        shortcut_steps: steps whose assignment needed no solver (every row's best column was
            distinct, which is then provably optimal).
    """

    c: NDArray[np.float64]
    sci: float
    warmup: int
    permutation: NDArray[np.int64] | None = None
    shortcut_steps: int = 0

    @property
    def stepwise(self) -> NDArray[np.float64]:
        """(H,) stepwise ``SCI_t = 1 - c_t``."""
        return 1.0 - self.c


def _array(x: ArrayLike) -> NDArray[np.floating]:
    # No dtype: the core checks it and names a wrong one, instead of silently casting.
    return x if isinstance(x, np.ndarray) else np.asarray(x)


def scene_contradiction(
    generated: ArrayLike,
    teacher: ArrayLike,
    *,
    warmup: int = DEFAULT_WARMUP,
    return_permutation: bool = False,
) -> EpisodeSci:
    """SCI of one episode.

    Args:
        generated: (H, M_gen, d) float32 or float64 generated scene tokens ``Ŝ_t``.
        teacher: (H, M_teacher, d), same dtype: the frozen teacher's ``S*_t``.
        warmup: ``W``; the episode needs ``H > W``.
        return_permutation: also return ``Π_t``.

    Returns:
        The episode's :class:`EpisodeSci`.

    Raises:
        ShapeError: wrong ranks, mismatched ``H`` or ``d``, or an empty axis.
        NonFiniteError: a NaN or inf token (the message names episode, step and token).
        ZeroNormError: a token of zero norm.
        InvalidDtypeError: a dtype other than float32/float64, or the two dtypes differ.
        InvalidInputError: ``H <= W``.
    """
    g, t = _array(generated), _array(teacher)
    if g.ndim != 3 or t.ndim != 3:
        raise ShapeError(
            f"scene_contradiction takes one episode, (H, M, d) each; got generated {g.shape} "
            f"and teacher {t.shape} (use scene_contradiction_batch for (B, H, M, d))"
        )
    return scene_contradiction_batch(
        g[None], t[None], warmup=warmup, return_permutation=return_permutation
    )[0]


def scene_contradiction_batch(
    generated: ArrayLike,
    teacher: ArrayLike,
    *,
    warmup: int = DEFAULT_WARMUP,
    return_permutation: bool = False,
) -> list[EpisodeSci]:
    """SCI of a batch of equally long episodes in one native call (threads over all steps).

    Args:
        generated: (B, H, M_gen, d) float32 or float64.
        teacher: (B, H, M_teacher, d), same dtype.
        warmup: ``W``; episodes need ``H > W``.
        return_permutation: also return ``Π_t``.

    Returns:
        One :class:`EpisodeSci` per episode.

    Raises:
        The same errors as :func:`scene_contradiction`.
    """
    g, t = _array(generated), _array(teacher)
    if g.ndim != 4 or t.ndim != 4:
        raise ShapeError(
            f"scene_contradiction_batch takes (B, H, M, d) each; got generated {g.shape} "
            f"and teacher {t.shape}"
        )
    if warmup < 0:
        raise InvalidInputError(f"warmup must be >= 0, got {warmup}")
    if g.shape[1] <= warmup and g.size and t.size:
        raise InvalidInputError(
            f"episodes of H = {g.shape[1]} steps leave no step after the warm-up W = {warmup}; "
            "SCI needs H > W"
        )
    c, perm, shortcut = _core.matched_cosine(g, t, return_permutation)
    scis = _core.sci_from_cosine(c, warmup)
    return [
        EpisodeSci(
            c=c[b],
            sci=float(scis[b]),
            warmup=warmup,
            permutation=None if perm is None else perm[b],
            shortcut_steps=int(shortcut[b].sum()),
        )
        for b in range(c.shape[0])
    ]


def stream_scene_contradiction(
    episodes: Iterable[tuple[ArrayLike, ArrayLike]],
    *,
    warmup: int = DEFAULT_WARMUP,
    return_permutation: bool = False,
    progress: bool = False,
) -> Iterator[EpisodeSci]:
    """SCI of episodes one at a time, so the whole set never needs to be in memory.

    Args:
        episodes: ``(generated (H, M_gen, d), teacher (H, M_teacher, d))`` pairs; ``H`` may
            differ between episodes. Memory-mapped arrays (``np.load(..., mmap_mode="r")``)
            are read in place.
        warmup: ``W``.
        return_permutation: also return ``Π_t``.
        progress: show a progress bar (tqdm, on stderr).

    Yields:
        One :class:`EpisodeSci` per episode, in order.
    """
    source: Iterable[tuple[ArrayLike, ArrayLike]] = episodes
    if progress:
        source = tqdm(episodes, desc="SCI", unit="episode")
    for generated, teacher in source:
        yield scene_contradiction(
            generated, teacher, warmup=warmup, return_permutation=return_permutation
        )


def linear_sum_assignment(
    cost: ArrayLike, maximize: bool = False
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Exact rectangular linear sum assignment (shortest augmenting path, f64 accumulation).

    Args:
        cost: (R, C) float32 or float64; +inf forbids a pair.
        maximize: maximise the total instead.

    Returns:
        ``(row_ind, col_ind)``, int64 of length ``min(R, C)``, rows ascending — the layout and
        optimum of ``scipy.optimize.linear_sum_assignment``.

    Raises:
        NonFiniteError: NaN or -inf (+inf when maximising).
        InfeasibleAssignmentError: every complete assignment uses a forbidden pair.
    """
    return _core.linear_sum_assignment(_array(cost), maximize)


@dataclass(frozen=True)
class MaskProtocol:
    """Steps read by the ROI-mask summary; the defaults are the paper's (appendix B).

    Attributes:
        pre: steps averaged into ``SCI_pre``.
        mask: steps averaged into the masked level.
        release: the last masked step; recovery is searched after it.
        tolerance: recovered once ``SCI_t <= tolerance · SCI_pre``.
    """

    pre: tuple[int, ...] = (0, 4, 8)
    mask: tuple[int, ...] = (12, 16, 20, 24)
    release: int = 24
    tolerance: float = 1.2


@dataclass(frozen=True)
class MaskSummary:
    """ROI-mask summaries of one stepwise SCI curve.

    Attributes:
        sci_pre: mean ``SCI_t`` over the pre-mask steps.
        delta_mask: ``ΔSCI_mask``, the masked mean minus ``sci_pre``.
        recovery_step: first step after release with ``SCI_t <= tolerance · SCI_pre``.
        t_rec: ``recovery_step - release``; None when the curve never recovers.
    """

    sci_pre: float
    delta_mask: float
    recovery_step: int | None
    t_rec: int | None


def mask_summary(stepwise: ArrayLike, protocol: MaskProtocol = MaskProtocol()) -> MaskSummary:
    """``SCI_pre``, ``ΔSCI_mask``, recovery step and ``T_rec`` of a stepwise SCI curve.

    Args:
        stepwise: (H,) ``SCI_t = 1 - c_t`` (e.g. :attr:`EpisodeSci.stepwise`).
        protocol: which steps to read.

    Returns:
        The :class:`MaskSummary`.

    Raises:
        InvalidInputError: a step outside the episode, an empty step set, a bad tolerance.
        NonFiniteError: a NaN or inf in the curve.
    """
    curve = np.ascontiguousarray(stepwise, dtype=np.float64)
    if curve.ndim != 1:
        raise ShapeError(f"stepwise SCI must be (H,), got shape {curve.shape}")
    pre, delta, step, t_rec = _core.mask_summary(
        curve, list(protocol.pre), list(protocol.mask), protocol.release, protocol.tolerance
    )
    return MaskSummary(sci_pre=pre, delta_mask=delta, recovery_step=step, t_rec=t_rec)


@dataclass(frozen=True)
class TaskMean:
    """A task-balanced mean.

    Attributes:
        overall: the mean of the per-task means.
        per_task: ``{task: (mean, count)}`` in order of first appearance.
    """

    overall: float
    per_task: dict[str, tuple[float, int]] = field(default_factory=dict)


def task_mean(values: Sequence[float], tasks: Sequence[str]) -> TaskMean:
    """Average within each task, then equally across tasks (the paper's SCI aggregation).

    Args:
        values: one value per rollout (e.g. each rollout's SCI).
        tasks: one task label per rollout.

    Returns:
        The :class:`TaskMean`.

    Raises:
        ShapeError: lengths differ or nothing is given.
        NonFiniteError: a NaN or inf value.
    """
    overall, per_task = _core.task_mean([float(v) for v in values], [str(t) for t in tasks])
    return TaskMean(overall=overall, per_task={k: (m, n) for k, m, n in per_task})
