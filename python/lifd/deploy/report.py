"""What a deploy run reports: per-episode outcomes and the JSON summary (``deploy.json``).

The success rate is mean ± SE over the judged episodes with `lifd.eval.stats.task_stat` (one
seed: the rollout-level SE, as ``lifd eval --seeds 1`` reports it); an episode cut by an error
is listed but not judged.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lifd.deploy.options import DeployConfig
from lifd.deploy.timing import StepCounters
from lifd.errors import LifdError

__all__ = ["DeployResult", "EpisodeOutcome", "summarize", "write_json"]


@dataclass
class EpisodeOutcome:
    """How one episode went.

    Attributes:
        index: episode number in the run.
        seed: the simulator's reset seed (None on a real camera).
        success: the simulator's success flag at the last frame (False on a real camera).
        failed: the simulator's failure flag.
        steps: actions taken.
        outcome: ``success``, ``failed``, ``step_limit`` or ``error``.
        error: the error's text, if any.
        counters: the scheduling totals.
        loop: the control loop's `RobotStats` as a dict.
        rejected: waypoints the controller refused (unreachable poses), skipped.
    """

    index: int
    seed: int | None
    success: bool = False
    failed: bool = False
    steps: int = 0
    outcome: str = "step_limit"
    error: str | None = None
    counters: StepCounters = field(default_factory=StepCounters)
    loop: dict[str, Any] = field(default_factory=dict)
    rejected: int = 0

    def to_json(self) -> dict[str, Any]:
        """JSON-ready fields (the scheduling totals flattened in)."""
        return {
            "index": self.index,
            "seed": self.seed,
            "success": self.success,
            "failed": self.failed,
            "steps": self.steps,
            "outcome": self.outcome,
            "error": self.error,
            "rejected_waypoints": self.rejected,
            **self.counters.to_json(),
            "loop": {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.loop.items()
            },
        }


@dataclass
class DeployResult:
    """A deploy run's outcome.

    Attributes:
        episodes: one `EpisodeOutcome` per episode run (an episode cut by an error included).
        summary: the JSON summary (also written to ``<out>/deploy.json``).
        error: the error that ended the run early, if any.
    """

    episodes: list[EpisodeOutcome]
    summary: dict[str, Any]
    error: LifdError | None = None


def summarize(
    cfg: DeployConfig,
    task: str | None,
    episodes: list[EpisodeOutcome],
    store: str,
    error: LifdError | None,
) -> dict[str, Any]:
    """The JSON summary of a run (see the module docstring)."""
    from lifd.eval.stats import task_stat

    judged = [e for e in episodes if e.outcome != "error"]
    success = task_stat([(0, float(e.success)) for e in judged]) if judged else None
    totals = StepCounters()
    for e in episodes:
        totals.merge(e.counters)
    return {
        "policy": cfg.policy,
        "task": task,
        "camera": cfg.camera,
        "robot": f"{cfg.robot}:{cfg.rtde_port}",
        "rate": cfg.rate,
        "frequency": cfg.frequency,
        "base_seed": cfg.seed,
        "episodes": len(episodes),
        "success": success.to_json() if success is not None else None,
        "success_text": success.text() + " %" if success is not None else None,
        "scheduling": totals.to_json(),
        "rejected_waypoints": sum(e.rejected for e in episodes),
        "per_episode": [e.to_json() for e in episodes],
        "store": store,
        "error": None if error is None else f"{type(error).__name__}: {error}",
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON atomically (NaN refused)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(path)
