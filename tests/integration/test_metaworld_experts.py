"""Slow tier: the scripted expert of every MetaWorld v3 task on layout seeds 0-9.

Layouts and physics are deterministic, so these rates are reproducible; the full 50-seed table
behind `UNRELIABLE_EXPERTS` comes from ``python -m lifd.envs.metaworld.reliability --seeds 50``.
"""

from __future__ import annotations

import pytest

from lifd.envs.metaworld import sim as mw_sim
from lifd.envs.metaworld import tasks as mw_tasks

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not mw_sim.available(), reason=mw_sim.unavailable_reason() or "metaworld unavailable"
    ),
]

SEEDS = tuple(range(10))


@pytest.mark.parametrize("task", mw_tasks.TASKS)
def test_expert_success_on_ten_layouts(task):
    from lifd.envs.metaworld.reliability import measure_expert

    result = measure_expert(task, SEEDS)
    assert len(result.successes) == len(SEEDS)
    if task in mw_tasks.UNRELIABLE_EXPERTS:
        # Flagged experts still solve most layouts (demo generation retries the rest).
        assert result.rate >= 0.5, result
    else:
        assert result.rate >= 0.8, result
    ok_steps = [s for s, good in zip(result.steps, result.successes, strict=True) if good]
    assert all(1 <= s < 500 for s in ok_steps)


def test_at_least_47_of_50_experts_are_reliable():
    assert len(mw_tasks.reliable_tasks()) >= 47
