"""Focus: slot attention (eq. 16-18) and the no_slots global readout."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lifd.config import AblationConfig, preset
from lifd.errors import InvalidInputError, ShapeError
from lifd.focus.slots import (
    GlobalReadout,
    SlotAttention,
    make_readout,
    slot_softmax,
    weighted_mean,
)

CFG = preset("tiny")
D, K, M = CFG.d, CFG.focus.num_slots, CFG.teacher.num_queries


def scene(b=3, m=M, seed=0):
    return torch.randn(b, m, D, generator=torch.Generator().manual_seed(seed))


def slots_module(iterations=CFG.focus.iterations, eps=CFG.focus.eps_attn, seed=0):
    torch.manual_seed(seed)
    return SlotAttention(D, K, M, iterations, eps, CFG.focus.mlp_hidden)


def test_shapes_and_every_parameter_gets_a_gradient():
    module = slots_module()
    out = module(scene(), generator=torch.Generator().manual_seed(1))
    assert out.slots.shape == (3, K, D)
    assert out.features.shape == (3, K * D) == (3, module.output_dim)
    assert out.attention.shape == (3, K, M)
    torch.testing.assert_close(out.features, out.slots.reshape(3, K * D))
    (out.features.square().mean() + out.attention.square().mean()).backward()
    for name, p in module.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name


def test_gradients_reach_the_scene_tokens():
    x = scene().requires_grad_(True)
    slots_module().eval()(x).features.sum().backward()
    assert x.grad is not None
    assert x.grad.abs().sum() > 0


def test_attention_is_a_softmax_over_slots_not_tokens():
    out = slots_module().eval()(scene())
    sums = out.attention.sum(dim=1)  # (B, M): over slots
    torch.testing.assert_close(sums, torch.ones_like(sums))
    assert not torch.allclose(out.attention.sum(dim=2), torch.ones(3, K), atol=1e-3)

    q, k = torch.randn(2, K, D), torch.randn(2, 5, D)
    logits = torch.einsum("bkd,bmd->bkm", q, k) / D**0.5
    torch.testing.assert_close(slot_softmax(q, k), logits.softmax(dim=1))


def test_weighted_mean_divides_by_mass_plus_eps():
    attn = torch.tensor([[[0.2, 0.6, 0.0], [0.0, 0.0, 0.0]]])  # slot 1 wins nothing
    values = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]])
    eps = 0.5
    expected_0 = (0.2 * values[0, 0] + 0.6 * values[0, 1]) / (0.8 + eps)
    out = weighted_mean(attn, values, eps)
    torch.testing.assert_close(out[0, 0], expected_0)
    torch.testing.assert_close(out[0, 1], torch.zeros(2))  # finite, thanks to eps
    assert torch.isfinite(weighted_mean(attn, values, 1e-8)).all()


def test_module_feeds_the_gru_the_eps_weighted_mean():
    eps = 0.7  # large, so that the eps-free mean would differ visibly
    module = slots_module(iterations=1, eps=eps).eval()
    seen = []
    module.gru.register_forward_hook(lambda _m, args, _out: seen.append(args[0]))
    x = scene()
    out = module(x)
    evidence = weighted_mean(out.attention, module.to_v(x), eps).reshape(-1, D)
    torch.testing.assert_close(seen[0], evidence)
    eps_free = weighted_mean(out.attention, module.to_v(x), 1e-8).reshape(-1, D)
    assert not torch.allclose(seen[0], eps_free)


def test_one_iteration_is_eq_18_computed_by_hand():
    module = slots_module(iterations=1).eval()
    x = scene(b=2)
    noise = torch.randn(2, K, D)
    out = module(x, noise=noise)
    mu, log_sigma = module.init_mlp(x.mean(dim=1)).chunk(2, dim=-1)
    z0 = mu[:, None] + log_sigma.exp()[:, None] * noise
    normed = module.norm_slots(z0)
    q = module.to_q(normed)
    k, v = module.to_k(x), module.to_v(x)
    a = (torch.einsum("bkd,bmd->bkm", q, k) / D**0.5).softmax(dim=1)
    r = torch.einsum("bkm,bmd->bkd", a, v) / (a.sum(-1, keepdim=True) + module.eps_attn)
    z1 = module.gru(r.reshape(-1, D), z0.reshape(-1, D)).reshape(2, K, D)
    z1 = z1 + module.res_mlp(normed)
    torch.testing.assert_close(out.slots, z1)
    torch.testing.assert_close(out.attention, a)


@pytest.mark.parametrize("iterations", [1, 3])
def test_runs_exactly_l_s_iterations(iterations):
    module = slots_module(iterations=iterations).eval()
    calls = []
    module.gru.register_forward_hook(lambda *_: calls.append(1))
    module(scene())
    assert len(calls) == iterations


def test_more_iterations_change_the_slots():
    one, three = slots_module(iterations=1).eval(), slots_module(iterations=3).eval()
    three.load_state_dict(one.state_dict())
    x = scene()
    assert not torch.allclose(one(x).slots, three(x).slots, atol=1e-4)


def test_init_is_conditioned_on_the_scene_mean():
    module = slots_module().eval()
    a, b = scene(seed=0), scene(seed=1)
    mu_a, sigma_a = module.init_params(a)
    mu_b, sigma_b = module.init_params(b)
    assert not torch.allclose(mu_a, mu_b)
    assert not torch.allclose(sigma_a, sigma_b)
    # Only the mean of the tokens matters: a scene with the same mean gets the same init.
    jitter = torch.randn(3, M, D)
    shifted = a + jitter - jitter.mean(dim=1, keepdim=True)
    torch.testing.assert_close(module.init_params(shifted)[0], mu_a)
    noise = torch.randn(K, D)
    z_a, z_b = module.initial_slots(a, noise=noise), module.initial_slots(b, noise=noise)
    assert not torch.allclose(z_a, z_b)


def test_training_noise_is_reproducible_with_a_seeded_generator():
    module = slots_module().train()
    x = scene()

    def run(seed):
        return module(x, generator=torch.Generator().manual_seed(seed)).slots

    torch.testing.assert_close(run(5), run(5))
    assert not torch.allclose(run(5), run(6))
    # Fresh noise per scene in a batch: the same scene twice gets different initial slots.
    twice = torch.cat((x[:1], x[:1]))
    z = module.initial_slots(twice, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(z[0], z[1])


def test_eval_is_deterministic_with_distinct_slots_and_saved_noise():
    module = slots_module().eval()
    x = scene()
    first, second = module(x), module(x)
    torch.testing.assert_close(first.slots, second.slots)
    # Not the mean: the K slots of a scene start (and end) apart.
    z0 = module.initial_slots(x)
    assert torch.cdist(z0[0], z0[0]).fill_diagonal_(1.0).min() > 1e-3
    assert "eval_noise" in module.state_dict()
    other = SlotAttention(D, K, M, CFG.focus.iterations, CFG.focus.eps_attn, 32, eval_seed=7)
    assert not torch.allclose(other.eval_noise, module.eval_noise)


def test_slots_are_invariant_to_token_order():
    module = slots_module().eval()
    x = scene()
    perm = torch.randperm(M, generator=torch.Generator().manual_seed(3))
    out, permuted = module(x), module(x[:, perm])
    torch.testing.assert_close(permuted.slots, out.slots, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(permuted.attention, out.attention[:, :, perm], atol=1e-5, rtol=1e-5)


def test_explicit_noise_overrides_the_mode():
    module = slots_module()
    noise = torch.randn(3, K, D)
    train = module.train()(scene(), noise=noise).slots
    evaluated = module.eval()(scene(), noise=noise).slots
    torch.testing.assert_close(train, evaluated)


def test_bad_shapes_raise_shape_errors():
    module = slots_module()
    with pytest.raises(ShapeError, match=r"\(B, M, d\)"):
        module(torch.randn(M, D))
    with pytest.raises(ShapeError, match=rf"\(B, {M}, {D}\)"):
        module(torch.randn(2, M, D + 1))
    with pytest.raises(ShapeError, match=rf"\(B, {M}, {D}\)"):
        module(torch.randn(2, M + 1, D))
    with pytest.raises(ShapeError, match="noise"):
        module(scene(), noise=torch.randn(K + 1, D))
    with pytest.raises(InvalidInputError, match="iterations"):
        SlotAttention(D, K, M, 0, 1e-8, 32)
    with pytest.raises(InvalidInputError, match="eps_attn"):
        SlotAttention(D, K, M, 3, 0.0, 32)


def test_make_readout_follows_the_no_slots_switch():
    assert isinstance(make_readout(CFG), SlotAttention)
    ablated = dataclasses.replace(CFG, ablation=AblationConfig(no_slots=True))
    readout = make_readout(ablated)
    assert isinstance(readout, GlobalReadout)
    assert readout.output_dim == make_readout(CFG).output_dim == K * D
    x = scene().requires_grad_(True)
    out = readout(x)
    assert out.features.shape == (3, K * D)
    assert out.slots is None
    assert out.attention is None
    out.features.sum().backward()
    assert x.grad is not None
    assert all(p.grad is not None for p in readout.parameters())
    with pytest.raises(ShapeError):
        readout(torch.randn(3, M, D - 1))


@pytest.mark.parametrize("no_slots", [False, True])
def test_scene_statistics_standardise_every_element(no_slots):
    # Scenes that are a large shared pattern plus a small per-scene part: after
    # set_scene_statistics the readout sees exactly the standardised per-scene part, so it
    # gives what the same weights give on those standardised tokens directly.
    cfg = dataclasses.replace(CFG, ablation=AblationConfig(no_slots=no_slots))
    torch.manual_seed(0)
    readout = make_readout(cfg).eval()
    plain = make_readout(cfg).eval()
    plain.load_state_dict(readout.state_dict())
    pattern, spread = 5.0 * torch.randn(M, D), 0.01 + 0.1 * torch.rand(M, D)
    z = torch.randn(400, M, D, dtype=torch.float64)
    z = (z - z.mean(0)) / z.std(0, correction=0)  # exactly standard per element
    scenes = (pattern + spread * z).float()
    readout.set_scene_statistics(scenes)
    torch.testing.assert_close(readout.scene_mean, pattern, atol=1e-5, rtol=0)
    torch.testing.assert_close(readout.scene_std, spread, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(
        readout(scenes[:3]).features, plain(z[:3].float()).features, atol=1e-4, rtol=1e-4
    )
    # They travel with the weights.
    again = make_readout(cfg)
    again.load_state_dict(readout.state_dict())
    torch.testing.assert_close(again.scene_std, readout.scene_std)


def test_scene_statistics_floor_and_bad_input():
    readout = slots_module()
    scenes = torch.randn(50, M, D)
    scenes[:, 0, 0] = 3.0  # an element that never varies
    readout.set_scene_statistics(scenes)
    floor = 0.01 * float(scenes.std(0, correction=0).mean())
    assert float(readout.scene_std[0, 0]) == pytest.approx(floor, rel=1e-3)
    assert bool(torch.isfinite(readout(scenes[:2]).features).all())
    with pytest.raises(ShapeError, match=r"\(S, M, d\)"):
        readout.set_scene_statistics(torch.randn(5, M + 1, D))
    with pytest.raises(InvalidInputError, match=">= 2 finite samples"):
        readout.set_scene_statistics(torch.randn(1, M, D))
    bad = torch.randn(4, M, D)
    bad[1, 2, 3] = float("nan")
    with pytest.raises(InvalidInputError, match=">= 2 finite samples"):
        readout.set_scene_statistics(bad)
