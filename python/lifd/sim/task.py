"""A task scene behind the simulated UR5e: the arm RTDE drives is the arm that pushes blocks.

``lifd sim-robot --task OM --seed N`` builds the family's `lifd.envs.ur5e.env.UR5eTabletopEnv`
(the very environment ``lifd eval`` steps, reset with the same seed, so the same episode), and
hands its world's ``(model, data, handles)`` to the controller's `SimArm` in ``dynamic`` mode:
every controller tick steps the whole tabletop world (blocks, bowl, container) under the
computed torque that tracks the servoj reference. The environment's own ``step`` is never
called; only its reset (the episode's variation) and its success test are used.

The gripper follows the register map of `lifd.control.registers`: the wanted opening is read
from `GRIPPER_INPUT` and applied at the next tick once a client has written it after the
episode's reset (until then the jaws stay open); the measured opening is published every tick
on ``GRIPPER_OUTPUT``.

Frames: `TaskScene.capture` copies the world's state on the tick thread (at the first tick
after the request) and judges the task there (`lifd.envs.ur5e.world.TaskWorld.evaluate`, as one
environment step would), then renders the policy camera ``front`` from the copy on the caller's
thread. The capture time is the controller clock of the state copied. `lifd.sim.camera`
serves this on its own TCP port; `lifd.sim.app` wires scene, controller and servers.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from lifd.control.registers import GRIPPER_INPUT, GRIPPER_REGISTER
from lifd.envs.ur5e.model import GRIPPER_MAX_WIDTH
from lifd.errors import ConfigError
from lifd.sim.robot import SimArm

if TYPE_CHECKING:
    from lifd.envs.render import RGBDRenderer
    from lifd.sim.controller import Controller
    from lifd.sim.state import Snapshot

__all__ = [
    "Capture",
    "TaskScene",
]


@dataclass(frozen=True)
class Capture:
    """One policy-camera frame and the task's state when it was taken.

    Attributes:
        rgb: (H, W, 3) uint8 image of the policy camera ``front``.
        time: controller clock of the state shown [s].
        success: the task's success test at that state (latched for the episode).
        failed: the task failed (an object off the table, a wrong order in SA).
        instruction: the episode's instruction.
        task: the family code (``OM``, ``SA``, ``HTR``, ``LR``).
        seed: the episode's reset seed.
        episode: episodes started since the simulator did (0 for the first).
        qpos, qvel: (nq,), (nv,) the whole world's state (privileged: only a scripted expert
            mirroring the scene reads it).
        mocap_pos, mocap_quat: (nmocap, 3), (nmocap, 4) mocap bodies (bowl, container).
    """

    rgb: npt.NDArray[np.uint8]
    time: float
    success: bool
    failed: bool
    instruction: str
    task: str
    seed: int
    episode: int
    qpos: npt.NDArray[np.float64]
    qvel: npt.NDArray[np.float64]
    mocap_pos: npt.NDArray[np.float64]
    mocap_quat: npt.NDArray[np.float64]


class TaskScene:
    """A UR5e task family's world, driven by the simulated controller.

    Args:
        task: family name (any spelling `lifd.envs.ur5e.tasks.resolve_family` accepts).
        seed: reset seed of the first episode.
        image_size: (W, H) of the policy camera [px].
        scene: ``"full"`` or ``"plain"`` (`lifd.envs.suite`): the variation a policy was
            trained on.

    Raises:
        ConfigError: an unknown family or scene, or a bad image size.
    """

    def __init__(
        self,
        task: str,
        seed: int = 0,
        image_size: tuple[int, int] = (112, 112),
        scene: str = "full",
    ) -> None:
        from lifd.envs.suite import ur5e_scene_config
        from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv

        w, h = image_size
        if not (16 <= w <= 1024 and 16 <= h <= 1024):
            raise ConfigError(f"camera image size must be in [16, 1024] px, got {image_size}")
        seed_value: object = seed
        if isinstance(seed_value, bool) or not isinstance(seed_value, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        config = ur5e_scene_config(scene, (w, h), (w, h))
        self.env = UR5eTabletopEnv(task, EnvConfig(rgb=False, scene=config))
        self.image_size = (w, h)
        self.task: str = self.env.family
        self.episode = 0
        self.seed = seed
        _, info = self.env.reset(seed=seed)
        self.instruction = str(info["instruction"])
        world = self.env.world
        self.arm = SimArm("dynamic", world=(world.model, world.data, world.handles))
        self._copy = mujoco.MjData(world.model)
        self._model_lock = threading.Lock()  # a reset rewrites the model a render reads
        self._gripper_since = -np.inf
        self._renderer: RGBDRenderer | None = None
        self.controller: Controller | None = None

    # -- wiring ----------------------------------------------------------------------------

    def attach(self, controller: Controller) -> None:
        """Drive the gripper from `GRIPPER_INPUT` and publish `GRIPPER_OUTPUT` every tick."""
        if controller.arm is not self.arm:
            raise ConfigError("the controller must drive this scene's arm (Controller(arm=...))")
        self.controller = controller
        controller.add_listener(self._on_tick)

    def _on_tick(self, snap: Snapshot) -> None:
        """Tick thread: the gripper register in, the measured opening out."""
        ctl = self.controller
        assert ctl is not None
        written = ctl.inputs.written_at.get(GRIPPER_INPUT, -np.inf)
        if written > self._gripper_since:
            wanted = float(ctl.inputs.in_double[GRIPPER_REGISTER])
            if np.isfinite(wanted):
                self.arm.set_gripper(min(max(wanted, 0.0), 1.0) * GRIPPER_MAX_WIDTH)
        opening = snap.gripper_width / GRIPPER_MAX_WIDTH
        ctl.out_double[GRIPPER_REGISTER] = min(max(opening, 0.0), 1.0)

    # -- episodes (call through SimServer.call: they run on the tick thread) --------------

    def reset(self, ctl: Controller, seed: int) -> str:
        """Start the episode of reset seed ``seed`` (tick thread only).

        A running program is stopped first (its targets belong to the old scene), then the
        world gets the seed's variation, the arm rests at its start joints, the jaws open.

        Returns:
            The episode's instruction.
        """
        ctl.stop_program()
        with self._model_lock:
            _, info = self.env.reset(seed=int(seed))
        ctl.reset_arm(self.arm.q)
        self._gripper_since = ctl.now
        self.seed = int(seed)
        self.episode += 1
        self.instruction = str(info["instruction"])
        return self.instruction

    def _grab(self, ctl: Controller) -> dict[str, Any]:
        """Tick thread: copy the state the last snapshot showed and judge the task."""
        world = self.env.world
        mujoco.mj_copyData(self._copy, world.model, world.data)
        status = world.evaluate()
        return {
            "time": ctl.now - ctl.tick_dt,
            "success": bool(status.success),
            "failed": bool(status.failed),
            "instruction": self.instruction,
            "seed": self.seed,
            "episode": self.episode,
            "qpos": self._copy.qpos.copy(),
            "qvel": self._copy.qvel.copy(),
            "mocap_pos": self._copy.mocap_pos.copy(),
            "mocap_quat": self._copy.mocap_quat.copy(),
        }

    # -- frames (one thread only: the renderer's GL context is bound to it) ---------------

    def capture(self, call: Any, timeout: float = 2.0) -> Capture:  # noqa: ANN401 - SimServer.call
        """The state at the next tick and the policy camera's image of it.

        Args:
            call: ``SimServer.call`` (runs a function on the tick thread and returns its value).
            timeout: how long to wait for the tick thread [s].

        Returns:
            The `Capture`.

        Raises:
            TimeoutError: the tick thread did not answer in time.
        """
        state = call(self._grab, timeout)
        if state is None:
            raise TimeoutError(f"the simulator's tick thread did not answer within {timeout} s")
        from lifd.envs.render import RGBDRenderer

        w, h = self.image_size
        with self._model_lock:
            if self._renderer is None:
                self._renderer = RGBDRenderer(self.env.world.model, w, h)
            frame = self._renderer.render(self._copy, "front", width=w, height=h)
        rgb = np.ascontiguousarray(frame.rgb, dtype=np.uint8)
        return Capture(rgb=rgb, task=self.task, **state)

    def close(self) -> None:
        """Free the renderer (call from the thread that captured)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
