"""The UR5e real-time controller: a Python handle on the Rust control loop in ``lifd._core``.

The loop runs in its own native thread (no GIL), clocked by the controller's RTDE output
packages (125 Hz by default, up to 500 Hz on e-Series). Each tick it reads the newest state,
checks runtime state, safety bits, the servo program's state and its sequence echo, takes
new commands, advances a jerk-limited Ruckig trajectory in joint space (fed with its own
previous output) and writes our ``lifd_servo`` program's registers::

    from lifd.control.robot import UR5eController, ControlLimits

    with UR5eController("127.0.0.1", frequency=125.0, limits=ControlLimits()) as robot:
        robot.servo(target, duration, frame="tcp")       # Diffusion Policy's servoL
        robot.schedule_waypoint(target, t, frame="tcp")  # t: time.monotonic() seconds
        s = robot.state()
        st = robot.stats()

Targets are (6,) arrays: a base-frame TCP pose (x, y, z [m], rotation vector [rad]) for
``frame="tcp"``, joint positions [rad] for ``frame="joint"``. TCP poses go through the Rust
analytic inverse kinematics, choosing the solution nearest the previous target. The semantics
are Diffusion Policy's (``servo``: the plan is replaced by one segment; ``schedule_waypoint``:
past waypoints are ignored, later ones overwrite the future; segment durations stretch so the
speed limits hold), executed on time and within the velocity, acceleration and jerk limits.

Bad input (NaN, wrong shape, unreachable or out-of-box targets, bad limits) raises a
`lifd.errors.InvalidInputError` subclass and nothing moves. Faults (protective or safety
stop, program stopped, stream silent for 3 periods, commanded TCP leaving the box) stop the
arm and make every command raise `RobotFaultError` until `UR5eController.rearm`. Leaving the
``with`` block, an exception in it, ``close()`` or garbage collection always brakes, stops the
program and disconnects.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifd import _core
from lifd.errors import (
    ConfigError,
    InvalidInputError,
    NonFiniteError,
    RobotConnectionError,
    RobotError,
    RobotFaultError,
    ShapeError,
)

Frame = Literal["tcp", "joint"]
FloatArray = NDArray[np.float64]

__all__ = [
    "ControlLimits",
    "RobotConnectionError",
    "RobotError",
    "RobotFaultError",
    "RobotState",
    "RobotStats",
    "UR5eController",
    "resolve_target",
]


def _gripper_register(value: object) -> int | None:
    """``value`` as an output register number in 0..47, or None; else InvalidInputError."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= 47:
        raise InvalidInputError(
            f"gripper_register must be an output double register number in 0..47 or None, "
            f"got {value!r}"
        )
    return int(value)


def _vector(value: ArrayLike | float, n: int, name: str) -> tuple[float, ...]:
    """A scalar broadcast to n values, or an (n,) array; finite floats."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ShapeError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{name} holds a non-finite value: {a.tolist()}")
    return tuple(float(v) for v in a)


@dataclass(frozen=True)
class ControlLimits:
    """Limits of the commanded stream and the Cartesian workspace box.

    Per-joint values may be scalars (all joints) or (6,) arrays. Defaults are docs/design.md §7's
    UR5e values: positions +-2 pi rad, velocity pi rad/s, acceleration pi rad/s^2, and a jerk
    of 10 pi rad/s^3 (our choice); the box covers the UR5e's reach.

    Attributes:
        position_min, position_max: joint position range [rad].
        velocity: largest joint speed [rad/s].
        acceleration: largest joint acceleration [rad/s^2].
        jerk: largest joint jerk [rad/s^3].
        workspace_min, workspace_max: (3,) corners of the TCP box, base frame [m].
        command_timeout: no new command for this long [s] -> decelerate and hold
            (``math.inf`` disables it).
        rt_priority: ``SCHED_FIFO`` priority (int in 1..99) of the native loop thread, or
            None (default) for normal scheduling. Not best effort: when the kernel refuses it
            (no ``CAP_SYS_NICE``, ``ulimit -r`` below it), connecting raises
            `RobotConnectionError` naming what is missing, before anything is sent to the
            controller. Use it whenever other threads or processes load the machine.

    Raises:
        ShapeError, NonFiniteError, ConfigError: a bound of the wrong shape, not finite, not
            positive (rates) or a minimum not below its maximum; an ``rt_priority`` that is
            not an int in 1..99.
    """

    position_min: ArrayLike = -2 * math.pi
    position_max: ArrayLike = 2 * math.pi
    velocity: ArrayLike = math.pi
    acceleration: ArrayLike = math.pi
    jerk: ArrayLike = 10 * math.pi
    workspace_min: ArrayLike = field(default=(-0.9, -0.9, -0.1))
    workspace_max: ArrayLike = field(default=(0.9, 0.9, 1.1))
    command_timeout: float = 1.0
    rt_priority: int | None = None

    def __post_init__(self) -> None:
        """Normalise every bound to a tuple of floats and check it."""
        for name in ("position_min", "position_max", "velocity", "acceleration", "jerk"):
            object.__setattr__(self, name, _vector(getattr(self, name), 6, name))
        for name in ("workspace_min", "workspace_max"):
            object.__setattr__(self, name, _vector(getattr(self, name), 3, name))
        for name in ("velocity", "acceleration", "jerk"):
            values: tuple[float, ...] = getattr(self, name)
            if min(values) <= 0:
                raise ConfigError(f"{name} limits must be positive, got {values}")
        for lo_name, hi_name, what in (
            ("position_min", "position_max", "joint"),
            ("workspace_min", "workspace_max", "workspace axis"),
        ):
            lo: tuple[float, ...] = getattr(self, lo_name)
            hi: tuple[float, ...] = getattr(self, hi_name)
            for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
                if a >= b:
                    raise ConfigError(f"{what} {i}: {lo_name} {a} is not below {hi_name} {b}")
        t = float(self.command_timeout)
        if math.isnan(t) or t <= 0:
            raise ConfigError(f"command_timeout must be > 0 s (inf disables it), got {t!r}")
        p: object = self.rt_priority
        if p is not None:
            if isinstance(p, bool) or not isinstance(p, int | np.integer) or not 1 <= p <= 99:
                raise ConfigError(
                    "rt_priority must be an int SCHED_FIFO priority in [1, 99] or None, "
                    f"got {p!r} ({type(p).__name__})"
                )
            object.__setattr__(self, "rt_priority", int(p))

    def as_arrays(self) -> dict[str, tuple[float, ...]]:
        """The bounds as tuples, keyed as the native loop takes them."""
        names = (
            "position_min",
            "position_max",
            "velocity",
            "acceleration",
            "jerk",
            "workspace_min",
            "workspace_max",
        )
        return {n: getattr(self, n) for n in names}


@dataclass(frozen=True)
class RobotState:
    """One tick of the loop.

    Attributes:
        controller_time: the controller's RTDE ``timestamp`` [s].
        host_time: host ``time.monotonic()`` when the package was read [s].
        q, qd: measured joints [rad], joint velocities [rad/s], (6,).
        target_q: the controller's own target joints [rad], (6,).
        tcp_pose: measured TCP pose (x, y, z [m], rotation vector [rad]), (6,).
        commanded_q, commanded_qd, commanded_qdd: the command computed this tick (the servoj
            target one period later) [rad, rad/s, rad/s^2], (6,).
        gripper: the gripper opening read from ``gripper_register`` (the task simulator's
            register 40: [0, 1]), or None when the controller was opened without one.
        mode: ``running``, ``braking``, ``hold``, ``fault`` or ``shutting_down``.
        fault: the fault in force (text) or None.
        clock_offset: estimated host minus controller time [s].
    """

    controller_time: float
    host_time: float
    q: FloatArray
    qd: FloatArray
    target_q: FloatArray
    tcp_pose: FloatArray
    commanded_q: FloatArray
    commanded_qd: FloatArray
    commanded_qdd: FloatArray
    gripper: float | None
    mode: str
    fault: str | None
    clock_offset: float


@dataclass(frozen=True)
class RobotStats:
    """Timing of the loop since it started (times in seconds; NaN before any sample).

    Attributes:
        period_p50, period_p99, period_max: host intervals between output packages.
        deadline_misses: intervals longer than 1.5 periods.
        command_latency_p50, command_latency_p99: from writing a sequence number to reading
            its echo from the program.
        skipped_packages: output packages superseded by a newer one in the same read.
        ticks: packages handled.
        lost_echoes: sequence numbers the program never echoed.
        ignored_waypoints: waypoints dropped because their time had passed.
        watchdog_stops: command-watchdog stops.
        stream_holds: stream gaps of 1.5 periods or more.
        last_hold_gap, last_fault_gap: the gap when the last hold / silence fault was declared.
    """

    period_p50: float
    period_p99: float
    period_max: float
    deadline_misses: int
    command_latency_p50: float
    command_latency_p99: float
    skipped_packages: int
    ticks: int
    lost_echoes: int = 0
    ignored_waypoints: int = 0
    watchdog_stops: int = 0
    stream_holds: int = 0
    last_hold_gap: float = math.nan
    last_fault_gap: float = math.nan


def _target(target: ArrayLike, frame: str) -> list[float]:
    if frame not in ("tcp", "joint"):
        raise InvalidInputError(f'frame must be "tcp" or "joint", got {frame!r}')
    a = np.asarray(target, dtype=np.float64)
    if a.shape != (6,):
        raise ShapeError(f"target must have shape (6,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise NonFiniteError(f"target holds a non-finite value at element {bad}: {a.tolist()}")
    return [float(v) for v in a]


def resolve_target(
    target: ArrayLike,
    frame: Frame = "tcp",
    *,
    q_seed: ArrayLike,
    limits: ControlLimits | None = None,
    tcp_offset: ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
) -> FloatArray:
    """The joints a target converts to, with every check the controller applies, offline.

    Args:
        target: (6,) TCP pose (x, y, z [m], rotation vector [rad]) or joints [rad].
        frame: ``"tcp"`` or ``"joint"``.
        q_seed: (6,) joints the IK solution is chosen nearest to [rad].
        limits: position limits and workspace box (defaults: `ControlLimits()`).
        tcp_offset: (6,) flange-to-TCP pose, as the controller's ``tcp_offset``.

    Returns:
        (6,) joint positions [rad].

    Raises:
        ShapeError, NonFiniteError: bad arrays.
        InvalidInputError: an unknown frame, an unreachable pose, a target outside the
            workspace box or the joint limits.
    """
    lim = limits or ControlLimits()
    a = lim.as_arrays()
    q = _core.ur5e_resolve_target(
        _target(target, frame),
        frame,
        list(_vector(q_seed, 6, "q_seed")),
        list(_vector(tcp_offset, 6, "tcp_offset")),
        list(a["position_min"]),
        list(a["position_max"]),
        list(a["workspace_min"]),
        list(a["workspace_max"]),
    )
    return np.asarray(q, dtype=np.float64)


class UR5eController:
    """A context-managed real-time controller of a UR5e (or the simulator, ``lifd sim-robot``).

    Args:
        host: controller address.
        frequency: control and RTDE output rate [Hz] (125 default; up to 500 on e-Series).
        limits: joint limits, workspace box, command watchdog and the loop thread's
            real-time priority (`ControlLimits.rt_priority`).
        lookahead: servoj lookahead [s] in [0.03, 0.2].
        gain: servoj gain in [100, 2000].
        rtde_port, script_port, dashboard_port: the controller's ports.
        register_base: first RTDE register of the lifd_servo protocol (24..47 by default).
        watchdog_hz: the program stops when the loop writes nothing for 1 / watchdog_hz s.
        connect_timeout: bound on connecting and on each handshake step [s].
        silence_hold, silence_fault: stream gaps [periods] after which the loop holds (1.5)
            and faults (3); raise the fault threshold only for a simulator on an overloaded
            machine.
        gripper_register: an output double register (0..47, outside the servo program's) the
            loop reads every tick as ``state().gripper``: 40 on ``lifd sim-robot --task``,
            wherever a real arm's URScript forwards its gripper; None (default) reads none.

    The connection opens in the constructor (or `__enter__`); `close` is idempotent.

    Raises:
        RobotConnectionError: the controller cannot be reached, or the loop thread may not
            run at ``limits.rt_priority`` (no ``CAP_SYS_NICE`` / rtprio limit).
        RobotFaultError: the servo program does not start.
        InvalidInputError: bad parameters, or a recipe field the controller refuses
            (NOT_FOUND / IN_USE, named in the message).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        frequency: float = 125.0,
        limits: ControlLimits | None = None,
        *,
        lookahead: float = 0.1,
        gain: float = 300.0,
        rtde_port: int = 30004,
        script_port: int = 30003,
        dashboard_port: int = 29999,
        register_base: int = 24,
        watchdog_hz: float = 10.0,
        connect_timeout: float = 3.0,
        silence_hold: float = 1.5,
        silence_fault: float = 3.0,
        gripper_register: int | None = None,
    ) -> None:
        self.limits = limits or ControlLimits()
        self.frequency = float(frequency)
        a = self.limits.as_arrays()
        self._loop = _core.RobotLoop(
            host,
            self.frequency,
            list(a["position_min"]),
            list(a["position_max"]),
            list(a["velocity"]),
            list(a["acceleration"]),
            list(a["jerk"]),
            list(a["workspace_min"]),
            list(a["workspace_max"]),
            rtde_port=rtde_port,
            script_port=script_port,
            dashboard_port=dashboard_port,
            command_timeout=float(self.limits.command_timeout),
            lookahead=lookahead,
            gain=gain,
            register_base=register_base,
            watchdog_hz=watchdog_hz,
            connect_timeout=connect_timeout,
            silence_hold=silence_hold,
            silence_fault=silence_fault,
            rt_priority=self.limits.rt_priority,
            gripper_register=_gripper_register(gripper_register),
        )

    @property
    def period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.frequency

    def __enter__(self) -> UR5eController:
        """The connected controller."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Brake, stop the program and disconnect, whatever happened in the block."""
        self.close()

    def __del__(self) -> None:
        """Close on garbage collection too."""
        loop = getattr(self, "_loop", None)
        if loop is not None:
            with contextlib.suppress(RobotError):
                loop.close()

    def close(self) -> None:
        """Brake within the limits, stop the program, pause RTDE and disconnect.

        Raises:
            RobotConnectionError: the stop program could not be sent (the connection is
                closed anyway).
        """
        self._loop.close()

    def servo(self, target: ArrayLike, duration: float, frame: Frame = "tcp") -> None:
        """Replace the plan by one segment from now to ``target`` lasting ``duration`` s.

        The segment is stretched when the velocity limits need it (Diffusion Policy's
        ``servoL`` / ``drive_to_waypoint``).

        Args:
            target: (6,) TCP pose (x, y, z [m], rotation vector [rad]) or joints [rad].
            duration: seconds, >= 0.
            frame: ``"tcp"`` or ``"joint"``.

        Raises:
            ShapeError, NonFiniteError, InvalidInputError: bad target or duration (no motion).
            RobotFaultError: the loop is faulted or closed.
        """
        if not math.isfinite(duration) or duration < 0:
            raise InvalidInputError(f"duration must be finite and >= 0 s, got {duration}")
        self._loop.servo(_target(target, frame), float(duration), frame)

    def schedule_waypoint(self, target: ArrayLike, t: float, frame: Frame = "tcp") -> None:
        """Reach ``target`` at host time ``t`` (``time.monotonic()`` seconds).

        Diffusion Policy's semantics: a waypoint whose time is not in the future is ignored
        (counted in `RobotStats.ignored_waypoints`); one later than the previous waypoint is
        appended after it, an earlier one replaces the future; the segment stretches when the
        velocity limits need it.

        Args:
            target: (6,) TCP pose or joints, as in `servo`.
            t: arrival time, host monotonic seconds.
            frame: ``"tcp"`` or ``"joint"``.

        Raises:
            ShapeError, NonFiniteError, InvalidInputError: bad target or time (no motion).
            RobotFaultError: the loop is faulted or closed.
        """
        if not math.isfinite(t):
            raise NonFiniteError(f"waypoint time t must be finite, got {t}")
        self._loop.schedule_waypoint(_target(target, frame), float(t), frame)

    def stop(self) -> None:
        """Decelerate within the limits and hold; the plan is dropped."""
        self._loop.stop_motion()

    def resolve(self, target: ArrayLike, frame: Frame = "tcp") -> FloatArray:
        """The (6,) joints [rad] a target converts to, with all checks, without moving."""
        return np.asarray(self._loop.resolve(_target(target, frame), frame), dtype=np.float64)

    def state(self) -> RobotState:
        """The newest tick (see `RobotState`)."""
        d = self._loop.state()
        return RobotState(
            controller_time=d["controller_time"][0],
            host_time=d["host_time"][0],
            q=np.asarray(d["q"]),
            qd=np.asarray(d["qd"]),
            target_q=np.asarray(d["target_q"]),
            tcp_pose=np.asarray(d["tcp_pose"]),
            commanded_q=np.asarray(d["commanded_q"]),
            commanded_qd=np.asarray(d["commanded_qd"]),
            commanded_qdd=np.asarray(d["commanded_qdd"]),
            gripper=None if math.isnan(g := d["gripper"][0]) else g,
            mode=self._loop.mode(),
            fault=self._loop.fault(),
            clock_offset=d["clock_offset"][0],
        )

    def history(self, n: int = 16384) -> dict[str, FloatArray]:
        """Up to the last ``n`` ticks, oldest first.

        Returns:
            ``controller_time``, ``host_time``, ``clock_offset``, ``seq``, ``gripper`` (NaN
            without a gripper register): (k,); ``q``, ``qd``, ``target_q``, ``tcp_pose``,
            ``commanded_q``, ``commanded_qd``, ``commanded_qdd``: (k, 6).
        """
        d = self._loop.history(int(n))
        out: dict[str, FloatArray] = {}
        for key in ("controller_time", "host_time", "clock_offset", "seq", "gripper"):
            out[key] = np.asarray(d.get(key, []), dtype=np.float64)
        for key in ("q", "qd", "target_q", "tcp_pose", "commanded_q", "commanded_qd"):
            out[key] = np.asarray(d.get(key, []), dtype=np.float64).reshape(-1, 6)
        out["commanded_qdd"] = np.asarray(d.get("commanded_qdd", []), np.float64).reshape(-1, 6)
        return out

    def stats(self) -> RobotStats:
        """Timing statistics so far (see `RobotStats`)."""
        s = self._loop.stats()
        return RobotStats(
            period_p50=s["period_p50"],
            period_p99=s["period_p99"],
            period_max=s["period_max"],
            deadline_misses=int(s["deadline_misses"]),
            command_latency_p50=s["command_latency_p50"],
            command_latency_p99=s["command_latency_p99"],
            skipped_packages=int(s["skipped_packages"]),
            ticks=int(s["ticks"]),
            lost_echoes=int(s["lost_echoes"]),
            ignored_waypoints=int(s["ignored_waypoints"]),
            watchdog_stops=int(s["watchdog_stops"]),
            stream_holds=int(s["stream_holds"]),
            last_hold_gap=s["last_hold_gap"],
            last_fault_gap=s["last_fault_gap"],
        )

    @property
    def fault(self) -> str | None:
        """The fault in force (text), or None."""
        return self._loop.fault()

    @property
    def tcp_offset(self) -> FloatArray:
        """(6,) the controller's flange-to-TCP pose that ``"tcp"`` targets refer to."""
        return np.asarray(self._loop.tcp_offset(), dtype=np.float64)

    def rearm(self, timeout: float = 5.0) -> None:
        """Clear a fault once the robot is ready again.

        A paused program is resumed (dashboard ``play``), a stopped one uploaded again; the
        loop restarts at rest at the measured joints with an empty plan. A protective or
        emergency stop must first be cleared on the controller (pendant, or the dashboard's
        ``unlock protective stop``).

        Raises:
            RobotFaultError: something still blocks motion (named in the message).
        """
        self._loop.rearm(float(timeout))

    def wait_until_settled(self, timeout: float = 5.0, tol: float = 1e-6) -> bool:
        """Wait until the commanded velocity is zero; True when it is within ``timeout`` s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if float(np.max(np.abs(self.state().commanded_qd))) <= tol:
                return True
            time.sleep(self.period)
        return False
