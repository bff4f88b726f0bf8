"""``lifd eval``: closed-loop success of policies on a suite's tasks, matched episodes.

``--policy`` takes baseline names (``expert``, ``hold``, ``random``) and checkpoint folders,
comma-separated, optionally labelled (``staged=runs/staged``). The trivially bad baselines of
``--baselines`` (hold still, random actions) run beside them on the same episodes. Results go to
``<out>/eval.json`` and ``<out>/eval.md``, every rollout into the episode store
``<out>/rollouts`` and videos of chosen episodes into ``<out>/videos``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lifd.errors import ConfigError

SCALE_NOTE = "paper: 3 seeds x 50 rollouts per task"


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd eval``."""
    parser = sub.add_parser(
        "eval",
        help="closed-loop success rates (mean ± SE) on matched episodes",
        description=__doc__,
    )
    add_run_arguments(parser, default_policy="expert")
    parser.add_argument(
        "--occlusion",
        type=float,
        default=0.0,
        help="fraction of each policy image covered by random squares (0-0.6, default 0)",
    )
    parser.add_argument(
        "--sci", action="store_true", help="also score the SCI against the checkpoint's teacher"
    )
    parser.set_defaults(run=run)


def add_run_arguments(
    parser: argparse.ArgumentParser,
    *,
    default_policy: str,
    default_baselines: str = "hold,random",
    default_out: str = "runs/eval",
) -> None:
    """The options shared by ``lifd eval`` and ``lifd diagnose``."""
    parser.add_argument(
        "--policy",
        default=default_policy,
        help="comma-separated: expert, hold, random, or checkpoint folders, each optionally "
        f"LABEL=... (default {default_policy})",
    )
    parser.add_argument(
        "--baselines",
        default=default_baselines,
        help=f"trivially bad baselines run beside them ('none' for none; default "
        f"{default_baselines})",
    )
    parser.add_argument("--suite", default="ur5e", help="ur5e (default) or metaworld")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (default: all)")
    parser.add_argument("--seeds", type=int, default=3, help="base seeds S (default 3)")
    parser.add_argument("--rollouts", type=int, default=5, help="rollouts per task and seed (5)")
    parser.add_argument("--workers", type=int, default=1, help="rollout processes (default 1)")
    parser.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")
    parser.add_argument(
        "--resolution",
        default=None,
        help="policy image N or WxH (default: the checkpoint's training demos' size, else its "
        "encoder input, else 112)",
    )
    parser.add_argument(
        "--view-resolution",
        default=None,
        help="teacher view size (default: the checkpoint's training views' size, else "
        "--resolution)",
    )
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit")
    parser.add_argument(
        "--scene",
        default=None,
        help="nuisance variation: 'full' or, UR5e only, 'plain' (fixed lighting, no "
        "distractors); default: the scene the checkpoint's demos were recorded in, else 'full'",
    )
    parser.add_argument("--teacher", default=None, help="checkpoint whose teacher gives S*_t")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="J, RF steps of checkpoints (default: the J each was trained with)",
    )
    parser.add_argument(
        "--cfg-weight",
        type=float,
        default=None,
        help="w, CFG weight of checkpoints (default: the w each was trained with; 0 acts "
        "without guidance on the same weights, the paper's 'without CFG')",
    )
    parser.add_argument("--device", default="cpu", help="torch device of checkpoints (cpu)")
    parser.add_argument("--videos", type=int, default=1, help="videos per task (seed 0; 1)")
    parser.add_argument("--no-record", action="store_true", help="no episode store")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an earlier rollouts/ and videos/"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_methods(args: argparse.Namespace, *, baselines: bool = True) -> dict[str, Any]:
    """``{label: PolicySpec}`` from ``--policy`` and ``--baselines``.

    Raises:
        ConfigError: an empty list, a missing checkpoint folder or a repeated label.
    """
    from lifd.eval.policies import BASELINES, PolicySpec

    methods: dict[str, Any] = {}
    items = [p.strip() for p in str(args.policy).split(",") if p.strip()]
    if baselines and args.baselines.strip().lower() != "none":
        items += [b.strip() for b in args.baselines.split(",") if b.strip()]
    if not items:
        raise ConfigError("--policy names no policy")
    for item in items:
        label, _, target = item.partition("=") if "=" in item else ("", "", item)
        weight = getattr(args, "cfg_weight", None)
        spec = PolicySpec(target, steps=args.steps, device=args.device, cfg_weight=weight)
        spec.check()
        name = label or spec.label
        if name in methods:
            if not label and not spec.is_checkpoint and name in BASELINES:
                continue  # a baseline asked for twice (--policy hold and --baselines hold)
            raise ConfigError(f"policy label {name!r} is used twice; label them LABEL=PATH")
        methods[name] = spec
    return methods


def _checkpoints(methods: dict[str, Any]) -> list[str]:
    return [s.name for s in methods.values() if s.is_checkpoint]


def run_settings(
    args: argparse.Namespace,
    methods: dict[str, Any],
    *,
    need_teacher: bool = False,
    tasks: str | None = None,
    stop_on_success: bool = True,
    max_steps: int | None = None,
    kind: str = "eval",
) -> Any:  # noqa: ANN401 - lifd.eval.diagnostics.RunSettings, imported lazily
    """The :class:`lifd.eval.diagnostics.RunSettings` of parsed options.

    Raises:
        ConfigError: bad counts or sizes, or a teacher needed but no checkpoint to take it from.
    """
    from lifd.data.schema import parse_resolution
    from lifd.eval.diagnostics import RunSettings
    from lifd.eval.envs import EnvSpec, suite_tasks
    from lifd.eval.latency import describe_device
    from lifd.eval.runner import RecordOptions
    from lifd.policy.checkpoint import CheckpointTeacher, checkpoint_image_size
    from lifd.policy.trained import read_trained_with

    for name in ("seeds", "rollouts", "workers"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.videos < 0:
        raise ConfigError(f"--videos must be >= 0, got {args.videos}")
    ckpts = _checkpoints(methods)
    trained = read_trained_with(ckpts[0]) if ckpts else None
    chosen: dict[str, str] = {}
    if args.resolution is not None:
        resolution = parse_resolution(args.resolution)
        chosen["resolution"] = "given"
    elif trained is not None and trained.resolution is not None:
        resolution = trained.resolution
        chosen["resolution"] = "as trained"
    elif ckpts:
        side = checkpoint_image_size(ckpts[0])
        resolution = (side, side)
        chosen["resolution"] = "the encoder's input: the model folder records no demo size"
    else:
        resolution = (112, 112)
    if args.view_resolution:
        views = parse_resolution(args.view_resolution)
    elif args.resolution is None and trained is not None and trained.view_resolution is not None:
        views = trained.view_resolution
    else:
        views = resolution
    scene = _scene(args, ckpts, trained, chosen)
    teacher_path = args.teacher or (ckpts[0] if ckpts else None)
    teacher = None
    if need_teacher:
        if teacher_path is None:
            raise ConfigError(
                f"{kind} needs the frozen teacher: give --teacher DIR or a checkpoint in --policy"
            )
        teacher = CheckpointTeacher(str(teacher_path), args.device)
    env = EnvSpec(
        suite=args.suite,
        resolution=resolution,
        view_resolution=views,
        max_steps=args.max_steps if args.max_steps is not None else max_steps,
        stop_on_success=stop_on_success,
        scene=scene,
    )
    out = Path(args.out)
    record = RecordOptions(
        store=None if args.no_record else str(out / "rollouts"),
        video_dir=str(out / "videos") if args.videos else None,
        videos=args.videos,
        suite=args.suite,
    )
    _prepare_out(out, record, args.overwrite)
    if ckpts and not args.quiet:
        _print_settings(methods, resolution, scene, chosen)
    context = {
        "suite": args.suite,
        "scale": f"{args.seeds} seeds x {args.rollouts} rollouts per task ({SCALE_NOTE})",
        "resolution": f"{resolution[0]}x{resolution[1]}",
        "scene": scene,
        "device": describe_device(args.device) if ckpts else "cpu (no neural policy)",
        "teacher": str(teacher_path) if teacher is not None else None,
    }
    return RunSettings(
        tasks=suite_tasks(args.suite, args.tasks if args.tasks is not None else tasks),
        env=env,
        seeds=args.seeds,
        rollouts=args.rollouts,
        workers=args.workers,
        teacher=teacher,
        record=record,
        progress=not args.quiet,
        context=context,
    )


def _scene(
    args: argparse.Namespace,
    ckpts: list[str],
    trained: Any,  # noqa: ANN401 - lifd.policy.trained.TrainedWith | None, imported lazily
    chosen: dict[str, str],
) -> str:
    """``--scene``, else the first checkpoint's training scene (same suite), else ``full``."""
    from lifd.policy.trained import read_trained_with

    if args.scene is not None:
        chosen["scene"] = "given"
        return str(args.scene)
    if trained is not None and trained.scene is not None and trained.suite in (None, args.suite):
        others = {read_trained_with(c) for c in ckpts[1:]}
        scenes = {t.scene for t in others if t is not None and t.scene is not None}
        if scenes - {trained.scene}:
            print(
                f"the checkpoints were trained on different scenes ({trained.scene}, "
                f"{', '.join(sorted(str(s) for s in scenes - {trained.scene}))}); evaluating on "
                f"{trained.scene}, the first's (--scene to choose)"
            )
        chosen["scene"] = "as trained"
        return str(trained.scene)
    if ckpts:
        chosen["scene"] = "the default: the model folder records no training scene"
    return "full"


def _print_settings(
    methods: dict[str, Any], resolution: tuple[int, int], scene: str, chosen: dict[str, str]
) -> None:
    """Say what each checkpoint acts with and where the environment's settings come from."""
    for label, spec in methods.items():
        if spec.is_checkpoint:
            print(f"policy {label}: {spec.settings()}")
    size = f"{resolution[0]}x{resolution[1]}"
    print(
        f"scene {scene} ({chosen.get('scene', 'given')}), images {size} "
        f"({chosen.get('resolution', 'given')})"
    )


def _prepare_out(out: Path, record: Any, overwrite: bool) -> None:  # noqa: ANN401
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {str(out)!r} cannot be created: {e}") from e
    for path in (record.store, record.video_dir):
        if path is None or not os.path.exists(path):
            continue
        if not overwrite:
            raise ConfigError(f"{path} exists from an earlier run; pass --overwrite or a new --out")
        shutil.rmtree(path)


def remove_empty_tree(path: Path) -> None:
    """Remove ``path`` if it holds nothing but empty folders (never a file)."""
    if not path.is_dir():
        return
    for folder, _, _ in sorted(os.walk(path), key=lambda entry: -len(entry[0])):
        with contextlib.suppress(OSError):  # not empty: a file (or a kept folder) below
            os.rmdir(folder)


def run_leaving_no_empty_out(
    args: argparse.Namespace, body: Callable[[argparse.Namespace], int]
) -> int:
    """``body(args)``; when it fails, an ``--out`` folder it created and left empty is removed."""
    out = Path(args.out)
    existed = out.exists()
    try:
        return body(args)
    except BaseException:
        if not existed:
            remove_empty_tree(out)
        raise


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd eval``; a run that fails leaves no empty ``--out`` folder behind."""
    return run_leaving_no_empty_out(args, _run)


def _run(args: argparse.Namespace) -> int:
    from lifd.eval.report import summarize, summary_markdown, write_report
    from lifd.eval.rollout import Perturbation

    methods = parse_methods(args)
    settings = run_settings(args, methods, need_teacher=args.sci)
    perturbation = Perturbation(occlusion=args.occlusion)
    results = settings.run(methods, [perturbation])
    summary = summarize(results, **settings.context)
    text = summary_markdown(summary, "Evaluation")
    jpath, mpath = write_report(args.out, summary, text, "eval")
    print(text)
    print(f"wrote {jpath} and {mpath}")
    if settings.record is not None and settings.record.store is not None:
        print(f"rollouts recorded in {settings.record.store}")
    return 0
