"""Imagine DiT: AdaLN(u) (eq. 14), AGCA (eq. 5), the exact K/V blending, batched cond/uncond."""

from __future__ import annotations

import pytest
import torch

from lifd.config import preset
from lifd.imagine.dit import DiT, TimeEmbedding, modulate, sinusoidal_features
from lifd.imagine.fusion import ConditionFusion

CFG = preset("tiny")
D, N, M = CFG.d, CFG.num_tokens, CFG.teacher.num_queries
L = CFG.imagine.dit_depth


def randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def make(bounds=(0.2, 0.8)):
    torch.manual_seed(0)
    time = TimeEmbedding(CFG.imagine.time_embed_dim, D)
    dit = DiT(D, M, L, CFG.imagine.dit_heads, CFG.imagine.mlp_ratio, D)
    fusion = ConditionFusion(D, N, D, bounds)
    with torch.no_grad():  # make gamma(u), b(u) matter
        fusion.film.weight.normal_(std=0.5)
        fusion.film.bias.normal_(std=0.5)
        dit.modulation.weight.normal_(std=0.1)
    return time, dit, fusion


def test_time_features_and_modulate():
    u = torch.tensor([0.0, 0.5, 1.0])
    feats = sinusoidal_features(u, 8)
    assert feats.shape == (3, 8)
    torch.testing.assert_close(feats[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    h, g, b = randn(2, 5, D), randn(2, D, seed=1), randn(2, D, seed=2)
    torch.testing.assert_close(modulate(h, g, b), g[:, None] * h + b[:, None])


def test_adaln_starts_as_layer_norm_and_is_eq14():
    time, dit, _ = make()
    torch.nn.init.zeros_(dit.modulation.weight)
    mods = dit.modulations(time(torch.rand(4)))
    assert mods.shape == (4, 4 * L + 2, D)
    gammas = torch.cat([mods[:, 0 : 4 * L : 2], mods[:, 4 * L : 4 * L + 1]], dim=1)
    shifts = torch.cat([mods[:, 1 : 4 * L : 2], mods[:, 4 * L + 1 :]], dim=1)
    assert bool((gammas == 1).all())
    assert not shifts.any()
    # Eq. 14 inside a block: gamma * LN(H) + b, broadcast over tokens. With both attention
    # output projections zeroed, block 0's attention branches vanish and its FFN input is
    # exactly AdaLN(H); compare the FFN's first-layer input through a hook.
    blk = dit.blocks[0]
    seen = {}

    def hook(_module, inputs, _output):
        seen["x"] = inputs[0]

    blk.mlp.fc1.register_forward_hook(hook)
    h = randn(2, M, D, seed=3)
    g, b = randn(2, D, seed=4), randn(2, D, seed=5)
    mod = torch.stack([torch.ones(2, D), torch.zeros(2, D), g, b], dim=1)
    k = v = randn(2, CFG.imagine.dit_heads, N, D // CFG.imagine.dit_heads, seed=6)
    with torch.no_grad():
        blk.attn.proj.weight.zero_()
        blk.attn.proj.bias.zero_()
        blk.cross.proj.weight.zero_()
        blk.cross.proj.bias.zero_()
    blk(h, mod, k, v)
    expected = g[:, None] * torch.nn.functional.layer_norm(h, (D,), eps=1e-6) + b[:, None]
    torch.testing.assert_close(seen["x"], expected, atol=1e-5, rtol=1e-5)


def test_shapes_and_gradient_flow():
    time, dit, _ = make()
    x = randn(3, M, D).requires_grad_(True)
    cond = randn(3, N, D, seed=1).requires_grad_(True)
    v = dit(x, time(torch.rand(3)), cond)
    assert v.shape == (3, M, D)
    v.square().mean().backward()
    for name, p in [*dit.named_parameters(), *time.named_parameters()]:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    assert x.grad is not None
    assert cond.grad is not None
    assert cond.grad.abs().sum() > 0


def stacked_kv_from_parts(dit, fusion, time, lst, readout, u):
    """The sampler's route: stream projections once, u-only tables, one stacked product."""
    proj = fusion.project(lst, readout)
    temb = time(u)  # (K, d)
    coeffs = fusion.coefficients(u, temb)
    weight, bias = dit.stacked_kv()
    offsets = torch.addmm(bias, coeffs.offset, weight.T)  # (K, 2Ld)
    out = []
    for j in range(u.shape[0]):
        a_vis = None if coeffs.vis is None else coeffs.vis[j : j + 1]
        a_mem = None if coeffs.mem is None else coeffs.mem[j : j + 1]
        combined = fusion.combine(proj, a_vis, a_mem)
        out.append(combined @ weight.T + offsets[j])  # (B, N, 2Ld)
    return out


@pytest.mark.parametrize("bounds", [(0.2, 0.8), (0.0, 0.0), (1.0, 1.0)])
def test_kv_blending_equals_projecting_the_condition(bounds):
    time, dit, fusion = make(bounds)
    lst, readout = randn(2, N, D, seed=1), randn(2, N, D, seed=2)
    u = torch.tensor([0.0, 0.02, 0.5, 0.98])
    with torch.no_grad():
        fast = stacked_kv_from_parts(dit, fusion, time, lst, readout, u)
        for j in range(u.shape[0]):
            uj = u[j : j + 1].expand(2)
            cond = fusion(lst, readout, uj, time(uj))  # C_t(u) recomputed, eq. 4
            blocks = dit.split_stacked_kv(fast[j])
            for blk, (k_fast, v_fast) in zip(dit.blocks, blocks, strict=True):
                k_ref, v_ref = blk.cross.project_kv(cond)
                torch.testing.assert_close(k_fast, k_ref, atol=1e-5, rtol=1e-5)
                torch.testing.assert_close(v_fast, v_ref, atol=1e-5, rtol=1e-5)


def test_forward_kv_with_stacked_projections_equals_forward():
    time, dit, _ = make()
    x, cond = randn(2, M, D), randn(2, N, D, seed=1)
    temb = time(torch.tensor([0.3, 0.7]))
    weight, bias = dit.stacked_kv()
    assert weight.shape == (2 * L * D, D)
    kv = dit.split_stacked_kv(cond @ weight.T + bias)
    torch.testing.assert_close(
        dit.forward_kv(x, dit.modulations(temb), kv), dit(x, temb, cond), atol=1e-5, rtol=1e-5
    )


def test_batched_cond_uncond_equals_separate_passes():
    time, dit, fusion = make()
    x, cond = randn(3, M, D), randn(3, N, D, seed=1)
    temb = time(torch.full((1,), 0.4))
    null = fusion.null_condition(3)
    with torch.no_grad():
        separate_c = dit(x, temb.expand(3, -1), cond)
        separate_u = dit(x, temb.expand(3, -1), null)
        weight, bias = dit.stacked_kv()
        kv = torch.cat([cond, null]) @ weight.T + bias  # (2B, N, 2Ld)
        both = dit.forward_kv(torch.cat([x, x]), dit.modulations(temb), dit.split_stacked_kv(kv))
    torch.testing.assert_close(both[:3], separate_c, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(both[3:], separate_u, atol=1e-5, rtol=1e-5)
