"""Single-pass RGB-D rendering against the geometry it must reproduce.

A small MJCF written here: a table plane, a box, a static marker sphere carrying a site, a free
box with sites, a mocap wall used as an occluder, the seven-view rig and a sensor-size camera.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from lifd.envs import cameras as cams  # noqa: E402
from lifd.envs import render as rend  # noqa: E402
from lifd.errors import InvalidInputError, ShapeError  # noqa: E402

SCENE = """
<mujoco>
  <statistic center="0 0 0.1" extent="1"/>
  <visual><global offwidth="32" offheight="32"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="0.6 0.6 0.05" rgba="0.6 0.5 0.4 1"/>
    <geom name="box_a" type="box" pos="0.15 0.1 0.04" size="0.04 0.04 0.04" rgba="1 0 0 1"/>
    <body name="marker" pos="-0.15 0.12 0.08">
      <geom name="marker_ball" type="sphere" size="0.025" rgba="0 1 0 1"/>
      <site name="marker_site"/>
    </body>
    <body name="mover" pos="0 -0.1 0.05">
      <freejoint/>
      <geom name="mover_box" type="box" size="0.04 0.03 0.025" rgba="0 0 1 1"/>
      <site name="mover_top" pos="0 0 0.025"/>
      <site name="mover_side" pos="0.04 0 0"/>
    </body>
    <body name="wall" mocap="true" pos="0 3 3">
      <geom name="wall_geom" type="box" size="0.15 0.01 0.1" contype="0" conaffinity="0"/>
    </body>
    <camera name="sensor" pos="0 -0.9 0.6" xyaxes="1 0 0 0 0.6 0.8" sensorsize="0.006 0.004"
            focal="0.004 0.005" principal="0.0003 -0.0002"/>
  </worldbody>
</mujoco>
"""

RIG = cams.default_rig(
    (0.0, 0.0, 0.05), radius=0.8, elevation=0.5, top_height=1.0, resolution=(64, 64)
)


@pytest.fixture(scope="module")
def world():
    spec = mujoco.MjSpec.from_string(SCENE)
    RIG.add_to_spec(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def renderer(world, no_gl):
    model, _ = world
    try:
        r = rend.RGBDRenderer(model, 200, 200)
    except rend.GLUnavailableError as exc:
        no_gl(exc)
    yield r
    r.close()


def _edges(ids):
    """(H, W) bool: pixels whose id differs from a 4-neighbour (silhouettes)."""
    e = np.zeros(ids.shape, dtype=bool)
    e[1:] |= ids[1:] != ids[:-1]
    e[:-1] |= ids[:-1] != ids[1:]
    e[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    e[:, :-1] |= ids[:, :-1] != ids[:, 1:]
    return e


def test_render_views_shapes_and_cameras(world, renderer):
    model, data = world
    frames = renderer.render_views(data, RIG)
    assert frames.names == cams.VIEW_NAMES
    assert frames.rgb.shape == (7, 64, 64, 3)
    assert frames.rgb.dtype == np.uint8
    assert frames.depth.shape == (7, 64, 64)
    assert frames.depth.dtype == np.float32
    assert frames.valid.shape == (7, 64, 64)
    assert frames.valid.dtype == bool
    assert frames.intrinsics.shape == (7, 3, 3)
    assert frames.extrinsics.shape == (7, 3, 4)
    assert frames.segmentation is None
    for k, cam in enumerate(RIG):
        np.testing.assert_allclose(frames.intrinsics[k], cam.intrinsics())
        np.testing.assert_allclose(frames.extrinsics[k], cam.extrinsics(), atol=1e-6)
    assert model.vis.quality.offsamples == 0
    # The front view sees beyond the table: far-plane pixels are invalid with depth 0.
    front = frames[0]
    assert 0 < front.valid.sum() < front.valid.size
    assert np.all(front.depth[~front.valid] == 0)
    assert np.all(front.depth[front.valid] > 0.3)
    assert frames.rgb.std() > 10  # not a blank image
    assert frames.point_maps().shape == (7, 64, 64, 3)


@pytest.mark.parametrize("camera", [*cams.VIEW_NAMES, "sensor"])
def test_site_lands_within_half_a_pixel_of_its_projection(world, renderer, camera):
    model, data = world
    frame = renderer.render(data, camera, segmentation=True, width=200, height=160)
    geom = model.geom("marker_ball").id
    rows, cols = np.nonzero(frame.geom_ids() == geom)
    assert len(rows) > 30, "the marker sphere must be seen"
    site = data.site_xpos[model.site("marker_site").id]
    uv, _ = cams.project(site[None], frame.intrinsics, frame.extrinsics)
    err = np.hypot(cols.mean() - uv[0, 0], rows.mean() - uv[0, 1])
    assert err < 0.5, f"{camera}: mask centroid {err:.3f} px from the projected site"


@pytest.mark.parametrize("camera", ["front", "top", "front_right", "sensor"])
def test_depth_matches_ray_casts(world, renderer, camera):
    model, data = world
    frame = renderer.render(data, camera, segmentation=True, width=64, height=48)
    h, w = frame.depth.shape
    cid = model.camera(camera).id
    rays = np.concatenate((cams.pixel_grid(h, w).reshape(-1, 2), np.ones((h * w, 1))), axis=1)
    rays = rays @ np.linalg.inv(frame.intrinsics).T  # (HW, 3) camera frame, z = 1
    dirs = rays @ frame.extrinsics[:, :3]  # world directions
    norm = np.linalg.norm(dirs, axis=1)
    geomid = np.zeros(h * w, dtype=np.int32)
    dist = np.zeros(h * w)
    unit = (dirs / norm[:, None]).reshape(-1)
    mujoco.mj_multiRay(
        model, data, data.cam_xpos[cid], unit, None, 1, -1, geomid, dist, None, h * w, 1e6
    )
    hit = geomid.reshape(h, w) >= 0
    z_ray = (dist / norm).reshape(h, w)  # ray length -> depth along the optical axis
    ids = frame.geom_ids()
    interior = ~_edges(ids) & hit & frame.valid
    assert interior.sum() > 0.3 * h * w
    np.testing.assert_array_equal(ids[interior], geomid.reshape(h, w)[interior])
    err = np.abs(frame.depth[interior] - z_ray[interior])
    assert np.median(err) < 1e-3, f"median depth error {np.median(err) * 1e3:.3f} mm"
    assert np.percentile(err, 99) < 2e-3
    # Background agrees too, away from silhouettes.
    np.testing.assert_array_equal(frame.valid[~_edges(ids)], hit[~_edges(ids)])


@pytest.mark.parametrize("camera", ["top", "front", "left"])
def test_unprojected_table_is_the_table_plane(world, renderer, camera):
    model, data = world
    frame = renderer.render(data, camera, segmentation=True, width=64, height=64)
    table = (frame.geom_ids() == model.geom("table").id) & ~_edges(frame.geom_ids())
    assert table.sum() > 300
    pts = frame.point_map()[table]
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=2e-4)
    assert np.all(np.abs(pts[:, :2]) <= 0.6 + 1e-3)


def _place_wall_between(model, data, camera, point):
    cam = data.cam_xpos[model.camera(camera).id]
    data.mocap_pos[0] = (cam + point) / 2
    mujoco.mj_forward(model, data)


def test_tracks_occluded_by_a_wall(world, renderer):
    model, data = world
    points = rend.anchor_sites(model, ["mover_top", "marker_site"])
    views = ["front", "top", "back"]
    try:
        frames = renderer.render_views(data, views)
        tracks = rend.track_points(
            points.world(data),
            frames.intrinsics,
            frames.extrinsics,
            frames.depth,
            frames.valid,
            on_surface=False,
        )
        assert tracks.visible[:, 0].all(), "the box top is seen by every view before the wall"
        _place_wall_between(model, data, "front", points.world(data)[0])
        frames = renderer.render_views(data, views)
        tracks = rend.track_points(
            points.world(data),
            frames.intrinsics,
            frames.extrinsics,
            frames.depth,
            frames.valid,
            on_surface=False,
        )
        assert not tracks.visible[0, 0], "the wall hides the box top from the front camera"
        assert tracks.visible[1, 0]
        assert tracks.visible[2, 0]
        assert tracks.z.shape == (3, 2)
        assert tracks.uv.shape == (3, 2, 2)
    finally:
        data.mocap_pos[0] = (0, 3, 3)
        mujoco.mj_forward(model, data)


def test_tracks_follow_a_moving_body(world, renderer):
    model, data = world
    mover = model.body("mover").id
    frame = renderer.render(data, "front", segmentation=True, width=96, height=96)
    points, pix = rend.anchor_pixels(model, data, frame, bodies=[mover], max_points=40, seed=3)
    assert len(points) == 40
    assert pix.shape == (40, 2)
    assert np.all(points.body_ids == mover)
    before = points.world(data)
    qpos0 = data.qpos.copy()
    try:
        # Lift by 5 cm, shift and yaw by 30 degrees.
        yaw = np.deg2rad(30)
        data.qpos[:3] += (0.03, 0.02, 0.05)
        data.qpos[3:7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        mujoco.mj_forward(model, data)
        after = points.world(data)
        rot = cams.quat_to_mat(data.qpos[3:7])
        expected = (before - qpos0[:3]) @ rot.T + data.qpos[:3]
        np.testing.assert_allclose(after, expected, atol=1e-9)
        frames = renderer.render_views(
            data, ["front", "top", "front_left"], segmentation=True, width=96, height=96
        )
        tracks = rend.track_points(
            after, frames.intrinsics, frames.extrinsics, frames.depth, frames.valid
        )
        assert tracks.visible.sum() > 40
        box = model.geom("mover_box").id
        for v in range(3):
            vis = tracks.visible[v]
            cols = np.rint(tracks.uv[v, vis, 0]).astype(int)
            rows = np.rint(tracks.uv[v, vis, 1]).astype(int)
            on_box = frames[v].geom_ids()[rows, cols] == box
            assert on_box.mean() >= 0.9, (
                f"view {v}: {on_box.mean():.2f} of visible tracks on the box"
            )
    finally:
        data.qpos[:] = qpos0
        mujoco.mj_forward(model, data)


def test_segmentation_hides_sites_by_default(world, renderer):
    _, data = world
    frame = renderer.render(data, "top", segmentation=True, width=64, height=64)
    seg = frame.segmentation
    assert seg is not None
    assert seg.shape == (64, 64, 2)
    kinds = set(np.unique(seg[..., 1]).tolist())
    assert kinds <= {-1, int(mujoco.mjtObj.mjOBJ_GEOM)}


def test_renderer_arguments_and_lifecycle(world, no_gl):
    model, data = world
    try:
        r = rend.RGBDRenderer(model, 48, 32)
    except rend.GLUnavailableError as exc:
        no_gl(exc)
    with r:
        with pytest.raises(InvalidInputError, match="exceeds the renderer's offscreen buffer"):
            r.render(data, "front", width=4096, height=4096)
        with pytest.raises(InvalidInputError, match="no camera named"):
            r.render(data, "nope")
        with pytest.raises(InvalidInputError, match="no cameras"):
            r.render_views(data, [])
        mixed = cams.default_rig(policy_resolution=(32, 18))
        with pytest.raises(ShapeError, match="different resolutions"):
            r.render_views(data, mixed)
        assert r.render(data, 0).rgb.shape == (32, 48, 3)
    assert r.closed
    r.close()  # idempotent
    with pytest.raises(InvalidInputError, match="closed"):
        r.render(data, "front")


def test_no_egl_traceback_when_left_open_at_exit(no_gl):
    script = textwrap.dedent(
        f"""
        import mujoco
        from lifd.envs.render import RGBDRenderer
        model = mujoco.MjModel.from_xml_string({SCENE!r})
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        renderer = RGBDRenderer(model, 16, 16)
        renderer.render(data, 0)
        print("rendered")
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    if "GLUnavailableError" in out.stderr:
        no_gl(out.stderr.strip().splitlines()[-1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "rendered"
    assert "Traceback" not in out.stderr, out.stderr
    assert "EGLError" not in out.stderr, out.stderr


def test_linearize_depth_endpoints():
    z = rend.linearize_depth(np.array([0.0, 1.0]), 0.01, 50.0)
    np.testing.assert_allclose(z, [0.01, 50.0])
    mid = rend.linearize_depth((1 / 0.01 - 1 / 2.0) / (1 / 0.01 - 1 / 50.0), 0.01, 50.0)
    assert float(mid) == pytest.approx(2.0)


def test_anchor_errors(world):
    model, data = world
    with pytest.raises(InvalidInputError, match="no site named"):
        rend.anchor_sites(model, ["nope"])
    with pytest.raises(ShapeError):
        rend.anchor_points(data, np.zeros((2, 3)), [0])
    with pytest.raises(InvalidInputError, match="body ids"):
        rend.anchor_points(data, np.zeros((1, 3)), [99])
    with pytest.raises(ShapeError, match="depth"):
        rend.track_points(
            np.zeros((1, 3)),
            np.eye(3)[None],
            np.zeros((1, 3, 4)),
            np.zeros((2, 4, 4)),
            np.ones((2, 4, 4), bool),
        )


def test_mujoco_gl_set_after_mujoco_was_imported_is_honoured():
    # `lifd demo` sets MUJOCO_GL=egl after earlier code (or an earlier test) may have imported
    # mujoco with MUJOCO_GL unset, which binds mujoco.GLContext to GLFW; without a display that
    # GLFW context fails. The renderer must import the named backend itself.
    code = textwrap.dedent(
        """
        import os
        os.environ.pop("MUJOCO_GL", None)
        os.environ.pop("DISPLAY", None)
        os.environ.pop("WAYLAND_DISPLAY", None)
        import mujoco
        os.environ["MUJOCO_GL"] = "egl"
        from lifd.envs import render
        ctx = render._new_gl_context(8, 8)
        print(type(ctx).__module__)
        ctx.free()
        """
    )
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "mujoco.egl"


def test_missing_gl_fails_under_ci_and_skips_elsewhere(no_gl, monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        no_gl("no EGL")
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception, match="no EGL"):
        no_gl("no EGL")
