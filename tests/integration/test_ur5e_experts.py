"""Scripted UR5e experts succeed on every task family (slow: whole simulated episodes).

`expert_success_table` is the measurement the project reports (the experts must succeed at
least 90 % of the time over 50 seeds per family); the test below runs the same code over fewer
seeds.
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


def test_a_nudged_expert_steers_back_and_still_succeeds():
    import numpy as np

    from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv
    from lifd.envs.ur5e.experts import ScriptedExpert

    env = UR5eTabletopEnv("OM", EnvConfig(rgb=False))
    expert = ScriptedExpert(env)
    try:
        obs, _ = env.reset(seed=3)
        expert.reset()
        first = expert.act(obs)
        assert expert.transporting  # the first move travels toward the block
        plain = expert.act(obs)
        step = float(np.linalg.norm(plain[:3] - first[:3]))
        expert.reset()
        again = expert.act(obs)
        np.testing.assert_array_equal(again, first)
        offset = np.array([0.02, -0.01, 0.0])
        expert.nudge(offset)
        nudged = expert.act(obs)
        # The next step starts where the robot was sent and keeps the step length.
        moved = nudged[:3] - (first[:3] + offset)
        assert float(np.linalg.norm(moved)) == pytest.approx(step, rel=1e-4)
        # ... and points back toward the plain path's goal: it undoes part of the offset.
        assert float(np.linalg.norm(nudged[:3] - plain[:3])) < float(np.linalg.norm(offset))
        with pytest.raises(Exception, match="finite"):
            expert.nudge([np.nan, 0.0, 0.0])

        wins = 0
        for seed in range(5):  # the OM expert under 1 cm of DART noise while it travels
            rng = np.random.default_rng(seed)
            obs, _ = env.reset(seed=seed)
            expert.reset()
            info = {}
            for _ in range(120):
                act = expert.act(obs)
                if expert.transporting:
                    off = np.zeros(3)
                    off[:2] = rng.normal(0.0, 0.01, 2)
                    expert.nudge(off)
                    act = act.copy()
                    act[:3] += off
                obs, _, terminated, truncated, info = env.step(act)
                if terminated or truncated:
                    break
            wins += bool(info.get("success"))
        assert wins >= 4
    finally:
        env.close()
