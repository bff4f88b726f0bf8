"""A MetaWorld v3 task as a Gymnasium environment with seven rendered views.

Action (``(4,)`` float32 in ``[-1, 1]``): the benchmark's own, ``[dx, dy, dz, grip]``: the hand's
mocap target moves by ``action[:3] * 1 cm`` per step, ``grip`` drives the fingers (+1 closes,
-1 opens). Actions outside the box are clipped (``info["action_clipped"]``); NaN, inf, a wrong
shape or a non-numeric action raise `lifd.errors` errors.

Observation (a dict):

- ``rgb``: ``(H, W, 3)`` uint8, the ``front`` (anchor, policy) camera at ``config.resolution``
  (absent when ``config.rgb`` is False);
- ``hand_pos``: ``(3,)`` float32 world position of the hand [m];
- ``gripper``: ``(1,)`` float32 finger opening in ``[0, 1]`` (1 fully open; the benchmark's
  normalised finger distance);
- ``state``: ``(39,)`` float64 benchmark observation (hand, gripper, objects, the previous
  step's copy, and the goal: MT1's goal-observable layout), which the scripted experts read;
- ``instruction``: the task's instruction text.

Proprioception for learning is ``hand_pos`` + ``gripper`` (docs/design.md §8).

Layouts: ``reset(seed=k)`` gives layout ``k`` (object and goal positions) every time, in any
process; ``reset()`` without a seed draws the next layout seed from the env's generator (which
``reset(seed=...)`` seeds, Gymnasium-style). ``info`` of reset carries ``layout_seed``,
``layout`` (the benchmark's ``rand_vec``) and ``instruction``.

Reward is the benchmark's shaped reward; ``info["success"]`` is its success signal (a bool).
``terminated`` is success (when ``terminate_on_success``); ``truncated`` comes after
``max_steps`` (at most the benchmark's 500). Rendering goes through
`lifd.envs.render.RGBDRenderer` (single pass RGB-D, no shadows, reflections, skybox or
multisampling), created on the first frame and freed by `MetaWorldEnv.close`.
"""

from __future__ import annotations

import string
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from lifd.envs.cameras import ANCHOR_VIEW, CameraRig, check_resolution
from lifd.envs.metaworld.rig import metaworld_rig
from lifd.envs.metaworld.sim import new_sim, reset_layout
from lifd.envs.metaworld.tasks import TASKS, instruction, resolve_task
from lifd.envs.render import RGBDRenderer, ViewFrames
from lifd.errors import (
    ConfigError,
    InvalidDtypeError,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
)

__all__ = ["MAX_STEPS", "MetaWorldConfig", "MetaWorldEnv", "env_id", "register_envs"]

MAX_STEPS = 500
"""The benchmark's episode length (``SawyerXYZEnv.max_path_length``)."""

Obs = dict[str, Any]
FloatArray = npt.NDArray[np.float64]
_LAYOUT_SEED_HIGH = 2**31 - 1


@dataclass(frozen=True)
class MetaWorldConfig:
    """Options of `MetaWorldEnv`.

    Attributes:
        resolution: ``(W, H)`` of the policy image (the ``front`` camera), pixels.
        view_resolution: ``(W, H)`` of the training views from `MetaWorldEnv.render_views`.
        max_steps: steps before truncation, in ``[1, 500]``.
        terminate_on_success: end the episode on the first successful step.
        rgb: render the policy image into every observation.
        show_sites: draw the model's visible sites as the benchmark does (the goal marker among
            them: without it a reach or push goal cannot be seen).
        fovy: vertical field of view of the rig cameras, degrees.
    """

    resolution: tuple[int, int] = (224, 224)
    view_resolution: tuple[int, int] = (224, 224)
    max_steps: int = MAX_STEPS
    terminate_on_success: bool = True
    rgb: bool = True
    show_sites: bool = True
    fovy: float = 45.0

    def __post_init__(self) -> None:
        """Check every field (raises `lifd.errors.ConfigError`)."""
        for name in ("resolution", "view_resolution"):
            value = getattr(self, name)
            try:
                if len(value) != 2:
                    raise TypeError
                object.__setattr__(self, name, check_resolution(*value))
            except (TypeError, ValueError, InvalidInputError):
                raise ConfigError(
                    f"{name} must be two positive integers (W, H), got {value!r}"
                ) from None
        steps = self.max_steps
        if not _is_int(steps) or not 1 <= steps <= MAX_STEPS:
            raise ConfigError(f"max_steps must be an integer in [1, {MAX_STEPS}], got {steps!r}")
        fovy: object = self.fovy
        if not isinstance(fovy, int | float) or not 0.0 < fovy < 180.0:
            raise ConfigError(f"fovy must be in (0, 180) degrees, got {self.fovy!r}")


class MetaWorldEnv(gym.Env[Obs, npt.NDArray[np.float32]]):
    """One MetaWorld v3 task with the seven-view rig (see the module docstring).

    Args:
        task: a v3 task name (``"pick-place-v3"``; ``"pick-place"`` also works).
        config: the options; None uses the defaults.
        render_mode: None or ``"rgb_array"`` (`render` returns the policy image).

    Raises:
        ConfigError: An unknown task or a bad option.
        MetaWorldUnavailableError: The ``metaworld`` package does not import.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}  # noqa: RUF012 (gym API)

    def __init__(
        self,
        task: str,
        config: MetaWorldConfig | None = None,
        render_mode: str | None = None,
    ) -> None:
        cfg = config or MetaWorldConfig()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = resolve_task(task)
        self.config = cfg
        self.render_mode = render_mode
        self.rig: CameraRig = metaworld_rig(
            cfg.view_resolution, policy_resolution=cfg.resolution, fovy=cfg.fovy
        )
        self.sim: Any = new_sim(self.task, self.rig)
        self._instruction = instruction(self.task)
        width, height = cfg.resolution
        obs_spaces: dict[str, spaces.Space[Any]] = {}
        if cfg.rgb:
            obs_spaces["rgb"] = spaces.Box(0, 255, (height, width, 3), np.uint8)
        hand = self.sim._HAND_SPACE
        obs_spaces["hand_pos"] = spaces.Box(
            np.asarray(hand.low, np.float32), np.asarray(hand.high, np.float32), (3,), np.float32
        )
        obs_spaces["gripper"] = spaces.Box(0.0, 1.0, (1,), np.float32)
        state = self.sim.sawyer_observation_space
        obs_spaces["state"] = spaces.Box(state.low, state.high, state.shape, np.float64)
        obs_spaces["instruction"] = spaces.Text(
            max_length=200, min_length=1, charset=string.printable
        )
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self._renderer: RGBDRenderer | None = None
        self._state: FloatArray = np.zeros(39)
        self._layout: FloatArray = np.zeros(0)
        self._layout_seed: int | None = None
        self._steps = 0
        self._needs_reset = True

    # -- Gymnasium API -----------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        """Start an episode on a seeded layout.

        Args:
            seed: layout seed (a non-negative integer): the same seed, the same layout. None
                draws one from the env's generator.
            options: unused (accepted for the Gymnasium API).

        Returns:
            (observation, info) with ``layout_seed``, ``layout`` and ``instruction``.

        Raises:
            ConfigError: A negative or non-integer seed.
        """
        del options
        if seed is not None and (not _is_int(seed) or seed < 0):
            raise ConfigError(f"seed must be a non-negative integer or None, got {seed!r}")
        super().reset(seed=seed)
        layout_seed = (
            seed if seed is not None else int(self.np_random.integers(0, _LAYOUT_SEED_HIGH))
        )
        self._state, self._layout = reset_layout(self.sim, layout_seed)
        self._layout_seed = layout_seed
        self._steps = 0
        self._needs_reset = False
        info = {
            "layout_seed": layout_seed,
            "layout": self._layout.tolist(),
            "instruction": self._instruction,
            "task": self.task,
            "success": False,
        }
        return self._observation(), info

    def step(self, action: npt.ArrayLike) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply one benchmark action (see the module docstring).

        Args:
            action: ``(4,)`` ``[dx, dy, dz, grip]`` in ``[-1, 1]``.

        Returns:
            (observation, reward, terminated, truncated, info); ``info`` is the benchmark's
            (``success`` as a bool, ``near_object``, ``grasp_success``, ...) plus
            ``action_clipped``.

        Raises:
            ShapeError: The action is not 4 numbers.
            NonFiniteError: NaN or inf in the action.
            InvalidDtypeError: A non-numeric action.
            ResetNeeded: Before `reset` or after the episode ended.
        """
        if self._needs_reset:
            raise ResetNeeded("call reset() before step() (and after an episode ends)")
        a = _check_action(action)
        clipped = np.clip(a, -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state, reward, _, _, sim_info = self.sim.step(clipped.astype(np.float32))
        self._state = np.asarray(state, dtype=np.float64)
        self._steps += 1
        success = bool(sim_info.get("success", 0.0) >= 1.0)
        terminated = success and self.config.terminate_on_success
        truncated = not terminated and self._steps >= self.config.max_steps
        self._needs_reset = terminated or truncated
        info = {k: v for k, v in sim_info.items() if k != "success"}
        info["success"] = success
        info["action_clipped"] = bool(np.any(clipped != a))
        return self._observation(), float(reward), terminated, truncated, info

    def render(self) -> npt.NDArray[np.uint8] | None:
        """The policy image, ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``), else None."""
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
    def model(self) -> Any:  # noqa: ANN401 (mujoco.MjModel)
        """The compiled ``mujoco.MjModel`` (the benchmark's model plus the rig's cameras)."""
        return self.sim.model

    @property
    def data(self) -> Any:  # noqa: ANN401 (mujoco.MjData)
        """The ``mujoco.MjData`` of the current state."""
        return self.sim.data

    @property
    def instruction(self) -> str:
        """The task's instruction text."""
        return self._instruction

    @property
    def layout(self) -> FloatArray:
        """The current episode's layout vector (the benchmark's ``rand_vec``), a copy."""
        return self._layout.copy()

    @property
    def layout_seed(self) -> int | None:
        """The current episode's layout seed (None before the first reset)."""
        return self._layout_seed

    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._steps

    @property
    def state(self) -> FloatArray:
        """The ``(39,)`` benchmark observation of the current step, a copy."""
        return self._state.copy()

    def render_views(
        self,
        cameras: Sequence[str] | None = None,
        *,
        segmentation: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> ViewFrames:
        """Render rig (or model) cameras of the current state with depth and camera geometry.

        Args:
            cameras: camera names; None is the whole rig, ``front`` first, at the training
                views' size.
            segmentation: also the object-id pass.
            width: image width (default: ``config.view_resolution``).
            height: image height.

        Returns:
            `lifd.envs.render.ViewFrames`: ``rgb`` ``(V, H, W, 3)`` uint8, ``depth``
            ``(V, H, W)`` metres along each optical axis, ``valid``, ``intrinsics``
            ``(V, 3, 3)``, ``extrinsics`` ``(V, 3, 4)`` camera-from-world.
        """
        names = list(cameras) if cameras is not None else list(self.rig.names)
        vw, vh = self.config.view_resolution
        return self._get_renderer().render_views(
            self.data, names, segmentation=segmentation, width=width or vw, height=height or vh
        )

    # -- internals -----------------------------------------------------------------------------

    def _get_renderer(self) -> RGBDRenderer:
        if self._renderer is None:
            (pw, ph), (vw, vh) = self.config.resolution, self.config.view_resolution
            self._renderer = RGBDRenderer(
                self.model, max(pw, vw), max(ph, vh), show_sites=self.config.show_sites
            )
        return self._renderer

    def _render_policy(self) -> npt.NDArray[np.uint8]:
        width, height = self.config.resolution
        frame = self._get_renderer().render(self.data, ANCHOR_VIEW, width=width, height=height)
        return frame.rgb

    def _observation(self) -> Obs:
        obs: Obs = {}
        if self.config.rgb:
            obs["rgb"] = self._render_policy()
        obs["hand_pos"] = self._state[:3].astype(np.float32)
        obs["gripper"] = np.clip(self._state[3:4], 0.0, 1.0).astype(np.float32)
        obs["state"] = self._state.copy()
        obs["instruction"] = self._instruction
        return obs


def env_id(task: str) -> str:
    """Gymnasium id of a task's environment, e.g. ``"lifd/MetaWorld-pick-place-v3"``."""
    return f"lifd/MetaWorld-{resolve_task(task)}"


def register_envs() -> tuple[str, ...]:
    """Register the 50 tasks with Gymnasium (idempotent).

    Returns:
        The ids, e.g. ``gymnasium.make("lifd/MetaWorld-push-v3", config=MetaWorldConfig())``.
    """
    ids = []
    for task in TASKS:
        name = env_id(task)
        if name not in gym.registry:
            gym.register(name, entry_point=f"{__name__}:MetaWorldEnv", kwargs={"task": task})
        ids.append(name)
    return tuple(ids)


def _is_int(value: object) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _check_action(action: npt.ArrayLike) -> FloatArray:
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidDtypeError(
            f"the action must be 4 numbers [dx, dy, dz, grip], got {action!r}"
        ) from exc
    if a.shape != (4,):
        raise ShapeError(f"the action must have shape (4,) = [dx, dy, dz, grip], got {a.shape}")
    if not np.isfinite(a).all():
        raise NonFiniteError(f"the action must be finite, got {a.tolist()}")
    return a
