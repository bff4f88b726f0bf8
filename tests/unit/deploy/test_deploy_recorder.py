"""Deployed episodes in the episode store: per-episode commits, cut episodes kept, appending."""

from __future__ import annotations

import numpy as np
import pytest

from lifd.data.store import EpisodeStore
from lifd.deploy.recorder import TIMING_FIELDS, DeployRecorder, deploy_fields
from lifd.errors import SchemaMismatchError


def timing(t: float, target: float | None = None) -> dict[str, float]:
    return {
        "capture_time": t,
        "controller_time": 100.0 + t,
        "send_time": t + 0.02,
        "target_time": np.nan if target is None else target,
    }


def add_steps(rec: DeployRecorder, n: int, size=(32, 24)) -> None:
    w, h = size
    for i in range(n):
        rgb = np.full((h, w, 3), i, np.uint8)
        rec.add(rgb, np.full(13, i, np.float32), np.full(7, -i, np.float32), timing(i * 0.1))


def test_each_episode_is_committed_with_its_steps_and_meta(tmp_path):
    rec = DeployRecorder(tmp_path / "eps", (32, 24))
    rec.begin({"task": "OM", "seed": 5})
    add_steps(rec, 4)
    assert rec.end(success=True, outcome="success") == 0
    # visible to another reader before the recorder closes (committed, not buffered)
    other = EpisodeStore.open(tmp_path / "eps")
    assert len(other) == 1
    ep = other.episode(0)
    assert ep["rgb"].shape == (4, 24, 32, 3)
    np.testing.assert_array_equal(ep["rgb"][2], np.full((24, 32, 3), 2, np.uint8))
    np.testing.assert_array_equal(ep["action"][3], np.full(7, -3, np.float32))
    np.testing.assert_allclose(ep["controller_time"], 100.0 + 0.1 * np.arange(4))
    assert np.isnan(ep["target_time"]).all()
    meta = ep.meta
    assert meta["task"] == "OM"
    assert meta["success"] is True
    assert meta["steps"] == 4
    rec.close()


def test_an_empty_episode_writes_nothing_and_a_cut_one_is_kept(tmp_path):
    rec = DeployRecorder(tmp_path / "eps", (32, 24))
    rec.begin({"index": 0})
    assert rec.end(outcome="error") is None
    rec.begin({"index": 1})
    add_steps(rec, 2)
    assert rec.end(outcome="error", error="NonFiniteError: step 2") == 0
    rec.close()
    store = EpisodeStore.open(tmp_path / "eps")
    assert len(store) == 1
    assert store.meta(0)["outcome"] == "error"
    assert store.meta(0)["index"] == 1


def test_a_second_run_appends_and_other_fields_are_refused(tmp_path):
    for _ in range(2):
        rec = DeployRecorder(tmp_path / "eps", (32, 24))
        rec.begin({})
        add_steps(rec, 1)
        rec.end()
        rec.close()
    assert len(EpisodeStore.open(tmp_path / "eps")) == 2
    with pytest.raises(SchemaMismatchError):
        DeployRecorder(tmp_path / "eps", (64, 64))


def test_fields_are_the_demo_policy_fields_plus_timing():
    names = [f.name for f in deploy_fields((112, 112))]
    assert names[:3] == ["rgb", "proprio", "action"]
    assert tuple(names[3:]) == TIMING_FIELDS


def test_add_before_begin_is_an_error(tmp_path):
    rec = DeployRecorder(tmp_path / "eps", (32, 24))
    with pytest.raises(RuntimeError, match="begin"):
        add_steps(rec, 1)
    rec.close()
