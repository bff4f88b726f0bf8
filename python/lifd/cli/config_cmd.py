"""``lifd config``: show, save and check configurations (presets plus overrides)."""

from __future__ import annotations

import argparse
from typing import Any

import yaml

from lifd import config
from lifd.errors import ConfigError


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds ``--preset``, ``--config`` and ``--set`` to a subcommand's parser."""
    parser.add_argument(
        "--preset", choices=config.PRESETS, default=None, help="named preset (default: tiny)"
    )
    parser.add_argument("--config", metavar="PATH", help="YAML or JSON config file to start from")
    parser.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override one field, e.g. --set imagine.dit_depth=4 (repeatable)",
    )


def resolve(args: argparse.Namespace) -> config.LifdConfig:
    """The config named by ``--config``/``--preset`` with every ``--set`` applied."""
    if args.config and args.preset:
        raise ConfigError("give either --config or --preset, not both")
    cfg = config.load(args.config) if args.config else config.preset(args.preset or "tiny")
    return config.apply_overrides(cfg, args.set)


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd config``."""
    parser = sub.add_parser("config", help="show or save a configuration")
    parser.add_argument("action", choices=["show", "save"], help="print as YAML, or write a file")
    parser.add_argument("path", nargs="?", help="output file for save (.yaml, .yml or .json)")
    add_config_arguments(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd config``."""
    cfg = resolve(args)
    if args.action == "show":
        print(yaml.safe_dump(config.to_dict(cfg), sort_keys=False), end="")
        return 0
    if not args.path:
        raise ConfigError("lifd config save needs an output path")
    try:
        config.save(cfg, args.path)
    except OSError as e:
        raise ConfigError(f"cannot write {args.path!r}: {e.strerror or e}") from e
    print(f"wrote {args.path}")
    return 0
