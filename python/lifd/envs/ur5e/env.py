"""The UR5e tabletop task families as a Gymnasium environment.

Action (``(7,)`` float32): ``[x, y, z, rx, ry, rz, w]``, the TCP pose target in the arm base
frame as RTDE reports it (metres and a rotation vector; the TCP is the pinch point between the
jaws) plus the gripper opening ``w`` normalised to [0, 1] (0 shut, 1 fully open: a jaw width of
``w * GRIPPER_MAX_WIDTH`` = ``w * 0.085`` m), the form of docs/design.md §8 that the control
loop sends the real arm. Each step solves the pose for joint angles (`lifd.envs.ur5e.ik.DLSIK`,
warm-started from the previous target, so the arm keeps its branch), limits the change of every
joint to ``max_joint_speed / control_hz``, and tracks a straight joint-space ramp to it over the
control period with computed torque at every physics step (0.5 ms); the gripper's position
actuator (whose control is the jaw width in metres) gets ``w * GRIPPER_MAX_WIDTH``. Actions
outside the action space are clipped (``info["action_clipped"]``); NaN, inf, a wrong shape or a
non-numeric action raise `lifd.errors` errors.

Observation (a dict):

- ``rgb``: ``(H, W, 3)`` uint8, the lateral policy camera ``front`` (D435i colour FoV) at
  ``image_size`` (absent when the config turns RGB off);
- ``q``: ``(6,)`` joint angles [rad];
- ``gripper``: ``(1,)`` measured gripper opening, normalised like the action (jaw width /
  ``GRIPPER_MAX_WIDTH``, clipped to [0, 1]);
- ``tcp_pose``: ``(6,)`` TCP pose in the base frame, ``(x, y, z, rx, ry, rz)``;
- ``instruction``: the episode's instruction text.

Reward is 1 on the step that succeeds, else 0. ``terminated`` is success (when
``terminate_on_success``) or failure (a wrong order in SA, an object off the table);
``truncated`` comes after the family's step limit (`MAX_STEPS`). ``info`` carries ``success``,
``failed``, ``stage``/``stages``, ``reason``, ``ik_error`` [m] and ``action_clipped``; reset's
info also has the episode's ``variation`` and ``instruction``.

Rendering goes through `lifd.envs.render.RGBDRenderer` (single pass, no shadows, reflections,
skybox or multisampling), created on the first frame and freed by `UR5eTabletopEnv.close`.
`UR5eTabletopEnv.render_views` renders any of the seven rig cameras with depth and geometry for
data generation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from lifd.envs.render import RGBDRenderer, ViewFrames
from lifd.envs.ur5e.ik import DLSIK
from lifd.envs.ur5e.model import (
    GRIPPER_MAX_WIDTH,
    JOINT_LIMITS,
    matrix_to_ur_pose,
    site_pose_in_base,
    step_computed_torque,
    ur_pose_to_matrix,
)
from lifd.envs.ur5e.tasks import (
    FAMILIES,
    INSTRUCTION_CHARSET,
    Family,
    SceneConfig,
    Variation,
    instruction,
    resolve_family,
)
from lifd.envs.ur5e.world import TaskWorld
from lifd.errors import ConfigError, InvalidDtypeError, NonFiniteError, ShapeError

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "MAX_STEPS",
    "EnvConfig",
    "UR5eTabletopEnv",
    "env_id",
    "register_envs",
]

FloatArray = npt.NDArray[np.float64]
Obs = dict[str, Any]

MAX_STEPS: dict[Family, int] = {"OM": 300, "SA": 700, "HTR": 450, "LR": 300}
"""Steps per episode at 10 Hz (scaled with ``control_hz``): about twice the expert's need."""

ACTION_LOW = np.array([-0.95, -0.5, 0.015, -math.pi, -math.pi, -math.pi, 0.0])
"""(7,) lower action bounds: base-frame position [m] (the TCP may not go lower than 1.5 cm above
the table, where the fingertips touch it), rotation vector, gripper opening in [0, 1]."""
ACTION_HIGH = np.array([-0.15, 0.5, 0.6, math.pi, math.pi, math.pi, 1.0])
"""(7,) upper action bounds."""

_INSTRUCTION_MAX = 160


def _in_range(value: object, low: float, high: float) -> bool:
    """A real number (not a bool) in ``(low, high]``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return low < float(value) <= high


def _positive_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


@dataclass(frozen=True)
class EnvConfig:
    """Options of `UR5eTabletopEnv`.

    Attributes:
        task: task family name (see `lifd.envs.ur5e.tasks.resolve_family`).
        control_hz: policy rate [Hz]; the control period must be a whole number of 0.5 ms
            physics steps.
        max_steps: steps before truncation; None is the family's `MAX_STEPS` scaled by
            ``control_hz / 10``.
        rgb: render the policy camera into the observation.
        max_joint_speed: largest joint speed a step may command [rad/s].
        terminate_on_success: end the episode on the first successful step.
        scene: the scene's variation ranges and camera resolutions.
    """

    task: str = "OM"
    control_hz: float = 10.0
    max_steps: int | None = None
    rgb: bool = True
    max_joint_speed: float = math.pi
    terminate_on_success: bool = True
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        """Check every field (raises `lifd.errors.ConfigError`)."""
        resolve_family(self.task)
        if not _in_range(self.control_hz, 0.0, 500.0):
            raise ConfigError(f"control_hz must be in (0, 500], got {self.control_hz!r}")
        if self.max_steps is not None and not _positive_int(self.max_steps):
            raise ConfigError(
                f"max_steps must be a positive integer or None, got {self.max_steps!r}"
            )
        if not 0.0 < self.max_joint_speed <= 2 * math.pi:
            raise ConfigError(
                f"max_joint_speed must be in (0, 2 pi] rad/s, got {self.max_joint_speed!r}"
            )


class UR5eTabletopEnv(gym.Env[Obs, npt.NDArray[np.float32]]):
    """One UR5e task family (OM, SA, HTR or LR) with Gymnasium's API.

    Args:
        task: family name; overrides ``config.task`` when given.
        config: the options; None uses the defaults.
        render_mode: None or ``"rgb_array"`` (`render` returns the policy camera's image).

    Raises:
        ConfigError: An unknown task, a bad option or a control period that is not a whole
            number of physics steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (gym API)

    def __init__(
        self,
        task: str | None = None,
        config: EnvConfig | None = None,
        render_mode: str | None = None,
    ) -> None:
        cfg = config or EnvConfig()
        if task is not None:
            cfg = replace(cfg, task=task)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = cfg
        self.render_mode = render_mode
        self.family: Family = resolve_family(cfg.task)
        self.world = TaskWorld(self.family, cfg.scene)
        model = self.world.model
        dt = 1.0 / cfg.control_hz
        n_sub = round(dt / model.opt.timestep)
        if n_sub < 1 or abs(n_sub * model.opt.timestep - dt) > 1e-9:
            raise ConfigError(
                f"control_hz {cfg.control_hz} gives a period of {dt * 1e3:.4g} ms, not a whole "
                f"number of {model.opt.timestep * 1e3:g} ms physics steps"
            )
        self.dt = dt
        self.n_substeps = n_sub
        self.max_steps = (
            cfg.max_steps
            if cfg.max_steps is not None
            else max(1, round(MAX_STEPS[self.family] * cfg.control_hz / 10.0))
        )
        self.metadata = {**self.metadata, "render_fps": cfg.control_hz}
        self.ik = DLSIK(model, self.world.handles)
        width, height = cfg.scene.image_size
        obs_spaces: dict[str, spaces.Space[Any]] = {}
        if cfg.rgb:
            obs_spaces["rgb"] = spaces.Box(0, 255, (height, width, 3), np.uint8)
        lim = (JOINT_LIMITS + 0.1).astype(np.float32)
        obs_spaces["q"] = spaces.Box(-lim, lim, (6,), np.float32)
        obs_spaces["gripper"] = spaces.Box(0.0, 1.0, (1,), np.float32)
        pose_hi = np.array([2.0, 2.0, 2.0, 3.2, 3.2, 3.2], dtype=np.float32)
        obs_spaces["tcp_pose"] = spaces.Box(-pose_hi, pose_hi, (6,), np.float32)
        obs_spaces["instruction"] = spaces.Text(
            max_length=_INSTRUCTION_MAX, min_length=1, charset=INSTRUCTION_CHARSET
        )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(
            ACTION_LOW.astype(np.float32), ACTION_HIGH.astype(np.float32), (7,), np.float32
        )
        self._renderer: RGBDRenderer | None = None
        self._q_target = np.zeros(6)
        self._steps = 0
        self._needs_reset = True
        self._instruction = ""

    # -- Gymnasium API -----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds the episode's variation (the same seed gives the same scene).
            options: ``{"variation": Variation}`` replays a variation exactly.

        Returns:
            (observation, info) with ``info["variation"]`` and ``info["instruction"]``.
        """
        super().reset(seed=seed)
        variation = None if options is None else options.get("variation")
        if variation is not None and not isinstance(variation, Variation):
            raise ConfigError(f"options['variation'] must be a Variation, got {type(variation)}")
        var = self.world.reset(self.np_random, variation)
        self._q_target = np.asarray(var.arm_q, dtype=np.float64).copy()
        self._steps = 0
        self._needs_reset = False
        self._instruction = instruction(var)
        status = self.world.evaluate()
        info = {
            "variation": var,
            "instruction": self._instruction,
            "family": self.family,
            "success": status.success,
        }
        return self._observation(), info

    def step(self, action: npt.ArrayLike) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Move toward a TCP pose target and gripper opening for one control period.

        Args:
            action: (7,) ``[x, y, z, rx, ry, rz, w]`` in the base frame (see the module doc).

        Returns:
            (observation, reward, terminated, truncated, info).

        Raises:
            ShapeError: the action is not 7 numbers.
            NonFiniteError: NaN or inf in the action.
            InvalidDtypeError: a non-numeric action.
            ResetNeeded: before `reset` or after the episode ended.
        """
        if self._needs_reset:
            raise ResetNeeded("call reset() before step() (and after an episode ends)")
        a = self._check_action(action)
        clipped = np.clip(a, ACTION_LOW, ACTION_HIGH)
        was_clipped = bool(np.any(clipped != a))
        res = self.ik.solve(ur_pose_to_matrix(clipped[:6]), self._q_target)
        limit = self.config.max_joint_speed * self.dt
        delta = np.clip(res.q - self._q_target, -limit, limit)
        world = self.world
        m, d, h = world.model, world.data, world.handles
        d.ctrl[h.gripper_actuator] = clipped[6] * GRIPPER_MAX_WIDTH
        qd = delta / self.dt
        start = self._q_target
        n = self.n_substeps
        for k in range(1, n + 1):
            step_computed_torque(m, d, h, start + (k / n) * delta, qd)
        self._q_target = start + delta
        self._steps += 1
        status = world.evaluate()
        terminated = status.failed or (status.success and self.config.terminate_on_success)
        truncated = not terminated and self._steps >= self.max_steps
        self._needs_reset = terminated or truncated
        info = {
            "success": status.success,
            "failed": status.failed,
            "stage": status.stage,
            "stages": status.stages,
            "reason": status.reason,
            "ik_error": res.position_error,
            "action_clipped": was_clipped,
        }
        return self._observation(), float(status.success), terminated, truncated, info

    def render(self) -> npt.NDArray[np.uint8] | None:
        """The policy camera's current image, ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array":
            return None
        return self._render_policy()

    def close(self) -> None:
        """Free the renderer (the environment can render again afterwards)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- extras --------------------------------------------------------------------------------

    @property
    def variation(self) -> Variation | None:
        """The current episode's variation (None before the first reset)."""
        return self.world.variation

    @property
    def instruction(self) -> str:
        """The current episode's instruction."""
        return self._instruction

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    def tcp_pose(self) -> FloatArray:
        """(6,) current TCP pose in the base frame, ``(x, y, z, rx, ry, rz)``."""
        w = self.world
        return matrix_to_ur_pose(site_pose_in_base(w.data, w.handles, w.handles.tcp_site))

    def render_views(
        self,
        cameras: Sequence[str] | None = None,
        *,
        segmentation: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> ViewFrames:
        """Render rig cameras of the current state with depth and their cameras' geometry.

        Args:
            cameras: camera names; None is the whole rig in `lifd.envs.cameras.VIEW_NAMES`
                order (``front`` first, here at the training views' size).
            segmentation: also the geom-id pass.
            width: image width (default: the scene config's ``view_size``).
            height: image height.

        Returns:
            `lifd.envs.render.ViewFrames` (``(V, H, W, ...)`` arrays).
        """
        names = list(cameras) if cameras is not None else list(self.world.rig.names)
        vw, vh = self.config.scene.view_size
        return self._get_renderer().render_views(
            self.world.data,
            names,
            segmentation=segmentation,
            width=width or vw,
            height=height or vh,
        )

    # -- internals -----------------------------------------------------------------------------

    def _check_action(self, action: npt.ArrayLike) -> FloatArray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidDtypeError(
                f"the action must be 7 numbers [x, y, z, rx, ry, rz, gripper], got {action!r}"
            ) from exc
        if a.shape != (7,):
            raise ShapeError(
                f"the action must have shape (7,) = [x, y, z, rx, ry, rz, gripper], got {a.shape}"
            )
        if not np.isfinite(a).all():
            raise NonFiniteError(f"the action must be finite, got {a.tolist()}")
        return a

    def _get_renderer(self) -> RGBDRenderer:
        if self._renderer is None:
            sizes = (*self.config.scene.image_size, *self.config.scene.view_size)
            w = max(sizes[0], sizes[2])
            h = max(sizes[1], sizes[3])
            self._renderer = RGBDRenderer(self.world.model, w, h)
        return self._renderer

    def _render_policy(self) -> npt.NDArray[np.uint8]:
        width, height = self.config.scene.image_size
        frame = self._get_renderer().render(self.world.data, "front", width=width, height=height)
        return frame.rgb

    def _observation(self) -> Obs:
        w = self.world
        d, h = w.data, w.handles
        obs: Obs = {}
        if self.config.rgb:
            obs["rgb"] = self._render_policy()
        obs["q"] = np.asarray(d.qpos[h.qpos_adr], dtype=np.float32)
        width = float(d.qpos[h.finger_qpos_adr].sum())
        obs["gripper"] = np.array([min(1.0, max(0.0, width / GRIPPER_MAX_WIDTH))], np.float32)
        obs["tcp_pose"] = self.tcp_pose().astype(np.float32)
        obs["instruction"] = self._instruction
        return obs


def env_id(family: str) -> str:
    """Gymnasium id of a family's environment, e.g. ``"lifd/UR5e-OM-v0"``."""
    return f"lifd/UR5e-{resolve_family(family)}-v0"


def register_envs() -> tuple[str, ...]:
    """Register the four families with Gymnasium (idempotent).

    Returns:
        The ids, e.g. ``gymnasium.make("lifd/UR5e-SA-v0", config=EnvConfig(rgb=False))``.
    """
    ids = []
    for fam in FAMILIES:
        name = env_id(fam)
        if name not in gym.registry:
            gym.register(name, entry_point=f"{__name__}:UR5eTabletopEnv", kwargs={"task": fam})
        ids.append(name)
    return tuple(ids)
