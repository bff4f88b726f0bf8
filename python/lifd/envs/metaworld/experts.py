"""MetaWorld's scripted experts (the policies the package ships), behind one small interface.

Each v3 task has a hand-written policy in ``metaworld.policies`` that reads the 39-d
goal-observable state and returns the 4-d action. `MetaWorldExpert` binds one to a
`lifd.envs.metaworld.env.MetaWorldEnv`; the policies are stateless, so ``reset`` has nothing
to forget. Their ``warnings.warn`` calls (gains that saturate the action) are silenced here.
How reliable each is: `lifd.envs.metaworld.tasks.UNRELIABLE_EXPERTS`.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.envs.metaworld.env import MetaWorldEnv, Obs
from lifd.envs.metaworld.tasks import UNRELIABLE_EXPERTS, resolve_task
from lifd.errors import ConfigError, ShapeError

__all__ = ["MetaWorldExpert", "expert_policy"]


def expert_policy(task: str) -> Any:  # noqa: ANN401 (a metaworld.policies.policy.Policy)
    """A new instance of the benchmark's scripted policy of ``task``.

    Raises:
        ConfigError: An unknown task (or one without a policy).
    """
    name = resolve_task(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policies = importlib.import_module("metaworld.policies")
    try:
        return policies.ENV_POLICY_MAP[name]()
    except KeyError:
        raise ConfigError(f"metaworld ships no scripted policy for {name!r}") from None


class MetaWorldExpert:
    """The scripted expert of an env's task.

    Args:
        env: the environment it acts in (its task picks the policy).

    Attributes:
        task: the task name.
        reliable: whether the task is not in `UNRELIABLE_EXPERTS`.
    """

    def __init__(self, env: MetaWorldEnv) -> None:
        self.task = env.task
        self.reliable = self.task not in UNRELIABLE_EXPERTS
        self._policy = expert_policy(self.task)

    def reset(self) -> None:
        """Start a new episode (the policies keep no state between steps)."""

    def act(self, obs: Obs | npt.ArrayLike) -> npt.NDArray[np.float32]:
        """The next action for an observation of the env.

        Args:
            obs: the env's observation dict (its ``state`` entry is read), or the ``(39,)``
                state itself.

        Returns:
            ``(4,)`` float32 ``[dx, dy, dz, grip]`` clipped to ``[-1, 1]``.
        """
        state = obs["state"] if isinstance(obs, dict) else obs
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (39,):
            raise ShapeError(f"the expert reads the (39,) benchmark state, got shape {s.shape}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            action = self._policy.get_action(s)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
