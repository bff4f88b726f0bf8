"""Staged schedule: look -> teacher -> imagine -> policy, each frozen after (``lifd train staged``).

1. **look** (:func:`lifd.train.look.train_look`): LoRA + heads on multi-view geometry.
2. **teacher** (:func:`lifd.train.teacher.train_teacher`) on the demo store's training views,
   encoded by the stage-1 encoder (held-out episodes' views score it).
3. **imagine** (:func:`lifd.train.imagine.train_imagine`) toward the frozen teacher's targets.
4. **policy** (:func:`lifd.train.policy.train_policy`) on scenes of the frozen Imagine; for the
   comparison, the FiLM-only ablation's stage 4 runs beside it the same number of steps (it has
   no stage 3: its readout learns from the policy's loss, :mod:`lifd.imagine.model`).

Every stage writes its own folder under the run (``look/``, ``teacher/``, ``imagine/``,
``policy/``, ``policy-film-only/``) and is resumed there; the feature caches are shared in
``cache/``. The run's ``report.json`` (printed by the CLI) holds the proof numbers on held-out
episodes: the teacher's two-subset disagreement and collapse metrics before and after, the SCI of
generated tokens against the teacher for an untrained Imagine (``untrained``: nothing set;
``statistics_only``: the untrained flow in the targets' scaled space,
:func:`lifd.train.imagine.train_imagine`), the FiLM-only ablation and the trained Imagine, and
the policy's validation L1 before and after (and the FiLM-only policy's).
A run whose own config is ``ablation.film_only`` skips stage 3 and the comparison: its report's
``sci`` holds ``untrained`` and ``film_only`` (its readout before and after stage 4).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from lifd.config import LifdConfig, apply_overrides
from lifd.train.distributed import init_from_env
from lifd.train.imagine import train_imagine
from lifd.train.look import train_look
from lifd.train.options import RunOptions, StoreOptions
from lifd.train.parts import setup_run
from lifd.train.policy import train_policy
from lifd.train.teacher import train_teacher
from lifd.train.windows import TrainData

__all__ = ["StagedRun", "train_staged"]


@dataclass
class StagedRun:
    """The proof numbers of a staged run (also in ``report.json``).

    Attributes:
        out_dir: the run folder.
        report: ``teacher`` (before/after metrics), ``sci`` (untrained, statistics_only,
            film_only, trained), ``policy_l1`` (before, after, film_only), ``stages``
            (per-stage seconds and samples/s).
        seconds: wall time.
    """

    out_dir: Path
    report: dict[str, Any]
    seconds: float


def train_staged(
    config: LifdConfig,
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    look_steps: int | None = None,
    scene_steps: int = 4,
    options: RunOptions | None = None,
    demos: StoreOptions | None = None,
) -> StagedRun:
    """Run the four stages one after another on a demo store; write ``report.json``.

    Args:
        config: the whole config.
        store: the demo store.
        out_dir: the run folder (each stage resumes in its subfolder).
        look_steps: steps of stage 1 (default: the other stages' steps; 0 skips it: an
            unadapted E).
        scene_steps: J of the scenes the policy trains on.
        options: how every stage runs (`RunOptions`): ``steps`` of the teacher, Imagine and
            policy stages (``train.steps``), the per-step batch, resume (each stage in its
            folder), checkpoints, progress, and the process group (stages 1-2 run on rank 0
            alone, the recurrent stages on every rank).
        demos: how the demo store is read (`StoreOptions`; the same held-out split in every
            stage; the caches default to ``<out_dir>/cache``).

    Returns:
        A :class:`StagedRun`.
    """
    options = options or RunOptions()
    demos = demos or StoreOptions()
    steps, batch_size, where = options.steps, options.batch_size, options.where
    started = time.perf_counter()
    where = init_from_env() if where is None else where
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = config.train.steps if steps is None else steps
    look_steps = steps if look_steps is None else look_steps
    cache = out / "cache" if demos.cache_dir is None else Path(demos.cache_dir)
    stages: dict[str, Any] = {}

    encoder_path: Path | None = None
    if look_steps > 0:
        if where.is_main:
            run = train_look(
                config,
                out / "look",
                options=replace(options, steps=look_steps, where=None, stop_after=None),
            )
            stages["look"] = {"seconds": run.seconds, "before": run.before, "after": run.after}
        where.barrier()
        encoder_path = out / "look" / "encoder.safetensors"

    caches = setup_run(
        config,
        store,
        out,
        where=where,
        steps=steps,
        batch_size=batch_size,
        window=demos.window,
        encoder_path=encoder_path,
        teacher_path=None,
        with_teacher=False,
        cache_dir=cache,
        language=demos.language,
        progress=options.progress,
    ).caches
    data = TrainData(caches.frames, held_out=demos.held_out, seed=config.train.seed)
    views = data.view_lst(caches.views)
    train_views = [views[int(e)] for e in data.train_episodes if int(e) in views]
    held_views = [views[int(e)] for e in data.held_out_episodes if int(e) in views]
    pool = torch.cat(train_views)
    held = torch.cat(held_views) if held_views else pool
    teacher_path = out / "teacher" / "teacher.safetensors"
    if where.is_main:
        trun = train_teacher(
            config,
            out / "teacher",
            options=replace(options, steps=steps, where=None, stop_after=None),
            pool=pool.to(where.device),
            held_out_pool=[held.to(where.device)],
        )
        stages["teacher"] = {"seconds": trun.seconds}
        teacher_report = {"before": trun.before, "after": trun.after}
    where.barrier()

    common: dict[str, Any] = {
        "encoder_path": encoder_path,
        "teacher_path": teacher_path,
        "options": replace(options, steps=steps, where=where),
        "demos": replace(demos, cache_dir=cache),
    }
    runs: dict[str, Any] = {}
    film = config.ablation.film_only
    if not film:
        runs["imagine"] = train_imagine(config, store, out / "imagine", **common)
    runs["policy"] = prun = train_policy(
        config,
        store,
        out / "policy",
        imagine_path=None if film else out / "imagine" / "imagine.safetensors",
        scene_steps=scene_steps,
        **common,
    )
    if not film:
        runs["policy_film_only"] = train_policy(
            apply_overrides(config, ["ablation.film_only=true"]),
            store,
            out / "policy-film-only",
            scene_steps=scene_steps,
            **common,
        )
    for name, r in runs.items():
        stages[name] = {"seconds": r.seconds, "samples_per_s": r.samples_per_s}
    if film:
        sci = {"untrained": prun.before["sci"], "film_only": prun.after["sci"]}
        policy_l1 = {"before": prun.before["l1"], "after": prun.after["l1"]}
    else:
        irun, frun = runs["imagine"], runs["policy_film_only"]
        sci = {
            "untrained": irun.before["sci_fresh"],
            "statistics_only": irun.before["sci"],
            "film_only": frun.after["sci"],
            "trained": irun.after["sci"],
        }
        policy_l1 = {
            "before": prun.before["l1"],
            "after": prun.after["l1"],
            "film_only": frun.after["l1"],
        }

    report: dict[str, Any] = {}
    if where.is_main:
        report = {
            "steps": steps,
            "look_steps": look_steps,
            "episodes": {
                "train": len(data.train_episodes),
                "held_out": len(data.held_out_episodes),
            },
            "teacher": teacher_report,
            "sci": sci,
            "policy_l1": policy_l1,
            "stages": stages,
            "seconds": time.perf_counter() - started,
        }
        (out / "report.json").write_text(json.dumps(report, indent=1))
    return StagedRun(out, report, time.perf_counter() - started)
