"""Stand-ins for the evaluation tests: a tiny environment, a policy with a fake memory, a teacher.

Tests import them from here (``tests/support`` is on the test path; module-level, so spawned
workers can unpickle them); ``tests/unit/eval/test_eval_standins.py`` pins their own
arithmetic, which the other tests rely on.

- ``FakeEnv``: 32x32 white images; proprio ``[t, 0, 0]``; a 2-d action. The task succeeds when,
  at step ``check_step``, ``action[0] >= threshold``; the episode ends then or at ``max_steps``.
- ``StandInPolicy``: ``action[0] = r_t``, its belief of how much of the image is visible: it
  drops at once to the visible (non-gray) fraction and recovers by ``rate`` per step. Its scene
  tokens have cosine ``0.9 * r_t`` with the teacher's, so ``SCI_t = 1 - 0.9 r_t``.
- ``teacher``: ``M`` unit tokens ``e_m`` in ``2M`` dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lifd.eval.envs import StepOutcome

M = 4
BASE = 0.9


def teacher(views):
    assert views.ndim == 4
    assert views.shape[-1] == 3
    return np.eye(M, 2 * M, dtype=np.float32)


@dataclass(frozen=True)
class FakeEnvSpec:
    check_step: int = 3
    threshold: float = 0.65
    max_steps: int = 30
    size: int = 32
    proprio_dim: int = 3

    def make(self, task):
        return FakeEnv(task, self)


class FakeEnv:
    def __init__(self, task, spec):
        self.task = task
        self.spec = spec
        self.max_steps = spec.max_steps
        self.action_low = np.array([0.0, -1.0], dtype=np.float32)
        self.action_high = np.array([1.0, 1.0], dtype=np.float32)
        self.t = 0
        self.seed = None
        self.closed = False

    def _obs(self):
        rgb = np.full((self.spec.size, self.spec.size, 3), 255, dtype=np.uint8)
        return {
            "rgb": rgb,
            "proprio": np.eye(1, self.spec.proprio_dim, dtype=np.float32)[0] * self.t,
            "instruction": f"do {self.task}",
        }

    def reset(self, seed):
        self.t, self.seed = 0, seed
        return self._obs()

    def step(self, action):
        success = self.t == self.spec.check_step and float(action[0]) >= self.spec.threshold
        self.t += 1
        done = success or self.t >= self.max_steps
        return StepOutcome(self._obs(), done, success, {})

    def teacher_views(self):
        return np.zeros((2, 8, 8, 3), dtype=np.uint8)

    def hold_action(self):
        return np.zeros(2, dtype=np.float32)

    def close(self):
        self.closed = True


class StandInPolicy:
    def __init__(self, rate=0.05, nan_at=None):
        self.rate = rate
        self.nan_at = nan_at
        self.belief = 1.0
        self.zeroed_at = []
        self.t = 0
        self.seeds = []
        self.steps = 50
        self.diagnostics = None

    def seed(self, seed):
        self.seeds.append(seed)

    def reset(self, instruction=None):
        assert instruction
        self.belief, self.t, self.zeroed_at = 1.0, 0, []

    def zero_memory(self):
        self.zeroed_at.append(self.t)
        self.belief = 0.0

    def act(self, observation):
        rgb = observation["rgb"]
        visible = float((rgb != 128).any(axis=-1).mean())
        if visible < self.belief:
            self.belief = visible
        else:
            self.belief = min(visible, self.belief + self.rate)
        v = BASE * self.belief
        scene = np.zeros((M, 2 * M), dtype=np.float32)
        scene[np.arange(M), np.arange(M)] = v
        scene[np.arange(M), M + np.arange(M)] = np.sqrt(1.0 - v * v)
        self.diagnostics = {"scene": scene[::-1].copy()}  # a permutation: matching must undo it
        a = np.array([self.belief, 0.0], dtype=np.float32)
        if self.nan_at is not None and self.t == self.nan_at:
            a[0] = np.nan
        self.t += 1
        return a


@dataclass(frozen=True)
class StandInFactory:
    rate: float = 0.05
    nan_at: int | None = None

    def __call__(self, env):
        return StandInPolicy(self.rate, self.nan_at)
