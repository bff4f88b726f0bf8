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
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from lifd.control.robot import ControlLimits, UR5eController
from lifd.deploy.camera import CameraSource, SimCamera, fit_image, open_camera
from lifd.deploy.gripper import Gripper, NoGripper, RtdeGripper
from lifd.deploy.options import SIM_SILENCE_FAULT, DeployConfig
from lifd.deploy.policies import SIM_ONLY, build_policy, check_checkpoint
from lifd.deploy.recorder import DeployRecorder
from lifd.deploy.report import DeployResult, EpisodeOutcome, summarize, write_json
from lifd.deploy.timing import check_action, stamp_actions
from lifd.errors import ConfigError, InvalidInputError, LifdError, NonFiniteError, RobotFaultError
from lifd.policy.protocol import Policy

__all__ = ["DeployConfig", "DeployResult", "EpisodeOutcome", "deploy"]

ACTION_DIM = 7
REAL_MAX_STEPS = 300
_MAX_FREQUENCY = 500.0  # the e-Series' RTDE output rate; a CB3 refuses above 125 itself


def _target_box(limits: ControlLimits, simulated: bool) -> tuple[np.ndarray[Any, Any], ...]:
    """The (3,) corners the TCP targets are clipped to.

    The loop's workspace box and, against the simulator only, the tabletop world's action box
    (the box its policies trained in); a real arm is bounded by its `ControlLimits` alone.
    """
    lo = np.asarray(limits.workspace_min, dtype=np.float64)
    hi = np.asarray(limits.workspace_max, dtype=np.float64)
    if simulated:
        from lifd.envs.ur5e.env import ACTION_HIGH, ACTION_LOW

        lo, hi = np.maximum(ACTION_LOW[:3], lo), np.minimum(ACTION_HIGH[:3], hi)
    return lo, hi


def _clip_target(
    action: np.ndarray[Any, Any], box: tuple[np.ndarray[Any, Any], ...]
) -> np.ndarray[Any, Any]:
    """The pose clipped into ``box`` (see `_target_box`), the opening to [0, 1]."""
    out = action.copy()
    out[:3] = np.clip(out[:3], box[0], box[1])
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
        self.box = _target_box(robot.limits, isinstance(camera, SimCamera))

    def run(self, policy: Policy, instruction: str, max_steps: int, out: EpisodeOutcome) -> None:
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
            obs: dict[str, Any] = {"rgb": rgb, "proprio": proprio}
            if instruction:
                obs["instruction"] = instruction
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
            first = _clip_target(sched.actions[0], self.box)
            for t, a in zip(sched.times, sched.actions, strict=True):
                try:
                    robot.schedule_waypoint(_clip_target(a, self.box)[:6], float(t))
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


def deploy(cfg: DeployConfig, policy: Policy | None = None) -> DeployResult:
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
    _check_before_camera(cfg, out_dir, check_policy=policy is None)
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
        if side is not None and not simulated and not cfg.instruction:
            raise ConfigError("a checkpoint on a real camera needs --instruction (the task)")
        image_size = _resolution(cfg, camera, side)
        if side is not None:
            _warm_up(policy, image_size, task_instruction(camera, cfg))
        max_steps = _max_steps(cfg, task)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {str(out_dir)!r} cannot be created: {exc}") from exc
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
    summary = summarize(cfg, task, episodes, str(store_path), error)
    summary["stored_episodes"] = stored
    write_json(out_dir / "deploy.json", summary)
    return DeployResult(episodes, summary, error)


def _check_before_camera(cfg: DeployConfig, out_dir: Path, *, check_policy: bool) -> None:
    """Refuse bad flags before the camera (or anything else) is opened.

    Raises:
        ConfigError: ``--frequency`` outside (0, 500] Hz, ``--out`` an existing non-folder,
            ``--policy`` neither a baseline nor a folder.
        CheckpointError: ``--policy`` a folder `check_checkpoint` refuses.
    """
    if not (math.isfinite(cfg.frequency) and 0.0 < cfg.frequency <= _MAX_FREQUENCY):
        raise ConfigError(f"--frequency must be in (0, {_MAX_FREQUENCY:g}] Hz, got {cfg.frequency}")
    if cfg.frequency < cfg.rate:
        raise ConfigError(
            f"--frequency ({cfg.frequency:g} Hz) must be at least --rate ({cfg.rate:g} Hz)"
        )
    for parent in (out_dir, *out_dir.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out {str(out_dir)!r}: {str(parent)!r} is not a folder")
            break
    if check_policy and cfg.policy not in ("hold", *SIM_ONLY):
        check_checkpoint(cfg.policy, cfg.preset)


def task_instruction(camera: CameraSource, cfg: DeployConfig) -> str | None:
    """The instruction the simulator's current episode has, else ``--instruction``."""
    if isinstance(camera, SimCamera):
        return str(camera.info["instruction"])
    return cfg.instruction


def _warm_up(policy: Policy, size: tuple[int, int], instruction: str | None) -> None:
    """One throw-away step before any clock runs.

    A checkpoint's first ``act`` loads the language encoder and initialises torch: seconds
    that must not land in an episode's first step.
    """
    w, h = size
    obs: dict[str, Any] = {
        "rgb": np.zeros((h, w, 3), np.uint8),
        "proprio": np.zeros(13, np.float32),
    }
    if instruction:
        obs["instruction"] = instruction
    policy.reset(instruction)
    policy.act(obs)
    policy.reset(instruction)


def _is_connection(exc: LifdError) -> bool:
    from lifd.errors import GripperError, RobotConnectionError

    return isinstance(exc, RobotConnectionError | GripperError)


def _one_episode(
    cfg: DeployConfig,
    camera: CameraSource,
    policy: Policy,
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
                policy.reset(instruction or None)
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
