"""The environment side of evaluation: what a rollout needs from a task, and the suite adapter.

A rollout talks to an :class:`EvalEnv`: reset with a seed, step with an action, read the
policy observation ``{"rgb": (H, W, 3) u8, "proprio": (P,) f32, "instruction": str}`` and, for
the SCI, render the unmasked training views that only the frozen teacher sees. Observations
and actions are in the demo store's layout (`lifd.data.schema`), which is the suite's own
(`lifd.envs.suite.Suite.observe`), so a policy trained on demos acts here without conversion.

:class:`SuiteEvalEnv` puts any registered suite (`lifd.envs.suite.get_suite`) behind
:class:`EvalEnv`; :class:`EnvSpec` is the picklable recipe a worker process rebuilds it from.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError

__all__ = ["EnvSpec", "EvalEnv", "Observation", "StepOutcome", "SuiteEvalEnv", "suite_tasks"]

Observation = dict[str, Any]
"""``{"rgb": (H, W, 3) uint8, "proprio": (P,) float32, "instruction": str}``."""


def suite_tasks(suite: str, tasks: str | None = None) -> tuple[str, ...]:
    """Validated task names of a suite.

    Args:
        suite: a registered suite name (``"ur5e"``).
        tasks: comma-separated names (any spelling the suite accepts); None or ``"all"``:
            every task of the suite.

    Returns:
        The canonical task names, in the given order.

    Raises:
        ConfigError: an unknown suite or task, or a repeated task.
    """
    from lifd.envs.suite import get_suite

    s = get_suite(suite)
    if tasks is None or tasks.strip().lower() in ("", "all"):
        return tuple(s.tasks())
    out: list[str] = []
    for raw in tasks.split(","):
        name = s.resolve_task(raw.strip())
        if name in out:
            raise ConfigError(f"task {name} is listed twice in {tasks!r}")
        out.append(name)
    return tuple(out)


@dataclass(frozen=True)
class StepOutcome:
    """What one environment step returns.

    Attributes:
        observation: the next policy observation.
        done: the episode is over (success, failure or the step limit).
        success: the task is solved at this step.
        info: the environment's own info dict.
    """

    observation: Observation
    done: bool
    success: bool
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class EvalEnv(Protocol):
    """One task, as a rollout sees it.

    Attributes:
        task: the task name.
        max_steps: the episode step limit.
        action_low: (A,) lower action bounds.
        action_high: (A,) upper action bounds.
    """

    task: str
    max_steps: int
    action_low: npt.NDArray[np.float32]
    action_high: npt.NDArray[np.float32]

    def reset(self, seed: int) -> Observation:
        """Start the episode of reset seed ``seed``; returns the first observation."""
        ...

    def step(self, action: npt.NDArray[np.float32]) -> StepOutcome:
        """Apply one (A,) action."""
        ...

    def teacher_views(self) -> npt.NDArray[np.uint8]:
        """(V, h, w, 3) uint8 unmasked training views of the current state (anchor first)."""
        ...

    def hold_action(self) -> npt.NDArray[np.float32]:
        """(A,) the action that keeps the robot where it is now."""
        ...

    def close(self) -> None:
        """Free renderers."""
        ...


def _size(name: str, size: object) -> None:
    ok = (
        isinstance(size, tuple)
        and len(size) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 16 <= v <= 1024 for v in size)
    )
    if not ok:
        raise ConfigError(f"{name} must be (W, H) integers in [16, 1024], got {size!r}")


@dataclass(frozen=True)
class EnvSpec:
    """A picklable recipe for evaluation environments.

    Attributes:
        suite: a registered suite name.
        resolution: (W, H) of the policy image.
        view_resolution: (W, H) of the teacher's training views.
        views: training-view names for the teacher (None: every camera of the suite, the
            anchor first).
        max_steps: step limit (None: the task's default).
        stop_on_success: end an episode at its first success; False keeps it running to the
            step limit (the ROI-mask curves), success being "succeeded at some step".
    """

    suite: str = "ur5e"
    resolution: tuple[int, int] = (112, 112)
    view_resolution: tuple[int, int] = (112, 112)
    views: tuple[str, ...] | None = None
    max_steps: int | None = None
    stop_on_success: bool = True
    scene: str = "full"

    def __post_init__(self) -> None:
        """Check the sizes and the step limit (raises `lifd.errors.ConfigError`)."""
        _size("resolution", self.resolution)
        _size("view_resolution", self.view_resolution)
        m: object = self.max_steps
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ConfigError(f"max_steps must be a positive integer or None, got {m!r}")

    def make(self, task: str) -> SuiteEvalEnv:
        """A fresh environment for ``task``."""
        return SuiteEvalEnv(task, self)


class SuiteEvalEnv:
    """A suite's task (`lifd.envs.suite.Suite`) behind :class:`EvalEnv`.

    Args:
        task: a task name of the suite.
        spec: the suite, image sizes, views and episode options.

    Raises:
        ConfigError: an unknown suite, task or view; episode options the suite cannot honour.
    """

    def __init__(self, task: str, spec: EnvSpec) -> None:
        from lifd.envs.suite import get_suite

        self.suite = get_suite(spec.suite)
        self.task = self.suite.resolve_task(task)
        self.views = tuple(spec.views) if spec.views is not None else tuple(self.suite.cameras)
        env: Any = self.suite.make_env(
            self.task, spec.resolution, self.views, spec.view_resolution, scene=spec.scene
        )
        if spec.max_steps is not None or not spec.stop_on_success:
            env = self._with_episode_options(env, spec)
        self.env = env
        self.view_resolution = spec.view_resolution
        limit = getattr(env, "max_steps", None) or getattr(
            getattr(env, "config", None), "max_steps", None
        )
        self.max_steps = int(limit or spec.max_steps or 500)
        space = env.action_space
        self.action_low = np.asarray(space.low, dtype=np.float32)
        self.action_high = np.asarray(space.high, dtype=np.float32)
        self.raw_observation: Any = None
        self._proprio = np.zeros(self.suite.proprio_dim, dtype=np.float32)
        self._instruction = ""

    def _with_episode_options(self, env: Any, spec: EnvSpec) -> Any:  # noqa: ANN401 - a suite's env
        """Rebuild ``env`` with the step limit / stop-on-success of ``spec``.

        Works for environments built as ``type(env)(task, config)`` whose config dataclass has
        ``max_steps`` and ``terminate_on_success`` (the UR5e and MetaWorld worlds).
        """
        cfg = getattr(env, "config", None)
        names = {f.name for f in fields(cfg)} if is_dataclass(cfg) else set()
        if not {"max_steps", "terminate_on_success"} <= names:
            raise ConfigError(
                f"max_steps / stop_on_success=False need an environment whose config has "
                f"max_steps and terminate_on_success; {spec.suite!r} builds {type(env).__name__}"
            )
        changes: dict[str, Any] = {"terminate_on_success": spec.stop_on_success}
        if spec.max_steps is not None:
            changes["max_steps"] = spec.max_steps
        new_cfg = replace(cfg, **changes)  # type: ignore[type-var]
        env.close()
        return type(env)(self.task, new_cfg)

    def _observation(self, raw: Any, info: dict[str, Any] | None = None) -> Observation:  # noqa: ANN401
        self.raw_observation = raw
        rgb, proprio = self.suite.observe(self.env, raw)
        self._proprio = proprio
        if info is not None:
            self._instruction = self.suite.instruction(self.task, info)
        return {"rgb": rgb, "proprio": proprio, "instruction": self._instruction}

    def reset(self, seed: int) -> Observation:
        """Start episode ``seed`` through the suite (the same seed gives the same episode)."""
        raw, info = self.suite.reset(self.env, seed)
        return self._observation(raw, info)

    def step(self, action: npt.NDArray[np.float32]) -> StepOutcome:
        """One control period toward ``action`` (the suite's layout)."""
        raw, _, terminated, truncated, info = self.env.step(np.asarray(action))
        success = self.suite.success(info)
        return StepOutcome(self._observation(raw), bool(terminated or truncated), success, info)

    def teacher_views(self) -> npt.NDArray[np.uint8]:
        """(V, h, w, 3) uint8 training views of the current state, unmasked."""
        w, h = self.view_resolution
        frames = self.env.render_views(self.views, width=w, height=h)
        return np.asarray(frames.rgb, dtype=np.uint8)

    def hold_action(self) -> npt.NDArray[np.float32]:
        """(A,) stay put: UR5e, the current TCP pose and gripper (``proprio[6:13]``); else zeros.

        Zeros are "no motion" for the delta actions of MetaWorld-like suites.
        """
        if self.suite.name == "ur5e":
            return self._proprio[6:13].astype(np.float32).copy()
        return np.zeros_like(self.action_low)

    def approach_distance(self) -> float | None:
        """Distance [m] from the gripper's tool point to the nearest task object, now.

        UR5e: the TCP site to the centres of the family's task bodies
        (`lifd.envs.ur5e.world.TaskWorld.task_bodies`); other suites: None. Rollouts keep its
        minimum, the episode's closest approach: a measure of progress that a failing policy
        still has (did it get near the object at all?).
        """
        if self.suite.name != "ur5e":
            return None
        world = self.env.world
        tcp = np.asarray(world.data.site_xpos[world.handles.tcp_site], dtype=np.float64)
        return float(min(np.linalg.norm(world.pose(n)[0] - tcp) for n in world.task_bodies))

    def make_expert(self) -> Any:  # noqa: ANN401 - the suite's Expert
        """The suite's scripted expert for this environment."""
        return self.suite.make_expert(self.env)

    def close(self) -> None:
        """Free the renderer."""
        self.env.close()
