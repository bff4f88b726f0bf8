"""Evaluation results as numbers, JSON and Markdown tables.

:func:`summarize` groups rollouts by method and perturbation and gives, per task, success and
(when measured) SCI as mean ± SE (`lifd.eval.stats`), and the suite average as the mean of task
means. The SCI average follows the paper: within each seed, rollout SCI is averaged within each
task and then equally across tasks (the Rust core's `lifd.sci.task_mean`); the seeds' values
give the mean ± SE.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lifd import sci
from lifd.eval.rollout import RolloutResult
from lifd.eval.stats import MeanSE, mean_se, suite_average, task_stat

__all__ = ["markdown_table", "summarize", "summary_markdown", "write_report"]


def _sci_average(rollouts: Sequence[RolloutResult]) -> MeanSE | None:
    scored = [(r.key.seed_index, r.key.task, float(r.sci)) for r in rollouts if r.sci is not None]
    if not scored:
        return None
    seeds = sorted({s for s, _, _ in scored})
    if len(seeds) >= 2:
        per_seed = {}
        for seed in seeds:
            mine = [(t, v) for s, t, v in scored if s == seed]
            per_seed[seed] = sci.task_mean([v for _, v in mine], [t for t, _ in mine]).overall
        mean, se = mean_se(list(per_seed.values()))
        return MeanSE(mean=mean, se=se, n=len(scored), per_seed=per_seed)
    tasks = {
        task: task_stat([(s, v) for s, t, v in scored if t == task])
        for task in dict.fromkeys(t for _, t, _ in scored)
    }
    return suite_average(tasks)


def summarize_group(rollouts: Sequence[RolloutResult]) -> dict[str, Any]:
    """Per-task and average success / SCI / steps of one method under one perturbation.

    Returns:
        ``{"tasks": {task: {"success", "sci", "closest_approach_cm", "mean_steps",
        "mean_act_ms"}}, "average": {"success", "sci", "closest_approach_cm"}}`` with
        :meth:`MeanSE.to_json` objects (``sci`` None without SCI, ``closest_approach_cm`` None
        where the environment measures no approach).
    """
    tasks: dict[str, Any] = {}
    success: dict[str, MeanSE] = {}
    near: dict[str, MeanSE] = {}
    for task in dict.fromkeys(r.key.task for r in rollouts):
        mine = [r for r in rollouts if r.key.task == task]
        success[task] = task_stat([(r.key.seed_index, float(r.success)) for r in mine])
        with_sci = [(r.key.seed_index, float(r.sci)) for r in mine if r.sci is not None]
        with_near = [
            (r.key.seed_index, 100.0 * r.closest_approach)
            for r in mine
            if r.closest_approach is not None
        ]
        if with_near:
            near[task] = task_stat(with_near)
        times = np.concatenate([r.act_seconds for r in mine]) if mine else np.zeros(0)
        tasks[task] = {
            "success": success[task].to_json(),
            "sci": task_stat(with_sci).to_json() if with_sci else None,
            "closest_approach_cm": near[task].to_json() if task in near else None,
            "mean_steps": float(np.mean([r.steps for r in mine])),
            "mean_act_ms": float(times.mean() * 1e3) if times.size else None,
        }
    sci_avg = _sci_average(rollouts)
    return {
        "tasks": tasks,
        "average": {
            "success": suite_average(success).to_json(),
            "sci": None if sci_avg is None else sci_avg.to_json(),
            "closest_approach_cm": suite_average(near).to_json() if near else None,
        },
    }


def summarize(results: Iterable[RolloutResult], **context: Any) -> dict[str, Any]:  # noqa: ANN401
    """Everything of a run as one JSON-ready object.

    Args:
        results: the rollouts (any methods and perturbations).
        **context: extra top-level keys (suite, seeds, rollouts, device, a note on scale).

    Returns:
        ``{**context, "tasks": [...], "groups": [{"method", "perturbation", "label", **
        summarize_group}], "rollouts": [RolloutResult.summary(), ...]}``.
    """
    res = list(results)
    groups = []
    for method in dict.fromkeys(r.method for r in res):
        for label in dict.fromkeys(r.perturbation.label for r in res if r.method == method):
            mine = [r for r in res if r.method == method and r.perturbation.label == label]
            groups.append(
                {
                    "method": method,
                    "perturbation": mine[0].perturbation.to_json(),
                    "label": label,
                    **summarize_group(mine),
                }
            )
    return {
        **context,
        "tasks": list(dict.fromkeys(r.key.task for r in res)),
        "groups": groups,
        "rollouts": [r.summary() for r in res],
    }


def _cell(stat: dict[str, Any] | None, scale: float, digits: int) -> str:
    if stat is None or stat.get("mean") is None:
        return "-"
    m = f"{stat['mean'] * scale:.{digits}f}"
    se = stat.get("se")
    return (
        m
        if se is None or (isinstance(se, float) and math.isnan(se))
        else f"{m} ± {se * scale:.{digits}f}"
    )


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured Markdown table (numbers right-aligned)."""

    def fmt(v: object) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4f}"
        return str(v)

    numeric = [
        bool(rows)
        and all(isinstance(r[i], int | float) and not isinstance(r[i], bool) for r in rows)
        for i in range(len(header))
    ]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---:" if n else "---" for n in numeric) + "|",
    ]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def summary_markdown(summary: dict[str, Any], title: str = "Evaluation") -> str:
    """Markdown of a :func:`summarize` result: success, SCI and closest-approach tables.

    One set per perturbation; the SCI and closest-approach tables only where the rollouts
    measured them. Rows are the tasks and their average (mean of task means); columns the
    methods; cells are ``mean ± SE`` (success in percent, approach in cm).
    """
    lines = [f"# {title}", ""]
    ctx = {k: v for k, v in summary.items() if k not in ("groups", "rollouts", "tasks")}
    for k, v in ctx.items():
        lines.append(f"- **{k}**: {v}")
    if ctx:
        lines.append("")
    tasks = summary["tasks"]
    groups = summary["groups"]
    for label in dict.fromkeys(g["label"] for g in groups):
        mine = [g for g in groups if g["label"] == label]
        header = ["task", *[f"{g['method']} success %" for g in mine]]
        rows: list[list[object]] = []
        for task in tasks:
            rows.append(
                [task, *[_cell(g["tasks"].get(task, {}).get("success"), 100, 1) for g in mine]]
            )
        rows.append(["**average**", *[_cell(g["average"]["success"], 100, 1) for g in mine]])
        lines += [f"## Perturbation: {label}", "", markdown_table(header, rows), ""]
        if any(g["average"]["sci"] is not None for g in mine):
            sci_rows: list[list[object]] = []
            for task in tasks:
                sci_rows.append(
                    [task, *[_cell(g["tasks"].get(task, {}).get("sci"), 1, 3) for g in mine]]
                )
            sci_rows.append(["**average**", *[_cell(g["average"]["sci"], 1, 3) for g in mine]])
            sci_header = ["task", *[f"{g['method']} SCI" for g in mine]]
            lines += ["SCI (lower is better):", "", markdown_table(sci_header, sci_rows), ""]
        if any(g["average"].get("closest_approach_cm") is not None for g in mine):
            near_rows: list[list[object]] = [
                [
                    task,
                    *[
                        _cell(g["tasks"].get(task, {}).get("closest_approach_cm"), 1, 1)
                        for g in mine
                    ],
                ]
                for task in tasks
            ]
            near_rows.append(
                [
                    "**average**",
                    *[_cell(g["average"].get("closest_approach_cm"), 1, 1) for g in mine],
                ]
            )
            near_header = ["task", *[f"{g['method']} cm" for g in mine]]
            lines += [
                "Closest approach of the gripper to a task object [cm] (lower is nearer):",
                "",
                markdown_table(near_header, near_rows),
                "",
            ]
    return "\n".join(lines)


def write_report(
    out_dir: str | os.PathLike[str], summary: dict[str, Any], markdown: str, name: str = "eval"
) -> tuple[Path, Path]:
    """Write ``<name>.json`` and ``<name>.md`` into ``out_dir`` (created).

    Returns:
        (json path, markdown path).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jpath, mpath = out / f"{name}.json", out / f"{name}.md"
    jpath.write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    mpath.write_text(markdown + "\n")
    return jpath, mpath
