"""Stage 3: Imagine, completion with memory toward the frozen teacher (``lifd train imagine``).

Shapes: B windows, T steps per window, N LST tokens, M scene tokens, d width.

E and the teacher are frozen, so the LST of every frame and ``S*_t`` of every training-view step
come from caches (:mod:`lifd.train.cache`). Each optimiser step draws B windows of T steps
(truncated BPTT): the memory starts at zero, runs ``m_t = GRU(T_t, m_{t-1})`` over the window
with gradients through time, and at every step that has a teacher target the RF loss of eq. 6
is taken toward ``S*_t``; the window's loss is the mean over its target steps. The FiLM-only
ablation has no completion objective (:mod:`lifd.imagine.model`): this stage refuses it, and
stage 4 trains its readout (:func:`lifd.train.policy.train_policy`).

Held-out episodes are scored before and after: the loss on fixed draws and the SCI of sampled
``Ŝ_t`` against ``S*_t`` (through :mod:`lifd.sci`, the Rust core), memory carried from each
episode's first step as deployed. "Before" is the untrained flow with the training statistics
set (:mod:`lifd.imagine.model`): the targets' mean alone already brings its SCI close to the
trained one's, because the teacher's tokens share a large mean and cosine SCI weighs it; so
``before["sci_fresh"]`` also scores the Imagine before anything was set, what an Imagine that
never saw the teacher's targets gives.

Output folder: ``metrics.jsonl``, ``tb/``, ``ckpt-*/`` (resumable), ``imagine.safetensors``,
``config.yaml``, ``report.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lifd.config import LifdConfig
from lifd.config import save as save_config
from lifd.errors import ConfigError, InvalidInputError
from lifd.files import save_tensors_atomic
from lifd.imagine.model import Imagine, ImagineContext
from lifd.sci import scene_contradiction
from lifd.train.loop import train_loop
from lifd.train.options import RunOptions, StoreOptions
from lifd.train.parts import fresh_imagine, run_report, scored_episodes, setup_run
from lifd.train.statistics import set_imagine_statistics
from lifd.train.windows import TrainData, WindowBatch

__all__ = [
    "ImagineObjective",
    "ImagineRun",
    "evaluate_imagine",
    "imagine_window_loss",
    "train_imagine",
]


@dataclass
class ImagineRun:
    """What a stage-3 run did (held-out metrics before and after, steps, wall time).

    ``model`` is this process's trained Imagine (under DDP every rank holds an equal copy).
    """

    out_dir: Path
    steps: int
    before: dict[str, float]
    after: dict[str, float]
    seconds: float
    samples_per_s: float
    resumed_from: int | None = None
    model: Imagine | None = None


def imagine_window_loss(
    imagine: Imagine,
    lst: Tensor,
    target: Tensor,
    mask: Tensor,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor]:
    """The completion loss of a batch of windows, memory run through each window.

    Args:
        imagine: the model (its mode decides condition dropout).
        lst: (B, T, N, d) LST of the frames.
        target: (B, T, M, d) ``S*_t``.
        mask: (B, T) bool, the steps with a target.
        generator: randomness of ``u``, noise and dropout.

    Returns:
        ``(loss, count)``: the mean loss over target steps (a zero connected to the memory's
        parameters when there is none, so DDP and autograd still see a graph) and the number
        of target steps.
    """
    b, t = lst.shape[:2]
    if target.shape[:2] != (b, t) or mask.shape != (b, t):
        raise InvalidInputError(
            f"target {tuple(target.shape)} and mask {tuple(mask.shape)} must start with "
            f"(B, T) = {(b, t)} like lst"
        )
    memory: Tensor | None = None
    total: Tensor | None = None
    count = 0
    for i in range(t):
        memory, ctx = imagine.step(lst[:, i], memory)
        sel = mask[:, i]
        n = int(sel.sum())
        if n == 0:
            continue
        loss = imagine.loss(ctx.lst[sel], ctx.readout[sel], target[sel, i], generator=generator)
        total = loss * n if total is None else total + loss * n
        count += n
    assert memory is not None
    if total is None:
        return memory.sum() * 0.0, torch.zeros((), device=lst.device)
    return total / count, torch.tensor(float(count), device=lst.device)


class ImagineObjective(nn.Module):
    """Stage 3's objective as a module (so DDP can wrap it)."""

    def __init__(self, imagine: Imagine) -> None:
        super().__init__()
        self.imagine = imagine

    def forward(
        self, batch: WindowBatch, generator: torch.Generator
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(loss, {"targets": count})`` of one batch of windows."""
        assert batch.target is not None
        assert batch.target_mask is not None
        loss, count = imagine_window_loss(
            self.imagine, batch.lst, batch.target, batch.target_mask, generator
        )
        return loss, {"targets": count}


@torch.no_grad()
def evaluate_imagine(
    imagine: Imagine,
    data: TrainData,
    episodes: np.ndarray[Any, np.dtype[np.int64]],
    *,
    steps: int | None = None,
    seed: int = 0,
    warmup: int | None = None,
) -> dict[str, float]:
    """Held-out scores of Imagine (eval mode; the previous mode is restored).

    Whole episodes run with memory from their first step; at each step with a teacher target
    ``Ŝ_t`` is sampled (J = ``steps``, default ``imagine.euler_steps``) from a fixed seed.

    Returns:
        ``sci``: SCI of ``Ŝ_t`` against ``S*_t`` (Hungarian-matched cosine, eq. 19) over the
        target steps ``t >= warmup`` (default ``sci.warmup``; all target steps when none is that
        late), pooled over episodes; ``loss``: the completion loss with fixed noise and ``u``
        (not under ``film_only``, which has none); ``targets``: how many steps were scored.
    """
    was = imagine.training
    imagine.eval()
    device = next(imagine.parameters()).device
    batch = data.episodes_whole(episodes).to(device)
    assert batch.target is not None
    assert batch.target_mask is not None
    warm = imagine.config.sci.warmup if warmup is None else warmup
    gen = torch.Generator(device=device).manual_seed(seed)
    gen_tokens, teacher_tokens, late, losses = [], [], [], []
    memory: Tensor | None = None
    for t in range(batch.lst.shape[1]):
        memory, ctx = imagine.step(batch.lst[:, t], memory)
        sel = batch.target_mask[:, t]
        if not bool(sel.any()):
            continue
        sub = ImagineContext(ctx.lst[sel], ctx.readout[sel])
        gen_tokens.append(imagine.sample(sub, steps, generator=gen))
        teacher_tokens.append(batch.target[sel, t])
        late.append(torch.full((int(sel.sum()),), t >= warm))
        if not imagine.film_only:
            loss = imagine.loss(sub.lst, sub.readout, batch.target[sel, t], generator=gen)
            losses.append(float(loss) * int(sel.sum()))
    imagine.train(was)
    if not gen_tokens:
        raise InvalidInputError("the held-out episodes have no step with a teacher target")
    g = torch.cat(gen_tokens).double().cpu().numpy()
    s = torch.cat(teacher_tokens).double().cpu().numpy()
    keep = torch.cat(late).numpy()
    if keep.any():
        g, s = g[keep], s[keep]
    sci = scene_contradiction(g, s, warmup=0).sci
    scores = {"sci": sci, "targets": float(len(g))}
    if losses:
        scores["loss"] = sum(losses) / sum(len(x) for x in teacher_tokens)
    return scores


def train_imagine(
    config: LifdConfig,
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    encoder_path: str | os.PathLike[str] | None = None,
    teacher_path: str | os.PathLike[str] | None = None,
    options: RunOptions | None = None,
    demos: StoreOptions | None = None,
) -> ImagineRun:
    """Train Imagine toward the frozen teacher's targets on a demo store; write the run folder.

    Args:
        config: the whole config (``imagine``, ``ablation``, ``train``).
        store: the demo store (:mod:`lifd.data.schema`).
        out_dir: run folder; an existing run there is resumed when ``resume`` is True.
        encoder_path: stage-1 ``encoder.safetensors`` (None: unadapted E).
        teacher_path: stage-2 ``teacher.safetensors`` (None: an untrained teacher).
        options: how the call runs (`RunOptions`: steps, batch, checkpoints, resume,
            progress, process group, stop_after, evaluate).
        demos: how the demo store is read (`StoreOptions`: window, held-out fraction,
            language encoder, cache folder).

    Returns:
        An :class:`ImagineRun`.

    Raises:
        ConfigError: under ``ablation.film_only`` (no completion objective to train).
    """
    options = options or RunOptions()
    steps, batch_size, resume, checkpoint_every, progress, where, stop_after, evaluate = (
        options.steps,
        options.batch_size,
        options.resume,
        options.checkpoint_every,
        options.progress,
        options.where,
        options.stop_after,
        options.evaluate,
    )
    demos = demos or StoreOptions()
    window, held_out, language, cache_dir = (
        demos.window,
        demos.held_out,
        demos.language,
        demos.cache_dir,
    )
    if config.ablation.film_only:
        raise ConfigError(
            "ablation.film_only has no completion objective: its readout learns from the "
            "policy's loss, so train it with `lifd train policy` (or staged, or joint)"
        )
    started = time.perf_counter()
    run = setup_run(
        config,
        store,
        out_dir,
        where=where,
        steps=steps,
        batch_size=batch_size,
        window=window,
        encoder_path=encoder_path,
        teacher_path=teacher_path,
        with_teacher=True,
        cache_dir=cache_dir,
        language=language,
        progress=progress,
    )
    where, out, caches = run.where, run.out, run.caches
    steps, batch_size, window = run.steps, run.batch_size, run.window
    data = TrainData(caches.frames, caches.targets, held_out=held_out, seed=config.train.seed)
    imagine = fresh_imagine(config).to(where.device).train()
    held = scored_episodes(data)
    fresh = evaluate_imagine(imagine, data, held)["sci"] if evaluate else None
    set_imagine_statistics(imagine, data)
    before = evaluate_imagine(imagine, data, held) if evaluate else {}
    if fresh is not None:
        before["sci_fresh"] = fresh
    result = train_loop(
        config=config,
        objective=ImagineObjective(imagine),
        trained=imagine,
        params=[p for p in imagine.parameters() if p.requires_grad],
        batches=lambda s: data.sample(batch_size, window, s, where.rank).to(where.device),
        batch_size=batch_size,
        steps=steps,
        out=out,
        where=where,
        desc="imagine",
        state={"before": before},
        resume=resume,
        checkpoint_every=checkpoint_every,
        progress=progress,
        stop_after=stop_after,
    )
    before = result.state.get("before", before)
    after = evaluate_imagine(imagine, data, held) if evaluate else {}
    seconds = time.perf_counter() - started
    rate = result.samples / max(result.seconds, 1e-9)
    if where.is_main:
        save_tensors_atomic(imagine.state_dict(), out / "imagine.safetensors")
        save_config(config, out / "config.yaml")
        report = run_report(run, result, {}, before, after, rate, seconds)
        (out / "report.json").write_text(json.dumps(report, indent=1))
    return ImagineRun(out, steps, before, after, seconds, rate, result.resumed_from, imagine)
