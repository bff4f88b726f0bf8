import math

import numpy as np
import pytest

from lifd.errors import ConfigError, InvalidInputError, NonFiniteError
from lifd.eval.seeds import episode_plan, episode_seed
from lifd.eval.stats import mean_se, suite_average, task_stat


def test_mean_se_matches_the_textbook_formula():
    mean, se = mean_se([1.0, 0.0, 1.0, 1.0])
    assert mean == pytest.approx(0.75)
    # sample std with ddof=1: sqrt(((.25^2)*3 + .75^2) / 3) = 0.5; se = 0.5 / 2
    assert se == pytest.approx(0.25)
    assert math.isnan(mean_se([0.3])[1])


def test_mean_se_rejects_empty_and_nan():
    with pytest.raises(InvalidInputError):
        mean_se([])
    with pytest.raises(NonFiniteError):
        mean_se([1.0, float("nan")])


def test_task_se_is_over_seed_means_with_several_seeds():
    # seed 0: 2/2, seed 1: 1/2, seed 2: 0/2 -> per-seed rates 1, .5, 0
    scored = [(0, 1.0), (0, 1.0), (1, 1.0), (1, 0.0), (2, 0.0), (2, 0.0)]
    stat = task_stat(scored)
    assert stat.mean == pytest.approx(0.5)
    assert stat.per_seed == {0: 1.0, 1: 0.5, 2: 0.0}
    assert stat.se == pytest.approx(0.5 / math.sqrt(3))  # std(1, .5, 0; ddof=1) = .5
    assert stat.n == 6


def test_task_se_falls_back_to_rollouts_with_one_seed():
    stat = task_stat([(0, 1.0), (0, 0.0), (0, 1.0), (0, 0.0)])
    assert stat.mean == pytest.approx(0.5)
    assert stat.se == pytest.approx(np.std([1, 0, 1, 0], ddof=1) / 2)
    assert stat.text() == f"50.0 ± {100 * stat.se:.1f}"


def test_suite_average_is_the_mean_of_task_means_with_seed_se():
    a = task_stat([(0, 1.0), (0, 1.0), (1, 1.0), (1, 0.0)])  # .75; seeds 1, .5
    b = task_stat([(0, 0.0), (1, 1.0), (1, 1.0), (1, 1.0)])  # unequal counts: mean .75
    avg = suite_average({"A": a, "B": b})
    assert avg.mean == pytest.approx((a.mean + b.mean) / 2)
    # per seed: seed 0 -> (1 + 0) / 2 = .5, seed 1 -> (.5 + 1) / 2 = .75
    assert avg.per_seed == {0: pytest.approx(0.5), 1: pytest.approx(0.75)}
    assert avg.se == pytest.approx(np.std([0.5, 0.75], ddof=1) / math.sqrt(2))


def test_suite_average_with_one_seed_combines_task_ses():
    a = task_stat([(0, 1.0), (0, 0.0)])
    b = task_stat([(0, 1.0), (0, 1.0), (0, 0.0)])
    avg = suite_average({"A": a, "B": b})
    assert avg.se == pytest.approx(math.sqrt(a.se**2 + b.se**2) / 2)
    js = avg.to_json()
    assert js["n"] == 5
    assert js["per_seed"] == {"0": pytest.approx((0.5 + 2 / 3) / 2)}


def test_episode_seed_is_matched_and_distinct():
    assert episode_seed(0, "OM", 3) == episode_seed(0, "OM", 3)
    seeds = {episode_seed(s, t, i) for s in range(3) for t in ("OM", "LR") for i in range(20)}
    assert len(seeds) == 120
    assert all(0 <= s < 2**31 for s in seeds)
    with pytest.raises(ConfigError):
        episode_seed(-1, "OM", 0)
    with pytest.raises(ConfigError):
        episode_seed(0, "", 0)


def test_episode_plan_does_not_depend_on_the_other_tasks_or_counts():
    small = episode_plan(["LR"], 1, 2)
    big = episode_plan(["OM", "LR"], 3, 5)
    lr_big = {(k.seed_index, k.rollout): k.seed for k in big if k.task == "LR"}
    for k in small:
        assert lr_big[(k.seed_index, k.rollout)] == k.seed
    assert [k.name for k in big[:2]] == ["OM_s0_r0", "OM_s0_r1"]
    assert len(big) == 30
    with pytest.raises(ConfigError):
        episode_plan(["OM", "OM"], 1, 1)
    with pytest.raises(ConfigError):
        episode_plan(["OM"], 0, 1)


def test_env_spec_and_task_names_are_checked_before_any_world_is_built():
    from lifd.eval.envs import EnvSpec, suite_tasks

    with pytest.raises(ConfigError, match="resolution"):
        EnvSpec(resolution=(8, 8))
    with pytest.raises(ConfigError, match="max_steps"):
        EnvSpec(max_steps=0)
    assert suite_tasks("ur5e") == ("OM", "SA", "HTR", "LR")
    assert suite_tasks("ur5e", "lr, om") == ("LR", "OM")
    with pytest.raises(ConfigError, match="twice"):
        suite_tasks("ur5e", "OM,om")
    with pytest.raises(ConfigError, match="suite"):
        suite_tasks("nowhere")


def test_an_env_spec_scene_reaches_the_world():
    pytest.importorskip("mujoco")
    from lifd.eval.envs import EnvSpec

    counts = {}
    for scene in ("full", "plain"):
        env = EnvSpec(resolution=(32, 32), view_resolution=(32, 32), scene=scene).make("OM")
        try:
            counts[scene] = 0
            for seed in range(4):
                env.reset(seed)
                counts[scene] += len(env.env.variation.distractors)
        finally:
            env.close()
    assert counts["plain"] == 0 < counts["full"]
    with pytest.raises(ConfigError, match="scene must be one of"):
        EnvSpec(suite="ur5e", scene="noir").make("OM")
