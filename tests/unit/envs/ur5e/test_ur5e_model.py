"""The procedural UR5e: DH kinematics, inertials, limits, stability, computed torque, grasping."""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from lifd.envs.ur5e import model as ur5e  # noqa: E402

RNG_SEED = 20240607


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-ur5e.JOINT_LIMITS, ur5e.JOINT_LIMITS, size=(n, 6))


def test_dh_reference_pinned_poses():
    # Worked by hand from docs/design.md §7: at home the forearm is level along -x and the tool
    # points down; at zero the arm lies stretched along -x.
    home = ur5e.dh_forward(ur5e.HOME_Q)
    np.testing.assert_allclose(home[:3, 3], [-0.4919, -0.1333, 0.4879], atol=1e-12)
    np.testing.assert_allclose(home[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    zero = ur5e.dh_forward(np.zeros(6))
    np.testing.assert_allclose(zero[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(zero[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_flange_and_tcp_sites_equal_dh_forward():
    offset = (0.01, -0.02, 0.15, 0.1, -0.2, 0.3)
    cfg = ur5e.UR5eConfig(base_xy=(0.3, -0.2), base_yaw=0.7, tcp_offset=offset)
    model, h = ur5e.build_model(cfg)
    data = mujoco.MjData(model)
    world_base = np.eye(4)
    c, s = math.cos(0.7), math.sin(0.7)
    world_base[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    world_base[:3, 3] = [0.3, -0.2, cfg.table_height]
    worst = 0.0
    for q in _random_q(np.random.default_rng(RNG_SEED), 200):
        data.qpos[h.qpos_adr] = q
        mujoco.mj_kinematics(model, data)
        ref = ur5e.dh_forward(q)
        flange_world = ur5e.site_pose(data, h.flange_site)
        np.testing.assert_allclose(flange_world, world_base @ ref, rtol=0, atol=1e-9)
        flange = ur5e.site_pose_in_base(data, h, h.flange_site)
        np.testing.assert_allclose(flange, ref, rtol=0, atol=1e-9)
        tcp = ur5e.site_pose_in_base(data, h, h.tcp_site)
        np.testing.assert_allclose(tcp, ur5e.dh_forward(q, offset), rtol=0, atol=1e-9)
        worst = max(worst, float(np.abs(flange - ref).max()))
    assert worst < 1e-12  # in practice rounding only


def test_default_tcp_is_the_pinch_point():
    model, h = ur5e.build_model()
    data = mujoco.MjData(model)
    ur5e.reset_home(model, data, h)
    assert data.ncon == 0  # at home nothing touches the table
    np.testing.assert_allclose(data.site_xpos[h.tcp_site], data.site_xpos[h.pinch_site], atol=1e-12)
    with pytest.raises(ValueError, match="read-only"):
        ur5e.HOME_Q[0] = 1.0
    bare, hb = ur5e.build_model(ur5e.UR5eConfig(gripper=False))
    assert hb.pinch_site == -1
    assert hb.gripper_actuator == -1
    assert bare.nu == 6
    bdata = mujoco.MjData(bare)
    mujoco.mj_kinematics(bare, bdata)
    np.testing.assert_allclose(bdata.site_xpos[hb.tcp_site], bdata.site_xpos[hb.flange_site])


def test_ur_pose_round_trip():
    rng = np.random.default_rng(RNG_SEED)
    for k in range(500):
        axis = rng.normal(size=3)
        angle = math.pi - 1e-9 if k == 0 else rng.uniform(0.0, math.pi)
        pose = np.r_[rng.normal(size=3), axis / np.linalg.norm(axis) * angle]
        back = ur5e.matrix_to_ur_pose(ur5e.ur_pose_to_matrix(pose))
        np.testing.assert_allclose(back, pose, atol=1e-9)
    np.testing.assert_array_equal(ur5e.matrix_to_ur_pose(np.eye(4)), np.zeros(6))


def test_link_masses_and_coms_in_dh_frames():
    model, h = ur5e.build_model(ur5e.UR5eConfig(base_xy=(0.1, 0.2), base_yaw=-1.1))
    links = h.body_ids[1:]
    np.testing.assert_allclose(model.body_mass[links], ur5e.LINK_MASSES, rtol=0, atol=1e-12)
    assert model.body_mass[links].sum() == pytest.approx(17.7, abs=1e-9)
    data = mujoco.MjData(model)
    for q in _random_q(np.random.default_rng(RNG_SEED + 1), 20):
        data.qpos[h.qpos_adr] = q
        mujoco.mj_kinematics(model, data)
        base = ur5e.site_pose(data, h.base_site)
        frames = base @ ur5e.dh_frames(q)  # (7, 4, 4) DH frames in the world
        for k in range(6):
            com = frames[k + 1] @ np.r_[ur5e.LINK_COMS[k], 1.0]
            np.testing.assert_allclose(data.xipos[links[k]], com[:3], atol=1e-9)
            # Principal axes of the inertia are those of DH frame k+1.
            ximat = data.ximat[links[k]].reshape(3, 3)
            np.testing.assert_allclose(ximat, frames[k + 1][:3, :3], atol=1e-9)
    inertia = model.body_inertia[links]  # (6, 3)
    assert (inertia > 0).all()
    assert (inertia.sum(axis=1, keepdims=True) - inertia >= inertia).all()  # triangle inequality


def test_numbers_and_joint_ranges():
    model, h = ur5e.build_model()
    assert model.opt.timestep == pytest.approx(0.0005)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_allclose(model.jnt_range[h.joint_ids, 1], ur5e.JOINT_LIMITS)
    np.testing.assert_allclose(model.jnt_range[h.joint_ids, 0], -ur5e.JOINT_LIMITS)
    assert ur5e.JOINT_LIMITS[2] == pytest.approx(math.pi)
    assert model.jnt_limited[h.joint_ids].all()
    np.testing.assert_allclose(model.actuator_ctrlrange[h.actuator_ids, 1], ur5e.TORQUE_LIMITS)
    np.testing.assert_allclose(model.dof_damping[h.dof_adr], ur5e.JOINT_DAMPING)
    np.testing.assert_allclose(model.dof_armature[h.dof_adr], ur5e.JOINT_ARMATURE)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
    assert names == [*ur5e.JOINT_NAMES, "gripper"]


@pytest.mark.parametrize(("joint", "start", "torque"), [(2, 2.8, 150.0), (5, 6.0, 28.0)])
def test_joint_limits_hold_against_full_torque(joint, start, torque):
    model, h = ur5e.build_model()
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    data = mujoco.MjData(model)
    q0 = np.zeros(6)
    q0[1], q0[joint] = -math.pi / 2, start
    ur5e.reset_home(model, data, h, q0)
    peak = -np.inf
    for _ in range(2000):  # 1 s of the largest torque toward the upper limit
        data.ctrl[h.actuator_ids[joint]] = torque
        mujoco.mj_step(model, data)
        peak = max(peak, data.qpos[h.qpos_adr[joint]])
    limit = ur5e.JOINT_LIMITS[joint]
    assert peak < limit + 0.03  # impact overshoot of the soft limit
    assert abs(data.qpos[h.qpos_adr[joint]] - limit) < 2e-3  # resting against it


def test_free_swing_loses_energy():
    model, h = ur5e.build_model()
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT  # swing through the table
    data = mujoco.MjData(model)
    ur5e.reset_home(model, data, h, [0.3, -0.2, 0.4, -1.0, 0.7, 0.2])
    data.qvel[h.dof_adr] = [1.0, 1.0, -1.0, 2.0, 2.0, 3.0]
    mujoco.mj_forward(model, data)
    energy = [data.energy.sum()]
    for _ in range(4000):  # 2 s, no torque
        mujoco.mj_step(model, data)
        energy.append(data.energy.sum())
    e = np.asarray(energy)
    assert np.isfinite(e).all()
    assert np.diff(e).max() <= 1e-9  # damping only ever removes energy
    assert e[-1] < e[0] - 10.0
    assert np.abs(data.qvel).max() < 10.0


def test_gravity_compensation_and_tracking():
    model, h = ur5e.build_model()
    data = mujoco.MjData(model)
    q0 = ur5e.HOME_Q + np.array([0.4, 0.1, -0.2, 0.2, 0.3, 0.3])
    ur5e.reset_home(model, data, h, q0)
    ur5e.step_computed_torque(model, data, h, q0, kp=0.0, kd=0.0, nstep=1000)
    np.testing.assert_allclose(data.qpos[h.qpos_adr], q0, atol=1e-6)  # pure compensation
    dt, w, amp = model.opt.timestep, math.pi, 0.2
    worst, lowest = 0.0, np.inf
    for i in range(2000):  # 1 s of a 0.5 Hz sinusoid on every joint, from rest
        t = i * dt  # the state's time when the torque is computed
        s, c = math.sin(w * t), math.cos(w * t)
        q_des = q0 + amp * (1 - c)
        ur5e.step_computed_torque(
            model, data, h, q_des, amp * w * s * np.ones(6), amp * w * w * c * np.ones(6)
        )
        worst = max(worst, float(np.abs(data.qpos[h.qpos_adr] - q_des).max()))
        lowest = min(lowest, float(data.site_xpos[h.pinch_site][2]))
    assert data.ncon == 0
    assert lowest > ur5e.UR5eConfig().table_height + 0.1  # free motion, no contact
    assert worst < 2e-3


def test_gripper_grasps_and_holds_a_box_while_the_arm_moves():
    model0, h0 = ur5e.build_model()
    data0 = mujoco.MjData(model0)
    ur5e.reset_home(model0, data0, h0)
    pinch = data0.site_xpos[h0.pinch_site].copy()
    table = ur5e.UR5eConfig().table_height

    spec = ur5e.make_spec()
    half = 0.02
    bottom = pinch[2] - half
    spec.worldbody.add_geom(
        name="pedestal",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[pinch[0], pinch[1], (table + bottom) / 2],
        size=[0.03, 0.03, (bottom - table) / 2],
    )
    box = spec.worldbody.add_body(name="box", pos=list(pinch))
    box.add_freejoint()
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3, mass=0.1)
    spec.worldbody.add_camera(name="probe", pos=[0.5, 0.0, 1.5])  # tasks can add cameras too
    model, h = ur5e.build_model(spec=spec)
    data = mujoco.MjData(model)
    box_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")
    ur5e.reset_home(model, data, h)

    data.ctrl[h.gripper_actuator] = 0.0  # close
    ur5e.step_computed_torque(model, data, h, ur5e.HOME_Q, nstep=600)
    width = data.qpos[h.finger_qpos_adr].sum()
    assert width == pytest.approx(2 * half, abs=1e-3)  # pads on the box, not through it
    touching = {frozenset((int(c.geom1), int(c.geom2))) for c in data.contact[: data.ncon]}
    box_geom = model.body_geomadr[box_id]
    assert all(frozenset((int(p), int(box_geom))) in touching for p in h.pad_geom_ids)
    rel0 = data.xpos[box_id] - data.site_xpos[h.pinch_site]

    duration = 1.0
    n = int(duration / model.opt.timestep)
    drift = 0.0
    for i in range(n):  # a slow lift and turn, minimum-jerk in time
        s = (i + 1) / n
        q_des = ur5e.HOME_Q + (3 * s * s - 2 * s**3) * np.array([0.5, -0.4, 0, 0, 0, 0])
        qd_des = 6 * s * (1 - s) / duration * np.array([0.5, -0.4, 0, 0, 0, 0])
        ur5e.step_computed_torque(model, data, h, q_des, qd_des)
        rel = data.xpos[box_id] - data.site_xpos[h.pinch_site]
        drift = max(drift, float(np.linalg.norm(rel - rel0)))
    ur5e.step_computed_torque(model, data, h, q_des, nstep=n)  # hold for 1 s
    rel = data.xpos[box_id] - data.site_xpos[h.pinch_site]
    drift = max(drift, float(np.linalg.norm(rel - rel0)))
    assert drift < 2e-3
    assert data.xpos[box_id][2] > pinch[2] + 0.1  # lifted well clear of the pedestal
