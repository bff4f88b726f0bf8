"""Suites: a simulated world, its tasks and its experts behind one small interface.

Demo generation (`lifd.data.generate`) and evaluation rollouts reach a world only through a
:class:`Suite`, found by name in a registry (:func:`get_suite`). A suite names its tasks and
their instructions, builds an environment for a task at a resolution with a set of training
views, seeds episodes, builds the scripted expert, and turns an observation into the stored
``(rgb, proprio)`` pair (the layout of `lifd.data.schema`).

Built in: ``"ur5e"`` (:class:`UR5eSuite`, the four tabletop families OM/SA/HTR/LR) and
``"metaworld"`` (`lifd.envs.metaworld.suite.MetaWorldSuite`, MetaWorld v3). Other
worlds add a line to `_BUILTIN` (``name -> "module:attribute"``, imported on first use, so
spawned worker processes find it too) or call :func:`register_suite` at run time.

A suite also names its *scenes* (``Suite.scenes``, the default first): how much of the world's
nuisance variation an episode draws. The UR5e suite has ``"full"`` (every variation of the
module docstring of `lifd.envs.ur5e.tasks`) and ``"plain"`` (the task's own variations and the
arm's start jitter, with fixed neutral lighting and no distractors: what a small dataset can
cover, see `lifd.demo`); MetaWorld has ``"full"`` only.

Environments keep the Gymnasium API and add ``render_views`` (:class:`SuiteEnv`); an episode
is seeded through :meth:`Suite.reset` rather than ``env.reset(seed=...)``, because some worlds
(MetaWorld v3) ignore the reset seed and need their own way to make episode ``seed`` repeatable.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol, SupportsFloat

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError

if TYPE_CHECKING:
    from lifd.envs.render import ViewFrames
    from lifd.envs.ur5e.env import UR5eTabletopEnv
    from lifd.envs.ur5e.tasks import SceneConfig

__all__ = [
    "Expert",
    "Suite",
    "SuiteEntry",
    "SuiteEnv",
    "UR5eSuite",
    "check_scene",
    "get_suite",
    "load_suite",
    "register_suite",
    "suite_entry",
    "suite_names",
    "ur5e_scene_config",
]

Obs = Any
Info = dict[str, Any]


class SuiteEnv(Protocol):
    """What a suite's environment offers: Gymnasium's step/close plus multi-view rendering."""

    def step(self, action: Any) -> tuple[Obs, SupportsFloat, bool, bool, Info]:  # noqa: ANN401
        """Gymnasium's step: (observation, reward, terminated, truncated, info)."""
        ...

    def render_views(
        self,
        cameras: Sequence[str] | None = None,
        *,
        segmentation: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> ViewFrames:
        """The named cameras of the current state with depth and camera geometry.

        Returns:
            `lifd.envs.render.ViewFrames`: ``rgb`` (V, H, W, 3), ``depth`` (V, H, W) [m],
            ``intrinsics`` (V, 3, 3), ``extrinsics`` (V, 3, 4) camera-from-world.
        """
        ...

    def close(self) -> None:
        """Frees renderers and the simulation."""
        ...


class Expert(Protocol):
    """A scripted expert bound to one environment."""

    def reset(self) -> None:
        """Starts a new plan; called after every episode reset."""
        ...

    def act(self, obs: Obs) -> npt.NDArray[np.float32]:
        """The next action, (A,) float32 in the suite's action layout."""
        ...


class Suite(Protocol):
    """A world with tasks and experts (see the module docstring).

    Attributes:
        name: registry name, stored as ``meta["suite"]``.
        proprio_dim: P of the stored ``proprio``.
        action_dim: A of the stored ``action``.
        cameras: the training-view names the world has, the anchor (policy view) first.
        scenes: the scene settings `make_env` accepts, the default first.
    """

    name: str
    proprio_dim: int
    action_dim: int
    cameras: tuple[str, ...]
    scenes: tuple[str, ...]

    def tasks(self) -> tuple[str, ...]:
        """Every task name, in canonical spelling."""
        ...

    def resolve_task(self, task: str) -> str:
        """The canonical name of ``task``; raises ConfigError naming the valid ones."""
        ...

    def instruction(self, task: str, info: Info | None = None) -> str:
        """The instruction of the episode whose reset ``info`` is given, else the task's."""
        ...

    def make_env(
        self,
        task: str,
        resolution: tuple[int, int],
        views: Sequence[str],
        view_resolution: tuple[int, int],
        scene: str = "full",
    ) -> SuiteEnv:
        """An environment for ``task``: policy RGB at ``resolution`` (W, H), ``views`` renderable.

        Raises:
            ConfigError: an unknown task, view or scene, or an impossible resolution.
        """
        ...

    def reset(self, env: SuiteEnv, seed: int) -> tuple[Obs, Info]:
        """Starts episode ``seed`` (the same seed gives the same episode)."""
        ...

    def make_expert(self, env: SuiteEnv) -> Expert:
        """The scripted expert of the env's task."""
        ...

    def observe(
        self, env: SuiteEnv, obs: Obs
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """``(rgb (H, W, 3) uint8, proprio (P,) float32)`` of an observation."""
        ...

    def success(self, info: Info) -> bool:
        """Whether the step whose ``info`` is given succeeded."""
        ...

    def episode_extras(self, env: SuiteEnv) -> dict[str, Any]:
        """JSON-able metadata of the current episode beyond the schema's (may be empty)."""
        ...


# --------------------------------------------------------------------------------------------
# Registry.
# --------------------------------------------------------------------------------------------

SuiteEntry = str | Callable[[], Suite]
"""How a registered suite is built: ``"module:attribute"`` (a class or factory, imported on
first use) or a picklable zero-argument callable."""

_BUILTIN: dict[str, str] = {
    "metaworld": "lifd.envs.metaworld.suite:MetaWorldSuite",
    "ur5e": "lifd.envs.suite:UR5eSuite",
}
_REGISTERED: dict[str, SuiteEntry] = {}


def register_suite(name: str, entry: SuiteEntry) -> None:
    """Adds (or replaces) a suite.

    Args:
        name: the registry name.
        entry: ``"module:attribute"`` or a zero-argument callable returning the suite. Worker
            processes are spawned, so a callable must be picklable (a module-level function or
            class) and a run-time registration reaches them only through :func:`suite_entry`.
    """
    given: object = name  # checked at run time
    if not isinstance(given, str) or not given:
        raise ConfigError(f"a suite name must be a non-empty string, got {name!r}")
    _REGISTERED[name] = entry


def suite_names() -> tuple[str, ...]:
    """Every registered suite name, sorted."""
    return tuple(sorted({*_BUILTIN, *_REGISTERED}))


def suite_entry(name: str) -> SuiteEntry:
    """The registry entry of ``name`` (what worker processes are given to rebuild the suite).

    Raises:
        ConfigError: an unknown suite (the message lists the registered ones).
    """
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name in _BUILTIN:
        return _BUILTIN[name]
    raise ConfigError(f"unknown suite {name!r}; registered suites: {list(suite_names())}")


def load_suite(entry: SuiteEntry) -> Suite:
    """Builds a suite from a registry entry."""
    if callable(entry):
        return entry()
    module, _, attr = entry.partition(":")
    if not attr:
        raise ConfigError(f"suite entry {entry!r} is not 'module:attribute'")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"cannot load suite {entry!r}: {exc}") from exc
    suite: Suite = factory()
    return suite


def get_suite(name: str) -> Suite:
    """The suite registered as ``name``, built now.

    Raises:
        ConfigError: an unknown suite, or one whose module cannot be imported.
    """
    return load_suite(suite_entry(name))


def ur5e_scene_config(
    scene: str, resolution: tuple[int, int], view_resolution: tuple[int, int]
) -> SceneConfig:
    """The UR5e `lifd.envs.ur5e.tasks.SceneConfig` of a scene (``"full"``, ``"plain"``) at a size.

    Raises:
        ConfigError: another scene name.
    """
    from dataclasses import replace

    from lifd.envs.ur5e.tasks import SceneConfig

    if scene not in UR5eSuite.scenes:
        raise ConfigError(f"scene must be one of {list(UR5eSuite.scenes)}, got {scene!r}")
    full = SceneConfig(image_size=resolution, view_size=view_resolution)
    return replace(full, distractors=(0, 0), vary_lighting=False) if scene == "plain" else full


def check_scene(suite: Suite, scene: str) -> str:
    """``scene`` if ``suite`` has it; raises ConfigError naming the suite's scenes."""
    scenes = tuple(getattr(suite, "scenes", ("full",)))
    if scene not in scenes:
        raise ConfigError(
            f"scene must be one of {list(scenes)} for suite {suite.name!r}, got {scene!r}"
        )
    return scene


# --------------------------------------------------------------------------------------------
# The UR5e tabletop suite.
# --------------------------------------------------------------------------------------------


class UR5eSuite:
    """The UR5e tabletop families (`lifd.envs.ur5e`) as a suite.

    ``proprio`` is ``[q (6) rad, TCP pose (6) in the base frame, gripper opening (1) in
    [0, 1]]``; the action is the env's own (TCP pose target + gripper opening in [0, 1]).
    Episode ``seed`` is the env's reset seed (it draws the variation).
    """

    name = "ur5e"
    proprio_dim = 13
    action_dim = 7
    scenes: tuple[str, ...] = ("full", "plain")

    def __init__(self) -> None:
        from lifd.envs.cameras import VIEW_NAMES

        self.cameras: tuple[str, ...] = tuple(VIEW_NAMES)

    def tasks(self) -> tuple[str, ...]:
        """``("OM", "SA", "HTR", "LR")``."""
        from lifd.envs.ur5e.tasks import FAMILIES

        return tuple(FAMILIES)

    def resolve_task(self, task: str) -> str:
        """The family code (accepts long names and any case)."""
        from lifd.envs.ur5e.tasks import resolve_family

        return str(resolve_family(task))

    def instruction(self, task: str, info: Info | None = None) -> str:
        """The episode's instruction from reset ``info``, else the family's (seed 0's)."""
        if info is not None and "instruction" in info:
            return str(info["instruction"])
        from lifd.envs.ur5e.tasks import instruction
        from lifd.envs.ur5e.world import TaskWorld

        world = TaskWorld(self.resolve_task(task))
        return instruction(world.sample(np.random.default_rng(0)))

    def make_env(
        self,
        task: str,
        resolution: tuple[int, int],
        views: Sequence[str],
        view_resolution: tuple[int, int],
        scene: str = "full",
    ) -> UR5eTabletopEnv:
        """A `UR5eTabletopEnv` rendering ``front`` at ``resolution`` and views at their size.

        ``scene="plain"`` fixes the lighting (neutral) and draws no distractors.
        """
        from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv

        check_scene(self, scene)
        unknown = [v for v in views if v not in self.cameras]
        if unknown:
            raise ConfigError(f"unknown UR5e views {unknown}; the rig has {list(self.cameras)}")
        config = ur5e_scene_config(scene, resolution, view_resolution)
        return UR5eTabletopEnv(self.resolve_task(task), EnvConfig(rgb=True, scene=config))

    def reset(self, env: SuiteEnv, seed: int) -> tuple[Obs, Info]:
        """``env.reset(seed=seed)``."""
        return _ur5e(env).reset(seed=seed)

    def make_expert(self, env: SuiteEnv) -> Expert:
        """The family's `lifd.envs.ur5e.experts.ScriptedExpert`."""
        from lifd.envs.ur5e.experts import ScriptedExpert

        return ScriptedExpert(_ur5e(env))

    def observe(
        self, env: SuiteEnv, obs: Obs
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """``obs["rgb"]`` and ``[q, tcp_pose, gripper]`` (13,)."""
        del env
        proprio = np.concatenate([obs["q"], obs["tcp_pose"], obs["gripper"]]).astype(np.float32)
        return np.asarray(obs["rgb"], dtype=np.uint8), proprio

    def success(self, info: Info) -> bool:
        """``info["success"]``."""
        return bool(info.get("success", False))

    def episode_extras(self, env: SuiteEnv) -> dict[str, Any]:
        """The base pose and the policy camera of the current episode.

        Returns:
            ``world_from_base`` (4x4), ``policy_intrinsics`` (3x3, at the policy resolution) and
            ``policy_extrinsics`` (4x4 world-from-camera; LR episodes shift this camera).
        """
        from lifd.envs.cameras import (
            camera_id,
            data_extrinsics,
            model_intrinsics,
            world_from_camera,
        )

        e = _ur5e(env)
        world = e.world
        w, h = e.config.scene.image_size
        cam = camera_id(world.model, "front")
        k = model_intrinsics(world.model, cam, w, h)
        pose = world_from_camera(data_extrinsics(world.data, cam))
        return {
            "world_from_base": np.asarray(e.ik.world_from_base).tolist(),
            "policy_intrinsics": k.tolist(),
            "policy_extrinsics": pose.tolist(),
        }


def _ur5e(env: SuiteEnv) -> UR5eTabletopEnv:
    from lifd.envs.ur5e.env import UR5eTabletopEnv

    if not isinstance(env, UR5eTabletopEnv):
        raise ConfigError(f"the ur5e suite needs a UR5eTabletopEnv, got {type(env).__name__}")
    return env
