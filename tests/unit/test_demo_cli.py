"""``lifd demo``: arguments, bad input, and the demo's own pieces that need no training."""

import argparse
import json

import numpy as np
import pytest

from lifd.cli import demo as demo_cmd
from lifd.cli.main import build_parser, main
from lifd.demo import (
    SCALES,
    DemoSettings,
    _DemoActions,
    _Phases,
    canonical_rotvec,
    gripper_levels,
    relative_actions,
)
from lifd.errors import ConfigError


def _settings(*argv: str) -> DemoSettings:
    args = build_parser().parse_args(["demo", *argv])
    return demo_cmd.settings(args)


def _rotation(r: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(r))
    k = r / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def test_defaults_are_the_measured_scale_on_ur5e(tmp_path):
    s = _settings("--out", str(tmp_path / "run"))
    assert s.scale is SCALES["default"]
    assert s.suite == "ur5e"
    assert s.tasks == ("OM",)
    assert s.config.name == "tiny"
    assert s.relative


def test_default_out_folder_is_dated_under_runs():
    s = _settings()
    assert s.out.parent.name == "runs"
    assert s.out.name.startswith("demo-20")


def test_scale_suite_seed_and_overrides_reach_the_settings(tmp_path):
    s = _settings(
        "--scale", "smoke", "--suite", "metaworld", "--seed", "3", "--workers", "1",
        "--set", "teacher.num_queries=8", "--out", str(tmp_path),
    )  # fmt: skip
    assert s.scale is SCALES["smoke"]
    assert (s.suite, s.seed, s.workers) == ("metaworld", 3, 1)
    assert s.config.teacher.num_queries == 8
    assert not s.relative  # MetaWorld's actions are already deltas


def test_config_file_is_read(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    assert main(["config", "save", str(cfg), "--preset", "tiny", "--set", "focus.num_slots=3"]) == 0
    assert _settings("--config", str(cfg)).config.focus.num_slots == 3


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--seed", "-1"], "--seed"),
        (["--workers", "0"], "--workers"),
        (["--preset", "base"], "tiny preset only"),
        (["--set", "imagine.no_such_field=1"], "no_such_field"),
    ],
)
def test_bad_input_is_a_clear_error_before_any_work(tmp_path, capsys, argv, needle):
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "Traceback" not in err
    assert not out.exists()


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file.txt"
    out.write_text("x")
    assert main(["demo", "--out", str(out)]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--scale", "huge"], ["--suite", "robosuite"]])
def test_unknown_choices_are_refused_by_the_parser(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(["demo", *argv])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_settings_check_their_fields(tmp_path):
    with pytest.raises(ConfigError, match="suite"):
        DemoSettings(out=tmp_path, scale=SCALES["smoke"], suite="robosuite")
    with pytest.raises(ConfigError, match="language"):
        DemoSettings(out=tmp_path, scale=SCALES["smoke"], language="bert")


def test_canonical_rotvec_keeps_the_rotation_and_picks_one_hemisphere():
    rng = np.random.default_rng(0)
    axes = rng.standard_normal((20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.1, np.pi - 1e-3, size=(20, 1))
    r = (axes * angles).astype(np.float32)
    out = canonical_rotvec(r)
    for a, b in zip(r, out, strict=True):
        np.testing.assert_allclose(
            _rotation(a.astype(float)), _rotation(b.astype(float)), atol=1e-5
        )
    near_pi = np.linalg.norm(out, axis=1) > np.pi - 0.5
    assert (out[near_pi, 0] + out[near_pi, 1] >= 0).all()
    # The two spellings of one tool-down pose map to the same vector.
    down = np.array([2.18, 2.262, 0.0], dtype=np.float32)
    other = -down * (2 * np.pi - np.linalg.norm(down)) / np.linalg.norm(down)
    np.testing.assert_allclose(canonical_rotvec(other), down, atol=1e-5)


def test_relative_actions_subtract_the_tool_position_only():
    rng = np.random.default_rng(1)
    proprio = rng.standard_normal((5, 13)).astype(np.float32)
    action = rng.standard_normal((5, 7)).astype(np.float32)
    p, a = relative_actions(proprio, action)
    np.testing.assert_allclose(a[:, :3], action[:, :3] - proprio[:, 6:9], atol=1e-6)
    np.testing.assert_array_equal(a[:, 3:], action[:, 3:])
    np.testing.assert_array_equal(p[:, :9], proprio[:, :9])
    np.testing.assert_array_equal(p[:, 12], proprio[:, 12])


class _Fixed:
    def __init__(self):
        self.seen = None
        self.diagnostics = {"scene": np.zeros((2, 3), np.float32)}

    def reset(self, instruction=None):
        self.seen = None

    def zero_memory(self):
        pass

    def act(self, observation):
        self.seen = observation
        return np.array([0.01, -0.02, 0.0, 2.0, 2.0, 0.0, 0.5], np.float32)


def test_relative_policy_acts_in_absolute_units():
    inner = _Fixed()
    policy = _DemoActions(inner, relative=True, levels=())
    proprio = np.zeros(13, np.float32)
    proprio[6:9] = (-0.5, 0.1, 0.3)
    proprio[9:12] = -np.array([2.18, 2.262, 0.0]) * (2 * np.pi - 3.1414) / 3.1414
    action = policy.act({"rgb": np.zeros((4, 4, 3), np.uint8), "proprio": proprio})
    np.testing.assert_allclose(action[:3], [-0.49, 0.08, 0.3], atol=1e-6)
    np.testing.assert_allclose(action[3:], [2.0, 2.0, 0.0, 0.5])
    assert inner.seen["proprio"][9] + inner.seen["proprio"][10] > 0  # canonical rotation seen
    assert policy.diagnostics is inner.diagnostics


def test_gripper_is_snapped_to_the_demonstrated_commands():
    demo = np.zeros((6, 7), np.float32)
    demo[::2, 6] = 0.647
    assert gripper_levels(demo) == pytest.approx((0.0, 0.647))
    continuous = np.linspace(0, 1, 50, dtype=np.float32)[:, None].repeat(7, 1)
    assert gripper_levels(continuous) == ()
    policy = _DemoActions(_Fixed(), relative=False, levels=(0.0, 0.647))
    action = policy.act({"rgb": np.zeros((4, 4, 3), np.uint8), "proprio": np.zeros(13)})
    assert action[6] == pytest.approx(0.647)  # 0.5 is nearer the open command
    np.testing.assert_allclose(action[:3], [0.01, -0.02, 0.0])  # not relative: untouched


def test_phases_skip_what_is_done_and_remember_it_on_disk(tmp_path):
    calls = []

    def phase():
        calls.append(1)
        return {"value": len(calls)}

    lines = []
    first = _Phases(tmp_path, lines.append)
    assert first.run("data", phase) == {"value": 1}
    again = _Phases(tmp_path, lines.append)
    assert again.run("data", phase) == {"value": 1}
    assert calls == [1]
    assert "skipped" in lines[-1]
    assert json.loads((tmp_path / "phases.json").read_text())["data"]["seconds"] >= 0


def test_register_adds_the_subcommand():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    demo_cmd.register(sub)
    args = parser.parse_args(["demo", "--scale", "smoke"])
    assert args.run is demo_cmd.run
