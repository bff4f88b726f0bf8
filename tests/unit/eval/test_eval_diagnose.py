import json

import numpy as np
import pytest
from eval_standins import BASE, FakeEnvSpec, StandInFactory, teacher

from lifd.envs.occlusion import RoiMask
from lifd.errors import ConfigError
from lifd.eval.diagnostics import RunSettings, compare_methods, memory_zeroing, occlusion_sweep
from lifd.eval.latency import latency_sweep
from lifd.eval.roi import mean_curve, roi_mask_diagnostic
from lifd.policy.baselines import HoldPolicy

PNG = b"\x89PNG\r\n\x1a\n"


def settings(**kw):
    base = {"tasks": ("A", "B"), "env": FakeEnvSpec(), "seeds": 2, "rollouts": 1, "progress": False}
    return RunSettings(**{**base, **kw})


def assert_files(diag, out):
    assert [p.name for p in diag.paths] == [
        f"{diag.name}.json",
        f"{diag.name}.md",
        f"{diag.name}.png",
    ]
    assert (out / f"{diag.name}.png").read_bytes()[:8] == PNG
    return json.loads((out / f"{diag.name}.json").read_text())


def test_occlusion_sweep_success_falls_and_sci_rises(tmp_path):
    methods = {"standin": StandInFactory(rate=0.0), "hold": HoldPolicy.for_env}
    diag = occlusion_sweep(methods, settings(teacher=teacher), tmp_path, (0.0, 0.3, 0.4, 0.6))
    data = assert_files(diag, tmp_path)
    assert [r[0] for r in diag.rows] == [0, 30, 40, 60]
    # 32x32 images: >= 65 % visible passes; 30 % -> 18x18 px (68 % visible), 40 % -> 20x20 (61 %)
    assert [r[1] for r in diag.rows] == ["100.0 ± 0.0", "100.0 ± 0.0", "0.0 ± 0.0", "0.0 ± 0.0"]
    assert all(r[2] == "0.0 ± 0.0" for r in diag.rows)
    groups = [g for g in data["groups"] if g["method"] == "standin"]
    scis = [g["average"]["sci"] for g in groups]
    assert scis[0] is None  # episodes end at step 3, before the warm-up: no SCI
    assert [g["perturbation"]["occlusion"] for g in groups] == [0.0, 0.3, 0.4, 0.6]
    assert "| 40 | 0.0 ± 0.0 |" in (tmp_path / "occlusion.md").read_text()


def test_occlusion_sweep_sci_follows_the_visible_fraction(tmp_path):
    s = settings(
        teacher=teacher, env=FakeEnvSpec(check_step=99, max_steps=14), tasks=("A",), seeds=1
    )
    diag = occlusion_sweep({"standin": StandInFactory(rate=0.0)}, s, tmp_path, (0.0, 0.5))
    sci = [float(r[2]) for r in diag.rows]
    assert sci[0] == pytest.approx(1 - BASE, abs=1e-4)
    # 50 % of 32x32 -> a 23x23 square (529 px): SCI = 1 - 0.9 * (1 - 529/1024)
    assert sci[1] == pytest.approx(1 - BASE * (1 - 529 / 1024), abs=1e-4)


def test_memory_zeroing_hurts_only_before_the_decisive_step(tmp_path):
    s = settings(env=FakeEnvSpec(check_step=12, max_steps=30))
    diag = memory_zeroing({"standin": StandInFactory()}, s, tmp_path, (10, 20, 40))
    assert_files(diag, tmp_path)
    assert [r[0] for r in diag.rows] == [
        "control (no zeroing)",
        "zero at step 10",
        "zero at step 20",
        "zero at step 40",
    ]
    assert [r[1] for r in diag.rows] == ["100.0 ± 0.0", "0.0 ± 0.0", "100.0 ± 0.0", "100.0 ± 0.0"]
    assert [r[2] for r in diag.rows] == ["+0.0", "-100.0", "+0.0", "+0.0"]


def test_memory_zeroing_needs_a_policy_with_memory(tmp_path):
    with pytest.raises(ConfigError, match="zero_memory"):
        memory_zeroing({"hold": HoldPolicy.for_env}, settings(), tmp_path, (1,))


def test_roi_mask_summaries_match_hand_computed_numbers(tmp_path):
    # Gray central quarter at steps 12-24 on 32x32 white images: 16x16 px -> 75 % visible.
    # Stand-in: SCI_t = 1 - 0.9 r_t. Pre: r = 1 -> SCI_pre = 0.1. Masked: r = 0.75 ->
    # SCI = 0.325, so dSCI_mask = 0.225. After release r grows by `rate` per step:
    # rate 0.05 -> r = .80 .85 .90 .95 1.0 at steps 25..29; SCI_29 = 0.1 <= 0.12 first -> T_rec 5.
    # rate 1.0 recovers at step 25 -> T_rec 1.
    s = settings(teacher=teacher, env=FakeEnvSpec(check_step=99, max_steps=40))
    methods = {"full": StandInFactory(rate=0.05), "fast": StandInFactory(rate=1.0)}
    diag = roi_mask_diagnostic(methods, s, tmp_path, roi=RoiMask())
    data = assert_files(diag, tmp_path)
    full, fast = data["methods"]["full"], data["methods"]["fast"]
    for m in (full, fast):
        assert m["sci_pre"]["mean"] == pytest.approx(0.1, abs=1e-5)
        assert m["delta_mask"]["mean"] == pytest.approx(0.225, abs=1e-5)
        assert m["scored"] == 4
        assert m["recovered"] == 4
    assert full["t_rec"]["mean"] == pytest.approx(5.0)
    assert fast["t_rec"]["mean"] == pytest.approx(1.0)
    assert full["curve_summary"]["t_rec"] == 5
    curve = np.asarray(full["mean_curve"])
    assert curve.shape == (40,)
    np.testing.assert_allclose(curve[12:25], 0.325, atol=1e-5)
    assert diag.rows[0][:5] == ["full", "0.100 ± 0.000", "0.225 ± 0.000", "5.0 ± 0.0", "4/4"]


def test_roi_mask_needs_a_teacher(tmp_path):
    with pytest.raises(ConfigError, match="teacher"):
        roi_mask_diagnostic({"full": StandInFactory()}, settings(), tmp_path)


def test_mean_curve_averages_unequal_lengths():
    out = mean_curve([np.array([1.0, 2.0, 3.0]), np.array([3.0])])
    np.testing.assert_allclose(out, [2.0, 2.0, 3.0])


def test_compare_methods_reports_drops_against_the_control(tmp_path):
    methods = {"full": StandInFactory(), "broken": HoldPolicy.for_env}
    diag = compare_methods(methods, settings(), tmp_path, control="full")
    assert_files(diag, tmp_path)
    assert diag.rows[0][:3] == ["**full**", "100.0 ± 0.0", "-"]
    assert diag.rows[1][:3] == ["broken", "0.0 ± 0.0", "-100.0"]
    with pytest.raises(ConfigError, match="control"):
        compare_methods(methods, settings(), tmp_path, control="missing")


def test_latency_sweep_sets_j_and_names_the_device(tmp_path):
    seen = []

    class Recording(StandInFactory):
        def __call__(self, env):
            policy = super().__call__(env)
            act = policy.act

            def timed(obs):
                seen.append(policy.steps)
                return act(obs)

            policy.act = timed
            return policy

    diag = latency_sweep(
        Recording(), FakeEnvSpec(), "A", tmp_path, steps=(50, 20), repeats=3, warmup=1
    )
    data = assert_files(diag, tmp_path)
    assert seen == [50] * 4 + [20] * 4
    assert [r[0] for r in diag.rows] == [50, 20]
    assert data["context"]["device"].startswith("CPU")
    assert all(len(r["samples_ms"]) == 3 for r in data["results"])
    with pytest.raises(ConfigError, match="steps"):
        latency_sweep(HoldPolicy.for_env, FakeEnvSpec(), "A", tmp_path)
