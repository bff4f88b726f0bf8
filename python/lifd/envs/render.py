"""Single-pass MuJoCo RGB-D rendering, segmentation, multi-view frames and point tracks.

:class:`RGBDRenderer` renders a camera with one ``mjr_render`` and reads colour and depth with
one ``mjr_readPixels``. It switches off what costs time or corrupts depth (we checked
both against ray casts and timings): multisampling (``model.vis.quality.offsamples = 0``: with MSAA
the single-pass depth read-back is wrong by ~2 mm and rendering is 2.3x slower), shadows,
reflections and the skybox, and it tessellates primitives coarser than MuJoCo's defaults
(`PRIMITIVE_SLICES`; the software rasteriser lights every vertex on the CPU). Depth comes back as
metric distance along the optical axis, linearised in float64 from the OpenGL depth buffer with
``znear = model.vis.map.znear * model.stat.extent`` and
``zfar = model.vis.map.zfar * model.stat.extent``; pixels at the far plane (nothing drawn) are
invalid (``valid`` False, depth 0). Cameras and conventions are those of
:mod:`lifd.envs.cameras` (OpenCV camera-from-world extrinsics, pixel-index intrinsics).

Point tracks: :class:`BodyPoints` anchors 3D points to bodies (from given world points, sites or
segmented depth pixels), :meth:`BodyPoints.world` re-poses them at a later step, and
:func:`track_points` projects them into every view with a depth-test visibility flag.

The OpenGL context: ``MUJOCO_GL`` chooses it when set (``egl`` headless, ``osmesa``, ``glfw``);
when unset on a Linux machine without a display the renderer tries EGL, then OSMesa. Call
:meth:`RGBDRenderer.close` (or use it as a context manager); renderers still open at interpreter
exit are closed by an ``atexit`` hook before EGL shuts down, so no EGL tracebacks are printed.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeAlias

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from lifd.envs.cameras import (
    CameraRig,
    MjData,
    MjModel,
    camera_id,
    check_resolution,
    data_extrinsics,
    model_intrinsics,
    project,
    unproject,
)
from lifd.errors import GLUnavailableError, InvalidInputError, ShapeError

__all__ = [
    "BodyPoints",
    "GLUnavailableError",
    "RGBDFrame",
    "RGBDRenderer",
    "Tracks",
    "ViewFrames",
    "anchor_pixels",
    "anchor_points",
    "anchor_sites",
    "linearize_depth",
    "track_points",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

_OBJ_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)

PRIMITIVE_SLICES = 12
"""Slices of rendered spheres, capsules and cylinders: a 12-gon strays at most
``r (1 - cos 15 deg)`` = 3.4 % of the radius from the true surface (0.9 mm on a 2.5 cm sphere)."""
PRIMITIVE_STACKS = 8
"""Stacks of rendered spheres and capsule caps."""

_MjrRect: TypeAlias = Any  # mujoco.MjrRect
_GLContext: TypeAlias = Any  # mujoco.GLContext (EGL, OSMesa or GLFW)


# --------------------------------------------------------------------------------------------
# GL context and clean shutdown.
# --------------------------------------------------------------------------------------------

_OPEN: weakref.WeakSet[RGBDRenderer] = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_all() -> None:
    for renderer in list(_OPEN):
        renderer.close()


_BACKEND_MODULES = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa", "glfw": "mujoco.glfw"}


def _new_gl_context(width: int, height: int) -> _GLContext:
    """A current OpenGL context from the backend MUJOCO_GL names, or a headless one."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    headless = sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )
    errors: list[str] = []
    if backend in _BACKEND_MODULES:
        # Import the named backend's module itself: `mujoco.GLContext` is bound when mujoco is
        # first imported, so a MUJOCO_GL set after that import (by a CLI, or by an earlier test
        # in the same process) would otherwise still get the backend chosen back then.
        module = _BACKEND_MODULES[backend]
        factories: list[tuple[str, Any]] = [
            (backend, lambda: __import__(module, fromlist=["GLContext"]).GLContext)
        ]
    elif backend or not headless:
        factories = [(backend or "default", lambda: mujoco.GLContext)]
    else:
        factories = [
            ("egl", lambda: __import__("mujoco.egl", fromlist=["GLContext"]).GLContext),
            ("osmesa", lambda: __import__("mujoco.osmesa", fromlist=["GLContext"]).GLContext),
        ]
    for name, factory in factories:
        try:
            ctx = factory()(width, height)
            ctx.make_current()
        except Exception as exc:  # each backend fails in its own way
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
            continue
        return ctx
    raise GLUnavailableError(
        "cannot create an OpenGL context for MuJoCo rendering ("
        + "; ".join(errors)
        + "). On a headless machine set MUJOCO_GL=egl (Mesa or NVIDIA EGL) or MUJOCO_GL=osmesa."
    )


# --------------------------------------------------------------------------------------------
# Frames.
# --------------------------------------------------------------------------------------------


def linearize_depth(raw: npt.ArrayLike, znear: float, zfar: float) -> FloatArray:
    """Metric depth along the optical axis from OpenGL depth-buffer values.

    A perspective projection stores ``d = (1/znear - 1/z) / (1/znear - 1/zfar)`` in ``[0, 1]``,
    so ``z = znear * zfar / (zfar - d * (zfar - znear))`` (computed in float64: float32 loses
    millimetres at metres of depth with MuJoCo's large ``zfar``).

    Args:
        raw: ``(...)`` depth-buffer values in ``[0, 1]`` (0 at ``znear``).
        znear: near-plane distance in metres.
        zfar: far-plane distance in metres.

    Returns:
        ``(...)`` depth in metres.
    """
    d = np.asarray(raw, dtype=np.float64)
    return znear * zfar / (zfar - d * (zfar - znear))


@dataclass(frozen=True)
class RGBDFrame:
    """One camera's image and ground truth.

    Attributes:
        camera: camera name (or ``"#<index>"`` for an unnamed camera).
        rgb: ``(H, W, 3)`` uint8, row 0 at the top.
        depth: ``(H, W)`` float32 metres along the optical axis, 0 where ``valid`` is False.
        valid: ``(H, W)`` bool, pixels that see a surface (not the far plane).
        intrinsics: ``(3, 3)`` ``K`` (pixel-index coordinates).
        extrinsics: ``(3, 4)`` camera-from-world ``[R | t]``.
        segmentation: ``(H, W, 2)`` int32 ``[object id, mjtObj type]`` (geoms: ``mjOBJ_GEOM`` and
            the geom id; sites when shown: ``mjOBJ_SITE``), ``-1`` for background; ``None``
            unless asked for.
    """

    camera: str
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]
    valid: BoolArray
    intrinsics: FloatArray
    extrinsics: FloatArray
    segmentation: npt.NDArray[np.int32] | None = None

    def point_map(self) -> npt.NDArray[np.float32]:
        """``(H, W, 3)`` float32 world point of every pixel, 0 where not ``valid``."""
        pts = unproject(self.depth, self.intrinsics, self.extrinsics)
        return np.where(self.valid[..., None], pts, 0.0).astype(np.float32)

    def geom_ids(self) -> npt.NDArray[np.int32]:
        """``(H, W)`` int32 geom id of every pixel, -1 where no geom is seen.

        Raises:
            InvalidInputError: The frame was rendered without segmentation.
        """
        if self.segmentation is None:
            raise InvalidInputError("this frame has no segmentation; render with segmentation=True")
        seg = self.segmentation
        return np.where(seg[..., 1] == _OBJ_GEOM, seg[..., 0], -1).astype(np.int32)


@dataclass(frozen=True)
class ViewFrames:
    """Several cameras rendered from the same simulation state.

    Attributes:
        names: ``V`` camera names, in render order.
        rgb: ``(V, H, W, 3)`` uint8.
        depth: ``(V, H, W)`` float32 metres along each optical axis, 0 where invalid.
        valid: ``(V, H, W)`` bool.
        intrinsics: ``(V, 3, 3)``.
        extrinsics: ``(V, 3, 4)`` camera-from-world.
        segmentation: ``(V, H, W, 2)`` int32 or ``None`` (see :class:`RGBDFrame`).
    """

    names: tuple[str, ...]
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]
    valid: BoolArray
    intrinsics: FloatArray
    extrinsics: FloatArray
    segmentation: npt.NDArray[np.int32] | None = None

    def __len__(self) -> int:
        """Number of views V."""
        return len(self.names)

    def __getitem__(self, index: int) -> RGBDFrame:
        """View ``index`` as an :class:`RGBDFrame`."""
        seg = None if self.segmentation is None else self.segmentation[index]
        return RGBDFrame(
            self.names[index],
            self.rgb[index],
            self.depth[index],
            self.valid[index],
            self.intrinsics[index],
            self.extrinsics[index],
            seg,
        )

    def point_maps(self) -> npt.NDArray[np.float32]:
        """``(V, H, W, 3)`` float32 world points, 0 where not ``valid``."""
        pts = unproject(self.depth, self.intrinsics, self.extrinsics)
        return np.where(self.valid[..., None], pts, 0.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The renderer.
# --------------------------------------------------------------------------------------------


class RGBDRenderer:
    """Offscreen single-pass RGB-D renderer for one ``mujoco.MjModel``.

    Creating it **changes the model's visual settings**: ``vis.quality.offsamples = 0`` (no MSAA),
    primitives tessellated with at most `PRIMITIVE_SLICES` slices and `PRIMITIVE_STACKS` stacks and
    one quad per box face (``numquads = 1``), and the offscreen buffer grows to at least
    ``width x height``. Shadows, reflections and the
    skybox are switched off in its own scene. Sites are hidden unless ``show_sites``.

    Example::

        with RGBDRenderer(model, 224, 224) as renderer:
            frames = renderer.render_views(data, rig.names)  # (V, H, W, 3), (V, H, W), ...

    Args:
        model: the compiled ``mujoco.MjModel``.
        width: default image width in pixels (also the minimum buffer width).
        height: default image height in pixels.
        max_geom: capacity of the abstract scene.
        show_sites: draw sites (site groups 0-2, MuJoCo's default) in images and segmentation.

    Raises:
        GLUnavailableError: No OpenGL context can be created.
        InvalidInputError: A non-positive resolution.
    """

    def __init__(
        self,
        model: MjModel,
        width: int = 224,
        height: int = 224,
        *,
        max_geom: int = 10_000,
        show_sites: bool = False,
    ) -> None:
        global _ATEXIT_REGISTERED
        self._ctx: _GLContext = None
        self._con: Any = None
        w, h = check_resolution(width, height)
        self.model = model
        self.width, self.height = w, h
        quality = model.vis.quality
        quality.offsamples = 0
        # Coarser tessellation of primitives (MuJoCo's defaults: 28 slices, 16 stacks, 4 quads
        # per box face side): llvmpipe transforms and lights every vertex on the CPU.
        quality.numslices = min(int(quality.numslices), PRIMITIVE_SLICES)
        quality.numstacks = min(int(quality.numstacks), PRIMITIVE_STACKS)
        quality.numquads = 1
        glob = model.vis.global_
        glob.offwidth = max(int(glob.offwidth), w)
        glob.offheight = max(int(glob.offheight), h)
        self._buffer = (int(glob.offwidth), int(glob.offheight))
        self._ctx = _new_gl_context(*self._buffer)
        if not _ATEXIT_REGISTERED:
            # Registered after the first context exists, hence after the EGL module's own atexit
            # terminate: atexit runs last-in first-out, so renderers close while EGL still works.
            atexit.register(_close_all)
            _ATEXIT_REGISTERED = True
        _OPEN.add(self)
        try:
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except Exception:
            self.close()
            raise
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
            self._scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self._option = mujoco.MjvOption()
        if not show_sites:
            self._option.sitegroup[:] = 0
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        extent = float(model.stat.extent)
        self.znear = float(model.vis.map.znear) * extent
        self.zfar = float(model.vis.map.zfar) * extent

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._ctx is None

    def close(self) -> None:
        """Free the MuJoCo render context and the OpenGL context (idempotent)."""
        if self._ctx is None:
            return
        try:
            self._ctx.make_current()
            if self._con is not None:
                self._con.free()
        finally:
            self._con = None
            self._ctx.free()
            self._ctx = None
            _OPEN.discard(self)

    def __enter__(self) -> RGBDRenderer:
        """Use as a context manager; :meth:`close` on exit."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the renderer."""
        self.close()

    def __del__(self) -> None:
        """Best-effort close when garbage collected (prefer :meth:`close`)."""
        with contextlib.suppress(Exception):  # nothing useful to do during finalisation
            self.close()

    # -- rendering ------------------------------------------------------------------------

    def _size(self, width: int | None, height: int | None) -> tuple[int, int]:
        w, h = check_resolution(width or self.width, height or self.height)
        if w > self._buffer[0] or h > self._buffer[1]:
            raise InvalidInputError(
                f"{w}x{h} exceeds the renderer's offscreen buffer {self._buffer[0]}x"
                f"{self._buffer[1]}; create the renderer with width/height at least that large"
            )
        return w, h

    def _ready(self) -> None:
        if self._ctx is None:
            raise InvalidInputError("the renderer is closed")
        self._ctx.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)

    def _draw(self, cam_id: int, data: MjData, rect: _MjrRect) -> None:
        self._camera.fixedcamid = cam_id
        # A full scene update per view: mjv_updateCamera alone would leave the headlight (and
        # camera-dependent geom sorting) of the previous view.
        mujoco.mjv_updateScene(
            self.model,
            data,
            self._option,
            None,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        mujoco.mjr_render(rect, self._scene, self._con)

    def _read_rgbd(
        self, rect: _MjrRect, w: int, h: int
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], BoolArray]:
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        raw = np.empty((h, w), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, raw, rect, self._con)
        raw = raw[::-1]  # OpenGL rows start at the bottom
        if int(self._con.readDepthMap) == int(mujoco.mjtDepthMap.mjDEPTH_ZEROFAR):
            raw = 1.0 - raw
        valid = raw < 1.0
        depth = np.where(valid, linearize_depth(raw, self.znear, self.zfar), 0.0)
        return np.ascontiguousarray(rgb[::-1]), depth.astype(np.float32), valid

    def _read_segmentation(self, rect: _MjrRect, w: int, h: int) -> npt.NDArray[np.int32]:
        scene = self._scene
        flags = (mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR)
        for f in flags:
            scene.flags[f] = 1
        try:
            mujoco.mjr_render(rect, scene, self._con)
        finally:
            for f in flags:
                scene.flags[f] = 0
        ids = np.empty((h, w, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(ids, None, rect, self._con)
        ids32 = ids[::-1].astype(np.int32)
        code = ids32[..., 0] | (ids32[..., 1] << 8) | (ids32[..., 2] << 16)  # segid + 1, 0 = none
        # Lookup from segid + 1 to (object id, object type); row 0 is the background.
        lut = np.full((scene.ngeom + 2, 2), -1, dtype=np.int32)
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if 0 <= geom.segid <= scene.ngeom:
                lut[geom.segid + 1] = (geom.objid, geom.objtype)
        out: npt.NDArray[np.int32] = lut[np.clip(code, 0, scene.ngeom + 1)]
        return out

    def render(
        self,
        data: MjData,
        camera: int | str,
        *,
        segmentation: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> RGBDFrame:
        """Render one camera of the current state.

        Args:
            data: ``mujoco.MjData`` of this model after ``mj_forward``/``mj_step``.
            camera: camera name or index.
            segmentation: also render the object-id pass (one extra render).
            width: image width (default: the renderer's).
            height: image height (default: the renderer's).

        Returns:
            The frame with its camera's intrinsics and extrinsics.
        """
        frames = self.render_views(
            data, [camera], segmentation=segmentation, width=width, height=height
        )
        return frames[0]

    def render_views(
        self,
        data: MjData,
        cameras: Sequence[int | str] | CameraRig,
        *,
        segmentation: bool = False,
        width: int | None = None,
        height: int | None = None,
    ) -> ViewFrames:
        """Render several cameras of the same state into stacked arrays.

        Args:
            data: ``mujoco.MjData`` after ``mj_forward``/``mj_step``.
            cameras: camera names/indices, or a :class:`CameraRig` whose cameras the model has
                (then the rig's resolution is used unless ``width``/``height`` are given; it must
                be the same for every camera).
            segmentation: also render the object-id pass of every view.
            width: image width (default: the rig's, else the renderer's).
            height: image height.

        Returns:
            :class:`ViewFrames` with ``(V, H, W, ...)`` arrays.

        Raises:
            InvalidInputError: An unknown camera, an empty camera list or a size over the buffer.
            ShapeError: A rig whose cameras do not share one resolution.
        """
        if isinstance(cameras, CameraRig):
            sizes = {cam.resolution for cam in cameras}
            if width is None and height is None:
                if len(sizes) != 1:
                    raise ShapeError(
                        f"the rig's cameras have different resolutions {sorted(sizes)}; render "
                        "them in groups of one resolution (e.g. the policy view alone)"
                    )
                width, height = sizes.pop()
            names: Sequence[int | str] = cameras.names
        else:
            names = list(cameras)
        if not names:
            raise InvalidInputError("no cameras to render")
        w, h = self._size(width, height)
        ids = [camera_id(self.model, c) for c in names]
        self._ready()
        rect = mujoco.MjrRect(0, 0, w, h)
        v = len(ids)
        rgb = np.empty((v, h, w, 3), dtype=np.uint8)
        depth = np.empty((v, h, w), dtype=np.float32)
        valid = np.empty((v, h, w), dtype=bool)
        seg = np.empty((v, h, w, 2), dtype=np.int32) if segmentation else None
        for k, cid in enumerate(ids):
            self._draw(cid, data, rect)
            rgb[k], depth[k], valid[k] = self._read_rgbd(rect, w, h)
            if seg is not None:
                seg[k] = self._read_segmentation(rect, w, h)
        intrinsics = np.stack([model_intrinsics(self.model, cid, w, h) for cid in ids])
        extrinsics = data_extrinsics(data, ids)
        labels = tuple(self.model.camera(cid).name or f"#{cid}" for cid in ids)
        return ViewFrames(labels, rgb, depth, valid, intrinsics, extrinsics, seg)


# --------------------------------------------------------------------------------------------
# Point tracks.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BodyPoints:
    """3D points fixed to bodies, so they can be re-posed at any later step.

    Attributes:
        body_ids: ``(N,)`` int64 body index of each point (0 = the world: static points).
        local: ``(N, 3)`` float64 position in the body's frame (``data.xpos``/``xmat``).
    """

    body_ids: IntArray
    local: FloatArray

    def __post_init__(self) -> None:
        """Check the shapes."""
        if self.body_ids.ndim != 1 or self.local.shape != (self.body_ids.shape[0], 3):
            raise ShapeError(
                f"body_ids (N,) and local (N, 3) must match, got {self.body_ids.shape} and "
                f"{self.local.shape}"
            )

    def __len__(self) -> int:
        """Number of points N."""
        return int(self.body_ids.shape[0])

    def world(self, data: MjData) -> FloatArray:
        """``(N, 3)`` world positions at the state of ``data`` (after ``mj_forward``)."""
        pos = np.asarray(data.xpos)[self.body_ids]  # (N, 3)
        rot = np.asarray(data.xmat)[self.body_ids].reshape(-1, 3, 3)  # (N, 3, 3)
        return pos + (rot @ self.local[..., None])[..., 0]

    def concat(self, other: BodyPoints) -> BodyPoints:
        """These points followed by ``other``'s."""
        return BodyPoints(
            np.concatenate((self.body_ids, other.body_ids)),
            np.concatenate((self.local, other.local)),
        )


def anchor_points(data: MjData, points_world: npt.ArrayLike, body_ids: npt.ArrayLike) -> BodyPoints:
    """Attach world points to bodies at the current state.

    Args:
        data: ``mujoco.MjData`` (after ``mj_forward``/``mj_step``).
        points_world: ``(N, 3)`` world points.
        body_ids: ``(N,)`` body index of each point.

    Returns:
        The anchored points.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    bodies = np.asarray(body_ids, dtype=np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or bodies.shape != (pts.shape[0],):
        raise ShapeError(
            f"points_world (N, 3) and body_ids (N,) must match, got {pts.shape} and {bodies.shape}"
        )
    nbody = int(np.asarray(data.xpos).shape[0])
    if bodies.size and (bodies.min() < 0 or bodies.max() >= nbody):
        raise InvalidInputError(f"body ids must be in [0, {nbody}), got {np.unique(bodies)}")
    pos = np.asarray(data.xpos)[bodies]
    rot = np.asarray(data.xmat)[bodies].reshape(-1, 3, 3)
    local = (np.swapaxes(rot, -1, -2) @ (pts - pos)[..., None])[..., 0]
    return BodyPoints(bodies, local)


def anchor_sites(model: MjModel, sites: Sequence[int | str]) -> BodyPoints:
    """Points at model sites, attached to the sites' bodies (no simulation state needed).

    Args:
        model: ``mujoco.MjModel``.
        sites: site names or indices.

    Returns:
        One point per site.
    """
    ids = []
    for s in sites:
        if isinstance(s, str):
            try:
                ids.append(int(model.site(s).id))
            except KeyError:
                raise InvalidInputError(f"no site named {s!r} in the model") from None
        elif not 0 <= int(s) < int(model.nsite):
            raise InvalidInputError(f"site index {s} out of range (model has {model.nsite})")
        else:
            ids.append(int(s))
    idx = np.asarray(ids, dtype=np.int64)
    return BodyPoints(
        np.asarray(model.site_bodyid, dtype=np.int64)[idx],
        np.asarray(model.site_pos, dtype=np.float64)[idx].reshape(-1, 3),
    )


def anchor_pixels(
    model: MjModel,
    data: MjData,
    frame: RGBDFrame,
    *,
    pixels: npt.ArrayLike | None = None,
    bodies: Sequence[int] | None = None,
    max_points: int | None = None,
    seed: int | np.random.Generator = 0,
) -> tuple[BodyPoints, IntArray]:
    """Anchor the surface points seen by a segmented frame to the bodies they belong to.

    Each chosen pixel is unprojected with its depth and attached to the body of the geom it
    shows (``model.geom_bodyid``).

    Args:
        model: ``mujoco.MjModel``.
        data: ``mujoco.MjData`` at the state the frame was rendered from.
        frame: an :class:`RGBDFrame` rendered with ``segmentation=True``.
        pixels: ``(N, 2)`` integer ``(u, v)`` pixels to use; default: every valid geom pixel.
            Pixels that see no geom are dropped.
        bodies: keep only pixels of these bodies (e.g. the objects, or the robot's links).
        max_points: sample at most this many of the candidate pixels (without replacement).
        seed: seed or generator of that sample.

    Returns:
        ``(points, pixels)``: the anchored points and the ``(N, 2)`` int64 ``(u, v)`` they came
        from.
    """
    geom = frame.geom_ids()  # (H, W)
    h, w = geom.shape
    if pixels is None:
        vv, uu = np.nonzero((geom >= 0) & frame.valid)
        uv = np.stack((uu, vv), axis=-1).astype(np.int64)
    else:
        uv = np.asarray(pixels, dtype=np.int64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ShapeError(f"pixels must have shape (N, 2), got {uv.shape}")
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if not np.all(inside):
            raise InvalidInputError(f"pixels must lie inside the {w}x{h} image")
        keep = (geom[uv[:, 1], uv[:, 0]] >= 0) & frame.valid[uv[:, 1], uv[:, 0]]
        uv = uv[keep]
    body_of = np.asarray(model.geom_bodyid, dtype=np.int64)[geom[uv[:, 1], uv[:, 0]]]
    if bodies is not None:
        keep = np.isin(body_of, np.asarray(bodies, dtype=np.int64))
        uv, body_of = uv[keep], body_of[keep]
    if max_points is not None and len(uv) > max_points:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        pick = np.sort(rng.choice(len(uv), size=max_points, replace=False))
        uv, body_of = uv[pick], body_of[pick]
    # Unproject only the chosen pixels: a (1, N) "image" through the same camera.
    z = frame.depth[uv[:, 1], uv[:, 0]].astype(np.float64)
    k_inv = np.linalg.inv(frame.intrinsics)
    rays = np.concatenate((uv.astype(np.float64), np.ones((len(uv), 1))), axis=1) @ k_inv.T
    cam = rays * z[:, None]
    rot, trans = frame.extrinsics[:, :3], frame.extrinsics[:, 3]
    world = (cam - trans) @ rot  # rows: R^T (x - t)
    return anchor_points(data, world, body_of), uv


@dataclass(frozen=True)
class Tracks:
    """Points projected into several views.

    Attributes:
        uv: ``(V, N, 2)`` float64 ``(u, v)`` pixel-index coordinates (NaN behind a camera); the
            Look encoder's continuous coordinates are ``uv + 0.5``.
        z: ``(V, N)`` depth of each point along each optical axis.
        visible: ``(V, N)`` bool: in front of the camera, inside the image and not occluded.
    """

    uv: FloatArray
    z: FloatArray
    visible: BoolArray


def track_points(
    points_world: npt.ArrayLike,
    intrinsics: npt.ArrayLike,
    extrinsics: npt.ArrayLike,
    depth: npt.ArrayLike,
    valid: npt.ArrayLike,
    *,
    atol: float = 0.005,
    rtol: float = 0.01,
    on_surface: bool = True,
) -> Tracks:
    """Project points into views and test their visibility against the rendered depth.

    A point is visible in a view when it is in front of the camera, projects inside the image
    (``-0.5 <= u < W - 0.5``, same for v) and passes the depth test at its nearest pixel, with
    ``tol = atol + rtol * z``:

    - ``on_surface=True`` (points on rendered surfaces: anchored pixels, surface sites): the
      pixel must see the point's own surface, ``|depth - z| <= tol``. This also rejects
      back-facing points and points whose nearest pixel is already past a silhouette (it sees the
      background or something behind), at the cost of calling some points right at a silhouette
      hidden.
    - ``on_surface=False`` (points in free space or inside a geom, e.g. a site at a sphere's
      centre): only "not behind what the pixel sees", ``z <= depth + tol``, or the pixel sees
      nothing.

    The tolerance absorbs the nearest-pixel sampling of slanted surfaces (half a pixel at
    ``z = 1 m`` and 224 px is about 2 mm on a surface facing the camera).

    Args:
        points_world: ``(N, 3)`` world points (e.g. :meth:`BodyPoints.world`).
        intrinsics: ``(V, 3, 3)``.
        extrinsics: ``(V, 3, 4)`` camera-from-world.
        depth: ``(V, H, W)`` metric depth of the same step.
        valid: ``(V, H, W)`` bool.
        atol: absolute depth tolerance, metres.
        rtol: tolerance relative to the point's depth.
        on_surface: the two-sided surface test (default) or the one-sided free-point test.

    Returns:
        :class:`Tracks` with ``(V, N, ...)`` arrays.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    k = np.asarray(intrinsics, dtype=np.float64)
    e = np.asarray(extrinsics, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"points_world must have shape (N, 3), got {pts.shape}")
    if d.ndim != 3 or ok.shape != d.shape or k.shape != (d.shape[0], 3, 3):
        raise ShapeError(
            f"depth (V, H, W), valid (V, H, W) and intrinsics (V, 3, 3) must match, got {d.shape}, "
            f"{ok.shape}, {k.shape}"
        )
    if e.shape != (d.shape[0], 3, 4):
        raise ShapeError(f"extrinsics must have shape ({d.shape[0]}, 3, 4), got {e.shape}")
    if atol < 0 or rtol < 0:
        raise InvalidInputError(f"atol and rtol must be non-negative, got {atol}, {rtol}")
    uv, z = project(pts, k, e)  # (V, N, 2), (V, N)
    _, h, w = d.shape
    finite = np.asarray(np.isfinite(uv).all(axis=-1), dtype=bool)  # (V, N)
    safe = np.where(finite[..., None], uv, -1.0)
    col = np.floor(safe[..., 0] + 0.5).astype(np.int64)
    row = np.floor(safe[..., 1] + 0.5).astype(np.int64)
    inside = finite & (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    views = np.arange(d.shape[0])[:, None]
    cc, rr = np.clip(col, 0, w - 1), np.clip(row, 0, h - 1)
    surface = d[views, rr, cc]  # (V, N)
    sees = np.asarray(ok[views, rr, cc], dtype=bool)  # (V, N)
    tol = atol + rtol * z
    if on_surface:
        visible = inside & sees & (np.abs(z - surface) <= tol)
    else:
        visible = inside & (~sees | (z <= surface + tol))
    return Tracks(uv, z, visible)
