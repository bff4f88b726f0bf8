"""Entry point of the ``lifd`` command: parses arguments and dispatches to a subcommand."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lifd import __version__
from lifd.cli import (
    config_cmd,
    data_cmd,
    demo_cmd,
    deploy_cmd,
    diagnose_cmd,
    eval_cmd,
    sci_cmd,
    sim_robot_cmd,
    train_cmd,
)
from lifd.errors import LifdError


def build_parser() -> argparse.ArgumentParser:
    """The ``lifd`` argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="lifd",
        description="LIFD: anchored diffusion for 3D-aware scene memory in robotic manipulation.",
    )
    parser.add_argument("--version", action="version", version=f"lifd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    demo_cmd.register(sub)
    config_cmd.register(sub)
    sci_cmd.register(sub)
    train_cmd.register(sub)
    sim_robot_cmd.register(sub)
    data_cmd.register(sub)
    eval_cmd.register(sub)
    diagnose_cmd.register(sub)
    deploy_cmd.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``lifd``; returns the process exit code (2 for a bad argument or input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.run(args)
    except LifdError as e:
        print(f"lifd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lifd {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
