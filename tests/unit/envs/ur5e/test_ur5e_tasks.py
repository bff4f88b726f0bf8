"""UR5e tabletop task families: reproducible scenes, success tests, spaces, bad input, IK."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
gym = pytest.importorskip("gymnasium")

from gymnasium.error import ResetNeeded  # noqa: E402

from lifd.envs.ur5e import model as ur5e  # noqa: E402
from lifd.envs.ur5e.env import (  # noqa: E402
    ACTION_HIGH,
    ACTION_LOW,
    EnvConfig,
    UR5eTabletopEnv,
    env_id,
    register_envs,
)
from lifd.envs.ur5e.ik import DLSIK  # noqa: E402
from lifd.envs.ur5e.tasks import (  # noqa: E402
    BLOCK_HALF,
    CONTAINER_FLOOR,
    CONTAINER_SLOT_X,
    FAMILIES,
    TABLE_Z,
    TARGET_HALF,
    HTRVariation,
    LRVariation,
    OMVariation,
    SAVariation,
    SceneConfig,
    resolve_family,
    yaw_quat,
)
from lifd.envs.ur5e.world import TaskWorld  # noqa: E402
from lifd.errors import (  # noqa: E402
    ConfigError,
    InvalidDtypeError,
    NonFiniteError,
    ShapeError,
)

RNG_SEED = 20240611


@pytest.fixture(scope="module")
def worlds():
    return {fam: TaskWorld(fam) for fam in FAMILIES}


def _fresh(world, seed):
    """Reset a world and return its variation; success tests start from a clean status."""
    return world.reset(np.random.default_rng(seed))


def _settled(world):
    world.data.qvel[:] = 0.0
    mujoco.mj_forward(world.model, world.data)
    return world.evaluate()


# --- scenes and variations ------------------------------------------------------------------


@pytest.mark.parametrize("family", FAMILIES)
def test_family_resets_reproducibly_from_a_seed(family):
    env = UR5eTabletopEnv(family, EnvConfig(rgb=False))
    obs_a, info_a = env.reset(seed=11)
    poses_a = {n: env.world.pose(n)[0] for n in env.world.task_bodies}
    env.reset(seed=12)
    obs_b, info_b = env.reset(seed=11)
    poses_b = {n: env.world.pose(n)[0] for n in env.world.task_bodies}
    assert info_a["variation"] == info_b["variation"]
    for key in ("q", "gripper", "tcp_pose"):
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    for name in poses_a:
        np.testing.assert_array_equal(poses_a[name], poses_b[name])
    assert obs_a["instruction"] == info_a["instruction"]
    _, info_c = env.reset(seed=13)
    assert info_c["variation"] != info_a["variation"]
    assert info_a["family"] == family
    # The scene starts settled and unsolved: every task object stands on the table top (the
    # occluder's origin is its rim, which sinks a fraction of a millimetre into the table).
    assert not info_a["success"]
    for name, pos in poses_a.items():
        assert TABLE_Z - 1e-3 < pos[2] < TABLE_Z + 0.1, name
    env.close()


def test_variations_cover_their_ranges(worlds):
    rng = np.random.default_rng(RNG_SEED)
    om = [worlds["OM"].sample(rng).task for _ in range(40)]
    assert all(isinstance(v, OMVariation) for v in om)
    assert min(v.occlusion for v in om) < 0.4 < 0.65 < max(v.occlusion for v in om)
    assert all(0.02 <= v.wall_height <= 0.056 for v in om)
    assert np.ptp([v.bowl_xy for v in om], axis=0).min() > 0.1  # the bowl moves
    sa = [worlds["SA"].sample(rng).task for _ in range(40)]
    assert {v.insert_order for v in sa} == {("green", "pink"), ("pink", "green")}
    assert {v.insert_order == v.remove_order for v in sa} == {True, False}  # FIFO and LIFO
    assert min(v.depth for v in sa) < 0.03
    assert max(v.depth for v in sa) > 0.045
    htr = [worlds["HTR"].sample(rng).task for _ in range(40)]
    assert {v.occluder for v in htr} == {"cup", "cloth"}
    assert np.ptp([v.occluder_mass for v in htr]) > 0.1
    lr = [worlds["LR"].sample(rng) for _ in range(40)]
    for var in lr:
        shift = var.task.camera_shift
        assert 0.02 - 1e-9 <= shift.distance <= 0.10 + 1e-9
        assert 5.0 <= shift.angle_deg <= 20.0
    counts = {len(v.distractors) for v in lr}
    assert counts == {0, 1, 2, 3}
    lights = {v.lighting.key_diffuse for v in lr}
    assert len(lights) == len(lr)


def test_lr_camera_shift_moves_the_policy_camera_only(worlds):
    world = worlds["LR"]
    var = _fresh(world, 3)
    front = world.model.camera("front").id
    nominal = np.asarray(world.rig["front"].pos)
    moved = world.data.cam_xpos[front] - nominal
    assert np.linalg.norm(moved) == pytest.approx(var.task.camera_shift.distance, abs=1e-9)
    top = world.model.camera("top").id
    np.testing.assert_allclose(world.data.cam_xpos[top], world.rig["top"].pos, atol=1e-12)
    unshifted = TaskWorld("LR", SceneConfig(camera_shift_m=None))
    assert _fresh(unshifted, 3).task.camera_shift is None
    np.testing.assert_allclose(
        unshifted.data.cam_xpos[front], unshifted.rig["front"].pos, atol=1e-12
    )


def test_om_wall_hides_the_set_fraction_of_the_block(worlds):
    world = worlds["OM"]
    for seed in range(4):
        var = _fresh(world, seed).task
        if var.wall_height in (0.02, 0.056):
            continue  # clipped to the range: the fraction is not exact
        cam = world.data.cam_xpos[world.model.camera("front").id].copy()
        block = world.pose("pink_block")[0]
        reach = BLOCK_HALF * (abs(math.cos(var.block_yaw)) + abs(math.sin(var.block_yaw)))
        bottom = block[2] - BLOCK_HALF
        hidden = 0
        heights = np.linspace(bottom + 1e-3, bottom + 2 * BLOCK_HALF - 1e-3, 39)
        for z in heights:
            point = np.array([block[0], block[1] - reach + 1e-4, z])
            ray = point - cam
            dist = float(np.linalg.norm(ray))
            geom = np.zeros(1, np.int32)
            hit = mujoco.mj_ray(world.model, world.data, cam, ray / dist, None, 1, -1, geom)
            hidden += world.model.geom(geom[0]).name != "pink_block" and hit < dist - 1e-3
        assert hidden / len(heights) == pytest.approx(var.occlusion, abs=0.08)


# --- success tests on hand-placed states ------------------------------------------------------


def test_om_success(worlds):
    world = worlds["OM"]
    var = _fresh(world, 1).task
    assert not _settled(world).success  # in the bowl
    bowl = np.asarray(var.bowl_xy)
    away = bowl + np.array([0.0, 0.16]) * (1 if bowl[1] < 0 else -1)
    world.set_free_pose("pink_block", (*away, TABLE_Z + BLOCK_HALF))
    assert _settled(world).success
    _fresh(world, 1)
    near = bowl + np.array([0.0, 0.12]) * (1 if bowl[1] < 0 else -1)  # touching the rim
    world.set_free_pose("pink_block", (*near, TABLE_Z + BLOCK_HALF))
    assert not _settled(world).success
    _fresh(world, 1)
    world.set_free_pose("pink_block", (*away, TABLE_Z + BLOCK_HALF + 0.05))  # in the air
    assert not _settled(world).success


def test_om_put_down_spot_is_a_fixed_offset_from_the_bowl_and_a_success(worlds):
    from lifd.envs.ur5e.sampling import OM_PLACE_OFFSET
    from lifd.envs.ur5e.tasks import BOWL_INNER_R, BOWL_WALL, REGION_X, REGION_Y

    world = worlds["OM"]
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(30):
        var = world.sample(rng)
        task = var.task
        spot = np.asarray(task.place_xy)
        # What the expert aims for follows from what the camera sees (the bowl), not the seed.
        np.testing.assert_allclose(spot - np.asarray(task.bowl_xy), OM_PLACE_OFFSET)
        assert REGION_X[0] <= spot[0] <= REGION_X[1]
        assert REGION_Y[0] <= spot[1] <= REGION_Y[1]
        assert np.linalg.norm(spot - task.bowl_xy) - (BOWL_INNER_R + BOWL_WALL) > 0.05
        for d in var.distractors:
            assert np.linalg.norm(np.asarray(d.xy) - spot) > 0.05
    world.reset(variation=var)
    world.set_free_pose("pink_block", (*spot, TABLE_Z + BLOCK_HALF))
    assert _settled(world).success


def _slot(var: SAVariation, side: float) -> tuple[float, float, float]:
    c, yaw = np.asarray(var.container_xy), var.container_yaw
    xy = c + side * CONTAINER_SLOT_X * np.array([math.cos(yaw), math.sin(yaw)])
    return (float(xy[0]), float(xy[1]), TABLE_Z + CONTAINER_FLOOR + BLOCK_HALF)


def _sa_world(worlds, insert, remove):
    world = worlds["SA"]
    for seed in range(200):
        var = world.sample(np.random.default_rng(seed))
        if var.task.insert_order == insert and var.task.remove_order == remove:
            world.reset(variation=var)
            return world, var.task
    raise AssertionError("no seed with that order")


@pytest.mark.parametrize(
    ("insert", "remove"),
    [(("green", "pink"), ("pink", "green")), (("pink", "green"), ("pink", "green"))],
)
def test_sa_sequence(worlds, insert, remove):
    world, var = _sa_world(worlds, insert, remove)
    a, b = (f"{c}_block" for c in insert)
    c, d = (f"{x}_block" for x in remove)
    start = {"green_block": var.green_xy, "pink_block": var.pink_xy}
    yaw = yaw_quat(var.container_yaw)

    def put(name, pos):
        world.set_free_pose(name, pos, yaw)
        return _settled(world)

    assert _settled(world).stage == 0
    assert put(a, _slot(var, -1)).stage == 1
    assert put(b, _slot(var, 1)).stage == 2
    st = put(c, (*start[c], TABLE_Z + BLOCK_HALF))
    assert (st.stage, st.success) == (3, False)
    st = put(d, (*start[d], TABLE_Z + BLOCK_HALF))
    assert (st.stage, st.success, st.failed) == (4, True, False)


def test_sa_wrong_orders_fail(worlds):
    world, var = _sa_world(worlds, ("green", "pink"), ("green", "pink"))
    st = world.evaluate()
    world.set_free_pose("pink_block", _slot(var, 1))
    st = _settled(world)
    assert st.failed
    assert "pink block went in first" in st.reason
    world.reset(variation=world.variation)
    world.set_free_pose("green_block", _slot(var, -1))
    assert _settled(world).stage == 1
    world.set_free_pose("pink_block", _slot(var, 1))
    assert _settled(world).stage == 2
    world.set_free_pose("pink_block", (*var.pink_xy, TABLE_Z + BLOCK_HALF))
    st = _settled(world)
    assert st.failed
    assert not st.success
    assert "pink block came out first" in st.reason


def _hold_in_gripper(world, name, half):
    """Put a block between the pads at the pinch point, jaws pressing it by 1 mm."""
    d, h = world.data, world.handles
    pinch = d.site_xpos[h.pinch_site].copy()
    finger_axis = d.site_xmat[h.pinch_site].reshape(3, 3)[:, 1]
    yaw = math.atan2(finger_axis[1], finger_axis[0])
    d.qpos[h.finger_qpos_adr] = half - 0.0005
    world.set_free_pose(name, pinch, yaw_quat(yaw))
    mujoco.mj_forward(world.model, d)


def test_htr_success(worlds):
    world = worlds["HTR"]
    var = _fresh(world, 2).task
    assert isinstance(var, HTRVariation)
    assert not _settled(world).success
    _hold_in_gripper(world, "green_block", TARGET_HALF)
    assert world.pose("green_block")[0][2] > TABLE_Z + TARGET_HALF + 0.08
    assert not _settled(world).success  # lifted and held, but the occluder is where it was
    world.set_free_pose("occluder", (*var.place_xy, TABLE_Z + 1e-4))
    assert world.held("green_block")
    assert _settled(world).success
    _fresh(world, 2)
    world.set_free_pose("occluder", (*var.place_xy, TABLE_Z + 1e-4))
    world.set_free_pose("green_block", (*var.target_xy, TABLE_Z + 0.2))  # lifted, not held
    assert not _settled(world).success


def test_lr_success(worlds):
    world = worlds["LR"]
    var = _fresh(world, 4).task
    assert isinstance(var, LRVariation)
    assert not _settled(world).success
    red = world.pose("red_block")[0]
    top = red + np.array([0.0, 0.0, 2 * BLOCK_HALF])
    world.set_free_pose("green_block", top, yaw_quat(0.3))
    assert _settled(world).success
    _fresh(world, 4)
    world.set_free_pose("green_block", top + np.array([0.03, 0.0, 0.0]))  # overhanging
    assert not _settled(world).success
    _fresh(world, 4)
    world.set_free_pose("green_block", top + np.array([0.0, 0.0, 0.03]))  # floating above
    assert not _settled(world).success


def test_object_off_the_table_fails(worlds):
    world = worlds["LR"]
    _fresh(world, 5)
    world.set_free_pose("green_block", (0.6, 0.0, 0.03))  # on the floor behind the arm
    st = _settled(world)
    assert st.failed
    assert "green_block fell off" in st.reason


# --- spaces and the Gymnasium API --------------------------------------------------------------


def test_spaces_and_a_step():
    env = UR5eTabletopEnv("LR", EnvConfig(rgb=False, max_steps=3))
    assert env.action_space.shape == (7,)
    np.testing.assert_allclose(env.action_space.low, ACTION_LOW.astype(np.float32))
    np.testing.assert_allclose(env.action_space.high, ACTION_HIGH.astype(np.float32))
    assert set(env.observation_space.spaces) == {"q", "gripper", "tcp_pose", "instruction"}
    assert (env.action_space.low[6], env.action_space.high[6]) == (0.0, 1.0)  # opening in [0, 1]
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["gripper"][0] > 0.95  # episodes start with the gripper open
    assert obs["instruction"] == "stack the green block on the red block"
    # The gripper opening is normalised (docs/design.md §8): 0.04 m of the 0.085 m stroke.
    target = np.r_[obs["tcp_pose"], 0.04 / ur5e.GRIPPER_MAX_WIDTH].astype(np.float64)
    target[:3] += [0.03, 0.02, -0.05]
    for k in range(3):
        obs, reward, terminated, truncated, info = env.step(target)
        assert env.observation_space.contains(obs)
        assert reward == 0.0
        assert not terminated
        assert truncated == (k == 2)
    assert info["ik_error"] < 1e-6
    assert not info["action_clipped"]
    # 0.3 s after the command the TCP is on the target and the jaws have nearly closed to 4 cm
    # (the jaw opening settles with a 0.1 s time constant).
    np.testing.assert_allclose(obs["tcp_pose"][:3], target[:3], atol=2e-3)
    assert 0.04 / ur5e.GRIPPER_MAX_WIDTH <= obs["gripper"][0] < 0.045 / ur5e.GRIPPER_MAX_WIDTH
    with pytest.raises(ResetNeeded):
        env.step(target)
    env.reset(seed=0)
    far = target.copy()
    far[2] = -0.5  # below the table: clipped to the workspace
    _, _, _, _, info = env.step(far)
    assert info["action_clipped"]


# The action space is in physical units on purpose (the control loop's form), not [-1, 1].
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space:UserWarning")
def test_gymnasium_env_checker_and_registration():
    from gymnasium.utils.env_checker import check_env

    env = UR5eTabletopEnv("OM", EnvConfig(rgb=False))
    check_env(env, skip_render_check=True)
    env.close()
    ids = register_envs()
    assert ids == tuple(env_id(f) for f in FAMILIES)
    assert register_envs() == ids  # idempotent
    made = gym.make("lifd/UR5e-SA-v0", config=EnvConfig(rgb=False))
    obs, _ = made.reset(seed=1)
    assert "block" in obs["instruction"]
    made.close()


def test_rgb_observation_and_views(no_gl):
    from lifd.errors import GLUnavailableError

    cfg = EnvConfig(rgb=True, scene=SceneConfig(image_size=(64, 48), view_size=(32, 32)))
    env = UR5eTabletopEnv("HTR", cfg, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
    except GLUnavailableError as exc:  # pragma: no cover (machines without EGL/OSMesa)
        no_gl(exc)
    assert obs["rgb"].shape == (48, 64, 3)
    assert obs["rgb"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert obs["rgb"].std() > 5  # a scene, not a blank image
    np.testing.assert_array_equal(env.render(), obs["rgb"])
    views = env.render_views()
    assert views.names == ("front", "top", "back", "left", "right", "front_left", "front_right")
    assert views.rgb.shape == (7, 32, 32, 3)
    assert views.valid.mean() > 0.5
    env.close()


# --- bad input ----------------------------------------------------------------------------------


def test_bad_task_names_and_configs():
    assert resolve_family("hidden-target retrieval") == "HTR"
    assert resolve_family(" sa ") == "SA"
    with pytest.raises(ConfigError, match=r"unknown UR5e task 'pick_place'.*'OM'"):
        UR5eTabletopEnv("pick_place")
    with pytest.raises(ConfigError, match="unknown UR5e task"):
        EnvConfig(task=3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="whole number"):
        UR5eTabletopEnv("OM", EnvConfig(control_hz=7.0, rgb=False))
    with pytest.raises(ConfigError, match="control_hz"):
        EnvConfig(control_hz=0.0)
    with pytest.raises(ConfigError, match="max_steps"):
        EnvConfig(max_steps=0)
    with pytest.raises(ConfigError, match="image_size"):
        SceneConfig(image_size=(0, 224))
    with pytest.raises(ConfigError, match="distractors"):
        SceneConfig(distractors=(2, 5))
    with pytest.raises(ConfigError, match="render_mode"):
        UR5eTabletopEnv("OM", EnvConfig(rgb=False), render_mode="human")
    world = TaskWorld("OM")
    lr_var = TaskWorld("LR").sample(np.random.default_rng(0))
    with pytest.raises(ConfigError, match="LR variation cannot be applied to the OM world"):
        world.reset(variation=lr_var)


def test_bad_actions_raise_clear_errors():
    env = UR5eTabletopEnv("LR", EnvConfig(rgb=False))
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(np.zeros(7))
    obs, _ = env.reset(seed=0)
    good = np.r_[obs["tcp_pose"], 0.05]
    bad_nan = good.copy()
    bad_nan[2] = np.nan
    with pytest.raises(NonFiniteError, match="finite"):
        env.step(bad_nan)
    with pytest.raises(ShapeError, match=r"shape \(7,\)"):
        env.step(good[:6])
    with pytest.raises(ShapeError, match=r"shape \(7,\)"):
        env.step(np.stack([good, good]))
    with pytest.raises(InvalidDtypeError, match="7 numbers"):
        env.step(["x"] * 7)
    assert issubclass(NonFiniteError, ValueError)
    env.step(good)  # the env still works after rejected actions
    env.close()


# --- inverse kinematics -------------------------------------------------------------------------


def test_ik_reaches_random_reachable_poses():
    model, h = ur5e.build_model()
    ik = DLSIK(model, h)
    rng = np.random.default_rng(RNG_SEED)
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(60):
        q = ur5e.HOME_Q + rng.uniform(-0.6, 0.6, size=6)
        target = ik.forward(q)
        np.testing.assert_allclose(target, ur5e.dh_forward(q, (0, 0, 0.12, 0, 0, 0)), atol=1e-9)
        res = ik.solve(target, ur5e.HOME_Q)
        assert res.converged
        reached = ur5e.dh_forward(res.q, (0, 0, 0.12, 0, 0, 0))
        worst_pos = max(worst_pos, float(np.linalg.norm(reached[:3, 3] - target[:3, 3])))
        cos = (np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2
        worst_rot = max(worst_rot, math.acos(min(1.0, cos)))
    assert worst_pos < 1e-3  # the brief asks for 1 mm; in practice 1e-6 m
    assert worst_pos < 1e-5
    assert worst_rot < 1e-4


def test_ik_bad_input_and_unreachable_target():
    model, h = ur5e.build_model()
    ik = DLSIK(model, h, max_iterations=30)
    with pytest.raises(ShapeError):
        ik.solve(np.eye(3), ur5e.HOME_Q)
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(NonFiniteError):
        ik.solve(bad, ur5e.HOME_Q)
    far = ik.forward(ur5e.HOME_Q)
    far[:3, 3] = [3.0, 0.0, 0.5]  # out of reach: best effort, flagged
    res = ik.solve(far, ur5e.HOME_Q)
    assert not res.converged
    assert res.position_error > 1.0
    assert np.all(np.abs(res.q) <= ur5e.JOINT_LIMITS)


def test_env_config_is_frozen_and_replaceable():
    cfg = EnvConfig(rgb=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.rgb = True  # type: ignore[misc]
    env = UR5eTabletopEnv("sa", cfg)
    assert env.family == "SA"
    assert env.config.task == "sa"
    assert env.max_steps == 700
    assert env.n_substeps == 200
    fast = UR5eTabletopEnv("SA", dataclasses.replace(cfg, control_hz=20.0))
    assert fast.max_steps == 1400
    assert fast.n_substeps == 100
