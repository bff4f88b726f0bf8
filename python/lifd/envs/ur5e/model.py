"""A procedural MuJoCo UR5e from standard DH parameters, with a parallel-jaw gripper and a table.

From DH to MuJoCo
-----------------
UR's standard DH convention gives the pose of link frame ``i`` in frame ``i-1`` as::

    A_i(q_i) = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)        (UR uses zero joint offsets)
    T_0^6(q) = A_1 A_2 A_3 A_4 A_5 A_6

Write ``F_i = Tz(d_i) Tx(a_i) Rx(alpha_i)``, the constant part: a translation ``(a_i, 0, d_i)``
followed by a rotation about x with quaternion ``(cos(alpha_i/2), sin(alpha_i/2), 0, 0)``.
Regrouping the product so that every joint rotation stands first in its bracket::

    T_0^6 = [Rz(q_1)] [F_1 Rz(q_2)] [F_2 Rz(q_3)] [F_3 Rz(q_4)] [F_4 Rz(q_5)] [F_5 Rz(q_6)] F_6

MuJoCo poses a body as ``X_body = X_parent * (pos, quat) * H(q)``, where a hinge ``H`` placed at
the body origin along the local z axis is exactly ``Rz(q)``. Hence:

* body ``k`` (k = 1..6, child of body ``k-1``; body 0 is the fixed base in DH frame 0) has
  ``pos, quat = F_{k-1}`` (identity for k = 1) and one hinge at its origin about ``(0, 0, 1)``;
* the ``flange`` site on body 6 sits at ``F_6``, so its world pose is ``X_base * T_0^6(q)``.

Body ``k``'s frame is DH frame ``k-1`` turned by ``q_k``; DH frame ``k``, in which docs/design.md
§7 gives link ``k``'s centre of mass ``c_k``, is ``body_k * F_k``. The link inertial therefore has
``ipos = (a_k, 0, d_k) + Rx(alpha_k) c_k`` and ``iquat = quat(Rx(alpha_k))``: the principal axes
are those of DH frame ``k``. No matrix-to-quaternion conversion is involved, so the compiled chain
reproduces `dh_forward` to rounding error (about 1e-16 m).

Inertias
--------
docs/design.md §7 gives masses and centres of mass only. Each link's rotational inertia is that of a
solid cylinder of the link's mass, radius ``r`` and length ``L`` (``I_axis = m r^2 / 2``,
``I_perp = m (3 r^2 + L^2) / 12``) with its axis along the DH-frame axis the link extends along
(`LINK_INERTIA_CYLINDERS`): the real links are thin-walled tubes plus motor housings, so a solid
cylinder of the housing radius is a plain, positive-definite, triangle-inequality-safe guess of
the right magnitude.

Joints, actuators, numbers
--------------------------
* Position limits (`JOINT_LIMITS`): ±2π on every joint, as UR's UR5e data sheet lists (±360°)
  and docs/design.md §7 takes from UR's ROS description, except the elbow at ±π: UR's ROS 2
  description (config/ur5e/joint_limits.yaml) halves the elbow's range because the physical arm
  cannot turn it past about ±π (the shoulder-lift housing is in the way), so ±π is the range the
  real arm can use. Velocity π rad/s and torque 150/150/150/28/28/28 N·m (docs/design.md §7) are
  exported for controllers; torque is also the actuators' ``ctrlrange``. Limits are stiff
  (solref 0.004 s): full torque overshoots them by under 0.03 rad on impact.
* Damping (`JOINT_DAMPING`) 2.0 N·m·s/rad on the three big joints, 0.5 on the wrists; armature
  (`JOINT_ARMATURE`, reflected rotor inertia of the strain-wave drives) 0.1 kg·m² big, 0.02 kg·m²
  wrists; no frictionloss.
* Actuators: six ``motor`` actuators, gear 1, ctrl = joint torque in N·m (clamped to the torque
  limits). `computed_torque` turns joint targets into torques:
  ``tau = M(q) (qdd* + Kp e + Kd de) + qfrc_bias - qfrc_passive`` with ``Kp = 2500 s^-2`` and
  ``Kd = 100 s^-1`` (ω_n = 50 rad/s, critically damped).
* Gripper: two slide fingers (0..`GRIPPER_STROKE` each) coupled by a stiff joint equality; one
  ``position`` actuator ``gripper`` on the tendon ``gripper_width`` = left + right travel, so its
  ctrl is the jaw opening in metres (0 shut, `GRIPPER_MAX_WIDTH` open) and both pads press with
  the same force, at most `GRIPPER_FORCE`. Pads: friction 1.2, condim 4, contact priority 1 with
  solref 0.004 s so their stiffness, not the object's, sets the grip.
* Simulation: timestep 0.5 ms (2 kHz: 4 steps per 500 Hz RTDE period, 16 per 125 Hz),
  integrator ``implicitfast`` (joint and actuator damping implicit), elliptic friction cones,
  impratio 10 (less creep of grasped objects).

Geometry is capsules, cylinders and boxes; the arm's geoms do not collide with each other
(contype 2 / conaffinity 1) but do collide with the table and every default (1 / 1) object.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _frozen(values: Sequence[float]) -> FloatArray:
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


# --- UR5e facts (docs/design.md §7) -------------------------------------------------------

DH_A: tuple[float, ...] = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
"""Link lengths ``a_i`` [m], standard DH."""
DH_D: tuple[float, ...] = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
"""Link offsets ``d_i`` [m], standard DH."""
DH_ALPHA: tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
"""Link twists ``alpha_i`` [rad], standard DH."""
LINK_MASSES: tuple[float, ...] = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
"""Link masses [kg]; the arm totals 17.7 kg."""
LINK_COMS: tuple[tuple[float, float, float], ...] = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
"""Link centres of mass [m], each in its own DH frame."""

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow",
    "wrist_1",
    "wrist_2",
    "wrist_3",
)
"""Arm joint names, in DH order; the six arm actuators carry the same names."""
LINK_NAMES: tuple[str, ...] = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
"""Body names of links 1..6 (body 0 is ``base``)."""

JOINT_LIMITS: FloatArray = _frozen([2 * math.pi, 2 * math.pi, math.pi] + [2 * math.pi] * 3)
"""Symmetric position limits [rad], shape (6,): the range is ``[-limit, +limit]``."""
VELOCITY_LIMITS: FloatArray = _frozen([math.pi] * 6)
"""Joint speed limits [rad/s], shape (6,)."""
TORQUE_LIMITS: FloatArray = _frozen([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
"""Joint torque limits [N·m], shape (6,); also the motor actuators' ``ctrlrange``."""
JOINT_DAMPING: FloatArray = _frozen([2.0, 2.0, 2.0, 0.5, 0.5, 0.5])
"""Viscous joint damping [N·m·s/rad], shape (6,)."""
JOINT_ARMATURE: FloatArray = _frozen([0.1, 0.1, 0.1, 0.02, 0.02, 0.02])
"""Reflected rotor inertia [kg·m²], shape (6,)."""
LINK_INERTIA_CYLINDERS: tuple[tuple[int, float, float], ...] = (
    (1, 0.06, 0.15),
    (0, 0.06, 0.425),
    (0, 0.045, 0.3922),
    (1, 0.04, 0.12),
    (1, 0.04, 0.12),
    (2, 0.04, 0.05),
)
"""Per link: (DH-frame axis index the link extends along, radius [m], length [m])."""

HOME_Q: FloatArray = _frozen([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
"""Home configuration [rad], shape (6,): upper arm up, forearm level, tool pointing down.

The module's arrays are read-only; copy them to change them."""

CT_KP = 2500.0
"""Computed-torque position gain [1/s²] (ω_n = 50 rad/s)."""
CT_KD = 100.0
"""Computed-torque velocity gain [1/s] (critical damping, 2 ω_n)."""
TIMESTEP = 0.0005
"""Default physics timestep [s] (2 kHz)."""

# --- gripper --------------------------------------------------------------------------------

GRIPPER_STROKE = 0.0425
"""Travel of each finger [m]."""
GRIPPER_MAX_WIDTH = 2 * GRIPPER_STROKE
"""Largest jaw opening [m]; the ``gripper`` actuator's ctrl is the opening."""
GRIPPER_PINCH_Z = 0.12
"""Distance from the flange to the pinch point between the fingertips [m], along flange z."""
GRIPPER_FORCE = 40.0
"""Largest ``gripper`` actuator force [N]: each pad presses with up to this force."""
GRIPPER_KP = 1000.0
"""``gripper`` position gain [N/m] on the opening."""
GRIPPER_DAMPING = 200.0
"""Damping of each finger slide [N·s/m]: at full force the jaws move at about 0.2 m/s."""

_STIFF_SOLREF = (0.004, 1.0)  # pads and finger coupling: stiffer than the 0.02 s default
_STIFF_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
_PALM_Z = (0.02, 0.08)  # flange-z extent of the palm; the fingers hang below it
_FINGER_LEN = 0.06
_ARM_RGBA = (0.72, 0.74, 0.77, 1.0)
_JOINT_RGBA = (0.22, 0.32, 0.45, 1.0)
_GRIPPER_RGBA = (0.15, 0.15, 0.17, 1.0)


@dataclass(frozen=True)
class UR5eConfig:
    """Options of the procedural scene; `make_spec` builds it.

    Attributes:
        table_height: height of the table top above the floor [m]; the arm base stands on it.
        table_center: (x, y) of the table top's centre in the world [m].
        table_size: (x, y) full extent of the table top [m].
        base_xy: (x, y) of the arm base (DH frame 0) in the world [m].
        base_yaw: rotation of the base frame about world z [rad].
        gripper: mount the parallel-jaw gripper on the flange.
        tcp_offset: UR-style TCP pose on the flange, (x, y, z, rx, ry, rz) in metres and a
            rotation vector; None puts the TCP at the pinch point with a gripper, else at the
            flange.
        timestep: physics timestep [s].
    """

    table_height: float = 0.75
    table_center: tuple[float, float] = (-0.45, 0.0)
    table_size: tuple[float, float] = (1.2, 1.0)
    base_xy: tuple[float, float] = (0.0, 0.0)
    base_yaw: float = 0.0
    gripper: bool = True
    tcp_offset: tuple[float, float, float, float, float, float] | None = None
    timestep: float = TIMESTEP

    def resolved_tcp_offset(self) -> tuple[float, float, float, float, float, float]:
        """The TCP pose on the flange that the model uses, (x, y, z, rx, ry, rz)."""
        if self.tcp_offset is not None:
            return self.tcp_offset
        return (0.0, 0.0, GRIPPER_PINCH_Z if self.gripper else 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class UR5eHandles:
    """Ids and addresses of the arm's named elements in one compiled `mujoco.MjModel`.

    Attributes:
        joint_ids: (6,) arm joint ids, DH order.
        qpos_adr: (6,) arm addresses into ``data.qpos``.
        dof_adr: (6,) arm addresses into ``data.qvel`` / ``qfrc_*``.
        actuator_ids: (6,) motor actuator ids (ctrl = torque).
        body_ids: (7,) ids of ``base`` and links 1..6.
        base_site: id of site ``base`` (DH frame 0).
        flange_site: id of site ``flange`` (DH frame 6).
        tcp_site: id of site ``tcp`` (flange times the TCP offset).
        pinch_site: id of site ``pinch`` between the fingertips, -1 without a gripper.
        gripper_actuator: id of actuator ``gripper``, -1 without a gripper.
        finger_qpos_adr: (2,) qpos addresses of ``finger_left``, ``finger_right``; empty without.
        pad_geom_ids: (2,) geom ids of ``pad_left``, ``pad_right``; empty without.
    """

    joint_ids: IntArray
    qpos_adr: IntArray
    dof_adr: IntArray
    actuator_ids: IntArray
    body_ids: IntArray
    base_site: int
    flange_site: int
    tcp_site: int
    pinch_site: int
    gripper_actuator: int
    finger_qpos_adr: IntArray
    pad_geom_ids: IntArray


# --- kinematics ----------------------------------------------------------------------------------

_DH = tuple(
    (a, d, math.cos(al), math.sin(al)) for a, d, al in zip(DH_A, DH_D, DH_ALPHA, strict=True)
)


def dh_chain(q: Sequence[float]) -> tuple[list[list[list[float]]], list[list[float]]]:
    """The standard-DH chain (DH_A / DH_D / DH_ALPHA) in plain floats: lifd's one Python FK.

    Plain floats because the simulated controller evaluates it every tick, where numpy's
    per-call overhead on 6 joints would dominate; `dh_frames` and `dh_forward` wrap it. The
    tests check it against MuJoCo's chain and the Rust solver (``lifd._core.ur5e_forward``).

    Args:
        q: (6,) joint angles [rad].

    Returns:
        Rotations and origins of DH frames 0..6 (7 each) in the base frame.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    rots: list[list[list[float]]] = [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]]
    poss: list[list[float]] = [[0.0, 0.0, 0.0]]
    for qi, (a, d, ca, sa) in zip(q, _DH, strict=True):
        ct, st = math.cos(qi), math.sin(qi)
        # R <- R Rz(q) Rx(alpha); p <- p + R (a cos q, a sin q, d), row by row
        x0, y0 = r00 * ct + r01 * st, r01 * ct - r00 * st
        x1, y1 = r10 * ct + r11 * st, r11 * ct - r10 * st
        x2, y2 = r20 * ct + r21 * st, r21 * ct - r20 * st
        px, py, pz = px + a * x0 + d * r02, py + a * x1 + d * r12, pz + a * x2 + d * r22
        r00, r01, r02 = x0, ca * y0 + sa * r02, ca * r02 - sa * y0
        r10, r11, r12 = x1, ca * y1 + sa * r12, ca * r12 - sa * y1
        r20, r21, r22 = x2, ca * y2 + sa * r22, ca * r22 - sa * y2
        rots.append([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
        poss.append([px, py, pz])
    return rots, poss


def ur_pose_to_matrix(pose: Sequence[float] | FloatArray) -> FloatArray:
    """A UR pose vector to a homogeneous transform.

    Args:
        pose: (6,) ``(x, y, z, rx, ry, rz)``: metres and a rotation vector (axis times angle).

    Returns:
        (4, 4) transform.
    """
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (6,):
        raise ValueError(f"a UR pose has 6 numbers, got shape {p.shape}")
    out = np.eye(4)
    out[:3, 3] = p[:3]
    rv = p[3:]
    angle = float(np.linalg.norm(rv))
    if angle > 0.0:
        k = rv / angle
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        out[:3, :3] = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def matrix_to_ur_pose(transform: FloatArray) -> FloatArray:
    """A homogeneous transform to a UR pose vector (the inverse of `ur_pose_to_matrix`).

    Args:
        transform: (4, 4) transform with an orthonormal rotation.

    Returns:
        (6,) ``(x, y, z, rx, ry, rz)``; the rotation vector's angle is in [0, π].
    """
    r = np.asarray(transform, dtype=np.float64)[:3, :3]
    # The quaternion by the largest of its four squared components (no loss of precision near
    # angle π, unlike the arccos of the trace), then the rotation vector from it.
    tr = float(np.trace(r))
    squares = np.array(
        [1.0 + tr, 1.0 + 2 * r[0, 0] - tr, 1.0 + 2 * r[1, 1] - tr, 1.0 + 2 * r[2, 2] - tr]
    )
    i = int(np.argmax(squares))
    quat = np.empty(4)
    quat[i] = math.sqrt(squares[i]) / 2
    f = 1.0 / (4 * quat[i])
    off = {
        0: (r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]),
        1: (r[2, 1] - r[1, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]),
        2: (r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], r[1, 2] + r[2, 1]),
        3: (r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1]),
    }[i]
    others = [j for j in range(4) if j != i]
    for j, v in zip(others, off, strict=True):
        quat[j] = v * f
    if quat[0] < 0.0:
        quat = -quat
    vec = quat[1:]
    s = float(np.linalg.norm(vec))
    out = np.zeros(6)
    out[:3] = np.asarray(transform, dtype=np.float64)[:3, 3]
    if s > 0.0:
        out[3:] = vec * (2 * math.atan2(s, float(quat[0])) / s)
    return out


def dh_frames(q: Sequence[float] | FloatArray) -> FloatArray:
    """All DH frames of the arm in its base frame (`dh_chain` as arrays).

    Args:
        q: (6,) joint angles [rad].

    Returns:
        (7, 4, 4) ``T_0^i`` for i = 0..6; frame 0 is the identity, frame 6 the flange.
    """
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != (6,):
        raise ValueError(f"q must have shape (6,), got {qa.shape}")
    rots, poss = dh_chain(qa.tolist())
    frames = np.tile(np.eye(4), (7, 1, 1))
    frames[:, :3, :3] = np.asarray(rots)
    frames[:, :3, 3] = np.asarray(poss)
    return frames


def dh_forward(
    q: Sequence[float] | FloatArray, tcp_offset: Sequence[float] | None = None
) -> FloatArray:
    """Forward kinematics by standard DH, the reference the MuJoCo chain must equal.

    Args:
        q: (6,) joint angles [rad].
        tcp_offset: optional (6,) UR-style TCP pose on the flange; None gives the flange.

    Returns:
        (4, 4) pose of the flange (or TCP) in the arm base frame (DH frame 0).
    """
    t: FloatArray = dh_frames(q)[6]
    if tcp_offset is not None:
        t = t @ ur_pose_to_matrix(tcp_offset)
    return t


# --- the MjSpec -------------------------------------------------------------------------------


def _rx_quat(alpha: float) -> list[float]:
    return [math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0]


def _rz_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _rotvec_quat(rv: Sequence[float]) -> list[float]:
    angle = math.sqrt(sum(c * c for c in rv))
    if angle == 0.0:
        return [1.0, 0.0, 0.0, 0.0]
    s = math.sin(angle / 2) / angle
    return [math.cos(angle / 2), rv[0] * s, rv[1] * s, rv[2] * s]


def _link_inertial(k: int) -> tuple[list[float], list[float], list[float]]:
    """(ipos, iquat, diagonal inertia) of link k (0-based) in body k+1's frame."""
    alpha = DH_ALPHA[k]
    ca, sa = math.cos(alpha), math.sin(alpha)
    cx, cy, cz = LINK_COMS[k]
    # ipos = (a, 0, d) + Rx(alpha) c: the centre of mass carried from DH frame k+1 into body k+1.
    ipos = [DH_A[k] + cx, ca * cy - sa * cz, DH_D[k] + sa * cy + ca * cz]
    axis, r, length = LINK_INERTIA_CYLINDERS[k]
    m = LINK_MASSES[k]
    inertia = [m * (3 * r * r + length * length) / 12] * 3
    inertia[axis] = m * r * r / 2
    return ipos, _rx_quat(alpha), inertia


def _arm_geom(
    body: mujoco.MjsBody, name: str, kind: str, fromto: Sequence[float], radius: float
) -> None:
    geom_type = (
        mujoco.mjtGeom.mjGEOM_CAPSULE if kind == "capsule" else mujoco.mjtGeom.mjGEOM_CYLINDER
    )
    body.add_geom(
        name=name,
        type=geom_type,
        fromto=list(fromto),
        size=[radius, 0.0, 0.0],
        rgba=list(_ARM_RGBA if kind == "capsule" else _JOINT_RGBA),
        contype=2,
        conaffinity=1,
        group=0,
    )


# Per link, in its body frame (joint k+1 at the origin along z; F_k goes to the next joint):
# (kind, fromto, radius). The upper arm's tube sits 0.136 m out along the shoulder axis, where
# its centre of mass is, and the forearm's near the elbow plane, as on the real arm.
_LINK_GEOMS: tuple[tuple[tuple[str, tuple[float, ...], float], ...], ...] = (
    (
        ("cylinder", (0.0, 0.0, 0.09, 0.0, 0.0, 0.1625), 0.06),
        ("cylinder", (0.0, 0.065, 0.1625, 0.0, -0.075, 0.1625), 0.06),
    ),
    (
        ("cylinder", (0.0, 0.0, 0.075, 0.0, 0.0, 0.19), 0.06),
        ("capsule", (-0.06, 0.0, 0.136, -0.37, 0.0, 0.136), 0.05),
        ("cylinder", (-0.425, 0.0, 0.075, -0.425, 0.0, 0.185), 0.05),
    ),
    (
        ("cylinder", (0.0, 0.0, -0.035, 0.0, 0.0, 0.075), 0.05),
        ("capsule", (-0.05, 0.0, 0.02, -0.35, 0.0, 0.02), 0.04),
    ),
    (("cylinder", (0.0, 0.0, -0.045, 0.0, 0.0, 0.088), 0.04),),
    (("cylinder", (0.0, 0.0, -0.045, 0.0, 0.0, 0.055), 0.04),),
    (
        ("cylinder", (0.0, 0.0, -0.045, 0.0, 0.0, 0.08), 0.04),
        ("cylinder", (0.0, 0.0, 0.08, 0.0, 0.0, 0.0996), 0.0315),
    ),
)


def _add_gripper(flange_body: mujoco.MjsBody) -> None:
    """Palm, two slide fingers with pads, and the pinch site, in the flange frame (z outwards)."""
    grip = flange_body.add_body(name="gripper", pos=[0.0, 0.0, DH_D[5]])
    common = {"contype": 2, "conaffinity": 1, "rgba": list(_GRIPPER_RGBA)}
    grip.add_geom(
        name="gripper_mount",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, _PALM_Z[0]],
        size=[0.035, 0.0, 0.0],
        mass=0.15,
        **common,
    )
    half_palm = (_PALM_Z[1] - _PALM_Z[0]) / 2
    grip.add_geom(
        name="palm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0.0, 0.0, _PALM_Z[0] + half_palm],
        size=[0.025, 0.06, half_palm],
        mass=0.55,
        **common,
    )
    grip.add_site(name="pinch", pos=[0.0, 0.0, GRIPPER_PINCH_Z], size=[0.005, 0.0, 0.0], group=4)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = grip.add_body(name=f"finger_{side}", pos=[0.0, 0.0, _PALM_Z[1]])
        finger.add_joint(
            name=f"finger_{side}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0.0, sign, 0.0],
            range=[0.0, GRIPPER_STROKE],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=GRIPPER_DAMPING,
            armature=0.05,
        )
        # The pad's inner face is at y = 0 when the finger joint is 0 (jaws shut).
        finger.add_geom(
            name=f"pad_{side}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[0.0, sign * 0.006, _FINGER_LEN / 2],
            size=[0.012, 0.006, _FINGER_LEN / 2],
            mass=0.05,
            friction=[1.2, 0.01, 0.0001],
            condim=4,
            priority=1,
            solref=list(_STIFF_SOLREF),
            solimp=list(_STIFF_SOLIMP),
            **common,
        )


def make_spec(config: UR5eConfig | None = None) -> mujoco.MjSpec:
    """The scene as an uncompiled `mujoco.MjSpec`: floor, light, table, arm, gripper.

    Tasks add their objects and cameras to the returned spec, then call `build_model`.

    Args:
        config: scene options; None uses the defaults.

    Returns:
        The spec (``spec.compile()`` gives the model).
    """
    cfg = config or UR5eConfig()
    spec = mujoco.MjSpec()
    spec.modelname = "ur5e_tabletop"
    spec.compiler.degree = False
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    world = spec.worldbody

    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 1.0],  # the 3rd is the rendering grid: at 5 cm it drew 14,400 quads a view
        rgba=[0.55, 0.57, 0.6, 1.0],
    )
    world.add_light(
        name="key_light",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[0.5, -0.5, 3.0],
        dir=[-0.2, 0.2, -1.0],
        diffuse=[0.8, 0.8, 0.8],
        ambient=[0.25, 0.25, 0.25],
        castshadow=False,
    )
    top = 0.025
    tx, ty = cfg.table_center
    sx, sy = cfg.table_size[0] / 2, cfg.table_size[1] / 2
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[tx, ty, cfg.table_height - top],
        size=[sx, sy, top],
        rgba=[0.62, 0.5, 0.38, 1.0],
        friction=[1.0, 0.005, 0.0001],
    )
    leg_h = (cfg.table_height - 2 * top) / 2
    for i, (ux, uy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        world.add_geom(
            name=f"table_leg_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[tx + ux * (sx - 0.04), ty + uy * (sy - 0.04), leg_h],
            size=[0.025, 0.025, leg_h],
            rgba=[0.45, 0.36, 0.27, 1.0],
        )

    base = world.add_body(
        name="base",
        pos=[cfg.base_xy[0], cfg.base_xy[1], cfg.table_height],
        quat=_rz_quat(cfg.base_yaw),
    )
    base.mass, base.inertia, base.explicitinertial = 4.0, [0.01, 0.01, 0.01], True
    base.add_geom(
        name="base_housing",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, 0.086],
        size=[0.075, 0.0, 0.0],
        rgba=list(_JOINT_RGBA),
        contype=2,
        conaffinity=1,
    )
    base.add_site(name="base", size=[0.01, 0.0, 0.0], group=4)

    parent = base
    for k in range(6):
        pos = [0.0, 0.0, 0.0] if k == 0 else [DH_A[k - 1], 0.0, DH_D[k - 1]]
        quat = [1.0, 0.0, 0.0, 0.0] if k == 0 else _rx_quat(DH_ALPHA[k - 1])
        body = parent.add_body(name=LINK_NAMES[k], pos=pos, quat=quat)
        body.mass = LINK_MASSES[k]
        body.ipos, body.iquat, body.inertia = _link_inertial(k)
        body.explicitinertial = True
        body.add_joint(
            name=JOINT_NAMES[k],
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0.0, 0.0, 1.0],
            range=[-float(JOINT_LIMITS[k]), float(JOINT_LIMITS[k])],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=float(JOINT_DAMPING[k]),
            armature=float(JOINT_ARMATURE[k]),
            solref_limit=list(_STIFF_SOLREF),
            solimp_limit=list(_STIFF_SOLIMP),
        )
        for j, (kind, fromto, radius) in enumerate(_LINK_GEOMS[k]):
            _arm_geom(body, f"{LINK_NAMES[k]}_{j}", kind, fromto, radius)
        parent = body

    flange = [DH_A[5], 0.0, DH_D[5]]
    parent.add_site(
        name="flange", pos=flange, quat=_rx_quat(DH_ALPHA[5]), size=[0.008, 0.0, 0.0], group=4
    )
    tcp = cfg.resolved_tcp_offset()
    # F_6 has alpha_6 = 0, so the TCP offset composes with the flange by plain addition of pos.
    parent.add_site(
        name="tcp",
        pos=[flange[0] + tcp[0], flange[1] + tcp[1], flange[2] + tcp[2]],
        quat=_rotvec_quat(tcp[3:]),
        size=[0.006, 0.0, 0.0],
        group=4,
    )
    if cfg.gripper:
        _add_gripper(parent)

    for k, name in enumerate(JOINT_NAMES):
        act = spec.add_actuator(
            name=name,
            target=name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=[-float(TORQUE_LIMITS[k]), float(TORQUE_LIMITS[k])],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
        act.set_to_motor()
    if cfg.gripper:
        # The actuator pulls on the sum of the finger travels (the jaw opening), so both pads
        # press equally; the stiff equality keeps the jaws centred, as a linkage would.
        width = spec.add_tendon(name="gripper_width")
        width.wrap_joint("finger_left", 1.0)
        width.wrap_joint("finger_right", 1.0)
        spec.add_equality(
            name="finger_coupling",
            type=mujoco.mjtEq.mjEQ_JOINT,
            objtype=mujoco.mjtObj.mjOBJ_JOINT,
            name1="finger_right",
            name2="finger_left",
            data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,
            solref=list(_STIFF_SOLREF),
            solimp=list(_STIFF_SOLIMP),
        )
        grip = spec.add_actuator(
            name="gripper",
            target="gripper_width",
            trntype=mujoco.mjtTrn.mjTRN_TENDON,
            ctrlrange=[0.0, GRIPPER_MAX_WIDTH],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            forcerange=[-GRIPPER_FORCE, GRIPPER_FORCE],
            forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
        grip.set_to_position(kp=GRIPPER_KP)
    return spec


def handles_from_model(model: mujoco.MjModel) -> UR5eHandles:
    """Look up the arm's named elements in a compiled model.

    Args:
        model: a model compiled from a `make_spec` spec (objects and cameras may be added).

    Returns:
        The ids and addresses.
    """

    def ident(obj: object, name: str) -> int:
        i = int(mujoco.mj_name2id(model, obj, name))
        if i < 0:
            raise ValueError(f"the model has no {obj} named {name!r}")
        return i

    def maybe(obj: object, name: str) -> int:
        return int(mujoco.mj_name2id(model, obj, name))

    jnt, act, site = (
        mujoco.mjtObj.mjOBJ_JOINT,
        mujoco.mjtObj.mjOBJ_ACTUATOR,
        mujoco.mjtObj.mjOBJ_SITE,
    )
    joint_ids = np.array([ident(jnt, n) for n in JOINT_NAMES], dtype=np.int64)
    gripper_actuator = maybe(act, "gripper")
    if gripper_actuator >= 0:
        fingers = [ident(jnt, f"finger_{s}") for s in ("left", "right")]
        finger_qpos = np.array([model.jnt_qposadr[j] for j in fingers], dtype=np.int64)
        geom = mujoco.mjtObj.mjOBJ_GEOM
        pads = np.array([ident(geom, f"pad_{s}") for s in ("left", "right")], dtype=np.int64)
    else:
        finger_qpos = np.zeros(0, dtype=np.int64)
        pads = np.zeros(0, dtype=np.int64)
    body = mujoco.mjtObj.mjOBJ_BODY
    return UR5eHandles(
        joint_ids=joint_ids,
        qpos_adr=np.asarray(model.jnt_qposadr[joint_ids], dtype=np.int64),
        dof_adr=np.asarray(model.jnt_dofadr[joint_ids], dtype=np.int64),
        actuator_ids=np.array([ident(act, n) for n in JOINT_NAMES], dtype=np.int64),
        body_ids=np.array([ident(body, n) for n in ("base", *LINK_NAMES)], dtype=np.int64),
        base_site=ident(site, "base"),
        flange_site=ident(site, "flange"),
        tcp_site=ident(site, "tcp"),
        pinch_site=maybe(site, "pinch"),
        gripper_actuator=gripper_actuator,
        finger_qpos_adr=finger_qpos,
        pad_geom_ids=pads,
    )


def build_model(
    config: UR5eConfig | None = None, spec: mujoco.MjSpec | None = None
) -> tuple[mujoco.MjModel, UR5eHandles]:
    """Compile the scene and look up its handles.

    Args:
        config: scene options when ``spec`` is None.
        spec: a spec from `make_spec`, possibly with objects and cameras added; None builds one.

    Returns:
        (model, handles).
    """
    if spec is not None and config is not None:
        raise ValueError("pass a config or a spec built from one, not both")
    model = (spec if spec is not None else make_spec(config)).compile()
    return model, handles_from_model(model)


# --- state helpers and computed-torque control ----------------------------------------------


def reset_home(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    handles: UR5eHandles,
    q: Sequence[float] | FloatArray | None = None,
    gripper_width: float = GRIPPER_MAX_WIDTH,
) -> None:
    """Put the arm at rest in a configuration and the gripper at an opening, then mj_forward.

    Args:
        model: the compiled model.
        data: its data; other objects' state is left as it is.
        handles: from `handles_from_model`.
        q: (6,) joint angles [rad]; None is `HOME_Q`.
        gripper_width: jaw opening [m], also written to the gripper's ctrl.
    """
    qa = HOME_Q if q is None else np.asarray(q, dtype=np.float64)
    data.qpos[handles.qpos_adr] = qa
    data.qvel[handles.dof_adr] = 0.0
    data.ctrl[handles.actuator_ids] = 0.0
    if handles.gripper_actuator >= 0:
        width = float(np.clip(gripper_width, 0.0, GRIPPER_MAX_WIDTH))
        data.qpos[handles.finger_qpos_adr] = width / 2
        data.ctrl[handles.gripper_actuator] = width
    mujoco.mj_forward(model, data)


def computed_torque(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    handles: UR5eHandles,
    q_des: Sequence[float] | FloatArray,
    qd_des: Sequence[float] | FloatArray | None = None,
    qdd_des: Sequence[float] | FloatArray | None = None,
    kp: float = CT_KP,
    kd: float = CT_KD,
) -> FloatArray:
    """Computed-torque (inverse-dynamics) joint torques toward a target.

    ``tau = M(q) (qdd* + kp (q* - q) + kd (qd* - qd)) + qfrc_bias - qfrc_passive``, clipped to
    `TORQUE_LIMITS`: gravity, Coriolis and the joints' own damping are cancelled, so the error
    obeys ``e'' + kd e' + kp e = 0`` away from contacts and torque limits. With zero gains and
    zero targets' velocity and acceleration it is plain gravity (and Coriolis) compensation.

    It reads ``data.qM``, ``qfrc_bias`` and ``qfrc_passive``, which must belong to the current
    state: call it after ``mj_step1`` (see `step_computed_torque`) or ``mj_forward``.

    Args:
        model: the compiled model.
        data: its data.
        handles: from `handles_from_model`.
        q_des: (6,) target joint angles [rad].
        qd_des: (6,) target joint velocities [rad/s]; None is zero.
        qdd_des: (6,) target joint accelerations [rad/s²]; None is zero.
        kp: position gain [1/s²].
        kd: velocity gain [1/s].

    Returns:
        (6,) joint torques [N·m] for the motor actuators' ctrl.
    """
    dof = handles.dof_adr
    acc = kp * (np.asarray(q_des, dtype=np.float64) - data.qpos[handles.qpos_adr])
    acc += kd * ((0.0 if qd_des is None else np.asarray(qd_des, dtype=np.float64)) - data.qvel[dof])
    if qdd_des is not None:
        acc += np.asarray(qdd_des, dtype=np.float64)
    vec = np.zeros(model.nv)
    vec[dof] = acc
    res = np.zeros(model.nv)
    mujoco.mj_mulM(model, data, res, vec)
    tau = res[dof] + data.qfrc_bias[dof] - data.qfrc_passive[dof]
    return np.asarray(np.clip(tau, -TORQUE_LIMITS, TORQUE_LIMITS), dtype=np.float64)


def step_computed_torque(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    handles: UR5eHandles,
    q_des: Sequence[float] | FloatArray,
    qd_des: Sequence[float] | FloatArray | None = None,
    qdd_des: Sequence[float] | FloatArray | None = None,
    nstep: int = 1,
    kp: float = CT_KP,
    kd: float = CT_KD,
) -> None:
    """Advance ``nstep`` physics steps, recomputing the computed torque at every step.

    Each step is ``mj_step1`` (dynamics of the current state), `computed_torque` into the arm's
    ctrl, ``mj_step2`` (integration). The gripper's ctrl is left as it is. Arguments as in
    `computed_torque`.
    """
    for _ in range(nstep):
        mujoco.mj_step1(model, data)
        data.ctrl[handles.actuator_ids] = computed_torque(
            model, data, handles, q_des, qd_des, qdd_des, kp, kd
        )
        mujoco.mj_step2(model, data)


def site_pose(data: mujoco.MjData, site_id: int) -> FloatArray:
    """World pose of a site, valid after ``mj_kinematics`` / ``mj_forward``.

    Returns:
        (4, 4) transform.
    """
    out = np.eye(4)
    out[:3, :3] = np.asarray(data.site_xmat[site_id], dtype=np.float64).reshape(3, 3)
    out[:3, 3] = data.site_xpos[site_id]
    return out


def site_pose_in_base(data: mujoco.MjData, handles: UR5eHandles, site_id: int) -> FloatArray:
    """Pose of a site in the arm base frame (DH frame 0, RTDE's base frame).

    Returns:
        (4, 4) transform; for ``handles.flange_site`` it equals ``dh_forward(q)``.
    """
    base = site_pose(data, handles.base_site)
    inv = np.eye(4)
    inv[:3, :3] = base[:3, :3].T
    inv[:3, 3] = -base[:3, :3].T @ base[:3, 3]
    return inv @ site_pose(data, site_id)
