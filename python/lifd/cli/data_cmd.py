"""``lifd data generate``: scripted-expert demos into a demo store; ``lifd data repair``."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from lifd.errors import ConfigError


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd data`` and its ``generate`` and ``repair`` actions."""
    parser = sub.add_parser("data", help="demo datasets (generate, repair)")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    gen = actions.add_parser(
        "generate",
        help="run scripted experts and record demos (resumable: rerun to complete)",
        description=(
            "Record scripted-expert demos into an episode store: the policy view every step, "
            "training views with depth and cameras every --view-every steps. Failed expert "
            "episodes are retried with the next seed; rerunning the same command resumes."
        ),
    )
    gen.add_argument("--suite", default="ur5e", help="suite name (default ur5e)")
    gen.add_argument(
        "--tasks", default="", help="comma-separated tasks, e.g. OM,SA (default: all of the suite)"
    )
    gen.add_argument("--demos", type=int, default=10, help="successful demos per task (default 10)")
    gen.add_argument(
        "--resolution", default="112", help="policy view size, N or WxH pixels (default 112)"
    )
    gen.add_argument(
        "--view-resolution", default=None, help="training-view size (default: --resolution)"
    )
    gen.add_argument(
        "--views",
        default="all",
        help="comma-separated training views (front,top,back,left,right,front_left,"
        "front_right), 'all' (default) or 'none'",
    )
    gen.add_argument(
        "--view-every", type=int, default=5, help="training views every k-th step (default 5)"
    )
    gen.add_argument(
        "--scene",
        default="full",
        help="nuisance variation: 'full' (default) or, UR5e only, 'plain' (fixed lighting, no "
        "distractors)",
    )
    gen.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="sigma [m] of x/y noise on the positions sent while the expert travels, which it "
        "then steers back from (DART; UR5e; default 0)",
    )
    gen.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    gen.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    gen.add_argument(
        "--max-attempts", type=int, default=10, help="expert episodes tried per demo (default 10)"
    )
    gen.add_argument("--out", default="runs/demos", help="the store (default runs/demos)")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(run=run)
    rep = actions.add_parser(
        "repair",
        help="rebuild a damaged store's commit log from its segments (deletes nothing)",
        description=(
            "Rebuild the commit log of an episode store that refuses to open because its log "
            "is damaged: every episode whose record survives in the old log or in the footer "
            "its segment carries, and whose bytes match their checksums, is listed again. The "
            "old log is kept as commits.log.damaged-<n>, bytes past the last proven episode are "
            "copied to repair-<n>.tails/, and the report is written to repair-<n>.json."
        ),
    )
    rep.add_argument("store", metavar="STORE", help="the store's directory")
    rep.set_defaults(run=run_repair)


def run_repair(args: argparse.Namespace) -> int:
    """Executes ``lifd data repair STORE``; 1 when some found record could not be proven."""
    from lifd.data.store import EpisodeStore

    report = EpisodeStore.repair(args.store)
    if not report.changed:
        print(f"{report.store}: the commit log lists all {report.episodes} episodes; nothing to do")
        return 0
    print(
        f"{report.store}: rebuilt the commit log with {report.episodes} episodes "
        f"({report.from_log} from the old log, {report.from_footers} from segment footers; "
        f"the old log began with {report.log_records_before} intact records)"
    )
    print(f"  the damaged log is kept as {report.damaged_log}; report: {report.report}")
    for t in report.tails:
        print(
            f"  {t['bytes']} bytes of {t['field']}.seg past the last proven episode (from byte "
            f"{t['offset']}) copied to {t['saved_to']}; the next writer cuts them from the segment"
        )
    for why in report.excluded:
        print(f"  not proven: {why}", file=sys.stderr)
    return 1 if report.excluded else 0


def _names(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd data generate``; 1 when some demo's expert failed every attempt."""
    from lifd.data.generate import GenerateConfig, generate
    from lifd.data.schema import parse_resolution

    views_arg = args.views.strip().lower()
    if views_arg == "all":
        views: tuple[str, ...] | None = None
    elif views_arg in ("none", ""):
        views = ()
    else:
        views = _names(args.views)
    if args.demos is None or args.demos <= 0:
        raise ConfigError(f"--demos must be > 0, got {args.demos}")
    config = GenerateConfig(
        suite=args.suite,
        tasks=_names(args.tasks),
        demos=args.demos,
        resolution=parse_resolution(args.resolution),
        views=views,
        view_resolution=(
            None if args.view_resolution is None else parse_resolution(args.view_resolution)
        ),
        view_every=args.view_every,
        workers=args.workers,
        seed=args.seed,
        max_attempts=args.max_attempts,
        scene=args.scene,
        action_noise=args.action_noise,
    )
    summary = generate(config, args.out, progress=not args.quiet)
    print(
        f"{summary.path}: wrote {summary.written} demos ({summary.steps} steps, "
        f"{summary.attempts} expert episodes) in {summary.seconds:.1f} s; "
        f"{summary.skipped} already there"
    )
    if summary.failed:
        listed = ", ".join(f"{t} #{i}" for t, i in summary.failed)
        print(
            f"lifd data generate: the expert failed every attempt on {listed}; "
            "raise --max-attempts and rerun to fill them in",
            file=sys.stderr,
        )
        return 1
    return 0
