"""Geometry pretraining of the Look encoder: ``lifd train look --recipe pretrain``.

The part VGGT's own large-scale pretraining plays for the paper, made from our worlds: one
command that

1. **generates** multi-view demo stores (RGB, depth, cameras of all seven views every
   ``view_every`` steps; :func:`lifd.data.generate.generate`, resumable) into ``OUT/data/``: one
   store per UR5e family (OM, SA, HTR, LR) and one of a MetaWorld task set (skipped, with the
   reason in the report, where MetaWorld does not import);
2. **pretrains** the encoder end to end (backbone and heads: ``train_look(full=True)``,
   no LoRA) on those stores mixed with procedural scenes (``OUT/look/``, resumable);
3. **scores** every suite's held-out episodes (a fifth of each task's episodes, never trained
   on) and procedural scenes with unseen seeds, for the random initialisation and the trained
   encoder (:func:`lifd.look.metrics.geometry_metrics`);
4. **writes** ``OUT/encoder.safetensors`` (the whole :class:`LookEncoder`),
   ``OUT/backbone.safetensors`` (its :class:`GeoVGGT` state dict, the file that ships and that
   ``encoder.weights`` loads) and ``OUT/report.json`` (recipe parameters, data seeds, git
   commit, per-suite metrics before and after, wall times, the file's SHA-256 and size).

:func:`ship_pretrained` registers ``backbone.safetensors`` under a name
(:mod:`lifd.look.registry`) with its record. Two scales: ``smoke`` (minutes; the slow test runs
it and it measures nothing) and ``cpu`` (the shipped weights' scale on a 2-core machine).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from lifd.config import LifdConfig, apply_overrides, preset
from lifd.data.generate import GenerateConfig, generate
from lifd.errors import ConfigError
from lifd.files import save_tensors_atomic
from lifd.look.encoder import LookEncoder
from lifd.look.metrics import geometry_metrics
from lifd.look.registry import PACKAGE_DIR, ShippedWeights, register_weights, sha256_file
from lifd.look.synthetic import GeometryBatch, synthetic_scenes
from lifd.train.geometry_data import StoreGeometrySource
from lifd.train.look import train_look
from lifd.train.options import RunOptions

__all__ = ["SCALES", "PretrainScale", "pretrain_config", "pretrain_look", "ship_pretrained"]

UR5E_FAMILIES: tuple[str, ...] = ("OM", "SA", "HTR", "LR")
# Procedural held-out scenes use seeds from here (stage 1's held-out seeds start at 1e9).
_PROCEDURAL_HELD_OUT = 1_500_000_000


@dataclass(frozen=True)
class PretrainScale:
    """The recipe's sizes.

    Attributes:
        name: ``smoke`` or ``cpu``.
        ur5e_demos: demos per UR5e family.
        metaworld_tasks: MetaWorld tasks (empty: none).
        metaworld_demos: demos per MetaWorld task.
        view_resolution: side of the stored training views in pixels.
        view_every: training views every k-th step.
        steps: optimiser steps.
        batch_size: scenes per step.
        views: frames per scene (the anchor first).
        procedural_weight: share of procedural scenes in each batch.
        held_out_batches: held-out batches scored per suite.
        lr: peak learning rate.
        warmup_steps: linear warm-up.
        data_seed: the generators' seed.
        seed: the training seed (initialisation, split, draws).
    """

    name: str
    ur5e_demos: int
    metaworld_tasks: tuple[str, ...]
    metaworld_demos: int
    view_resolution: int
    view_every: int
    steps: int
    batch_size: int
    views: int
    procedural_weight: float
    held_out_batches: int
    lr: float
    warmup_steps: int
    data_seed: int = 0
    seed: int = 0


SCALES: dict[str, PretrainScale] = {
    "smoke": PretrainScale(
        name="smoke",
        ur5e_demos=2,
        metaworld_tasks=("reach-v3",),
        metaworld_demos=2,
        view_resolution=56,
        view_every=25,
        steps=4,
        batch_size=2,
        views=3,
        procedural_weight=0.25,
        held_out_batches=1,
        lr=1e-3,
        warmup_steps=1,
    ),
    "cpu": PretrainScale(
        name="cpu",
        ur5e_demos=20,
        metaworld_tasks=(
            "reach-v3",
            "push-v3",
            "pick-place-v3",
            "door-open-v3",
            "drawer-open-v3",
            "drawer-close-v3",
            "button-press-topdown-v3",
            "window-open-v3",
        ),
        metaworld_demos=5,
        view_resolution=112,
        view_every=5,
        steps=1500,
        batch_size=4,
        views=4,
        procedural_weight=0.25,
        held_out_batches=4,
        lr=5e-4,
        warmup_steps=100,
    ),
}


def pretrain_config(scale: PretrainScale, base: LifdConfig | None = None) -> LifdConfig:
    """The recipe's config: ``base`` (default ``tiny``) without LoRA, from random init.

    Args:
        scale: the recipe's sizes (learning rate, warm-up, steps, batch, seed).
        base: the architecture to pretrain.
    """
    cfg = base if base is not None else preset("tiny")
    return apply_overrides(
        cfg,
        [
            "encoder.lora_rank=0",
            f"train.lr={scale.lr}",
            f"train.warmup_steps={scale.warmup_steps}",
            f"train.steps={scale.steps}",
            f"train.batch_size={scale.batch_size}",
            f"train.seed={scale.seed}",
        ],
    )


def _git_commit() -> dict[str, Any]:
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "python"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def _generate_stores(
    scale: PretrainScale, data: Path, progress: bool
) -> tuple[dict[str, Path], dict[str, Any]]:
    """The recipe's demo stores by suite label, and what was generated (or skipped, and why)."""
    size = (scale.view_resolution, scale.view_resolution)
    jobs: list[tuple[str, GenerateConfig]] = [
        (
            f"ur5e-{family}",
            GenerateConfig(
                suite="ur5e",
                tasks=(family,),
                demos=scale.ur5e_demos,
                resolution=size,
                view_every=scale.view_every,
                seed=scale.data_seed,
            ),
        )
        for family in UR5E_FAMILIES
    ]
    log: dict[str, Any] = {}
    if scale.metaworld_tasks:
        from lifd.envs.metaworld import available, unavailable_reason

        if available():
            jobs.append(
                (
                    "metaworld",
                    GenerateConfig(
                        suite="metaworld",
                        tasks=scale.metaworld_tasks,
                        demos=scale.metaworld_demos,
                        resolution=size,
                        view_every=scale.view_every,
                        seed=scale.data_seed,
                    ),
                )
            )
        else:
            reason = f"MetaWorld skipped: it does not import here ({unavailable_reason()})"
            warnings.warn(reason, stacklevel=2)
            log["metaworld"] = {"unavailable": reason}
    stores: dict[str, Path] = {}
    for label, gen in jobs:
        started = time.perf_counter()
        summary = generate(gen, data / label, progress=progress)
        stores[label] = data / label
        log[label] = {
            "suite": gen.suite,
            "tasks": list(gen.tasks),
            "demos": gen.demos,
            "seed": gen.seed,
            "view_every": gen.view_every,
            "view_resolution": list(gen.views_size),
            "written": summary.written,
            "skipped": summary.skipped,
            "failed": [list(f) for f in summary.failed],
            "seconds": time.perf_counter() - started,
        }
    return stores, log


@torch.no_grad()
def _score(encoder: LookEncoder, batches: list[GeometryBatch]) -> dict[str, float]:
    encoder.eval()
    rows = [geometry_metrics(encoder(b.images, b.query_points), b) for b in batches]
    keys = set.intersection(*(set(r) for r in rows))
    return {k: sum(r[k] for r in rows) / len(rows) for k in sorted(keys)}


def pretrain_look(
    out: str | os.PathLike[str],
    scale: str | PretrainScale = "smoke",
    *,
    base: LifdConfig | None = None,
    progress: bool = True,
    resume: bool = True,
) -> dict[str, Any]:
    """Run the geometry-pretraining recipe into ``out`` (see the module docstring).

    Args:
        out: the recipe's folder (data, the stage-1 run, the weights, the report).
        scale: ``smoke``, ``cpu`` or a :class:`PretrainScale`.
        base: the architecture (default the ``tiny`` preset); LoRA is switched off.
        progress: progress bars.
        resume: reuse stored demos and resume the training run found in ``out``.

    Returns:
        The report also written to ``out/report.json``.

    Raises:
        ConfigError: an unknown scale name.
    """
    if isinstance(scale, str):
        if scale not in SCALES:
            raise ConfigError(f"unknown pretraining scale {scale!r}; choose from {list(SCALES)}")
        scale = SCALES[scale]
    started = time.perf_counter()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    cfg = pretrain_config(scale, base)
    stores, data_log = _generate_stores(scale, root / "data", progress)
    data_seconds = time.perf_counter() - started

    size, seed = cfg.encoder.image_size, cfg.train.seed
    labels = list(stores)
    source = StoreGeometrySource(
        [stores[k] for k in labels], image_size=size, views=scale.views, held_out=0.2, seed=seed
    )
    held: dict[str, list[GeometryBatch]] = {
        label: source.held_out(scale.held_out_batches, scale.batch_size, store=i)
        for i, label in enumerate(labels)
    }
    held["procedural"] = [
        synthetic_scenes(scale.batch_size, scale.views, size, seed=_PROCEDURAL_HELD_OUT + i)
        for i in range(scale.held_out_batches)
    ]
    # train_look seeds the same way before building its encoder: this is its starting point.
    torch.manual_seed(seed)
    initial = LookEncoder(cfg.encoder)
    before = {label: _score(initial, batches) for label, batches in held.items()}

    train_started = time.perf_counter()
    run = train_look(
        cfg,
        root / "look",
        views=scale.views,
        stores=[stores[k] for k in labels],
        procedural_weight=scale.procedural_weight,
        held_out_data=[b for batches in held.values() for b in batches],
        full=True,
        options=RunOptions(
            steps=scale.steps,
            batch_size=scale.batch_size,
            resume=resume,
            progress=progress,
            checkpoint_every=max(1, min(100, scale.steps)),
        ),
    )
    train_seconds = time.perf_counter() - train_started
    trained = LookEncoder(cfg.encoder)
    trained.load_state_dict(load_file(root / "look" / "encoder.safetensors"))
    after = {label: _score(trained, batches) for label, batches in held.items()}

    shutil.copyfile(root / "look" / "encoder.safetensors", root / "encoder.safetensors")
    backbone = root / "backbone.safetensors"
    save_tensors_atomic(trained.vggt.state_dict(), backbone)
    report: dict[str, Any] = {
        "recipe": {
            "command": f"lifd train look --recipe pretrain --scale {scale.name}",
            "scale": asdict(scale),
            "preset": cfg.name,
            "trains": run.encoder.get("adaptation", {}).get("trains"),
            "held_out_fraction": 0.2,
        },
        "data_seeds": {
            "generate": scale.data_seed,
            "train": seed,
            "procedural_held_out": _PROCEDURAL_HELD_OUT,
        },
        **_git_commit(),
        "data": data_log,
        "sources": run.sources,
        "held_out": {label: {"before": before[label], "after": after[label]} for label in held},
        "seconds": {
            "data": data_seconds,
            "train": train_seconds,
            "total": time.perf_counter() - started,
        },
        "device": "cuda" if torch.cuda.is_available() else "cpu",
        "weights": {
            "file": backbone.name,
            "sha256": sha256_file(backbone),
            "bytes": backbone.stat().st_size,
        },
        "encoder": run.encoder,
    }
    (root / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def ship_pretrained(
    out: str | os.PathLike[str], name: str, folder: str | os.PathLike[str] = PACKAGE_DIR
) -> ShippedWeights:
    """Register a finished recipe's ``backbone.safetensors`` under ``name``.

    The record beside it holds the recipe, data seeds, commit, the preset it fits and the
    held-out metrics, from ``out/report.json``.

    Args:
        out: the recipe's folder.
        name: the registry name, e.g. ``lifd-tiny-geo``.
        folder: the registry folder (default the package's ``lifd/weights/``).

    Raises:
        ConfigError: ``out`` holds no finished recipe.
    """
    root = Path(out)
    try:
        report = json.loads((root / "report.json").read_text())
        recipe = report["recipe"]
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(
            f"{str(root)!r} holds no finished pretraining recipe (report.json): {exc}"
        ) from exc
    record = {
        "preset": recipe.get("preset"),
        "recipe": recipe,
        "data_seeds": report.get("data_seeds"),
        "commit": report.get("commit"),
        "dirty": report.get("dirty"),
        "held_out": report.get("held_out"),
        "seconds": report.get("seconds"),
    }
    return register_weights(root / "backbone.safetensors", name, record, folder)
