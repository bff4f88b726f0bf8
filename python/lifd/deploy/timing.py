"""Latency compensation as Diffusion Policy does it: actions stamped from the observation time.

A policy step reads an observation captured at ``t_obs`` (host ``time.monotonic()`` seconds)
and returns one action ``(A,)`` or a chunk ``(K, A)``. Action ``k`` is meant for
``t_obs + (k + offset) * dt``: with one action per step and ``offset = 1`` that is "reach this
pose one control period after the image was taken", what an environment step does. By the
time the action exists, inference and transfer have eaten part of that budget; an action whose
time is not later than ``now + exec_latency`` can no longer be executed on time and is
**dropped** (counted). When every action of the step is late (DP's "over budget" case), the
last one is sent for the next boundary of the step grid ``t_start + n * dt`` instead (counted
as **rescheduled**), so a slow step still moves the robot, a little later than planned.

Everything here is pure (no clock, no robot), so it is unit tested exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError, NonFiniteError, ShapeError

__all__ = ["Schedule", "StepCounters", "check_action", "next_boundary", "stamp_actions"]

FloatArray = npt.NDArray[np.float64]


def check_action(action: object, dim: int, step: int) -> FloatArray:
    """A policy's output as ``(K, dim)`` float64, every value finite.

    Args:
        action: ``(dim,)`` or ``(K, dim)`` numbers (a torch tensor or numpy array).
        dim: the action width A (7 on the UR5e).
        step: the episode step, named in errors.

    Returns:
        ``(K, dim)`` float64.

    Raises:
        ShapeError: another shape, or an empty chunk.
        NonFiniteError: NaN or inf (the element and step are named).
    """
    if hasattr(action, "detach"):
        action = action.detach().cpu().numpy()
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"step {step}: the policy returned {action!r}, not numbers") from exc
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != dim or a.shape[0] < 1:
        raise ShapeError(
            f"step {step}: the policy must return ({dim},) or (K, {dim}), got {a.shape}"
        )
    bad = ~np.isfinite(a)
    if bad.any():
        k, j = (int(v) for v in np.argwhere(bad)[0])
        raise NonFiniteError(
            f"step {step}: the policy's action holds a non-finite value ({a[k, j]}) at "
            f"element {j} of action {k}: {a[k].tolist()}"
        )
    return a


def next_boundary(t_start: float, dt: float, after: float) -> float:
    """The first time ``t_start + n * dt`` (integer n >= 1) strictly later than ``after``."""
    n = max(1, math.floor((after - t_start) / dt + 1e-9) + 1)  # 1e-9: 0.3 / 0.1 < 3
    return t_start + n * dt


@dataclass(frozen=True)
class Schedule:
    """What one step sends to the robot.

    Attributes:
        times: (k,) host monotonic arrival times [s], increasing.
        actions: (k, A) the actions sent (each row an absolute target).
        dropped: late actions not sent.
        rescheduled: True when every action was late and the last one was sent for the
            next step boundary instead.
    """

    times: FloatArray
    actions: FloatArray
    dropped: int
    rescheduled: bool


def stamp_actions(
    actions: FloatArray,
    t_obs: float,
    dt: float,
    now: float,
    *,
    t_start: float,
    offset: int = 1,
    exec_latency: float = 0.01,
) -> Schedule:
    """Stamp a step's actions from the observation time and drop the late ones.

    Args:
        actions: (K, A) the step's actions, oldest first (`check_action`).
        t_obs: capture time of the observation they answer [s, host monotonic].
        dt: the policy period [s].
        now: the current host time [s].
        t_start: the episode's step grid origin [s] (for the over-budget fallback).
        offset: steps between the observation and the first action (>= 0).
        exec_latency: an action must be at least this far in the future to be sent [s].

    Returns:
        The `Schedule`.

    Raises:
        ConfigError: ``dt`` not positive, ``offset`` negative, ``exec_latency`` negative.
        ShapeError: ``actions`` not (K, A) with K >= 1.
    """
    if not dt > 0:
        raise ConfigError(f"dt must be > 0 s, got {dt}")
    if offset < 0 or exec_latency < 0:
        raise ConfigError(f"offset ({offset}) and exec_latency ({exec_latency}) must be >= 0")
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ShapeError(f"actions must be (K, A) with K >= 1, got {a.shape}")
    times = t_obs + (np.arange(a.shape[0], dtype=np.float64) + offset) * dt
    keep = times > now + exec_latency
    if keep.any():
        return Schedule(times[keep], a[keep], int((~keep).sum()), False)
    t = next_boundary(t_start, dt, now + exec_latency)
    return Schedule(np.array([t]), a[-1:], a.shape[0] - 1, True)


@dataclass
class StepCounters:
    """Running totals of an episode's (or a run's) scheduling.

    Attributes:
        steps: policy steps taken.
        sent: waypoints sent.
        dropped: late actions dropped.
        rescheduled: over-budget steps whose last action went to the next boundary.
        latencies: per step, ``send time - observation time`` [s].
    """

    steps: int = 0
    sent: int = 0
    dropped: int = 0
    rescheduled: int = 0
    latencies: list[float] = field(default_factory=list)

    def add(self, schedule: Schedule, latency: float) -> None:
        """Count one step's schedule and its observation-to-send latency [s]."""
        self.steps += 1
        self.sent += len(schedule.times)
        self.dropped += schedule.dropped
        self.rescheduled += int(schedule.rescheduled)
        self.latencies.append(float(latency))

    def merge(self, other: StepCounters) -> None:
        """Add another counter's totals to this one."""
        self.steps += other.steps
        self.sent += other.sent
        self.dropped += other.dropped
        self.rescheduled += other.rescheduled
        self.latencies.extend(other.latencies)

    def to_json(self) -> dict[str, object]:
        """The totals and the latency's p50 / p99 / max [s] (None without steps)."""
        lat = np.asarray(self.latencies, dtype=np.float64)

        def q(p: float) -> float | None:
            return float(np.percentile(lat, p)) if lat.size else None

        return {
            "steps": self.steps,
            "waypoints_sent": self.sent,
            "dropped_actions": self.dropped,
            "rescheduled_steps": self.rescheduled,
            "latency_p50": q(50),
            "latency_p99": q(99),
            "latency_max": float(lat.max()) if lat.size else None,
        }
