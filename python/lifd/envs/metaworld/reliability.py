"""How often each task's scripted expert succeeds: the sweep behind ``UNRELIABLE_EXPERTS``.

An episode is layout ``seed`` (`MetaWorldEnv.reset`), run until the benchmark's first success or
500 steps, without rendering. Run it as a module::

    python -m lifd.envs.metaworld.reliability --seeds 10 [--tasks reach-v3 push-v3] [--json out]

It prints one line per task (successes, rate, mean steps to success) and the tasks under
`lifd.envs.metaworld.tasks.RELIABLE_EXPERT_RATE`. The 50-seed result (all 50 tasks, seeds
0-49; 2 vCPU shared with other jobs, about 40-270 s per task for 40 seeds) is recorded at
`lifd.envs.metaworld.tasks.UNRELIABLE_EXPERTS`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from lifd.envs.metaworld.env import MAX_STEPS, MetaWorldConfig, MetaWorldEnv
from lifd.envs.metaworld.experts import MetaWorldExpert
from lifd.envs.metaworld.tasks import RELIABLE_EXPERT_RATE, TASKS, resolve_task
from lifd.errors import ConfigError

__all__ = ["ExpertResult", "main", "measure_expert"]


@dataclass(frozen=True)
class ExpertResult:
    """One task's expert over a set of layout seeds.

    Attributes:
        task: the task name.
        seeds: the layout seeds tried.
        successes: per seed, whether the expert succeeded within ``max_steps``.
        steps: per seed, steps to the first success (``max_steps`` for a failure).
        seconds: wall time of the sweep.
    """

    task: str
    seeds: tuple[int, ...]
    successes: tuple[bool, ...]
    steps: tuple[int, ...]
    seconds: float

    @property
    def rate(self) -> float:
        """Success rate in ``[0, 1]``."""
        return sum(self.successes) / len(self.successes)

    @property
    def mean_steps_to_success(self) -> float:
        """Mean steps of the successful episodes (NaN when none succeeded)."""
        ok = [s for s, good in zip(self.steps, self.successes, strict=True) if good]
        return sum(ok) / len(ok) if ok else float("nan")


def measure_expert(task: str, seeds: Sequence[int], max_steps: int = MAX_STEPS) -> ExpertResult:
    """Run the scripted expert of ``task`` once per layout seed (no rendering).

    Args:
        task: v3 task name.
        seeds: layout seeds (non-negative integers); at least one.
        max_steps: step budget per episode, in ``[1, 500]``.

    Returns:
        The per-seed outcomes.

    Raises:
        ConfigError: An unknown task, no seeds or a bad step budget.
    """
    if not seeds:
        raise ConfigError("measure_expert needs at least one seed")
    env = MetaWorldEnv(resolve_task(task), MetaWorldConfig(rgb=False, max_steps=max_steps))
    expert = MetaWorldExpert(env)
    successes: list[bool] = []
    steps: list[int] = []
    start = time.perf_counter()
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=int(seed))
            expert.reset()
            ok, n = False, max_steps
            for i in range(max_steps):
                obs, _, terminated, truncated, info = env.step(expert.act(obs))
                if info["success"]:
                    ok, n = True, i + 1
                    break
                if terminated or truncated:
                    break
            successes.append(ok)
            steps.append(n)
    finally:
        env.close()
    return ExpertResult(
        env.task,
        tuple(int(s) for s in seeds),
        tuple(successes),
        tuple(steps),
        time.perf_counter() - start,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: measure experts and print a table (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m lifd.envs.metaworld.reliability")
    parser.add_argument("--seeds", type=int, default=10, help="layout seeds 0..N-1 per task")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="*", default=None, help="default: all 50")
    parser.add_argument("--json", default=None, help="write the results to this file")
    args = parser.parse_args(argv)
    tasks = [resolve_task(t) for t in args.tasks] if args.tasks else list(TASKS)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    results = []
    for task in tasks:
        res = measure_expert(task, seeds)
        results.append(res)
        sys.stdout.write(
            f"{task:30s} {sum(res.successes):3d}/{len(seeds)}  rate {res.rate:.2f}  "
            f"steps {res.mean_steps_to_success:6.1f}  {res.seconds:6.1f} s\n"
        )
        sys.stdout.flush()
    bad = [r for r in results if r.rate < RELIABLE_EXPERT_RATE]
    listed = ", ".join(f"{r.task} {r.rate:.2f}" for r in bad) or "none"
    sys.stdout.write(f"below {RELIABLE_EXPERT_RATE:.0%}: {listed}\n")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump([asdict(r) | {"rate": r.rate} for r in results], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
