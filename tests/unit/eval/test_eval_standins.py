"""The evaluation stand-ins' own arithmetic (tests/support/eval_standins.py), which the other
evaluation tests rely on."""

from __future__ import annotations

import numpy as np
import pytest
from eval_standins import FakeEnvSpec, StandInPolicy


def test_stand_in_belief_drops_at_once_and_recovers_by_rate():
    p = StandInPolicy(rate=0.25)
    p.reset("x")
    white = np.full((4, 4, 3), 255, np.uint8)
    half = white.copy()
    half[:2] = 128
    assert p.act({"rgb": half})[0] == pytest.approx(0.5)
    assert p.act({"rgb": white})[0] == pytest.approx(0.75)
    assert p.act({"rgb": white})[0] == pytest.approx(1.0)
    assert p.act({"rgb": white})[0] == pytest.approx(1.0)


def test_fake_env_succeeds_only_at_the_check_step():
    env = FakeEnvSpec(check_step=1, max_steps=5).make("A")
    env.reset(0)
    assert not env.step(np.array([1.0, 0.0])).success  # step 0
    out = env.step(np.array([1.0, 0.0]))  # step 1
    assert out.success
    assert out.done
