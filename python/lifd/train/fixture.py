"""A small procedural demo store with the schema's fields, for tests and the training benchmark.

Each episode shows a few coloured squares drifting over a grey table, seen by the policy camera
and by V training views (the anchor first: the same picture; then mirrored, transposed and
shifted pictures of the same scene, so the views agree about the scene but not about pixels).
A random square is hidden from the anchor view only, so the teacher's views know more than the
policy camera: what Imagine learns to complete. Proprioception is the squares' positions and
the step's phase; the action is the next step's displacement of the first square and a gripper
value from its colour, so a policy can learn it from the scene.

This is not the simulator: it exists so that the trainer can be tested in seconds without
MuJoCo. ``lifd data generate`` writes the real demo stores (:mod:`lifd.data.schema`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from lifd.data.schema import SCHEMA_VERSION, demo_fields
from lifd.data.store import EpisodeStore

__all__ = ["synthetic_demo_store"]

_TASKS = ("push the red block left", "stack the blue block", "touch the green block")


def _render(
    pos: NDArray[np.float64], colors: NDArray[np.uint8], size: int, view: int
) -> NDArray[np.uint8]:
    img = np.full((size, size, 3), 90, np.uint8)
    half = max(1, size // 10)
    for (x, y), c in zip(pos, colors, strict=True):
        if view == 1:
            x = 1.0 - x
        elif view == 2:
            x, y = y, x
        elif view >= 3:
            x, y = (x + 0.1 * view) % 1.0, 1.0 - y
        cx, cy = int(x * (size - 1)), int(y * (size - 1))
        img[max(cy - half, 0) : cy + half + 1, max(cx - half, 0) : cx + half + 1] = c
    return img


def synthetic_demo_store(
    path: str | os.PathLike[str],
    *,
    episodes: int = 6,
    steps: int = 12,
    resolution: int = 32,
    views: int = 3,
    view_every: int = 2,
    objects: int = 3,
    seed: int = 0,
) -> Path:
    """Write a procedural demo store (UR5e field sizes: proprio 13, action 7).

    Args:
        path: store folder to create (must not exist).
        episodes: number of episodes.
        steps: T per episode.
        resolution: image side of the policy view and the training views [px].
        views: V training views (anchor first), at least 1.
        view_every: k, views on steps ``t % k == 0``.
        objects: squares per scene (at most 4).
        seed: everything is drawn from it.

    Returns:
        The store folder.
    """
    names = ("front", "top", "back", "left", "right", "front_left", "front_right")[:views]
    fields = demo_fields("ur5e", resolution, names)
    rng = np.random.default_rng(seed)
    palette = np.array([[220, 40, 40], [40, 80, 220], [40, 200, 60], [230, 200, 40]], np.uint8)
    with EpisodeStore.create(path, fields) as store:
        for ep in range(episodes):
            task = ep % len(_TASKS)
            pos = rng.uniform(0.15, 0.85, (objects, 2))
            vel = rng.uniform(-0.03, 0.03, (objects, 2))
            colors = palette[rng.permutation(len(palette))[:objects]]
            hidden = int(rng.integers(1, objects)) if objects > 1 else -1
            rows: dict[str, list[NDArray[np.generic]]] = {f.name: [] for f in fields}
            for t in range(steps):
                shown = np.delete(pos, hidden, axis=0) if hidden >= 0 else pos
                shown_colors = np.delete(colors, hidden, axis=0) if hidden >= 0 else colors
                rows["rgb"].append(_render(shown, shown_colors, resolution, 0))
                proprio = np.zeros(13, np.float32)
                proprio[: 2 * objects] = pos.reshape(-1)
                proprio[12] = t / steps
                rows["proprio"].append(proprio)
                nxt = np.clip(pos + vel, 0.05, 0.95)
                action = np.zeros(7, np.float32)
                action[:2] = (nxt[0] - pos[0]) * 10.0
                action[6] = colors[0, 0] / 255.0
                rows["action"].append(action)
                on = t % view_every == 0
                rows["has_views"].append(np.array(on, np.uint8))
                v = np.stack([_render(pos, colors, resolution, i) for i in range(views)])
                rows["views_rgb"].append(v if on else np.zeros_like(v))
                rows["views_depth"].append(np.ones((views, resolution, resolution), np.float16))
                rows["intrinsics"].append(np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)))
                rows["extrinsics"].append(np.tile(np.eye(4, dtype=np.float32), (views, 1, 1)))
                pos = nxt
                vel = np.where((pos <= 0.05) | (pos >= 0.95), -vel, vel)
            store.begin_episode(
                {
                    "suite": "synthetic",
                    "task": f"T{task}",
                    "instruction": _TASKS[task],
                    "index": ep,
                    "seed": seed * 1000 + ep,
                    "success": True,
                    "attempts": 1,
                    "steps": steps,
                    "cameras": list(names),
                    "resolution": [resolution, resolution],
                    "view_resolution": [resolution, resolution],
                    "view_every": view_every,
                    "base_seed": seed,
                    "lifd_version": "fixture",
                    "schema_version": SCHEMA_VERSION,
                }
            )
            store.extend({k: np.stack(v) for k, v in rows.items()})
            store.end_episode()
    return Path(path)


SMALL_OVERRIDES: tuple[str, ...] = (
    "encoder.image_size=28",
    "encoder.depth=4",
    "encoder.patch_embed_depth=1",
    "encoder.dpt_layers=[0,1,2,3]",
    "teacher.view_names=[front,top,left]",
    "teacher.depth=1",
    "imagine.dit_depth=1",
    "imagine.euler_steps=2",
    "focus.iterations=2",
    "policy.hidden_sizes=[64]",
    "sci.warmup=0",
)
"""Overrides of the tiny preset that shrink every stage for tests and quick runs: 28 px frames
(N = 4 tokens), three training views (matching :func:`synthetic_demo_store`'s default), one
aggregator and one DiT block, J = 2."""
