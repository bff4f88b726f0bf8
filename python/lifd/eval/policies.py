"""The policies ``lifd eval`` builds per environment: baselines by name, or a checkpoint folder.

Policies follow `lifd.policy.protocol.Policy`. They are built per environment by a factory
``(env) -> Policy``; `PolicySpec` is the picklable factory for the named ones (``expert``,
``hold``, ``random``, a checkpoint folder), so worker processes can rebuild them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from lifd.errors import ConfigError
from lifd.eval.envs import EvalEnv
from lifd.policy.baselines import ExpertPolicy, HoldPolicy, RandomPolicy
from lifd.policy.protocol import Policy

__all__ = ["BASELINES", "PolicyFactory", "PolicySpec", "may_have"]

PolicyFactory = Callable[[EvalEnv], Policy]
"""Builds the policy for one environment (picklable when rollouts run in worker processes)."""

BASELINES: dict[str, Callable[[EvalEnv], Policy]] = {
    "expert": ExpertPolicy.for_env,
    "hold": HoldPolicy.for_env,
    "random": RandomPolicy.for_env,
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
        from lifd.policy.checkpoint import load_policy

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
    owner = getattr(factory, "__self__", factory)  # a baseline's ``for_env``: its class
    if isinstance(owner, type):
        return hasattr(owner, attribute)
    return True
