"""MetaWorld tasks, the suite interface and bad input (task data needs no metaworld)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lifd.envs.metaworld import sim as mw_sim
from lifd.envs.metaworld import tasks as mw_tasks
from lifd.errors import ConfigError, LifdError, NonFiniteError, ShapeError

needs_metaworld = pytest.mark.skipif(
    not mw_sim.available(), reason=mw_sim.unavailable_reason() or "metaworld unavailable"
)


def test_fifty_tasks_each_with_its_own_instruction():
    assert len(mw_tasks.TASKS) == 50
    assert len(set(mw_tasks.TASKS)) == 50
    texts = [mw_tasks.instruction(t) for t in mw_tasks.TASKS]
    assert len(set(texts)) == 50
    assert all(t.endswith(".") and t[0].isupper() and len(t) < 120 for t in texts)
    assert set(mw_tasks.MT10) <= set(mw_tasks.TASKS)
    assert len(mw_tasks.benchmark_tasks("mt10")) == 10
    train, test = mw_tasks.benchmark_tasks("ML45-train"), mw_tasks.benchmark_tasks("ML45-test")
    assert len(train) == 45
    assert not set(train) & set(test)


@pytest.mark.parametrize(
    ("given", "canonical"),
    [("pick-place-v3", "pick-place-v3"), ("Pick_Place", "pick-place-v3"), ("reach", "reach-v3")],
)
def test_task_names_resolve(given, canonical):
    assert mw_tasks.resolve_task(given) == canonical


@pytest.mark.parametrize("bad", ["pick-place-v2", "fly", "", "reach-v3-v3"])
def test_unknown_task_names_raise_a_config_error(bad):
    with pytest.raises(ConfigError, match="unknown MetaWorld v3 task"):
        mw_tasks.resolve_task(bad)
    with pytest.raises(ConfigError, match="unknown MetaWorld benchmark"):
        mw_tasks.benchmark_tasks("MT11")


def test_unreliable_experts_are_flagged_and_excluded():
    flagged = mw_tasks.UNRELIABLE_EXPERTS
    assert set(flagged) <= set(mw_tasks.TASKS)
    assert all(rate < mw_tasks.RELIABLE_EXPERT_RATE for rate in flagged.values())
    kept = mw_tasks.reliable_tasks()
    assert len(kept) == 50 - len(flagged)
    assert not set(kept) & set(flagged)
    borderline = mw_tasks.BORDERLINE_EXPERTS
    assert set(borderline) <= set(kept)
    assert all(rate >= mw_tasks.RELIABLE_EXPERT_RATE for rate in borderline.values())


@needs_metaworld
def test_our_task_list_is_the_package_list():
    import metaworld
    from metaworld.policies import ENV_POLICY_MAP

    assert tuple(metaworld.env_dict.ALL_V3_ENVIRONMENTS) == mw_tasks.TASKS
    assert tuple(metaworld.env_dict.MT10_V3) == mw_tasks.MT10
    assert set(ENV_POLICY_MAP) >= set(mw_tasks.TASKS)


@needs_metaworld
def test_config_and_action_errors():
    from gymnasium.error import ResetNeeded

    from lifd.envs.metaworld import MetaWorldConfig, MetaWorldEnv

    for bad in ({"max_steps": 0}, {"max_steps": 501}, {"resolution": (0, 10)}, {"fovy": 180}):
        with pytest.raises(ConfigError):
            MetaWorldConfig(**bad)
    with pytest.raises(ConfigError, match="unknown MetaWorld v3 task"):
        MetaWorldEnv("drawer-opn")
    env = MetaWorldEnv("drawer-open", MetaWorldConfig(rgb=False, max_steps=3))
    try:
        with pytest.raises(ResetNeeded):
            env.step(np.zeros(4))
        with pytest.raises(ConfigError, match="seed"):
            env.reset(seed=-1)
        env.reset(seed=0)
        with pytest.raises(ShapeError, match=r"\(4,\)"):
            env.step(np.zeros(3))
        with pytest.raises(NonFiniteError):
            env.step([0.0, np.nan, 0.0, 0.0])
        with pytest.raises(LifdError):
            env.step(["a", "b", "c", "d"])
        _, _, _, truncated, info = env.step([3.0, 0.0, 0.0, 0.0])
        assert info["action_clipped"] is True
        assert not truncated
        env.step(np.zeros(4))
        *_, truncated, _ = env.step(np.zeros(4))
        assert truncated  # max_steps = 3
        with pytest.raises(ResetNeeded):
            env.step(np.zeros(4))
    finally:
        env.close()


@needs_metaworld
def test_suite_builds_observes_and_reports(no_gl):
    from lifd.envs.metaworld import MetaWorldEnv, MetaWorldSuite
    from lifd.errors import GLUnavailableError

    suite = MetaWorldSuite()
    assert suite.tasks() == mw_tasks.TASKS
    assert suite.cameras[0] == "front"
    assert len(suite.cameras) == 7
    assert suite.instruction("push") == mw_tasks.INSTRUCTIONS["push-v3"]
    with pytest.raises(ConfigError, match="unknown MetaWorld views"):
        suite.make_env("push", (64, 64), ["front", "sky"], (32, 32))
    with pytest.raises(ConfigError):
        suite.make_env("push", (64, -1), ["front"], (32, 32))
    env = suite.make_env("push", (64, 48), ["front", "top"], (32, 32))
    assert isinstance(env, MetaWorldEnv)
    try:
        try:
            obs, info = suite.reset(env, 5)
        except GLUnavailableError as exc:  # pragma: no cover (machines without EGL/OSMesa)
            no_gl(exc)
        assert info["layout_seed"] == 5
        rgb, proprio = suite.observe(env, obs)
        assert rgb.shape == (48, 64, 3)
        assert proprio.shape == (suite.proprio_dim,)
        assert proprio.dtype == np.float32
        expert = suite.make_expert(env)
        action = expert.act(obs)
        assert action.shape == (suite.action_dim,)
        _, _, _, _, step_info = env.step(action)
        assert suite.success(step_info) is False  # not on the first step
        extras = suite.episode_extras(env)
        json.dumps(extras)
        assert extras["layout_seed"] == 5
        assert np.asarray(extras["policy_extrinsics"]).shape == (4, 4)
        assert np.asarray(extras["policy_intrinsics"])[0, 2] == pytest.approx((64 - 1) / 2)
        with pytest.raises(ConfigError, match="MetaWorldEnv"):
            suite.reset(object(), 0)
    finally:
        env.close()


@needs_metaworld
def test_suite_registers_by_name():
    suite_mod = pytest.importorskip("lifd.envs.suite")
    from lifd.envs.metaworld.suite import MetaWorldSuite, register

    register()
    assert "metaworld" in suite_mod.suite_names()
    assert isinstance(suite_mod.get_suite("metaworld"), MetaWorldSuite)


@needs_metaworld
def test_gymnasium_ids_make_the_env():
    import gymnasium as gym

    from lifd.envs.metaworld import MetaWorldConfig, MetaWorldEnv, env_id, register_envs

    ids = register_envs()
    assert len(ids) == 50
    assert register_envs() == ids
    assert env_id("door open") == "lifd/MetaWorld-door-open-v3"
    env = gym.make(env_id("door-open"), config=MetaWorldConfig(rgb=False), max_episode_steps=10)
    try:
        inner = env.unwrapped
        assert isinstance(inner, MetaWorldEnv)
        assert inner.task == "door-open-v3"
        _, info = env.reset(seed=2)
        assert info["layout_seed"] == 2
    finally:
        env.close()


@needs_metaworld
def test_reliability_command_prints_and_writes_results(tmp_path, capsys):
    from lifd.envs.metaworld.reliability import main, measure_expert

    out = tmp_path / "experts.json"
    assert main(["--seeds", "2", "--tasks", "reach", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "reach-v3" in printed
    assert "2/2" in printed
    assert "below 90%: none" in printed
    rows = json.loads(out.read_text())
    assert rows[0]["task"] == "reach-v3"
    assert rows[0]["rate"] == 1.0
    assert rows[0]["seeds"] == [0, 1]
    with pytest.raises(ConfigError, match="at least one seed"):
        measure_expert("reach", [])
