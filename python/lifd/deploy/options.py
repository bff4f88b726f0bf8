"""The options of ``lifd deploy`` (`DeployConfig`), checked where they are made."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lifd.errors import ConfigError

__all__ = ["SIM_SILENCE_FAULT", "DeployConfig"]

SIM_SILENCE_FAULT = 50.0
"""Stream-gap fault threshold [periods] against the simulator (see `DeployConfig`)."""


@dataclass(frozen=True)
class DeployConfig:
    """Options of ``lifd deploy`` (the CLI's flags, same names).

    Attributes:
        policy: ``hold``, ``expert``, ``random`` or a checkpoint folder.
        camera: ``sim://HOST:PORT`` or ``opencv:INDEX``.
        robot: the controller's host.
        rtde_port, script_port, dashboard_port: its ports.
        out: output folder (``episodes/`` store, ``deploy.json``).
        episodes: episodes to run.
        max_steps: actions per episode (None: the task's ``MAX_STEPS`` at ``rate``; 300 on a
            real camera).
        rate: policy rate [Hz], 5-15.
        seed: base seed of the episodes' reset seeds (simulator).
        frequency: control-loop rate [Hz] (RTDE output rate).
        action_offset: steps between an observation and its first action.
        exec_latency: an action must be due at least this far ahead to be sent [s].
        gripper: command the gripper over RTDE register 40 (else no gripper channel).
        resolution: (W, H) of the policy image (None: the checkpoint's side, else the
            simulator's camera, else 112 x 112).
        instruction: the instruction on a real camera (the simulator gives its own).
        steps, device, preset: J, torch device and expected preset of a checkpoint.
        silence_fault: control-loop stream gap [periods] that faults; None: 3 on a real
            robot, `SIM_SILENCE_FAULT` against the simulator (a Python process whose ticks
            run late on a loaded host, which a real arm's 3 periods would rightly fault).
        progress: show a progress bar.
    """

    policy: str
    camera: str = "sim://127.0.0.1:30010"
    robot: str = "127.0.0.1"
    rtde_port: int = 30004
    script_port: int = 30003
    dashboard_port: int = 29999
    out: str = "runs/deploy"
    episodes: int = 1
    max_steps: int | None = None
    rate: float = 10.0
    seed: int = 0
    frequency: float = 125.0
    action_offset: int = 1
    exec_latency: float = 0.01
    gripper: bool = True
    resolution: tuple[int, int] | None = None
    instruction: str | None = None
    steps: int | None = None
    device: str = "cpu"
    preset: str | None = None
    silence_fault: float | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        """Check the numbers (raises `lifd.errors.ConfigError` naming the flag)."""
        if not 5.0 <= self.rate <= 15.0:
            raise ConfigError(f"--rate must be in [5, 15] Hz, got {self.rate}")
        for name, low in (("episodes", 1), ("seed", 0), ("action_offset", 0)):
            v: object = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(
                    f"--{name.replace('_', '-')} must be an integer >= {low}, got {v!r}"
                )
        m: object = self.max_steps
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ConfigError(f"--max-steps must be a positive integer, got {m!r}")
        if not (math.isfinite(self.exec_latency) and 0 <= self.exec_latency < 1 / self.rate):
            raise ConfigError(f"--exec-latency must be in [0, 1 / rate) s, got {self.exec_latency}")
        if self.silence_fault is not None and not self.silence_fault >= 2.0:
            raise ConfigError(f"--silence-fault must be >= 2 periods, got {self.silence_fault}")
