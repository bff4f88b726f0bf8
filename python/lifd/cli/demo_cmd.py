"""``lifd demo``: the main job on the built-in default (`lifd.demo` does the work).

Generates a small dataset of expert demos, runs the Staged schedule (encoder adaptation, teacher,
Imagine, Focus and Do), evaluates the trained policy closed-loop against the scripted expert and
the trivially bad baselines with matched seeds (SCI against the frozen teacher, one occlusion
level), and writes a report folder whose path it prints. Rerunning the same command into the
same ``--out`` finishes an interrupted run and skips the phases already done.
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path
from typing import Any

from lifd.cli.config_cmd import add_config_arguments, resolve
from lifd.cli.table import format_table
from lifd.errors import ConfigError


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd demo``."""
    from lifd.demo import DEMO_TASKS, SCALES

    parser = sub.add_parser("demo", help="run the main job on the built-in default")
    add_config_arguments(parser)
    parser.add_argument(
        "--out", metavar="PATH", help="run folder (default runs/demo-<UTC date and time>)"
    )
    parser.add_argument(
        "--scale",
        choices=sorted(SCALES),
        default="default",
        help="smoke: a few minutes, proves the plumbing; default: the measured demo",
    )
    parser.add_argument(
        "--suite", choices=sorted(DEMO_TASKS), default="ur5e", help="simulated world (ur5e)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of demos and training (0)")
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes for demo generation and rollouts (default: min(2, CPUs))",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(run=run)


def settings(args: argparse.Namespace) -> Any:  # noqa: ANN401 - a lifd.demo.DemoSettings
    """The `lifd.demo.DemoSettings` of parsed arguments.

    Raises:
        ConfigError: a bad seed, worker count, config, or an ``--out`` that is a file.
    """
    from lifd.demo import SCALES, DemoSettings

    cfg = resolve(args)
    if cfg.name != "tiny":
        raise ConfigError(
            f"lifd demo trains on this machine's CPU: it runs the tiny preset only, not "
            f"{cfg.name!r} (use --set to change tiny's fields)"
        )
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"demo-{stamp}"
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file, not a folder")
    return DemoSettings(
        out=out,
        scale=SCALES[args.scale],
        suite=args.suite,
        seed=args.seed,
        config=cfg,
        workers=args.workers,
        progress=not args.no_progress,
    )


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd demo``."""
    from lifd.demo import run_demo

    s = settings(args)
    os.environ.setdefault("MUJOCO_GL", "egl")
    started = time.perf_counter()
    print(f"lifd demo — {s.scale.name} scale, suite {s.suite}, tasks {', '.join(s.tasks)}")
    print(f"run folder: {s.out}", flush=True)
    result = run_demo(s, echo=lambda line: print(line, flush=True))
    print()
    print(
        format_table(
            ["method", "perturbation", "success %", "SCI", "closest approach [cm]"], result.table
        )
    )
    v = result.verdict
    print(
        f"\npolicy {100 * v['policy_success']:.0f}% vs best trivial baseline "
        f"{100 * v['best_trivial_baseline']:.0f}% "
        f"({'well above' if v['well_above_baselines'] else 'not well above'})"
    )
    print(f"finished in {time.perf_counter() - started:.0f} s; report: {result.report}")
    print(f"report folder: {result.report.parent}")
    return 0
