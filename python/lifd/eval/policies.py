"""What evaluation asks of a policy, and the reference policies reported beside a trained one.

A :class:`Policy` is anything with ``reset(instruction=None)`` and ``act(observation) ->
action``; the observation is ``{"rgb": (H, W, 3) uint8, "proprio": (P,) float32,
"instruction": str}`` (`lifd.eval.envs`), the action ``(A,)`` in the demo store's units.
Optional parts, used when present:

- ``seed(int)``: called with the episode's reset seed before ``reset``, so a stochastic policy
  draws the same noise for the same episode in every arm of a comparison;
- ``zero_memory()``: the memory-zeroing intervention;
- ``diagnostics``: a mapping (or object) holding the last generated scene tokens ``Ŝ_t``
  ``(M, d)`` as ``scene`` (`lifd.do.agent.PolicyDiagnostics`; see :func:`scene_tokens`),
  read for the SCI.

Policies are built per environment by a factory ``(env) -> Policy``; :class:`PolicySpec` is the
picklable factory for the named ones (``expert``, ``hold``, ``random``, a checkpoint folder),
so worker processes can rebuild them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError, ShapeError
from lifd.eval.envs import EvalEnv, Observation, SuiteEvalEnv

__all__ = [
    "BASELINES",
    "ExpertPolicy",
    "HoldPolicy",
    "Policy",
    "PolicyFactory",
    "PolicySpec",
    "RandomPolicy",
    "may_have",
    "scene_tokens",
]

Action = npt.NDArray[np.float32]


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy (see the module docstring for the optional parts)."""

    def reset(self, instruction: str | None = None) -> None:
        """Start an episode (clears memory)."""
        ...

    def act(self, observation: Observation) -> Action:
        """(A,) the action for one observation."""
        ...


PolicyFactory = Callable[[EvalEnv], Policy]
"""Builds the policy for one environment (picklable when rollouts run in worker processes)."""

_TOKEN_KEYS = ("scene", "scene_tokens", "s_hat", "generated")


def scene_tokens(policy: object) -> npt.NDArray[np.float32] | None:
    """The last generated scene tokens ``Ŝ_t`` of a policy, ``(M, d)`` float32, if it has them.

    Looks at ``policy.diagnostics``: a mapping with one of the keys ``scene`` (what
    `lifd.do.agent.PolicyDiagnostics` has), ``scene_tokens``, ``s_hat``, ``generated``, or an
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


class HoldPolicy:
    """Trivially bad baseline: hold the pose the episode started in, gripper unchanged.

    Args:
        env: the environment (its :meth:`EvalEnv.hold_action` gives the start pose).
    """

    def __init__(self, env: EvalEnv) -> None:
        self.env = env
        self._hold: Action | None = None

    def reset(self, instruction: str | None = None) -> None:
        """Forget the held pose; the next ``act`` reads the current one."""
        del instruction
        self._hold = None

    def act(self, observation: Observation) -> Action:
        """(A,) the pose of the first step of the episode."""
        del observation
        if self._hold is None:
            self._hold = self.env.hold_action()
        return self._hold.copy()


class RandomPolicy:
    """Trivially bad baseline: actions uniform in the environment's action bounds.

    Args:
        env: the environment (its ``action_low`` / ``action_high``).
        seed: the generator's seed (re-seeded per episode by :meth:`seed`).
    """

    def __init__(self, env: EvalEnv, seed: int = 0) -> None:
        self.env = env
        self._rng = np.random.default_rng(seed)

    def seed(self, seed: int) -> None:
        """Re-seed for an episode (the same episode draws the same actions)."""
        self._rng = np.random.default_rng([seed, 0x5EED])

    def reset(self, instruction: str | None = None) -> None:
        """Nothing to clear."""
        del instruction

    def act(self, observation: Observation) -> Action:
        """(A,) a uniform draw in ``[action_low, action_high]``."""
        del observation
        low, high = self.env.action_low, self.env.action_high
        return self._rng.uniform(low, high).astype(np.float32)


class ExpertPolicy:
    """The suite's scripted expert (UR5e: `lifd.envs.ur5e.experts.ScriptedExpert`) as a policy.

    It reads the simulator's privileged state, not the image: an upper reference, not a
    learned policy.

    Args:
        env: a :class:`~lifd.eval.envs.SuiteEvalEnv`.

    Raises:
        ConfigError: another kind of environment.
    """

    def __init__(self, env: EvalEnv) -> None:
        if not isinstance(env, SuiteEvalEnv):
            raise ConfigError(f"the scripted expert needs a suite environment, got {type(env)}")
        self.env = env
        self.expert = env.make_expert()

    def reset(self, instruction: str | None = None) -> None:
        """Plan from the current state (call after the environment's reset)."""
        del instruction
        self.expert.reset()

    def act(self, observation: Observation) -> Action:
        """(A,) the expert's next action, in the suite's layout."""
        del observation
        return np.asarray(self.expert.act(self.env.raw_observation), dtype=np.float32)


BASELINES: dict[str, Callable[[EvalEnv], Policy]] = {
    "expert": ExpertPolicy,
    "hold": HoldPolicy,
    "random": RandomPolicy,
}
"""The named reference policies."""


@dataclass(frozen=True)
class PolicySpec:
    """A picklable policy factory: a baseline name or a checkpoint folder.

    Attributes:
        name: ``expert``, ``hold``, ``random`` or a checkpoint folder's path.
        steps: J, RF integration steps (checkpoints only; None: the policy's default).
        device: torch device for checkpoints (``cpu``, ``cuda``).
    """

    name: str
    steps: int | None = None
    device: str = "cpu"

    @property
    def is_checkpoint(self) -> bool:
        """Whether ``name`` is a checkpoint folder rather than a baseline."""
        return self.name not in BASELINES

    @property
    def label(self) -> str:
        """The name shown in tables (a checkpoint's folder name)."""
        return Path(self.name).name if self.is_checkpoint else self.name

    def check(self) -> None:
        """Fail early on a missing checkpoint folder (raises `lifd.errors.ConfigError`)."""
        if self.is_checkpoint and not Path(self.name).is_dir():
            raise ConfigError(
                f"--policy {self.name!r} is neither a baseline ({', '.join(BASELINES)}) nor a "
                "checkpoint folder"
            )

    def __call__(self, env: EvalEnv) -> Policy:
        """Build the policy for ``env``."""
        if not self.is_checkpoint:
            return BASELINES[self.name](env)
        from lifd.eval.checkpoint import load_policy

        return load_policy(self.name, steps=self.steps, device=self.device)


def may_have(factory: PolicyFactory, attribute: str) -> bool:
    """Whether the policies a factory builds can have ``attribute`` (checked before any run).

    False only when it is known not to: a policy class without it, or a baseline
    :class:`PolicySpec` whose class lacks it. Checkpoints and other factories give True.
    """
    if isinstance(factory, PolicySpec):
        if factory.is_checkpoint:
            return True
        factory = BASELINES[factory.name]
    if isinstance(factory, type):
        return hasattr(factory, attribute)
    return True
