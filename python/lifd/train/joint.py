"""The Joint schedule: aggregation, RF + memory, slots and policy at once (``lifd train joint``).

Shapes: B windows, T steps per window, S view sets for distillation, V views, N LST tokens, M
scene tokens, d width, A action.

E stays frozen (its LST come from the frames and views caches); the teacher A_phi, Imagine, the
Focus readout and the Do head are optimised together under the sum of their objectives::

    L = L_distill (eq. 2, curriculum eq. 13) + L_RF (eq. 6 toward S*_t) + L_policy (eq. 8)
        (+ focus.reconstruction_weight * the slots' reconstruction loss, ours, as in Staged)

Our readings, where the paper leaves the coupling open:

- ``S*_t`` comes from the teacher's EMA target *as it is at that step* (no gradient), so the
  targets move with the teacher as in BYOL; the EMA follows the scheduled beta after each step.
- The distillation term sees S view sets drawn from training episodes independently of the
  windows (S = B), with subsets of the scheduled curriculum size k.
- The policy reads completions sampled as Staged's policy reads them: J = ``scene_steps`` Euler
  steps (Staged's default 4) of the guided field (w = the config's ``guidance_weight``) from
  noise, here with gradient, so the policy's loss also flows into the flow and the memory.
  (An earlier reading used one conditional step, J = 1, which made Joint's policy train on
  other scenes than Staged's: a confound of the Staged-vs-Joint comparison.)
- The standardisations (condition, target and scene statistics, :mod:`lifd.train.statistics`)
  are those Staged sets, computed by the same functions from the same training episodes, with
  the parts as they are at step 0 (the fresh teacher's targets; the scenes of the fresh
  Imagine with its statistics set, J = ``scene_steps``), and fixed for the run. Staged
  computes the target and scene statistics after the upstream stage is trained; Joint has no
  such point, and moving the statistics while the flow learns in their space would change the
  space it learns in.
- Under ``film_only`` (no completion objective, :mod:`lifd.imagine.model`) the RF term is absent
  (``rf`` logs 0): the readout's scene, with gradient, feeds the policy, so memory, fusion and
  readout learn from the policy's loss alone.

Held-out scores at the end: the teacher's agreement and collapse metrics, Imagine's SCI against
the trained teacher's targets and the policy's L1 on scenes sampled with J = ``scene_steps``.

Output folder: ``metrics.jsonl``, ``tb/``, ``ckpt-*/``, ``teacher.safetensors``,
``imagine.safetensors``, ``policy.safetensors``, ``model/`` (a :class:`lifd.model.LifdModel`
folder), ``config.yaml``, ``report.json``.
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
from lifd.do.policy import chunk_loss
from lifd.errors import InvalidInputError
from lifd.files import save_tensors_atomic
from lifd.imagine.flow import cfg_combine, euler_integrate
from lifd.imagine.model import Imagine, ImagineContext
from lifd.look.teacher import Teacher, curriculum_level, ema_beta, sample_subsets
from lifd.train.cache import build_scenes, build_targets, module_fingerprint
from lifd.train.distributed import Dist
from lifd.train.imagine import evaluate_imagine
from lifd.train.loop import train_loop
from lifd.train.options import RunOptions, StoreOptions
from lifd.train.parts import (
    export_model,
    fresh_imagine,
    fresh_teacher,
    run_report,
    scored_episodes,
    setup_run,
)
from lifd.train.policy import PolicyParts, chunking, evaluate_policy, fresh_policy
from lifd.train.statistics import (
    scene_cache,
    set_imagine_statistics,
    set_scene_statistics,
    store_trained_with,
    target_cache,
)
from lifd.train.teacher import evaluate_teacher
from lifd.train.windows import TrainData, WindowBatch

__all__ = ["JointBatch", "JointBatches", "JointObjective", "JointParts", "JointRun", "train_joint"]


@dataclass
class JointRun:
    """What a joint run did (held-out metrics before and after, steps, wall time)."""

    out_dir: Path
    steps: int
    before: dict[str, float]
    after: dict[str, float]
    seconds: float
    samples_per_s: float
    resumed_from: int | None = None


@dataclass(frozen=True)
class JointBatch:
    """One joint step's inputs.

    Attributes:
        windows: B windows of T steps (frames only).
        target_views: (n, V, N, d) the view LST of the windows' n training-view steps.
        target_mask: (B, T) bool, the steps ``target_views`` belong to (row-major order).
        distill_views: (S, V, N, d) view sets for the distillation term.
        subset_a: view indices of C_A (anchor first).
        subset_b: view indices of C_B.
    """

    windows: WindowBatch
    target_views: Tensor
    target_mask: Tensor
    distill_views: Tensor
    subset_a: list[int]
    subset_b: list[int]


class JointParts(nn.Module):
    """Everything the joint schedule trains: teacher, Imagine, readout and head."""

    def __init__(self, teacher: Teacher, imagine: Imagine, policy: PolicyParts) -> None:
        super().__init__()
        self.teacher = teacher
        self.imagine = imagine
        self.policy = policy


class JointObjective(nn.Module):
    """The summed objective (a module, for DDP)."""

    def __init__(
        self,
        parts: JointParts,
        lambda_tv: float,
        reconstruction_weight: float = 0.0,
        *,
        scene_steps: int = 4,
        cfg_weight: float | None = None,
    ) -> None:
        super().__init__()
        if scene_steps < 1:
            raise InvalidInputError(f"scene_steps must be >= 1, got {scene_steps}")
        self.parts = parts
        self.lambda_tv = lambda_tv
        self.reconstruction_weight = reconstruction_weight
        self.scene_steps = scene_steps
        self.cfg_weight = (
            parts.imagine.config.guidance_weight if cfg_weight is None else float(cfg_weight)
        )

    def forward(
        self, batch: JointBatch, generator: torch.Generator
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(total, {"distill", "rf", "l1", "smooth", "gripper", "recon"})`` of one step."""
        teacher, imagine, policy = self.parts.teacher, self.parts.imagine, self.parts.policy
        win = batch.windows
        distill = teacher.distillation_loss(batch.distill_views, batch.subset_a, batch.subset_b)
        b, t = win.lst.shape[:2]
        m, d = imagine.num_scene_tokens, imagine.dim
        target = win.lst.new_zeros(b, t, m, d)
        if batch.target_views.shape[0] and not imagine.film_only:
            target[batch.target_mask] = teacher.targets(batch.target_views).to(target.dtype)
        memory: Tensor | None = None
        rf: Tensor = win.lst.new_zeros(())
        count = 0
        scenes = []
        for i in range(t):
            memory, ctx = imagine.step(win.lst[:, i], memory)
            sel = batch.target_mask[:, i]
            n = 0 if imagine.film_only else int(sel.sum())
            if n:
                part = imagine.loss(
                    ctx.lst[sel], ctx.readout[sel], target[sel, i], generator=generator
                )
                rf = rf + part * n
                count += n
            scenes.append(
                _completed_scene(imagine, ctx, generator, self.scene_steps, self.cfg_weight)
            )
        rf = rf / max(count, 1)
        scene = torch.stack(scenes, dim=1)
        pred, recon = policy.predict_and_reconstruct(scene, win.proprio, win.language, generator)
        assert win.future is not None
        assert win.future_valid is not None
        act = chunk_loss(
            pred,
            policy.normalizer.action(win.future),
            lambda_tv=self.lambda_tv,
            valid=win.future_valid,
            gripper=policy.gripper(win.future),
        )
        total = distill + rf + act.total + self.reconstruction_weight * recon
        return total, {
            "distill": distill,
            "rf": rf,
            "l1": act.l1,
            "smooth": act.smoothness,
            "gripper": act.gripper,
            "recon": recon,
        }


def _completed_scene(
    imagine: Imagine,
    ctx: ImagineContext,
    generator: torch.Generator,
    steps: int,
    weight: float,
) -> Tensor:
    """``Ŝ_t``: J Euler steps of the guided field from noise, with gradient (or FiLM-only's).

    The same integration as :meth:`Imagine.sample` (``u_j = j / J``, eq. 15's guidance with
    the null condition when w > 0), on the reference path so that autograd sees it.
    """
    b = ctx.lst.shape[0]
    if imagine.film_only:
        return imagine.film_scene(ctx)
    assert imagine.dit is not None
    dit, fusion = imagine.dit, imagine.fusion
    shape = (b, imagine.num_scene_tokens, imagine.dim)
    x0 = torch.randn(shape, generator=generator, device=ctx.lst.device, dtype=ctx.lst.dtype)

    def field(x: Tensor, _j: int, u: float) -> Tensor:
        us = torch.full((b,), u, device=x.device, dtype=x.dtype)
        v_cond = imagine.velocity(x, us, ctx)
        if weight == 0.0:
            return v_cond
        v_uncond: Tensor = dit(x, imagine.time(us), fusion.null_condition(b))
        return cfg_combine(v_cond, v_uncond, weight)

    return imagine.from_flow_space(euler_integrate(field, x0, steps))


class JointBatches:
    """Step -> :class:`JointBatch` (a function of the step and rank only, for exact resume).

    Args:
        data: the frames cache with its split (windows from training episodes).
        views: episode -> (K, V, N, d) view LST (:meth:`TrainData.view_lst`).
        batch: B windows and B distillation view sets per step.
        window: T.
        steps: the run's total steps (the curriculum's schedule).
        seed: draws depend on ``(seed, step, rank)``.
        where: the process group (rank, device).
    """

    def __init__(
        self,
        data: TrainData,
        views: dict[int, Tensor],
        batch: int,
        window: int,
        steps: int,
        seed: int,
        where: Dist,
    ) -> None:
        self.data, self.views, self.batch, self.window = data, views, batch, window
        self.steps, self.seed, self.where = steps, seed, where
        train = {int(e) for e in data.train_episodes}
        self.pool = [(e, r) for e, rows in views.items() if e in train for r in range(len(rows))]
        if not self.pool:
            raise InvalidInputError("no training episode has a step with training views")
        self.num_views = next(iter(views.values())).shape[1]

    def __call__(self, step: int) -> JointBatch:
        """The inputs of optimiser step ``step`` on this rank, on its device."""
        win = self.data.sample(self.batch, self.window, step, self.where.rank)
        mask = win.view_row >= 0
        idx = mask.nonzero().tolist()
        rows = [self.views[int(win.episode[b])][int(win.view_row[b, t])] for b, t in idx]
        first = next(iter(self.views.values()))
        target_views = torch.stack(rows) if rows else first.new_zeros(0, *first.shape[1:])
        rng = np.random.default_rng([self.seed, step, self.where.rank, 13])
        picks = rng.integers(0, len(self.pool), self.batch)
        distill = torch.stack([self.views[self.pool[i][0]][self.pool[i][1]] for i in picks])
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
        k = curriculum_level(step, self.steps, self.num_views)
        a, b = sample_subsets(self.num_views, k, gen)
        dev = self.where.device
        return JointBatch(win.to(dev), target_views.to(dev), mask.to(dev), distill.to(dev), a, b)


def _held_views(views: dict[int, Tensor], episodes: np.ndarray[Any, np.dtype[np.int64]]) -> Tensor:
    rows = [views[int(e)] for e in episodes if int(e) in views]
    if not rows:
        raise InvalidInputError("no held-out episode has a step with training views")
    return torch.cat(rows)


def _evaluate(
    config: LifdConfig,
    parts: JointParts,
    caches_frames: Path,
    caches_views: Path,
    views: dict[int, Tensor],
    held: np.ndarray[Any, np.dtype[np.int64]],
    scene_steps: int,
) -> dict[str, float]:
    teacher, imagine = parts.teacher, parts.imagine
    device = next(parts.parameters()).device
    metrics = {
        f"teacher_{k}": v
        for k, v in evaluate_teacher(teacher, _held_views(views, held).to(device)).items()
    }

    def targets(x: Tensor) -> Tensor:
        out: Tensor = teacher.targets(x.to(device)).float().cpu()
        return out

    tdir = build_targets(caches_frames, caches_views, targets, module_fingerprint(teacher))
    was = imagine.training
    sdir = build_scenes(
        caches_frames,
        imagine,
        module_fingerprint(imagine),
        steps=scene_steps,
        seed=config.train.seed,
    )
    imagine.train(was)
    data = TrainData(caches_frames, tdir, sdir, held_out=0.0, seed=config.train.seed)
    metrics.update({f"imagine_{k}": v for k, v in evaluate_imagine(imagine, data, held).items()})
    metrics.update({f"policy_{k}": v for k, v in evaluate_policy(parts.policy, data, held).items()})
    return metrics


def _set_statistics(
    config: LifdConfig,
    parts: JointParts,
    frames: Path,
    views: Path,
    held_out: float,
    scene_steps: int,
    progress: bool,
) -> None:
    """Staged's three standardisations, from the parts at step 0 (module docstring)."""
    imagine, seed = parts.imagine, config.train.seed
    # FiLM-only has no target statistics (its tokens are in a space of their own), as in Staged.
    targets = None if imagine.film_only else target_cache(frames, views, parts.teacher)
    set_imagine_statistics(imagine, TrainData(frames, targets, held_out=held_out, seed=seed))
    scenes = scene_cache(frames, imagine, config, scene_steps, progress=progress)
    split = TrainData(frames, None, scenes, held_out=held_out, seed=seed)
    set_scene_statistics(parts.policy.readout, split, standardize=config.train.standardize_tokens)


def train_joint(
    config: LifdConfig,
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    encoder_path: str | os.PathLike[str] | None = None,
    scene_steps: int = 4,
    options: RunOptions | None = None,
    demos: StoreOptions | None = None,
) -> JointRun:
    """Train teacher, Imagine, slots and policy together on a demo store; write the run folder.

    Args:
        config: the whole config.
        store: the demo store.
        out_dir: run folder (resumed when ``resume``).
        encoder_path: stage-1 ``encoder.safetensors`` (None: unadapted E); E stays frozen.
        options: how the call runs (`RunOptions`: steps, batch, checkpoints, resume,
            progress, process group, stop_after, evaluate).
        demos: how the demo store is read (`StoreOptions`: window, held-out fraction,
            language encoder, cache folder).
        scene_steps: J of the completions the policy trains on and the held-out policy score
            reads (Staged's default, 4), also the scene statistics' J.

    Returns:
        A :class:`JointRun`.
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
        teacher_path=None,
        with_teacher=False,
        cache_dir=cache_dir,
        language=language,
        progress=progress,
    )
    where, out, caches, encoder = run.where, run.out, run.caches, run.encoder
    steps, batch_size, window = run.steps, run.batch_size, run.window
    data = TrainData(caches.frames, held_out=held_out, seed=config.train.seed, **chunking(config))
    views = data.view_lst(caches.views)
    teacher = fresh_teacher(config)
    parts = JointParts(teacher, fresh_imagine(config), fresh_policy(config, data.normalizer()))
    parts.to(where.device)
    # Rank 0 builds the step-0 targets and scenes caches first; the others then find them.
    stats = (config, parts, caches.frames, caches.views, held_out, scene_steps)
    if where.is_main:
        _set_statistics(*stats, progress)
    where.barrier()
    if not where.is_main:
        _set_statistics(*stats, False)
    parts.train()
    held = scored_episodes(data)

    def score() -> dict[str, float]:
        if not (evaluate and where.is_main):
            return {}
        was = parts.training
        metrics = _evaluate(config, parts, caches.frames, caches.views, views, held, scene_steps)
        parts.train(was)
        return metrics

    before = score()
    tc = config.teacher

    def ema(done: int) -> None:
        teacher.update_target(ema_beta(done - 1, steps, tc.ema_beta_start, tc.ema_beta_end))

    result = train_loop(
        config=config,
        objective=JointObjective(
            parts,
            config.policy.lambda_tv,
            config.focus.reconstruction_weight,
            scene_steps=scene_steps,
        ),
        trained=parts,
        params=[p for p in parts.parameters() if p.requires_grad],
        batches=JointBatches(data, views, batch_size, window, steps, config.train.seed, where),
        batch_size=batch_size,
        steps=steps,
        out=out,
        where=where,
        desc="joint",
        state={"before": before},
        resume=resume,
        checkpoint_every=checkpoint_every,
        progress=progress,
        after_step=ema,
        stop_after=stop_after,
    )
    before = result.state.get("before", before)
    after = score()
    seconds = time.perf_counter() - started
    rate = result.samples / max(result.seconds, 1e-9)
    if where.is_main:
        save_tensors_atomic(teacher.state_dict(), out / "teacher.safetensors")
        save_tensors_atomic(parts.imagine.state_dict(), out / "imagine.safetensors")
        save_tensors_atomic(parts.policy.state_dict(), out / "policy.safetensors")
        export_model(
            config,
            out / "model",
            encoder=encoder,
            teacher=teacher,
            imagine=parts.imagine,
            readout=parts.policy.readout,
            head=parts.policy.head,
            norm=parts.policy.normalizer,
            trained_with=store_trained_with(config, store, scene_steps, "joint"),
        )
        save_config(config, out / "config.yaml")
        report = run_report(run, result, {}, before, after, rate, seconds)
        (out / "report.json").write_text(json.dumps(report, indent=1))
    return JointRun(out, steps, before, after, seconds, rate, result.resumed_from)
