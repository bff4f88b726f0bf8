"""The main job behind ``lifd demo``: demos, the Staged schedule, closed-loop evaluation, a report.

``lifd demo`` trains a small LIFD policy on CPU from scripted-expert demonstrations of one
simulated task (UR5e: OM, the block in a bowl; MetaWorld: reach) and evaluates it against the
expert and two trivially bad baselines. It runs in phases, each a small function writing into
its own folder under the run folder ``out``; a finished phase records itself in
``out/phases.json`` and is skipped when the same command runs again into the same folder (the
training stages also resume mid-way from their checkpoints):

1. ``data``: scripted-expert demos of the scale's task(s) (`lifd.data.generate`) in ``demos/``,
   UR5e ones recorded with the scale's DART noise (``DemoScale.action_noise``), so that they
   show the way back to the expert's path;
2. ``prepare``: the training store ``train-demos/``: the demos in the network's action coding
   (`lifd.do.actions`; UR5e ``tcp_relative``: the position relative to the current TCP position,
   the proprioception's rotation vector in one hemisphere; MetaWorld's actions are already
   deltas and stay ``absolute``);
3. ``look``, ``teacher``, ``imagine``, ``policy``: the four Staged stages (`lifd.train`), in
   ``train/<stage>/``, with the shared feature caches in ``train/cache/`` (holding the scale's
   occluded copies of the demos, ``DemoScale.occluded_copies``);
4. ``model``: the stages' weights assembled into one `lifd.model.LifdModel` folder ``model/``;
5. ``eval``: matched-seed closed-loop rollouts of the trained policy, the scripted expert and
   the trivially bad baselines (`HoldPolicy`, `RandomPolicy`), SCI against the frozen teacher,
   and the policy again under one level of random square occlusion (``eval/``);
6. ``report``: ``report.md``, ``report.json`` and ``plots/*.png`` (success, SCI, closest
   approach to the task objects, per-stage training numbers and wall time per phase).

Scales (``lifd demo --scale``, :data:`SCALES`): ``smoke`` runs every phase on a handful of steps
to prove the plumbing in minutes and measures nothing; ``default`` is the measured demo whose
results docs/experiments.md records. :class:`DemoScale` lists what a scale sets.

The model's config records the coding and the demonstrated gripper commands (its gripper output
snaps to them), so `lifd eval`, `lifd deploy` and `LifdPolicy` act in environment units.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from lifd.config import LifdConfig, apply_overrides, to_dict
from lifd.errors import ConfigError
from lifd.look.provenance import describe_start

__all__ = [
    "DEMO_TASKS",
    "SCALES",
    "DemoEnv",
    "DemoPolicy",
    "DemoResult",
    "DemoScale",
    "DemoSettings",
    "run_demo",
]

DEMO_TASKS: dict[str, tuple[str, ...]] = {"ur5e": ("OM",), "metaworld": ("reach-v3",)}
"""The task(s) the demo trains and evaluates, per suite."""


@dataclass(frozen=True)
class DemoScale:
    """How big a demo run is.

    Attributes:
        name: ``smoke`` or ``default``.
        demos: expert demos per task.
        look_steps: stage-1 steps (encoder adaptation), of ``look_batch`` scenes each.
        look_batch: scenes per stage-1 step.
        look_views: frames per stage-1 scene (the geometry heads make stage 1 the costliest per
            step on a CPU: one 4-frame scene takes seconds).
        teacher_steps: stage-2 steps.
        imagine_steps: stage-3 steps.
        policy_steps: stage-4 steps.
        batch_size: windows per step in stages 2-4.
        window: T, steps per training window of the recurrent stages.
        scene_steps: J of the scenes the policy trains on and acts with.
        seeds: evaluation seeds S.
        rollouts: rollouts N per task and seed.
        max_steps: rollout step limit (UR5e: well above the expert's OM demo length).
        occlusion: the occluded fraction of the policy image in the occlusion arm.
        view_every: training views every k-th demo step.
        imagine_lr: peak learning rate of stage 3 (the other stages keep ``train.lr``): the
            flow needs more optimisation than a few hundred CPU steps at 1e-3 give it.
        scene: the UR5e nuisance variation of demos and rollouts (`lifd.envs.suite`): ``plain``
            (fixed lighting, no distractors) or ``full``; MetaWorld runs always use ``full``.
        action_noise: sigma [m] of the DART noise the UR5e demos are recorded with
            (`lifd.data.generate.GenerateConfig.action_noise`); MetaWorld demos have none.
        occluded_copies: occluded copies of each demo that Imagine and the policy train on
            (``train.occluded_copies``, `lifd.train.cache.build_frames`).
    """

    name: str
    demos: int
    look_steps: int
    look_batch: int
    look_views: int
    teacher_steps: int
    imagine_steps: int
    policy_steps: int
    batch_size: int
    window: int
    scene_steps: int
    seeds: int
    rollouts: int
    max_steps: int
    occlusion: float
    view_every: int = 5
    imagine_lr: float = 3e-3
    scene: str = "plain"
    action_noise: float = 0.0
    occluded_copies: int = 0


SCALES: dict[str, DemoScale] = {
    "smoke": DemoScale(
        name="smoke",
        demos=2,
        look_steps=1,
        look_batch=1,
        look_views=2,
        teacher_steps=2,
        imagine_steps=2,
        policy_steps=2,
        batch_size=2,
        window=4,
        scene_steps=2,
        seeds=1,
        rollouts=1,
        max_steps=12,
        occlusion=0.3,
        action_noise=0.02,
        occluded_copies=1,
    ),
    "default": DemoScale(
        name="default",
        demos=180,
        look_steps=4,
        look_batch=1,
        look_views=2,
        teacher_steps=150,
        imagine_steps=1000,
        policy_steps=2000,
        batch_size=16,
        window=8,
        scene_steps=4,
        seeds=4,
        rollouts=5,
        max_steps=90,
        occlusion=0.3,
        action_noise=0.02,
        occluded_copies=1,
    ),
}
"""The named scales of ``lifd demo --scale``."""


@dataclass(frozen=True)
class DemoSettings:
    """One demo run.

    Attributes:
        out: the run folder.
        scale: the scale.
        suite: ``ur5e`` or ``metaworld``.
        seed: seed of the demos, the training and the evaluation's base seed offset.
        config: the model config (the suite's proprio/action widths are set by the demo).
        workers: processes for demo generation and rollouts.
        language: the sentence encoder (``minilm``; ``hashed`` for machines without it).
        progress: show progress bars.
    """

    out: Path
    scale: DemoScale
    suite: str = "ur5e"
    seed: int = 0
    config: LifdConfig = field(default_factory=lambda: _tiny())
    workers: int = 2
    language: str = "minilm"
    progress: bool = True

    def __post_init__(self) -> None:
        """Check the suite, the seed, the worker count and the language encoder."""
        if self.suite not in DEMO_TASKS:
            raise ConfigError(f"--suite must be one of {sorted(DEMO_TASKS)}, got {self.suite!r}")
        for name, low in (("seed", 0), ("workers", 1)):
            value: object = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"--{name} must be an integer >= {low}, got {value!r}")
        if self.language not in ("minilm", "hashed"):
            raise ConfigError(f"language must be 'minilm' or 'hashed', got {self.language!r}")

    @property
    def tasks(self) -> tuple[str, ...]:
        """The suite's demo task(s)."""
        return DEMO_TASKS[self.suite]

    @property
    def scene(self) -> str:
        """The scene setting of demos and rollouts: the scale's on UR5e, ``full`` on MetaWorld."""
        return self.scale.scene if self.suite == "ur5e" else "full"

    @property
    def coding(self) -> str:
        """The network's action coding (`lifd.do.actions`): UR5e ``tcp_relative``."""
        return "tcp_relative" if self.suite == "ur5e" else "absolute"


def _tiny() -> LifdConfig:
    from lifd.config import preset

    return preset("tiny")


@dataclass(frozen=True)
class DemoPolicy:
    """The trained demo policy as a picklable `lifd.eval.policies.PolicyFactory`.

    Attributes:
        model: the model folder (its config carries the action coding).
        steps: J of the Imagine sampler.
        language: the sentence encoder it was trained with.
    """

    model: str
    steps: int
    language: str = "minilm"

    def __call__(self, env: object) -> Any:  # noqa: ANN401 - a lifd.eval.policies.Policy
        """The policy for one environment (noise seeded; re-seeded at every reset)."""
        del env
        from lifd.do.language import LanguageEncoder
        from lifd.policy.agent import LifdPolicy
        from lifd.policy.checkpoint import load_model

        model = load_model(self.model)
        backend: Any = self.language
        language = LanguageEncoder(model.config.policy, backend=backend)
        return LifdPolicy(model, steps=self.steps, language=language, seed=0)


@dataclass(frozen=True)
class DemoEnv:
    """`lifd.eval.envs.EnvSpec` with the demo's step limit in MetaWorld too (picklable).

    Attributes:
        spec: the environment recipe (UR5e takes ``max_steps`` itself).
        max_steps: the MetaWorld step limit (the benchmark's own is 500).
    """

    spec: Any
    max_steps: int

    def make(self, task: str) -> Any:  # noqa: ANN401 - a lifd.eval.envs.SuiteEvalEnv
        """A fresh environment for ``task``."""
        env = self.spec.make(task)
        if self.spec.suite == "metaworld":
            from lifd.envs.metaworld.env import MetaWorldEnv

            old = env.env
            env.env = MetaWorldEnv(env.task, replace(old.config, max_steps=self.max_steps))
            old.close()
            env.max_steps = self.max_steps
        return env


# --------------------------------------------------------------------------------------------
# Phases.
# --------------------------------------------------------------------------------------------


class _Phases:
    """``out/phases.json``: the finished phases with their seconds and results."""

    def __init__(self, out: Path, echo: Callable[[str], None]) -> None:
        self.echo = echo
        self.path = out / "phases.json"
        self.done: dict[str, dict[str, Any]] = (
            json.loads(self.path.read_text()) if self.path.is_file() else {}
        )

    def run(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        if name in self.done:
            self.echo(f"[demo] {name}: done before, skipped")
            done: dict[str, Any] = self.done[name]["result"]
            return done
        self.echo(f"[demo] {name} ...")
        start = time.perf_counter()
        result = fn()
        self.done[name] = {"seconds": time.perf_counter() - start, "result": result}
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.done, indent=1))
        os.replace(tmp, self.path)
        return result

    def seconds(self) -> dict[str, float]:
        return {k: float(v["seconds"]) for k, v in self.done.items()}


def _noise_note(s: DemoSettings) -> str:
    sc, parts = s.scale, []
    if sc.action_noise > 0 and s.suite == "ur5e":
        parts.append(f"recorded with {100 * sc.action_noise:g} cm DART noise")
    if sc.occluded_copies:
        parts.append(
            f"{sc.occluded_copies} occluded cop{'y' if sc.occluded_copies == 1 else 'ies'} each"
        )
    return "".join(f"; {p}" for p in parts)


def _config(s: DemoSettings) -> LifdConfig:
    from lifd.envs.suite import get_suite

    suite = get_suite(s.suite)
    sets = [
        f"policy.proprio_dim={suite.proprio_dim}",
        f"policy.action_dim={suite.action_dim}",
        f"train.seed={s.seed}",
        f"train.window={s.scale.window}",
        f"train.occluded_copies={s.scale.occluded_copies}",
        f"policy.action_coding={s.coding}",
    ]
    return apply_overrides(s.config, sets)


def phase_data(s: DemoSettings) -> dict[str, Any]:
    """Generate the demos into ``out/demos`` (resumed by `lifd.data.generate`)."""
    from lifd.data.generate import GenerateConfig, generate

    size = s.config.encoder.image_size
    cfg = GenerateConfig(
        suite=s.suite,
        tasks=s.tasks,
        demos=s.scale.demos,
        resolution=(size, size),
        view_every=s.scale.view_every,
        workers=min(s.workers, s.scale.demos),
        seed=s.seed,
        scene=s.scene,
        action_noise=s.scale.action_noise if s.suite == "ur5e" else 0.0,
    )
    summary = generate(cfg, s.out / "demos", progress=s.progress)
    if summary.failed:
        raise ConfigError(f"the expert failed demos {summary.failed}; try another --seed")
    from lifd.data.store import EpisodeStore

    with EpisodeStore.open(s.out / "demos") as store:
        lengths = [int(n) for n in store.lengths]
    return {"episodes": len(lengths), "steps": sum(lengths), "mean_length": float(np.mean(lengths))}


def phase_prepare(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Write ``out/train-demos``: the demos in the network's action coding (module doc)."""
    import shutil

    from lifd.data.store import EpisodeStore
    from lifd.do.actions import ActionCoding

    coding = ActionCoding(cfg.policy)
    src, dst = s.out / "demos", s.out / "train-demos"
    if dst.exists():
        shutil.rmtree(dst)
    with EpisodeStore.open(src) as store, EpisodeStore.create(dst, store.fields) as out:
        names = [f.name for f in store.fields]
        for i in range(len(store)):
            steps = {n: np.asarray(store.read(i, n)) for n in names}
            steps["proprio"], steps["action"] = coding.encode(steps["proprio"], steps["action"])
            out.begin_episode(store.meta(i))
            out.extend(steps)
            out.end_episode()
        count = len(store)
    return {"episodes": count, "action_coding": cfg.policy.action_coding}


def _train(s: DemoSettings, steps: int) -> dict[str, Any]:
    """Shared keyword arguments of the recurrent stages, ``steps`` optimiser steps."""
    from lifd.train.distributed import init_from_env
    from lifd.train.options import RunOptions, StoreOptions
    from lifd.train.parts import LanguageChoice

    root = s.out / "train"
    return {
        "encoder_path": root / "look" / "encoder.safetensors",
        "options": RunOptions(
            steps=steps,
            batch_size=s.scale.batch_size,
            checkpoint_every=100,
            progress=s.progress,
            where=init_from_env(),
        ),
        "demos": StoreOptions(
            window=s.scale.window,
            language=cast("LanguageChoice", s.language),  # checked by DemoSettings
            cache_dir=root / "cache",
        ),
    }


def phase_look(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 1: adapt the tiny encoder on procedural multi-view scenes."""
    from lifd.train.look import train_look
    from lifd.train.options import RunOptions

    run = train_look(
        cfg,
        s.out / "train" / "look",
        views=s.scale.look_views,
        held_out=1,
        options=RunOptions(
            steps=s.scale.look_steps,
            batch_size=s.scale.look_batch,
            checkpoint_every=100,
            progress=s.progress,
        ),
    )
    keys = ("loss", "depth_abs_rel", "rotation_error_deg")
    return {
        "before": {k: run.before.get(k) for k in keys},
        "after": {k: run.after.get(k) for k in keys},
        "encoder": run.encoder,
    }


def phase_teacher(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 2: the teacher on the demos' training views (held-out episodes score it)."""
    import torch

    from lifd.train.options import RunOptions
    from lifd.train.parts import frozen_encoder, prepare_caches
    from lifd.train.teacher import train_teacher
    from lifd.train.windows import TrainData

    kw = _train(s, s.scale.teacher_steps)
    encoder = frozen_encoder(cfg, kw["encoder_path"])
    caches = prepare_caches(
        cfg,
        s.out / "train-demos",
        kw["demos"].cache_dir,
        encoder,
        None,
        language=kw["demos"].language,
        where=kw["options"].where,
        progress=s.progress,
    )
    data = TrainData(caches.frames, held_out=0.2, seed=cfg.train.seed)
    views = data.view_lst(caches.views)
    pool = torch.cat([views[int(e)] for e in data.train_episodes if int(e) in views])
    held_list = [views[int(e)] for e in data.held_out_episodes if int(e) in views]
    held = torch.cat(held_list) if held_list else pool
    run = train_teacher(
        cfg,
        s.out / "train" / "teacher",
        options=RunOptions(
            steps=s.scale.teacher_steps,
            batch_size=s.scale.batch_size,
            checkpoint_every=100,
            progress=s.progress,
        ),
        pool=pool,
        held_out_pool=[held],
    )
    return {"before": run.before, "after": run.after, "view_scenes": int(pool.shape[0])}


def phase_imagine(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 3: Imagine toward the frozen teacher's targets."""
    from lifd.train.imagine import train_imagine

    run = train_imagine(
        replace(cfg, train=replace(cfg.train, lr=s.scale.imagine_lr)),
        s.out / "train-demos",
        s.out / "train" / "imagine",
        teacher_path=s.out / "train" / "teacher" / "teacher.safetensors",
        **_train(s, s.scale.imagine_steps),
    )
    return {"before": run.before, "after": run.after}


def phase_policy(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 4: Focus and Do on the frozen Imagine's scenes."""
    from lifd.train.policy import train_policy

    run = train_policy(
        _with_gripper_levels(s, cfg),
        s.out / "train-demos",
        s.out / "train" / "policy",
        teacher_path=s.out / "train" / "teacher" / "teacher.safetensors",
        imagine_path=s.out / "train" / "imagine" / "imagine.safetensors",
        scene_steps=s.scale.scene_steps,
        **_train(s, s.scale.policy_steps),
    )
    return {"before": run.before, "after": run.after, "samples_per_s": run.samples_per_s}


def _with_gripper_levels(s: DemoSettings, cfg: LifdConfig) -> LifdConfig:
    """``cfg`` with the training demos' gripper commands as ``policy.gripper_levels``."""
    from lifd.do.actions import with_store_gripper_levels

    return with_store_gripper_levels(cfg, s.out / "train-demos")


def phase_model(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Assemble the stages' weights into one model folder ``out/model``."""
    from safetensors.torch import load_file

    from lifd.look.provenance import stage1_record
    from lifd.model import LifdModel
    from lifd.train.parts import load_module
    from lifd.train.statistics import store_trained_with

    cfg = _with_gripper_levels(s, cfg)
    levels = cfg.policy.gripper_levels
    root = s.out / "train"
    model = LifdModel(cfg)
    load_module(model.encoder, root / "look" / "encoder.safetensors", "encoder")
    model.encoder_origin = stage1_record(root / "look" / "encoder.safetensors")
    load_module(model.teacher, root / "teacher" / "teacher.safetensors", "teacher")
    load_module(model.imagine, root / "imagine" / "imagine.safetensors", "Imagine")
    parts = load_file(root / "policy" / "policy.safetensors")
    for prefix, module in (("readout.", model.readout), ("head.", model.head)):
        module.load_state_dict(
            {k[len(prefix) :]: v for k, v in parts.items() if k.startswith(prefix)}
        )
    model.set_normalization(
        action_mean=parts["action_mean"],
        action_std=parts["action_std"],
        proprio_mean=parts["proprio_mean"],
        proprio_std=parts["proprio_std"],
    )
    trained = store_trained_with(cfg, s.out / "train-demos", s.scale.scene_steps, "staged")
    path = model.save(s.out / "model", trained_with=trained.to_dict())
    return {
        "path": str(path),
        "parameters": sum(p.numel() for p in model.parameters()),
        "gripper_levels": list(levels),
    }


def phase_eval(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Closed-loop rollouts with matched seeds: the policy, the expert, the two baselines."""
    from lifd.eval.envs import EnvSpec
    from lifd.eval.policies import PolicySpec
    from lifd.eval.report import summarize
    from lifd.eval.rollout import Perturbation
    from lifd.eval.runner import evaluate
    from lifd.policy.checkpoint import CheckpointTeacher

    del cfg
    size = s.config.encoder.image_size
    spec = EnvSpec(
        suite=s.suite,
        resolution=(size, size),
        view_resolution=(size, size),
        max_steps=s.scale.max_steps if s.suite == "ur5e" else None,
        scene=s.scene,
    )
    env = DemoEnv(spec, s.scale.max_steps)
    model = str(s.out / "model")
    lifd = DemoPolicy(model, s.scale.scene_steps, s.language)
    common: dict[str, Any] = {
        "env": env,
        "seeds": s.scale.seeds,
        "rollouts": s.scale.rollouts,
        "teacher": CheckpointTeacher(model),
        "workers": s.workers,
        "progress": s.progress,
    }
    methods: dict[str, Any] = {
        "lifd": lifd,
        "expert": PolicySpec("expert"),
        "hold": PolicySpec("hold"),
        "random": PolicySpec("random"),
    }
    clean = evaluate(methods, s.tasks, **common)
    occluded = evaluate(
        {"lifd": lifd},
        s.tasks,
        perturbations=(Perturbation(occlusion=s.scale.occlusion),),
        **common,
    )
    summary = summarize([*clean, *occluded], suite=s.suite, seeds=s.scale.seeds)
    (s.out / "eval").mkdir(parents=True, exist_ok=True)
    (s.out / "eval" / "rollouts.json").write_text(
        json.dumps(summary, indent=1, allow_nan=False) + "\n"
    )
    return {
        "groups": [{k: g[k] for k in ("method", "label", "average")} for g in summary["groups"]]
    }


def _group(groups: list[dict[str, Any]], method: str, label: str = "none") -> dict[str, Any]:
    for g in groups:
        if g["method"] == method and g["label"] == label:
            return g
    raise ConfigError(f"no evaluation group {method!r} / {label!r}")


def _cm(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    return f"{stat['mean']:.1f}" + ("" if se is None else f" ± {se:.1f}")


def _pct(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    tail = "" if se is None else f" ± {100 * se:.1f}"
    return f"{100 * stat['mean']:.1f}{tail}"


def _num(value: object, digits: int = 3) -> str:
    if isinstance(value, Mapping):
        value = value.get("mean")
    return "-" if value is None else f"{float(value):.{digits}f}"  # type: ignore[arg-type]


def phase_report(s: DemoSettings, phases: _Phases, wall: float) -> dict[str, Any]:
    """Write ``report.md``, ``report.json`` and ``plots/`` from the phases' results."""
    from lifd.eval.plots import bar_plot, stepwise_plot
    from lifd.eval.report import markdown_table

    res = {k: v["result"] for k, v in phases.done.items()}
    groups = res["eval"]["groups"]
    rows = json.loads((s.out / "eval" / "rollouts.json").read_text())
    occ_label = f"occlusion {s.scale.occlusion:.0%}"
    arms = [("lifd", "none"), ("lifd", occ_label), ("expert", "none"), ("hold", "none")]
    arms.append(("random", "none"))
    table = []
    for method, label in arms:
        avg = _group(groups, method, label)["average"]
        near = avg.get("closest_approach_cm")
        table.append([method, label, _pct(avg["success"]), _num(avg["sci"]), _cm(near)])
    policy = _group(groups, "lifd")["average"]["success"]["mean"]
    baseline = max(_group(groups, m)["average"]["success"]["mean"] for m in ("hold", "random"))
    verdict = {"policy_success": policy, "best_trivial_baseline": baseline}
    verdict["well_above_baselines"] = bool(policy >= baseline + 0.3)

    plots = s.out / "plots"
    bar_plot(
        plots / "success.png",
        [f"{m}\n{lab}" for m, lab in arms],
        {
            "success %": (
                [
                    100 * (_group(groups, m, lab)["average"]["success"]["mean"] or 0)
                    for m, lab in arms
                ],
                [
                    100 * (_group(groups, m, lab)["average"]["success"]["se"] or 0)
                    for m, lab in arms
                ],
            )
        },
        ylabel="success %",
        title=f"{s.suite} {','.join(s.tasks)}: closed-loop success",
    )
    curves: dict[str, Any] = {}
    for label in ("none", occ_label):
        steps = [
            r["stepwise_sci"]
            for r in rows["rollouts"]
            if r["method"] == "lifd" and r["stepwise_sci"] and _label(r["perturbation"]) == label
        ]
        if steps:
            horizon = min(len(c) for c in steps)
            curves[f"lifd, {label}"] = np.mean([c[:horizon] for c in steps], axis=0)
    if curves:
        stepwise_plot(plots / "sci.png", curves, title="stepwise SCI_t against the teacher")

    timing = phases.seconds()
    report = {
        "scale": asdict(s.scale),
        "suite": s.suite,
        "tasks": list(s.tasks),
        "seed": s.seed,
        "preset": s.config.name,
        "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "seconds": {**timing, "total": max(wall, sum(timing.values()))},
        "results": res,
        "verdict": verdict,
    }
    (s.out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    lines = _markdown(s, report, table, markdown_table)
    (s.out / "report.md").write_text("\n".join(lines) + "\n")
    return {**verdict, "table": table}


def _encoder_note(record: Mapping[str, Any] | None) -> str:
    """One sentence: the encoder's starting weights and its stage-1 adaptation."""
    if not record:
        return "Encoder: starting weights not recorded (a run of an older lifd)."
    start = record.get("start") or {}
    if start.get("kind") == "random init":
        begin = "random init (no geometry-pretrained weights)"
    elif start.get("kind") == "file":
        begin = f"`{start.get('path')}` (sha256 {str(start.get('sha256'))[:12]})"
    elif start.get("kind") == "shipped":
        begin = f"{describe_start(start)} (geometry-pretrained by lifd)"
    else:
        begin = str(start)
    how = record.get("adaptation") or {}
    data = ", ".join(
        f"{d.get('source')}{' ' + str(d['path']) if 'path' in d else ''} (weight {d.get('weight')})"
        for d in how.get("data", [])
    )
    return (
        f"Encoder: starts from {begin}; stage 1 adapted its {how.get('trains', '?')} for "
        f"{how.get('steps', '?')} steps on {data or 'unrecorded data'}."
    )


_SCENE_NOTE = {"plain": ": fixed lighting, no distractors"}


def _label(pert: Mapping[str, Any]) -> str:
    occ = float(pert.get("occlusion") or 0.0)
    return f"occlusion {occ:.0%}" if occ > 0 else "none"


def _markdown(
    s: DemoSettings, report: dict[str, Any], table: list[list[str]], md: Callable[..., str]
) -> list[str]:
    sc = s.scale
    res = report["results"]
    v = report["verdict"]
    data = res["data"]
    lines = [
        f"# lifd demo ({sc.name} scale, {s.suite}: {', '.join(s.tasks)})",
        "",
        f"Scale: {data['episodes']} expert demos ({data['steps']} steps, mean length "
        f"{data['mean_length']:.1f}; scene `{s.scene}`{_SCENE_NOTE.get(s.scene, '')}"
        f"{_noise_note(s)}); "
        f"training steps look {sc.look_steps} (x{sc.look_batch} "
        f"scenes), teacher {sc.teacher_steps}, Imagine {sc.imagine_steps}, policy "
        f"{sc.policy_steps} (batch {sc.batch_size}, window {sc.window}); evaluation "
        f"{sc.seeds} seeds x {sc.rollouts} rollouts per task and method (matched episodes), "
        f"at most {sc.max_steps} steps, J = {sc.scene_steps}. Preset `{s.config.name}`, "
        f"{report['machine']['cpus']} CPUs, load average at the end "
        f"{report['machine']['load_average'][0]:.1f}.",
        "",
        "## Closed-loop success",
        "",
        md(["method", "perturbation", "success %", "SCI", "closest approach [cm]"], table),
        "",
        f"Policy {100 * v['policy_success']:.0f}% vs best trivial baseline "
        f"{100 * v['best_trivial_baseline']:.0f}%: "
        + ("well above." if v["well_above_baselines"] else "NOT well above (see notes)."),
        "",
        "## Training (held-out numbers before -> after)",
        "",
        md(
            ["stage", "metric", "before", "after"],
            [
                [
                    "look",
                    "loss",
                    _num(res["look"]["before"]["loss"]),
                    _num(res["look"]["after"]["loss"]),
                ],
                [
                    "imagine",
                    "SCI",
                    _num(res["imagine"]["before"].get("sci")),
                    _num(res["imagine"]["after"].get("sci")),
                ],
                [
                    "policy",
                    "L1",
                    _num(res["policy"]["before"]["l1"]),
                    _num(res["policy"]["after"]["l1"]),
                ],
            ],
        ),
        "",
        _encoder_note(res["look"].get("encoder")),
        "",
        "## Wall time [s]",
        "",
        md(["phase", "seconds"], [[k, f"{t:.0f}"] for k, t in report["seconds"].items()]),
        "",
        "Closest approach: the least distance between the gripper's tool point and a task "
        "object over an episode, mean ± SE (it shows progress a failing policy still makes).",
        "",
        "Plots: `plots/success.png`, `plots/sci.png`. Rollouts: `eval/rollouts.json`.",
    ]
    if s.coding == "tcp_relative":
        lines += [
            "",
            "The policy predicts the TCP position relative to the current one (added back when "
            "acting) and sees the rotation vector in one hemisphere; see `lifd.do.actions`.",
        ]
    return lines


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` wrote.

    Attributes:
        report: ``report.md``.
        table: rows ``[method, perturbation, success %, SCI]`` of the closed-loop results.
        verdict: ``policy_success`` and ``best_trivial_baseline`` (fractions) and
            ``well_above_baselines`` (at least 30 points above).
    """

    report: Path
    table: list[list[str]]
    verdict: dict[str, Any]


def run_demo(s: DemoSettings, echo: Callable[[str], None] = lambda _: None) -> DemoResult:
    """Run (or finish) every phase of the demo into ``s.out``.

    Args:
        s: the settings.
        echo: receives one line per phase as it starts (the CLI prints them).

    Returns:
        The :class:`DemoResult`.

    Raises:
        ConfigError: bad settings, or an expert that failed demos.
    """
    start = time.perf_counter()
    s.out.mkdir(parents=True, exist_ok=True)
    cfg = _config(s)
    phases = _Phases(s.out, echo)
    (s.out / "settings.json").write_text(
        json.dumps(
            {"scale": asdict(s.scale), "suite": s.suite, "seed": s.seed, "config": to_dict(cfg)},
            indent=1,
        )
    )
    phases.run("data", lambda: phase_data(s))
    phases.run("prepare", lambda: phase_prepare(s, cfg))
    stages: tuple[tuple[str, Callable[[DemoSettings, LifdConfig], dict[str, Any]]], ...] = (
        ("look", phase_look),
        ("teacher", phase_teacher),
        ("imagine", phase_imagine),
        ("policy", phase_policy),
        ("model", phase_model),
        ("eval", phase_eval),
    )
    for name, fn in stages:
        phases.run(name, functools.partial(fn, s, cfg))
    verdict = phase_report(s, phases, time.perf_counter() - start)
    table = verdict.pop("table")
    return DemoResult(s.out / "report.md", table, verdict)


def with_scale(s: DemoSettings, **changes: Any) -> DemoSettings:  # noqa: ANN401
    """``s`` with fields of its scale replaced (for experiments and tests)."""
    return replace(s, scale=replace(s.scale, **changes))
