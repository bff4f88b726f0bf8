"""How the policy network codes actions and proprioception (``policy.action_coding``).

Shapes: T steps, P proprioception width, A action width.

The environment takes an action in its own units (UR5e: an absolute TCP target ``[x, y, z, rx,
ry, rz, gripper]``); the network may predict something easier to learn, and :class:`ActionCoding`
converts both ways, so a trained checkpoint carries its coding in its config and every caller
(`lifd eval`, `lifd deploy`, `LifdPolicy`) gets environment units without knowing it.

- ``absolute``: the network predicts the action as the environment takes it.
- ``tcp_relative`` (UR5e): the position part (the first three components) is predicted
  relative to the current TCP position, read from the proprioception at ``tcp_index`` (three
  values; the rotation vector follows at ``tcp_index + 3``), and the proprioception's rotation
  vector is put in one hemisphere (:func:`canonical_rotvec`). Why: absolute targets spread
  ~10 cm over a dataset while one control step moves at most 3 cm, so on normalised targets the
  same L1 error is several times larger in metres than for a step relative to the tool.

Gripper levels: when ``gripper_levels`` is not empty, the last action component is snapped to
the nearest of them (the scripted experts only open or close; a gripper half-way is a state the
demos never show, and a policy that reads the gripper's opening in its proprioception takes it
for "holding" and closes at once; docs/experiments.md).
"""

from __future__ import annotations

import math
import os

import numpy as np
import numpy.typing as npt

from lifd.config import LifdConfig, PolicyConfig
from lifd.errors import ShapeError

__all__ = ["ActionCoding", "canonical_rotvec", "gripper_levels", "with_store_gripper_levels"]

FloatArray = npt.NDArray[np.float32]


def canonical_rotvec(rotvec: npt.ArrayLike) -> FloatArray:
    """The same rotations with rotation vectors near angle pi in one hemisphere.

    A rotation by ~pi (the tool pointing down) has two nearby rotation vectors, ``r`` and
    ``-r (2 pi - |r|) / |r|``; the robot reports either. Vectors longer than ``pi - 0.5`` whose
    ``x + y`` is negative are swapped for the other one, so the policy sees one of them.

    Args:
        rotvec: (..., 3) rotation vectors [rad].

    Returns:
        (..., 3) float32, equal rotations.
    """
    r = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    flip = (angle > math.pi - 0.5) & ((r[..., :1] + r[..., 1:2]) < 0)
    other = -r * (2 * math.pi - angle) / np.maximum(angle, 1e-9)
    return np.where(flip, other, r).astype(np.float32)


def gripper_levels(actions: npt.ArrayLike, most: int = 4) -> tuple[float, ...]:
    """The distinct gripper commands of demos (the last action component), if few.

    Args:
        actions: (T, A) demo actions.
        most: more distinct values (rounded to 1e-3) than this mean a continuous gripper.

    Returns:
        The sorted values, or ``()`` for a continuous gripper.
    """
    values = np.unique(np.round(np.asarray(actions, dtype=np.float64)[:, -1], 3))
    return tuple(float(v) for v in values) if len(values) <= most else ()


def with_store_gripper_levels(config: LifdConfig, store: str | os.PathLike[str]) -> LifdConfig:
    """``config`` with ``policy.gripper_levels`` from a demo store's actions, unless already set.

    The policy stage then trains a head that scores the levels (`lifd.do.policy`) and the
    model keeps them, so its gripper output is one of them. A store whose gripper commands are
    continuous (more than a few distinct values) leaves the config as it is. ``lifd demo``
    applies it to its expert demos; ``lifd train`` only suggests it, because a store's last
    action component may be few-valued without being a gripper command.

    Args:
        config: the whole config.
        store: the demo store the policy trains on (its ``action`` field).

    Returns:
        The config, changed only in ``policy.gripper_levels`` (never under
        ``policy.gripper_head = false``: eq. 7's regression head).
    """
    from dataclasses import replace

    from lifd.data.store import EpisodeStore

    if config.policy.gripper_levels or not config.policy.gripper_head:
        return config
    with EpisodeStore.open(store) as demos:
        parts = [demos.read(i, "action") for i in range(len(demos))]
    if not parts:
        return config
    levels = gripper_levels(np.concatenate(parts))
    return replace(config, policy=replace(config.policy, gripper_levels=levels))


class ActionCoding:
    """Environment units <-> the network's units, from a policy config.

    Args:
        config: ``action_coding``, ``tcp_index``, ``gripper_levels``, ``proprio_dim`` and
            ``action_dim``.
    """

    def __init__(self, config: PolicyConfig) -> None:
        self.relative = config.action_coding == "tcp_relative"
        self.tcp = slice(config.tcp_index, config.tcp_index + 3)
        self.rot = slice(config.tcp_index + 3, config.tcp_index + 6)
        self.levels = np.asarray(config.gripper_levels, dtype=np.float32)
        self.proprio_dim = config.proprio_dim
        self.action_dim = config.action_dim

    def encode(
        self, proprio: npt.ArrayLike, action: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Demo steps as the network learns them.

        Args:
            proprio: (T, P) or (P,) proprioception.
            action: (T, A) or (A,) environment actions.

        Returns:
            ``(proprio, action)`` in the network's units (copies, float32).
        """
        p = self._check(proprio, self.proprio_dim, "proprio")
        a = self._check(action, self.action_dim, "action")
        if self.relative:
            p[..., self.rot] = canonical_rotvec(p[..., self.rot])
            a[..., :3] -= p[..., self.tcp]
        return p, a

    def observe(self, proprio: npt.ArrayLike) -> FloatArray:
        """(P,) or (T, P) environment proprioception -> the network's input (a copy)."""
        p = self._check(proprio, self.proprio_dim, "proprio")
        if self.relative:
            p[..., self.rot] = canonical_rotvec(p[..., self.rot])
        return p

    def decode(self, proprio: npt.ArrayLike, coded: npt.ArrayLike) -> FloatArray:
        """The network's action back in environment units.

        Args:
            proprio: (P,) or (T, P) environment proprioception of the same step(s).
            coded: (A,) or (T, A) the network's (de-normalised) output.

        Returns:
            (A,) or (T, A) float32: position made absolute, gripper snapped to its levels.
        """
        p = self._check(proprio, self.proprio_dim, "proprio")
        a = self._check(coded, self.action_dim, "action")
        if self.relative:
            a[..., :3] += p[..., self.tcp]
        return self.snap(a)

    def snap(self, action: npt.ArrayLike) -> FloatArray:
        """(..., A) environment actions with the gripper snapped to the nearest level (a copy)."""
        a = np.array(action, dtype=np.float32)
        if self.levels.size:
            nearest = np.argmin(np.abs(a[..., -1:] - self.levels), axis=-1)
            a[..., -1] = self.levels[nearest]
        return a

    @staticmethod
    def _check(x: npt.ArrayLike, width: int, name: str) -> FloatArray:
        out = np.array(x, dtype=np.float32)
        if out.ndim not in (1, 2) or out.shape[-1] != width:
            raise ShapeError(f"{name} must be ({width},) or (T, {width}), got {out.shape}")
        return out
