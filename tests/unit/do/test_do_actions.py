"""Action coding: rotation-vector hemisphere, TCP-relative position, gripper levels, agent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lifd.config import ConfigError, apply_overrides, preset
from lifd.do.actions import ActionCoding, canonical_rotvec, gripper_levels
from lifd.do.language import LanguageEncoder
from lifd.errors import ShapeError
from lifd.model import LifdModel
from lifd.policy.agent import LifdPolicy

RELATIVE = dataclasses.replace(preset("tiny").policy, action_coding="tcp_relative")


def _rotation(r: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(r))
    k = r / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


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


def test_relative_coding_subtracts_the_tool_position_and_decodes_back():
    rng = np.random.default_rng(1)
    proprio = rng.standard_normal((5, 13)).astype(np.float32)
    action = rng.standard_normal((5, 7)).astype(np.float32)
    coding = ActionCoding(RELATIVE)
    p, a = coding.encode(proprio, action)
    np.testing.assert_allclose(a[:, :3], action[:, :3] - proprio[:, 6:9], atol=1e-6)
    np.testing.assert_array_equal(a[:, 3:], action[:, 3:])
    np.testing.assert_array_equal(p[:, :9], proprio[:, :9])
    np.testing.assert_array_equal(p[:, 12], proprio[:, 12])
    np.testing.assert_allclose(coding.decode(proprio, a), action, atol=1e-6)
    np.testing.assert_array_equal(coding.observe(proprio), p)
    with pytest.raises(ShapeError, match="proprio"):
        coding.encode(proprio[:, :12], action)


def test_absolute_coding_changes_nothing():
    coding = ActionCoding(preset("tiny").policy)
    proprio, action = np.ones((2, 13), np.float32), np.full((2, 7), 0.3, np.float32)
    p, a = coding.encode(proprio, action)
    np.testing.assert_array_equal(p, proprio)
    np.testing.assert_array_equal(a, action)
    np.testing.assert_array_equal(coding.decode(proprio, action), action)


def test_gripper_is_snapped_to_the_demonstrated_commands():
    demo = np.zeros((6, 7), np.float32)
    demo[::2, 6] = 0.647
    assert gripper_levels(demo) == pytest.approx((0.0, 0.647))
    continuous = np.linspace(0, 1, 50, dtype=np.float32)[:, None].repeat(7, 1)
    assert gripper_levels(continuous) == ()
    coding = ActionCoding(dataclasses.replace(preset("tiny").policy, gripper_levels=(0.0, 0.647)))
    out = coding.decode(np.zeros(13), np.array([0.01, -0.02, 0.0, 2.0, 2.0, 0.0, 0.5]))
    assert out[6] == pytest.approx(0.647)  # 0.5 is nearer the open command
    np.testing.assert_allclose(out[:3], [0.01, -0.02, 0.0])  # absolute: untouched


def test_a_relative_tcp_index_must_fit_the_proprioception():
    with pytest.raises(ConfigError, match="tcp_index"):
        apply_overrides(preset("tiny"), ["policy.action_coding=tcp_relative", "policy.tcp_index=9"])


def test_the_agent_acts_in_environment_units_through_the_checkpoint_coding(tmp_path):
    torch.set_num_threads(1)
    sets = ["policy.action_coding=tcp_relative", "policy.gripper_levels=[0.0, 0.647]"]
    torch.manual_seed(0)
    coded = LifdModel.load(LifdModel(apply_overrides(preset("tiny"), sets)).save(tmp_path / "m"))
    assert coded.config.policy.action_coding == "tcp_relative"  # the coding travels with it
    assert coded.config.policy.gripper_levels == (0.0, 0.647)
    plain = LifdModel(apply_overrides(preset("tiny"), sets[1:]))  # absolute coding
    plain.load_state_dict(coded.state_dict())  # same weights, network output as it is
    rng = np.random.default_rng(0)
    obs = {
        "rgb": rng.integers(0, 256, (112, 112, 3), dtype=np.uint8),
        "proprio": rng.standard_normal(13).astype(np.float32) * 0.3,  # small rotation vector
    }

    def act(model):
        language = LanguageEncoder(backend="hashed")
        return LifdPolicy(model, "pick", steps=2, language=language, seed=3).act(obs)

    raw, action = act(plain), act(coded)
    np.testing.assert_allclose(action[:3], raw[:3] + obs["proprio"][6:9], atol=1e-5)
    np.testing.assert_allclose(action[3:6], raw[3:6], atol=1e-6)
    # The gripper is the best-scored level, the same under both codings.
    assert float(raw[6]) in (pytest.approx(0.0, abs=1e-6), pytest.approx(0.647, abs=1e-6))
    assert float(action[6]) == pytest.approx(float(raw[6]), abs=1e-6)


def _store_with_grippers(path, grippers):
    from lifd.data import EpisodeStore, Field

    with EpisodeStore.create(path, [Field("action", "f32", (7,))]) as store:
        for values in grippers:
            action = np.zeros((len(values), 7), dtype=np.float32)
            action[:, 6] = values
            store.begin_episode({})
            store.extend({"action": action})
            store.end_episode()
    return path


def test_store_gripper_levels_are_taken_when_few(tmp_path):
    from lifd.do.actions import with_store_gripper_levels

    store = _store_with_grippers(tmp_path / "s", [[0.647, 0.647, 0.0], [0.647, 0.765]])
    cfg = preset("tiny")
    out = with_store_gripper_levels(cfg, store)
    assert out.policy.gripper_levels == (0.0, 0.647, 0.765)
    assert dataclasses.replace(out, policy=cfg.policy) == cfg  # nothing else changed


def test_store_gripper_levels_leave_continuous_and_preset_levels(tmp_path):
    from lifd.do.actions import with_store_gripper_levels

    continuous = _store_with_grippers(tmp_path / "c", [np.linspace(0, 1, 20)])
    cfg = preset("tiny")
    assert with_store_gripper_levels(cfg, continuous).policy.gripper_levels == ()
    given = apply_overrides(cfg, ["policy.gripper_levels=[0.0,1.0]"])
    few = _store_with_grippers(tmp_path / "f", [[0.2, 0.4]])
    assert with_store_gripper_levels(given, few).policy.gripper_levels == (0.0, 1.0)
