"""Scripted UR5e experts succeed on every task family (slow: whole simulated episodes).

`expert_success_table` is the measurement the project reports (issue 6 asks for at least 90 %
over 50 seeds per family); the test below runs the same code over fewer seeds.
"""

from __future__ import annotations

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

from lifd.envs.ur5e.experts import ExpertStats, evaluate_expert
from lifd.envs.ur5e.tasks import FAMILIES

pytestmark = pytest.mark.slow


def expert_success_table(seeds: int = 50) -> dict[str, ExpertStats]:
    """Expert success per family over seeds ``0 .. seeds-1`` (no rendering).

    Takes about 10 min for 50 seeds on one idle CPU core, 29 min on a shared, loaded one (SA,
    four pick-and-places per episode, is two thirds of it). Print with::

        for fam, st in expert_success_table().items():
            print(fam, f"{st.rate:.2f}", f"{st.mean_steps:.0f} steps", st.seeds, st.successes)
    """
    return {fam: evaluate_expert(fam, seeds) for fam in FAMILIES}


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_success_rate(family):
    stats = evaluate_expert(family, range(100, 110))  # seeds disjoint from the 50 reported
    failed = [s for s, ok in zip(stats.seeds, stats.successes, strict=True) if not ok]
    assert stats.rate >= 0.8, f"{family}: expert failed on seeds {failed}"
