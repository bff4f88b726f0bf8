"""The simulated UR5e's arm: servoj reference filter, joint moves, kinematics and MuJoCo physics.

Nothing here knows about RTDE: `SimArm` advances the MuJoCo arm of `lifd.envs.ur5e.model`
one controller tick at a time, following a reference that a `MotionGenerator` produces from
the commands the running program gives (servo targets, joint moves, stops).

The servoj model
----------------
A real ``servoj(q, a, v, t, lookahead_time, gain)`` is proprietary; this is *our* model of it,
chosen to show the two effects clients must live with (lag that grows with lookahead, and
smoothing), not a reproduction of UR's filter:

1. each new target starts a linear ramp from where the previous ramp stood to ``q`` over ``t``
   seconds (``t`` is the time the target is meant to take; with ``t`` = one tick it is a step);
2. the reference follows the ramp through a critically damped second-order filter,
   ``r'' = w^2 (ramp - r) - 2 w r'`` with ``w = min(2 / lookahead, sqrt(gain))``: a ramp is
   followed with a lag of ``2 / w`` = lookahead (URCL issue #86 measured ~34 ms at 0.03 s),
   and a low gain softens it further;
3. the reference's acceleration and velocity are clamped (`ServojFilter` limits), so a target
   jump never asks the arm for more than it can do.

When no new target arrives the ramp rests at the last one and the filter brakes onto it, as
the real controller brakes towards its last target.

Physics modes
-------------
* ``ideal``: the arm *is* the reference (q = r, qd = r') — kinematic, cheapest, exact;
* ``dynamic``: the MuJoCo arm tracks the reference by computed torque at every physics step
  (gravity, Coriolis and damping cancelled, torque-limited), so tracking error is real.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import mujoco  # type: ignore[import-untyped]
import numpy as np

from lifd import _core
from lifd.envs.ur5e import model as ur5e
from lifd.errors import ConfigError, LifdError

FloatArray = ur5e.FloatArray
Vec = list[float]
"""Six (or three) plain floats: the hot path avoids numpy's per-call cost on tiny vectors."""
Mat3 = list[list[float]]
"""A row-major 3x3 rotation as nested lists."""
VecLike = Sequence[float] | FloatArray
PhysicsMode = Literal["ideal", "dynamic"]

SERVO_LOOKAHEAD_RANGE = (0.03, 0.2)
"""servoj's lookahead_time range [s] (UR script manual)."""
SERVO_GAIN_RANGE = (100.0, 2000.0)
"""servoj's gain range (UR script manual)."""
DEFAULT_SERVO_ACCEL = 40.0
"""Reference acceleration clamp [rad/s²], the largest joint acceleration UR's movej accepts."""
CURRENT_PER_TORQUE = 1.0 / (0.125 * 101.0)
"""Joint current per joint torque [A/(N·m)]: a 0.125 N·m/A motor behind a 101:1 drive.

Plausible magnitudes for ``*_current`` fields only; not calibrated against a real arm."""


_TORQUE: tuple[float, ...] = tuple(ur5e.TORQUE_LIMITS.tolist())

# --- kinematics in plain floats -----------------------------------------------------------------


def _mat_mul(a: Mat3, b: Mat3) -> Mat3:
    return [
        [a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)]
        for i in range(3)
    ]


def _mat_vec(a: Mat3, v: Sequence[float]) -> Vec:
    return [a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3)]


def _cross(a: Sequence[float], b: Sequence[float]) -> Vec:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def rotvec_to_matrix(rv: Sequence[float]) -> Mat3:
    """A rotation vector (axis times angle) to a 3x3 rotation (Rodrigues)."""
    angle = math.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
    if angle == 0.0:
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    x, y, z = (c / angle for c in rv)
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    return [
        [c + x * x * t, x * y * t - z * s, x * z * t + y * s],
        [y * x * t + z * s, c + y * y * t, y * z * t - x * s],
        [z * x * t - y * s, z * y * t + x * s, c + z * z * t],
    ]


def matrix_to_rotvec(r: Mat3) -> Vec:
    """A 3x3 rotation to its rotation vector, angle in [0, π] (as ``model.matrix_to_ur_pose``)."""
    tr = r[0][0] + r[1][1] + r[2][2]
    sq = (1.0 + tr, 1.0 + 2 * r[0][0] - tr, 1.0 + 2 * r[1][1] - tr, 1.0 + 2 * r[2][2] - tr)
    i = max(range(4), key=sq.__getitem__)
    big = math.sqrt(max(sq[i], 0.0)) / 2
    f = 1.0 / (4 * big)
    if i == 0:
        w, x, y, z = big, (r[2][1] - r[1][2]) * f, (r[0][2] - r[2][0]) * f, (r[1][0] - r[0][1]) * f
    elif i == 1:
        w, x, y, z = (r[2][1] - r[1][2]) * f, big, (r[0][1] + r[1][0]) * f, (r[0][2] + r[2][0]) * f
    elif i == 2:
        w, x, y, z = (r[0][2] - r[2][0]) * f, (r[0][1] + r[1][0]) * f, big, (r[1][2] + r[2][1]) * f
    else:
        w, x, y, z = (r[1][0] - r[0][1]) * f, (r[0][2] + r[2][0]) * f, (r[1][2] + r[2][1]) * f, big
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return [0.0, 0.0, 0.0]
    k = 2 * math.atan2(s, w) / s
    return [x * k, y * k, z * k]


class Kinematics:
    """UR5e forward kinematics, TCP twist and inverse kinematics for one TCP offset.

    Args:
        tcp_offset: (6,) UR-style TCP pose on the flange (x, y, z, rx, ry, rz).
    """

    def __init__(self, tcp_offset: VecLike) -> None:
        off = [float(v) for v in tcp_offset]
        self.tcp_offset = off
        self._r_off = rotvec_to_matrix(off[3:])
        self._p_off = off[:3]

    def tcp(self, q: Sequence[float]) -> tuple[list[Mat3], list[Vec], Mat3, Vec]:
        """DH chain (`lifd.envs.ur5e.model.dh_chain`) plus the TCP rotation and position."""
        rots, poss = ur5e.dh_chain(q)
        r6, p6 = rots[6], poss[6]
        off = _mat_vec(r6, self._p_off)
        return rots, poss, _mat_mul(r6, self._r_off), [p6[i] + off[i] for i in range(3)]

    def pose(self, q: Sequence[float]) -> Vec:
        """(6,) TCP pose (x, y, z, rx, ry, rz) for joint angles ``q``."""
        _, _, rot, pos = self.tcp(q)
        return pos + matrix_to_rotvec(rot)

    @staticmethod
    def twist(
        rots: list[Mat3], poss: list[Vec], point: Sequence[float], qd: Sequence[float], joints: int
    ) -> Vec:
        """(6,) twist (vx, vy, vz, wx, wy, wz) of a point moved by the first ``joints`` joints."""
        vx = vy = vz = wx = wy = wz = 0.0
        px, py, pz = point[0], point[1], point[2]
        for i in range(joints):
            rot, o, w = rots[i], poss[i], qd[i]
            zx, zy, zz = rot[0][2] * w, rot[1][2] * w, rot[2][2] * w
            dx, dy, dz = px - o[0], py - o[1], pz - o[2]
            vx += zy * dz - zz * dy
            vy += zz * dx - zx * dz
            vz += zx * dy - zy * dx
            wx += zx
            wy += zy
            wz += zz
        return [vx, vy, vz, wx, wy, wz]

    def jacobian(self, rots: list[Mat3], poss: list[Vec], point: Sequence[float]) -> FloatArray:
        """(6, 6) geometric Jacobian of a TCP-carried point (rows vx..wz, columns joints)."""
        jac = np.zeros((6, 6))
        for i in range(6):
            unit = [0.0] * 6
            unit[i] = 1.0
            jac[:, i] = self.twist(rots, poss, point, unit, 6)
        return jac

    def inverse(self, pose: Sequence[float], q_near: Sequence[float]) -> Vec | None:
        """Joint angles reaching a TCP pose: the Rust analytic solver's branch nearest ``q_near``.

        The one UR5e inverse kinematics of lifd (``lifd._core.ur5e_inverse_nearest``, the
        control loop's own): the TCP pose is turned into the flange pose it implies, and of the
        solutions the one nearest the seed (per joint, within a turn) is returned, as
        ``get_inverse_kin(x, qnear)`` does on a controller.

        Args:
            pose: (6,) target TCP pose (x, y, z, rx, ry, rz).
            q_near: (6,) seed joint angles [rad].

        Returns:
            (6,) joint angles, or None for a pose out of reach (or not finite).
        """
        goal_r = rotvec_to_matrix(pose[3:])
        r_flange = _mat_mul(goal_r, [list(c) for c in zip(*self._r_off, strict=True)])
        off = _mat_vec(r_flange, self._p_off)
        flange = [pose[i] - off[i] for i in range(3)] + matrix_to_rotvec(r_flange)
        try:
            q = _core.ur5e_inverse_nearest(flange, [float(v) for v in q_near])
        except LifdError:
            return None
        return [float(v) for v in q]


# --- servoj -----------------------------------------------------------------------------------


def servo_bandwidth(lookahead: float, gain: float) -> float:
    """The reference filter's natural frequency ``w`` [rad/s] for servoj's parameters.

    Both are clamped to their documented ranges first; ``w = min(2 / lookahead, sqrt(gain))``.
    """
    la = min(max(lookahead, SERVO_LOOKAHEAD_RANGE[0]), SERVO_LOOKAHEAD_RANGE[1])
    g = min(max(gain, SERVO_GAIN_RANGE[0]), SERVO_GAIN_RANGE[1])
    return min(2.0 / la, math.sqrt(g))


class ServojFilter:
    """servoj's reference generator: target ramp + clamped critically damped filter.

    ``r``, ``rd``, ``rdd`` are (6,) lists of floats updated in place.

    Args:
        q0: (6,) initial reference [rad]; the filter starts at rest there.
        vmax: (6,) reference speed limits [rad/s].
        amax: reference acceleration limit [rad/s²].
    """

    def __init__(
        self,
        q0: VecLike,
        vmax: VecLike = ur5e.VELOCITY_LIMITS,
        amax: float = DEFAULT_SERVO_ACCEL,
    ) -> None:
        self.vmax = [float(v) for v in vmax]
        self.amax = float(amax)
        self.r: Vec = [0.0] * 6
        self.rd: Vec = [0.0] * 6
        self.rdd: Vec = [0.0] * 6
        self._from: Vec = [0.0] * 6
        self._to: Vec = [0.0] * 6
        self._ramp_t = 0.0
        self._elapsed = 0.0
        self.reset(q0)

    def reset(self, q: VecLike, qd: VecLike | None = None) -> None:
        """Put the reference at ``q`` (moving at ``qd``, default rest) with no pending ramp."""
        self.r[:] = [float(v) for v in q]
        self.rd[:] = [0.0] * 6 if qd is None else [float(v) for v in qd]
        self.rdd[:] = [0.0] * 6
        self._from[:] = self.r
        self._to[:] = self.r
        self._ramp_t = 0.0
        self._elapsed = 0.0

    @property
    def target(self) -> Vec:
        """(6,) the last commanded target [rad]."""
        return list(self._to)

    def ramp_point(self) -> Vec:
        """(6,) where the target ramp stands now [rad]."""
        if self._ramp_t <= 0.0 or self._elapsed >= self._ramp_t:
            return list(self._to)
        f = self._elapsed / self._ramp_t
        return [a + f * (b - a) for a, b in zip(self._from, self._to, strict=True)]

    def command(self, q: VecLike, t: float) -> None:
        """A new servoj target: ramp from the current ramp point to ``q`` over ``t`` seconds.

        Args:
            q: (6,) target joint angles [rad].
            t: the time the target is meant to take [s]; 0 or less is a step.
        """
        self._from = self.ramp_point()
        self._to = [float(v) for v in q]
        self._ramp_t = max(float(t), 0.0)
        self._elapsed = 0.0

    def step(self, dt: float, lookahead: float, gain: float) -> None:
        """Advance the reference by ``dt`` seconds (one physics step)."""
        self._elapsed += dt
        w = servo_bandwidth(lookahead, gain)
        w2, c, amax = w * w, 2.0 * w, self.amax
        ramp = self.ramp_point()
        r, rd, rdd, vmax = self.r, self.rd, self.rdd, self.vmax
        for i in range(6):
            acc = w2 * (ramp[i] - r[i]) - c * rd[i]
            acc = amax if acc > amax else (-amax if acc < -amax else acc)
            v = rd[i] + acc * dt
            vm = vmax[i]
            v = vm if v > vm else (-vm if v < -vm else v)
            rdd[i] = (v - rd[i]) / dt
            r[i] += 0.5 * (rd[i] + v) * dt
            rd[i] = v

    def brake(self, dt: float, decel: float) -> bool:
        """Decelerate every joint towards rest at ``decel`` rad/s²; the ramp follows.

        Returns:
            True once the reference is at rest.
        """
        dv = max(float(decel), 1e-6) * dt
        r, rd, rdd = self.r, self.rd, self.rdd
        moving = False
        for i in range(6):
            v0 = rd[i]
            v = v0 - dv if v0 > dv else (v0 + dv if v0 < -dv else 0.0)
            moving = moving or v != 0.0
            rdd[i] = (v - v0) / dt
            r[i] += 0.5 * (v0 + v) * dt
            rd[i] = v
        # the next servo target must start from here, not from a stale ramp
        self._from[:] = r
        self._to[:] = r
        self._ramp_t = 0.0
        return not moving


# --- joint moves ------------------------------------------------------------------------------


class JointMove:
    """A movej: all joints start and arrive together on one trapezoidal speed profile.

    The joint with the longest way uses ``speed`` and ``accel``; the others are scaled.

    Args:
        start: (6,) start joint angles [rad] (the arm is at rest there).
        goal: (6,) goal joint angles [rad].
        speed: leading joint's top speed [rad/s].
        accel: leading joint's acceleration [rad/s²].
    """

    def __init__(self, start: VecLike, goal: VecLike, speed: float, accel: float) -> None:
        self.start = [float(v) for v in start]
        self.goal = [float(v) for v in goal]
        self.speed = max(float(speed), 1e-6)
        self.accel = max(float(accel), 1e-6)
        dist = max(abs(g - s) for s, g in zip(self.start, self.goal, strict=True))
        if dist * self.accel < self.speed**2:  # never reaches top speed: a triangle
            self._t_acc = math.sqrt(dist / self.accel)
            self._v_peak = self.accel * self._t_acc
            self.duration = 2.0 * self._t_acc
        else:
            self._t_acc = self.speed / self.accel
            self._v_peak = self.speed
            self.duration = dist / self.speed + self._t_acc
        self._dist = dist

    def sample(self, t: float) -> tuple[Vec, Vec, Vec]:
        """(q, qd, qdd), each (6,), at ``t`` seconds after the start (clamped to the move)."""
        if self._dist == 0.0 or t >= self.duration:
            return list(self.goal), [0.0] * 6, [0.0] * 6
        t = max(t, 0.0)
        a, ta, vp, total = self.accel, self._t_acc, self._v_peak, self.duration
        if t < ta:
            s, sd, sdd = 0.5 * a * t * t, a * t, a
        elif t <= total - ta:
            s, sd, sdd = 0.5 * a * ta * ta + vp * (t - ta), vp, 0.0
        else:
            rest = total - t
            s, sd, sdd = self._dist - 0.5 * a * rest * rest, a * rest, -a
        units = [(g - s0) / self._dist for s0, g in zip(self.start, self.goal, strict=True)]
        return (
            [s0 + u * s for s0, u in zip(self.start, units, strict=True)],
            [u * sd for u in units],
            [u * sdd for u in units],
        )


# --- the motion generator -----------------------------------------------------------------------

MotionMode = Literal["servo", "move", "stop"]


class MotionGenerator:
    """The reference the arm follows: servo targets, joint moves and stops, one step at a time.

    ``servo`` (also the resting mode: with no new target the filter settles on the last one),
    ``move`` (a `JointMove`, preceded by a brake when the reference is moving) and ``stop``
    (brake at a deceleration, then rest in ``servo``) switch without a jump: each starts
    from the current reference position and speed.

    Args:
        q0: (6,) initial reference [rad].
        vmax: (6,) speed limits [rad/s].
        amax: acceleration limit of the servo filter [rad/s²].
    """

    def __init__(
        self, q0: VecLike, vmax: VecLike = ur5e.VELOCITY_LIMITS, amax: float = DEFAULT_SERVO_ACCEL
    ) -> None:
        self.filter = ServojFilter(q0, vmax, amax)
        self.mode: MotionMode = "servo"
        self.lookahead = 0.1
        self.gain = 300.0
        self._move: JointMove | None = None
        self._pending: tuple[Vec, float, float] | None = None
        self._move_t = 0.0
        self._decel = float(amax)

    @property
    def r(self) -> Vec:
        """(6,) reference position [rad] (a live list)."""
        return self.filter.r

    @property
    def rd(self) -> Vec:
        """(6,) reference speed [rad/s] (a live list)."""
        return self.filter.rd

    @property
    def rdd(self) -> Vec:
        """(6,) reference acceleration [rad/s²] (a live list)."""
        return self.filter.rdd

    @property
    def busy(self) -> bool:
        """True while a move or a stop is under way."""
        return self.mode != "servo"

    def reset(self, q: VecLike) -> None:
        """Put the reference at rest at ``q`` in servo mode."""
        self.filter.reset(q)
        self.mode = "servo"
        self._move = None
        self._pending = None

    def servo(self, q: VecLike, t: float, lookahead: float, gain: float) -> None:
        """A servoj target (ends a move or a stop in progress)."""
        self.mode = "servo"
        self._move = None
        self._pending = None
        self.lookahead, self.gain = float(lookahead), float(gain)
        self.filter.command(q, t)

    def move(self, q: VecLike, speed: float, accel: float) -> None:
        """A movej to ``q``; a moving reference first brakes at ``accel``."""
        self._move = None
        self._pending = ([float(v) for v in q], float(speed), float(accel))
        self._decel = float(accel)
        self.mode = "move"

    def stop(self, decel: float) -> None:
        """Brake every joint to rest at ``decel`` rad/s²."""
        self._move = None
        self._pending = None
        self._decel = float(decel)
        self.mode = "stop"

    def step(self, dt: float) -> None:
        """Advance the reference by one physics step of ``dt`` seconds."""
        f = self.filter
        if self.mode == "servo":
            f.step(dt, self.lookahead, self.gain)
            return
        if self.mode == "stop":
            if f.brake(dt, self._decel):
                self.mode = "servo"
            return
        if self._move is None:
            if any(f.rd) and not f.brake(dt, self._decel):
                return
            assert self._pending is not None
            goal, speed, accel = self._pending
            self._move = JointMove(f.r, goal, speed, accel)
            self._move_t = 0.0
        self._move_t += dt
        r, rd, rdd = self._move.sample(self._move_t)
        f.r[:], f.rd[:], f.rdd[:] = r, rd, rdd
        if self._move_t >= self._move.duration:
            f.reset(self._move.goal)
            self._move = None
            self._pending = None
            self.mode = "servo"


# --- the arm ------------------------------------------------------------------------------------


@dataclass
class ArmState:
    """What the controller reports of the arm after a tick, in the arm base frame.

    Every field is a list of plain floats, ready for packing.

    Attributes:
        q, qd: (6,) actual joint angles [rad] and speeds [rad/s].
        torque: (6,) joint torques the drives apply (target moment) [N·m].
        tcp_pose, tcp_speed: (6,) actual TCP pose (UR pose vector) and twist.
        target_tcp_pose, target_tcp_speed: (6,) the same for the reference.
        elbow_position, elbow_velocity: (3,) the elbow joint's origin [m] and its speed.
        accelerometer: (3,) tool-frame specific force at rest [m/s²].
    """

    q: Vec
    qd: Vec
    torque: Vec
    tcp_pose: Vec
    tcp_speed: Vec
    target_tcp_pose: Vec
    target_tcp_speed: Vec
    elbow_position: Vec
    elbow_velocity: Vec
    accelerometer: Vec


class SimArm:
    """The MuJoCo UR5e (with gripper) advanced along a reference, ``ideal`` or ``dynamic``.

    Args:
        mode: ``"ideal"`` (kinematic) or ``"dynamic"`` (computed-torque tracking).
        q0: (6,) initial joint angles [rad]; None is `HOME_Q` (ignored with ``world``).
        config: scene options (TCP offset, gripper, timestep); with ``world``, the options
            that world was built from.
        world: an already compiled scene holding this arm, ``(model, data, handles)``, e.g. a
            task world of `lifd.envs.ur5e.world.TaskWorld` (`lifd.sim.task`); its
            state is used as it is. Only ``"dynamic"`` steps the whole world (objects move);
            ``"ideal"`` would leave them frozen, so a world requires ``"dynamic"``.
    """

    def __init__(
        self,
        mode: PhysicsMode = "ideal",
        q0: VecLike | None = None,
        config: ur5e.UR5eConfig | None = None,
        world: tuple[mujoco.MjModel, mujoco.MjData, ur5e.UR5eHandles] | None = None,
    ) -> None:
        if mode not in ("ideal", "dynamic"):
            raise ConfigError(f"physics mode must be 'ideal' or 'dynamic', not {mode!r}")
        if world is not None and mode != "dynamic":
            raise ConfigError("an arm in a task world needs physics mode 'dynamic'")
        self.mode: PhysicsMode = mode
        self.config = config or ur5e.UR5eConfig()
        if world is None:
            self.model, self.handles = ur5e.build_model(self.config)
            self.data = mujoco.MjData(self.model)
        else:
            self.model, self.data, self.handles = world
        self.timestep = float(self.model.opt.timestep)
        self.kinematics = Kinematics(self.config.resolved_tcp_offset())
        if world is None:
            ur5e.reset_home(self.model, self.data, self.handles, q0)
        self._qadr = self.handles.qpos_adr
        self._dadr = self.handles.dof_adr
        self._torque: Vec = [0.0] * 6
        self.settle(self.q, [0.0] * 6, [0.0] * 6, force=True)

    @property
    def q(self) -> Vec:
        """(6,) actual joint angles [rad]."""
        out: Vec = self.data.qpos[self._qadr].tolist()
        return out

    @property
    def qd(self) -> Vec:
        """(6,) actual joint speeds [rad/s]."""
        out: Vec = self.data.qvel[self._dadr].tolist()
        return out

    def physics_step(self, r: Vec, rd: Vec, rdd: Vec) -> None:
        """One physics step towards the reference (dynamic mode; ideal mode waits for `settle`)."""
        if self.mode == "dynamic":
            m, d, h = self.model, self.data, self.handles
            mujoco.mj_step1(m, d)
            tau = ur5e.computed_torque(m, d, h, r, rd, rdd)
            d.ctrl[h.actuator_ids] = tau
            mujoco.mj_step2(m, d)
            self._torque = tau.tolist()

    def settle(self, r: Vec, rd: Vec, rdd: Vec, force: bool = False) -> None:
        """End of a tick: ideal mode (or ``force``) puts the arm on the reference.

        Also computes the torque that holds it there (inverse dynamics).
        """
        if self.mode == "ideal" or force:
            m, d = self.model, self.data
            d.qpos[self._qadr] = r
            d.qvel[self._dadr] = rd
            mujoco.mj_forward(m, d)
            vec = np.zeros(m.nv)
            vec[self._dadr] = rdd
            res = np.zeros(m.nv)
            mujoco.mj_mulM(m, d, res, vec)
            tau = (res[self._dadr] + d.qfrc_bias[self._dadr] - d.qfrc_passive[self._dadr]).tolist()
            self._torque = [max(-lim, min(lim, t)) for t, lim in zip(tau, _TORQUE, strict=True)]

    def set_gripper(self, width: float) -> None:
        """Command the jaw opening [m] (0 shut .. `GRIPPER_MAX_WIDTH`); moves in dynamic mode."""
        if self.handles.gripper_actuator >= 0:
            w = min(max(float(width), 0.0), ur5e.GRIPPER_MAX_WIDTH)
            self.data.ctrl[self.handles.gripper_actuator] = w

    def gripper_width(self) -> float:
        """The jaw opening [m] (0 without a gripper)."""
        if self.handles.gripper_actuator < 0:
            return 0.0
        return float(self.data.qpos[self.handles.finger_qpos_adr].sum())

    def state(self, r: Vec, rd: Vec) -> ArmState:
        """The reported state for the reference (r, rd) and the arm as it now is."""
        kin = self.kinematics
        q, qd = self.q, self.qd
        rots, poss, rot, pos = kin.tcp(q)
        trots, tposs, trot, tpos = kin.tcp(r)
        elbow = poss[2]
        g = 9.81
        return ArmState(
            q=q,
            qd=qd,
            torque=list(self._torque),
            tcp_pose=pos + matrix_to_rotvec(rot),
            tcp_speed=kin.twist(rots, poss, pos, qd, 6),
            target_tcp_pose=tpos + matrix_to_rotvec(trot),
            target_tcp_speed=kin.twist(trots, tposs, tpos, rd, 6),
            elbow_position=list(elbow),
            elbow_velocity=kin.twist(rots, poss, elbow, qd, 2)[:3],
            accelerometer=[g * rot[2][0], g * rot[2][1], g * rot[2][2]],
        )
