"""Demo generation with spawned workers: a killed worker, resuming, and 1 vs 2 workers.

The numpy suite below runs in the spawned workers: they import this module by name (spawn hands
them the parent's ``sys.path``, where pytest put this directory).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lifd.data.generate import GenerateConfig, generate
from lifd.data.schema import DemoReader
from lifd.envs.render import ViewFrames
from lifd.errors import GenerationError, StoreIOError

# Spawning workers costs seconds (each imports numpy, MuJoCo and lifd afresh).
pytestmark = pytest.mark.slow

KILL_MARKER = "LIFD_TEST_KILL_MARKER"
STEP_SLEEP = "LIFD_TEST_STEP_SLEEP"


class _Env:
    def __init__(self, task, resolution):
        self.task = task
        self.w, self.h = resolution
        self.seed = self.t = 0

    def obs(self):
        rng = np.random.default_rng([self.seed, self.t])
        return {"rgb": rng.integers(0, 256, (self.h, self.w, 3), dtype=np.uint8), "t": self.t}

    def step(self, action):
        time.sleep(float(os.environ.get(STEP_SLEEP, "0")))
        self.t += 1
        return self.obs(), 0.0, self.t >= 3 + self.seed % 4, False, {"success": self.seed % 4 != 1}

    def render_views(self, cameras=None, *, segmentation=False, width=None, height=None):
        v = len(cameras)
        rng = np.random.default_rng([self.seed, self.t, 1])
        rgb = rng.integers(0, 256, (v, height, width, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 3.0, (v, height, width)).astype(np.float32)
        ext = np.concatenate([np.tile(np.eye(3), (v, 1, 1)), rng.normal(size=(v, 3, 1))], axis=2)
        return ViewFrames(tuple(cameras), rgb, depth, depth > 0, np.tile(np.eye(3), (v, 1, 1)), ext)

    def close(self):
        pass


class _Expert:
    def reset(self):
        pass

    def act(self, obs):
        return np.array([obs["t"], 1.0], np.float32)


class SpawnSuite:
    """A numpy suite; task ``B`` SIGKILLs its process once while the marker file exists."""

    name = "spawn_fake"
    proprio_dim = 2
    action_dim = 2
    cameras = ("front", "top")

    def tasks(self):
        return ("A", "B")

    def resolve_task(self, task):
        return task

    def instruction(self, task, info=None):
        return f"do {task}"

    def make_env(self, task, resolution, views, view_resolution, scene="full"):
        return _Env(task, resolution)

    def reset(self, env, seed):
        marker = os.environ.get(KILL_MARKER)
        if env.task == "B" and marker:
            try:
                os.remove(marker)
            except FileNotFoundError:
                pass
            else:
                os.kill(os.getpid(), signal.SIGKILL)
        env.seed, env.t = seed, 0
        return env.obs(), {}

    def make_expert(self, env):
        return _Expert()

    def observe(self, env, obs):
        return obs["rgb"], np.array([obs["t"], env.seed % 1000], np.float32)

    def success(self, info):
        return bool(info["success"])

    def episode_extras(self, env):
        return {}


def _cfg(workers, demos=4):
    return GenerateConfig(
        suite="spawn_fake",
        tasks=("A", "B"),
        demos=demos,
        resolution=(16, 16),
        views=("front", "top"),
        view_every=2,
        workers=workers,
    )


@pytest.fixture(autouse=True)
def _registered():
    from lifd.envs import suite

    suite.register_suite("spawn_fake", f"{__name__}:SpawnSuite")
    yield
    suite._REGISTERED.pop("spawn_fake", None)


def _contents(path):
    reader = DemoReader(path)
    reader.store.verify()
    out = {}
    for i in range(len(reader)):
        m = reader.meta(i)
        ep = reader.store.episode(i)
        assert (m.task, m.index) not in out, "a demo was stored twice"
        out[(m.task, m.index)] = (m.seed, m.attempts, {k: np.array(ep[k]) for k in ep})
    return out


def _assert_same(a, b):
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key][:2] == b[key][:2], key
        for name in a[key][2]:
            np.testing.assert_array_equal(a[key][2][name], b[key][2][name], err_msg=str(key))


def test_one_and_two_workers_store_the_same_demos_in_the_same_order(tmp_path):
    generate(_cfg(1), tmp_path / "one", progress=False)
    generate(_cfg(2), tmp_path / "two", progress=False)
    one, two = _contents(tmp_path / "one"), _contents(tmp_path / "two")
    _assert_same(one, two)
    assert list(one) == list(two)  # written in job order, whatever finished first
    assert any(attempts > 1 for _, attempts, _ in one.values())  # retries happened


def test_a_killed_worker_leaves_finished_episodes_intact_and_a_rerun_completes(
    tmp_path, monkeypatch
):
    marker = tmp_path / "kill-once"
    marker.touch()
    monkeypatch.setenv(KILL_MARKER, str(marker))
    out = tmp_path / "d"
    with pytest.raises(GenerationError, match=r"worker process died.*run the same command again"):
        generate(_cfg(2), out, progress=False)
    assert not marker.exists()  # the worker did die
    partial = _contents(out)  # verifies checksums of what was committed
    assert len(partial) < 8
    generate(_cfg(1), tmp_path / "reference", progress=False)
    reference = _contents(tmp_path / "reference")
    for key, value in partial.items():  # what survived is complete and exact
        _assert_same({key: value}, {key: reference[key]})
    summary = generate(_cfg(2), out, progress=False)  # resume
    assert summary.skipped == len(partial)
    assert summary.written == 8 - len(partial)
    _assert_same(_contents(out), reference)


def test_a_killed_generator_resumes_where_it_stopped(tmp_path):
    out = tmp_path / "d"
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from lifd.envs.suite import register_suite;"
        "register_suite('spawn_fake', 'test_data_generate_faults:SpawnSuite');"
        "from test_data_generate_faults import _cfg;"
        "from lifd.data.generate import generate;"
        "generate(_cfg(1), sys.argv[2], progress=False)"
    )
    env = dict(os.environ, **{STEP_SLEEP: "0.05"})
    here = str(Path(__file__).parent)
    proc = subprocess.Popen([sys.executable, "-c", script, here, str(out)], env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if len(DemoReader(out)) >= 2:
                    break
            except StoreIOError:  # not created yet
                pass
            time.sleep(0.05)
        assert proc.poll() is None, "the generator ended before it could be killed"
        proc.send_signal(signal.SIGKILL)  # mid-episode: no clean-up at all
    finally:
        proc.wait(timeout=30)
    partial = _contents(out)
    assert 2 <= len(partial) < 8
    summary = generate(_cfg(1), out, progress=False)
    assert (summary.skipped, summary.written) == (len(partial), 8 - len(partial))
    generate(_cfg(1), tmp_path / "reference", progress=False)
    _assert_same(_contents(out), _contents(tmp_path / "reference"))


def test_ur5e_demos_do_not_depend_on_the_worker_count(tmp_path):
    pytest.importorskip("mujoco")
    cfg = {
        "tasks": ("OM",),
        "demos": 2,
        "resolution": (48, 48),
        "views": ("front", "top"),
        "view_every": 10,
    }
    generate(GenerateConfig(workers=1, **cfg), tmp_path / "one", progress=False)
    generate(GenerateConfig(workers=2, **cfg), tmp_path / "two", progress=False)
    _assert_same(_contents(tmp_path / "one"), _contents(tmp_path / "two"))
