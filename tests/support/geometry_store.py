"""A demo store whose training views are procedural scenes with exact geometry (no MuJoCo).

:func:`procedural_view_store` renders :func:`lifd.look.synthetic.synthetic_scenes` and writes
them with the demo schema's conventions (pixel-index intrinsics, world-from-camera 4x4 poses in a
world frame that is not camera 0's), so a reader of stores can be checked against the exact
depth, point maps and cameras the scenes were made with.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from lifd.data.schema import SCHEMA_VERSION, DemoMeta, demo_fields, write_demo
from lifd.data.store import EpisodeStore
from lifd.look.synthetic import GeometryBatch, synthetic_scenes

VIEWS = ("front", "top", "back", "left", "right", "front_left", "front_right")


def _world_from_anchor(seed: int) -> np.ndarray:
    """A rigid 4x4 transform: where camera 0 sits in the store's world."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.3, 2.5)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, rng.uniform(-1.0, 1.0, 3)
    return out


def procedural_view_store(
    path: Path,
    *,
    episodes: int = 3,
    steps: int = 2,
    size: int = 28,
    views: int = 7,
    tasks: tuple[str, ...] = ("A", "B"),
    names: tuple[str, ...] | None = None,
    seed: int = 0,
) -> tuple[Path, dict[tuple[int, int], GeometryBatch]]:
    """Write a demo store of procedural scenes; return it and the scene of every (episode, step).

    Every step carries training views (``view_every`` = 1); view 0 (``front``) is camera 0 of
    the scene. Episodes cycle through ``tasks``. ``names`` (default the rig's first ``views``)
    names the views in stored order; camera 0 of the scene is stored as the first of them.

    Returns:
        The store folder, and (episode, step) -> the exact one-scene :class:`GeometryBatch`.
    """
    names = VIEWS[:views] if names is None else names
    fields = demo_fields("ur5e", size, names)
    scenes: dict[tuple[int, int], GeometryBatch] = {}
    with EpisodeStore.create(path, fields) as store:
        for ep in range(episodes):
            batch = synthetic_scenes(steps, views, size, seed=seed * 1000 + ep)
            anchor = _world_from_anchor(seed * 1000 + ep)
            rgb = (batch.images.permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8).numpy()
            k = batch.intrinsics.double().numpy().copy()
            k[..., 0, 2] -= 0.5  # the schema's pixel-index convention
            k[..., 1, 2] -= 0.5
            ext = batch.extrinsics.double().numpy()  # camera-from-anchor (S, 3, 4)
            poses = np.zeros((steps, views, 4, 4))
            for t in range(steps):
                for v in range(views):
                    cam_from_anchor = np.eye(4)
                    cam_from_anchor[:3] = ext[t, v]
                    poses[t, v] = anchor @ np.linalg.inv(cam_from_anchor)
                scenes[(ep, t)] = GeometryBatch(
                    **{k_: x[t : t + 1] for k_, x in vars(batch).items()}
                )
            meta = DemoMeta(
                suite="ur5e",
                task=tasks[ep % len(tasks)],
                instruction=f"task {tasks[ep % len(tasks)]}",
                index=ep,
                seed=seed * 1000 + ep,
                success=True,
                attempts=1,
                steps=steps,
                cameras=names,
                resolution=(size, size),
                view_resolution=(size, size),
                view_every=1,
                base_seed=seed,
                lifd_version="test",
                schema_version=SCHEMA_VERSION,
            )
            write_demo(
                store,
                meta,
                {
                    "rgb": np.ascontiguousarray(rgb[:, 0]),
                    "proprio": np.zeros((steps, 13), np.float32),
                    "action": np.zeros((steps, 7), np.float32),
                },
                {
                    "step": np.arange(steps),
                    "views_rgb": rgb,
                    "views_depth": batch.depth.numpy().astype(np.float16),
                    "intrinsics": k.astype(np.float32),
                    "extrinsics": poses.astype(np.float32),
                },
            )
    return path, scenes
