"""The deploy loop: image and robot state in, timestamped waypoints out, every episode recorded.

One episode, at the policy rate ``rate`` (5-15 Hz, period ``dt``), on the step grid
``t_start + n * dt``:

1. read the robot state (`UR5eController.state`; a latched fault ends the episode with
   `RobotFaultError`) and a frame (`lifd.deploy.camera`; the simulator's frame is stamped on
   the controller clock and moved to host time with the newest package's host-minus-
   controller offset);
2. stop when the simulator says the task succeeded or failed (judged at the frame's state, as
   ``lifd eval`` judges each step) or after ``max_steps`` actions;
3. ``proprio = [q (6), TCP pose (6), gripper opening (1)]`` from the measured state and the
   gripper channel (`lifd.deploy.gripper`), ``policy.act`` on ``{"rgb", "proprio",
   "instruction"}``;
4. `lifd.deploy.timing.stamp_actions`: action k due at ``t_obs + (k + offset) * dt``, late ones
   dropped, DP's over-budget fallback; each kept pose goes to
   `UR5eController.schedule_waypoint` (clipped into the environment's action box first, as an
   environment step clips), the first kept opening to the gripper at once;
5. the step is recorded (`lifd.deploy.recorder`).

Episode ``i`` against the simulator is the episode of reset seed
``lifd.eval.seeds.episode_seed(seed, task, i)`` (the simulator is reset to it before the
control loop connects), so ``lifd eval --seeds 1 --rollouts N`` with ``--seed 0`` runs the same
N episodes. Each episode has its own control-loop connection; on every exit path the arm is
stopped (`UR5eController.stop`, then the context's brake-and-disconnect) and what was recorded
is committed.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lifd.control.robot import ControlLimits, RobotFaultError, UR5eController
from lifd.deploy.camera import CameraSource, SimCamera, fit_image, open_camera
from lifd.deploy.gripper import Gripper, NoGripper, RtdeGripper
from lifd.deploy.policies import DeployPolicy, build_policy
from lifd.deploy.recorder import DeployRecorder
from lifd.deploy.timing import StepCounters, check_action, stamp_actions
from lifd.errors import ConfigError, InvalidInputError, LifdError, NonFiniteError

__all__ = ["DeployConfig", "DeployResult", "EpisodeOutcome", "deploy"]

ACTION_DIM = 7
REAL_MAX_STEPS = 300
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


@dataclass
class EpisodeOutcome:
    """How one episode went.

    Attributes:
        index: episode number in the run.
        seed: the simulator's reset seed (None on a real camera).
        success: the simulator's success flag at the last frame (False on a real camera).
        failed: the simulator's failure flag.
        steps: actions taken.
        outcome: ``success``, ``failed``, ``step_limit`` or ``error``.
        error: the error's text, if any.
        counters: the scheduling totals.
        loop: the control loop's `RobotStats` as a dict.
        rejected: waypoints the controller refused (unreachable poses), skipped.
    """

    index: int
    seed: int | None
    success: bool = False
    failed: bool = False
    steps: int = 0
    outcome: str = "step_limit"
    error: str | None = None
    counters: StepCounters = field(default_factory=StepCounters)
    loop: dict[str, Any] = field(default_factory=dict)
    rejected: int = 0

    def to_json(self) -> dict[str, Any]:
        """JSON-ready fields (the scheduling totals flattened in)."""
        return {
            "index": self.index,
            "seed": self.seed,
            "success": self.success,
            "failed": self.failed,
            "steps": self.steps,
            "outcome": self.outcome,
            "error": self.error,
            "rejected_waypoints": self.rejected,
            **self.counters.to_json(),
            "loop": {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.loop.items()
            },
        }


@dataclass
class DeployResult:
    """A deploy run's outcome.

    Attributes:
        episodes: one `EpisodeOutcome` per episode run (an episode cut by an error included).
        summary: the JSON summary (also written to ``<out>/deploy.json``).
        error: the error that ended the run early, if any.
    """

    episodes: list[EpisodeOutcome]
    summary: dict[str, Any]
    error: LifdError | None = None


def _clip_target(action: np.ndarray[Any, Any], limits: ControlLimits) -> np.ndarray[Any, Any]:
    """The pose clipped into the env's action box and the loop's workspace, opening to [0, 1]."""
    from lifd.envs.ur5e.env import ACTION_HIGH, ACTION_LOW

    lo = np.maximum(ACTION_LOW[:3], np.asarray(limits.workspace_min))
    hi = np.minimum(ACTION_HIGH[:3], np.asarray(limits.workspace_max))
    out = action.copy()
    out[:3] = np.clip(out[:3], lo, hi)
    out[6] = min(max(float(out[6]), 0.0), 1.0)
    return out


class _Episode:
    """One episode's loop (see the module docstring); raises on the first problem."""

    def __init__(
        self,
        cfg: DeployConfig,
        robot: UR5eController,
        camera: CameraSource,
        gripper: Gripper,
        recorder: DeployRecorder,
        image_size: tuple[int, int],
    ) -> None:
        self.cfg, self.robot, self.camera = cfg, robot, camera
        self.gripper, self.recorder, self.image_size = gripper, recorder, image_size

    def run(
        self, policy: DeployPolicy, instruction: str, max_steps: int, out: EpisodeOutcome
    ) -> None:
        cfg, robot = self.cfg, self.robot
        dt = 1.0 / cfg.rate
        t_start = time.monotonic() + dt
        for step in range(max_steps + 1):
            wait = t_start + step * dt - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            state = robot.state()
            if state.fault is not None:
                raise RobotFaultError(f"step {step}: the control loop faulted: {state.fault}")
            # host minus controller time from the newest package: unlike the loop's
            # filtered estimate it follows a controller clock that drifts (a simulator
            # falling behind real time on a loaded host); it errs late by the package's
            # transfer delay only
            frame = self.camera.read(state.host_time - state.controller_time)
            scene = frame.scene
            if scene is not None:
                out.success, out.failed = bool(scene["success"]), bool(scene["failed"])
            if out.success or out.failed or step == max_steps:
                out.outcome = "success" if out.success else "failed" if out.failed else "step_limit"
                return
            state = robot.state()
            rgb = fit_image(frame.rgb, self.image_size)
            proprio = np.concatenate([state.q, state.tcp_pose, [self.gripper.opening()]]).astype(
                np.float32
            )
            obs: dict[str, Any] = {"rgb": rgb, "proprio": proprio, "instruction": instruction}
            if scene is not None:
                obs["scene"] = scene
            actions = check_action(policy.act(obs), ACTION_DIM, step)
            sched = stamp_actions(
                actions,
                frame.time,
                dt,
                time.monotonic(),
                t_start=t_start,
                offset=cfg.action_offset,
                exec_latency=cfg.exec_latency,
            )
            first = _clip_target(sched.actions[0], robot.limits)
            for t, a in zip(sched.times, sched.actions, strict=True):
                try:
                    robot.schedule_waypoint(_clip_target(a, robot.limits)[:6], float(t))
                except NonFiniteError:
                    raise
                except InvalidInputError:
                    out.rejected += 1  # unreachable: keep the plan, count it
            self.gripper.command(float(first[6]))
            t_send = time.monotonic()
            out.counters.add(sched, t_send - frame.time)
            self.recorder.add(
                rgb,
                proprio,
                actions[0],
                {
                    "capture_time": frame.time,
                    "controller_time": state.controller_time,
                    "send_time": t_send,
                    "target_time": float(sched.times[0]),
                },
            )
            out.steps += 1


def _resolution(cfg: DeployConfig, camera: CameraSource, side: int | None) -> tuple[int, int]:
    if cfg.resolution is not None:
        return cfg.resolution
    if side is not None:
        return (side, side)
    if isinstance(camera, SimCamera):
        return (int(camera.info["width"]), int(camera.info["height"]))
    return (112, 112)


def _max_steps(cfg: DeployConfig, task: str | None) -> int:
    if cfg.max_steps is not None:
        return cfg.max_steps
    if task is None:
        return REAL_MAX_STEPS
    from lifd.envs.ur5e.env import MAX_STEPS

    return max(1, round(MAX_STEPS[task] * cfg.rate / 10.0))  # type: ignore[index]


def _summary(
    cfg: DeployConfig,
    task: str | None,
    episodes: list[EpisodeOutcome],
    store: str,
    error: LifdError | None,
) -> dict[str, Any]:
    from lifd.eval.stats import task_stat

    judged = [e for e in episodes if e.outcome != "error"]
    success = task_stat([(0, float(e.success)) for e in judged]) if judged else None
    totals = StepCounters()
    for e in episodes:
        totals.merge(e.counters)
    return {
        "policy": cfg.policy,
        "task": task,
        "camera": cfg.camera,
        "robot": f"{cfg.robot}:{cfg.rtde_port}",
        "rate": cfg.rate,
        "frequency": cfg.frequency,
        "base_seed": cfg.seed,
        "episodes": len(episodes),
        "success": success.to_json() if success is not None else None,
        "success_text": success.text() + " %" if success is not None else None,
        "scheduling": totals.to_json(),
        "rejected_waypoints": sum(e.rejected for e in episodes),
        "per_episode": [e.to_json() for e in episodes],
        "store": store,
        "error": None if error is None else f"{type(error).__name__}: {error}",
    }


def deploy(cfg: DeployConfig, policy: DeployPolicy | None = None) -> DeployResult:
    """Run ``cfg.episodes`` episodes of a policy on the robot (see the module docstring).

    Args:
        cfg: the options.
        policy: a policy object to run instead of building ``cfg.policy`` (which then only
            labels the run); its images are the camera's, at ``cfg.resolution`` if given.

    Returns:
        The `DeployResult`; ``<out>/deploy.json`` holds its summary and ``<out>/episodes``
        the recorded episodes. An error after set-up ends the run early: the arm is stopped,
        the episodes recorded so far (the cut one included) stay, and the error is in
        ``result.error`` (and the summary).

    Raises:
        ConfigError, CheckpointError, CameraError: before anything moves (bad flags, a
            checkpoint that cannot run here, no camera); `RobotConnectionError` when the
            robot cannot be reached for the first episode.
    """
    from lifd.eval.seeds import episode_seed

    out_dir = Path(cfg.out)
    camera = open_camera(cfg.camera)
    recorder: DeployRecorder | None = None
    episodes: list[EpisodeOutcome] = []
    error: LifdError | None = None
    simulated = isinstance(camera, SimCamera)
    task = str(camera.info["task"]) if isinstance(camera, SimCamera) else None
    store_path = out_dir / "episodes"
    try:
        side: int | None = None
        if policy is None:
            policy, side = build_policy(
                cfg.policy,
                simulated=simulated,
                task=task,
                rate=cfg.rate,
                steps=cfg.steps,
                device=cfg.device,
                preset=cfg.preset,
            )
        image_size = _resolution(cfg, camera, side)
        max_steps = _max_steps(cfg, task)
        out_dir.mkdir(parents=True, exist_ok=True)
        recorder = DeployRecorder(store_path, image_size)
        bar = _progress(cfg, max_steps)
        for index in range(cfg.episodes):
            seed = episode_seed(cfg.seed, task, index) if task is not None else None
            outcome = EpisodeOutcome(index, seed)
            episodes.append(outcome)
            try:
                _one_episode(cfg, camera, policy, recorder, image_size, max_steps, outcome)
            except LifdError as exc:
                if index == 0 and outcome.steps == 0 and _is_connection(exc):
                    # nothing reachable: a set-up error, not a run result
                    raise type(exc)(
                        f"the robot at {cfg.robot} (RTDE port {cfg.rtde_port}, script port "
                        f"{cfg.script_port}) cannot be reached: {exc}"
                    ) from exc
                error = exc
                break
            finally:
                if bar is not None:
                    bar.update(1)
                    done = [e for e in episodes if e.outcome != "error"]
                    bar.set_postfix(success=f"{sum(e.success for e in done)}/{len(done)}")
        if bar is not None:
            bar.close()
    finally:
        camera.close()
        stored = 0
        if recorder is not None:
            stored = recorder.episodes
            recorder.close()
    summary = _summary(cfg, task, episodes, str(store_path), error)
    summary["stored_episodes"] = stored
    _write_json(out_dir / "deploy.json", summary)
    return DeployResult(episodes, summary, error)


def _is_connection(exc: LifdError) -> bool:
    from lifd.control.robot import RobotConnectionError
    from lifd.deploy.gripper import GripperError

    return isinstance(exc, RobotConnectionError | GripperError)


def _one_episode(
    cfg: DeployConfig,
    camera: CameraSource,
    policy: DeployPolicy,
    recorder: DeployRecorder,
    image_size: tuple[int, int],
    max_steps: int,
    outcome: EpisodeOutcome,
) -> None:
    """Reset the scene, connect, run, stop, commit (whatever happens)."""
    instruction = cfg.instruction or ""
    if isinstance(camera, SimCamera) and outcome.seed is not None:
        instruction = str(camera.reset(outcome.seed)["instruction"])
    recorder.begin(
        {
            "suite": "ur5e",
            "kind": "deploy",
            "task": camera.info["task"] if isinstance(camera, SimCamera) else None,
            "instruction": instruction,
            "index": outcome.index,
            "seed": outcome.seed,
            "base_seed": cfg.seed,
            "method": cfg.policy,
            "rate": cfg.rate,
            "camera": cfg.camera,
            "resolution": list(image_size),
        }
    )
    gripper: Gripper = NoGripper()
    try:
        with UR5eController(
            cfg.robot,
            cfg.frequency,
            rtde_port=cfg.rtde_port,
            script_port=cfg.script_port,
            dashboard_port=cfg.dashboard_port,
            silence_fault=_silence_fault(cfg, camera),
        ) as robot:
            try:
                if cfg.gripper:
                    gripper = RtdeGripper(cfg.robot, cfg.rtde_port)
                seed_fn = getattr(policy, "seed", None)
                if callable(seed_fn) and outcome.seed is not None:
                    seed_fn(outcome.seed)
                policy.reset(instruction)
                _Episode(cfg, robot, camera, gripper, recorder, image_size).run(
                    policy, instruction, max_steps, outcome
                )
            finally:
                with contextlib.suppress(LifdError):
                    robot.stop()
                    robot.wait_until_settled(timeout=2.0)
                with contextlib.suppress(LifdError):
                    outcome.loop = asdict(robot.stats())
    except LifdError as exc:
        outcome.outcome, outcome.error = "error", f"{type(exc).__name__}: {exc}"
        raise
    finally:
        gripper.close()
        recorder.end(
            success=outcome.success,
            outcome=outcome.outcome,
            error=outcome.error,
            dropped_actions=outcome.counters.dropped,
            rescheduled_steps=outcome.counters.rescheduled,
        )


def _silence_fault(cfg: DeployConfig, camera: CameraSource) -> float:
    if cfg.silence_fault is not None:
        return cfg.silence_fault
    return SIM_SILENCE_FAULT if isinstance(camera, SimCamera) else 3.0


def _progress(cfg: DeployConfig, max_steps: int) -> Any:  # noqa: ANN401 - a tqdm bar or None
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.episodes, desc=f"deploy {cfg.policy}", unit="episode")


def _write_json(path: Path, data: dict[str, Any]) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(path)
