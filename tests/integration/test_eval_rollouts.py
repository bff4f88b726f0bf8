"""``lifd eval`` on the simulated UR5e: the scripted expert scores high, holding still scores 0.

A tiny run (one family, one seed, two rollouts, short episodes, small images), in two worker
processes, recorded into a store with a video. Slow tier: minutes of MuJoCo on two cores.
"""

import json

import pytest

from lifd.cli.main import main
from lifd.data.schema import DemoReader
from lifd.eval.video import read_video

pytestmark = pytest.mark.slow


def test_expert_beats_hold_on_matched_episodes(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    out = tmp_path / "eval"
    args = ["eval", "--policy", "expert", "--baselines", "hold", "--tasks", "OM"]
    args += ["--seeds", "1", "--rollouts", "2", "--max-steps", "90", "--resolution", "48"]
    assert main([*args, "--workers", "2", "--videos", "1", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "eval.json").read_text())
    groups = {g["method"]: g for g in summary["groups"]}
    assert groups["expert"]["average"]["success"]["mean"] >= 0.5
    assert groups["hold"]["average"]["success"]["mean"] == 0.0
    rollouts = summary["rollouts"]
    expert_seeds = sorted(r["episode_seed"] for r in rollouts if r["method"] == "expert")
    hold_seeds = sorted(r["episode_seed"] for r in rollouts if r["method"] == "hold")
    assert expert_seeds == hold_seeds  # the matched control arm
    assert "| OM |" in (out / "eval.md").read_text()
    reader = DemoReader(out / "rollouts")
    assert len(reader) == 4
    ep = reader.store.episode(reader.episodes(success=None)[0])
    assert ep["rgb"].shape[1:] == (48, 48, 3)
    assert ep["proprio"].shape[1] == 13
    assert ep["action"].shape[1] == 7
    video = read_video(out / "videos" / "expert_none_OM_s0_r0.mp4")
    assert video.shape[1:] == (48, 48, 3)
    assert video.shape[0] == next(
        r["steps"] for r in rollouts if r["method"] == "expert" and r["rollout"] == 0
    )
