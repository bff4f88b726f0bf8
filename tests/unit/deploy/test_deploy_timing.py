"""Latency compensation of `lifd deploy`: stamping from the observation time, dropping, fallback."""

from __future__ import annotations

import numpy as np
import pytest

from lifd.deploy.timing import (
    StepCounters,
    check_action,
    next_boundary,
    stamp_actions,
)
from lifd.errors import ConfigError, NonFiniteError, ShapeError


def chunk(k: int) -> np.ndarray:
    return np.arange(k * 7, dtype=np.float64).reshape(k, 7)


def test_single_action_is_due_one_period_after_the_image():
    s = stamp_actions(chunk(1), t_obs=10.0, dt=0.1, now=10.03, t_start=9.5)
    np.testing.assert_allclose(s.times, [10.1])
    assert s.dropped == 0
    assert not s.rescheduled
    np.testing.assert_array_equal(s.actions, chunk(1))


def test_chunk_times_step_by_dt_and_late_ones_are_dropped():
    # actions due at 10.0, 10.1, ..., 10.5 with offset 0; now = 10.22, latency 0.01:
    # 10.0, 10.1 and 10.2 are not later than 10.23 -> dropped
    s = stamp_actions(chunk(6), t_obs=10.0, dt=0.1, now=10.22, t_start=9.0, offset=0)
    np.testing.assert_allclose(s.times, [10.3, 10.4, 10.5])
    assert s.dropped == 3
    assert not s.rescheduled
    np.testing.assert_array_equal(s.actions, chunk(6)[3:])


def test_exec_latency_decides_the_margin():
    s = stamp_actions(chunk(1), t_obs=0.0, dt=0.1, now=0.085, t_start=0.0, exec_latency=0.01)
    assert s.dropped == 0
    s = stamp_actions(chunk(1), t_obs=0.0, dt=0.1, now=0.095, t_start=0.0, exec_latency=0.01)
    assert s.rescheduled  # 0.1 is not later than 0.105


def test_all_late_sends_the_last_at_the_next_grid_boundary():
    s = stamp_actions(chunk(3), t_obs=1.0, dt=0.1, now=1.47, t_start=0.95, offset=1)
    # due 1.1, 1.2, 1.3: all before 1.48; next boundary of 0.95 + n 0.1 after 1.48 is 1.55
    np.testing.assert_allclose(s.times, [1.55])
    np.testing.assert_array_equal(s.actions, chunk(3)[-1:])
    assert s.rescheduled
    assert s.dropped == 2


def test_next_boundary_is_strictly_later():
    assert next_boundary(0.0, 0.1, 0.25) == pytest.approx(0.3)
    assert next_boundary(0.0, 0.1, 0.3) == pytest.approx(0.4)
    assert next_boundary(5.0, 0.1, 1.0) == pytest.approx(5.1)  # never before the grid's first


def test_stamp_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="dt"):
        stamp_actions(chunk(1), 0.0, 0.0, 0.0, t_start=0.0)
    with pytest.raises(ConfigError, match="offset"):
        stamp_actions(chunk(1), 0.0, 0.1, 0.0, t_start=0.0, offset=-1)
    with pytest.raises(ShapeError):
        stamp_actions(np.zeros((0, 7)), 0.0, 0.1, 0.0, t_start=0.0)


def test_check_action_accepts_vectors_and_chunks():
    assert check_action(np.zeros(7, np.float32), 7, 0).shape == (1, 7)
    assert check_action([[0.0] * 7] * 3, 7, 0).shape == (3, 7)


def test_check_action_names_the_bad_element_and_step():
    a = np.zeros(7)
    a[4] = np.nan
    with pytest.raises(NonFiniteError, match=r"step 12.*element 4"):
        check_action(a, 7, 12)
    with pytest.raises(NonFiniteError, match="inf"):
        check_action(np.full(7, np.inf), 7, 0)
    with pytest.raises(ShapeError, match=r"\(7,\) or \(K, 7\)"):
        check_action(np.zeros(6), 7, 3)
    with pytest.raises(ShapeError, match="not numbers"):
        check_action("seven", 7, 3)


def test_counters_add_merge_and_report():
    c = StepCounters()
    c.add(stamp_actions(chunk(1), 0.0, 0.1, 0.02, t_start=0.0), 0.03)
    c.add(stamp_actions(chunk(2), 0.0, 0.1, 0.5, t_start=0.0), 0.5)
    other = StepCounters()
    other.add(stamp_actions(chunk(4), 0.0, 0.1, 0.15, t_start=0.0, offset=0), 0.2)
    c.merge(other)
    j = c.to_json()
    assert j["steps"] == 3
    assert j["waypoints_sent"] == 1 + 1 + 2
    assert j["dropped_actions"] == 0 + 1 + 2
    assert j["rescheduled_steps"] == 1
    assert j["latency_max"] == pytest.approx(0.5)
    assert StepCounters().to_json()["latency_p50"] is None
