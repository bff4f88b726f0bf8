"""Damped-least-squares inverse kinematics of the procedural UR5e on its MuJoCo model.

The solver drives one site (the TCP by default) to a target pose by Gauss-Newton steps on the
6-D pose error, damped (Levenberg-Marquardt style) so that it stays well behaved near
singularities::

    e  = [p* - p ;  log(R* R^T)]                     (world frame, metres and radians)
    dq = J^T (J J^T + lambda^2 I)^-1 e,   J = [jacp; jacr] from mujoco.mj_jacSite

The damping shrinks as the error shrinks (``lambda = damping * min(1, |e| / 0.1)``), so far from
the target the steps are cautious and near it the iteration is plain Gauss-Newton and converges
quadratically to rounding error. Joint limits clip every iterate. Warm-starting from the previous
solution (as the environment does at every control step) keeps the arm on one branch (elbow up,
wrist as it was) and needs 1-3 iterations.

It works on its own scratch ``MjData``, so solving never disturbs the simulation. It is the
worlds' IK because it solves on the simulated body itself (any site, the model's own joint
limits); the analytic solver of the Rust control loop (``lifd._core.ur5e_inverse_nearest``) is
lifd's other UR5e IK, used by the real-arm loop and the simulated controller (`lifd.sim.robot`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from lifd.envs.ur5e.model import JOINT_LIMITS, UR5eHandles, site_pose
from lifd.errors import InvalidInputError, NonFiniteError, ShapeError

__all__ = ["DLSIK", "IKResult", "rotation_error"]

FloatArray = npt.NDArray[np.float64]


def rotation_error(r_target: FloatArray, r_current: FloatArray) -> FloatArray:
    """Rotation vector that turns ``r_current`` into ``r_target``, in the common frame.

    Args:
        r_target: (3, 3) rotation matrix.
        r_current: (3, 3) rotation matrix.

    Returns:
        (3,) ``log(R_target R_current^T)`` as axis times angle, angle in [0, π].
    """
    r = r_target @ r_current.T
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r).reshape(9))
    if quat[0] < 0.0:
        quat = -quat
    s = float(np.linalg.norm(quat[1:]))
    if s < 1e-12:
        return np.zeros(3)
    return np.asarray(quat[1:] * (2.0 * math.atan2(s, float(quat[0])) / s), dtype=np.float64)


@dataclass(frozen=True)
class IKResult:
    """Outcome of one solve.

    Attributes:
        q: (6,) joint angles [rad] (the best iterate, within the joint limits).
        position_error: distance of the site from the target [m] at ``q``.
        rotation_error: angle between the site's and the target's orientation [rad] at ``q``.
        iterations: Gauss-Newton steps taken.
        converged: both errors under the solver's tolerances.
    """

    q: FloatArray
    position_error: float
    rotation_error: float
    iterations: int
    converged: bool


class DLSIK:
    """Damped-least-squares IK for one site of a model built by `lifd.envs.ur5e.model`.

    Args:
        model: the compiled ``mujoco.MjModel``.
        handles: its `UR5eHandles`.
        site: id of the site to place; None is the TCP (``handles.tcp_site``).
        damping: largest damping ``lambda`` (used while the error is 0.1 or more).
        max_iterations: Gauss-Newton steps per solve at most.
        position_tolerance: converged below this position error [m].
        rotation_tolerance: converged below this rotation error [rad].
        max_step: largest joint change per iteration [rad] (the step is scaled down to it).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        handles: UR5eHandles,
        site: int | None = None,
        *,
        damping: float = 0.05,
        max_iterations: int = 100,
        position_tolerance: float = 1e-6,
        rotation_tolerance: float = 1e-5,
        max_step: float = 0.5,
    ) -> None:
        if not damping >= 0.0 or max_iterations < 1 or not max_step > 0.0:
            raise InvalidInputError(
                "IK needs damping >= 0, max_iterations >= 1 and max_step > 0, got "
                f"{damping!r}, {max_iterations!r}, {max_step!r}"
            )
        self.model = model
        self.handles = handles
        self.site = handles.tcp_site if site is None else int(site)
        self.damping = float(damping)
        self.max_iterations = int(max_iterations)
        self.position_tolerance = float(position_tolerance)
        self.rotation_tolerance = float(rotation_tolerance)
        self.max_step = float(max_step)
        self._data = mujoco.MjData(model)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        mujoco.mj_kinematics(model, self._data)
        self._world_base = site_pose(self._data, handles.base_site)  # the base is fixed

    @property
    def world_from_base(self) -> FloatArray:
        """(4, 4) pose of the arm base frame (DH frame 0) in the world."""
        return self._world_base.copy()

    def forward(self, q: Sequence[float] | FloatArray) -> FloatArray:
        """Pose of the site in the arm base frame at joint angles ``q``.

        Args:
            q: (6,) joint angles [rad].

        Returns:
            (4, 4) transform.
        """
        self._set_q(np.asarray(q, dtype=np.float64))
        return np.asarray(np.linalg.solve(self._world_base, self._site_world()), dtype=np.float64)

    def solve(self, target_in_base: FloatArray, q_init: Sequence[float] | FloatArray) -> IKResult:
        """Joint angles that put the site at a pose given in the arm base frame.

        Args:
            target_in_base: (4, 4) target pose of the site in the base frame (RTDE's frame).
            q_init: (6,) starting joint angles [rad]; the solution stays on their branch.

        Returns:
            The best iterate and its residual; ``converged`` tells whether it met the
            tolerances (an unreachable target returns the closest pose found).

        Raises:
            ShapeError: ``target_in_base`` is not (4, 4) or ``q_init`` not (6,).
            NonFiniteError: NaN or inf in either.
        """
        target = np.asarray(target_in_base, dtype=np.float64)
        q = np.array(q_init, dtype=np.float64)
        if target.shape != (4, 4) or q.shape != (6,):
            raise ShapeError(
                f"IK needs a (4, 4) target and (6,) q_init, got {target.shape} and {q.shape}"
            )
        if not (np.isfinite(target).all() and np.isfinite(q).all()):
            raise NonFiniteError("IK target and q_init must be finite")
        world_target = self._world_base @ target
        p_t, r_t = world_target[:3, 3], world_target[:3, :3]
        q = np.clip(q, -JOINT_LIMITS, JOINT_LIMITS)
        dof = self.handles.dof_adr
        best_q, best_cost, best_errs = q.copy(), math.inf, (math.inf, math.inf)
        iterations = 0
        for it in range(self.max_iterations + 1):
            self._set_q(q)
            cur = self._site_world()
            err = np.concatenate((p_t - cur[:3, 3], rotation_error(r_t, cur[:3, :3])))
            e_pos, e_rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            cost = e_pos + 0.1 * e_rot  # 0.1 m per rad: the TCP sits about that far out
            if cost < best_cost:
                best_q, best_cost, best_errs = q.copy(), cost, (e_pos, e_rot)
            if e_pos < self.position_tolerance and e_rot < self.rotation_tolerance:
                break
            if it == self.max_iterations:
                break
            iterations = it + 1
            mujoco.mj_comPos(self.model, self._data)
            mujoco.mj_jacSite(self.model, self._data, self._jacp, self._jacr, self.site)
            jac = np.vstack((self._jacp[:, dof], self._jacr[:, dof]))  # (6, 6)
            lam = self.damping * min(1.0, float(np.linalg.norm(err)) / 0.1)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam * lam * np.eye(6), err)
            norm = float(np.abs(dq).max())
            if norm > self.max_step:
                dq *= self.max_step / norm
            q = np.clip(q + dq, -JOINT_LIMITS, JOINT_LIMITS)
        converged = (
            best_errs[0] < self.position_tolerance and best_errs[1] < self.rotation_tolerance
        )
        return IKResult(best_q, best_errs[0], best_errs[1], iterations, converged)

    def _set_q(self, q: FloatArray) -> None:
        self._data.qpos[self.handles.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self._data)

    def _site_world(self) -> FloatArray:
        return site_pose(self._data, self.site)
