"""The policies ``lifd eval`` builds per environment: baselines by name, or a checkpoint folder.

Policies follow `lifd.policy.protocol.Policy`. They are built per environment by a factory
``(env) -> Policy``; `PolicySpec` is the picklable factory for the named ones (``expert``,
``hold``, ``random``, a checkpoint folder), so worker processes can rebuild them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from lifd.errors import ConfigError
from lifd.eval.envs import EvalEnv
from lifd.policy.baselines import ExpertPolicy, HoldPolicy, RandomPolicy
from lifd.policy.protocol import Policy

__all__ = ["BASELINES", "NO_CFG_RETRAINED", "NO_CFG_W0", "PolicyFactory", "PolicySpec", "may_have"]

NO_CFG_W0 = "no-cfg (w=0)"
"""The paper's reading of "without CFG" (it "preserves the full model"): the full model's own
weights acting with w = 0, the conditional field alone (`PolicySpec.without_cfg`)."""

NO_CFG_RETRAINED = "no-cfg (retrained)"
"""Our second reading: a model trained under ``ablation.no_cfg`` (condition dropout kept, w = 0
at inference), a variant of its own with its own weights."""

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
        steps: J, RF integration steps (checkpoints only; None: the policy's default, the J
            it was trained with).
        device: torch device for checkpoints (``cpu``, ``cuda``).
        cfg_weight: w (checkpoints only; None: the policy's default, the w it was trained
            with; 0: without guidance on the same weights, :data:`NO_CFG_W0`).
    """

    name: str
    steps: int | None = None
    device: str = "cpu"
    cfg_weight: float | None = None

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

        return load_policy(
            self.name, steps=self.steps, cfg_weight=self.cfg_weight, device=self.device
        )

    def settings(self) -> str:
        """What a checkpoint acts with (J, w and where each comes from); "" for a baseline."""
        if not self.is_checkpoint:
            return ""
        from lifd.policy.checkpoint import load_policy

        policy = load_policy(
            self.name, steps=self.steps, cfg_weight=self.cfg_weight, device=self.device
        )
        return policy.settings()

    def without_cfg(self) -> PolicySpec:
        """The same checkpoint acting with w = 0: the paper's "without CFG" (:data:`NO_CFG_W0`).

        Raises:
            ConfigError: a baseline (it has no guidance to remove).
        """
        if not self.is_checkpoint:
            raise ConfigError(f"{self.name!r} is a baseline: it has no guidance to remove")
        return replace(self, cfg_weight=0.0)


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
