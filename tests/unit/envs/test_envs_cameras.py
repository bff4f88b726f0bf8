"""Camera rig, intrinsics/extrinsics conventions, projection (no OpenGL needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from lifd.config import TeacherConfig  # noqa: E402
from lifd.envs import cameras as cams  # noqa: E402
from lifd.errors import InvalidInputError, ShapeError  # noqa: E402

SCENE = """
<mujoco>
  <worldbody>
    <geom type="plane" size="1 1 0.05"/>
    <body name="arm" pos="0.1 0 0.3">
      <joint name="hinge" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.02 0.02 0.02"/>
      <camera name="wrist" pos="0.05 0 0" xyaxes="0 1 0 0 0 1"/>
    </body>
    <camera name="sensor" pos="0 -1 1" xyaxes="1 0 0 0 .7 .7" sensorsize="0.006 0.004"
            focal="0.004 0.005" principal="0.0005 -0.0003"/>
    <camera name="sensor2" pos="0.2 -1 1.2" xyaxes="1 0.1 0 0 .7 .7" sensorsize="0.008 0.006"
            focal="0.003 0.0045" principal="-0.0004 0.0006"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def rig():
    return cams.default_rig((0.1, 0.2, 0.05), radius=0.9, elevation=0.5, top_height=1.1)


@pytest.fixture(scope="module")
def compiled(rig):
    spec = mujoco.MjSpec.from_string(SCENE)
    rig.add_to_spec(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_view_names_match_the_config():
    assert TeacherConfig().view_names == cams.VIEW_NAMES
    assert cams.VIEW_NAMES[0] == cams.ANCHOR_VIEW


def test_rig_cameras_look_at_the_table_centre(rig):
    assert rig.names == cams.VIEW_NAMES
    centre = np.array([[0.1, 0.2, 0.05]])
    for cam in rig:
        uv, z = cams.project(centre, cam.intrinsics(), cam.extrinsics())
        np.testing.assert_allclose(uv[0], [(cam.width - 1) / 2, (cam.height - 1) / 2], atol=1e-9)
        assert z[0] > 0


def test_rig_layout_left_right_back_top(rig):
    front = rig["front"].extrinsics()

    def in_front_cam(name):
        pos = np.array(rig[name].pos)
        return front[:, :3] @ pos + front[:, 3]

    assert in_front_cam("left")[0] < -0.5  # the front camera's left: negative camera x
    assert in_front_cam("front_left")[0] < 0
    assert in_front_cam("right")[0] > 0.5
    assert in_front_cam("front_right")[0] > 0
    assert in_front_cam("back")[2] > 1.5  # far behind the table centre
    assert abs(in_front_cam("back")[0]) < 1e-9
    # Front camera at azimuth -90: on the -y side of the centre, looking along +y.
    np.testing.assert_allclose(rig["front"].pos, (0.1, 0.2 - 0.9, 0.55), atol=1e-12)
    # Top camera looks straight down, and the front camera appears at the bottom of its image.
    top = rig["top"].extrinsics()
    np.testing.assert_allclose(top[2, :3], [0, 0, -1], atol=1e-12)
    front_in_top = top[:, :3] @ np.array(rig["front"].pos) + top[:, 3]
    assert front_in_top[1] > 0  # camera y points down the image


def test_rig_d435i_policy_camera():
    rig = cams.default_rig(policy_camera="d435i", policy_resolution=(320, 180))
    front = rig["front"]
    assert front.fovy == cams.D435I_COLOR_FOV_DEG[1]
    assert front.resolution == (320, 180)
    assert rig["top"].resolution == (224, 224)
    k = cams.d435i_intrinsics(320, 180)
    hfov = 2 * math.degrees(math.atan(160 / k[0, 0]))
    vfov = 2 * math.degrees(math.atan(90 / k[1, 1]))
    assert vfov == pytest.approx(42.0)
    assert abs(hfov - cams.D435I_COLOR_FOV_DEG[0]) < 1.0  # the datasheet's +-1 degree
    assert cams.d435i_intrinsics(224, 224)[0, 0] == pytest.approx(291.8, abs=0.05)


def test_rig_front_camera_can_stand_closer_than_the_ring():
    centre = (-0.55, 0.0, 0.7)
    ring = cams.default_rig(centre)
    rig = cams.default_rig(centre, front_radius=0.55, front_elevation=0.5)
    front = np.asarray(rig["front"].pos) - centre
    assert np.hypot(front[0], front[1]) == pytest.approx(0.55)
    assert front[2] == pytest.approx(0.5)
    assert front[1] < 0  # still on the -y side, facing +y
    assert abs(front[0]) < 1e-12
    cam = rig["front"]  # looks at the centre: it projects to the image centre
    uv, z = cams.project(np.array([centre]), cam.intrinsics(), cam.extrinsics())
    np.testing.assert_allclose(uv[0], [(cam.width - 1) / 2, (cam.height - 1) / 2], atol=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(front))
    for name in cams.VIEW_NAMES[1:]:  # the other six views stay where they were
        assert rig[name] == ring[name]
    with pytest.raises(InvalidInputError, match="front_radius"):
        cams.default_rig(front_radius=0.0)


def test_intrinsics_from_fovy_pixel_centre_convention():
    k = cams.intrinsics_from_fovy(45.0, 224, 224)
    assert k[0, 0] == pytest.approx(270.4, abs=0.05)  # (H / 2) / tan(fovy / 2)
    assert k[0, 0] == k[1, 1]
    assert (k[0, 2], k[1, 2]) == (111.5, 111.5)
    k2 = cams.intrinsics_from_fovy(60.0, 320, 240)
    assert (k2[0, 2], k2[1, 2]) == (159.5, 119.5)
    with pytest.raises(InvalidInputError, match="fovy"):
        cams.intrinsics_from_fovy(180.0, 10, 10)
    with pytest.raises(InvalidInputError, match="resolution"):
        cams.intrinsics_from_fovy(45.0, 0, 10)


def _frustum_intrinsics(model, data, cam_id, width, height):
    """K from the GL frustum MuJoCo itself computes (mjv_updateScene), for comparison."""
    scene = mujoco.MjvScene(model, maxgeom=100)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = cam_id
    mujoco.mjv_updateScene(
        model, data, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene
    )
    g = scene.camera[0]
    near, top, bottom = g.frustum_near, g.frustum_top, g.frustum_bottom
    fy = height * near / (top - bottom)
    cy = height * top / (top - bottom) - 0.5
    if g.frustum_width > 0:  # sensor cameras: the frustum width is the sensor's half-width
        fx = width * near / (2 * g.frustum_width)
        cx = width * (g.frustum_width - g.frustum_center) / (2 * g.frustum_width) - 0.5
    else:
        fx = fy
        cx = (width - 1) / 2 - g.frustum_center * fx / near
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


@pytest.mark.parametrize("name", ["front", "top", "sensor", "sensor2"])
@pytest.mark.parametrize("size", [(96, 64), (64, 64)])
def test_model_intrinsics_match_mujoco_frustum(compiled, name, size):
    model, data = compiled
    cid = model.camera(name).id
    ours = cams.model_intrinsics(model, cid, *size)
    theirs = _frustum_intrinsics(model, data, cid, *size)
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-4)


def test_model_intrinsics_errors(compiled):
    model, _ = compiled
    with pytest.raises(InvalidInputError, match="out of range"):
        cams.model_intrinsics(model, model.ncam, 10, 10)
    ortho = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><camera name="o" projection="orthographic"/></worldbody></mujoco>'
    )
    with pytest.raises(InvalidInputError, match="orthographic"):
        cams.model_intrinsics(ortho, 0, 10, 10)


def test_quaternion_helpers_match_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        np.testing.assert_allclose(cams.quat_to_mat(q), mat.reshape(3, 3), atol=1e-12)
        back = cams.mat_to_quat(mat.reshape(3, 3))
        np.testing.assert_allclose(back, q if q[0] >= 0 else -q, atol=1e-9)
    a, b = rng.normal(size=4), rng.normal(size=4)
    res = np.zeros(4)
    mujoco.mju_mulQuat(res, a, b)
    np.testing.assert_allclose(cams.quat_mul(a, b), res, atol=1e-12)
    with pytest.raises(InvalidInputError, match="rotation"):
        cams.mat_to_quat(np.diag([1.0, 1.0, -1.0]))


def test_extrinsics_from_data_match_the_spec(compiled, rig):
    model, data = compiled
    ids = rig.camera_ids(model)
    e = cams.data_extrinsics(data, ids)
    assert e.shape == (7, 3, 4)
    for k, cam in enumerate(rig):
        np.testing.assert_allclose(e[k], cam.extrinsics(), atol=1e-6)  # MuJoCo stores float64
        rot = e[k, :, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
    # A camera on a moving body: extrinsics follow data.
    wrist = model.camera("wrist").id
    before = cams.data_extrinsics(data, wrist)
    data2 = mujoco.MjData(model)
    data2.qpos[0] = 0.5
    mujoco.mj_forward(model, data2)
    assert not np.allclose(before, cams.data_extrinsics(data2, wrist))


def test_look_at_optical_axis_and_up():
    q = cams.look_at_quat((1.0, 0.0, 0.5), (0.0, 0.0, 0.5))
    e = cams.extrinsics_from_mujoco(np.array([1.0, 0.0, 0.5]), cams.quat_to_mat(q))
    np.testing.assert_allclose(e[2, :3], [-1, 0, 0], atol=1e-12)  # z forward = towards target
    np.testing.assert_allclose(e[1, :3], [0, 0, -1], atol=1e-12)  # y down = world -z
    with pytest.raises(InvalidInputError, match="parallel"):
        cams.look_at_quat((0, 0, 1), (0, 0, 0))
    with pytest.raises(InvalidInputError, match="coincide"):
        cams.look_at_quat((0, 0, 1), (0, 0, 1))


def test_project_unproject_roundtrip_and_broadcast(rig):
    ks = np.stack([c.intrinsics() for c in rig])
    es = np.stack([c.extrinsics() for c in rig])
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.2, 0.2, size=(20, 3)) + np.array([0.1, 0.2, 0.1])
    uv, z = cams.project(pts, ks, es)
    assert uv.shape == (7, 20, 2)
    assert z.shape == (7, 20)
    for v in range(7):
        uv1, z1 = cams.project(pts, ks[v], es[v])
        np.testing.assert_allclose(uv1, uv[v])
        np.testing.assert_allclose(z1, z[v])
    # Unproject a depth image made of those depths at the projected pixels.
    depth = rng.uniform(0.5, 2.0, size=(7, 6, 5))
    world = cams.unproject(depth, ks, es)
    assert world.shape == (7, 6, 5, 3)
    uv2, z2 = cams.project(world.reshape(7, -1, 3), ks, es)
    np.testing.assert_allclose(z2.reshape(7, 6, 5), depth, atol=1e-9)
    np.testing.assert_allclose(
        uv2.reshape(7, 6, 5, 2), np.broadcast_to(cams.pixel_grid(6, 5), (7, 6, 5, 2)), atol=1e-9
    )
    behind, zb = cams.project(
        np.array([[0.1, 5.0, 0.55]]), rig["front"].intrinsics(), rig["back"].extrinsics()
    )
    assert zb[0] < 0
    assert np.isnan(behind).all()


def test_shape_errors():
    k, e = np.eye(3), np.zeros((3, 4))
    with pytest.raises(ShapeError, match="points_world"):
        cams.project(np.zeros(3), k, e)
    with pytest.raises(ShapeError, match="extrinsics"):
        cams.project(np.zeros((1, 3)), k, np.zeros((4, 4)))
    with pytest.raises(ShapeError, match="depth"):
        cams.unproject(np.zeros(5), k, e)
    with pytest.raises(ShapeError, match="quat"):
        cams.quat_to_mat(np.zeros(3))


def test_world_from_camera_inverts(rig):
    e = np.stack([c.extrinsics() for c in rig])
    t = cams.world_from_camera(e)
    assert t.shape == (7, 4, 4)
    np.testing.assert_allclose(t[0, :3, 3], rig["front"].pos, atol=1e-12)
    np.testing.assert_allclose(cams.camera_from_world(t), e, atol=1e-12)


def test_look_encoder_conversion_is_exact(rig):
    torch = pytest.importorskip("torch")
    from lifd.look.geometry import (
        extrinsics_intrinsics_to_pose_encoding,
        pose_encoding_to_extrinsics_intrinsics,
    )

    cam = rig["front_left"]
    k, e = cam.intrinsics(), cam.extrinsics()
    enc = extrinsics_intrinsics_to_pose_encoding(
        torch.tensor(e), torch.tensor(cams.to_look_intrinsics(k)), (cam.height, cam.width)
    )
    e_dec, k_dec = pose_encoding_to_extrinsics_intrinsics(enc, (cam.height, cam.width))
    # The Look decoder puts the principal point at (W/2, H/2): exactly our cx + 0.5.
    np.testing.assert_allclose(k_dec.numpy(), cams.to_look_intrinsics(k), atol=1e-9)
    np.testing.assert_allclose(e_dec.numpy(), e, atol=1e-9)
    pts = np.array([[0.12, 0.25, 0.08], [0.0, 0.1, 0.0]])
    uv, _ = cams.project(pts, k, e)
    uv_look, _ = cams.project(pts, k_dec.numpy(), e)
    np.testing.assert_allclose(uv_look, cams.to_look_pixels(uv), atol=1e-9)


def test_set_camera_pose_moves_camera_without_recompile(compiled, rig):
    model, data = compiled
    cam = rig["left"]
    moved = cam.with_pose((cam.pos[0], cam.pos[1], cam.pos[2] + 0.1), cam.quat)
    try:
        cams.set_camera_pose(model, "left", moved.pos, moved.quat, data)
        np.testing.assert_allclose(data.cam_xpos[model.camera("left").id], moved.pos, atol=1e-12)
        np.testing.assert_allclose(
            cams.data_extrinsics(data, model.camera("left").id), moved.extrinsics(), atol=1e-6
        )
    finally:
        rig.apply_to_model(model, data)
    np.testing.assert_allclose(data.cam_xpos[model.camera("left").id], cam.pos, atol=1e-12)


def test_rig_and_camera_errors(compiled, rig):
    model, _ = compiled
    with pytest.raises(InvalidInputError, match="no camera named 'nope'"):
        cams.camera_id(model, "nope")
    with pytest.raises(InvalidInputError, match="unique"):
        cams.CameraRig((rig["front"], rig["front"]))
    with pytest.raises(InvalidInputError, match="no camera 'x'"):
        rig["x"]
    spec = mujoco.MjSpec.from_string(SCENE)
    rig.add_to_spec(spec)
    with pytest.raises(InvalidInputError, match="already has a camera"):
        rig["top"].add_to_spec(spec)
    with pytest.raises(InvalidInputError, match="fovy"):
        cams.CameraSpec("c", (0, 0, 0), (1, 0, 0, 0), fovy=0.0)
    with pytest.raises(InvalidInputError, match="radius"):
        cams.default_rig(radius=0.0)
