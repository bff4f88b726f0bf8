"""Stage 2: the Look teacher by anchored self-distillation (``lifd train teacher``).

The encoder E is frozen, so every view of a pool of training scenes is encoded once into Local
Sense Tokens and the teacher trains on the cached tokens: each step draws scenes, a curriculum
level k (eq. 13), two anchor-containing subsets of size k, and minimises eq. 2; the EMA target
follows with the scheduled beta. Held-out scenes are scored before and after: the two-subset
disagreement (the eq. 2 loss on fixed subsets of every size) and the collapse metrics of the
targets S* (token spread across scenes, effective rank).

Output folder: ``metrics.jsonl``, ``ckpt-*/`` (resumable), ``teacher.safetensors`` (online,
predictor and EMA target), ``config.yaml``, ``report.json``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from lifd.config import LifdConfig, to_dict
from lifd.config import save as save_config
from lifd.files import save_tensors_atomic
from lifd.look.encoder import LookEncoder
from lifd.look.synthetic import synthetic_scenes
from lifd.look.teacher import (
    Teacher,
    collapse_metrics,
    curriculum_level,
    ema_beta,
    sample_subsets,
)
from lifd.train.checkpoint import restore_training, save_training
from lifd.train.options import RunOptions
from lifd.train.parts import load_module
from lifd.train.schedule import warmup_cosine

__all__ = ["TeacherRun", "encode_views", "evaluate_teacher", "train_teacher"]

_HELD_OUT_SEED = 2_000_000_000


@dataclass
class TeacherRun:
    """What a stage-2 run did (held-out metrics before and after, steps, wall time)."""

    out_dir: Path
    steps: int
    before: dict[str, float]
    after: dict[str, float]
    seconds: float
    resumed_from: int | None = None


@torch.no_grad()
def encode_views(encoder: LookEncoder, images: Tensor, chunk: int = 64) -> Tensor:
    """LST of every view, each encoded on its own.

    Args:
        encoder: the frozen E.
        images: (B, V, 3, H, W) in [0, 1], anchor first.
        chunk: images per forward pass.

    Returns:
        (B, V, N, d).
    """
    b, v = images.shape[:2]
    flat = images.reshape(b * v, *images.shape[2:])
    tokens = torch.cat([encoder.encode(flat[i : i + chunk]) for i in range(0, b * v, chunk)])
    return tokens.reshape(b, v, *tokens.shape[1:])


def _scene_pool(
    encoder: LookEncoder, config: LifdConfig, scenes: int, seed: int, desc: str, progress: bool
) -> Tensor:
    views, size = config.teacher.num_views, config.encoder.image_size
    out = []
    for start in tqdm(range(0, scenes, 8), desc=desc, disable=not progress, leave=False):
        batch = synthetic_scenes(min(8, scenes - start), views, size, seed=seed + start)
        out.append(encode_views(encoder, batch.images))
    return torch.cat(out)


@torch.no_grad()
def evaluate_teacher(teacher: Teacher, views: Tensor) -> dict[str, float]:
    """Held-out agreement and collapse metrics.

    Args:
        teacher: the teacher (put in eval mode temporarily).
        views: (B, V, N, d) encoded held-out scenes.

    Returns:
        ``disagreement`` (eq. 2 averaged over subset sizes 2..V, fixed subsets),
        ``scene_std`` and ``effective_rank`` of the targets S*.
    """
    was = teacher.training
    teacher.eval()
    gen = torch.Generator().manual_seed(0)
    n = views.shape[1]
    losses = []
    for k in range(2, n + 1):
        a, b = sample_subsets(n, k, gen)
        losses.append(float(teacher.distillation_loss(views, a, b)))
    metrics = {"disagreement": sum(losses) / len(losses)}
    metrics.update(collapse_metrics(teacher.targets(views)))
    teacher.train(was)
    return metrics


def _load_encoder(config: LifdConfig, encoder_path: str | Path | None) -> LookEncoder:
    encoder = LookEncoder(config.encoder, heads=())
    if encoder_path is not None:
        # The stage-1 file holds the heads too; E only needs the backbone, adapters and LST.
        load_module(encoder, encoder_path, "encoder")
    encoder.freeze()
    return encoder


def train_teacher(
    config: LifdConfig,
    out_dir: str | Path,
    *,
    encoder_path: str | Path | None = None,
    scenes: int = 64,
    held_out: int = 16,
    pool: Tensor | None = None,
    held_out_pool: Sequence[Tensor] | None = None,
    options: RunOptions | None = None,
) -> TeacherRun:
    """Train A_phi on cached LST of multi-view scenes and write the run folder.

    Args:
        config: the whole config (``teacher``, ``ablation.half_blind_teacher``, ``train``).
        out_dir: run folder; an existing run there is resumed when ``resume`` is True.
        encoder_path: ``encoder.safetensors`` of a stage-1 run; None uses an unadapted E.
        options: how the call runs (`RunOptions`: steps, batch, checkpoints, resume,
            progress).
        scenes: training scenes in the pool (procedural, see :mod:`lifd.look.synthetic`).
        held_out: held-out scenes.
        pool: (S, V, N, d) pre-encoded training views instead of procedural scenes.
        held_out_pool: pre-encoded held-out views (one tensor (S, V, N, d)).

    Returns:
        A :class:`TeacherRun`.
    """
    options = options or RunOptions()
    options.refuse("train_teacher", "where", "stop_after", "evaluate")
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
    seed = config.train.seed
    torch.manual_seed(seed)
    if pool is None or held_out_pool is None:
        encoder = _load_encoder(config, encoder_path)
        if pool is None:
            pool = _scene_pool(encoder, config, scenes, seed * 10_000_019, "encode", progress)
        held = (
            _scene_pool(encoder, config, held_out, _HELD_OUT_SEED, "encode held-out", progress)
            if held_out_pool is None
            else held_out_pool[0]
        )
    else:
        held = held_out_pool[0]

    teacher = Teacher(config.teacher, pool.shape[-1], half_blind=config.ablation.half_blind_teacher)
    params = [*teacher.online.parameters(), *teacher.predictor.parameters()]
    optim = torch.optim.AdamW(params, lr=config.train.lr, weight_decay=config.train.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, warmup_cosine(config, steps))
    gen = torch.Generator().manual_seed(seed)
    start, resumed_from, before = 0, None, None
    restored = restore_training(out, teacher, optim, sched) if resume else None
    if restored is not None:
        start, rng, progress_state = restored
        gen.set_state(rng)
        resumed_from, before = start, progress_state.get("before")
    if before is None:
        before = evaluate_teacher(teacher, held)

    n = pool.shape[1]
    bar = tqdm(
        range(start, steps), initial=start, total=steps, disable=not progress, desc="teacher"
    )
    with (out / "metrics.jsonl").open("a") as log, bar:
        for step in bar:
            idx = torch.randint(0, pool.shape[0], (batch_size,), generator=gen)
            k = curriculum_level(step, steps, n)
            a, b = sample_subsets(n, k, gen)
            loss = teacher.distillation_loss(pool[idx], a, b)
            optim.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            if config.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.train.grad_clip)
            optim.step()
            sched.step()
            beta = ema_beta(step, steps, config.teacher.ema_beta_start, config.teacher.ema_beta_end)
            teacher.update_target(beta)
            row = {"step": step + 1, "loss": float(loss.detach()), "k": k, "beta": beta}
            bar.set_postfix(loss=f"{row['loss']:.4f}", k=k)
            done = step + 1
            if done % checkpoint_every == 0 or done == steps:
                log.write(json.dumps(row) + "\n")
                log.flush()
                state = {"before": before, "config": to_dict(config)}
                save_training(out, done, teacher, optim, sched, gen.get_state(), state)

    after = evaluate_teacher(teacher, held)
    save_tensors_atomic(teacher.state_dict(), out / "teacher.safetensors")
    save_config(config, out / "config.yaml")
    seconds = time.perf_counter() - started
    report: dict[str, Any] = {
        "steps": steps,
        "resumed_from": resumed_from,
        "before": before,
        "after": after,
        "seconds": seconds,
        "half_blind": config.ablation.half_blind_teacher,
    }
    (out / "report.json").write_text(json.dumps(report, indent=1))
    return TeacherRun(out, steps, before, after, seconds, resumed_from)
