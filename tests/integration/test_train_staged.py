"""The Staged schedule end to end on a tiny procedural demo store: the proof numbers move."""

from __future__ import annotations

import json

import pytest
import torch

from lifd.cli.main import main
from lifd.train.fixture import SMALL_OVERRIDES, synthetic_demo_store

pytestmark = pytest.mark.slow


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread: on the shared 2-core machine more threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_staged_run_improves_teacher_imagine_and_policy(tmp_path, capsys):
    store = synthetic_demo_store(tmp_path / "demos", episodes=10, steps=12, view_every=2)
    args = ["train", "staged", "--store", str(store), "--out", str(tmp_path / "run")]
    # 120 steps per stage: Focus standardises Ŝ, so the head must first learn to discount the
    # noise of a barely trained Imagine; after 60 steps its held-out L1 was still above its start
    # (0.81 vs 0.77), after 120 it is 0.68.
    args += ["--steps", "120", "--look-steps", "2", "--batch-size", "8", "--window", "4"]
    args += ["--language", "hashed", "--quiet", "--preset", "tiny"]
    for item in SMALL_OVERRIDES:
        args += ["--set", item]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "SCI of generated tokens" in out
    assert "policy validation L1" in out
    # The store's last action component takes three values: suggested, not applied.
    assert "--set policy.gripper_levels=[0.157,0.863,0.902]" in out
    assert "gripper_levels: []" in (tmp_path / "run" / "policy" / "config.yaml").read_text()
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    teacher, sci, l1 = report["teacher"], report["sci"], report["policy_l1"]
    # The teacher's two subsets agree better on held-out views, without collapse.
    assert teacher["after"]["disagreement"] < teacher["before"]["disagreement"]
    assert teacher["after"]["effective_rank"] > 2
    # Trained completion is closer to the teacher than an untrained one, and than FiLM-only,
    # whose readout learnt from the policy alone (the paper's Table II comparison).
    assert sci["trained"] < sci["untrained"]
    assert sci["trained"] < sci["statistics_only"]
    assert sci["trained"] < sci["film_only"]
    assert "FiLM-only ablation (policy-trained, same steps)" in out
    # The policy's held-out L1 falls; FiLM-only's is reported beside it.
    assert l1["after"] < l1["before"]
    assert l1["film_only"] > 0
    for stage in ("look", "teacher", "imagine", "policy", "policy-film-only"):
        assert (tmp_path / "run" / stage / "report.json").is_file()
    assert (tmp_path / "run" / "policy" / "model" / "model.safetensors").is_file()


def test_a_film_only_staged_run_has_no_stage_3(tmp_path, capsys):
    store = synthetic_demo_store(tmp_path / "demos", episodes=6, steps=8, view_every=2)
    args = ["train", "staged", "--store", str(store), "--out", str(tmp_path / "run")]
    args += ["--steps", "20", "--look-steps", "0", "--batch-size", "4", "--window", "3"]
    args += ["--language", "hashed", "--quiet", "--preset", "tiny"]
    for item in (*SMALL_OVERRIDES, "ablation.film_only=true"):
        args += ["--set", item]
    assert main(args) == 0
    assert "FiLM-only ablation (policy-trained, same steps)" in capsys.readouterr().out
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert set(report["sci"]) == {"untrained", "film_only"}
    assert report["sci"]["film_only"] != report["sci"]["untrained"]  # stage 4 moved the readout
    assert not (tmp_path / "run" / "imagine").exists()
    assert (tmp_path / "run" / "policy" / "imagine.safetensors").is_file()
