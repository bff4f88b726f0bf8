"""MetaWorld env: seven views, projection and depth against MuJoCo, seeded layouts, an expert."""

from __future__ import annotations

import numpy as np
import pytest

from lifd.envs.metaworld import sim as mw_sim

pytestmark = pytest.mark.skipif(
    not mw_sim.available(), reason=mw_sim.unavailable_reason() or "metaworld unavailable"
)

POLICY_RES = (96, 72)
VIEW_RES = (128, 128)


@pytest.fixture(scope="module")
def env(no_gl):
    from lifd.envs.metaworld import MetaWorldConfig, MetaWorldEnv
    from lifd.errors import GLUnavailableError

    e = MetaWorldEnv("reach-v3", MetaWorldConfig(resolution=POLICY_RES, view_resolution=VIEW_RES))
    try:
        e.reset(seed=0)
    except GLUnavailableError as exc:  # pragma: no cover (machines without EGL/OSMesa)
        e.close()
        no_gl(exc)
    yield e
    e.close()


def test_seven_views_have_the_right_shapes_and_cameras(env):
    from lifd.envs.cameras import VIEW_NAMES, intrinsics_from_fovy

    env.reset(seed=1)
    frames = env.render_views(segmentation=True)
    w, h = VIEW_RES
    assert frames.names == VIEW_NAMES
    assert frames.rgb.shape == (7, h, w, 3)
    assert frames.rgb.dtype == np.uint8
    assert frames.depth.shape == (7, h, w)
    assert frames.valid.shape == (7, h, w)
    assert frames.intrinsics.shape == (7, 3, 3)
    assert frames.extrinsics.shape == (7, 3, 4)
    assert frames.segmentation is not None
    assert frames.segmentation.shape == (7, h, w, 2)
    np.testing.assert_allclose(frames.intrinsics[0], intrinsics_from_fovy(45.0, w, h))
    # Every view looks at the table: most pixels see a surface and the images differ.
    assert frames.valid.mean(axis=(1, 2)).min() > 0.5
    flat = frames.rgb.reshape(7, -1).astype(np.int64)
    assert all(np.abs(flat[i] - flat[j]).mean() > 5 for i in range(7) for j in range(i))
    # The policy image is the front camera at the policy resolution.
    obs = env._observation()
    assert obs["rgb"].shape == (POLICY_RES[1], POLICY_RES[0], 3)
    front = env.render_views(["front"], width=POLICY_RES[0], height=POLICY_RES[1])
    np.testing.assert_array_equal(front.rgb[0], obs["rgb"])


def test_goal_site_projects_within_half_a_pixel_of_where_it_renders(env):
    import mujoco

    from lifd.envs.cameras import project

    env.reset(seed=2)
    frames = env.render_views(segmentation=True, width=224, height=224)
    site = env.model.site("goal").id
    centre = np.asarray(env.data.site_xpos[site])[None]
    uv, _ = project(centre, frames.intrinsics, frames.extrinsics)  # (7, 1, 2)
    seg = frames.segmentation
    checked = 0
    for v in range(len(frames)):
        mask = (seg[v, ..., 1] == int(mujoco.mjtObj.mjOBJ_SITE)) & (seg[v, ..., 0] == site)
        rows, cols = np.nonzero(mask)
        if rows.size < 30 or rows.min() == 0 or cols.min() == 0 or rows.max() == 223:
            continue  # hidden behind the arm, or cut by the image border
        if cols.max() == 223:
            continue
        centroid = np.array([cols.mean(), rows.mean()])
        assert np.linalg.norm(centroid - uv[v, 0]) < 0.5, frames.names[v]
        checked += 1
    assert checked >= 4  # the goal is seen whole from most of the seven views


def test_depth_agrees_with_ray_casts(env):
    import mujoco

    env.reset(seed=3)
    frames = env.render_views(["front", "top", "front_left"], segmentation=True)
    geomgroup = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # what the renderer draws
    geom_id = np.zeros(1, dtype=np.int32)
    errors = []
    for v in range(len(frames)):
        frame = frames[v]
        ids = frame.geom_ids()
        k_inv = np.linalg.inv(frame.intrinsics)
        rot, trans = frame.extrinsics[:, :3], frame.extrinsics[:, 3]
        origin = -rot.T @ trans
        for row in range(2, VIEW_RES[1] - 2, 6):
            for col in range(2, VIEW_RES[0] - 2, 6):
                patch = ids[row - 1 : row + 2, col - 1 : col + 2]
                if ids[row, col] < 0 or np.any(patch != ids[row, col]):
                    continue  # background, a site, or a silhouette edge
                ray_cam = k_inv @ np.array([col, row, 1.0])  # z = 1 in the camera frame
                ray = rot.T @ ray_cam
                norm = float(np.linalg.norm(ray))
                dist = mujoco.mj_ray(
                    env.model, env.data, origin, ray / norm, geomgroup, 1, -1, geom_id
                )
                assert dist > 0
                errors.append(abs(dist / norm - float(frame.depth[row, col])))
    err = np.asarray(errors)
    assert err.size > 300
    assert np.median(err) < 1e-3
    assert np.quantile(err, 0.95) < 5e-3


def test_same_seed_same_layout_other_seed_other_layout(env):
    from lifd.envs.metaworld import MetaWorldConfig, MetaWorldEnv

    obs_a, info_a = env.reset(seed=7)
    for _ in range(5):
        env.step(np.array([0.5, -0.2, 0.1, 1.0], dtype=np.float32))
    obs_b, info_b = env.reset(seed=7)
    _, info_c = env.reset(seed=8)
    assert info_a["layout_seed"] == 7
    np.testing.assert_array_equal(info_a["layout"], info_b["layout"])
    np.testing.assert_array_equal(obs_a["state"], obs_b["state"])
    np.testing.assert_array_equal(obs_a["rgb"], obs_b["rgb"])
    assert np.abs(np.subtract(info_a["layout"], info_c["layout"])).max() > 1e-3
    # A fresh env (no rendering) gives the same layout for the same seed.
    other = MetaWorldEnv("reach", MetaWorldConfig(rgb=False))
    try:
        obs_d, info_d = other.reset(seed=7)
        np.testing.assert_array_equal(info_a["layout"], info_d["layout"])
        np.testing.assert_allclose(obs_a["state"], obs_d["state"])
        # reset() without a seed continues a seeded stream deterministically.
        seq1 = [other.reset()[1]["layout_seed"] for _ in range(2)]
        env.reset(seed=7)
        seq2 = [env.reset()[1]["layout_seed"] for _ in range(2)]
        assert seq1 == seq2
        assert seq1[0] != seq1[1]
    finally:
        other.close()


def test_expert_solves_reach():
    from lifd.envs.metaworld import MetaWorldConfig, MetaWorldEnv, MetaWorldExpert

    env = MetaWorldEnv("reach-v3", MetaWorldConfig(rgb=False))
    try:
        obs, _ = env.reset(seed=0)
        start = obs["hand_pos"].copy()
        expert = MetaWorldExpert(env)
        expert.reset()
        done, info = False, {}
        while not done:
            action = expert.act(obs)
            assert action.shape == (4,)
            assert action.dtype == np.float32
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        assert info["success"] is True
        assert terminated
        assert env.steps < 200
        assert np.linalg.norm(obs["hand_pos"] - start) > 0.02  # it moved to reach
    finally:
        env.close()


def test_proprio_follows_the_hand_and_gripper(env):
    obs, _ = env.reset(seed=4)
    np.testing.assert_allclose(obs["hand_pos"], env.data.body("hand").xpos, atol=1e-6)
    assert obs["gripper"].shape == (1,)
    assert 0.0 <= obs["gripper"][0] <= 1.0
    opened, z0 = obs["gripper"][0], obs["hand_pos"][2]
    for _ in range(15):
        obs, *_ = env.step(np.array([0.0, 0.0, 1.0, 1.0], dtype=np.float32))
    np.testing.assert_allclose(obs["hand_pos"], env.data.body("hand").xpos, atol=1e-6)
    assert obs["hand_pos"][2] > z0 + 0.03  # +z raises the hand (1 cm per step at most)
    assert obs["gripper"][0] < opened - 0.1  # +1 closes the fingers
    assert env.observation_space.contains(obs)


def test_rig_cameras_leave_the_benchmark_model_unchanged():
    import mujoco

    from lifd.envs.cameras import VIEW_NAMES
    from lifd.envs.metaworld.rig import metaworld_rig

    plain = mw_sim.new_sim("push-v3", None)
    rigged = mw_sim.new_sim("push-v3", metaworld_rig())
    a, b = plain.model, rigged.model
    assert b.ncam == a.ncam + 7
    names_a = {a.camera(i).name for i in range(a.ncam)}
    names_b = {b.camera(i).name for i in range(b.ncam)}
    assert names_b == names_a | set(VIEW_NAMES)
    for field in ("nbody", "ngeom", "nsite", "njnt", "nq", "nu", "neq"):
        assert getattr(a, field) == getattr(b, field), field
    assert [a.geom(i).name for i in range(a.ngeom)] == [b.geom(i).name for i in range(b.ngeom)]
    # The mocap weld got MetaWorld's reset values in its first 11 numbers (MuJoCo 3.17 has 12).
    weld = int(np.nonzero(b.eq_type == mujoco.mjtEq.mjEQ_WELD)[0][0])
    np.testing.assert_array_equal(b.eq_data[weld, :11], mw_sim._WELD_RESET)
    # Same layout seed, same state, cameras or not.
    state_a, layout_a = mw_sim.reset_layout(plain, 11)
    state_b, layout_b = mw_sim.reset_layout(rigged, 11)
    np.testing.assert_array_equal(layout_a, layout_b)
    np.testing.assert_allclose(state_a, state_b, atol=1e-9)
    assert issubclass(type(rigged), type(rigged).__mro__[1])
    assert type(rigged).__mro__[1].__name__ == "SawyerPushEnvV3"
