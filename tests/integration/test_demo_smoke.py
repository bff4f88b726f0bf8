"""``lifd demo --scale smoke`` end to end: every phase runs and the report is whole and consistent.

Slow (a few minutes on two quiet cores): real UR5e demos, the four Staged stages, rollouts of the
trained policy, the expert and both baselines. Whether the policy succeeds is not asserted here
(two demos and a few optimiser steps cannot teach it); the default scale measures that.
"""

import json
import math

import numpy as np
import pytest

from lifd.cli.main import main
from lifd.demo import SCALES

pytestmark = pytest.mark.slow

METHODS = ("lifd", "expert", "hold", "random")


def _finite(x):
    return isinstance(x, int | float) and math.isfinite(x)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    code = main(["demo", "--scale", "smoke", "--out", str(out), "--no-progress", "--workers", "1"])
    assert code == 0
    return out


def test_report_folder_holds_markdown_json_and_plots(run, capsys):
    for name in ("report.md", "report.json", "phases.json", "eval/rollouts.json"):
        assert (run / name).is_file(), name
    assert (run / "plots" / "success.png").stat().st_size > 0
    assert (run / "model" / "model.safetensors").is_file()
    text = (run / "report.md").read_text()
    assert "smoke scale" in text
    for method in METHODS:
        assert method in text


def test_report_states_its_scale_and_time(run):
    report = json.loads((run / "report.json").read_text())
    scale = SCALES["smoke"]
    assert report["scale"]["demos"] == scale.demos
    assert report["results"]["data"]["episodes"] == scale.demos
    assert report["seconds"]["total"] > 0
    phases = ("data", "prepare", "look", "teacher", "imagine", "policy", "model", "eval")
    for phase in phases:
        assert report["seconds"][phase] >= 0
    assert sum(report["seconds"][p] for p in phases) <= report["seconds"]["total"] + 1


def test_rollout_numbers_are_finite_and_consistent(run):
    summary = json.loads((run / "eval" / "rollouts.json").read_text())
    scale = SCALES["smoke"]
    per_method = scale.seeds * scale.rollouts
    rollouts = summary["rollouts"]
    clean = [r for r in rollouts if not r["perturbation"]["occlusion"]]
    for method in METHODS:
        mine = [r for r in clean if r["method"] == method]
        assert len(mine) == per_method
        assert all(1 <= r["steps"] <= scale.max_steps for r in mine)
    # Matched episodes: every method met the same reset seeds.
    seeds = {m: sorted(r["episode_seed"] for r in clean if r["method"] == m) for m in METHODS}
    assert len({tuple(v) for v in seeds.values()}) == 1
    occluded = [r for r in rollouts if r["perturbation"]["occlusion"]]
    assert len(occluded) == per_method
    assert {r["method"] for r in occluded} == {"lifd"}
    for group in summary["groups"]:
        mine = [
            r
            for r in rollouts
            if r["method"] == group["method"]
            and r["perturbation"]["occlusion"] == group["perturbation"]["occlusion"]
        ]
        rate = sum(r["success"] for r in mine) / len(mine)
        assert group["average"]["success"]["mean"] == pytest.approx(rate)
    lifd = [r for r in rollouts if r["method"] == "lifd"]
    for r in lifd:  # the trained policy exposes Ŝ_t, so every step has SCI_t
        assert len(r["stepwise_sci"]) == r["steps"]
        assert all(_finite(v) and -1e-6 <= v <= 2 + 1e-6 for v in r["stepwise_sci"])
    for r in rollouts:
        if r["method"] != "lifd":
            assert r["sci"] is None
            assert r["stepwise_sci"] is None


def test_verdict_matches_the_rollouts(run):
    report = json.loads((run / "report.json").read_text())
    rollouts = json.loads((run / "eval" / "rollouts.json").read_text())["rollouts"]

    def rate(method):
        mine = [r for r in rollouts if r["method"] == method and not r["perturbation"]["occlusion"]]
        return sum(r["success"] for r in mine) / len(mine)

    verdict = report["verdict"]
    assert verdict["policy_success"] == pytest.approx(rate("lifd"))
    assert verdict["best_trivial_baseline"] == pytest.approx(max(rate("hold"), rate("random")))
    for stage in ("look", "policy"):
        for when in ("before", "after"):
            values = report["results"][stage][when]
            assert all(_finite(v) for v in values.values() if v is not None)


def test_rerun_into_the_same_folder_skips_every_phase(run, capsys):
    before = (run / "model" / "model.safetensors").stat().st_mtime_ns
    assert main(["demo", "--scale", "smoke", "--out", str(run), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("done before, skipped") == 8
    assert str(run) in out
    assert (run / "model" / "model.safetensors").stat().st_mtime_ns == before


def test_probe_diagnostic_on_the_demo_run(run, tmp_path, capsys):
    from lifd.eval.probes import REPRESENTATIONS, object_starts

    out = tmp_path / "probe"
    args = ["diagnose", "probe", "--policy", str(run / "model"), "--store", str(run / "demos")]
    assert main([*args, "--folds", "2", "--probe-steps", "0,5", "--out", str(out)]) == 0
    assert "| teacher |" in capsys.readouterr().out
    assert (out / "probe.png").stat().st_size > 0
    data = json.loads((out / "probe.json").read_text())
    assert data["steps"] == [0, 5]
    names, starts = object_starts(run / "demos")
    assert names == ("pink_block",)
    assert starts.shape == (SCALES["smoke"].demos, 1, 2)
    for rep in ("mean", *REPRESENTATIONS):
        for step in ("0", "5"):  # the smoke demos carry views every 5 steps
            err, se = data["error_cm"][rep][step]
            assert _finite(err)
            assert _finite(se)
            assert err >= 0
    # Two episodes in two folds: the mean predictor of each is the other one.
    gap = 100 * float(np.linalg.norm(starts[0, 0] - starts[1, 0]))
    assert data["error_cm"]["mean"]["0"][0] == pytest.approx(gap, rel=1e-6)
    axis_gap = 100 * np.abs(starts[0, 0] - starts[1, 0])
    assert data["axis_error_cm"]["mean"]["0"] == pytest.approx(list(axis_gap), rel=1e-6)
    for rep in REPRESENTATIONS:
        ax, ay = data["axis_error_cm"][rep]["5"]
        # mean |e| lies between |(mean |ex|, mean |ey|)| (convexity) and mean |ex| + mean |ey|.
        err = data["error_cm"][rep]["5"][0]
        assert np.hypot(ax, ay) - 1e-9 <= err <= ax + ay + 1e-9
