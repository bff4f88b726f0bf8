"""LifdPolicy: memory across steps, reset / zero_memory, run-time J and w, checks, diagnostics."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from lifd.config import LifdConfig, apply_overrides, preset
from lifd.do.language import LanguageEncoder
from lifd.errors import InvalidDtypeError, InvalidInputError, NonFiniteError, ShapeError
from lifd.model import LifdModel
from lifd.policy.agent import LifdPolicy

INSTRUCTION = "pick up the red block"


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on a shared 2-core machine more threads only contend (10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_model(overrides: tuple[str, ...] = (), seed: int = 0) -> LifdModel:
    cfg: LifdConfig = apply_overrides(preset("tiny"), list(overrides))
    torch.manual_seed(seed)
    return LifdModel(cfg)


def make_policy(model: LifdModel | None = None, **kwargs: object) -> LifdPolicy:
    language = LanguageEncoder(backend="hashed")
    options: dict[str, object] = {"steps": 3, "language": language, **kwargs}
    return LifdPolicy(tiny_model() if model is None else model, INSTRUCTION, **options)  # type: ignore[arg-type]


def observation(seed: int, size: tuple[int, int] = (112, 112)) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    return {
        "rgb": rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        "proprio": rng.standard_normal(13).astype(np.float32),
        "instruction": INSTRUCTION,
    }


@contextmanager
def dit_batches(model: LifdModel) -> Iterator[list[int]]:
    """Record the batch size of every call of the first DiT block (one per field evaluation)."""
    assert model.imagine.dit is not None
    seen: list[int] = []
    handle = model.imagine.dit.blocks[0].register_forward_pre_hook(
        lambda _module, args: seen.append(int(args[0].shape[0]))
    )
    try:
        yield seen
    finally:
        handle.remove()


def test_act_returns_a_finite_float32_action_and_diagnostics() -> None:
    policy = make_policy()
    assert policy.diagnostics is None
    assert policy.memory is None
    action = policy.act(observation(0))
    assert action.shape == (7,)
    assert action.dtype == np.float32
    assert np.isfinite(action).all()
    diag = policy.diagnostics
    assert diag is not None
    assert diag.step == 1
    assert diag.scene.shape == (16, 64)
    assert diag.slots is not None
    assert diag.slots.shape == (4, 64)
    assert diag.attention is not None
    assert diag.attention.shape == (4, 16)
    assert torch.allclose(diag.attention.sum(dim=0), torch.ones(16), atol=1e-5)
    policy.act(observation(1))
    assert policy.diagnostics is not None
    assert policy.diagnostics.step == 2


def test_images_of_other_sizes_are_resized() -> None:
    policy = make_policy()
    for size in ((224, 224), (60, 80)):
        assert np.isfinite(policy.act(observation(0, size))).all()


def test_memory_is_the_gru_state_and_carries_over() -> None:
    model = tiny_model()
    policy = make_policy(model)
    obs = observation(0)
    policy.act(obs)
    image = torch.from_numpy(obs["rgb"]).permute(2, 0, 1)[None].float() / 255  # type: ignore[call-overload]
    with torch.no_grad():
        expected, _ = model.imagine.step(model.lst(image))
    assert policy.memory is not None
    assert torch.allclose(policy.memory, expected, atol=1e-6)
    # Same noise stream, same second observation, different history: the memory and what it
    # feeds differ (an untrained model's action moves little, its scene tokens clearly).
    other = make_policy(tiny_model())
    other.act(observation(7))
    a, b = policy.act(observation(1)), other.act(observation(1))
    assert policy.memory is not None
    assert other.memory is not None
    assert float((policy.memory - other.memory).abs().max()) > 1e-2
    assert policy.diagnostics is not None
    assert other.diagnostics is not None
    assert float((policy.diagnostics.scene - other.diagnostics.scene).abs().max()) > 1e-5
    assert not np.array_equal(a, b)


def test_zero_memory_forgets_the_history_only() -> None:
    first, second = make_policy(), make_policy()
    first.act(observation(0))
    second.act(observation(7))
    first.zero_memory()
    second.zero_memory()
    assert first.memory is None
    first.act(observation(1))
    second.act(observation(1))
    assert first.diagnostics is not None
    assert second.diagnostics is not None
    assert torch.equal(first.diagnostics.scene, second.diagnostics.scene)
    assert first.diagnostics.step == 2
    # The chunks planned before the zeroing still count; with one action per step the actions
    # are equal too.
    one, other = (make_policy(tiny_model(("policy.chunk=1",))) for _ in range(2))
    one.act(observation(0))
    other.act(observation(7))
    one.zero_memory()
    other.zero_memory()
    np.testing.assert_array_equal(one.act(observation(1)), other.act(observation(1)))


def test_reset_restarts_the_episode() -> None:
    policy, fresh = make_policy(), make_policy()
    first = policy.act(observation(0))
    policy.act(observation(1))
    policy.reset()
    assert policy.memory is None
    assert policy.diagnostics is None
    np.testing.assert_array_equal(policy.act(observation(0)), first)
    np.testing.assert_array_equal(fresh.act(observation(0)), first)
    policy.reset("open the drawer")
    assert policy.instruction == "open the drawer"


def test_seed_takes_effect_at_the_next_reset() -> None:
    policy, other = make_policy(), make_policy(seed=5)
    policy.seed(5)
    policy.reset()
    np.testing.assert_array_equal(policy.act(observation(0)), other.act(observation(0)))
    assert policy.diagnostics is not None
    assert other.diagnostics is not None
    baseline = make_policy()  # seed 0: other noise, other scene tokens
    baseline.act(observation(0))
    assert baseline.diagnostics is not None
    assert not torch.equal(baseline.diagnostics.scene, policy.diagnostics.scene)
    with pytest.raises(InvalidInputError, match="seed must be"):
        policy.seed(1.5)  # type: ignore[arg-type]


def test_steps_and_cfg_weight_change_the_sampling_path() -> None:
    model = tiny_model()
    policy = make_policy(model)
    assert policy.cfg_weight == 1.5
    obs = observation(0)
    with dit_batches(model) as seen:
        guided = policy.act(obs)
    assert seen == [2, 2, 2]  # J = 3 evaluations, conditional and unconditional in one batch
    policy.reset()
    policy.cfg_weight = 0.0
    with dit_batches(model) as seen:
        plain = policy.act(obs)
    assert seen == [1, 1, 1]  # CFG off: no unconditional pass
    assert not np.allclose(guided, plain)
    policy.reset()
    policy.steps = 5
    with dit_batches(model) as seen:
        longer = policy.act(obs)
    assert seen == [1] * 5
    assert not np.allclose(plain, longer)
    policy.steps = None
    policy.cfg_weight = None
    assert policy.steps == 10
    assert policy.cfg_weight == 1.5


def test_the_naive_sampler_runs_separate_passes_and_agrees() -> None:
    model = tiny_model()
    fast, naive = make_policy(model), make_policy(model, sampler="naive")
    with dit_batches(model) as seen:
        a = naive.act(observation(0))
    assert seen == [1] * 6  # J = 3 steps, conditional then unconditional each
    np.testing.assert_allclose(fast.act(observation(0)), a, atol=1e-4)
    naive.cfg_weight = 0.0
    with dit_batches(model) as seen:
        naive.act(observation(1))
    assert seen == [1] * 3


def test_a_non_finite_action_raises_and_keeps_the_memory() -> None:
    model = tiny_model()
    policy = make_policy(model)
    policy.act(observation(0))
    kept = policy.memory
    with torch.no_grad():
        model.head.mlp[-1].bias[0] = float("nan")
    with pytest.raises(NonFiniteError, match="hold the robot"):
        policy.act(observation(1))
    assert kept is not None
    assert policy.memory is not None
    assert torch.equal(policy.memory, kept)
    assert policy.diagnostics is not None
    assert policy.diagnostics.step == 1


def test_bad_observations_and_settings_raise() -> None:
    policy = make_policy()
    obs = observation(0)
    rgb = obs["rgb"]
    assert isinstance(rgb, np.ndarray)
    for change, error, message in (
        ({"rgb": rgb.astype(np.float32)}, InvalidDtypeError, "uint8"),
        ({"rgb": rgb[..., 0]}, ShapeError, r"\(H, W, 3\)"),
        ({"proprio": np.zeros(12)}, ShapeError, r"\(13,\)"),
        ({"proprio": np.full(13, np.nan)}, NonFiniteError, "proprio"),
        ({"proprio": ["a"] * 13}, InvalidDtypeError, "numbers"),
        ({"instruction": ""}, InvalidInputError, "empty"),
    ):
        with pytest.raises(error, match=message):
            policy.act({**obs, **change})
    with pytest.raises(InvalidInputError, match="no 'rgb'"):
        policy.act({"proprio": obs["proprio"]})
    with pytest.raises(InvalidInputError, match="steps must be"):
        policy.steps = 0
    with pytest.raises(InvalidInputError, match="cfg_weight must be"):
        policy.cfg_weight = -1.0
    silent = LifdPolicy(tiny_model(), language=LanguageEncoder(backend="hashed"), steps=2)
    with pytest.raises(InvalidInputError, match="no instruction"):
        silent.act({"rgb": rgb, "proprio": obs["proprio"]})
    assert policy.memory is None  # nothing above took a step


def test_the_observation_instruction_is_used() -> None:
    policy, other = make_policy(), make_policy()
    obs = observation(0)
    a = policy.act(obs)
    b = other.act({**obs, "instruction": "open the drawer"})
    assert not np.allclose(a, b)
    bare = {"rgb": obs["rgb"], "proprio": obs["proprio"]}  # falls back to the policy's own
    policy.reset()
    np.testing.assert_array_equal(policy.act(bare), a)


def test_actions_and_proprio_are_normalised_with_the_model_statistics() -> None:
    plain = make_policy(tiny_model(seed=4))
    model = tiny_model(seed=4)
    a_mean, a_std = torch.randn(7), torch.rand(7) + 0.5
    p_mean, p_std = torch.randn(13), torch.rand(13) + 0.5
    model.set_normalization(
        action_mean=a_mean, action_std=a_std, proprio_mean=p_mean, proprio_std=p_std
    )
    scaled = make_policy(model)
    obs = observation(0)
    raw = plain.act(obs)
    proprio = torch.as_tensor(obs["proprio"]) * p_std + p_mean  # type: ignore[arg-type]
    out = scaled.act({**obs, "proprio": proprio.numpy()})
    np.testing.assert_allclose(out, raw * a_std.numpy() + a_mean.numpy(), rtol=1e-4, atol=1e-4)


def test_a_saved_and_loaded_model_acts_identically(tmp_path: Path) -> None:
    model = tiny_model(seed=2)
    model.set_normalization(action_mean=torch.randn(7), proprio_std=torch.rand(13) + 0.5)
    loaded = LifdModel.load(model.save(tmp_path / "model"), preset="tiny")
    first, second = make_policy(model), make_policy(loaded)
    for seed in (0, 1, 2):
        np.testing.assert_array_equal(first.act(observation(seed)), second.act(observation(seed)))


def test_ablation_settings_in_the_policy() -> None:
    no_slots = make_policy(tiny_model(("ablation.no_slots=true",)))
    no_slots.act(observation(0))
    assert no_slots.diagnostics is not None
    assert no_slots.diagnostics.slots is None
    assert no_slots.diagnostics.attention is None
    no_cfg = make_policy(tiny_model(("ablation.no_cfg=true",)))
    assert no_cfg.cfg_weight == 0.0
    with pytest.raises(InvalidInputError, match="no_cfg"):
        no_cfg.cfg_weight = 1.0


def test_chunks_are_temporally_ensembled_in_robot_units(monkeypatch: pytest.MonkeyPatch) -> None:
    model = tiny_model(("policy.chunk=3", "policy.action_coding=tcp_relative"))
    policy = make_policy(model)
    a = model.config.policy.action_dim
    calls: list[int] = []

    def fake_chunk(scene, proprio, language, **_):
        # Call n predicts, for its step + k, position (10 n + k) relative to the TCP, grip 0.
        n = len(calls)
        calls.append(n)
        chunk = torch.zeros(1, 3, a)
        chunk[0, :, 0] = torch.tensor([10.0 * n + k for k in range(3)])
        return chunk, model.readout(scene)

    monkeypatch.setattr(model, "act_chunk_from_scene", fake_chunk)
    policy.ensemble_decay = 0.5
    tcp = model.config.policy.tcp_index
    seen = []
    for step in range(4):
        obs = observation(step)
        obs["proprio"] = np.zeros(13, np.float32)
        obs["proprio"][tcp] = 100.0 * step  # the TCP moves: plans stay in robot units
        seen.append(float(policy.act(obs)[0]))
    # Step s: the plan of call s - i holds (10 (s - i) + i) relative to the TCP of step s - i.
    for s, got in enumerate(seen):
        ages = range(min(s, 2) + 1)
        preds = [10.0 * (s - i) + i + 100.0 * (s - i) for i in ages]
        weights = [np.exp(-0.5 * i) for i in ages]
        assert got == pytest.approx(np.dot(weights, preds) / sum(weights), rel=1e-5)
    policy.reset()
    obs = observation(0)
    obs["proprio"] = np.zeros(13, np.float32)
    assert float(policy.act(obs)[0]) == pytest.approx(40.0)  # call 4, no older plans
    with pytest.raises(InvalidInputError, match="ensemble_decay"):
        policy.ensemble_decay = float("nan")


def test_chunked_gripper_takes_the_level_nearest_the_weighted_mean(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    model = tiny_model(("policy.chunk=3", "policy.gripper_levels=[0.0, 0.6]"))
    model.set_normalization(action_mean=torch.zeros(7), action_std=torch.ones(7))
    policy = make_policy(model)
    plans = [[0.6, 0.6, 0.6], [0.6, 0.6, 0.6], [0.0, 0.0, 0.0]]
    grips = iter(plans * 2)

    def fake_chunk(scene, proprio, language, **_):
        chunk = torch.zeros(1, 3, 7)
        chunk[0, :, -1] = torch.tensor(next(grips))
        return chunk, model.readout(scene)

    monkeypatch.setattr(model, "act_chunk_from_scene", fake_chunk)
    # At step 2 two older plans say open and the newest says closed.
    policy.ensemble_decay = 0.0
    assert [float(policy.act(observation(i))[-1]) for i in range(3)][-1] == pytest.approx(0.6)
    policy.reset()
    policy.ensemble_decay = 5.0  # the newest prediction dominates
    assert [float(policy.act(observation(i))[-1]) for i in range(3)][-1] == pytest.approx(0.0)


def test_the_policy_folds_the_encoders_adapters_and_acts_as_the_unmerged_model():
    trained = tiny_model()
    assert trained.encoder.lora is not None
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in trained.encoder.lora.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    twin = tiny_model()
    twin.load_state_dict(trained.state_dict())
    image = torch.rand(1, 3, 112, 112, generator=g)
    unmerged = twin.lst(image)
    policy = make_policy(trained)
    assert trained.encoder.lora.merged
    torch.testing.assert_close(trained.lst(image), unmerged, atol=1e-5, rtol=1e-5)
    assert not torch.equal(trained.lst(image), tiny_model().lst(image))  # the adapters count
    policy.act(observation(0))
    with pytest.raises(InvalidInputError, match="save the model before"):
        trained.save(Path("unused"))
