"""The Rust UR5e kinematics (lifd._core) against the simulated arm's MuJoCo kinematics."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from lifd import _core
from lifd.envs.ur5e.model import (
    HOME_Q,
    build_model,
    matrix_to_ur_pose,
    site_pose_in_base,
    ur_pose_to_matrix,
)
from lifd.errors import InvalidInputError, NonFiniteError


@pytest.fixture(scope="module")
def arm():
    model, handles = build_model()
    return model, mujoco.MjData(model), handles


def mujoco_flange(arm, q) -> np.ndarray:
    model, data, handles = arm
    data.qpos[handles.qpos_adr] = q
    mujoco.mj_kinematics(model, data)
    return site_pose_in_base(data, handles, handles.flange_site)


def test_forward_agrees_with_mujoco_on_random_configurations(arm):
    rng = np.random.default_rng(0)
    for q in rng.uniform(-math.pi, math.pi, size=(200, 6)):
        expected = mujoco_flange(arm, q)
        got = ur_pose_to_matrix(_core.ur5e_forward(q.tolist()))
        assert np.abs(got[:3, 3] - expected[:3, 3]).max() < 1e-6
        assert np.abs(got[:3, :3] - expected[:3, :3]).max() < 1e-6


def test_inverse_round_trips_through_mujoco(arm):
    rng = np.random.default_rng(1)
    for q in rng.uniform(-math.pi, math.pi, size=(100, 6)):
        if abs(math.sin(q[4])) < 1e-3:  # the wrist singularity: q4 and q6 are not unique
            continue
        pose = matrix_to_ur_pose(mujoco_flange(arm, q))
        start = q + rng.normal(scale=0.05, size=6)
        solved = np.asarray(_core.ur5e_inverse_nearest(pose.tolist(), start.tolist()))
        np.testing.assert_allclose(mujoco_flange(arm, solved), mujoco_flange(arm, q), atol=1e-9)
        # Nearest: q itself solves the pose, so the answer is at least as close to the start.
        # (Near a singularity another branch can be closer; away from one it is q.)
        assert np.linalg.norm(solved - start) <= np.linalg.norm(q - start) + 1e-9
        exact = np.asarray(_core.ur5e_inverse_nearest(pose.tolist(), q.tolist()))
        np.testing.assert_allclose(exact, q, atol=1e-7)


def test_home_pose_is_the_documented_one():
    pose = _core.ur5e_forward(list(HOME_Q))
    np.testing.assert_allclose(pose[:3], [-0.4919, -0.1333, 0.4879], atol=1e-12)


def test_bad_inputs_raise_named_errors():
    with pytest.raises(NonFiniteError, match="q"):
        _core.ur5e_forward([0.0, math.nan, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(NonFiniteError, match="pose"):
        _core.ur5e_inverse_nearest([math.inf, 0, 0, 0, 0, 0], [0.0] * 6)
    with pytest.raises(InvalidInputError):
        _core.ur5e_inverse_nearest([3.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0] * 6)  # 3 m: out of reach
    with pytest.raises((TypeError, ValueError)):
        _core.ur5e_forward([0.0] * 5)
