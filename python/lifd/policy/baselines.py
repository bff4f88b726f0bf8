"""The reference policies reported beside a trained one: hold, uniform random, scripted expert.

One set, used by ``lifd eval`` (through an environment: ``for_env``) and by ``lifd deploy``
(from the observation alone). Each follows `lifd.policy.protocol.Policy`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError
from lifd.policy.protocol import Action, Observation

__all__ = ["UR5E_HOLD", "ExpertPolicy", "HoldPolicy", "RandomPolicy"]

UR5E_HOLD = slice(6, 13)
"""Where a UR5e proprio vector ``(13,)`` holds the TCP pose and opening (an action's layout)."""


class HoldPolicy:
    """Trivially bad baseline: hold the action read at the episode's first step.

    Args:
        start: the action to hold, read from the first observation of an episode.
    """

    def __init__(self, start: Callable[[Observation], Action]) -> None:
        self._start = start
        self._hold: Action | None = None

    @classmethod
    def for_env(cls, env: Any) -> HoldPolicy:  # noqa: ANN401 - a lifd.eval.envs.EvalEnv
        """Hold the pose the environment started in (its ``hold_action()``), gripper unchanged."""
        return cls(lambda _observation: np.asarray(env.hold_action(), dtype=np.float32))

    @classmethod
    def from_proprio(cls, part: slice = UR5E_HOLD) -> HoldPolicy:
        """Hold ``proprio[part]`` of the first observation (a UR5e: its TCP pose and opening)."""
        return cls(lambda observation: np.asarray(observation["proprio"], np.float32)[part])

    def reset(self, instruction: str | None = None) -> None:
        """Forget the held action; the next ``act`` reads it again."""
        del instruction
        self._hold = None

    def act(self, observation: Observation) -> Action:
        """(A,) the action read at the episode's first step."""
        if self._hold is None:
            self._hold = np.array(self._start(observation), dtype=np.float32)
        return self._hold.copy()


class RandomPolicy:
    """Trivially bad baseline: actions uniform in an action box.

    Args:
        low, high: (A,) the box.
        seed: the generator's seed (re-seeded per episode by `seed`).
    """

    def __init__(self, low: npt.ArrayLike, high: npt.ArrayLike, seed: int = 0) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self._rng = np.random.default_rng(seed)

    @classmethod
    def for_env(cls, env: Any, seed: int = 0) -> RandomPolicy:  # noqa: ANN401 - an EvalEnv
        """Uniform in the environment's ``action_low`` .. ``action_high``."""
        return cls(env.action_low, env.action_high, seed)

    def seed(self, seed: int) -> None:
        """Re-seed for an episode (the same episode draws the same actions)."""
        self._rng = np.random.default_rng([seed, 0x5EED])

    def reset(self, instruction: str | None = None) -> None:
        """Nothing to clear."""
        del instruction

    def act(self, observation: Observation) -> Action:
        """(A,) a uniform draw in ``[low, high]``."""
        del observation
        return self._rng.uniform(self.low, self.high).astype(np.float32)


class ExpertPolicy:
    """A suite's scripted expert as a policy (UR5e: `lifd.envs.ur5e.experts.ScriptedExpert`).

    It reads the simulator's privileged state, not the image: an upper reference, not a
    learned policy.

    Args:
        expert: the expert (``reset()``, ``act(raw_observation)``).
        raw: the simulator's current raw observation, read at every step.
    """

    def __init__(self, expert: Any, raw: Callable[[], Any]) -> None:  # noqa: ANN401
        self.expert = expert
        self._raw = raw

    @classmethod
    def for_env(cls, env: Any) -> ExpertPolicy:  # noqa: ANN401 - a lifd.eval.envs.SuiteEvalEnv
        """The expert of a suite environment (its ``make_expert()`` and ``raw_observation``).

        Raises:
            ConfigError: an environment without a scripted expert.
        """
        make = getattr(env, "make_expert", None)
        if make is None:
            raise ConfigError(f"the scripted expert needs a suite environment, got {type(env)}")
        return cls(make(), lambda: env.raw_observation)

    def reset(self, instruction: str | None = None) -> None:
        """Plan from the current state (call after the environment's reset)."""
        del instruction
        self.expert.reset()

    def act(self, observation: Observation) -> Action:
        """(A,) the expert's next action, in the suite's layout."""
        del observation
        return np.asarray(self.expert.act(self._raw()), dtype=np.float32)
