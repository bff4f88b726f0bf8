"""``lifd diagnose KIND``: the paper's diagnostics, each a PNG plot plus a Markdown/JSON table.

Kinds: ``sci`` (rollout SCI against the frozen teacher), ``occlusion`` (success and SCI against
0-60 % random occluders), ``memory`` (memory zeroed at steps 10/20/40 on LR against the
unzeroed control), ``roi`` (gray ROI at steps 12-24: stepwise SCI, ΔSCI_mask, T_rec),
``ablation`` and ``staged-vs-joint`` (variants against a control, same episodes), ``latency``
(policy update time at J = 50/35/20, device named), ``probe`` (linear probes of the task
objects' positions from the LST, ``S*``, ``Ŝ`` and the Focus features of a demo store's episodes:
where the scene is lost, `lifd.eval.probes`). Files go to ``<out>/<kind>.{png,md,json}``.
"""

from __future__ import annotations

import argparse
from typing import Any

from lifd.cli.eval_cmd import (
    add_run_arguments,
    parse_methods,
    run_leaving_no_empty_out,
    run_settings,
)
from lifd.errors import ConfigError

KINDS = (
    "sci",
    "occlusion",
    "memory",
    "roi",
    "ablation",
    "staged-vs-joint",
    "latency",
    "probe",
)


def _ints(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{what} must be comma-separated integers, got {text!r}") from None


def _any_checkpoint(methods: dict[str, Any]) -> bool:
    return any(s.is_checkpoint for s in methods.values())


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd diagnose``."""
    parser = sub.add_parser(
        "diagnose",
        help="SCI, occlusion, memory, ROI, ablation, latency, probe",
        description=__doc__,
    )
    parser.add_argument("kind", choices=KINDS, help="which diagnostic")
    add_run_arguments(
        parser, default_policy="expert", default_baselines="none", default_out="runs/diagnose"
    )
    parser.add_argument("--levels", default="0,10,20,30,40,50,60", help="occlusion levels in %%")
    parser.add_argument("--zero-steps", default="10,20,40", help="memory: steps to zero at")
    parser.add_argument("--control", default=None, help="ablation: the control's label (first)")
    parser.add_argument(
        "--no-cfg-w0",
        action="store_true",
        help="ablation: add the control's own weights acting with w = 0, the paper's 'without "
        "CFG' (labelled 'no-cfg (w=0)')",
    )
    parser.add_argument(
        "--no-cfg-retrained",
        metavar="DIR",
        default=None,
        help="ablation: add a model trained under ablation.no_cfg (labelled 'no-cfg "
        "(retrained)'), our second reading",
    )
    parser.add_argument("--j", default="50,35,20", help="latency: RF steps J")
    parser.add_argument("--repeats", type=int, default=20, help="latency: timed calls per J")
    parser.add_argument("--store", default=None, help="probe: the UR5e demo store to probe on")
    parser.add_argument("--probe-steps", default="0,5,10", help="probe: episode steps")
    parser.add_argument("--folds", type=int, default=5, help="probe: cross-validation folds")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd diagnose``; a run that fails leaves no empty ``--out`` folder behind."""
    return run_leaving_no_empty_out(args, _run)


def _run(args: argparse.Namespace) -> int:
    from lifd.eval import diagnostics as dg
    from lifd.eval.latency import latency_sweep
    from lifd.eval.roi import roi_mask_diagnostic

    kind = args.kind
    if kind == "probe":
        return _probe(args)
    methods = parse_methods(args)
    if kind == "latency":
        settings = run_settings(args, methods, kind=kind)
        label, factory = next(iter(methods.items()))
        diag = latency_sweep(
            factory,
            settings.env,
            settings.tasks[0],
            args.out,
            steps=_ints(args.j, "--j"),
            repeats=args.repeats,
            device=args.device,
            context={
                **{k: v for k, v in settings.context.items() if k != "scale"},
                "policy": label,
            },
        )
    elif kind == "sci":
        diag = dg.sci_diagnostic(
            methods, run_settings(args, methods, need_teacher=True, kind=kind), args.out
        )
    elif kind == "occlusion":
        levels = [v / 100.0 for v in _ints(args.levels, "--levels")]
        settings = run_settings(
            args,
            methods,
            need_teacher=args.teacher is not None or _any_checkpoint(methods),
            kind=kind,
        )
        diag = dg.occlusion_sweep(methods, settings, args.out, levels)
    elif kind == "memory":
        settings = run_settings(args, methods, tasks="LR", kind=kind)
        diag = dg.memory_zeroing(
            methods, settings, args.out, _ints(args.zero_steps, "--zero-steps")
        )
    elif kind == "roi":
        settings = run_settings(
            args,
            methods,
            need_teacher=True,
            tasks="LR",
            stop_on_success=False,
            max_steps=40,
            kind=kind,
        )
        diag = roi_mask_diagnostic(methods, settings, args.out)
    else:
        control = args.control or next(iter(methods))
        if control not in methods:
            raise ConfigError(f"--control {control!r} is not one of {list(methods)}")
        if kind == "ablation":
            variants: dict[str, Any] = dict(
                dg.ablation_variants(
                    methods,
                    control,
                    no_cfg_w0=args.no_cfg_w0,
                    no_cfg_retrained=args.no_cfg_retrained,
                    device=args.device,
                )
            )
            methods = variants
        elif args.no_cfg_w0 or args.no_cfg_retrained is not None:
            raise ConfigError("--no-cfg-w0 and --no-cfg-retrained belong to the ablation kind")
        if args.teacher is None and methods[control].is_checkpoint:
            args.teacher = methods[control].name  # one frozen teacher for every variant
        has_teacher = args.teacher is not None
        settings = run_settings(args, methods, need_teacher=has_teacher, kind=kind)
        name = "ablation" if kind == "ablation" else "staged_vs_joint"
        diag = dg.compare_methods(methods, settings, args.out, control=control, name=name)
    print(diag.markdown())
    print("wrote " + ", ".join(str(p) for p in diag.paths))
    return 0


def _trained_steps(model: str) -> int:
    """The J a model folder's policy was trained with (4, the default, for older folders)."""
    from lifd.policy.trained import read_trained_with

    trained = read_trained_with(model)
    if trained is None:
        print(f"{model} records no training J: the probe samples with J = 4")
        return 4
    print(f"the probe samples with J = {trained.scene_steps} (as trained)")
    return trained.scene_steps


def _probe(args: argparse.Namespace) -> int:
    """``lifd diagnose probe --policy MODEL --store DEMOS``."""
    from lifd.eval.probes import probe_diagnostic

    methods = parse_methods(args, baselines=False)
    models = [s for s in methods.values() if s.is_checkpoint]
    if len(methods) != 1 or not models:
        raise ConfigError("probe needs --policy with exactly one checkpoint folder")
    if args.store is None:
        raise ConfigError("probe needs --store, the demo store to probe on")
    diag = probe_diagnostic(
        models[0].name,
        args.store,
        args.out,
        steps=_ints(args.probe_steps, "--probe-steps"),
        folds=args.folds,
        scene_steps=args.steps if args.steps is not None else _trained_steps(models[0].name),
    )
    print(diag.markdown())
    print("wrote " + ", ".join(str(p) for p in diag.paths))
    return 0
