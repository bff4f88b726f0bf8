"""MetaWorld v3 as a `lifd.envs.suite.Suite` for demo generation and evaluation.

Registered as ``"metaworld"``: `register` adds it at run time; for spawned workers the suite
registry's built-in table should name ``"lifd.envs.metaworld.suite:MetaWorldSuite"``.

- tasks: the 50 v3 tasks (`lifd.envs.metaworld.tasks.TASKS`);
- ``proprio`` ``(4,)``: hand position (3, world frame, metres) and finger opening (1, in
  ``[0, 1]``, 1 open);
- action ``(4,)``: the benchmark's ``[dx, dy, dz, grip]`` in ``[-1, 1]``;
- episode ``seed`` is the layout seed (`MetaWorldEnv.reset`);
- success is the benchmark's ``info["success"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.envs.cameras import (
    ANCHOR_VIEW,
    VIEW_NAMES,
    camera_id,
    data_extrinsics,
    model_intrinsics,
    world_from_camera,
)
from lifd.envs.metaworld.env import MetaWorldConfig, MetaWorldEnv
from lifd.envs.metaworld.experts import MetaWorldExpert
from lifd.envs.metaworld.tasks import TASKS, UNRELIABLE_EXPERTS, instruction, resolve_task
from lifd.envs.suite import check_scene
from lifd.errors import ConfigError

__all__ = ["SUITE_NAME", "MetaWorldSuite", "register"]

SUITE_NAME = "metaworld"
"""The registry name of the suite."""


class MetaWorldSuite:
    """The MetaWorld v3 tasks as a suite (see the module docstring).

    Attributes:
        name: ``"metaworld"``.
        proprio_dim: 4.
        action_dim: 4.
        cameras: the seven rig views, ``front`` first.
        scenes: ``("full",)``: MetaWorld's own layouts, nothing else varies.
    """

    name = SUITE_NAME
    proprio_dim = 4
    action_dim = 4
    scenes: tuple[str, ...] = ("full",)

    def __init__(self) -> None:
        self.cameras: tuple[str, ...] = tuple(VIEW_NAMES)

    def tasks(self) -> tuple[str, ...]:
        """The 50 v3 task names."""
        return TASKS

    def resolve_task(self, task: str) -> str:
        """The canonical v3 name (``"pick-place"`` -> ``"pick-place-v3"``)."""
        return resolve_task(task)

    def instruction(self, task: str, info: dict[str, Any] | None = None) -> str:
        """The task's instruction (one per task; ``info`` is not needed)."""
        if info is not None and "instruction" in info:
            return str(info["instruction"])
        return instruction(task)

    def make_env(
        self,
        task: str,
        resolution: tuple[int, int],
        views: Sequence[str],
        view_resolution: tuple[int, int],
        scene: str = "full",
    ) -> MetaWorldEnv:
        """A `MetaWorldEnv`: policy RGB at ``resolution`` (W, H), views at ``view_resolution``.

        Raises:
            ConfigError: An unknown task, view or scene, or a bad resolution.
            MetaWorldUnavailableError: ``metaworld`` does not import.
        """
        check_scene(self, scene)
        unknown = [v for v in views if v not in self.cameras]
        if unknown:
            raise ConfigError(
                f"unknown MetaWorld views {unknown}; the rig has {list(self.cameras)}"
            )
        config = MetaWorldConfig(
            resolution=_pair("resolution", resolution),
            view_resolution=_pair("view_resolution", view_resolution),
        )
        return MetaWorldEnv(self.resolve_task(task), config)

    def reset(self, env: Any, seed: int) -> tuple[Any, dict[str, Any]]:  # noqa: ANN401
        """``env.reset(seed=seed)``: layout ``seed``."""
        return _mw(env).reset(seed=seed)

    def make_expert(self, env: Any) -> MetaWorldExpert:  # noqa: ANN401
        """The benchmark's scripted policy of the env's task."""
        return MetaWorldExpert(_mw(env))

    def observe(
        self,
        env: Any,  # noqa: ANN401
        obs: Any,  # noqa: ANN401
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """``(obs["rgb"] (H, W, 3) uint8, [hand_pos, gripper] (4,) float32)``."""
        del env
        proprio = np.concatenate([obs["hand_pos"], obs["gripper"]]).astype(np.float32)
        return np.asarray(obs["rgb"], dtype=np.uint8), proprio

    def success(self, info: dict[str, Any]) -> bool:
        """``info["success"]``, the benchmark's success signal."""
        return bool(info.get("success", False))

    def episode_extras(self, env: Any) -> dict[str, Any]:  # noqa: ANN401
        """JSON-able metadata of the current episode.

        Returns:
            ``layout_seed``, ``layout`` (the benchmark's ``rand_vec``), ``expert_reliable``,
            ``policy_intrinsics`` (3x3 at the policy resolution) and ``policy_extrinsics``
            (4x4 world-from-camera of ``front``).
        """
        e = _mw(env)
        w, h = e.config.resolution
        cam = camera_id(e.model, ANCHOR_VIEW)
        return {
            "layout_seed": e.layout_seed,
            "layout": e.layout.tolist(),
            "expert_reliable": e.task not in UNRELIABLE_EXPERTS,
            "policy_intrinsics": model_intrinsics(e.model, cam, w, h).tolist(),
            "policy_extrinsics": world_from_camera(data_extrinsics(e.data, cam)).tolist(),
        }


def register() -> None:
    """Add the suite to `lifd.envs.suite`'s registry under ``"metaworld"`` (idempotent)."""
    from lifd.envs import suite

    suite.register_suite(SUITE_NAME, f"{__name__}:MetaWorldSuite")


def _pair(name: str, value: Sequence[int]) -> tuple[int, int]:
    try:
        w, h = value
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be (W, H), got {value!r}") from None
    return w, h


def _mw(env: Any) -> MetaWorldEnv:  # noqa: ANN401
    if not isinstance(env, MetaWorldEnv):
        raise ConfigError(f"the metaworld suite needs a MetaWorldEnv, got {type(env).__name__}")
    return env
