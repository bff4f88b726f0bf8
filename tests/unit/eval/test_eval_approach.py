"""The closest-approach measure of rollouts: kept from the environment, summarised, absent where
the environment has none; and the UR5e environment's distance itself."""

import numpy as np
import pytest
from eval_standins import FakeEnv, FakeEnvSpec, StandInPolicy

from lifd.eval.report import summarize
from lifd.eval.rollout import run_rollout
from lifd.eval.seeds import EpisodeKey, episode_seed


class NearingEnv(FakeEnv):
    """Distances 0.5, 0.3, 0.1, 0.4, 0.2, ... at reset and after each step (t = 0, 1, ...)."""

    PATH = (0.5, 0.3, 0.1, 0.4)

    def approach_distance(self):
        return self.PATH[self.t] if self.t < len(self.PATH) else 0.2


def key(task="A", s=0, i=0):
    return EpisodeKey(task, s, i, episode_seed(s, task, i))


def test_rollout_keeps_the_least_distance_over_the_episode():
    env = NearingEnv("A", FakeEnvSpec(check_step=99, max_steps=6))
    r = run_rollout(env, StandInPolicy(), key())
    assert r.steps == 6
    assert r.closest_approach == pytest.approx(0.1)
    assert r.summary()["closest_approach_cm"] == pytest.approx(10.0)


def test_environment_without_a_distance_gives_none():
    r = run_rollout(FakeEnvSpec(check_step=99, max_steps=4).make("A"), StandInPolicy(), key())
    assert r.closest_approach is None
    assert r.summary()["closest_approach_cm"] is None
    group = summarize([r])["groups"][0]
    assert group["average"]["closest_approach_cm"] is None
    assert group["tasks"]["A"]["closest_approach_cm"] is None


def test_summary_averages_the_closest_approach_in_cm():
    runs = []
    for s, path in ((0, (0.5, 0.1)), (1, (0.5, 0.3))):
        env = NearingEnv("A", FakeEnvSpec(check_step=99, max_steps=2))
        env.PATH = path
        runs.append(run_rollout(env, StandInPolicy(), key(s=s)))
    stat = summarize(runs)["groups"][0]["average"]["closest_approach_cm"]
    # min over (reset, step 1, step 2 = 0.2 fallback): 0.1 and 0.2 m.
    assert stat["mean"] == pytest.approx(15.0)


def test_ur5e_distance_is_from_the_tool_point_to_the_nearest_task_object():
    from lifd.eval.envs import EnvSpec

    env = EnvSpec(suite="ur5e", resolution=(32, 32), view_resolution=(32, 32)).make("OM")
    try:
        env.reset(3)
        world = env.env.world
        block, _ = world.pose("pink_block")
        tcp = world.data.site_xpos[world.handles.tcp_site]
        assert env.approach_distance() == pytest.approx(float(np.linalg.norm(block - tcp)))
        assert 0.05 < env.approach_distance() < 1.0  # the arm starts above the table
    finally:
        env.close()


def test_markdown_has_an_approach_table_only_when_measured():
    from lifd.eval.report import summary_markdown

    measured = run_rollout(
        NearingEnv("A", FakeEnvSpec(check_step=99, max_steps=3)), StandInPolicy(), key()
    )
    text = summary_markdown(summarize([measured]))
    assert "Closest approach" in text
    assert "| **average** | 10.0" in text
    plain = run_rollout(FakeEnvSpec(check_step=99, max_steps=3).make("A"), StandInPolicy(), key())
    assert "Closest approach" not in summary_markdown(summarize([plain]))
