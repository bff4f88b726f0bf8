"""``lifd train``: run one training stage or a whole schedule.

``look`` (geometric adaptation of E) trains on procedural scenes and, given ``--store`` (one or
more), on the demo stores' training views (:mod:`lifd.train.geometry_data`), mixed by
``--procedural-weight``; ``teacher`` (A_phi by self-distillation) on procedural scenes;
``imagine``, ``policy``, ``joint`` and ``staged`` read a demo store
(``--store``, see :mod:`lifd.data.schema`). Every stage resumes a run found in ``--out`` unless
``--fresh`` is given; the recurrent stages run under ``torchrun`` as DDP (one process per device).
``imagine``, ``policy`` and ``joint`` refuse to start when an upstream part (encoder, teacher,
Imagine) is neither given nor found in its default run folder, unless ``--from-scratch`` asks
for untrained ones.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from lifd.cli.config_cmd import add_config_arguments, resolve
from lifd.cli.table import format_table
from lifd.errors import CheckpointError, ConfigError

STAGES = ("look", "teacher", "imagine", "policy", "staged", "joint")
_STORE_STAGES = ("imagine", "policy", "staged", "joint")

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
    parser = sub.add_parser(
        "train", help="train a stage (look, teacher, imagine, policy) or a schedule (staged, joint)"
    )
    parser.add_argument(
        "stage",
        choices=STAGES,
        help="look: LoRA + heads on multi-view geometry; teacher: A_phi by self-distillation; "
        "imagine: RF completion with memory toward the frozen teacher; policy: slots + Do on "
        "the frozen Imagine; staged: look -> teacher -> imagine -> policy; joint: everything "
        "after E together",
    )
    parser.add_argument(
        "--store",
        metavar="DIR",
        action="append",
        default=None,
        help="demo store (imagine, policy, staged, joint: one); look: repeat it to train on "
        "several stores' training views",
    )
    parser.add_argument(
        "--procedural-weight",
        type=float,
        default=None,
        metavar="W",
        help="look: share of procedural scenes in each batch, in [0, 1] (default 0 with "
        "--store, 1 without)",
    )
    parser.add_argument(
        "--recipe",
        choices=("pretrain",),
        default=None,
        help="look: geometry pretraining: generate UR5e (OM, SA, HTR, LR) and MetaWorld demo "
        "stores into --out, train backbone + heads end to end, report per-suite held-out "
        "geometry (lifd.train.pretrain)",
    )
    parser.add_argument(
        "--scale",
        choices=("smoke", "cpu"),
        default="smoke",
        help="--recipe pretrain: smoke (minutes, measures nothing) or cpu (the shipped scale)",
    )
    parser.add_argument(
        "--ship",
        metavar="NAME",
        default=None,
        help="--recipe pretrain: register the weights as NAME in lifd/weights/ afterwards",
    )
    parser.add_argument(
        "--teacher",
        metavar="PATH",
        default=None,
        help="imagine/policy: the stage-2 teacher.safetensors (default runs/teacher-<preset>/)",
    )
    parser.add_argument(
        "--imagine",
        metavar="PATH",
        default=None,
        help="policy: the stage-3 imagine.safetensors (default runs/imagine-<preset>/)",
    )
    parser.add_argument(
        "--window", type=int, default=None, help="steps per window T (train.window)"
    )
    parser.add_argument(
        "--look-steps", type=int, default=None, help="staged: stage-1 steps (default --steps)"
    )
    parser.add_argument(
        "--scene-steps", type=int, default=4, help="policy: Euler steps J of the cached scenes"
    )
    parser.add_argument(
        "--held-out", type=float, default=0.2, help="fraction of episodes held out (default 0.2)"
    )
    parser.add_argument(
        "--cache", metavar="DIR", default=None, help="feature caches (default <out>/cache)"
    )
    parser.add_argument(
        "--language",
        choices=("minilm", "hashed"),
        default="minilm",
        help="instruction encoder: the packaged all-MiniLM-L6-v2, or a hashed stand-in",
    )
    parser.add_argument(
        "--checkpoint-every", type=int, default=50, help="steps between checkpoints (default 50)"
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
    parser.add_argument(
        "--resume",
        action="store_true",
        help="resume the run in --out (the default; kept for explicitness, --fresh overrides)",
    )
    parser.add_argument(
        "--from-scratch",
        action="store_true",
        help="imagine/policy/joint: start the upstream parts (encoder, teacher, Imagine) that "
        "are neither given nor found untrained, instead of refusing to",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_arguments(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd train``."""
    cfg = resolve(args)
    for name in ("steps", "batch_size", "views", "window", "scene_steps", "checkpoint_every"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if args.look_steps is not None and args.look_steps < 0:
        raise ConfigError(f"--look-steps must be >= 0, got {args.look_steps}")
    out = Path(args.out or f"runs/{args.stage}-{cfg.name}")
    stores: list[str] = args.store or []
    if args.stage != "look" and args.procedural_weight is not None:
        raise ConfigError("--procedural-weight applies to lifd train look only")
    if args.recipe is not None or args.ship is not None:
        return _run_recipe(args, cfg, out)
    if args.stage in _STORE_STAGES:
        if len(stores) > 1:
            raise ConfigError(f"lifd train {args.stage} reads one --store, got {len(stores)}")
        args.store = stores[0] if stores else None
        return _run_store_stage(args, cfg, out)
    from lifd.train.options import RunOptions  # torch is imported only when training

    result: Any
    if args.stage == "look":
        from lifd.train.look import train_look

        weight = args.procedural_weight
        if weight is not None and not 0.0 <= weight <= 1.0:
            raise ConfigError(f"--procedural-weight must be in [0, 1], got {weight}")
        if weight is not None and weight < 1.0 and not stores:
            raise ConfigError(
                f"--procedural-weight {weight} leaves the rest of each batch to demo stores: "
                "give them with --store DIR"
            )
        for store in stores:
            if not Path(store).is_dir():
                raise ConfigError(f"--store {store!r} is not a folder")
        result = train_look(
            cfg,
            out,
            views=args.views,
            stores=stores,
            procedural_weight=weight,
            options=RunOptions(
                steps=args.steps,
                batch_size=args.batch_size,
                resume=not args.fresh,
                progress=not args.quiet,
            ),
        )
        shown, files = _SHOWN, "encoder.safetensors, lora.safetensors"
        print("stage-1 data: " + ", ".join(_source_label(d) for d in result.sources))
    else:
        from lifd.train.teacher import train_teacher

        encoder = args.encoder
        default = Path(f"runs/look-{cfg.name}/encoder.safetensors")
        if encoder is None and default.is_file():
            encoder = default
        if encoder is None:
            print("no stage-1 encoder given or found: the teacher reads an unadapted E")
        else:
            check_weights(cfg, encoder, "--encoder", "encoder")
        result = train_teacher(
            cfg,
            out,
            encoder_path=encoder,
            options=RunOptions(
                steps=args.steps,
                batch_size=args.batch_size,
                resume=not args.fresh,
                progress=not args.quiet,
            ),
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


def _source_label(source: dict[str, Any]) -> str:
    where = f" {source['path']}" if "path" in source else ""
    return f"{source['source']}{where} {source['weight']:g}"


def check_weights(cfg: Any, path: str | Path, flag: str, what: str) -> None:  # noqa: ANN401
    """Refuse a weights file that cannot be loaded into ``what`` of ``cfg``, before training.

    Only the safetensors header is read (names and shapes); the module it is compared with
    is built on the meta device, so nothing is allocated.

    Args:
        cfg: the run's `lifd.config.LifdConfig`.
        path: the ``.safetensors`` file.
        flag: the option that named it (``--encoder``), for the message.
        what: ``encoder``, ``teacher`` or ``Imagine``.

    Raises:
        CheckpointError: no such file, not a safetensors file, or keys missing or mis-shaped
            for this config (extra keys are fine: a stage-1 file also holds its heads).
    """
    import torch
    from safetensors import SafetensorError, safe_open

    from lifd.look.encoder import LookEncoder
    from lifd.train.parts import fresh_imagine, fresh_teacher

    shown = f"{flag} {str(path)!r}"
    if not Path(path).is_file():
        raise CheckpointError(f"{shown}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118 - safe_open is not iterable
    except (OSError, ValueError, SafetensorError) as e:
        raise CheckpointError(f"{shown} is not a readable safetensors file: {e}") from None
    module: torch.nn.Module
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        if what == "encoder":
            module = LookEncoder(cfg.encoder, heads=())
        elif what == "teacher":
            module = fresh_teacher(cfg)
        else:
            module = fresh_imagine(cfg)
        own = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    missing = sorted(set(own) - set(shapes))
    bad = sorted(k for k in own if k in shapes and shapes[k] != own[k])
    if missing or bad:
        raise CheckpointError(
            f"{shown} does not fit the {what} of config {cfg.name!r} (another preset or "
            f"stage?): {len(missing)} missing key(s) {missing[:3]}, {len(bad)} mis-shaped "
            f"{[(k, shapes[k], own[k]) for k in bad[:3]]}"
        )


_MAKE = {
    "encoder": ("--encoder", "lifd train look --out runs/look-{name}"),
    "teacher": ("--teacher", "lifd train teacher --out runs/teacher-{name}"),
    "Imagine": ("--imagine", "lifd train imagine --store DIR --out runs/imagine-{name}"),
}


def _default(
    given: str | None, path: str, what: str, *, name: str, from_scratch: bool
) -> str | None:
    """The upstream part's file: given, found at ``path``, or (``--from-scratch``) none.

    Raises:
        ConfigError: neither given nor found, without ``--from-scratch``: the message names
            the file looked for and the command that makes it.
    """
    if given is not None:
        return given
    if Path(path).is_file():
        return path
    flag, make = _MAKE[what]
    if not from_scratch:
        raise ConfigError(
            f"no {what} given ({flag}) or found at {path}: make it with "
            f"`{make.format(name=name)}`, give {flag} PATH, or pass --from-scratch to start "
            f"from an untrained {what}"
        )
    print(f"--from-scratch: no {what} given or found at {path}: starting from an untrained one")
    return None


def _run_store_stage(args: argparse.Namespace, cfg: Any, out: Path) -> int:  # noqa: ANN401
    """``imagine``, ``policy``, ``joint`` and ``staged`` on a demo store."""
    if args.store is None:
        raise ConfigError(f"lifd train {args.stage} needs --store DIR (a demo store)")
    if not Path(args.store).is_dir():
        raise ConfigError(f"--store {args.store!r} is not a folder")
    if not 0.0 <= args.held_out < 1.0:
        raise ConfigError(f"--held-out must be in [0, 1), got {args.held_out}")
    from lifd.do.actions import with_store_gripper_levels
    from lifd.train.distributed import init_from_env, shutdown
    from lifd.train.options import RunOptions, StoreOptions

    if args.stage != "imagine" and not cfg.policy.gripper_levels:
        # A hint, not a default: a store's last action component may be few-valued without
        # being a discrete gripper command (the procedural test stores are).
        found = with_store_gripper_levels(cfg, args.store).policy.gripper_levels
        if found:
            levels = ",".join(f"{v:g}" for v in found)
            print(
                f"the store's gripper commands take {len(found)} values; "
                f"--set policy.gripper_levels=[{levels}] trains the policy to score them "
                "(as lifd demo does)"
            )
    where = init_from_env()
    options = RunOptions(
        steps=args.steps,
        batch_size=args.batch_size,
        resume=not args.fresh,
        checkpoint_every=args.checkpoint_every,
        progress=not args.quiet and where.is_main,
        where=where,
    )
    demos = StoreOptions(window=args.window, held_out=args.held_out, language=args.language)
    common: dict[str, Any] = {"options": options, "demos": demos}
    name = cfg.name
    try:
        if args.stage == "staged":
            from lifd.train.staged import train_staged

            run = train_staged(
                cfg,
                args.store,
                out,
                look_steps=args.look_steps,
                scene_steps=args.scene_steps,
                **common,
            )
            if where.is_main:
                _print_staged(run.report, out)
            return 0
        common["demos"] = replace(demos, cache_dir=args.cache)
        scratch = {"name": name, "from_scratch": args.from_scratch}
        encoder = _default(
            args.encoder, f"runs/look-{name}/encoder.safetensors", "encoder", **scratch
        )
        if encoder is not None:
            check_weights(cfg, encoder, "--encoder", "encoder")
        result: Any
        if args.stage == "imagine":
            from lifd.train.imagine import train_imagine

            teacher = _default(
                args.teacher, f"runs/teacher-{name}/teacher.safetensors", "teacher", **scratch
            )
            if teacher is not None:
                check_weights(cfg, teacher, "--teacher", "teacher")
            result = train_imagine(
                cfg, args.store, out, encoder_path=encoder, teacher_path=teacher, **common
            )
        elif args.stage == "policy":
            from lifd.train.policy import train_policy

            teacher = _default(
                args.teacher, f"runs/teacher-{name}/teacher.safetensors", "teacher", **scratch
            )
            imagine = (
                args.imagine  # FiLM-only has no stage 3: its Imagine trains here
                if cfg.ablation.film_only
                else _default(
                    args.imagine, f"runs/imagine-{name}/imagine.safetensors", "Imagine", **scratch
                )
            )
            if teacher is not None:
                check_weights(cfg, teacher, "--teacher", "teacher")
            if imagine is not None:
                check_weights(cfg, imagine, "--imagine", "Imagine")
            result = train_policy(
                cfg,
                args.store,
                out,
                encoder_path=encoder,
                teacher_path=teacher,
                imagine_path=imagine,
                scene_steps=args.scene_steps,
                **common,
            )
        else:
            from lifd.train.joint import train_joint

            result = train_joint(
                cfg, args.store, out, encoder_path=encoder, scene_steps=args.scene_steps, **common
            )
    finally:
        shutdown()
    if not where.is_main:
        return 0
    if result.resumed_from is not None:
        print(f"resumed at step {result.resumed_from}")
    keys = sorted(set(result.before) & set(result.after))
    rows = [[k, f"{result.before[k]:.4f}", f"{result.after[k]:.4f}"] for k in keys]
    print(
        f"held-out episodes, {result.steps} steps, {result.seconds:.0f} s, "
        f"{result.samples_per_s:.1f} windows/s on {where.world} process(es):"
    )
    print(format_table(["metric", "before", "after"], rows))
    print(f"wrote {out}/ (report.json, metrics.jsonl, tb/, checkpoints)")
    return 0


def _print_staged(report: dict[str, Any], out: Path) -> None:
    teacher = report["teacher"]
    rows = [
        [label, f"{teacher['before'][key]:.4f}", f"{teacher['after'][key]:.4f}"]
        for key, label in _TEACHER_SHOWN
    ]
    print("teacher, held-out views:")
    print(format_table(["metric", "before", "after"], rows))
    sci = report["sci"]
    labels = {
        "untrained": "untrained",
        "statistics_only": "untrained, in the targets' space (their mean and scale set)",
        "film_only": "FiLM-only ablation (policy-trained, same steps)",
        "trained": "trained",
    }
    print("SCI of generated tokens vs the teacher, held-out episodes (lower is better):")
    rows = [[labels[k], f"{sci[k]:.4f}"] for k in labels if k in sci]
    print(format_table(["Imagine", "SCI"], rows))
    l1 = report["policy_l1"]
    print("policy validation L1 (eq. 8, action units):")
    header, cells = ["before", "after"], [f"{l1['before']:.4f}", f"{l1['after']:.4f}"]
    if "film_only" in l1:
        header.append("FiLM-only after")
        cells.append(f"{l1['film_only']:.4f}")
    print(format_table(header, [cells]))
    print(f"wrote {out}/report.json")


def _run_recipe(args: argparse.Namespace, cfg: Any, out: Path) -> int:  # noqa: ANN401
    """``lifd train look --recipe pretrain [--scale S] [--ship NAME]``."""
    if args.stage != "look" or args.recipe != "pretrain":
        raise ConfigError("--recipe pretrain (and --ship) apply to lifd train look only")
    if args.store or args.procedural_weight is not None:
        raise ConfigError(
            "--recipe pretrain makes its own stores; drop --store/--procedural-weight"
        )
    from lifd.train.pretrain import pretrain_look, ship_pretrained

    if args.out is None:
        out = Path(f"runs/pretrain-{cfg.name}-{args.scale}")
    report = pretrain_look(
        out, args.scale, base=cfg, progress=not args.quiet, resume=not args.fresh
    )
    for label, scores in report["held_out"].items():
        b, a = scores["before"], scores["after"]
        print(
            f"{label}: depth AbsRel {b['depth_abs_rel']:.3f} -> {a['depth_abs_rel']:.3f}, "
            f"rotation {b['rotation_median_deg']:.1f} -> {a['rotation_median_deg']:.1f} deg"
        )
    print(
        f"wrote {out / 'encoder.safetensors'}, {out / 'backbone.safetensors'}, "
        f"{out / 'report.json'} ({report['seconds']['total']:.0f} s)"
    )
    if args.ship:
        entry = ship_pretrained(out, args.ship)
        print(f"shipped {entry.name} sha256 {entry.sha256} ({entry.bytes} bytes) at {entry.path}")
    return 0
