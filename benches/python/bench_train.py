"""Training throughput per stage (windows/s), cached features against recomputing them, one run.

Ours: the frozen parts' outputs come from the caches of :mod:`lifd.train.cache` (LST of every
frame and ``S*_t`` for Imagine; ``Ŝ_t`` sampled once with memory from the episode start for the
policy), so a step runs only the trained parts. Baseline (the plain way): every step recomputes
what the frozen parts give, from the demo store's images: E on the window's frames and training
views and the teacher on the views (Imagine), and additionally the frozen Imagine's memory and
J-step sampler over the window (policy). Both variants train the same modules on the same
windows with AdamW; a step is forward, backward and the optimiser update. The joint schedule
has no frozen part after E and is timed on cached LST only. The one-time cost of building the
caches is printed too.

Run: ``python benches/python/bench_train.py [--preset tiny] [--batch 8] [--window 8]
[--steps 6] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from machine import describe
from torch import Tensor, nn

from lifd.config import preset
from lifd.data.store import EpisodeStore
from lifd.imagine.model import ImagineContext
from lifd.look.images import images_to_tensor
from lifd.train.cache import build_scenes, module_fingerprint
from lifd.train.distributed import Dist
from lifd.train.fixture import synthetic_demo_store
from lifd.train.imagine import ImagineObjective
from lifd.train.joint import JointBatches, JointObjective, JointParts
from lifd.train.parts import fresh_imagine, frozen_encoder, frozen_teacher, prepare_caches
from lifd.train.policy import PolicyObjective, fresh_policy
from lifd.train.windows import TrainData, WindowBatch


def steps_per_s(
    objective: nn.Module, batches: Callable[[int], Any], steps: int, warmup: int = 1
) -> float:
    """Optimiser steps per second over ``steps`` timed steps (after ``warmup`` untimed)."""
    params = [p for p in objective.parameters() if p.requires_grad]
    optim = torch.optim.AdamW(params, lr=1e-4)
    gen = torch.Generator()
    elapsed = 0.0
    for i in range(warmup + steps):
        t = time.perf_counter()
        loss, _ = objective(batches(i), gen.manual_seed(i))
        optim.zero_grad(set_to_none=True)
        torch.autograd.backward(loss)
        optim.step()
        if i >= warmup:
            elapsed += time.perf_counter() - t
    return steps / elapsed


class Recompute:
    """The baseline's batches: the same windows, frozen features recomputed from the images."""

    def __init__(
        self,
        data: TrainData,
        demo: EpisodeStore,
        encoder: nn.Module,
        teacher: nn.Module,
        size: int,
        batch: int,
        window: int,
    ) -> None:
        self.data, self.demo, self.encoder, self.teacher = data, demo, encoder, teacher
        self.size, self.batch, self.window = size, batch, window

    @torch.no_grad()
    def __call__(self, step: int) -> WindowBatch:
        cached = self.data.sample(self.batch, self.window, step)
        eps, starts = cached.episode.numpy(), cached.start.numpy()
        win = self.demo.gather_windows(eps, starts, self.window, ["rgb", "has_views"])
        rgb = images_to_tensor(win.data["rgb"], self.size)  # (B, T, 3, S, S)
        lst = self.encoder.encode(rgb.flatten(0, 1)).reshape(cached.lst.shape)
        target = torch.zeros_like(cached.target) if cached.target is not None else None
        mask = torch.from_numpy(win.data["has_views"] != 0) & cached.valid
        for b, t in mask.nonzero().tolist():
            step_t = int(starts[b]) + t
            views = self.demo.read(int(eps[b]), "views_rgb", step_t, step_t + 1)[0]
            v_lst = self.encoder.encode(images_to_tensor(views, self.size))  # (V, N, d)
            assert target is not None
            target[b, t] = self.teacher.targets(v_lst[None])[0]
        return WindowBatch(**{**vars(cached), "lst": lst, "target": target, "target_mask": mask})


class RecomputeScenes:
    """Policy baseline: the frozen Imagine runs memory and its J-step sampler on every window."""

    def __init__(self, inner: Recompute, imagine: nn.Module, steps: int) -> None:
        self.inner, self.imagine, self.steps = inner, imagine, steps

    @torch.no_grad()
    def __call__(self, step: int) -> WindowBatch:
        batch = self.inner(step)
        memory: Tensor | None = None
        scenes = []
        for t in range(batch.lst.shape[1]):
            memory, ctx = self.imagine.step(batch.lst[:, t], memory)
            scenes.append(self.imagine.sample(ImagineContext(ctx.lst, ctx.readout), self.steps))
        return WindowBatch(**{**vars(batch), "scene": torch.stack(scenes, dim=1)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--window", type=int, default=8)
    parser.add_argument("--steps", type=int, default=6, help="timed optimiser steps per row")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--scene-steps", type=int, default=4, help="J of the policy's scenes")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (shared CPUs)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    views, size = cfg.teacher.num_views, cfg.encoder.image_size
    b, t = args.batch, args.window
    print(f"machine: {describe()}")
    print(
        f"preset {args.preset}: {size} px, N = {cfg.num_tokens}, d = {cfg.d}, M = "
        f"{cfg.teacher.num_queries}, V = {views}; B = {b} windows of T = {t} steps; "
        f"{args.steps} timed steps per row"
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        store = synthetic_demo_store(
            root / "demos",
            episodes=args.episodes,
            steps=4 * t,
            resolution=size,
            views=views,
            view_every=4,
        )
        encoder, teacher = frozen_encoder(cfg, None), frozen_teacher(cfg, None)
        began = time.perf_counter()
        caches = prepare_caches(
            cfg,
            store,
            root / "cache",
            encoder,
            teacher,
            language="hashed",
            where=Dist(),
            progress=False,
        )
        imagine = fresh_imagine(cfg).eval().requires_grad_(False)
        scenes = build_scenes(
            caches.frames, imagine, module_fingerprint(imagine), steps=args.scene_steps
        )
        frames = int(EpisodeStore.open(store).lengths.sum())
        print(f"one-time cache build: {time.perf_counter() - began:.1f} s for {frames} frames")
        data = TrainData(caches.frames, caches.targets, scenes, held_out=0.0)
        demo = EpisodeStore.open(store)
        recompute = Recompute(data, demo, encoder, teacher, size, b, t)
        rows: list[tuple[str, float, float | None]] = []

        obj = ImagineObjective(fresh_imagine(cfg).train())
        ours = steps_per_s(obj, lambda s: data.sample(b, t, s), args.steps)
        base = steps_per_s(ImagineObjective(fresh_imagine(cfg).train()), recompute, args.steps)
        rows.append(("imagine", ours, base))

        norm = data.normalizer()
        pol = PolicyObjective(fresh_policy(cfg, norm).train(), cfg.policy.lambda_tv)
        ours = steps_per_s(pol, lambda s: data.sample(b, t, s), args.steps)
        pol_b = PolicyObjective(fresh_policy(cfg, norm).train(), cfg.policy.lambda_tv)
        base = steps_per_s(pol_b, RecomputeScenes(recompute, imagine, args.scene_steps), args.steps)
        rows.append((f"policy (J = {args.scene_steps})", ours, base))

        plain = TrainData(caches.frames, held_out=0.0)
        parts = JointParts(
            type(teacher)(cfg.teacher, cfg.d), fresh_imagine(cfg), fresh_policy(cfg, norm)
        ).train()
        joint_batches = JointBatches(
            plain, plain.view_lst(caches.views), b, t, args.steps + 1, 0, Dist()
        )
        ours = steps_per_s(JointObjective(parts, cfg.policy.lambda_tv), joint_batches, args.steps)
        rows.append(("joint", ours, None))

    print()
    print(f"{'stage':<18} {'ours [win/s]':>13} {'baseline [win/s]':>17} {'speed-up':>9}")
    for name, ours, base in rows:
        speed = f"{ours / base:8.1f}x" if base else "       -"
        base_s = f"{base * b:17.2f}" if base else f"{'-':>17}"
        print(f"{name:<18} {ours * b:13.2f} {base_s} {speed}")
    print(f"(windows/s = steps/s x B; frames/s = windows/s x T = {t})")
    print(
        "baseline: the frozen encoder (and teacher, and for the policy the frozen Imagine's "
        "memory and sampler) recomputed every step from the stored images"
    )


if __name__ == "__main__":
    main()
