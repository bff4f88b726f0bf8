"""The optimiser loop shared by the Imagine, policy and joint stages.

One loop: AdamW over the stage's parameters, linear warm-up and cosine decay
(:func:`lifd.train.schedule.warmup_cosine`), gradient clipping, bf16 autocast on CUDA only, a
tqdm bar with the losses, ``metrics.jsonl`` and TensorBoard scalars (:class:`RunLog`), atomic
checkpoints every ``checkpoint_every`` steps and exact resume from the newest one.

Exact resume without sampler state: the windows of step ``s`` come from ``batches(s)`` (a
function of the step only) and the generator handed to the objective is reseeded from ``(seed,
s, rank)`` before each step, so the flow noise, ``u`` and the condition dropout of step ``s`` are
the same whether or not the run was interrupted before it. The optimiser, scheduler and every
module state (EMA targets included) come back from the checkpoint.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from lifd.config import LifdConfig, to_dict
from lifd.train.checkpoint import restore_training, save_training
from lifd.train.distributed import Dist, wrap
from lifd.train.schedule import warmup_cosine
from lifd.train.tb import RunLog

__all__ = ["LoopResult", "step_generator", "train_loop"]


@dataclass
class LoopResult:
    """What the loop did.

    Attributes:
        steps: total optimiser steps (resumed ones included).
        resumed_from: the step it resumed at, or None.
        state: the progress record of the resumed checkpoint (empty for a fresh run).
        history: one row of logged scalars per step of this invocation.
        seconds: wall time of the loop.
        samples: windows (or items) processed by this invocation, over all ranks.
    """

    steps: int
    resumed_from: int | None
    state: dict[str, Any]
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0
    samples: int = 0


def step_generator(gen: torch.Generator, seed: int, step: int, rank: int) -> torch.Generator:
    """Reseed ``gen`` for one step: its draws depend on ``(seed, step, rank)`` only."""
    gen.manual_seed((seed * 1_000_003 + step) * 4099 + rank)
    return gen


def train_loop(
    *,
    config: LifdConfig,
    objective: nn.Module,
    trained: nn.Module,
    params: Sequence[nn.Parameter],
    batches: Callable[[int], Any],
    batch_size: int,
    steps: int,
    out: Path,
    where: Dist,
    desc: str,
    state: dict[str, Any] | None = None,
    resume: bool = True,
    checkpoint_every: int = 50,
    progress: bool = True,
    after_step: Callable[[int], None] | None = None,
    stop_after: int | None = None,
) -> LoopResult:
    """Optimise ``params`` under ``objective`` for ``steps`` steps.

    Args:
        config: ``train`` gives lr, weight decay, warm-up, clipping and the seed.
        objective: module whose ``forward(batch, generator)`` returns ``(loss, scalars)``;
            wrapped in DDP when several processes run.
        trained: the module whose whole state the checkpoints hold (EMA targets included).
        params: the parameters to optimise (a subset of ``trained``'s).
        batches: step -> that step's batch on this rank (already on the device).
        batch_size: items per step on one rank (for the throughput count).
        steps: total optimiser steps of the run.
        out: run folder (checkpoints, ``metrics.jsonl``, ``tb/``).
        where: the process group (:func:`lifd.train.distributed.init_from_env`).
        desc: progress-bar label.
        state: JSON-serialisable progress saved with every checkpoint (e.g. metrics before).
        resume: continue from the newest checkpoint in ``out``.
        checkpoint_every: steps between checkpoints.
        progress: show the progress bar (rank 0 only).
        after_step: called with the finished step count after each optimiser step (EMA).
        stop_after: return after this many steps of this invocation without finishing the
            run (the checkpoint of the last step is written): a deliberate interruption for
            tests of resume.

    Returns:
        A :class:`LoopResult`.
    """
    params = list(params)
    cfg = config.train
    optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, warmup_cosine(config, steps))
    gen = torch.Generator(device=where.device)
    start, resumed_from = 0, None
    saved: dict[str, Any] = {}
    restored = restore_training(out, trained, optim, sched) if resume else None
    if restored is not None:
        start, _, saved = restored
        resumed_from = start
    record = {**(state or {}), **{k: v for k, v in saved.items() if k not in ("step", "config")}}
    model = wrap(objective, where)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=where.device.type == "cuda")
    history: list[dict[str, float]] = []
    began, done_here = time.perf_counter(), 0
    bar = tqdm(
        range(start, steps),
        initial=start,
        total=steps,
        disable=not (progress and where.is_main),
        desc=desc,
    )
    with RunLog(out, enabled=where.is_main) as log, bar:
        for step in bar:
            batch = batches(step)
            with autocast:
                loss, scalars = model(batch, step_generator(gen, cfg.seed, step, where.rank))
            optim.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optim.step()
            sched.step()
            done = step + 1
            if after_step is not None:
                after_step(done)
            row = {"loss": float(loss.detach()), "lr": float(sched.get_last_lr()[0])}
            row.update({k: float(v.detach()) for k, v in scalars.items()})
            history.append(row)
            bar.set_postfix({k: f"{v:.4f}" for k, v in row.items() if k != "lr"})
            log.scalars(done, row)
            done_here += 1
            last = done == steps or (stop_after is not None and done_here >= stop_after)
            if where.is_main and (done % checkpoint_every == 0 or last):
                progress_state = {**record, "config": to_dict(config)}
                save_training(out, done, trained, optim, sched, gen.get_state(), progress_state)
            if last and done < steps:
                break
    where.barrier()
    seconds = time.perf_counter() - began
    return LoopResult(
        steps=steps,
        resumed_from=resumed_from,
        state=record,
        history=history,
        seconds=seconds,
        samples=done_here * batch_size * where.world,
    )
