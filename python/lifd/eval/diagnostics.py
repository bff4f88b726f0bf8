"""Diagnostics over matched rollouts: SCI, occlusion sweep, memory zeroing, ablations.

Each function runs its rollouts through `lifd.eval.runner.evaluate` (so every arm meets the same
episodes and the same occluder squares), writes ``<name>.json``, ``<name>.md`` and
``<name>.png`` into the output folder, and returns a :class:`Diagnostic`. The ROI mask and the
latency sweep live in `lifd.eval.roi` and `lifd.eval.latency`.

What a diagnostic needs from the policy: the SCI asks ``policy.diagnostics`` for ``Ŝ_t`` and a
teacher callable for ``S*_t`` (`lifd.eval.rollout.TeacherFn`); memory zeroing asks for
``zero_memory()``. Any policy with those works, trained or a stand-in.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lifd.errors import ConfigError
from lifd.eval.plots import bar_plot, curve_plot
from lifd.eval.policies import (
    NO_CFG_RETRAINED,
    NO_CFG_W0,
    PolicyFactory,
    PolicySpec,
    may_have,
)
from lifd.eval.report import markdown_table, summarize
from lifd.eval.rollout import Perturbation, RolloutResult, TeacherFn
from lifd.eval.runner import EnvFactory, RecordOptions, evaluate

__all__ = [
    "OCCLUSION_LEVELS",
    "ZEROING_STEPS",
    "Diagnostic",
    "RunSettings",
    "ablation_variants",
    "compare_methods",
    "memory_zeroing",
    "occlusion_sweep",
    "sci_diagnostic",
    "write_diagnostic",
]

OCCLUSION_LEVELS: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
"""The paper's sweep: 0-60 % of each policy image, in 10 % steps."""
ZEROING_STEPS: tuple[int, ...] = (10, 20, 40)
"""Steps at which memory is zeroed (paper: on the long-horizon family)."""


@dataclass(frozen=True)
class RunSettings:
    """How a diagnostic runs its rollouts.

    Attributes:
        tasks: task names.
        env: the environment factory.
        seeds: base seeds S.
        rollouts: rollouts N per task and seed.
        workers: processes.
        teacher: the frozen teacher (None: no SCI).
        record: store / video options.
        progress: show progress bars.
        context: extra keys written into every report (suite, scale note, device).
    """

    tasks: tuple[str, ...]
    env: EnvFactory
    seeds: int = 3
    rollouts: int = 5
    workers: int = 1
    teacher: TeacherFn | None = None
    record: RecordOptions | None = None
    progress: bool = True
    context: dict[str, Any] = field(default_factory=dict)

    def run(
        self, methods: Mapping[str, PolicyFactory], perturbations: Sequence[Perturbation]
    ) -> list[RolloutResult]:
        """``evaluate`` with these settings."""
        return evaluate(
            methods,
            self.tasks,
            env=self.env,
            seeds=self.seeds,
            rollouts=self.rollouts,
            perturbations=perturbations,
            teacher=self.teacher,
            workers=self.workers,
            record=self.record,
            progress=self.progress,
        )


@dataclass
class Diagnostic:
    """A diagnostic's outcome.

    Attributes:
        name: file stem and title, e.g. ``"occlusion"``.
        header: the table's column titles.
        rows: the table's rows.
        data: the JSON payload (numbers behind the table and plot).
        notes: Markdown lines written under the table.
        paths: the files written (json, md, png).
    """

    name: str
    header: list[str]
    rows: list[list[object]]
    data: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)

    def markdown(self) -> str:
        """The table and notes as Markdown."""
        lines = [f"# Diagnostic: {self.name}", ""]
        context = self.data.get("context", {})
        lines += [f"- **{k}**: {v}" for k, v in context.items()]
        lines += [""] if context else []
        lines += [markdown_table(self.header, self.rows), ""]
        lines += self.notes
        return "\n".join(lines) + "\n"


def write_diagnostic(diag: Diagnostic, out_dir: str | os.PathLike[str]) -> Diagnostic:
    """Write ``<name>.json`` and ``<name>.md`` (the plot is written by the diagnostic)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jpath, mpath = out / f"{diag.name}.json", out / f"{diag.name}.md"
    jpath.write_text(json.dumps(diag.data, indent=1, allow_nan=False) + "\n")
    mpath.write_text(diag.markdown())
    diag.paths[:0] = [jpath, mpath]
    return diag


def _pct(stat: Mapping[str, Any] | None) -> str:
    if stat is None or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    m = f"{100 * stat['mean']:.1f}"
    return m if se is None else f"{m} ± {100 * se:.1f}"


def _num(stat: Mapping[str, Any] | None, digits: int = 3) -> str:
    if stat is None or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    m = f"{stat['mean']:.{digits}f}"
    return m if se is None else f"{m} ± {se:.{digits}f}"


def _group(summary: Mapping[str, Any], method: str, label: str) -> dict[str, Any]:
    for g in summary["groups"]:
        if g["method"] == method and g["label"] == label:
            return dict(g)
    raise ConfigError(f"no results for {method} under {label}")  # pragma: no cover


def _mean_se(stat: Mapping[str, Any] | None) -> tuple[float, float]:
    if stat is None or stat.get("mean") is None:
        return math.nan, math.nan
    se = stat.get("se")
    return float(stat["mean"]), math.nan if se is None else float(se)


def sci_diagnostic(
    methods: Mapping[str, PolicyFactory], settings: RunSettings, out_dir: str | os.PathLike[str]
) -> Diagnostic:
    """SCI per rollout against the frozen teacher, per task and averaged across tasks.

    Raises:
        ConfigError: no teacher in ``settings``.
    """
    if settings.teacher is None:
        raise ConfigError("the SCI diagnostic needs a teacher (a checkpoint with one)")
    results = settings.run(methods, [Perturbation()])
    summary = summarize(results, **settings.context)
    label = Perturbation().label
    header = ["task", *[f"{m} SCI" for m in methods], *[f"{m} success %" for m in methods]]
    rows: list[list[object]] = []
    groups = {m: _group(summary, m, label) for m in methods}
    for task in settings.tasks:
        rows.append(
            [
                task,
                *[_num(groups[m]["tasks"][task]["sci"]) for m in methods],
                *[_pct(groups[m]["tasks"][task]["success"]) for m in methods],
            ]
        )
    rows.append(
        [
            "**average**",
            *[_num(groups[m]["average"]["sci"]) for m in methods],
            *[_pct(groups[m]["average"]["success"]) for m in methods],
        ]
    )
    diag = Diagnostic(
        "sci",
        header,
        rows,
        {"context": settings.context, **summary},
        notes=[
            "SCI = 1 - mean_{t >= W} c_t per rollout (W = 10), averaged within each task, then "
            "equally across tasks within each seed; mean ± SE over seeds."
        ],
    )
    series = {
        m: (
            [_mean_se(groups[m]["tasks"][t]["sci"])[0] for t in settings.tasks],
            [_mean_se(groups[m]["tasks"][t]["sci"])[1] for t in settings.tasks],
        )
        for m in methods
    }
    diag.paths.append(
        bar_plot(
            Path(out_dir) / "sci.png",
            list(settings.tasks),
            series,
            ylabel="SCI (lower is better)",
            title="SCI per task",
        )
    )
    return write_diagnostic(diag, out_dir)


def occlusion_sweep(
    methods: Mapping[str, PolicyFactory],
    settings: RunSettings,
    out_dir: str | os.PathLike[str],
    levels: Sequence[float] = OCCLUSION_LEVELS,
    *,
    squares: int = 1,
) -> Diagnostic:
    """Success (and SCI with a teacher) against the occluded fraction of each policy image."""
    perts = [Perturbation(occlusion=float(f), occluder_squares=squares) for f in levels]
    results = settings.run(methods, perts)
    summary = summarize(results, **settings.context)
    header = ["occlusion %", *[f"{m} success %" for m in methods]]
    with_sci = settings.teacher is not None
    if with_sci:
        header += [f"{m} SCI" for m in methods]
    rows: list[list[object]] = []
    curves: dict[str, tuple[list[float], list[float]]] = {m: ([], []) for m in methods}
    sci_curves: dict[str, list[float | None]] = {m: [] for m in methods}
    for p in perts:
        row: list[object] = [round(100 * p.occlusion)]
        for m in methods:
            g = _group(summary, m, p.label)
            row.append(_pct(g["average"]["success"]))
            mean, se = _mean_se(g["average"]["success"])
            curves[m][0].append(mean)
            curves[m][1].append(se)
            sci_curves[m].append(
                None if g["average"]["sci"] is None else g["average"]["sci"]["mean"]
            )
        if with_sci:
            row += [_num(_group(summary, m, p.label)["average"]["sci"]) for m in methods]
        rows.append(row)
    diag = Diagnostic(
        "occlusion",
        header,
        rows,
        {"context": settings.context, "levels": list(levels), **summary},
        notes=[
            f"Random gray squares ({squares} per image, redrawn each step from the episode seed) "
            "cover the stated fraction of every policy image; suite averages of task means."
        ],
    )
    diag.paths.append(
        curve_plot(
            Path(out_dir) / "occlusion.png",
            [100 * f for f in levels],
            curves,
            right=sci_curves if with_sci else None,
            xlabel="occluded fraction of the policy image [%]",
            left_label="success rate",
            title="Occlusion sweep",
        )
    )
    return write_diagnostic(diag, out_dir)


def memory_zeroing(
    methods: Mapping[str, PolicyFactory],
    settings: RunSettings,
    out_dir: str | os.PathLike[str],
    steps: Sequence[int] = ZEROING_STEPS,
) -> Diagnostic:
    """Success with the memory zeroed at each step, against the unzeroed control (same seeds)."""
    lacking = [m for m, f in methods.items() if not may_have(f, "zero_memory")]
    if lacking:
        raise ConfigError(f"memory zeroing needs policies with zero_memory(); {lacking} have none")
    control = Perturbation()
    perts = [control, *[Perturbation(zero_memory_at=(int(s),)) for s in steps]]
    results = settings.run(methods, perts)
    summary = summarize(results, **settings.context)
    header = [
        "condition",
        *[f"{m} success %" for m in methods],
        *[f"{m} Δ vs control (pts)" for m in methods],
    ]
    rows: list[list[object]] = []
    names = ["control (no zeroing)", *[f"zero at step {s}" for s in steps]]
    series: dict[str, tuple[list[float], list[float]]] = {m: ([], []) for m in methods}
    for name, p in zip(names, perts, strict=True):
        row: list[object] = [name]
        deltas: list[object] = []
        for m in methods:
            g = _group(summary, m, p.label)["average"]["success"]
            c = _group(summary, m, control.label)["average"]["success"]
            row.append(_pct(g))
            deltas.append(f"{100 * (g['mean'] - c['mean']):+.1f}")
            mean, se = _mean_se(g)
            series[m][0].append(mean)
            series[m][1].append(se)
        rows.append(row + deltas)
    diag = Diagnostic(
        "memory",
        header,
        rows,
        {"context": settings.context, "zero_steps": list(steps), **summary},
        notes=[
            "The policy's recurrent memory is set to zero before it sees step t; weights "
            "and noise (seeded per episode) are unchanged, and the episodes are the control's."
        ],
    )
    diag.paths.append(
        bar_plot(
            Path(out_dir) / "memory.png",
            names,
            series,
            ylabel="success rate",
            title="Memory zeroing",
        )
    )
    return write_diagnostic(diag, out_dir)


def ablation_variants(
    methods: Mapping[str, PolicyFactory],
    control: str,
    *,
    no_cfg_w0: bool = False,
    no_cfg_retrained: str | None = None,
    device: str = "cpu",
) -> dict[str, PolicyFactory]:
    """``methods`` with the two named "without CFG" variants added after them.

    Args:
        methods: ``{label: factory}``, the control among them.
        control: the full model's label (a checkpoint :class:`PolicySpec`).
        no_cfg_w0: add :data:`~lifd.eval.policies.NO_CFG_W0`, the control's own weights
            acting with w = 0 (the paper's reading: "preserves the full model").
        no_cfg_retrained: a model folder trained under ``ablation.no_cfg``, added as
            :data:`~lifd.eval.policies.NO_CFG_RETRAINED` (our second reading).
        device: torch device of the retrained model.

    Raises:
        ConfigError: ``no_cfg_w0`` with a control that is not a checkpoint, or a label taken.
    """
    out = dict(methods)
    if no_cfg_w0:
        spec = methods.get(control)
        if not isinstance(spec, PolicySpec) or not spec.is_checkpoint:
            raise ConfigError(f"the w = 0 variant needs a checkpoint control, not {control!r}")
        if NO_CFG_W0 in out:
            raise ConfigError(f"the label {NO_CFG_W0!r} is taken")
        out[NO_CFG_W0] = spec.without_cfg()
    if no_cfg_retrained is not None:
        if NO_CFG_RETRAINED in out:
            raise ConfigError(f"the label {NO_CFG_RETRAINED!r} is taken")
        retrained = PolicySpec(no_cfg_retrained, device=device)
        retrained.check()
        out[NO_CFG_RETRAINED] = retrained
    return out


def compare_methods(
    methods: Mapping[str, PolicyFactory],
    settings: RunSettings,
    out_dir: str | os.PathLike[str],
    *,
    control: str,
    name: str = "ablation",
) -> Diagnostic:
    """A table of variants against a control on the same episodes (ablations, Staged vs Joint).

    Args:
        methods: ``{label: factory}``, the control among them.
        settings: rollouts (SCI when a teacher is given).
        out_dir: the output folder.
        control: the label of the reference variant (the full model, or Staged).
        name: file stem (``"ablation"`` or ``"staged_vs_joint"``).

    Raises:
        ConfigError: ``control`` is not one of the methods.
    """
    if control not in methods:
        raise ConfigError(f"the control {control!r} is not among the variants {list(methods)}")
    results = settings.run(methods, [Perturbation()])
    summary = summarize(results, **settings.context)
    label = Perturbation().label
    ctrl = _group(summary, control, label)["average"]["success"]["mean"]
    header = ["variant", "SR %", "Δ SR vs control (pts)", "SCI"]
    rows: list[list[object]] = []
    series: dict[str, tuple[list[float], list[float]]] = {"success": ([], [])}
    for m in methods:
        g = _group(summary, m, label)["average"]
        rows.append(
            [
                f"**{m}**" if m == control else m,
                _pct(g["success"]),
                "-" if m == control else f"{100 * (g['success']['mean'] - ctrl):+.1f}",
                _num(g["sci"]),
            ]
        )
        mean, se = _mean_se(g["success"])
        series["success"][0].append(mean)
        series["success"][1].append(se)
    diag = Diagnostic(
        name,
        header,
        rows,
        {"context": settings.context, "control": control, **summary},
        notes=[f"Every variant ran the same episodes; drops are relative to {control}."],
    )
    diag.paths.append(
        bar_plot(
            Path(out_dir) / f"{name}.png", list(methods), series, ylabel="success rate", title=name
        )
    )
    return write_diagnostic(diag, out_dir)
