"""Stage 1: geometric adaptation of the Look encoder (``lifd train look``).

Multi-frame batches with ground-truth cameras, depth, point maps and tracks train the LoRA
adapters and the VGGT heads under the encoder loss (paper eq. 9-11) while the backbone stays
frozen. AdamW with linear warm-up and cosine decay, gradient clipping, bf16 autocast on a GPU,
a progress bar, a JSON-lines log, atomic checkpoints every ``checkpoint_every`` steps and resume
from the newest one. Before and after training the held-out scenes are scored: every loss term,
the depth error (absolute relative) and the camera rotation error in degrees.

Output folder: ``metrics.jsonl``, ``ckpt-*/`` (resumable), and at the end ``encoder.safetensors``
(the whole :class:`LookEncoder`), ``lora.safetensors`` (the adapters alone),
``config.yaml`` and ``report.json``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from lifd.config import LifdConfig, to_dict
from lifd.config import save as save_config
from lifd.files import save_tensors_atomic
from lifd.look.encoder import LookEncoder
from lifd.look.geometry import pose_encoding_to_extrinsics_intrinsics, rotation_angle_deg
from lifd.look.losses import encoder_loss
from lifd.look.provenance import encoder_record
from lifd.look.synthetic import GeometryBatch, synthetic_scenes
from lifd.train.checkpoint import restore_training, save_training
from lifd.train.geometry_data import MixedGeometrySource, StoreGeometrySource
from lifd.train.options import RunOptions
from lifd.train.schedule import warmup_cosine

__all__ = ["LookRun", "evaluate_look", "synthetic_source", "train_look"]

# Seeds of held-out scenes start here; training scenes use seeds below it.
_HELD_OUT_SEED = 1_000_000_000

BatchSource = Callable[[int], GeometryBatch]


@dataclass
class LookRun:
    """What a stage-1 run did.

    Attributes:
        out_dir: the run folder.
        steps: optimiser steps taken in total (including resumed ones).
        before: held-out metrics before this run's first step.
        after: held-out metrics at the end.
        seconds: wall time of this invocation.
        resumed_from: the step it resumed at, or None.
        history: one row of losses per step of this invocation.
        sources: the training data's sources with their weights (the report's
            ``encoder.adaptation.data``).
        encoder: the encoder record (:mod:`lifd.look.provenance`): starting weights and
            adaptation.
    """

    out_dir: Path
    steps: int
    before: dict[str, float]
    after: dict[str, float]
    seconds: float
    resumed_from: int | None = None
    history: list[dict[str, float]] = field(default_factory=list)
    sources: list[dict[str, Any]] = field(default_factory=list)
    encoder: dict[str, Any] = field(default_factory=dict)


def _metrics(encoder: LookEncoder, batch: GeometryBatch, config: LifdConfig) -> dict[str, float]:
    enc = config.encoder
    out = encoder(batch.images, batch.query_points)
    total, parts = encoder_loss(
        out.as_dict(),
        batch.targets(),
        lambda_track=enc.lambda_track,
        lambda_conf=enc.lambda_conf,
        huber_delta=enc.huber_delta,
    )
    metrics = {"loss": float(total), **{f"loss_{k}": float(v) for k, v in parts.items()}}
    if out.depth is not None:
        valid = batch.valid
        rel = (out.depth[..., 0] - batch.depth).abs() / batch.depth.clamp(min=1e-6)
        metrics["depth_abs_rel"] = float(rel[valid].mean())
    if out.pose_enc is not None:
        hw = batch.images.shape[-2:]
        pred_e, _ = pose_encoding_to_extrinsics_intrinsics(out.pose_enc, hw)
        # Frame 0 is the world frame by construction; score the others.
        angle = rotation_angle_deg(pred_e[:, 1:, :, :3], batch.extrinsics[:, 1:, :, :3])
        metrics["rotation_error_deg"] = float(angle.mean())
    return metrics


@torch.no_grad()
def evaluate_look(
    encoder: LookEncoder, batches: list[GeometryBatch], config: LifdConfig
) -> dict[str, float]:
    """Mean held-out metrics over ``batches`` (eval mode; restores the previous mode).

    Returns:
        ``loss``, ``loss_cam/depth/pmap/track`` (the terms that ran), ``depth_abs_rel`` and
        ``rotation_error_deg`` (mean geodesic error of frames 1..S-1 against ground truth).
    """
    was_training = encoder.training
    encoder.eval()
    rows = [_metrics(encoder, b, config) for b in batches]
    encoder.train(was_training)
    return {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}


def synthetic_source(config: LifdConfig, batch_size: int, views: int) -> BatchSource:
    """The default training data: procedural scenes, a fresh seed for every step.

    The batch of step ``i`` depends only on ``config.train.seed`` and ``i``, so a resumed run
    sees the same data as an uninterrupted one.
    """
    size, seed = config.encoder.image_size, config.train.seed

    def batch(step: int) -> GeometryBatch:
        return synthetic_scenes(batch_size, views, size, seed=seed * 10_000_019 + step)

    return batch


def train_look(
    config: LifdConfig,
    out_dir: str | Path,
    *,
    views: int = 4,
    held_out: int = 2,
    data: BatchSource | None = None,
    held_out_data: list[GeometryBatch] | None = None,
    options: RunOptions | None = None,
    stores: Sequence[str | os.PathLike[str]] = (),
    procedural_weight: float | None = None,
    full: bool = False,
) -> LookRun:
    """Adapt the Look encoder geometrically and write the run folder.

    Args:
        config: the whole config; ``encoder`` sizes the model, ``train`` the optimiser.
        out_dir: run folder; an existing run there is resumed when ``resume`` is True.
        options: how the call runs (`RunOptions`: steps, batch, checkpoints, resume,
            progress).
        views: frames per scene.
        held_out: held-out batches scored before and after.
        data: step -> training batch; default procedural scenes (:mod:`lifd.look.synthetic`)
            mixed with the views of ``stores`` (:class:`lifd.train.geometry_data.
            MixedGeometrySource`).
        held_out_data: held-out batches; default the stores' held-out episodes when stores
            are given, else procedural scenes with unseen seeds.
        stores: demo stores whose training views feed stage 1 (ignored when ``data`` is given).
        procedural_weight: the share of procedural scenes in each batch, in [0, 1]; default 1
            without stores, 0 with them.
        full: train the backbone too, not only the adapters and heads
            (:meth:`LookEncoder.adaptation_parameters`): geometry pretraining.

    The report's ``encoder`` entry names the starting weights and the adaptation (steps,
    trained parameters, data sources with their weights: :mod:`lifd.look.provenance`).

    Returns:
        A :class:`LookRun` with before/after metrics.
    """
    options = options or RunOptions()
    options.refuse("train_look", "where", "stop_after", "evaluate")
    steps, batch_size, resume, checkpoint_every, progress = (
        options.steps,
        options.batch_size,
        options.resume,
        options.checkpoint_every,
        options.progress,
    )
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = config.train.steps if steps is None else steps
    batch_size = config.train.batch_size if batch_size is None else batch_size
    size = config.encoder.image_size
    seed = config.train.seed
    sources: list[dict[str, Any]] = [{"source": "given by the caller", "weight": 1.0}]
    if data is None:
        weight = procedural_weight
        if weight is None:
            weight = 0.0 if stores else 1.0
        store_source = None
        if stores:
            store_source = StoreGeometrySource(
                stores, image_size=size, views=views, held_out=0.2, seed=seed
            )
        mixed = MixedGeometrySource(
            store_source,
            procedural_weight=weight,
            batch_size=batch_size,
            views=views,
            image_size=size,
            seed=seed,
        )
        data, sources = mixed, mixed.describe()
        if held_out_data is None and store_source is not None:
            held_out_data = store_source.held_out(held_out, batch_size)
    if held_out_data is None:
        held_out_data = [
            synthetic_scenes(batch_size, views, size, seed=_HELD_OUT_SEED + i)
            for i in range(held_out)
        ]

    torch.manual_seed(seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    encoder = LookEncoder(config.encoder)
    if config.encoder.weights:
        encoder.load_backbone(config.encoder.weights)
    params = list(encoder.adaptation_parameters(full=full))
    encoder.to(device).train()
    optim = torch.optim.AdamW(params, lr=config.train.lr, weight_decay=config.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, warmup_cosine(config, steps))

    start, resumed_from, before = 0, None, None
    restored = restore_training(out, encoder, optim, sched) if resume else None
    if restored is not None:
        start, rng, progress_state = restored
        torch.set_rng_state(rng)
        resumed_from, before = start, progress_state.get("before")
    held = [_to(b, device) for b in held_out_data]
    if before is None:
        before = evaluate_look(encoder, held, config)

    history: list[dict[str, float]] = []
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")
    bar = tqdm(range(start, steps), initial=start, total=steps, disable=not progress, desc="look")
    with (out / "metrics.jsonl").open("a") as log, bar:
        for step in bar:
            batch = _to(data(step), device)
            with autocast:
                metrics_out = encoder(batch.images, batch.query_points)
                total, parts = encoder_loss(
                    metrics_out.as_dict(),
                    batch.targets(),
                    lambda_track=config.encoder.lambda_track,
                    lambda_conf=config.encoder.lambda_conf,
                    huber_delta=config.encoder.huber_delta,
                )
            optim.zero_grad(set_to_none=True)
            torch.autograd.backward(total)
            if config.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.train.grad_clip)
            optim.step()
            sched.step()
            row = {
                "step": step + 1,
                "loss": float(total.detach()),
                "lr": float(sched.get_last_lr()[0]),
            }
            row.update({f"loss_{k}": float(v.detach()) for k, v in parts.items()})
            history.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
            done = step + 1
            if done % checkpoint_every == 0 or done == steps:
                log.write(json.dumps(row) + "\n")
                log.flush()
                state = {"before": before, "config": to_dict(config)}
                save_training(out, done, encoder, optim, sched, torch.get_rng_state(), state)

    after = evaluate_look(encoder, held, config)
    save_tensors_atomic(encoder.state_dict(), out / "encoder.safetensors")
    if encoder.lora is not None:
        save_tensors_atomic(
            encoder.lora.adapter_state(), out / "lora.safetensors", encoder.lora.metadata()
        )
    save_config(config, out / "config.yaml")
    record = encoder_record(
        config.encoder.weights,
        {
            "stage": "look",
            "steps": steps,
            "trains": _trains(encoder, full=full),
            "data": sources,
        },
    )
    run = LookRun(
        out_dir=out,
        steps=steps,
        before=before,
        after=after,
        seconds=time.perf_counter() - started,
        resumed_from=resumed_from,
        history=history,
        sources=sources,
        encoder=record,
    )
    report: dict[str, Any] = {
        "steps": steps,
        "resumed_from": resumed_from,
        "device": str(device),
        "before": before,
        "after": after,
        "seconds": run.seconds,
        "encoder": record,
    }
    (out / "report.json").write_text(json.dumps(report, indent=1))
    return run


def _trains(encoder: LookEncoder, *, full: bool) -> str:
    if encoder.lora is None:
        return "backbone + heads"
    return "backbone + lora + heads" if full else "lora + heads"


def _to(batch: GeometryBatch, device: torch.device) -> GeometryBatch:
    if device.type == "cpu":
        return batch
    moved = {k: v.to(device) for k, v in vars(batch).items()}
    return GeometryBatch(**moved)
