"""``lifd train``: run one training stage (``look``: geometric adaptation of the encoder)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from lifd.cli.config_cmd import add_config_arguments, resolve
from lifd.cli.table import format_table
from lifd.errors import ConfigError

STAGES = ("look", "teacher")

# Metrics shown in the before/after table, with their labels.
_TEACHER_SHOWN: tuple[tuple[str, str], ...] = (
    ("disagreement", "two-subset disagreement (eq. 2)"),
    ("scene_std", "S* spread across scenes"),
    ("effective_rank", "S* effective rank"),
)
_SHOWN: tuple[tuple[str, str], ...] = (
    ("loss", "total loss (eq. 9)"),
    ("loss_cam", "camera (Huber)"),
    ("loss_depth", "depth (dense)"),
    ("loss_pmap", "point map (dense)"),
    ("loss_track", "track"),
    ("depth_abs_rel", "depth abs-rel error"),
    ("rotation_error_deg", "camera rotation error [deg]"),
)


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd train``."""
    parser = sub.add_parser("train", help="train a stage (look, teacher)")
    parser.add_argument(
        "stage",
        choices=STAGES,
        help="look: LoRA + heads on multi-view geometry; teacher: A_phi by self-distillation",
    )
    parser.add_argument(
        "--encoder",
        metavar="PATH",
        default=None,
        help="teacher: the stage-1 encoder.safetensors (default runs/look-<preset>/ if present)",
    )
    parser.add_argument(
        "--out", metavar="DIR", default=None, help="run folder (default runs/<stage>-<preset>)"
    )
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (train.steps)")
    parser.add_argument(
        "--batch-size", type=int, default=None, help="scenes per step (train.batch_size)"
    )
    parser.add_argument("--views", type=int, default=4, help="frames per scene (default 4)")
    parser.add_argument(
        "--fresh", action="store_true", help="start over instead of resuming a run in --out"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_arguments(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd train``."""
    cfg = resolve(args)
    for name in ("steps", "batch_size", "views"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    out = Path(args.out or f"runs/{args.stage}-{cfg.name}")
    result: Any
    if args.stage == "look":
        from lifd.train.look import train_look  # torch is imported only when training

        result = train_look(
            cfg,
            out,
            steps=args.steps,
            batch_size=args.batch_size,
            views=args.views,
            resume=not args.fresh,
            progress=not args.quiet,
        )
        shown, files = _SHOWN, "encoder.safetensors, lora.safetensors"
    else:
        from lifd.train.teacher import train_teacher

        encoder = args.encoder
        default = Path(f"runs/look-{cfg.name}/encoder.safetensors")
        if encoder is None and default.is_file():
            encoder = default
        if encoder is None:
            print("no stage-1 encoder given or found: the teacher reads an unadapted E")
        result = train_teacher(
            cfg,
            out,
            encoder_path=encoder,
            steps=args.steps,
            batch_size=args.batch_size,
            resume=not args.fresh,
            progress=not args.quiet,
        )
        shown, files = _TEACHER_SHOWN, "teacher.safetensors"
    if result.resumed_from is not None:
        print(f"resumed at step {result.resumed_from}")
    rows = [
        [label, f"{result.before[key]:.4f}", f"{result.after[key]:.4f}"]
        for key, label in shown
        if key in result.before and key in result.after
    ]
    print(f"held-out scenes, {result.steps} steps, {result.seconds:.0f} s:")
    print(format_table(["metric", "before", "after"], rows))
    print(f"wrote {out}/ ({files}, report.json, metrics.jsonl)")
    return 0
