"""The composition root of a task simulator: controller, network face and camera endpoint.

``lifd sim-robot --task OM`` runs a `TaskSimulator`: a `lifd.sim.task.TaskScene` (the family's
world, whose arm the controller drives), the `lifd.sim.server.SimServer` around the controller
(RTDE, dashboard, script ports) and the `lifd.sim.camera.CameraServer` serving the policy
camera. Everything below this module knows only what it uses; this module wires them.
"""

from __future__ import annotations

from dataclasses import replace

from lifd.errors import ConfigError
from lifd.sim.camera import CameraServer
from lifd.sim.controller import Controller
from lifd.sim.server import ServerConfig, SimServer
from lifd.sim.task import TaskScene

__all__ = ["TaskSimulator", "with_task_physics"]


class TaskSimulator:
    """The simulated UR5e in a task scene with its camera endpoint: what ``--task`` starts.

    Use as a context manager (or `start` / `close`)::

        cfg = ServerConfig(controller=ControllerConfig(series=CB3)).with_free_ports()
        with TaskSimulator(cfg, "OM", seed=3) as sim:
            sim.server.ports["rtde"], sim.camera_port

    Args:
        config: the server's ports and controller options; its physics must be ``dynamic``
            (`with_task_physics` gives such a config).
        task: family name.
        seed: reset seed of the first episode.
        image_size: (W, H) of the policy camera [px].
        camera_port: the camera endpoint's TCP port (0: a free one).
        scene: the task scene's variation, ``"full"`` or ``"plain"``.

    Raises:
        ConfigError: an unknown family, a bad size or ``ideal`` physics.
    """

    def __init__(
        self,
        config: ServerConfig,
        task: str,
        seed: int = 0,
        image_size: tuple[int, int] = (112, 112),
        camera_port: int = 0,
        scene: str = "full",
    ) -> None:
        if config.controller.physics != "dynamic":
            raise ConfigError(
                "a task scene needs --servoj dynamic (objects only move under real physics)"
            )
        self.scene = TaskScene(task, seed, image_size, scene)
        controller = Controller(config.controller, arm=self.scene.arm)
        self.scene.attach(controller)
        self.server = SimServer(config, controller=controller)
        self._camera_port = camera_port
        self.camera: CameraServer | None = None

    @property
    def camera_port(self) -> int:
        """The camera endpoint's port (after `start`)."""
        if self.camera is None:
            raise ConfigError("the task simulator is not started")
        port: int = self.camera.port
        return port

    def start(self) -> None:
        """Listen on every port and start the controller."""
        self.server.start()
        try:
            self.camera = CameraServer(
                self.scene, self.server.call, self.server.config.host, self._camera_port
            )
        except OSError:
            self.server.close()
            raise

    def close(self) -> None:
        """Stop the camera endpoint and the simulator (idempotent)."""
        if self.camera is not None:
            self.camera.close()
            self.camera = None
        self.server.close()

    def __enter__(self) -> TaskSimulator:
        """Start and return the simulator."""
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the simulator."""
        self.close()


def with_task_physics(config: ServerConfig) -> ServerConfig:
    """The same `ServerConfig` with ``dynamic`` physics (what a task scene needs)."""
    return replace(config, controller=replace(config.controller, physics="dynamic"))
