"""Loading the frozen stages and preparing a demo store's caches for the later stages.

Each later stage starts from files of the earlier ones: ``encoder.safetensors`` (stage 1,
:mod:`lifd.train.look`), ``teacher.safetensors`` (stage 2, :mod:`lifd.train.teacher`),
``imagine.safetensors`` (stage 3, :mod:`lifd.train.imagine`). A missing file means the module as
initialised from the seed (an unadapted encoder, an untrained teacher), said on the console.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from lifd.config import LifdConfig
from lifd.do.language import LanguageEncoder
from lifd.do.policy import PolicyHead
from lifd.errors import CheckpointError
from lifd.focus.slots import SceneReadout
from lifd.imagine.model import Imagine
from lifd.look.encoder import LookEncoder
from lifd.look.provenance import stage1_record
from lifd.look.teacher import Teacher
from lifd.policy.trained import TrainedWith
from lifd.train.cache import build_frames, build_targets, module_fingerprint
from lifd.train.distributed import Dist, init_from_env
from lifd.train.loop import LoopResult
from lifd.train.windows import Normalizer, TrainData

__all__ = [
    "Caches",
    "LanguageChoice",
    "RunSetup",
    "export_model",
    "fresh_teacher",
    "frozen_encoder",
    "frozen_teacher",
    "load_module",
    "prepare_caches",
    "run_report",
    "scored_episodes",
    "setup_run",
]

LanguageChoice = Literal["minilm", "hashed"]
"""``minilm``: the packaged sentence encoder (docs/design.md §2); ``hashed``: a deterministic
stand-in for tests and machines without the package."""


def load_module(module: nn.Module, path: str | os.PathLike[str], what: str) -> None:
    """Load a safetensors state dict into ``module`` strictly.

    Raises:
        CheckpointError: the file is missing or does not fit (keys named).
    """
    try:
        state = load_file(path)
    except (OSError, ValueError, SafetensorError) as exc:
        raise CheckpointError(f"cannot read the {what} weights {str(path)!r}: {exc}") from exc
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    bad = [k for k in own if k in state and state[k].shape != own[k].shape]
    if missing or bad:
        raise CheckpointError(
            f"{str(path)!r} does not fit the {what} of this config: missing {missing[:5]}, "
            f"mis-shaped {bad[:5]}"
        )
    module.load_state_dict({k: state[k] for k in own}, strict=True)


def frozen_encoder(config: LifdConfig, path: str | os.PathLike[str] | None) -> LookEncoder:
    """E with the stage-1 weights (the heads are not needed), frozen, in eval mode."""
    torch.manual_seed(config.train.seed)
    encoder = LookEncoder(config.encoder, heads=())
    if path is not None:
        load_module(encoder, path, "encoder")
        encoder.origin = stage1_record(path)
    elif config.encoder.weights:
        encoder.load_backbone(config.encoder.weights)
    encoder.freeze()
    return encoder


def fresh_teacher(config: LifdConfig) -> Teacher:
    """A_phi initialised from ``train.seed`` (the same init whether frozen or trained jointly)."""
    torch.manual_seed(config.train.seed + 1)
    return Teacher(config.teacher, config.d, half_blind=config.ablation.half_blind_teacher)


def frozen_teacher(config: LifdConfig, path: str | os.PathLike[str] | None) -> Teacher:
    """A_phi with the stage-2 weights (online, predictor and EMA target), frozen."""
    teacher = fresh_teacher(config)
    if path is not None:
        load_module(teacher, path, "teacher")
    teacher.requires_grad_(False)
    teacher.eval()
    return teacher


def fresh_imagine(config: LifdConfig) -> Imagine:
    """Imagine initialised from ``train.seed`` (the same init for every stage and variant)."""
    torch.manual_seed(config.train.seed + 2)
    return Imagine(config)


@dataclass(frozen=True)
class Caches:
    """The cache folders of one demo store (see :mod:`lifd.train.cache`)."""

    frames: Path
    views: Path
    targets: Path | None


def prepare_caches(
    config: LifdConfig,
    store: str | os.PathLike[str],
    cache_root: Path,
    encoder: LookEncoder,
    teacher: Teacher | None,
    *,
    language: LanguageChoice,
    where: Dist,
    progress: bool,
) -> Caches:
    """Build (rank 0) or wait for (other ranks) the frames, views and targets caches.

    Args:
        config: ``encoder.image_size``, ``policy`` (language width) and
            ``train.occluded_copies``.
        store: the demo store folder.
        cache_root: where the caches live.
        encoder: the frozen E.
        teacher: the frozen teacher, or None to skip the targets.
        language: which sentence encoder gives ``e_L``.
        where: the process group.
        progress: show progress bars.

    Returns:
        The cache folders.
    """
    lang = LanguageEncoder(config.policy, backend=language)
    device = next(encoder.parameters()).device

    def encode(images: Tensor) -> Tensor:
        out: Tensor = encoder.encode(images.to(device)).float().cpu()
        return out

    def targets(views: Tensor) -> Tensor:
        assert teacher is not None
        out: Tensor = teacher.targets(views.to(device)).float().cpu()
        return out

    def build() -> Caches:
        frames, views = build_frames(
            store,
            cache_root,
            encode,
            module_fingerprint(encoder),
            config.encoder.image_size,
            lang.encode_one,
            lang.model_id,
            occluded_copies=config.train.occluded_copies,
            progress=progress,
        )
        tgt = (
            None
            if teacher is None
            else build_targets(frames, views, targets, module_fingerprint(teacher))
        )
        return Caches(frames, views, tgt)

    if where.is_main:
        caches = build()
        where.barrier()
        return caches
    where.barrier()
    return build()  # finds every folder rank 0 wrote


@dataclass(frozen=True)
class RunSetup:
    """The common start of a stage run (see :func:`setup_run`).

    Attributes:
        where: the process group.
        out: the run folder (created).
        steps, batch_size, window: the run's sizes, ``train.*`` where not given.
        encoder: the frozen E on ``where.device``.
        teacher: the frozen teacher on ``where.device``, or None when the run trains its own.
        caches: the demo store's caches (targets only with a frozen teacher).
    """

    where: Dist
    out: Path
    steps: int
    batch_size: int
    window: int
    encoder: LookEncoder
    teacher: Teacher | None
    caches: Caches


def setup_run(
    config: LifdConfig,
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    where: Dist | None,
    steps: int | None,
    batch_size: int | None,
    window: int | None,
    encoder_path: str | os.PathLike[str] | None,
    teacher_path: str | os.PathLike[str] | None,
    with_teacher: bool,
    cache_dir: str | os.PathLike[str] | None,
    language: LanguageChoice,
    progress: bool,
) -> RunSetup:
    """Start a stage run: the process group, the run folder, the sizes, frozen E and caches.

    In this order (the seeded initialisations depend on it): :func:`init_from_env` when
    ``where`` is None, ``out_dir`` created, the ``train.steps``/``batch_size``/``window``
    defaults, :func:`frozen_encoder`, :func:`frozen_teacher` (only when ``with_teacher``), then
    :func:`prepare_caches` in ``cache_dir`` (default ``<out_dir>/cache``), with progress bars on
    rank 0 only.

    Returns:
        A :class:`RunSetup`.
    """
    where = init_from_env() if where is None else where
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = config.train.steps if steps is None else steps
    batch_size = config.train.batch_size if batch_size is None else batch_size
    window = config.train.window if window is None else window
    encoder = frozen_encoder(config, encoder_path).to(where.device)
    teacher = frozen_teacher(config, teacher_path).to(where.device) if with_teacher else None
    caches = prepare_caches(
        config,
        store,
        Path(cache_dir) if cache_dir is not None else out / "cache",
        encoder,
        teacher,
        language=language,
        where=where,
        progress=progress and where.is_main,
    )
    return RunSetup(where, out, steps, batch_size, window, encoder, teacher, caches)


def scored_episodes(data: TrainData) -> np.ndarray[Any, np.dtype[np.int64]]:
    """The held-out episodes, or the training ones when none is held out."""
    return data.held_out_episodes if len(data.held_out_episodes) else data.train_episodes


def run_report(
    run: RunSetup,
    result: LoopResult,
    extra: dict[str, Any],
    before: dict[str, float],
    after: dict[str, float],
    rate: float,
    seconds: float,
) -> dict[str, Any]:
    """A stage's ``report.json``: steps, resume, device and world, ``extra``, the scores."""
    return {
        "steps": run.steps,
        "resumed_from": result.resumed_from,
        "device": str(run.where.device),
        "world_size": run.where.world,
        **extra,
        "before": before,
        "after": after,
        "samples_per_s": rate,
        "seconds": seconds,
    }


def export_model(
    config: LifdConfig,
    out: Path,
    *,
    encoder: LookEncoder,
    teacher: Teacher,
    imagine: Imagine,
    readout: SceneReadout,
    head: PolicyHead,
    norm: Normalizer,
    trained_with: TrainedWith | None = None,
) -> Path:
    """Write the trained parts as one :class:`lifd.model.LifdModel` folder (for evaluation).

    Args:
        config: the run's config.
        out: the model folder (``model.safetensors``, ``config.yaml``, ``lifd_checkpoint.json``).
        encoder: the frozen E the caches were computed with.
        teacher: the teacher whose targets Imagine learnt.
        imagine: the trained Imagine.
        readout: the trained Focus readout.
        head: the trained policy head.
        norm: the action and proprioception statistics of the training episodes.
        trained_with: what the policy was trained with (J, w, the demos' scene and image
            sizes; `lifd.train.statistics.store_trained_with`), written into the record so that
            whatever acts with the model uses it by default; None writes none.

    Returns:
        The folder.
    """
    from lifd.model import LifdModel

    model = LifdModel(config)
    model.encoder.load_state_dict(encoder.state_dict(), strict=True)
    model.encoder_origin = encoder.origin
    model.teacher.load_state_dict(teacher.state_dict(), strict=True)
    model.imagine.load_state_dict(imagine.state_dict(), strict=True)
    model.readout.load_state_dict(readout.state_dict(), strict=True)
    model.head.load_state_dict(head.state_dict(), strict=True)
    model.set_normalization(**{k: v.cpu() for k, v in norm.as_dict().items()})
    return model.save(out, trained_with=None if trained_with is None else trained_with.to_dict())
