"""Demo generation on a tiny numpy suite (fast), plus one real UR5e demo (slow: 48 px, 2 views)."""

from __future__ import annotations

import numpy as np
import pytest

from lifd.cli.main import main
from lifd.data import store as store_module
from lifd.data.generate import GenerateConfig, demo_seed, generate
from lifd.data.schema import DemoReader
from lifd.envs.cameras import camera_from_world
from lifd.envs.render import ViewFrames
from lifd.envs.suite import get_suite, register_suite, suite_names
from lifd.errors import ConfigError, GenerationError, StoreIOError


class FakeEnv:
    """Episodes of ``4 + seed % 5`` steps whose every number derives from (seed, t)."""

    def __init__(self, task, resolution, views):
        self.task = task
        self.w, self.h = resolution
        self.views = views
        self.seed = 0
        self.t = 0

    def reset(self, seed):
        self.seed, self.t = seed, 0
        return self._obs(), {"instruction": f"do {self.task} number {seed % 100}"}

    def _obs(self):
        base = (self.seed * 7 + self.t * 3) % 251
        rgb = ((np.arange(self.h * self.w * 3) + base) % 256).astype(np.uint8)
        return {"rgb": rgb.reshape(self.h, self.w, 3), "t": self.t, "seed": self.seed}

    def step(self, action):
        self.t += 1
        done = self.t >= 4 + self.seed % 5
        info = {"success": done and self.seed % 3 != 0}  # every third seed fails
        return self._obs(), 0.0, done, False, info

    def render_views(self, cameras=None, *, segmentation=False, width=None, height=None):
        names = tuple(cameras)
        v = len(names)
        rgb = np.full((v, height, width, 3), (self.seed + self.t) % 200 + 1, np.uint8)
        depth = np.full((v, height, width), 1.0 + 0.125 * self.t, np.float32)
        k = np.tile(np.eye(3), (v, 1, 1)) * 10.0
        ext = np.zeros((v, 3, 4))
        ext[:, :, :3] = np.eye(3)
        ext[:, :, 3] = [[self.t, i, 1.0] for i in range(v)]  # camera-from-world translation
        return ViewFrames(names, rgb, depth, depth > 0, k, ext)

    def close(self):
        pass


class FakeExpert:
    def __init__(self, env):
        self.env = env

    def reset(self):
        pass

    def act(self, obs):
        return np.array([obs["t"], obs["seed"] % 1000], np.float32)


class FakeSuite:
    name = "fake"
    proprio_dim = 3
    action_dim = 2
    cameras = ("front", "top", "side")
    scenes = ("full", "plain")

    def tasks(self):
        return ("A", "B")

    def resolve_task(self, task):
        if task.upper() not in self.tasks():
            raise ConfigError(f"unknown fake task {task!r}; tasks: {list(self.tasks())}")
        return task.upper()

    def instruction(self, task, info=None):
        return info["instruction"] if info else f"do {task}"

    def make_env(self, task, resolution, views, view_resolution, scene="full"):
        return FakeEnv(task, resolution, views)

    def reset(self, env, seed):
        return env.reset(seed)

    def make_expert(self, env):
        return FakeExpert(env)

    def observe(self, env, obs):
        return obs["rgb"], np.array([obs["t"], obs["seed"] % 97, 0.5], np.float32)

    def success(self, info):
        return bool(info["success"])

    def episode_extras(self, env):
        return {"fake_seed": env.seed}


class NeverSucceeds(FakeSuite):
    name = "never"

    def success(self, info):
        return False


class NudgeEnv(FakeEnv):
    """Keeps what it was sent."""

    def reset(self, seed):
        self.sent = []
        return super().reset(seed)

    def step(self, action):
        self.sent.append(np.array(action))
        return super().step(action)


class NudgeExpert:
    """Walks x by 1 per step from where it was last sent; travels on even steps only."""

    def __init__(self, env):
        self.env = env

    def reset(self):
        self.pos = np.zeros(3)
        self.transporting = False
        self.nudges = []

    def act(self, obs):
        self.pos = self.pos + np.array([1.0, 0.0, 0.0])
        self.transporting = obs["t"] % 2 == 0
        return np.array([*self.pos, 1.0], np.float32)

    def nudge(self, offset):
        self.nudges.append(np.array(offset))
        self.pos = self.pos + offset


class NudgeSuite(FakeSuite):
    name = "nudge"
    action_dim = 4

    def make_env(self, task, resolution, views, view_resolution, scene="full"):
        return NudgeEnv(task, resolution, views)

    def make_expert(self, env):
        return NudgeExpert(env)


register_suite("fake", FakeSuite)
register_suite("never", NeverSucceeds)
register_suite("nudge", NudgeSuite)


def _cfg(**kw):
    base = {
        "suite": "fake",
        "tasks": ("A", "B"),
        "demos": 3,
        "resolution": (20, 16),
        "views": ("front", "top"),
        "view_resolution": (18, 18),
        "view_every": 2,
    }
    base.update(kw)
    return GenerateConfig(**base)


def _contents(path):
    reader = DemoReader(path)
    out = {}
    for i in range(len(reader)):
        m = reader.meta(i)
        ep = reader.store.episode(i)
        out[(m.task, m.index)] = (m.seed, m.attempts, {k: np.array(ep[k]) for k in ep})
    return out


def test_generates_every_demo_with_views_on_every_kth_step(tmp_path):
    summary = generate(_cfg(), tmp_path / "d", progress=False)
    assert (summary.written, summary.skipped, summary.failed) == (6, 0, [])
    reader = DemoReader(tmp_path / "d")
    assert len(reader) == 6
    # Interleaved order: A0, B0, A1, B1, ...
    assert [(reader.meta(i).task, reader.meta(i).index) for i in range(6)] == [
        (t, i) for i in range(3) for t in ("A", "B")
    ]
    for i in range(6):
        m = reader.meta(i)
        first = demo_seed(0, m.task, m.index)
        assert m.seed == (first + m.attempts - 1) % 2**31  # retried with the next seeds
        assert m.seed % 3 != 0  # the failing seeds were not stored
        assert m.attempts == 1 + sum(1 for s in range(first, m.seed) if s % 3 == 0)
        assert m.instruction == f"do {m.task} number {m.seed % 100}"
        assert m.extra["fake_seed"] == m.seed
        assert (m.cameras, m.resolution, m.view_resolution) == (
            ("front", "top"),
            (20, 16),
            (18, 18),
        )
        ep = reader.store.episode(i)
        steps = 4 + m.seed % 5
        assert m.steps == steps == len(ep["rgb"])
        np.testing.assert_array_equal(ep["action"][:, 0], np.arange(steps))  # action at t
        np.testing.assert_array_equal(reader.view_steps(i), np.arange(0, steps, 2))
        views = reader.views(i)
        assert views["views_rgb"].shape == (len(views["step"]), 2, 18, 18, 3)
        np.testing.assert_allclose(views["views_depth"][:, 0, 0, 0], 1.0 + 0.125 * views["step"])
        # Stored extrinsics are world-from-camera: inverting them gives the env's camera-from-world.
        back = camera_from_world(views["extrinsics"][-1])
        np.testing.assert_allclose(back[:, :, 3], [[views["step"][-1], v, 1.0] for v in (0, 1)])
    assert summary.attempts == sum(reader.meta(i).attempts for i in range(6))


def test_resume_skips_finished_demos_and_refuses_other_settings(tmp_path):
    out = tmp_path / "d"
    generate(_cfg(demos=2), out, progress=False)
    before = _contents(out)
    summary = generate(_cfg(demos=3), out, progress=False)
    assert (summary.written, summary.skipped) == (2, 4)
    after = _contents(out)
    assert sorted(after) == [(t, i) for t in ("A", "B") for i in range(3)]
    for key, (seed, attempts, arrays) in before.items():
        assert after[key][:2] == (seed, attempts)
        for name, a in arrays.items():
            np.testing.assert_array_equal(after[key][2][name], a)
    assert generate(_cfg(demos=3), out, progress=False).written == 0  # nothing left to do
    with pytest.raises(ConfigError, match="--seed 0"):
        generate(_cfg(seed=5), out, progress=False)
    with pytest.raises(
        ConfigError,
        match=r"--views front,top --scene full --action-noise 0.0, not .* --views top,f",
    ):
        generate(_cfg(views=("top", "front")), out, progress=False)  # same shapes, other order
    with pytest.raises(ConfigError, match=r"--scene full --action-noise 0.0, not .* --scene plain"):
        generate(_cfg(scene="plain"), out, progress=False)
    with pytest.raises(ConfigError, match=r"scene must be one of \['full', 'plain'\]"):
        generate(_cfg(scene="dim"), tmp_path / "other", progress=False)
    with pytest.raises(ConfigError, match="other fields"):
        generate(_cfg(resolution=(24, 24)), out, progress=False)


def test_an_expert_that_always_fails_is_reported_not_stored(tmp_path, capsys):
    summary = generate(
        _cfg(suite="never", tasks=("A",), demos=2, max_attempts=3), tmp_path / "d", progress=False
    )
    assert summary.failed == [("A", 0), ("A", 1)]
    assert (summary.written, summary.attempts) == (0, 6)
    assert len(DemoReader(tmp_path / "d")) == 0
    args = ["data", "generate", "--suite", "never", "--tasks", "A", "--demos", "1", "--quiet"]
    args += ["--max-attempts", "2", "--resolution", "16", "--out", str(tmp_path / "e")]
    code = main(args)
    assert code == 1
    assert "failed every attempt on A #0" in capsys.readouterr().err


def test_a_full_disk_stops_cleanly_and_keeps_finished_episodes(tmp_path, monkeypatch):
    out = tmp_path / "d"
    real = store_module.EpisodeStore.extend
    calls = {"n": 0}

    def extend(self, steps):
        calls["n"] += 1
        if calls["n"] == 3:  # the third episode (one chunk per episode here)
            raise StoreIOError("write failed: No space left on device (os error 28)")
        return real(self, steps)

    monkeypatch.setattr(store_module.EpisodeStore, "extend", extend)
    with pytest.raises(
        GenerationError, match=r"disk full.*the 2 episodes committed before are intact"
    ):
        generate(_cfg(), out, progress=False)
    reader = DemoReader(out)
    assert len(reader) == 2  # two episodes made it before the failing write
    reader.store.verify()
    monkeypatch.setattr(store_module.EpisodeStore, "extend", real)
    summary = generate(_cfg(), out, progress=False)
    assert (summary.written, summary.skipped) == (4, 2)


def test_bad_input_gives_clear_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match="unknown fake task 'Z'"):
        generate(_cfg(tasks=("A", "Z")), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="tasks repeat"):
        generate(_cfg(tasks=("A", "a")), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match=r"unknown views \['back'\]"):
        generate(_cfg(views=("front", "back")), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="unknown suite 'nope'"):
        generate(_cfg(suite="nope"), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="impossible resolution"):
        _cfg(resolution=(4, 4))
    with pytest.raises(ConfigError, match="view_every"):
        _cfg(view_every=0)
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").iterdir())
    code = main(["data", "generate", "--suite", "fake", "--resolution", "9000", "--out", "x"])
    assert code == 2
    assert "impossible resolution '9000'" in capsys.readouterr().err
    assert {"fake", "ur5e"} <= set(suite_names())


def test_cli_generates_and_resumes(tmp_path, capsys):
    args = ["data", "generate", "--suite", "fake", "--tasks", "b", "--demos", "2", "--quiet"]
    args += ["--resolution", "20x16", "--views", "top", "--view-every", "3"]
    args += ["--out", str(tmp_path / "d")]
    assert main(args) == 0
    assert "wrote 2 demos" in capsys.readouterr().out
    assert main(args) == 0
    assert "wrote 0 demos" in capsys.readouterr().out
    reader = DemoReader(tmp_path / "d")
    assert reader.store.episode(0)["rgb"].shape[1:] == (16, 20, 3)
    assert reader.meta(0).cameras == ("top",)


def test_action_noise_is_sent_while_travelling_and_the_expert_action_recorded():
    from lifd.data.generate import record_episode

    suite = get_suite("nudge")
    env = suite.make_env("A", (8, 8), (), (8, 8))
    expert = suite.make_expert(env)
    _, _, _, steps, _ = record_episode(suite, env, expert, "A", 7, (), 1, (8, 8), 0.01)
    sent, recorded = np.stack(env.sent), steps["action"]
    travelled = np.arange(len(recorded)) % 2 == 0
    offsets = sent - recorded
    assert np.abs(offsets[~travelled]).max() == 0  # nothing added off the travels
    assert np.all(np.abs(offsets[travelled][:, :2]) > 0)  # x and y perturbed ...
    assert np.abs(offsets[:, 2:]).max() == 0  # ... z and the gripper never
    np.testing.assert_allclose(np.stack(expert.nudges)[:, :2], offsets[travelled][:, :2], atol=1e-6)
    assert 0.002 < np.abs(offsets[travelled][:, :2]).mean() < 0.03  # sigma 1 cm
    # The expert plans on from where the robot was sent: x walks 1 per step from there.
    np.testing.assert_allclose(recorded[1:, 0] - sent[:-1, 0], 1.0, atol=1e-6)
    first = sent.copy()
    record_episode(suite, env, expert, "A", 7, (), 1, (8, 8), 0.01)
    np.testing.assert_array_equal(np.stack(env.sent), first)  # reproducible from the seed
    plain = get_suite("fake")
    fenv = plain.make_env("A", (8, 8), (), (8, 8))
    with pytest.raises(ConfigError, match="cannot"):
        record_episode(plain, fenv, plain.make_expert(fenv), "A", 7, (), 1, (8, 8), 0.01)
    for bad in (-0.01, 0.5, True):
        with pytest.raises(ConfigError, match="action_noise"):
            _cfg(action_noise=bad)


def test_a_store_records_its_action_noise_and_refuses_another(tmp_path):
    out = tmp_path / "d"
    generate(_cfg(suite="nudge", demos=1, action_noise=0.01), out, progress=False)
    assert DemoReader(out).meta(0).extra["action_noise"] == 0.01
    with pytest.raises(ConfigError, match=r"--action-noise 0.01, not .* --action-noise 0.0"):
        generate(_cfg(suite="nudge", demos=2), out, progress=False)


@pytest.mark.slow  # the UR5e physics alone takes seconds per episode
def test_a_real_ur5e_demo(tmp_path, no_gl):
    pytest.importorskip("mujoco")
    from lifd.errors import GLUnavailableError

    cfg = GenerateConfig(
        tasks=("LR",), demos=1, resolution=(48, 48), views=("front", "top"), view_every=10
    )
    try:
        summary = generate(cfg, tmp_path / "d", progress=False)
    except GLUnavailableError as exc:  # pragma: no cover (machines without EGL/OSMesa)
        no_gl(exc)
    assert summary.written == 1
    reader = DemoReader(tmp_path / "d")
    m = reader.meta(0)
    ep = reader.store.episode(0)
    assert m.success
    assert ep["proprio"].shape == (m.steps, 13)
    # The gripper opening is normalised to [0, 1] in proprio and action (docs/design.md §8).
    for g in (ep["proprio"][:, 12], ep["action"][:, 6]):
        assert g.min() >= 0.0
        assert g.max() <= 1.0
    assert ep["proprio"][0, 12] > 0.95  # starts open
    assert ep["action"][:, 6].min() < 0.05  # closes on the block
    views = reader.views(0)
    assert views["views_rgb"].shape[1:] == (2, 48, 48, 3)
    assert views["views_rgb"].std() > 5  # a scene, not a blank
    # The stored front-camera pose is the episode's policy camera (world-from-camera, 4x4).
    np.testing.assert_allclose(
        views["extrinsics"][0, 0], np.array(m.extra["policy_extrinsics"]), atol=1e-5
    )
    assert np.allclose(views["extrinsics"][0, :, 3], [0, 0, 0, 1])
    assert get_suite("ur5e").proprio_dim == 13


def test_the_ur5e_plain_scene_keeps_the_task_variation_and_drops_the_nuisances():
    pytest.importorskip("mujoco")
    suite = get_suite("ur5e")
    assert suite.scenes == ("full", "plain")
    envs = {s: suite.make_env("OM", (32, 32), ("front",), (32, 32), scene=s) for s in suite.scenes}
    try:
        drawn = {}
        for scene, env in envs.items():
            drawn[scene] = []
            for seed in range(6):
                suite.reset(env, seed)
                drawn[scene].append(env.variation)
    finally:
        for env in envs.values():
            env.close()
    plain, full = drawn["plain"], drawn["full"]
    assert all(v.distractors == () for v in plain)
    assert len({v.lighting for v in plain}) == 1  # one fixed neutral lighting
    assert sum(len(v.distractors) for v in full) > 0
    assert len({v.lighting for v in full}) == 6
    # The task's own variation is the same draw in both scenes: the bowl and block poses.
    for p, f in zip(plain, full, strict=True):
        assert p.task == f.task
    assert len({v.task.bowl_xy for v in plain}) == 6
    with pytest.raises(ConfigError, match=r"scene must be one of \['full', 'plain'\]"):
        suite.make_env("OM", (32, 32), ("front",), (32, 32), scene="dark")
