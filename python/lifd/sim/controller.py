"""The simulated UR controller: one tick thread owning the arm, registers, modes and program.

Every controller tick (2 ms on e-Series, 8 ms on CB3) runs, in order:

1. queued actions (dashboard commands, uploaded programs, fault triggers);
2. input packages that arrived since the last tick (so inputs take effect at the next tick);
3. the running program's step (it reads input registers, writes output registers and
   commands the `MotionGenerator`);
4. the physics steps of the tick (4 or 16 MuJoCo steps of 0.5 ms);
5. a `Snapshot` of everything a recipe may ask for, handed to the listeners (the RTDE
   sessions pack and send it).

The controller clock is deterministic: ``timestamp = boot_offset + ticks * tick``, whatever
the wall clock does; when the host falls behind, ticks run late (and are counted), never
skipped. Only the tick thread changes the controller's state; other threads talk to it through
`submit` and `write_inputs`, both lock-free queues.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from lifd.control.rtde_wire import Value
from lifd.envs.ur5e import model as ur5e
from lifd.errors import ConfigError
from lifd.sim.robot import (
    CURRENT_PER_TORQUE,
    DEFAULT_SERVO_ACCEL,
    MotionGenerator,
    PhysicsMode,
    SimArm,
    Vec,
)
from lifd.sim.state import (
    E_SERIES,
    ESTOP_DECEL,
    SAFETY_BITS,
    STOP_DECEL,
    InputState,
    RobotMode,
    RuntimeState,
    SafetyMode,
    Series,
    Snapshot,
)

log = logging.getLogger("lifd.sim")


class Program(Protocol):
    """What the controller runs: one `tick` per controller tick while PLAYING."""

    def start(self, ctl: Controller) -> None:
        """Called once when the program is loaded (before its first tick)."""

    def tick(self, ctl: Controller) -> bool:
        """One controller tick; False ends the program (runtime_state 1)."""

    def halt(self, ctl: Controller) -> None:
        """Called when the program ends or is stopped (clear its outputs)."""


# --- the controller ---------------------------------------------------------------------------


def realtime_thread(priority: int, what: str) -> None:
    """Put the calling thread under SCHED_FIFO at ``priority`` (0: leave it; refused: warn)."""
    if priority <= 0:
        return
    try:  # pid 0: this thread only
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        log.warning("%s keeps the normal scheduler (SCHED_FIFO %d: %s)", what, priority, e)


@dataclass(frozen=True)
class ControllerConfig:
    """Options of the simulated controller.

    Attributes:
        series: `E_SERIES` (2 ms tick) or `CB3` (8 ms tick).
        physics: ``"ideal"`` (the arm is the servo reference) or ``"dynamic"`` (computed torque).
        boot_offset: controller time at tick 0 [s]; >= 40 so URCL's boot skip passes.
        q0: (6,) initial joint angles; None is the UR5e home pose.
        servo_accel: acceleration clamp of the servoj reference [rad/s²].
        version: override of the ``v`` reply (major, minor, bugfix, build); None: the series'.
        realtime: pace ticks on the wall clock; False runs only through `Controller.run_ticks`.
        rt_priority: SCHED_FIFO priority (1-99) of the tick thread and of the RTDE sessions'
            reader threads (a real controller answers its clients in real time too); 0 keeps
            the normal scheduler. Needs CAP_SYS_NICE; without it a warning is logged and the
            threads run normally.
    """

    series: Series = E_SERIES
    physics: PhysicsMode = "ideal"
    boot_offset: float = 100.0
    q0: tuple[float, ...] | None = None
    servo_accel: float = DEFAULT_SERVO_ACCEL
    version: tuple[int, int, int, int] | None = None
    realtime: bool = True
    rt_priority: int = 0

    @property
    def controller_version(self) -> tuple[int, int, int, int]:
        """What ``v`` answers."""
        return self.version if self.version is not None else self.series.version


class Controller:
    """The simulated controller: arm, motion, registers, modes, program, clock.

    Args:
        config: options; None uses the defaults (e-Series, ideal physics).
        arm: the arm to drive; None builds the bare `SimArm` of ``config``. A task scene
            (`lifd.sim.task`) passes the arm of its tabletop world.
    """

    def __init__(self, config: ControllerConfig | None = None, arm: SimArm | None = None) -> None:
        self.config = cfg = config or ControllerConfig()
        if cfg.boot_offset < 40.0:
            raise ConfigError("boot_offset must be >= 40 s (URCL skips the first 40 s)")
        self.series = cfg.series
        self.tick_dt = cfg.series.tick
        self.arm = arm if arm is not None else SimArm(cfg.physics, cfg.q0)
        self.kinematics = self.arm.kinematics
        self.motion = MotionGenerator(self.arm.q, amax=cfg.servo_accel)
        n = self.tick_dt / self.arm.timestep
        self.substeps = round(n)
        if abs(n - self.substeps) > 1e-9:
            raise ConfigError(f"tick {self.tick_dt} s is not a multiple of the physics timestep")
        self.ticks = 0
        self.robot_mode = RobotMode.RUNNING
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self.program: Program | None = None
        self.program_name = ""
        self.inputs = InputState()
        self.out_int: list[int] = [0] * 48
        self.out_double: list[float] = [0.0] * 48
        self.out_bits = 0
        self.digital_in = 0
        self.payload = 0.0
        self.payload_cog: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.messages: list[str] = []
        self._actions: queue.SimpleQueue[Callable[[Controller], object]] = queue.SimpleQueue()
        self._input_queue: queue.SimpleQueue[Sequence[tuple[str, Value]]] = queue.SimpleQueue()
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._listeners_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._exec_time = 0.0
        self._timing = _TickTiming()
        self.latest: Snapshot = self._snapshot()

    # -- time --

    @property
    def now(self) -> float:
        """Controller time [s]: ``boot_offset + ticks * tick``."""
        return self.config.boot_offset + self.ticks * self.tick_dt

    # -- threads other than the tick thread use these --

    def submit(self, action: Callable[[Controller], object]) -> None:
        """Run ``action(controller)`` at the start of the next tick (any thread)."""
        self._actions.put(action)

    def write_inputs(self, items: Sequence[tuple[str, Value]]) -> None:
        """Queue one input package's (name, value) pairs for the next tick (any thread)."""
        self._input_queue.put(items)

    def add_listener(self, fn: Callable[[Snapshot], None]) -> None:
        """Call ``fn(snapshot)`` on the tick thread after every tick (keep it short)."""
        with self._listeners_lock:
            self._listeners = [*self._listeners, fn]

    def remove_listener(self, fn: Callable[[Snapshot], None]) -> None:
        """Stop calling ``fn``."""
        with self._listeners_lock:
            self._listeners = [f for f in self._listeners if f is not fn]

    # -- lifecycle --

    def start(self) -> None:
        """Start the tick thread (paced on the wall clock)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="lifd-sim-tick", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the tick thread and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def run_ticks(self, n: int) -> Snapshot:
        """Run ``n`` ticks now on the calling thread (tests; not with a running tick thread)."""
        if self._thread is not None:
            raise RuntimeError("run_ticks needs the tick thread stopped")
        for _ in range(n):
            self._tick()
        return self.latest

    def timing(self) -> dict[str, float]:
        """Tick timing so far: period and lateness quantiles and compute time, in seconds."""
        return self._timing.summary(self.tick_dt)

    def _run(self) -> None:
        realtime_thread(self.config.rt_priority, "tick thread")
        period = self.tick_dt
        deadline = time.perf_counter()
        while not self._stop.is_set():
            wait = deadline - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            start = time.perf_counter()
            self._tick()
            end = time.perf_counter()
            self._timing.record(start, start - deadline, end - start)
            deadline += period
            if end - deadline > 10 * period:  # far behind (host stalled): start afresh
                self._timing.resyncs += 1
                deadline = end

    # -- the tick --

    def _tick(self) -> None:
        t0 = time.perf_counter()
        # the tick's time is the timestamp it publishes, so a program's "consumed at" stamp
        # equals the timestamp of the package that reports it
        self.ticks += 1
        while True:
            try:
                action = self._actions.get_nowait()
            except queue.Empty:
                break
            try:
                action(self)
            except Exception:  # one bad action must not stop the controller
                log.exception("controller action failed")
        now = self.now
        while True:
            try:
                items = self._input_queue.get_nowait()
            except queue.Empty:
                break
            self.inputs.apply(items, now)
        self._program_step()
        motion, arm = self.motion, self.arm
        dt = arm.timestep
        for _ in range(self.substeps):
            motion.step(dt)
            arm.physics_step(motion.r, motion.rd, motion.rdd)
        arm.settle(motion.r, motion.rd, motion.rdd)
        self._exec_time = time.perf_counter() - t0
        snap = self._snapshot()
        self.latest = snap
        for fn in self._listeners:
            try:
                fn(snap)
            except Exception:
                log.exception("tick listener failed")

    def _program_step(self) -> None:
        rs = self.runtime_state
        if rs == RuntimeState.PAUSING:
            self.runtime_state = RuntimeState.PAUSED
        elif rs == RuntimeState.RESUMING:
            self.runtime_state = RuntimeState.PLAYING
        elif rs == RuntimeState.STOPPING:
            self.runtime_state = RuntimeState.STOPPED
        if self.runtime_state != RuntimeState.PLAYING or self.program is None:
            return
        try:
            alive = self.program.tick(self)
        except Exception as e:
            log.exception("program %s failed", self.program_name)
            self.message(f"program {self.program_name} failed: {e}")
            alive = False
        if not alive:
            self.stop_program()

    def _snapshot(self) -> Snapshot:
        m, arm = self.motion, self.arm
        st = arm.state(m.r, m.rd)
        torque = st.torque
        current = tuple(t * CURRENT_PER_TORQUE for t in torque)
        safe = self.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
        playing = self.runtime_state == RuntimeState.PLAYING
        powered = self.robot_mode >= RobotMode.POWER_ON
        fraction = self.inputs.speed_fraction
        return Snapshot(
            tick=self.ticks,
            timestamp=self.now,
            robot_mode=int(self.robot_mode),
            safety_mode=int(self.safety_mode),
            safety_status_bits=SAFETY_BITS.get(self.safety_mode, 0),
            robot_status_bits=(1 if powered else 0) | (2 if playing else 0),
            runtime_state=int(self.runtime_state),
            target_q=tuple(m.r),
            target_qd=tuple(m.rd),
            target_qdd=tuple(m.rdd),
            actual_q=tuple(st.q),
            actual_qd=tuple(st.qd),
            target_moment=tuple(torque),
            target_current=current,
            actual_current=current,
            tcp_pose=tuple(st.tcp_pose),
            tcp_speed=tuple(st.tcp_speed),
            target_tcp_pose=tuple(st.target_tcp_pose),
            target_tcp_speed=tuple(st.target_tcp_speed),
            elbow_position=tuple(st.elbow_position),
            elbow_velocity=tuple(st.elbow_velocity),
            accelerometer=tuple(st.accelerometer),
            speed_fraction=fraction,
            speed_scaling=fraction if safe and self.robot_mode == RobotMode.RUNNING else 0.0,
            execution_time=self._exec_time * 1e3,
            digital_in=self.digital_in,
            digital_out=self.inputs.digital_out,
            analog_out=(self.inputs.analog_out[0], self.inputs.analog_out[1]),
            in_int=tuple(self.inputs.in_int),
            in_double=tuple(self.inputs.in_double),
            in_bits=self.inputs.in_bits,
            out_int=tuple(self.out_int),
            out_double=tuple(self.out_double),
            out_bits=self.out_bits,
            tcp_offset=tuple(self.kinematics.tcp_offset),
            payload=self.payload,
            payload_cog=self.payload_cog,
            external_force_torque=self.inputs.external_force_torque,
            gripper_width=arm.gripper_width(),
            program=self.program_name,
        )

    # -- actions (tick thread only: call them through `submit` from elsewhere) --

    def message(self, text: str) -> None:
        """Log a controller message (what PolyScope's log would show)."""
        log.info("%s", text)
        self.messages.append(text)
        del self.messages[:-200]

    @property
    def can_move(self) -> bool:
        """Powered, brakes released, safety normal or reduced."""
        safe = self.safety_mode in (SafetyMode.NORMAL, SafetyMode.REDUCED)
        return self.robot_mode == RobotMode.RUNNING and safe

    def load_program(self, program: Program, name: str) -> bool:
        """Replace the running program with ``program`` and play it.

        Returns:
            False (and a message) when the robot cannot run programs now.
        """
        if self.program is not None:
            self._end_program()
        if not self.can_move:
            self.message(f"program {name} not started: robot not ready")
            return False
        self.program = program
        self.program_name = name
        self.runtime_state = RuntimeState.PLAYING
        self.message(f"program {name} started")
        program.start(self)
        return True

    def _end_program(self) -> None:
        if self.program is not None:
            try:
                self.program.halt(self)
            except Exception:
                log.exception("program halt failed")
        self.program = None
        self.motion.stop(STOP_DECEL)

    def stop_program(self) -> bool:
        """Stop the running (or paused) program; the arm brakes. False when none was loaded."""
        had = self.program is not None
        if had:
            self.message(f"program {self.program_name} stopped")
        self._end_program()
        self.runtime_state = RuntimeState.STOPPED
        return had

    def pause_program(self) -> bool:
        """Pause a playing program (runtime_state 3 then 4); the arm brakes."""
        if self.runtime_state != RuntimeState.PLAYING:
            return False
        self.runtime_state = RuntimeState.PAUSING
        self.motion.stop(STOP_DECEL)
        return True

    def play(self) -> bool:
        """Resume a paused program (runtime_state 5 then 2). False when nothing to play."""
        if self.program is None or not self.can_move:
            return False
        if self.runtime_state in (RuntimeState.PAUSED, RuntimeState.PAUSING):
            self.runtime_state = RuntimeState.RESUMING
            return True
        return self.runtime_state == RuntimeState.PLAYING

    def set_runtime_state(self, state: int) -> None:
        """Force ``runtime_state`` (fault injection); STOPPED also ends the program."""
        s = RuntimeState(state)
        if s == RuntimeState.STOPPED:
            self.stop_program()
        else:
            self.runtime_state = s
            if s != RuntimeState.PLAYING:
                self.motion.stop(STOP_DECEL)

    def protective_stop(self) -> None:
        """Enter a protective stop: safety_mode 3, bits 2+10, program paused, arm brakes."""
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.message("protective stop")
        if self.runtime_state in (RuntimeState.PLAYING, RuntimeState.RESUMING):
            self.runtime_state = RuntimeState.PAUSED
        self.motion.stop(STOP_DECEL)

    def unlock_protective_stop(self) -> bool:
        """Leave a protective stop (the program stays paused until `play`)."""
        if self.safety_mode != SafetyMode.PROTECTIVE_STOP:
            return False
        self.safety_mode = SafetyMode.NORMAL
        return True

    def emergency_stop(self) -> None:
        """Robot e-stop: safety_mode 7, bits 6+7+10, program stopped, arm brakes, power off."""
        self.safety_mode = SafetyMode.ROBOT_EMERGENCY_STOP
        self.message("emergency stop")
        self.stop_program()
        self.motion.stop(ESTOP_DECEL)
        self.robot_mode = RobotMode.POWER_OFF

    def release_emergency_stop(self) -> None:
        """Release the e-stop button: safety normal, robot still powered off."""
        if self.safety_mode in (
            SafetyMode.ROBOT_EMERGENCY_STOP,
            SafetyMode.SYSTEM_EMERGENCY_STOP,
        ):
            self.safety_mode = SafetyMode.NORMAL

    def power_on(self) -> None:
        """Power on (robot_mode 5 idle, brakes still on)."""
        if self.robot_mode in (RobotMode.POWER_OFF, RobotMode.POWER_ON):
            self.robot_mode = RobotMode.IDLE

    def power_off(self) -> None:
        """Power off: the program stops, robot_mode 3."""
        self.stop_program()
        self.robot_mode = RobotMode.POWER_OFF

    def brake_release(self) -> None:
        """Release the brakes: robot_mode 7 running."""
        if self.robot_mode in (RobotMode.IDLE, RobotMode.POWER_ON):
            self.robot_mode = RobotMode.RUNNING

    def set_gripper(self, width: float) -> None:
        """Command the jaw opening [m]."""
        self.arm.set_gripper(width)

    def reset_arm(self, q: Vec | None = None) -> None:
        """Put the arm (and reference) at rest at ``q`` (home by default)."""
        target = list(ur5e.HOME_Q) if q is None else [float(v) for v in q]
        self.motion.reset(target)
        self.arm.settle(self.motion.r, self.motion.rd, self.motion.rdd, force=True)


class _TickTiming:
    """Ring buffers of tick start times, lateness and compute time (the last 2^16 ticks)."""

    SIZE = 1 << 16

    def __init__(self) -> None:
        self.start = array("d", bytes(8 * self.SIZE))
        self.late = array("d", bytes(8 * self.SIZE))
        self.work = array("d", bytes(8 * self.SIZE))
        self.count = 0
        self.resyncs = 0

    def record(self, start: float, late: float, work: float) -> None:
        i = self.count % self.SIZE
        self.start[i], self.late[i], self.work[i] = start, late, work
        self.count += 1

    def summary(self, period: float) -> dict[str, Any]:
        n = min(self.count, self.SIZE)
        out: dict[str, Any] = {"ticks": float(self.count), "period": period}
        if n < 3:
            return out
        idx = np.arange(self.count - n, self.count) % self.SIZE
        start = np.asarray(self.start)[idx]
        intervals = np.diff(start)
        late = np.asarray(self.late)[idx]
        work = np.asarray(self.work)[idx]
        for name, x in (("interval", intervals), ("late", late), ("work", work)):
            out[f"{name}_p50"] = float(np.percentile(x, 50))
            out[f"{name}_p99"] = float(np.percentile(x, 99))
            out[f"{name}_max"] = float(x.max())
        out["late_over_period"] = float(np.count_nonzero(late > period))
        out["resyncs"] = float(self.resyncs)
        return out
