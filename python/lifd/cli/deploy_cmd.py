r"""``lifd deploy``: a policy on the UR5e (simulated or real) through the Rust control loop.

Against the simulator::

    lifd sim-robot --task OM --frequency 125 &
    lifd deploy --policy expert --camera sim://127.0.0.1:30010 --episodes 5

On a real arm, with an OpenCV camera and a checkpoint::

    lifd deploy --policy runs/demo/model --robot 192.168.1.10 --camera opencv:0 \
        --instruction "put the pink block on the table" --no-gripper

Prints the JSON summary (success rate ± SE, dropped actions, loop timing) and writes it to
``<out>/deploy.json``; every episode is in the episode store ``<out>/episodes``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from lifd.errors import ConfigError


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd deploy``."""
    parser = sub.add_parser(
        "deploy",
        help="run a policy on the UR5e (simulated or real) at its own rate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(run=run)


def _resolution(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    parts = text.lower().split("x")
    if not all(p.isdigit() for p in parts) or len(parts) not in (1, 2):
        raise ConfigError(f"--resolution takes N or WxH, got {text!r}")
    w, h = int(parts[0]), int(parts[-1])
    if not (16 <= w <= 1024 and 16 <= h <= 1024):
        raise ConfigError(f"--resolution must be within 16..1024 px, got {text!r}")
    return (w, h)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``lifd deploy``."""
    parser.add_argument(
        "--policy", required=True, help="expert, hold, random, or a checkpoint folder"
    )
    parser.add_argument(
        "--camera",
        default="sim://127.0.0.1:30010",
        help="sim://HOST:PORT (lifd sim-robot --task) or opencv:INDEX (default "
        "sim://127.0.0.1:30010)",
    )
    robot = parser.add_argument_group("robot")
    robot.add_argument("--robot", default="127.0.0.1", metavar="HOST", help="controller host")
    robot.add_argument("--rtde-port", type=int, default=30004)
    robot.add_argument("--script-port", type=int, default=30003)
    robot.add_argument("--dashboard-port", type=int, default=29999)
    robot.add_argument(
        "--frequency", type=float, default=125.0, help="control-loop / RTDE rate (125 Hz)"
    )
    robot.add_argument(
        "--silence-fault",
        type=float,
        default=None,
        help="stream gap [periods] that faults the loop (default 3 on a real robot, 50 "
        "against the simulator)",
    )
    robot.add_argument(
        "--no-gripper", action="store_true", help="no gripper channel (RTDE register 40)"
    )
    run_ = parser.add_argument_group("episodes")
    run_.add_argument("--episodes", type=int, default=1)
    run_.add_argument("--max-steps", type=int, default=None, help="actions per episode")
    run_.add_argument("--rate", type=float, default=10.0, help="policy rate, 5-15 Hz (10)")
    run_.add_argument("--seed", type=int, default=0, help="base seed of the episodes (0)")
    run_.add_argument(
        "--action-offset", type=int, default=1, help="steps from an image to its action (1)"
    )
    run_.add_argument(
        "--exec-latency",
        type=float,
        default=0.01,
        help="an action due sooner than this [s] is dropped (0.01)",
    )
    run_.add_argument("--instruction", default=None, help="instruction on a real camera")
    run_.add_argument(
        "--resolution", default=None, help="policy image N or WxH (default: checkpoint's)"
    )
    ckpt = parser.add_argument_group("checkpoint")
    ckpt.add_argument("--steps", type=int, default=None, help="J, RF steps")
    ckpt.add_argument("--device", default="cpu", help="torch device (cpu)")
    ckpt.add_argument("--preset", default=None, help="refuse a checkpoint of another preset")
    parser.add_argument("--out", default="runs/deploy", help="output folder (runs/deploy)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> Any:  # noqa: ANN401 - avoids a heavy import
    """The `lifd.deploy.runner.DeployConfig` the options describe."""
    from lifd.deploy.runner import DeployConfig

    return DeployConfig(
        policy=args.policy,
        camera=args.camera,
        robot=args.robot,
        rtde_port=args.rtde_port,
        script_port=args.script_port,
        dashboard_port=args.dashboard_port,
        out=args.out,
        episodes=args.episodes,
        max_steps=args.max_steps,
        rate=args.rate,
        seed=args.seed,
        frequency=args.frequency,
        action_offset=args.action_offset,
        exec_latency=args.exec_latency,
        gripper=not args.no_gripper,
        resolution=_resolution(args.resolution),
        instruction=args.instruction,
        steps=args.steps,
        device=args.device,
        preset=args.preset,
        silence_fault=args.silence_fault,
        progress=not args.quiet,
    )


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd deploy``: 0 when every episode ran, 1 when an error cut the run.

    Raises:
        LifdError: a set-up error (flags, checkpoint, camera, unreachable robot): nothing ran.
    """
    from lifd.deploy.runner import deploy

    config = config_from_args(args)
    if Path(args.policy).is_dir():
        from lifd.deploy.policies import check_checkpoint, checkpoint_settings

        check_checkpoint(args.policy, args.preset)
        line = checkpoint_settings(args.policy, steps=args.steps, device=args.device)
        print(f"policy {args.policy}: {line}", file=sys.stderr)  # stdout is the JSON summary
    result = deploy(config)
    print(json.dumps(result.summary, indent=1))
    if result.error is not None:
        print(
            f"lifd deploy: error: {result.error} -- run stopped, arm stopped; "
            f"{result.summary['stored_episodes']} episode(s) in {result.summary['store']}",
            file=sys.stderr,
        )
        return 1
    return 0
