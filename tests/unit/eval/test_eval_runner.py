import json

import numpy as np
import pytest
from eval_standins import BASE, FakeEnvSpec, StandInFactory, StandInPolicy, teacher

from lifd.data.schema import DemoReader
from lifd.envs.occlusion import RoiMask, default_tolerance
from lifd.errors import ConfigError, NonFiniteError
from lifd.eval.report import summarize, summary_markdown, write_report
from lifd.eval.rollout import Perturbation, run_rollout
from lifd.eval.runner import RecordOptions, evaluate
from lifd.eval.seeds import EpisodeKey, episode_seed
from lifd.eval.video import read_video, write_video
from lifd.policy.baselines import HoldPolicy, RandomPolicy
from lifd.policy.protocol import scene_tokens


def key(task="A", s=0, i=0):
    return EpisodeKey(task, s, i, episode_seed(s, task, i))


def test_rollout_succeeds_and_scores_the_sci_through_the_matching():
    env = FakeEnvSpec(check_step=12, max_steps=20).make("A")
    r = run_rollout(env, StandInPolicy(), key(), teacher=teacher)
    assert r.success
    assert r.first_success == 12
    assert r.steps == 13
    # every step: cos = 0.9 after undoing the reversed token order -> SCI = 0.1
    assert r.c is not None
    assert r.c.shape == (13,)
    np.testing.assert_allclose(r.c, BASE, atol=1e-6)
    assert r.sci == pytest.approx(1 - BASE, abs=1e-6)
    assert r.act_seconds.shape == (13,)


def test_rollout_too_short_for_the_warmup_has_c_but_no_sci():
    env = FakeEnvSpec(check_step=3).make("A")
    r = run_rollout(env, StandInPolicy(), key(), teacher=teacher)
    assert r.steps == 4
    assert r.c is not None
    assert r.sci is None


def test_occlusion_reaches_the_policy_image_only_with_the_asked_fraction():
    env = FakeEnvSpec(check_step=3, threshold=0.65).make("A")
    seen = run_rollout(
        env, StandInPolicy(rate=0.0), key(), perturbation=Perturbation(occlusion=0.3), keep=True
    )
    assert seen.frames is not None
    gray = (seen.frames == 128).all(axis=-1).mean(axis=(1, 2))
    np.testing.assert_allclose(gray, 0.3, atol=default_tolerance(32, 32, 0.3))
    assert seen.success  # 70 % visible >= 0.65
    # the squares move from step to step but repeat for the same episode
    again = run_rollout(
        env, StandInPolicy(rate=0.0), key(), perturbation=Perturbation(occlusion=0.3), keep=True
    )
    np.testing.assert_array_equal(seen.frames, again.frames)
    assert not np.array_equal(seen.frames[0], seen.frames[1])
    blocked = run_rollout(
        env, StandInPolicy(rate=0.0), key(), perturbation=Perturbation(occlusion=0.4)
    )
    assert not blocked.success


def test_roi_mask_covers_exactly_its_steps():
    env = FakeEnvSpec(check_step=99, max_steps=30).make("A")
    r = run_rollout(
        env, StandInPolicy(), key(), perturbation=Perturbation(roi=RoiMask()), keep=True
    )
    masked = (r.frames == 128).all(axis=-1).any(axis=(1, 2))
    assert masked.nonzero()[0].tolist() == list(range(12, 25))
    assert r.proprio is not None
    assert r.proprio[:, 0].tolist() == list(range(30))


def test_memory_is_zeroed_before_the_step_it_names():
    env = FakeEnvSpec(check_step=99, max_steps=25).make("A")
    policy = StandInPolicy()
    run_rollout(env, policy, key(), perturbation=Perturbation(zero_memory_at=(10, 20)))
    assert policy.zeroed_at == [10, 20]
    with pytest.raises(ConfigError, match="zero_memory"):
        run_rollout(
            env, HoldPolicy.for_env(env), key(), perturbation=Perturbation(zero_memory_at=(3,))
        )


def test_a_nan_action_stops_the_episode_with_a_clear_error():
    env = FakeEnvSpec().make("A")
    with pytest.raises(NonFiniteError, match="A_s0_r0 step 2"):
        run_rollout(env, StandInPolicy(nan_at=2), key())


def test_baselines_hold_and_draw_reproducibly():
    env = FakeEnvSpec().make("A")
    env.reset(0)
    hold = HoldPolicy.for_env(env)
    hold.reset("x")
    np.testing.assert_array_equal(hold.act({}), np.zeros(2))
    a, b = RandomPolicy.for_env(env), RandomPolicy.for_env(env)
    a.seed(7)
    b.seed(7)
    x, y = a.act({}), b.act({})
    np.testing.assert_array_equal(x, y)
    assert np.all(x >= env.action_low)
    assert np.all(x <= env.action_high)


def test_scene_tokens_reads_mappings_objects_and_batches():
    class P:
        def __init__(self):
            self.diagnostics = {"scene": np.ones((1, 3, 2))}

    assert scene_tokens(P()).shape == (3, 2)
    assert scene_tokens(object()) is None


def test_evaluate_matches_episodes_and_writes_reports_store_and_videos(tmp_path):
    record = RecordOptions(
        store=str(tmp_path / "rollouts"), video_dir=str(tmp_path / "videos"), videos=1, suite="fake"
    )
    methods = {"standin": StandInFactory(), "hold": HoldPolicy.for_env}
    results = evaluate(
        methods, ["A", "B"], env=FakeEnvSpec(), seeds=2, rollouts=2, record=record, progress=False
    )
    assert len(results) == 16
    by = {(r.method, r.key.name): r for r in results}
    for name in ("A_s0_r0", "B_s1_r1"):
        assert by["standin", name].key.seed == by["hold", name].key.seed
    assert all(by["standin", n].success for _, n in by if _ == "standin")
    assert not any(r.success for r in results if r.method == "hold")
    summary = summarize(results, suite="fake")
    groups = {g["method"]: g for g in summary["groups"]}
    assert groups["standin"]["average"]["success"]["mean"] == 1.0
    assert groups["hold"]["average"]["success"]["mean"] == 0.0
    text = summary_markdown(summary)
    assert "| **average** | 100.0 ± 0.0 | 0.0 ± 0.0 |" in text
    jpath, mpath = write_report(tmp_path, summary, text)
    assert json.loads(jpath.read_text())["groups"][0]["tasks"]["A"]["success"]["n"] == 4
    assert mpath.read_text().startswith("# Evaluation")
    reader = DemoReader(tmp_path / "rollouts")
    assert len(reader) == 16
    metas = [reader.store.meta(i) for i in range(16)]
    assert {m["method"] for m in metas} == {"standin", "hold"}
    hold_ep = next(i for i, m in enumerate(metas) if m["method"] == "hold")
    assert reader.store.episode(hold_ep)["rgb"].shape == (30, 32, 32, 3)
    videos = sorted(p.name for p in (tmp_path / "videos").iterdir())
    assert videos == [
        "hold_none_A_s0_r0.mp4",
        "hold_none_B_s0_r0.mp4",
        "standin_none_A_s0_r0.mp4",
        "standin_none_B_s0_r0.mp4",
    ]
    frames = read_video(tmp_path / "videos" / "hold_none_A_s0_r0.mp4")
    assert frames.shape == (30, 32, 32, 3)


@pytest.mark.slow  # spawns two worker processes (seconds each on a loaded machine)
def test_workers_give_the_same_results_as_one_process():
    methods = {"standin": StandInFactory()}
    kw = {
        "env": FakeEnvSpec(),
        "seeds": 1,
        "rollouts": 2,
        "perturbations": [Perturbation(occlusion=0.35)],
        "progress": False,
    }
    one = evaluate(methods, ["A", "B"], workers=1, **kw)
    two = evaluate(methods, ["A", "B"], workers=2, **kw)
    assert [(r.key, r.success, r.steps) for r in one] == [(r.key, r.success, r.steps) for r in two]


def test_video_round_trip_keeps_the_picture(tmp_path):
    frames = np.zeros((5, 48, 64, 3), dtype=np.uint8)
    frames[:, :, :32, 0] = 255  # left half red
    path = write_video(tmp_path / "v.mp4", frames, fps=5)
    back = read_video(path)
    assert back.shape == frames.shape
    assert back[2, 24, 10, 0] > 200
    assert back[2, 24, 10, 2] < 60
    assert back[2, 24, 50].max() < 60


def test_a_failing_policy_stops_the_run_but_keeps_what_was_recorded(tmp_path):
    record = RecordOptions(store=str(tmp_path / "rollouts"), suite="fake")
    methods = {"good": StandInFactory(), "bad": StandInFactory(nan_at=2)}
    with pytest.raises(NonFiniteError, match="bad on A_s0_r0 step 2"):
        evaluate(
            methods, ["A"], env=FakeEnvSpec(), seeds=1, rollouts=3, record=record, progress=False
        )
    reader = DemoReader(tmp_path / "rollouts")
    assert len(reader) == 3
    assert {reader.store.meta(i)["method"] for i in range(3)} == {"good"}


def test_sci_average_is_task_balanced_within_each_seed():
    from lifd.eval.rollout import RolloutResult

    def result(task, seed, i, value):
        return RolloutResult(
            key(task, seed, i), "m", Perturbation(), True, 20, 3, np.zeros(20), sci=value
        )

    # seed 0: A has 0.1, 0.3 (mean 0.2), B has 0.6 -> 0.4; seed 1: A 0.2, B 0.4 -> 0.3
    rs = [result("A", 0, 0, 0.1), result("A", 0, 1, 0.3), result("B", 0, 0, 0.6)]
    rs += [result("A", 1, 0, 0.2), result("B", 1, 0, 0.4)]
    g = summarize(rs)["groups"][0]
    assert g["average"]["sci"]["per_seed"] == {"0": pytest.approx(0.4), "1": pytest.approx(0.3)}
    assert g["average"]["sci"]["mean"] == pytest.approx(0.35)
    assert g["average"]["sci"]["se"] == pytest.approx(0.05)
    assert g["tasks"]["A"]["sci"]["mean"] == pytest.approx(0.2)
