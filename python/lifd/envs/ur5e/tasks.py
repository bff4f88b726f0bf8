"""The four UR5e tabletop task families of the paper's physical study (appendix B).

========  ============================  ==================================================
family    task                          variations (drawn from the reset seed)
========  ============================  ==================================================
``OM``    occluded manipulation: take   occlusion depth (the fraction of the block's height
          the pink block out of a bowl  the near wall hides from the policy camera, 0.3-0.75,
          whose near wall partly hides  which sets the wall height and the block's gap to the
          it, put it on the table       wall), bowl placement, block yaw, distractors
``SA``    sequential assembly: put the  insertion order (green or pink first), removal order
          two blocks into a container   (first-in-first-out or last-in-first-out), container
          one after the other, take     depth (wall height 2.5-5 cm), container pose, the
          them out in a set order       blocks' initial poses, distractors
``HTR``   hidden-target retrieval: move occluder type (a rigid cup or a soft cloth-like
          the occluder that covers the  cover), occluder mass, target placement and yaw,
          green target, then pick the   occluder yaw, distractors
          target up
``LR``    long-horizon relocation:      the blocks' poses (18-40 cm apart), a camera-extrinsic
          stack the green block on the  shift of the policy camera (2-10 cm, 5-20 degrees),
          red block                     distractors
========  ============================  ==================================================

Every family also varies the lighting (key-light direction and intensity, colour tint,
ambient, fill light), the table's colour, 0-3 distractors (boxes and cylinders of random size,
colour and mass) and the arm's start configuration (home plus a few hundredths of a radian).

Success tests (`lifd.envs.ur5e.world.TaskWorld.evaluate`; "resting" means within 1 cm of the
height the object has lying on its support, slower than 5 cm/s; "held" means both gripper pads
touch it):

- OM: the pink block rests on the table with its centre 3 cm or more outside the bowl's rim.
- SA: a sequence of four events, each needing the previous: the first block rests in the
  container (not held) while the second is outside it; both rest in it; the block the removal
  order names first rests on the table outside the container while the other is still inside;
  both rest outside. Removing or inserting out of order fails the episode.
- HTR: the occluder has moved 6 cm or more from where it stood, and the target is held with its
  centre 8 cm or more above its resting height.
- LR: the green block rests, not held, on the red block (centres within 2 cm horizontally and
  one block height +- 1 cm apart vertically) while the red block rests on the table.

Any task object that falls off the table fails the episode in every family.

This module holds what the tasks are: names, dimensions, the `Variation` records, the scene
config and the instructions. `lifd.envs.ur5e.sampling` draws variations from a seed;
`lifd.envs.ur5e.world.TaskWorld` compiles a family's scene, applies variations and runs the
success tests. Coordinates are world coordinates: the arm base stands at ``(0, 0, 0.75)``
without rotation, so the base frame (RTDE's) is the world shifted down by the table height.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
import numpy.typing as npt

from lifd.envs.occlusion import CameraShift
from lifd.envs.ur5e.model import UR5eConfig
from lifd.errors import ConfigError

__all__ = [
    "BLOCK_HALF",
    "FAMILIES",
    "FAMILY_ALIASES",
    "INSTRUCTION_CHARSET",
    "MAX_DISTRACTORS",
    "TABLE_Z",
    "DistractorSpec",
    "Family",
    "HTRVariation",
    "LRVariation",
    "Lighting",
    "OMVariation",
    "SAVariation",
    "SceneConfig",
    "TaskStatus",
    "TaskVariation",
    "Variation",
    "instruction",
    "quat_yaw",
    "resolve_family",
    "yaw_quat",
]

FloatArray = npt.NDArray[np.float64]
Family = Literal["OM", "SA", "HTR", "LR"]
"""A family code."""

FAMILIES: tuple[Family, ...] = ("OM", "SA", "HTR", "LR")
"""The four family codes, in the paper's order."""
FAMILY_ALIASES: dict[str, Family] = {
    "om": "OM",
    "occluded_manipulation": "OM",
    "sa": "SA",
    "sequential_assembly": "SA",
    "htr": "HTR",
    "hidden_target_retrieval": "HTR",
    "lr": "LR",
    "long_horizon_relocation": "LR",
}
"""Accepted task names (case-insensitive, ``-`` or space for ``_``) and their family codes."""

TABLE_Z = UR5eConfig().table_height
"""Height of the table top [m]; the arm base sits on it at the world origin's x, y."""
WORK_CENTER = (-0.55, 0.0)
"""World (x, y) of the middle of the workspace [m]; the camera rig looks at it."""
REGION_X = (-0.76, -0.36)
"""World x range [m] in which task objects are placed."""
REGION_Y = (-0.28, 0.28)
"""World y range [m] in which task objects are placed."""

BLOCK_HALF = 0.02
"""Half the edge of the OM, SA and LR blocks [m] (4 cm cubes)."""
TARGET_HALF = 0.018
"""Half the edge of the HTR target [m]."""
BLOCK_MASS = 0.06
"""Mass of a block [kg]."""

BOWL_INNER_R = 0.095
"""Inner radius of the OM bowl [m]."""
BOWL_WALL = 0.008
"""Wall thickness of the bowl [m]."""
BOWL_FLOOR = 0.006
"""Thickness of the bowl's floor [m]: a block in the bowl rests this much higher."""
BOWL_SEGMENTS = 16
BOWL_WALL_RANGE = (0.02, 0.056)
"""Smallest and largest wall height [m]; the palm clears 5.6 cm when the fingers grasp."""

CONTAINER_INNER = (0.10, 0.05)
"""Inner half extents of the SA container along its own x and y [m] (two block slots on x)."""
CONTAINER_WALL = 0.008
CONTAINER_FLOOR = 0.005
CONTAINER_DEPTH_RANGE = (0.025, 0.05)
"""Range of the container's wall height [m] (the "container depth" variation)."""
CONTAINER_SLOT_X = 0.05
"""Local x of the container's two slots [m] (``-x`` and ``+x``)."""

OCCLUDER_HEIGHT = 0.05
"""Height of both HTR occluders [m] (the target is 3.6 cm tall)."""
CUP_INNER_R = 0.028
CUP_WALL = 0.004
CUP_SEGMENTS = 12
CLOTH_INNER = 0.027
"""Inner half width of the square cloth-like cover [m]."""
CLOTH_WALL = 0.004
OCCLUDER_MASS = {"cup": (0.05, 0.30), "cloth": (0.02, 0.12)}
"""Mass range of each occluder type [kg]."""

MAX_DISTRACTORS = 3
"""Distractor slots compiled into every scene."""

REST_TOLERANCE = 0.01
"""How far from its resting height an object may be and still count as resting [m]."""
STILL_SPEED = 0.05
"""Speed under which an object counts as at rest [m/s]."""


def resolve_family(name: str) -> Family:
    """The family code of a task name.

    Args:
        name: ``"OM"``, ``"sa"``, ``"hidden_target_retrieval"``, ``"long-horizon relocation"``...

    Returns:
        One of `FAMILIES`.

    Raises:
        ConfigError: An unknown name (the message lists the accepted ones).
    """
    if isinstance(name, str):
        key = name.strip().lower().replace("-", "_").replace(" ", "_")
        if key in FAMILY_ALIASES:
            return FAMILY_ALIASES[key]
    raise ConfigError(
        f"unknown UR5e task {name!r}; use one of {list(FAMILIES)} "
        f"or their long names {sorted(k for k in FAMILY_ALIASES if len(k) > 3)}"
    )


def yaw_quat(yaw: float) -> FloatArray:
    """(4,) MuJoCo ``[w, x, y, z]`` quaternion of a rotation by ``yaw`` about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_yaw(quat: Sequence[float] | FloatArray) -> float:
    """Yaw [rad] of a quaternion's rotated x axis about world z."""
    w, x, y, z = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# --------------------------------------------------------------------------------------------
# Variations.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lighting:
    """Lighting of one episode.

    Attributes:
        key_dir: (3,) direction the key light shines in (unit, pointing down).
        key_diffuse: (3,) key light colour and intensity.
        ambient: (3,) ambient term of the key light.
        fill_diffuse: (3,) colour and intensity of the fill light opposite the key.
        table_rgba: (4,) table colour.
    """

    key_dir: tuple[float, float, float]
    key_diffuse: tuple[float, float, float]
    ambient: tuple[float, float, float]
    fill_diffuse: tuple[float, float, float]
    table_rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class DistractorSpec:
    """One distractor on the table.

    Attributes:
        kind: ``"box"`` or ``"cylinder"``.
        xy: (2,) world position on the table [m].
        yaw: rotation about z [rad].
        size: box half extents (x, y, z), or (radius, half height, 0) for a cylinder [m].
        rgba: (4,) colour.
        mass: [kg].
    """

    kind: Literal["box", "cylinder"]
    xy: tuple[float, float]
    yaw: float
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    mass: float

    @property
    def half_height(self) -> float:
        """Half the height [m]."""
        return self.size[2] if self.kind == "box" else self.size[1]

    @property
    def radius(self) -> float:
        """Radius of the footprint's bounding circle [m]."""
        return math.hypot(self.size[0], self.size[1]) if self.kind == "box" else self.size[0]


@dataclass(frozen=True)
class OMVariation:
    """Occluded manipulation.

    Attributes:
        bowl_xy: (2,) bowl centre [m].
        bowl_yaw: bowl rotation [rad] (its 16 wall segments).
        occlusion: fraction of the block's height the near wall hides from the policy camera.
        gap: horizontal gap between the wall's inner face and the block's near face [m].
        wall_height: bowl wall height above the table [m], from ``occlusion`` and ``gap``.
        block_xy: (2,) block centre [m].
        block_yaw: [rad], near the wall's tangent so the jaws fit between block and wall.
        place_xy: (2,) where the expert puts the block, `lifd.envs.ur5e.sampling.OM_PLACE_OFFSET`
            from the bowl [m].
    """

    bowl_xy: tuple[float, float]
    bowl_yaw: float
    occlusion: float
    gap: float
    wall_height: float
    block_xy: tuple[float, float]
    block_yaw: float
    place_xy: tuple[float, float]


@dataclass(frozen=True)
class SAVariation:
    """Sequential assembly.

    Attributes:
        container_xy: (2,) container centre [m].
        container_yaw: [rad].
        depth: container wall height [m].
        green_xy: (2,) green block start [m].
        green_yaw: [rad].
        pink_xy: (2,) pink block start [m].
        pink_yaw: [rad].
        insert_order: colours in insertion order, e.g. ``("green", "pink")``.
        remove_order: colours in removal order.
    """

    container_xy: tuple[float, float]
    container_yaw: float
    depth: float
    green_xy: tuple[float, float]
    green_yaw: float
    pink_xy: tuple[float, float]
    pink_yaw: float
    insert_order: tuple[str, str]
    remove_order: tuple[str, str]


@dataclass(frozen=True)
class HTRVariation:
    """Hidden-target retrieval.

    Attributes:
        occluder: ``"cup"`` (rigid, round) or ``"cloth"`` (soft, square, light).
        occluder_mass: [kg].
        occluder_xy: (2,) occluder centre [m] (over the target).
        occluder_yaw: [rad].
        target_xy: (2,) green target centre [m].
        target_yaw: [rad].
        place_xy: (2,) free spot where the expert puts the occluder down [m].
    """

    occluder: Literal["cup", "cloth"]
    occluder_mass: float
    occluder_xy: tuple[float, float]
    occluder_yaw: float
    target_xy: tuple[float, float]
    target_yaw: float
    place_xy: tuple[float, float]


@dataclass(frozen=True)
class LRVariation:
    """Long-horizon relocation.

    Attributes:
        green_xy: (2,) green block start [m].
        green_yaw: [rad].
        red_xy: (2,) red block [m].
        red_yaw: [rad].
        camera_shift: the policy camera's extrinsic shift this episode (None: unshifted).
    """

    green_xy: tuple[float, float]
    green_yaw: float
    red_xy: tuple[float, float]
    red_yaw: float
    camera_shift: CameraShift | None


TaskVariation = OMVariation | SAVariation | HTRVariation | LRVariation
TaskVariationT = TypeVar("TaskVariationT", OMVariation, SAVariation, HTRVariation, LRVariation)


@dataclass(frozen=True)
class Variation:
    """Everything random about one episode, reproducible from the reset seed.

    Attributes:
        family: the family code.
        task: the family's own variation.
        lighting: lights and table colour.
        distractors: the distractors on the table (0 to `MAX_DISTRACTORS`).
        arm_q: (6,) start joint angles [rad].
    """

    family: Family
    task: TaskVariation
    lighting: Lighting
    distractors: tuple[DistractorSpec, ...]
    arm_q: tuple[float, ...]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class SceneConfig:
    """Ranges of the random variations; the defaults are those of the module docstring.

    Attributes:
        distractors: (min, max) number of distractors, max at most `MAX_DISTRACTORS`.
        vary_lighting: draw random lighting (else a fixed neutral one).
        camera_shift_m: (low, high) LR policy-camera translation [m]; None: no shift.
        camera_shift_deg: (low, high) LR policy-camera rotation [degrees].
        arm_jitter: largest start offset of each arm joint from home [rad].
        image_size: (W, H) of the policy camera (``front``).
        view_size: (W, H) of the six other training views.
    """

    distractors: tuple[int, int] = (0, MAX_DISTRACTORS)
    vary_lighting: bool = True
    camera_shift_m: tuple[float, float] | None = (0.02, 0.10)
    camera_shift_deg: tuple[float, float] = (5.0, 20.0)
    arm_jitter: float = 0.03
    image_size: tuple[int, int] = (224, 224)
    view_size: tuple[int, int] = (224, 224)

    def __post_init__(self) -> None:
        """Check the ranges."""
        lo, hi = self.distractors
        if not (_is_int(lo) and _is_int(hi) and 0 <= lo <= hi <= MAX_DISTRACTORS):
            raise ConfigError(
                f"distractors must be (min, max) with 0 <= min <= max <= {MAX_DISTRACTORS}, "
                f"got {self.distractors!r}"
            )
        if not 0.0 <= self.arm_jitter <= 0.2:
            raise ConfigError(f"arm_jitter must be in [0, 0.2] rad, got {self.arm_jitter!r}")
        for name, size in (("image_size", self.image_size), ("view_size", self.view_size)):
            ok = len(tuple(size)) == 2 and all(_is_int(v) and 8 <= v <= 4096 for v in size)
            if not ok:
                raise ConfigError(f"{name} must be (W, H) integers in [8, 4096], got {size!r}")
        if self.camera_shift_m is not None:
            lo_m, hi_m = self.camera_shift_m
            lo_d, hi_d = self.camera_shift_deg
            if not (0.0 <= lo_m <= hi_m <= 0.5 and 0.0 <= lo_d <= hi_d <= 90.0):
                raise ConfigError(
                    "camera_shift_m must be within [0, 0.5] m and camera_shift_deg within "
                    f"[0, 90] degrees, low <= high; got {self.camera_shift_m!r}, "
                    f"{self.camera_shift_deg!r}"
                )


@dataclass(frozen=True)
class TaskStatus:
    """Progress of an episode after a step.

    Attributes:
        success: the family's success test holds (for SA: the whole sequence is done).
        failed: the episode can no longer succeed (wrong order, an object off the table).
        stage: events completed so far (SA counts 0-4; the others 0 or 1).
        stages: events needed.
        reason: why the episode failed, else ``""``.
    """

    success: bool
    failed: bool
    stage: int
    stages: int
    reason: str = ""


INSTRUCTION_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.;'-"
"""Characters the instructions use (the environment's Text observation space)."""


def instruction(variation: Variation) -> str:
    """The language instruction of an episode.

    Args:
        variation: the episode's variation.

    Returns:
        A lower-case English sentence (characters of `INSTRUCTION_CHARSET`).
    """
    task = variation.task
    if isinstance(task, OMVariation):
        return "take the pink block out of the bowl and put it on the table"
    if isinstance(task, SAVariation):
        a, b = task.insert_order
        c, d = task.remove_order
        return (
            f"put the {a} block in the container, then the {b} block; "
            f"then take out the {c} block, then the {d} block"
        )
    if isinstance(task, HTRVariation):
        return f"move the {task.occluder} off the green block, then pick up the green block"
    return "stack the green block on the red block"
