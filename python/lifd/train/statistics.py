"""The standardisations every schedule sets, computed one way, and what a model was trained with.

Three statistics standardise what the later stages read (ours; docs/design.md §3):

- the **condition** statistics (:meth:`lifd.imagine.model.Imagine.set_condition_statistics`):
  element-wise mean and spread of the training frames' LST;
- the **target** statistics (:meth:`lifd.imagine.model.Imagine.set_target_statistics`): the mean
  and scale of the teacher's targets ``S*_t`` of the training episodes;
- the **scene** statistics (:meth:`lifd.focus.slots.SceneReadout.set_scene_statistics`):
  element-wise mean and spread of the ``Ŝ_t`` that Imagine samples (J steps, w, memory carried
  from each episode's first step) on the training frames.

Staged computes each after the stage it depends on is trained (the targets of the trained
teacher, the scenes of the trained Imagine); Joint trains those stages at the same time, so it
computes them with the same functions from the same data with its parts as they are at step 0,
and keeps them fixed for the run (:mod:`lifd.train.joint`). The functions here are the one
place both schedules take them from.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor

from lifd.config import LifdConfig
from lifd.errors import LifdError
from lifd.focus.slots import SceneReadout
from lifd.imagine.model import Imagine
from lifd.look.teacher import Teacher
from lifd.policy.trained import TrainedWith
from lifd.train.cache import build_scenes, build_targets, module_fingerprint
from lifd.train.windows import TrainData

__all__ = [
    "scene_cache",
    "set_imagine_statistics",
    "set_scene_statistics",
    "store_trained_with",
    "target_cache",
]


def set_imagine_statistics(imagine: Imagine, data: TrainData) -> None:
    """Set Imagine's condition statistics and, when ``data`` has targets, its target ones.

    Args:
        imagine: the Imagine to standardise.
        data: the frames (and targets) of the demo store with its train / held-out split.
    """
    if not imagine.config.train.standardize_tokens:
        return  # train.standardize_tokens = false: the identity (the paper's model)
    if data.targets is not None:
        imagine.set_target_statistics(data.train_targets())
    imagine.set_condition_statistics(data.train_lst())


def set_scene_statistics(
    readout: SceneReadout, data: TrainData, *, standardize: bool = True
) -> None:
    """Set the Focus readout's scene statistics from ``data``'s cached ``Ŝ_t``.

    Nothing is set (the identity) under ``train.standardize_tokens = false``.
    """
    if not standardize:
        return
    readout.set_scene_statistics(data.train_scenes())


def target_cache(frames: Path, views: Path, teacher: Teacher) -> Path:
    """The targets cache of ``teacher`` (eval mode for the call; its mode is restored)."""
    device = next(teacher.parameters()).device
    was = teacher.training
    teacher.eval()

    def targets(x: Tensor) -> Tensor:
        with torch.no_grad():
            out: Tensor = teacher.targets(x.to(device)).float().cpu()
        return out

    try:
        return build_targets(frames, views, targets, module_fingerprint(teacher))
    finally:
        teacher.train(was)


def scene_cache(
    frames: Path,
    imagine: Imagine,
    config: LifdConfig,
    scene_steps: int,
    *,
    progress: bool = False,
) -> Path:
    """The scenes cache of ``imagine``: J = ``scene_steps``, the config's w, ``train.seed``."""
    was = imagine.training
    try:
        return build_scenes(
            frames,
            imagine,
            module_fingerprint(imagine),
            steps=scene_steps,
            seed=config.train.seed,
            progress=progress,
        )
    finally:
        imagine.train(was)


def store_trained_with(
    config: LifdConfig,
    store: str | os.PathLike[str],
    scene_steps: int,
    schedule: str,
) -> TrainedWith:
    """What a policy trained on ``store`` with J = ``scene_steps`` was trained with.

    The demos' suite, scene, DART noise and image sizes come from the store's first episode's
    metadata (`lifd.data.schema.DemoMeta`); a key the store does not hold is None.

    Args:
        config: the run's config (w is its ``guidance_weight``).
        store: the demo store.
        scene_steps: J of the scenes the policy trained on.
        schedule: ``staged`` or ``joint``.
    """
    from lifd.data.store import EpisodeStore

    meta: dict[str, object] = {}
    try:
        with EpisodeStore.open(store) as demos:
            if len(demos):
                meta = dict(demos.meta(0))
    except (LifdError, OSError):
        meta = {}

    def size(key: str) -> tuple[int, int] | None:
        value = meta.get(key)
        if isinstance(value, (list, tuple)) and len(value) == 2:
            return int(value[0]), int(value[1])
        return None

    noise = meta.get("action_noise")
    return TrainedWith(
        scene_steps=int(scene_steps),
        cfg_weight=float(config.guidance_weight),
        schedule=schedule,
        suite=None if meta.get("suite") is None else str(meta["suite"]),
        scene=None if meta.get("scene") is None else str(meta["scene"]),
        resolution=size("resolution"),
        view_resolution=size("view_resolution"),
        action_noise=None if not isinstance(noise, (int, float)) else float(noise),
    )
