"""Stage 4 training: slots + Do on cached scenes of the frozen Imagine, normalisation, resume."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file
from train_helpers import run_kwargs, stage_fixtures

from lifd.errors import InvalidInputError
from lifd.model import LifdModel
from lifd.train.parts import fresh_imagine
from lifd.train.policy import PolicyObjective, film_scenes, fresh_policy, train_policy
from lifd.train.windows import Normalizer

one_thread, cfg, store, cache = stage_fixtures("policy")


def _norm(cfg):
    a, p = cfg.policy.action_dim, cfg.policy.proprio_dim
    return Normalizer(torch.full((a,), 2.0), torch.full((a,), 4.0), torch.ones(p), torch.ones(p))


def _batch(cfg, action):
    """Windows of cached scenes carrying ``action`` (B, T, A)."""
    from lifd.train.windows import WindowBatch

    b, t = action.shape[:2]
    zeros = torch.zeros(b, t, dtype=torch.bool)
    return WindowBatch(
        lst=torch.zeros(b, t, cfg.num_tokens, cfg.d),
        proprio=torch.randn(b, t, cfg.policy.proprio_dim),
        action=action,
        language=torch.randn(b, t, cfg.policy.language_dim),
        valid=~zeros,
        episode_start=zeros,
        episode=torch.zeros(b, dtype=torch.long),
        start=torch.zeros(b, dtype=torch.long),
        view_row=torch.full((b, t), -1),
        scene=torch.randn(b, t, cfg.teacher.num_queries, cfg.d),
        future=action[:, :, None].expand(b, t, cfg.policy.chunk, action.shape[-1]),
        future_valid=torch.ones(b, t, cfg.policy.chunk, dtype=torch.bool),
    )


def test_objective_trains_readout_and_head_on_normalised_actions(cfg):
    parts = fresh_policy(cfg, _norm(cfg))
    b, t = 2, 3
    # The mean action: 0 once normalised.
    batch = _batch(cfg, torch.full((b, t, cfg.policy.action_dim), 2.0))
    objective = PolicyObjective(parts, lambda_tv=0.0)
    loss, scalars = objective(batch, torch.Generator().manual_seed(0))
    torch.autograd.backward(loss)
    pred = parts.predict(batch.scene, batch.proprio, batch.language, torch.Generator())
    assert pred.shape == (b, t, cfg.policy.action_dim)
    # The same slot noise: every chunk position's L1 to the target, 0 in normalised units.
    chunk = parts.predict_chunk(
        batch.scene, batch.proprio, batch.language, torch.Generator().manual_seed(0)
    )
    assert chunk.shape == (b, t, cfg.policy.chunk, cfg.policy.action_dim)
    expect = chunk.detach().abs().sum(-1).mean()
    assert torch.isclose(scalars["l1"].detach(), expect, rtol=1e-5)
    assert all(p.grad is not None for p in parts.head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in parts.readout.parameters())


def test_reconstruction_loss_trains_a_decoder_and_the_slots(cfg):
    from dataclasses import replace

    parts = fresh_policy(cfg, _norm(cfg))
    assert parts.decoder is not None  # the default weight is positive
    b, t = 2, 3
    batch = _batch(cfg, torch.full((b, t, cfg.policy.action_dim), 2.0))
    parts.readout.set_scene_statistics(torch.randn(16, cfg.teacher.num_queries, cfg.d) * 3 + 1)
    generator = torch.Generator().manual_seed(1)
    _, recon = parts.predict_and_reconstruct(batch.scene, batch.proprio, batch.language, generator)
    focus = parts.readout(batch.scene.flatten(0, 1), generator=torch.Generator().manual_seed(1))
    target = parts.readout.standardize(batch.scene.flatten(0, 1)).flatten(1)
    expect = (parts.decoder(focus.features) - target).square().mean()
    torch.testing.assert_close(recon, expect)
    weighted = PolicyObjective(parts, lambda_tv=0.0, reconstruction_weight=2.0)
    loss, scalars = weighted(batch, torch.Generator().manual_seed(1))
    plain, _ = PolicyObjective(parts, lambda_tv=0.0)(batch, torch.Generator().manual_seed(1))
    torch.testing.assert_close(loss, plain + 2.0 * scalars["recon"])
    torch.autograd.backward(loss)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in parts.decoder.parameters())
    # Without the auxiliary loss there is no decoder and the term is 0.
    off = replace(cfg, focus=replace(cfg.focus, reconstruction_weight=0.0))
    bare = fresh_policy(off, _norm(off))
    assert bare.decoder is None
    _, zero = bare.predict_and_reconstruct(batch.scene, batch.proprio, batch.language)
    assert zero.item() == 0.0


def test_objective_scores_gripper_levels_against_the_demonstrated_one(cfg):
    from dataclasses import replace

    levels = (0.0, 0.647)
    cfg = replace(cfg, policy=replace(cfg.policy, gripper_levels=levels))
    parts = fresh_policy(cfg, _norm(cfg))
    b, t = 2, 3
    action = torch.full((b, t, cfg.policy.action_dim), 2.0)
    action[..., -1] = torch.tensor([[0.0, 0.6, 0.7], [0.1, 0.0, 0.65]])  # levels 0 1 1 / 0 0 1
    batch = _batch(cfg, action)
    loss, scalars = PolicyObjective(parts, lambda_tv=0.0)(batch, torch.Generator())
    out = parts.predict(batch.scene, batch.proprio, batch.language, torch.Generator())
    a = cfg.policy.action_dim
    assert out.shape == (b, t, a - 1 + len(levels))
    classes = torch.tensor([[0, 1, 1], [0, 0, 1]])
    ce = torch.nn.functional.cross_entropy(out[..., a - 1 :].reshape(-1, 2), classes.reshape(-1))
    assert torch.isclose(scalars["gripper"].detach(), ce.detach(), rtol=0.2)
    torch.autograd.backward(loss)
    assert parts.head.mlp[-1].weight.grad[a - 1 :].abs().sum() > 0  # the level scores learn
    acts = parts.actions(out)
    assert acts.shape == (b, t, a)
    raw_grip = parts.normalizer.unaction(acts)[..., -1]
    assert all(min(abs(g - lv) for lv in levels) < 1e-5 for g in raw_grip.flatten().tolist())


def test_run_lowers_validation_l1_exports_a_model_and_resumes(tmp_path, cfg, store, cache):
    kw = run_kwargs(cache, steps=30, batch_size=4, checkpoint_every=10)
    run = train_policy(cfg, store, tmp_path / "a", **kw)
    assert run.after["l1"] < run.before["l1"]
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["before"]["l1"] == run.before["l1"]
    model = LifdModel.load(tmp_path / "a" / "model")
    state = load_file(tmp_path / "a" / "policy.safetensors")
    assert torch.equal(model.action_std, state["action_std"])
    assert torch.equal(model.head.mlp[0].weight, state["head.mlp.0.weight"])
    assert not torch.equal(model.action_std, torch.ones_like(model.action_std))
    stopped = run_kwargs(cache, steps=30, batch_size=4, checkpoint_every=10, stop_after=7)
    broken = train_policy(cfg, store, tmp_path / "b", **stopped)
    assert broken.resumed_from is None
    again = train_policy(cfg, store, tmp_path / "b", **kw)
    assert again.resumed_from == 7
    other = load_file(tmp_path / "b" / "policy.safetensors")
    assert all(torch.equal(state[k], other[k]) for k in state)


def test_film_only_objective_trains_its_readout_through_the_policy_loss(cfg):
    from lifd.config import apply_overrides
    from lifd.imagine.model import Imagine

    film = apply_overrides(cfg, ["ablation.film_only=true"])
    parts, imagine = fresh_policy(film, _norm(film)), Imagine(film).train()
    b, t = 2, 3
    batch = _batch(film, torch.full((b, t, film.policy.action_dim), 2.0))
    batch = dataclasses.replace(batch, lst=torch.randn(b, t, film.num_tokens, film.d), scene=None)
    loss, _ = PolicyObjective(parts, 0.0, imagine=imagine)(batch, torch.Generator())
    torch.autograd.backward(loss)
    for part in (imagine.memory, imagine.fusion, imagine.readout, parts.head):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
    # The scenes it reads: the readout of every step, memory carried from the window's start.
    memory, expect = None, []
    for i in range(t):
        memory, ctx = imagine.step(batch.lst[:, i], memory)
        expect.append(imagine.sample(ctx))
    torch.testing.assert_close(film_scenes(imagine, batch.lst).detach(), torch.stack(expect, 1))
    with pytest.raises(InvalidInputError, match="film_only"):
        PolicyObjective(parts, 0.0, imagine=Imagine(cfg))


def test_film_only_run_trains_imagine_with_the_policy_and_scores_its_sci(
    tmp_path, cfg, store, cache
):
    from lifd.config import apply_overrides

    film = apply_overrides(cfg, ["ablation.film_only=true"])
    kw = run_kwargs(cache, steps=12, batch_size=4, checkpoint_every=4)
    run = train_policy(film, store, tmp_path / "a", **kw)
    assert {"l1", "sci"} <= set(run.before) & set(run.after)
    assert run.after["l1"] < run.before["l1"]
    assert run.after["sci"] != run.before["sci"]  # the readout moved
    trained = load_file(tmp_path / "a" / "imagine.safetensors")
    model = LifdModel.load(tmp_path / "a" / "model")
    assert model.config.ablation.film_only
    exported = model.imagine.state_dict()
    assert all(torch.equal(exported[k], v) for k, v in trained.items())
    fresh = fresh_imagine(film).state_dict()
    readout = [k for k in trained if k.startswith("readout.")]
    assert readout
    assert any(not torch.equal(trained[k], fresh[k]) for k in readout)
    assert json.loads((tmp_path / "a" / "report.json").read_text())["film_only"] is True
    # Exact resume covers the Imagine it trains, too.
    train_policy(
        film,
        store,
        tmp_path / "b",
        **run_kwargs(cache, steps=12, batch_size=4, checkpoint_every=4, stop_after=5),
    )
    again = train_policy(film, store, tmp_path / "b", **kw)
    assert again.resumed_from == 5
    other = load_file(tmp_path / "b" / "imagine.safetensors")
    assert all(torch.equal(trained[k], other[k]) for k in trained)
