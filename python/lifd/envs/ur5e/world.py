"""The compiled scene of one UR5e task family: building, episode variations, success tests.

`TaskWorld` compiles its family's scene once (the procedural UR5e of `lifd.envs.ur5e.model`, the
task objects, a fill light, `lifd.envs.ur5e.tasks.MAX_DISTRACTORS` distractor slots and the
seven-camera rig of `lifd.envs.cameras`), then each `TaskWorld.reset` draws a
`lifd.envs.ur5e.tasks.Variation` (`lifd.envs.ur5e.sampling`) and writes it into the compiled
model (geometry sizes, masses, colours, lights, camera pose, the bowl's or container's pose) and
the data (object poses), so that every episode of a family has the same bodies, joints and array
sizes. Unused distractor slots stand on the floor far outside every camera's view, on one
invisible sphere each; the occluder type not in use has its geometry switched off and hidden.

The success tests are those of `lifd.envs.ur5e.tasks`; `TaskWorld.evaluate` updates them once
per control step (SA keeps its stage from step to step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from lifd.envs.cameras import CameraRig, default_rig
from lifd.envs.ur5e.model import (
    GRIPPER_MAX_WIDTH,
    UR5eConfig,
    build_model,
    make_spec,
    reset_home,
    step_computed_torque,
)
from lifd.envs.ur5e.sampling import sample_variation
from lifd.envs.ur5e.tasks import (
    BLOCK_HALF,
    BLOCK_MASS,
    BOWL_FLOOR,
    BOWL_INNER_R,
    BOWL_SEGMENTS,
    BOWL_WALL,
    CLOTH_INNER,
    CLOTH_WALL,
    CONTAINER_FLOOR,
    CONTAINER_INNER,
    CONTAINER_WALL,
    CUP_INNER_R,
    CUP_SEGMENTS,
    CUP_WALL,
    MAX_DISTRACTORS,
    OCCLUDER_HEIGHT,
    REST_TOLERANCE,
    STILL_SPEED,
    TABLE_Z,
    TARGET_HALF,
    WORK_CENTER,
    DistractorSpec,
    Family,
    HTRVariation,
    Lighting,
    LRVariation,
    OMVariation,
    SAVariation,
    SceneConfig,
    TaskStatus,
    TaskVariation,
    TaskVariationT,
    Variation,
    quat_yaw,
    resolve_family,
    yaw_quat,
)
from lifd.errors import ConfigError

__all__ = ["TaskWorld"]

FloatArray = npt.NDArray[np.float64]

FRONT_RADIUS = 0.55
FRONT_ELEVATION = 0.5
"""Where the policy camera stands from the workspace centre [m]: horizontally toward -y, and
above the table (0.74 m away, looking 42 degrees down). The six other views stand on a 1 m ring
0.6 m up."""

_PINK = (0.95, 0.42, 0.66, 1.0)
_GREEN = (0.16, 0.68, 0.24, 1.0)
_RED = (0.82, 0.12, 0.1, 1.0)
_BOWL_RGBA = (0.9, 0.88, 0.82, 1.0)
_CONTAINER_RGBA = (0.3, 0.45, 0.65, 1.0)
_CUP_RGBA = (0.85, 0.82, 0.75, 1.0)
_CLOTH_RGBA = (0.55, 0.35, 0.6, 1.0)
_PARK_Z = 0.0  # parked objects lie on the floor
_PARK_XY = ((2.2, 2.0), (2.5, 2.0), (2.8, 2.0))
_HIDDEN_GROUP = 3  # geom group not drawn by default: geometry of the occluder type not in use
_SOFT_SOLREF = (0.03, 1.0)  # the cloth-like cover gives like a stuffed fabric


# --------------------------------------------------------------------------------------------
# Scene building (compile time).
# --------------------------------------------------------------------------------------------


def _add_block(spec: mujoco.MjSpec, name: str, half: float, rgba: Sequence[float]) -> None:
    body = spec.worldbody.add_body(name=name, pos=[0.0, 0.0, TABLE_Z + half])
    body.add_freejoint(name=name)
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[half, half, half],
        rgba=list(rgba),
        mass=BLOCK_MASS,
        friction=[1.0, 0.005, 0.0001],
        condim=4,
    )


def _add_ring(
    body: mujoco.MjsBody,
    prefix: str,
    n: int,
    inner_r: float,
    wall: float,
    height: float,
    rgba: Sequence[float],
    z0: float = 0.0,
    **geom: object,
) -> None:
    """Add ``n`` box segments whose inner faces form a regular polygon of apothem ``inner_r``."""
    half_len = (inner_r + wall) * math.tan(math.pi / n)
    for k in range(n):
        ang = 2 * math.pi * k / n
        r = inner_r + wall / 2
        body.add_geom(
            name=f"{prefix}_{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[r * math.cos(ang), r * math.sin(ang), z0 + height / 2],
            quat=list(yaw_quat(ang + math.pi / 2)),
            size=[half_len, wall / 2, height / 2],
            rgba=list(rgba),
            **geom,
        )


def _build_om(spec: mujoco.MjSpec) -> None:
    _add_block(spec, "pink_block", BLOCK_HALF, _PINK)
    bowl = spec.worldbody.add_body(name="bowl", pos=[WORK_CENTER[0], 0.0, TABLE_Z], mocap=True)
    bowl.add_geom(
        name="bowl_floor",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[BOWL_INNER_R + BOWL_WALL, BOWL_FLOOR / 2, 0.0],
        pos=[0.0, 0.0, BOWL_FLOOR / 2],
        rgba=list(_BOWL_RGBA),
    )
    _add_ring(bowl, "bowl_wall", BOWL_SEGMENTS, BOWL_INNER_R, BOWL_WALL, 0.04, _BOWL_RGBA)


def _build_sa(spec: mujoco.MjSpec) -> None:
    _add_block(spec, "green_block", BLOCK_HALF, _GREEN)
    _add_block(spec, "pink_block", BLOCK_HALF, _PINK)
    box = spec.worldbody.add_body(name="container", pos=[WORK_CENTER[0], 0.0, TABLE_Z], mocap=True)
    ix, iy = CONTAINER_INNER
    t = CONTAINER_WALL
    box.add_geom(
        name="container_floor",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[ix + t, iy + t, CONTAINER_FLOOR / 2],
        pos=[0.0, 0.0, CONTAINER_FLOOR / 2],
        rgba=list(_CONTAINER_RGBA),
    )
    for name, pos, size in _container_walls(0.04):
        box.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=pos,
            size=size,
            rgba=list(_CONTAINER_RGBA),
        )


def _container_walls(depth: float) -> list[tuple[str, list[float], list[float]]]:
    """(name, pos, half size) of the four walls for a wall height ``depth``."""
    ix, iy = CONTAINER_INNER
    t = CONTAINER_WALL
    z = depth / 2
    return [
        ("container_wall_px", [ix + t / 2, 0.0, z], [t / 2, iy + t, z]),
        ("container_wall_nx", [-ix - t / 2, 0.0, z], [t / 2, iy + t, z]),
        ("container_wall_py", [0.0, iy + t / 2, z], [ix, t / 2, z]),
        ("container_wall_ny", [0.0, -iy - t / 2, z], [ix, t / 2, z]),
    ]


def _build_htr(spec: mujoco.MjSpec) -> None:
    _add_block(spec, "green_block", TARGET_HALF, _GREEN)
    occ = spec.worldbody.add_body(name="occluder", pos=[WORK_CENTER[0], 0.0, TABLE_Z])
    occ.add_freejoint(name="occluder")
    h = OCCLUDER_HEIGHT
    top = 0.004
    # The cup: a ring of 12 segments under a disc. Masses are rewritten per episode.
    occ.add_geom(
        name="cup_top",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[CUP_INNER_R + CUP_WALL, top / 2, 0.0],
        pos=[0.0, 0.0, h - top / 2],
        rgba=list(_CUP_RGBA),
        mass=0.02,
    )
    _add_ring(
        occ,
        "cup_wall",
        CUP_SEGMENTS,
        CUP_INNER_R,
        CUP_WALL,
        h - top,
        _CUP_RGBA,
        mass=0.01,
        friction=[1.0, 0.005, 0.0001],
    )
    # The cloth-like cover: a square box shell with soft contacts.
    ci, cw = CLOTH_INNER, CLOTH_WALL
    soft = {"solref": list(_SOFT_SOLREF), "rgba": list(_CLOTH_RGBA), "mass": 0.01}
    occ.add_geom(
        name="cloth_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[ci + cw, ci + cw, top / 2],
        pos=[0.0, 0.0, h - top / 2],
        **soft,
    )
    wall_z = (h - top) / 2
    for name, pos, size in (
        ("cloth_wall_px", [ci + cw / 2, 0.0, wall_z], [cw / 2, ci + cw, wall_z]),
        ("cloth_wall_nx", [-ci - cw / 2, 0.0, wall_z], [cw / 2, ci + cw, wall_z]),
        ("cloth_wall_py", [0.0, ci + cw / 2, wall_z], [ci, cw / 2, wall_z]),
        ("cloth_wall_ny", [0.0, -ci - cw / 2, wall_z], [ci, cw / 2, wall_z]),
    ):
        occ.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=size, **soft)


def _build_lr(spec: mujoco.MjSpec) -> None:
    _add_block(spec, "green_block", BLOCK_HALF, _GREEN)
    _add_block(spec, "red_block", BLOCK_HALF, _RED)


def _build_distractors(spec: mujoco.MjSpec) -> None:
    for i in range(MAX_DISTRACTORS):
        body = spec.worldbody.add_body(name=f"distractor_{i}", pos=[*_PARK_XY[i], 0.05])
        body.add_freejoint(name=f"distractor_{i}")
        common = {"rgba": [0.5, 0.5, 0.5, 1.0], "mass": 0.1, "condim": 3}
        body.add_geom(
            name=f"distractor_{i}_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02] * 3, **common
        )
        body.add_geom(
            name=f"distractor_{i}_cylinder",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.02, 0.02, 0.0],
            **common,
        )
        # A parked slot stands on the floor on one invisible sphere: one contact instead of four.
        body.add_geom(
            name=f"distractor_{i}_park",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.02, 0.0, 0.0],
            group=_HIDDEN_GROUP,
            **common,
        )


_BUILDERS = {"OM": _build_om, "SA": _build_sa, "HTR": _build_htr, "LR": _build_lr}
_TASK_BODIES: dict[Family, tuple[str, ...]] = {
    "OM": ("pink_block",),
    "SA": ("green_block", "pink_block"),
    "HTR": ("green_block", "occluder"),
    "LR": ("green_block", "red_block"),
}


# --------------------------------------------------------------------------------------------
# The world.
# --------------------------------------------------------------------------------------------


class TaskWorld:
    """One family's compiled scene, its episode variations and its success test.

    Args:
        family: a task name (see `resolve_family`).
        config: variation ranges and camera resolutions; None uses the defaults.

    Attributes:
        family: the family code.
        config: the scene config.
        model: the compiled ``mujoco.MjModel`` (its sizes, colours and lights change per
            episode).
        data: its ``mujoco.MjData``.
        handles: the arm's `UR5eHandles`.
        rig: the nominal seven-camera rig (``front`` is the policy camera).
        variation: the current episode's variation (None before the first reset).

    Raises:
        ConfigError: An unknown family.
    """

    def __init__(self, family: str, config: SceneConfig | None = None) -> None:
        self.family: Family = resolve_family(family)
        self.config = config or SceneConfig()
        spec = make_spec(UR5eConfig())
        spec.worldbody.add_light(
            name="fill_light",
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
            pos=[-0.5, 0.5, 3.0],
            dir=[0.2, -0.2, -1.0],
            diffuse=[0.15, 0.15, 0.15],
            castshadow=False,
        )
        _BUILDERS[self.family](spec)
        _build_distractors(spec)
        self.rig: CameraRig = default_rig(
            (WORK_CENTER[0], WORK_CENTER[1], TABLE_Z),
            radius=1.0,
            elevation=0.6,
            top_height=1.2,
            resolution=self.config.view_size,
            policy_camera="d435i",
            policy_resolution=self.config.image_size,
            front_radius=FRONT_RADIUS,
            front_elevation=FRONT_ELEVATION,
        )
        self.rig.add_to_spec(spec)
        self.model, self.handles = build_model(spec=spec)
        head = self.model.vis.headlight  # a dim headlight only tops up the scene lights
        head.ambient[:] = 0.05
        head.diffuse[:] = 0.25
        head.specular[:] = 0.05
        self.data = mujoco.MjData(self.model)
        self.variation: Variation | None = None
        self._status = TaskStatus(False, False, 0, 1)
        self._sa_stage = 0
        self._occluder_start = np.zeros(2)
        self._nominal_mass = self.model.body_mass.copy()
        self._nominal_inertia = self.model.body_inertia.copy()
        self._pad_bodies = {int(self.model.geom_bodyid[g]) for g in self.handles.pad_geom_ids}
        self._pads = tuple(int(g) for g in self.handles.pad_geom_ids)

    # -- names and state ---------------------------------------------------------------------

    @property
    def task_bodies(self) -> tuple[str, ...]:
        """Names of the family's movable task objects."""
        return _TASK_BODIES[self.family]

    def body_id(self, name: str) -> int:
        """Id of a body by name."""
        return int(self.model.body(name).id)

    def geom_id(self, name: str) -> int:
        """Id of a geom by name."""
        return int(self.model.geom(name).id)

    def pose(self, name: str) -> tuple[FloatArray, FloatArray]:
        """World pose of a body.

        Returns:
            (3,) position [m] and (4,) ``[w, x, y, z]`` quaternion (copies).
        """
        b = self.body_id(name)
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def velocity(self, name: str) -> FloatArray:
        """(3,) linear velocity of a free body's origin [m/s] (zero for fixed bodies)."""
        jnt = int(self.model.body_jntadr[self.body_id(name)])
        if jnt < 0:
            return np.zeros(3)
        adr = int(self.model.jnt_dofadr[jnt])
        return np.asarray(self.data.qvel[adr : adr + 3], dtype=np.float64).copy()

    def set_free_pose(
        self,
        name: str,
        pos: Sequence[float] | FloatArray,
        quat: Sequence[float] | FloatArray | None = None,
    ) -> None:
        """Place a free body at rest (no ``mj_forward``: call it after placing everything).

        Args:
            name: the body.
            pos: (3,) world position [m].
            quat: (4,) ``[w, x, y, z]``; None keeps the identity.
        """
        jnt = int(self.model.body_jntadr[self.body_id(name)])
        qadr, dadr = int(self.model.jnt_qposadr[jnt]), int(self.model.jnt_dofadr[jnt])
        self.data.qpos[qadr : qadr + 3] = pos
        self.data.qpos[qadr + 3 : qadr + 7] = [1.0, 0.0, 0.0, 0.0] if quat is None else quat
        self.data.qvel[dadr : dadr + 6] = 0.0

    def held(self, name: str) -> bool:
        """Whether both gripper pads touch the body (contacts of the last ``mj_forward``/step)."""
        b = self.body_id(name)
        touching: set[int] = set()
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            for pad, other in ((g1, g2), (g2, g1)):
                if pad in self._pads and int(self.model.geom_bodyid[other]) == b:
                    touching.add(pad)
        return len(touching) == 2

    def resting(self, name: str, height: float) -> bool:
        """Whether a body's centre is within `REST_TOLERANCE` of ``height`` and it is still."""
        pos, _ = self.pose(name)
        speed = float(np.linalg.norm(self.velocity(name)))
        return abs(float(pos[2]) - height) < REST_TOLERANCE and speed < STILL_SPEED

    # -- episodes ----------------------------------------------------------------------------

    def sample(self, rng: np.random.Generator) -> Variation:
        """Draw an episode's variation (`lifd.envs.ur5e.sampling.sample_variation`).

        Args:
            rng: the generator (the environment's ``np_random`` after ``reset(seed)``).

        Returns:
            The variation; the same generator state gives the same variation.
        """
        return sample_variation(self.family, rng, self.config, self.rig["front"].pos)

    def reset(
        self, rng: np.random.Generator | None = None, variation: Variation | None = None
    ) -> Variation:
        """Start an episode: draw (or take) a variation, apply it and let the scene settle.

        Args:
            rng: generator to draw the variation from (when ``variation`` is None).
            variation: a variation to replay exactly (from `sample` or a stored episode).

        Returns:
            The episode's variation.
        """
        if variation is None:
            if rng is None:
                raise ConfigError("reset needs a generator or a variation")
            variation = self.sample(rng)
        elif variation.family != self.family:
            raise ConfigError(
                f"a {variation.family} variation cannot be applied to the {self.family} world"
            )
        self.apply(variation)
        return variation

    def apply(self, variation: Variation) -> None:
        """Write a variation into the model and data, then settle for 50 ms holding the arm."""
        m, d = self.model, self.data
        self.variation = variation
        m.body_mass[:] = self._nominal_mass
        m.body_inertia[:] = self._nominal_inertia
        self._placements: list[tuple[str, tuple[float, ...], FloatArray | None]] = []
        # Model first (sizes, masses, lights, cameras, mocap poses), then the constants that
        # depend on it (mj_setConst overwrites qpos), then the state.
        self._apply_lighting(variation.lighting)
        self._apply_distractors(variation.distractors)
        self._apply_task(variation.task)
        self.rig.apply_to_model(m)
        task = variation.task
        if isinstance(task, LRVariation) and task.camera_shift is not None:
            task.camera_shift.apply_to_model(m, self.rig["front"])
        mujoco.mj_setConst(m, d)
        mujoco.mj_resetData(m, d)  # mocap bodies start at their (new) body_pos
        for name, pos, quat in self._placements:
            self.set_free_pose(name, pos, quat)
        q = np.asarray(variation.arm_q, dtype=np.float64)
        reset_home(m, d, self.handles, q, GRIPPER_MAX_WIDTH)
        step_computed_torque(m, d, self.handles, q, nstep=100)
        self._sa_stage = 0
        self._status = TaskStatus(False, False, 0, 4 if self.family == "SA" else 1)
        if self.family == "HTR":
            self._occluder_start = self.pose("occluder")[0][:2].copy()

    def _apply_lighting(self, light: Lighting) -> None:
        m = self.model
        key, fill = int(m.light("key_light").id), int(m.light("fill_light").id)
        m.light_dir[key] = light.key_dir
        m.light_diffuse[key] = light.key_diffuse
        m.light_ambient[key] = light.ambient
        fill_dir = np.array([-light.key_dir[0], -light.key_dir[1], light.key_dir[2]])
        m.light_dir[fill] = fill_dir / np.linalg.norm(fill_dir)
        m.light_diffuse[fill] = light.fill_diffuse
        m.light_specular[[key, fill]] = 0.1  # faint highlights: the top view is not washed out
        m.geom_rgba[self.geom_id("table")] = light.table_rgba

    def _set_geom(
        self,
        name: str,
        size: Sequence[float],
        pos: Sequence[float] | None = None,
        *,
        active: bool = True,
        rgba: Sequence[float] | None = None,
    ) -> None:
        """Resize (and move, recolour, enable) a box or cylinder geom of the compiled model."""
        m = self.model
        g = self.geom_id(name)
        s = np.asarray(size, dtype=np.float64)
        m.geom_size[g] = s
        if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX):
            m.geom_rbound[g] = float(np.linalg.norm(s))
            m.geom_aabb[g] = [0.0, 0.0, 0.0, s[0], s[1], s[2]]
        else:  # cylinder: radius, half height
            m.geom_rbound[g] = math.hypot(s[0], s[1])
            m.geom_aabb[g] = [0.0, 0.0, 0.0, s[0], s[0], s[1]]
        if pos is not None:
            m.geom_pos[g] = pos
        m.geom_contype[g] = 1 if active else 0
        m.geom_conaffinity[g] = 1 if active else 0
        m.geom_group[g] = 0 if active else _HIDDEN_GROUP
        if rgba is not None:
            m.geom_rgba[g] = rgba

    def _set_mass(self, body: str, mass: float, half_extents: Sequence[float]) -> None:
        """Mass and the inertia of a solid box of those half extents."""
        b = self.body_id(body)
        x, y, z = (2 * float(v) for v in half_extents)
        self.model.body_mass[b] = mass
        self.model.body_inertia[b] = [
            mass * (y * y + z * z) / 12,
            mass * (x * x + z * z) / 12,
            mass * (x * x + y * y) / 12,
        ]
        self.model.body_ipos[b] = [0.0, 0.0, 0.0]
        self.model.body_iquat[b] = [1.0, 0.0, 0.0, 0.0]

    def _apply_distractors(self, distractors: Sequence[DistractorSpec]) -> None:
        for i in range(MAX_DISTRACTORS):
            name = f"distractor_{i}"
            if i < len(distractors):
                dsp = distractors[i]
                box, cyl = dsp.kind == "box", dsp.kind == "cylinder"
                self._set_geom(
                    f"{name}_box", dsp.size if box else (0.02,) * 3, active=box, rgba=dsp.rgba
                )
                self._set_geom(
                    f"{name}_cylinder",
                    (dsp.size[0], dsp.size[1], 0.0) if cyl else (0.02, 0.02, 0.0),
                    active=cyl,
                    rgba=dsp.rgba,
                )
                self._toggle(f"{name}_park", False)
                hz = dsp.half_height
                ext = dsp.size if box else (dsp.size[0], dsp.size[0], dsp.size[1])
                self._set_mass(name, dsp.mass, ext)
                self._place(name, (*dsp.xy, TABLE_Z + hz), yaw_quat(dsp.yaw))
            else:
                self._set_geom(f"{name}_box", (0.02,) * 3, active=False)
                self._set_geom(f"{name}_cylinder", (0.02, 0.02, 0.0), active=False)
                self._toggle(f"{name}_park", True, visible=False)
                self._set_mass(name, 0.1, (0.02,) * 3)
                self._place(name, (*_PARK_XY[i], _PARK_Z + 0.02))

    def _apply_task(self, task: TaskVariation) -> None:
        if isinstance(task, OMVariation):
            h = task.wall_height
            r = BOWL_INNER_R + BOWL_WALL / 2
            half_len = (BOWL_INNER_R + BOWL_WALL) * math.tan(math.pi / BOWL_SEGMENTS)
            for k in range(BOWL_SEGMENTS):
                ang = 2 * math.pi * k / BOWL_SEGMENTS
                self._set_geom(
                    f"bowl_wall_{k}",
                    (half_len, BOWL_WALL / 2, h / 2),
                    (r * math.cos(ang), r * math.sin(ang), h / 2),
                )
            self._place_fixed("bowl", task.bowl_xy, task.bowl_yaw)
            z = TABLE_Z + BOWL_FLOOR + BLOCK_HALF
            self._place("pink_block", (*task.block_xy, z), yaw_quat(task.block_yaw))
        elif isinstance(task, SAVariation):
            for name, pos, size in _container_walls(task.depth):
                self._set_geom(name, size, pos)
            self._place_fixed("container", task.container_xy, task.container_yaw)
            z = TABLE_Z + BLOCK_HALF
            self._place("green_block", (*task.green_xy, z), yaw_quat(task.green_yaw))
            self._place("pink_block", (*task.pink_xy, z), yaw_quat(task.pink_yaw))
        elif isinstance(task, HTRVariation):
            cup = task.occluder == "cup"
            for k in range(CUP_SEGMENTS):
                self._toggle(f"cup_wall_{k}", cup)
            self._toggle("cup_top", cup)
            for name in (
                "cloth_top",
                "cloth_wall_px",
                "cloth_wall_nx",
                "cloth_wall_py",
                "cloth_wall_ny",
            ):
                self._toggle(name, not cup)
            outer = CUP_INNER_R + CUP_WALL if cup else CLOTH_INNER + CLOTH_WALL
            self._set_mass("occluder", task.occluder_mass, (outer, outer, OCCLUDER_HEIGHT / 2))
            # The shell's mass sits high: its centre of mass is well above its base.
            self.model.body_ipos[self.body_id("occluder")] = [0.0, 0.0, 0.6 * OCCLUDER_HEIGHT]
            z = TABLE_Z + TARGET_HALF
            self._place("green_block", (*task.target_xy, z), yaw_quat(task.target_yaw))
            self._place(
                "occluder", (*task.occluder_xy, TABLE_Z + 1e-4), yaw_quat(task.occluder_yaw)
            )
        else:
            z = TABLE_Z + BLOCK_HALF
            self._place("green_block", (*task.green_xy, z), yaw_quat(task.green_yaw))
            self._place("red_block", (*task.red_xy, z), yaw_quat(task.red_yaw))

    def _place(self, name: str, pos: Sequence[float], quat: FloatArray | None = None) -> None:
        self._placements.append((name, tuple(float(v) for v in pos), quat))

    def _place_fixed(self, name: str, xy: Sequence[float], yaw: float) -> None:
        """Pose of a mocap body (bowl, container); mj_resetData moves it there."""
        b = self.body_id(name)
        self.model.body_pos[b] = (xy[0], xy[1], TABLE_Z)
        self.model.body_quat[b] = yaw_quat(yaw)

    def _toggle(self, geom: str, active: bool, *, visible: bool | None = None) -> None:
        """Enable or disable a geom's collisions; it is drawn when ``visible`` (default: active)."""
        g = self.geom_id(geom)
        self.model.geom_contype[g] = 1 if active else 0
        self.model.geom_conaffinity[g] = 1 if active else 0
        shown = active if visible is None else visible
        self.model.geom_group[g] = 0 if shown else _HIDDEN_GROUP

    # -- success -----------------------------------------------------------------------------

    @property
    def status(self) -> TaskStatus:
        """The status from the latest `evaluate`."""
        return self._status

    def evaluate(self) -> TaskStatus:
        """Update the episode's progress from the current state (call once per control step).

        Returns:
            The status; success and failure latch for the rest of the episode.
        """
        if self._status.success or self._status.failed:
            return self._status
        for name in self.task_bodies:
            if float(self.pose(name)[0][2]) < TABLE_Z - 0.05:
                self._status = TaskStatus(
                    False, True, self._status.stage, self._status.stages, f"{name} fell off"
                )
                return self._status
        check = {"OM": self._om, "SA": self._sa, "HTR": self._htr, "LR": self._lr}[self.family]
        self._status = check()
        return self._status

    def _om(self) -> TaskStatus:
        pos, _ = self.pose("pink_block")
        bowl = np.asarray(self.data.mocap_pos[int(self.model.body_mocapid[self.body_id("bowl")])])
        outside = math.hypot(*(pos[:2] - bowl[:2])) > BOWL_INNER_R + BOWL_WALL + 0.03
        ok = outside and self.resting("pink_block", TABLE_Z + BLOCK_HALF)
        return TaskStatus(ok, False, int(ok), 1)

    def container_frame(self, name: str) -> FloatArray:
        """(3,) position of a body in the SA container's frame (origin on the table)."""
        mocap = int(self.model.body_mocapid[self.body_id("container")])
        c = np.asarray(self.data.mocap_pos[mocap], dtype=np.float64)
        yaw = quat_yaw(self.data.mocap_quat[mocap])
        p = self.pose(name)[0] - c
        cy, sy = math.cos(yaw), math.sin(yaw)
        return np.array([cy * p[0] + sy * p[1], -sy * p[0] + cy * p[1], p[2]])

    def in_container(self, name: str) -> bool:
        """SA: the block rests, not held, on the container floor."""
        p = self.container_frame(name)
        ix, iy = CONTAINER_INNER
        inside = abs(p[0]) < ix and abs(p[1]) < iy
        rest = self.resting(name, TABLE_Z + CONTAINER_FLOOR + BLOCK_HALF)
        return bool(inside and rest and not self.held(name))

    def out_of_container(self, name: str) -> bool:
        """SA: the block rests on the table clear of the container."""
        p = self.container_frame(name)
        ix, iy = CONTAINER_INNER
        margin = CONTAINER_WALL + 0.01
        outside = abs(p[0]) > ix + margin or abs(p[1]) > iy + margin
        return bool(outside and self.resting(name, TABLE_Z + BLOCK_HALF))

    def _sa(self) -> TaskStatus:
        task = self._task(SAVariation)
        a, b = (f"{c}_block" for c in task.insert_order)
        c, d = (f"{x}_block" for x in task.remove_order)
        inside = {n: self.in_container(n) for n in (a, b)}
        outside = {n: self.out_of_container(n) for n in (a, b)}
        stage, reason = self._sa_stage, ""
        if stage == 0:
            if inside[b]:
                reason = f"the {task.insert_order[1]} block went in first"
            elif inside[a]:
                stage = 1
        if stage == 1 and not reason and inside[a] and inside[b]:
            stage = 2
        if stage == 2 and not reason:
            if outside[d] and not outside[c]:
                reason = f"the {task.remove_order[1]} block came out first"
            elif outside[c] and inside[d]:
                stage = 3
        if stage == 3 and not reason and outside[c] and outside[d]:
            stage = 4
        self._sa_stage = stage
        return TaskStatus(stage == 4, bool(reason), stage, 4, reason)

    def _htr(self) -> TaskStatus:
        occ = self.pose("occluder")[0]
        moved = math.hypot(*(occ[:2] - self._occluder_start)) >= 0.06
        target = self.pose("green_block")[0]
        lifted = float(target[2]) >= TABLE_Z + TARGET_HALF + 0.08
        ok = moved and lifted and self.held("green_block")
        return TaskStatus(ok, False, int(ok), 1)

    def _lr(self) -> TaskStatus:
        g, _ = self.pose("green_block")
        r, _ = self.pose("red_block")
        aligned = math.hypot(*(g[:2] - r[:2])) < 0.02
        stacked = abs(float(g[2] - r[2]) - 2 * BLOCK_HALF) < REST_TOLERANCE
        still = float(np.linalg.norm(self.velocity("green_block"))) < STILL_SPEED
        red_down = self.resting("red_block", TABLE_Z + BLOCK_HALF)
        ok = aligned and stacked and still and red_down and not self.held("green_block")
        return TaskStatus(ok, False, int(ok), 1)

    def _task(self, kind: type[TaskVariationT]) -> TaskVariationT:
        if self.variation is None or not isinstance(self.variation.task, kind):
            raise ConfigError("the world has not been reset")
        return self.variation.task
