"""Drawing the UR5e task variations (`lifd.envs.ur5e.tasks`) from a generator.

`sample_variation` is a pure function of the generator's state, the family, the scene config
and the policy camera's position (OM's wall height follows from the sight line over the wall),
so a reset seed fixes the episode. Placements are rejection-sampled inside the workspace region
with clearance circles, so objects, their expert's put-down spots and distractors never overlap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from lifd.envs.occlusion import sample_camera_shift
from lifd.envs.ur5e.model import HOME_Q
from lifd.envs.ur5e.tasks import (
    BLOCK_HALF,
    BOWL_FLOOR,
    BOWL_INNER_R,
    BOWL_SEGMENTS,
    BOWL_WALL,
    BOWL_WALL_RANGE,
    CONTAINER_DEPTH_RANGE,
    CONTAINER_INNER,
    CONTAINER_WALL,
    OCCLUDER_MASS,
    REGION_X,
    REGION_Y,
    TABLE_Z,
    DistractorSpec,
    Family,
    HTRVariation,
    Lighting,
    LRVariation,
    OMVariation,
    SAVariation,
    SceneConfig,
    TaskVariation,
    Variation,
)
from lifd.errors import ConfigError

__all__ = ["DISTRACTOR_COLORS", "sample_variation"]

FloatArray = npt.NDArray[np.float64]

DISTRACTOR_COLORS: tuple[tuple[float, float, float], ...] = (
    (0.15, 0.3, 0.85),
    (0.95, 0.85, 0.15),
    (0.95, 0.55, 0.1),
    (0.5, 0.25, 0.7),
    (0.92, 0.92, 0.9),
    (0.2, 0.75, 0.85),
    (0.45, 0.3, 0.18),
    (0.35, 0.35, 0.38),
)
"""Distractor colours: none is green, red or pink like the task objects."""


def sample_variation(
    family: Family,
    rng: np.random.Generator,
    config: SceneConfig,
    camera_pos: Sequence[float],
) -> Variation:
    """Draw an episode's variation.

    Args:
        family: the family code.
        rng: the generator (the environment's ``np_random`` after ``reset(seed)``).
        config: the variation ranges.
        camera_pos: (3,) nominal world position of the policy camera [m].

    Returns:
        The variation; the same generator state gives the same variation.
    """
    free = _Free()
    task: TaskVariation
    if family == "OM":
        task = _sample_om(rng, free, camera_pos)
    elif family == "SA":
        task = _sample_sa(rng, free)
    elif family == "HTR":
        task = _sample_htr(rng, free)
    else:
        task = _sample_lr(rng, free, config)
    lighting = _sample_lighting(rng, config.vary_lighting)
    distractors = _sample_distractors(rng, free, config.distractors)
    jitter = rng.uniform(-config.arm_jitter, config.arm_jitter, size=6)
    arm_q = tuple(float(v) for v in HOME_Q + jitter)
    return Variation(family, task, lighting, distractors, arm_q)


@dataclass
class _Free:
    """Circles on the table that a new placement must not overlap."""

    circles: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, xy: Sequence[float], radius: float) -> None:
        self.circles.append((float(xy[0]), float(xy[1]), float(radius)))

    def fits(self, xy: Sequence[float], radius: float) -> bool:
        return all(math.hypot(xy[0] - x, xy[1] - y) >= radius + r for x, y, r in self.circles)

    def sample(
        self,
        rng: np.random.Generator,
        radius: float,
        x_range: Sequence[float] = REGION_X,
        y_range: Sequence[float] = REGION_Y,
        tries: int = 200,
    ) -> tuple[float, float] | None:
        for _ in range(tries):
            xy = (
                float(rng.uniform(x_range[0], x_range[1])),
                float(rng.uniform(y_range[0], y_range[1])),
            )
            if self.fits(xy, radius):
                return xy
        return None


def _in_region(xy: Sequence[float], margin: float = 0.0) -> bool:
    return (
        REGION_X[0] + margin <= xy[0] <= REGION_X[1] - margin
        and REGION_Y[0] + margin <= xy[1] <= REGION_Y[1] - margin
    )


def _sample_spot_near(
    rng: np.random.Generator,
    free: _Free,
    center: Sequence[float],
    dist: tuple[float, float],
    radius: float,
    tries: int = 400,
) -> tuple[float, float]:
    """A free spot at a distance in ``dist`` from ``center``, inside the region."""
    for _ in range(tries):
        ang = float(rng.uniform(0.0, 2 * math.pi))
        d = float(rng.uniform(*dist))
        xy = (center[0] + d * math.cos(ang), center[1] + d * math.sin(ang))
        if _in_region(xy) and free.fits(xy, radius):
            return xy
    raise ConfigError("no free spot found for a placement; the scene is too crowded")


def _sample_lighting(rng: np.random.Generator, vary: bool) -> Lighting:
    if not vary:
        return Lighting(
            (-0.192, 0.192, -0.962),
            (0.6, 0.6, 0.6),
            (0.15, 0.15, 0.15),
            (0.12, 0.12, 0.12),
            (0.62, 0.5, 0.38, 1.0),
        )
    az = float(rng.uniform(0.0, 2 * math.pi))
    el = math.radians(float(rng.uniform(50.0, 85.0)))
    direction = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    tint = 1.0 + rng.uniform(-0.08, 0.08, size=3)
    key = float(rng.uniform(0.4, 0.75)) * tint
    amb = float(rng.uniform(0.08, 0.25))
    fill = float(rng.uniform(0.0, 0.25))
    table = np.clip(np.array([0.62, 0.5, 0.38]) + rng.uniform(-0.07, 0.07, size=3), 0.0, 1.0)

    def t3(v: FloatArray) -> tuple[float, float, float]:
        return (float(v[0]), float(v[1]), float(v[2]))

    return Lighting(
        t3(direction),
        t3(key),
        (amb, amb, amb),
        (fill, fill, fill),
        (*t3(table), 1.0),
    )


def _sample_distractors(
    rng: np.random.Generator, free: _Free, count: tuple[int, int]
) -> tuple[DistractorSpec, ...]:
    n = int(rng.integers(count[0], count[1] + 1))
    out: list[DistractorSpec] = []
    colors = rng.permutation(len(DISTRACTOR_COLORS))
    for i in range(n):
        kind: Literal["box", "cylinder"] = "box" if rng.random() < 0.5 else "cylinder"
        if kind == "box":
            size = tuple(float(v) for v in rng.uniform(0.015, 0.03, size=3))
        else:
            size = (float(rng.uniform(0.015, 0.03)), float(rng.uniform(0.015, 0.035)), 0.0)
        radius = math.hypot(size[0], size[1]) if kind == "box" else size[0]
        xy = free.sample(rng, radius + 0.05)
        if xy is None:
            continue  # a crowded scene gets fewer distractors (still deterministic)
        free.add(xy, radius)
        rgb = DISTRACTOR_COLORS[int(colors[i % len(colors)])]
        out.append(
            DistractorSpec(
                kind,
                xy,
                float(rng.uniform(-math.pi, math.pi)),
                (size[0], size[1], size[2]),
                (*rgb, 1.0),
                float(rng.uniform(0.05, 0.2)),
            )
        )
    return tuple(out)


def _yaw(rng: np.random.Generator, half_range: float) -> float:
    return float(rng.uniform(-half_range, half_range))


OM_PLACE_OFFSET = (0.11, -0.13)
"""Where the OM expert puts the block down, from the bowl's centre [m]: toward the arm and the
policy camera's side (the block's side of the bowl), 6.7 cm beyond the rim, inside the object
region for every bowl placement."""


def _sample_om(rng: np.random.Generator, free: _Free, camera_pos: Sequence[float]) -> OMVariation:
    bowl_xy = (float(rng.uniform(-0.64, -0.47)), float(rng.uniform(-0.14, 0.14)))
    bowl_yaw = float(rng.uniform(0.0, 2 * math.pi / BOWL_SEGMENTS))
    occlusion = float(rng.uniform(0.3, 0.75))
    gap = float(rng.uniform(0.01, 0.025))
    block_yaw = _yaw(rng, 0.2)
    # The block sits toward the wall nearest the policy camera (the -y side).
    reach_y = BLOCK_HALF * (abs(math.cos(block_yaw)) + abs(math.sin(block_yaw)))
    offset = BOWL_INNER_R - gap - reach_y
    block_xy = (bowl_xy[0], bowl_xy[1] - offset)
    # Sight line from the policy camera over the wall's inner top edge: it meets the block's
    # near face ``gap * tan(elevation)`` below the wall top.
    cam = np.asarray(camera_pos, dtype=np.float64)
    near_face = np.array([block_xy[0], block_xy[1] - reach_y])
    horiz = float(np.linalg.norm(cam[:2] - near_face))
    tan_el = (float(cam[2]) - TABLE_Z - 0.04) / horiz
    hidden = occlusion * 2 * BLOCK_HALF
    wall = BOWL_FLOOR + hidden + gap * tan_el
    wall = float(np.clip(wall, *BOWL_WALL_RANGE))
    outer = BOWL_INNER_R + BOWL_WALL
    free.add(bowl_xy, outer)
    # The put-down spot is where the policy can tell from what it sees: a fixed offset from the
    # bowl (OM_PLACE_OFFSET). A spot drawn at random around the bowl told the expert a direction
    # the camera never shows, and a policy cloned from such demos averaged the directions to a
    # standstill after the grasp (docs/experiments.md). Distractors are drawn after it and
    # keep clear of it.
    place_xy = (bowl_xy[0] + OM_PLACE_OFFSET[0], bowl_xy[1] + OM_PLACE_OFFSET[1])
    free.add(place_xy, 0.05)
    return OMVariation(bowl_xy, bowl_yaw, occlusion, gap, wall, block_xy, block_yaw, place_xy)


def _sample_sa(rng: np.random.Generator, free: _Free) -> SAVariation:
    cxy = (float(rng.uniform(-0.62, -0.5)), float(rng.uniform(-0.08, 0.08)))
    cyaw = _yaw(rng, 0.4)
    depth = float(rng.uniform(*CONTAINER_DEPTH_RANGE))
    free.add(cxy, math.hypot(*CONTAINER_INNER) + CONTAINER_WALL + 0.02)
    blocks = []
    for _ in range(2):
        xy = free.sample(rng, 0.06)
        if xy is None:
            raise ConfigError("no free spot for an SA block")
        free.add(xy, 0.04)
        blocks.append((xy, _yaw(rng, math.pi / 4)))
    insert: tuple[str, str] = ("green", "pink") if rng.random() < 0.5 else ("pink", "green")
    fifo = rng.random() < 0.5
    remove = insert if fifo else (insert[1], insert[0])
    return SAVariation(
        cxy, cyaw, depth, blocks[0][0], blocks[0][1], blocks[1][0], blocks[1][1], insert, remove
    )


def _sample_htr(rng: np.random.Generator, free: _Free) -> HTRVariation:
    kind: Literal["cup", "cloth"] = "cup" if rng.random() < 0.5 else "cloth"
    mass = float(rng.uniform(*OCCLUDER_MASS[kind]))
    txy = (float(rng.uniform(-0.66, -0.42)), float(rng.uniform(-0.18, 0.18)))
    tyaw = _yaw(rng, math.pi / 4)
    oxy = (
        txy[0] + float(rng.uniform(-0.002, 0.002)),
        txy[1] + float(rng.uniform(-0.002, 0.002)),
    )
    oyaw = _yaw(rng, math.pi / 4)
    free.add(oxy, 0.05)
    place = _sample_spot_near(rng, free, oxy, (0.15, 0.22), 0.05)
    free.add(place, 0.05)
    return HTRVariation(kind, mass, oxy, oyaw, txy, tyaw, place)


def _sample_lr(rng: np.random.Generator, free: _Free, cfg: SceneConfig) -> LRVariation:
    for _ in range(400):
        red = free.sample(rng, 0.0)
        green = free.sample(rng, 0.0)
        if red is None or green is None:
            continue
        if 0.18 <= math.hypot(red[0] - green[0], red[1] - green[1]) <= 0.4:
            break
    else:
        raise ConfigError("no LR block placement found")
    free.add(red, 0.05)
    free.add(green, 0.05)
    shift = (
        None
        if cfg.camera_shift_m is None
        else sample_camera_shift(
            rng, translation_m=cfg.camera_shift_m, rotation_deg=cfg.camera_shift_deg
        )
    )
    return LRVariation(green, _yaw(rng, math.pi / 4), red, _yaw(rng, math.pi / 4), shift)
