"""The demo store's schema: its per-step fields, its episode metadata, and a reader.

This module is the one definition of what ``lifd data generate`` writes and what the trainer and
the evaluator read. A demo store is an :class:`~lifd.data.store.EpisodeStore` whose fields are
:func:`demo_fields`; step ``t`` of an episode holds the observation at ``t`` and the action the
expert took after seeing it.

Per-step fields (``H x W`` the policy resolution, ``V`` training views at ``h x w``):

================ ======== ============= ========================================== ==========
name             dtype    shape         meaning and units                          present
================ ======== ============= ========================================== ==========
``rgb``          u8 lz4   (H, W, 3)     policy view (``front``, the anchor), row 0 every step
                                        at the top
``proprio``      f32      (P,)          UR5e (P = 13): joint angles q [rad] (6),   every step
                                        TCP pose in the arm base frame (x, y, z
                                        [m], rotation vector [rad]) (6), gripper
                                        opening in [0, 1] (1 = open). MetaWorld:
                                        the suite's own (hand position, gripper)
``action``       f32      (A,)          UR5e (A = 7): TCP pose target in the base  every step
                                        frame (6, as in ``proprio``) and gripper
                                        opening target in [0, 1]. MetaWorld: its
                                        4-d action
``has_views``    u8       ()            1 on training-view steps (``t % view_every with views
                                        == 0``), else 0
``views_rgb``    u8 lz4   (V, h, w, 3)  the training views in ``meta['cameras']``  view steps
                                        order (``front`` first when recorded)
``views_depth``  f16 lz4  (V, h, w)     metric depth along each optical axis [m],  view steps
                                        0 where a pixel sees nothing
``intrinsics``   f32      (V, 3, 3)     K [px], pixel-index convention: pixel (row view steps
                                        i, column j) is centred at (u, v) = (j,
                                        i), ``cx = (w - 1) / 2``
``extrinsics``   f32      (V, 4, 4)     world-from-camera pose [m], OpenCV camera  view steps
                                        axes (x right, y down, z forward)
================ ======== ============= ========================================== ==========

On steps without views the view fields are zero.

Layout choice: training views live in the same per-step table as the policy stream, filled
every ``view_every``-th step and zero elsewhere (LZ4 shrinks a zero step to almost nothing), so
one window of T steps carries everything, and the view steps of an episode are
``np.flatnonzero(episode["has_views"])``. Depth is float16: its spacing is 1 mm below 2 m and
2 mm below 4 m, finer than a pixel's footprint at these resolutions, and it halves the largest
field.

Conventions (docs/design.md §8): :mod:`lifd.envs.cameras` works with camera-from-world
``(3, 4)`` extrinsics internally; the writer stores their inverse, world-from-camera ``(4, 4)``
(:func:`lifd.envs.cameras.world_from_camera`; :func:`lifd.envs.cameras.camera_from_world` turns
it back). The Look encoder's continuous pixel coordinates add 0.5 to ``cx``, ``cy``
(:func:`lifd.envs.cameras.to_look_intrinsics`). Camera poses are in the world frame, the UR5e
TCP poses in the arm's base frame; ``meta["world_from_base"]`` relates them.

Episode metadata (:class:`DemoMeta`, a JSON object per episode): ``suite``, ``task``,
``instruction``, ``index`` (the demo's number within its task), ``seed`` (the reset seed that
produced it), ``success``, ``attempts`` (expert episodes tried, failures included), ``steps``,
``cameras``, ``resolution`` ([W, H] of ``rgb``), ``view_resolution`` ([W, H] of the views),
``view_every``, ``base_seed`` (the generator's ``--seed``), ``lifd_version``,
``schema_version``, and optionally ``policy_intrinsics`` (3x3) / ``policy_extrinsics`` (4x4
world-from-camera) of the policy camera and ``world_from_base`` (4x4).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lifd.data.store import EpisodeStore, Field
from lifd.errors import ConfigError, InvalidInputError, SchemaMismatchError, UnknownFieldError

__all__ = [
    "MAX_RESOLUTION",
    "MIN_RESOLUTION",
    "SCHEMA_VERSION",
    "SUITE_DIMS",
    "DemoMeta",
    "DemoReader",
    "demo_fields",
    "gripper_from_width",
    "parse_resolution",
    "width_from_gripper",
    "write_demo",
]

SCHEMA_VERSION = 1
"""Version of the layout above; stored in every episode's metadata."""

SUITE_DIMS: dict[str, tuple[int, int]] = {"ur5e": (13, 7), "metaworld": (4, 4)}
"""(proprio, action) sizes per suite; a suite not listed passes its own to :func:`demo_fields`."""

MIN_RESOLUTION = 16
"""Smallest image side [px] a demo store accepts."""
MAX_RESOLUTION = 1024
"""Largest image side [px] a demo store accepts (the offscreen buffer's practical limit)."""

_VIEW_FIELDS = ("has_views", "views_rgb", "views_depth", "intrinsics", "extrinsics")
_META_KEYS = (
    "suite",
    "task",
    "instruction",
    "index",
    "seed",
    "success",
    "attempts",
    "steps",
    "cameras",
    "resolution",
    "view_resolution",
    "view_every",
    "base_seed",
    "lifd_version",
    "schema_version",
)


def parse_resolution(value: int | str | Sequence[int]) -> tuple[int, int]:
    """An image size as ``(W, H)``.

    Args:
        value: ``96`` (square), ``"96"``, ``"128x96"`` (W x H) or ``(W, H)``.

    Returns:
        ``(W, H)``, each in [`MIN_RESOLUTION`, `MAX_RESOLUTION`].

    Raises:
        ConfigError: not a size, or a side outside the accepted range.
    """
    given: object = value  # checked at run time: any value may come in
    sides: list[object]
    if isinstance(given, str):
        parts = given.lower().replace(" ", "").split("x")
        sides = [int(p) if p.isdigit() else p for p in parts]
    elif isinstance(given, Sequence):
        sides = list(given)
    else:
        sides = [given]
    if len(sides) == 1:
        sides = sides * 2
    ints = [
        int(s)
        for s in sides
        if isinstance(s, int | np.integer)
        and not isinstance(s, bool)
        and MIN_RESOLUTION <= s <= MAX_RESOLUTION
    ]
    if len(sides) != 2 or len(ints) != 2:
        raise ConfigError(
            f"impossible resolution {value!r}: give N or WxH with each side an integer in "
            f"[{MIN_RESOLUTION}, {MAX_RESOLUTION}] pixels"
        )
    return ints[0], ints[1]


def demo_fields(
    suite: str,
    resolution: int | Sequence[int],
    views: Sequence[str],
    *,
    view_resolution: int | Sequence[int] | None = None,
    proprio_dim: int | None = None,
    action_dim: int | None = None,
) -> list[Field]:
    """The per-step fields of a demo store (the table in the module docstring).

    Args:
        suite: suite name (``"ur5e"``, ``"metaworld"`` or one that gives its own sizes).
        resolution: policy view size, N or (W, H).
        views: training-view camera names, V of them; empty: no view fields at all.
        view_resolution: training-view size (default: ``resolution``).
        proprio_dim: P (default: `SUITE_DIMS`).
        action_dim: A (default: `SUITE_DIMS`).

    Returns:
        The fields, in the order of the table.

    Raises:
        ConfigError: an unknown suite without sizes, a bad size, or repeated view names.
    """
    w, h = parse_resolution(resolution)
    vw, vh = parse_resolution(resolution if view_resolution is None else view_resolution)
    default = SUITE_DIMS.get(suite)
    if default is None and (proprio_dim is None or action_dim is None):
        raise ConfigError(
            f"unknown suite {suite!r}: give proprio_dim and action_dim, or use one of "
            f"{sorted(SUITE_DIMS)}"
        )
    dims = default or (0, 0)
    p = proprio_dim if proprio_dim is not None else dims[0]
    a = action_dim if action_dim is not None else dims[1]
    if not (p > 0 and a > 0):
        raise ConfigError(f"proprio_dim ({p}) and action_dim ({a}) must be positive")
    names: list[object] = list(views)
    if len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
        raise ConfigError(f"view names must be distinct non-empty strings, got {names}")
    fields = [
        Field("rgb", "u8", (h, w, 3), compression="lz4"),
        Field("proprio", "f32", (p,)),
        Field("action", "f32", (a,)),
    ]
    if names:
        v = len(names)
        fields += [
            Field("has_views", "u8", ()),
            Field("views_rgb", "u8", (v, vh, vw, 3), compression="lz4"),
            Field("views_depth", "f16", (v, vh, vw), compression="lz4"),
            Field("intrinsics", "f32", (v, 3, 3)),
            Field("extrinsics", "f32", (v, 4, 4)),
        ]
    return fields


def gripper_from_width(width: float | NDArray[Any], max_width: float) -> NDArray[np.float64]:
    """Normalised gripper opening in [0, 1] from a jaw width [m] (0 shut, ``max_width`` open)."""
    return np.clip(np.asarray(width, dtype=np.float64) / max_width, 0.0, 1.0)


def width_from_gripper(opening: float | NDArray[Any], max_width: float) -> NDArray[np.float64]:
    """Jaw width [m] from a normalised opening in [0, 1] (clipped to it)."""
    return np.clip(np.asarray(opening, dtype=np.float64), 0.0, 1.0) * max_width


@dataclass(frozen=True)
class DemoMeta:
    """One demo episode's metadata (see the module docstring).

    Attributes:
        suite: suite name.
        task: task name within the suite (UR5e: OM, SA, HTR, LR).
        instruction: the episode's English instruction.
        index: the demo's number within its task (0-based).
        seed: the reset seed that produced this demo.
        success: the expert succeeded (failed attempts are not stored).
        attempts: expert episodes run for this demo, the successful one included.
        steps: T.
        cameras: the training views' names, V of them, in field order.
        resolution: (W, H) of ``rgb``.
        view_resolution: (W, H) of ``views_rgb``.
        view_every: k, training views on steps ``t % k == 0``.
        base_seed: the generator's seed.
        lifd_version: the lifd that wrote it.
        schema_version: `SCHEMA_VERSION` at writing.
        extra: any other keys (camera matrices, world_from_base).
    """

    suite: str
    task: str
    instruction: str
    index: int
    seed: int
    success: bool
    attempts: int
    steps: int
    cameras: tuple[str, ...]
    resolution: tuple[int, int]
    view_resolution: tuple[int, int]
    view_every: int
    base_seed: int
    lifd_version: str
    schema_version: int
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, meta: Mapping[str, Any]) -> DemoMeta:
        """Parses stored metadata.

        Raises:
            SchemaMismatchError: a key of the schema is missing (not a demo store episode).
        """
        missing = [k for k in _META_KEYS if k not in meta]
        if missing:
            raise SchemaMismatchError(f"episode metadata lacks the demo keys {missing}")
        extra = {k: v for k, v in meta.items() if k not in _META_KEYS}
        return cls(
            suite=str(meta["suite"]),
            task=str(meta["task"]),
            instruction=str(meta["instruction"]),
            index=int(meta["index"]),
            seed=int(meta["seed"]),
            success=bool(meta["success"]),
            attempts=int(meta["attempts"]),
            steps=int(meta["steps"]),
            cameras=tuple(str(c) for c in meta["cameras"]),
            resolution=(int(meta["resolution"][0]), int(meta["resolution"][1])),
            view_resolution=(int(meta["view_resolution"][0]), int(meta["view_resolution"][1])),
            view_every=int(meta["view_every"]),
            base_seed=int(meta["base_seed"]),
            lifd_version=str(meta["lifd_version"]),
            schema_version=int(meta["schema_version"]),
            extra=extra,
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON object stored with the episode."""
        out: dict[str, Any] = {
            "suite": self.suite,
            "task": self.task,
            "instruction": self.instruction,
            "index": self.index,
            "seed": self.seed,
            "success": self.success,
            "attempts": self.attempts,
            "steps": self.steps,
            "cameras": list(self.cameras),
            "resolution": list(self.resolution),
            "view_resolution": list(self.view_resolution),
            "view_every": self.view_every,
            "base_seed": self.base_seed,
            "lifd_version": self.lifd_version,
            "schema_version": self.schema_version,
        }
        out.update(self.extra)
        return out


class DemoReader:
    """Read-only access to a demo store with the schema's names.

    Args:
        path: the store's directory (may still be being written: see :meth:`refresh`).

    Raises:
        StoreIOError: ``path`` is not a store.
        SchemaMismatchError: the store lacks ``rgb``, ``proprio`` or ``action``.

    Example::

        demos = DemoReader("runs/demos")
        for i in demos.episodes(task="OM"):
            ep = demos.store.episode(i)          # rgb (T, H, W, 3), proprio (T, 13), ...
            steps = demos.view_steps(i)          # (S,) steps with training views
            views = demos.views(i)               # views_rgb (S, V, h, w, 3), ...
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.store = EpisodeStore.open(path)
        names = {f.name for f in self.store.fields}
        missing = sorted({"rgb", "proprio", "action"} - names)
        if missing:
            raise SchemaMismatchError(f"{os.fspath(path)} is not a demo store: no {missing}")
        self.has_views = all(n in names for n in _VIEW_FIELDS)

    def __len__(self) -> int:
        """Committed episodes."""
        return len(self.store)

    def refresh(self) -> int:
        """Picks up episodes committed since opening; returns the count."""
        return self.store.refresh()

    def meta(self, index: int) -> DemoMeta:
        """Episode ``index``'s metadata."""
        return DemoMeta.from_dict(self.store.meta(index))

    def episodes(self, *, task: str | None = None, success: bool | None = True) -> list[int]:
        """Indices of episodes of ``task`` (any when None) with the given success (any: None)."""
        out = []
        for i in range(len(self.store)):
            m = self.store.meta(i)
            if task is not None and m.get("task") != task:
                continue
            if success is not None and bool(m.get("success")) != success:
                continue
            out.append(i)
        return out

    def view_steps(self, index: int) -> NDArray[np.int64]:
        """(S,) the steps of episode ``index`` that carry training views (empty without views)."""
        if not self.has_views:
            return np.zeros(0, dtype=np.int64)
        flags = self.store.read(index, "has_views")
        return np.flatnonzero(flags).astype(np.int64)

    def views(self, index: int, steps: Sequence[int] | None = None) -> dict[str, NDArray[Any]]:
        """The training views of some steps of an episode.

        Args:
            index: the episode.
            steps: steps to read (default: :meth:`view_steps`); each must carry views.

        Returns:
            ``views_rgb`` (S, V, h, w, 3) u8, ``views_depth`` (S, V, h, w) float32 [m],
            ``intrinsics`` (S, V, 3, 3), ``extrinsics`` (S, V, 4, 4) world-from-camera, and
            ``step`` (S,) int64.

        Raises:
            UnknownFieldError: the store has no training views.
            InvalidInputError: a step without views.
        """
        if not self.has_views:
            raise UnknownFieldError("this demo store has no training views")
        chosen = self.view_steps(index) if steps is None else np.asarray(steps, dtype=np.int64)
        have = set(self.view_steps(index).tolist())
        bad = [int(s) for s in chosen if int(s) not in have]
        if bad:
            raise InvalidInputError(f"episode {index}: steps {bad} carry no training views")
        out: dict[str, NDArray[Any]] = {"step": chosen}
        for name in ("views_rgb", "views_depth", "intrinsics", "extrinsics"):
            parts = [self.store.read(index, name, int(s), int(s) + 1) for s in chosen]
            f = next(f for f in self.store.fields if f.name == name)
            arr = np.concatenate(parts) if parts else np.zeros((0, *f.shape), f.numpy_dtype)
            out[name] = arr.astype(np.float32) if name == "views_depth" else arr
        return out


def write_demo(
    store: EpisodeStore,
    meta: DemoMeta,
    steps: Mapping[str, NDArray[Any]],
    views: Mapping[str, NDArray[Any]] | None = None,
    *,
    chunk: int = 32,
) -> int:
    """Writes one demo episode in the layout of :func:`demo_fields`, as one committed episode.

    Views are given compactly, only for the steps that have them; zero filling of the other
    steps happens ``chunk`` steps at a time, so an episode never needs a full (T, V, h, w, 3)
    array in memory. On any error the half-written episode is aborted (the store keeps every
    episode committed before) and the error re-raised.

    Args:
        store: a writable store created with :func:`demo_fields`.
        meta: the episode's metadata (``meta.steps`` must be T).
        steps: ``rgb`` (T, H, W, 3) u8, ``proprio`` (T, P) f32, ``action`` (T, A) f32.
        views: ``step`` (S,) increasing step indices, ``views_rgb`` (S, V, h, w, 3) u8,
            ``views_depth`` (S, V, h, w) f16, ``intrinsics`` (S, V, 3, 3) f32, ``extrinsics``
            (S, V, 4, 4) f32 world-from-camera; required exactly when the store has views.
        chunk: steps per write.

    Returns:
        The committed episode's index.

    Raises:
        InvalidInputError: views given to a store without them or missing for one with them,
            or step indices outside the episode; plus what :meth:`EpisodeStore.extend` raises.
    """
    names = {f.name for f in store.fields}
    with_views = all(n in names for n in _VIEW_FIELDS)
    length = int(np.shape(steps["rgb"])[0])
    if meta.steps != length:
        raise InvalidInputError(f"meta.steps is {meta.steps} but rgb has {length} steps")
    if with_views != (views is not None):
        raise InvalidInputError(
            "this store has training-view fields: give views"
            if with_views
            else "this store has no training-view fields, but views were given"
        )
    at: dict[int, int] = {}
    if views is not None:
        idx = np.asarray(views["step"], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= length or np.any(np.diff(idx) <= 0)):
            raise InvalidInputError(f"view steps must increase within [0, {length}), got {idx}")
        at = {int(s): k for k, s in enumerate(idx)}
    shapes = {f.name: (f.shape, f.numpy_dtype) for f in store.fields}
    store.begin_episode(meta.to_dict())
    try:
        for lo in range(0, length, chunk):
            hi = min(length, lo + chunk)
            part: dict[str, NDArray[Any]] = {
                k: steps[k][lo:hi] for k in ("rgb", "proprio", "action")
            }
            if views is not None:
                flags = np.zeros(hi - lo, dtype=np.uint8)
                for name in _VIEW_FIELDS[1:]:
                    shape, dtype = shapes[name]
                    part[name] = np.zeros((hi - lo, *shape), dtype=dtype)
                for t in range(lo, hi):
                    k = at.get(t)
                    if k is None:
                        continue
                    flags[t - lo] = 1
                    for name in _VIEW_FIELDS[1:]:
                        part[name][t - lo] = views[name][k]
                part["has_views"] = flags
            store.extend(part)
        return store.end_episode()
    except BaseException:
        with contextlib.suppress(Exception):  # the first error is the one to report
            store.abort_episode()
        raise
