"""Imagine fusion: FiLM (docs/design.md §2), alpha(u), its ablations (eq. 4), the null condition."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lifd.config import AblationConfig, preset
from lifd.errors import ShapeError
from lifd.imagine.dit import TimeEmbedding
from lifd.imagine.fusion import ConditionFusion

CFG = preset("tiny")
D, N = CFG.d, CFG.num_tokens


def tokens(b=3, seed=0):
    return torch.randn(b, N, D, generator=torch.Generator().manual_seed(seed))


def make(bounds=(0.2, 0.8), seed=0):
    torch.manual_seed(seed)
    fusion = ConditionFusion(D, N, D, bounds)
    with torch.no_grad():  # a visibly u-dependent FiLM, not the near-identity init
        fusion.film.weight.normal_(std=0.5)
        fusion.film.bias.normal_(std=0.5)
    return fusion, TimeEmbedding(CFG.imagine.time_embed_dim, D)


def test_alpha_is_linear_between_its_bounds():
    fusion, _ = make((0.2, 0.8))
    u = torch.linspace(0, 1, 11)
    alpha = fusion.alpha(u)
    assert alpha[0] == pytest.approx(0.2)
    assert alpha[-1] == pytest.approx(0.8)
    assert bool((alpha.diff() >= 0).all())
    assert bool(((alpha >= 0.2 - 1e-7) & (alpha <= 0.8 + 1e-7)).all())
    torch.testing.assert_close(alpha, 0.2 + u * 0.6)
    with pytest.raises(ValueError, match="alpha_bounds"):
        ConditionFusion(D, N, D, (0.9, 0.1))


def test_ablations_pin_alpha():
    base = preset("tiny")
    no_anchor = dataclasses.replace(base, ablation=AblationConfig(no_anchor=True))
    no_memory = dataclasses.replace(base, ablation=AblationConfig(no_memory=True))
    u = torch.rand(7)
    for cfg, value, vis, mem in ((no_anchor, 0.0, False, True), (no_memory, 1.0, True, False)):
        fusion = ConditionFusion(D, N, D, cfg.alpha_bounds)
        assert bool((fusion.alpha(u) == value).all())
        assert (fusion.uses_vis, fusion.uses_mem) == (vis, mem)
    full = ConditionFusion(D, N, D, base.alpha_bounds)
    assert full.uses_vis
    assert full.uses_mem


def test_condition_is_eq4_with_film():
    fusion, time = make()
    lst, readout, u = tokens(), tokens(seed=1), torch.tensor([0.0, 0.3, 1.0])
    temb = time(u)
    gb = fusion.film(temb)
    g_vis, b_vis, g_mem, b_mem = (
        gb[:, i * D : (i + 1) * D, None].transpose(1, 2) for i in range(4)
    )
    film_vis = (1 + g_vis) * (lst @ fusion.proj_vis.weight.T) + b_vis
    film_mem = (1 + g_mem) * (readout @ fusion.proj_mem.weight.T) + b_mem
    alpha = (0.2 + 0.6 * u)[:, None, None]
    expected = alpha * film_vis + (1 - alpha) * film_mem
    torch.testing.assert_close(fusion(lst, readout, u, temb), expected, atol=1e-5, rtol=1e-5)


def test_precomputed_parts_rebuild_the_condition():
    for bounds in ((0.2, 0.8), (0.0, 0.0), (1.0, 1.0), (0.5, 0.5)):
        fusion, time = make(bounds)
        lst, readout = tokens(), tokens(seed=1)
        proj = fusion.project(lst, readout)
        for value in (0.0, 0.37, 0.98):
            u = torch.full((1,), value)
            temb = time(u)
            coeffs = fusion.coefficients(u, temb)
            rebuilt = fusion.combine(proj, coeffs.vis, coeffs.mem, coeffs.offset)
            direct = fusion(lst, readout, u.expand(3), temb.expand(3, -1))
            torch.testing.assert_close(rebuilt, direct, atol=1e-5, rtol=1e-5)


def test_no_memory_ignores_memory_and_no_anchor_ignores_the_view():
    lst, readout, u = tokens(), tokens(seed=1), torch.rand(3)
    nan = torch.full_like(lst, float("nan"))
    fusion, time = make((1.0, 1.0))
    temb = time(u)
    out = fusion(lst, readout, u, temb)
    torch.testing.assert_close(fusion(lst, nan, u, temb), out, rtol=0, atol=0)
    assert fusion.project(lst, readout).mem is None
    fusion, time = make((0.0, 0.0))
    out = fusion(lst, readout, u, temb)
    torch.testing.assert_close(fusion(nan, readout, u, temb), out, rtol=0, atol=0)
    assert fusion.project(lst, readout).vis is None
    assert fusion.coefficients(u, temb).vis is None


def test_dropout_replaces_exactly_the_dropped_rows():
    fusion, _ = make()
    cond = tokens(4, seed=2).requires_grad_(True)
    mask = torch.tensor([True, False, False, True])
    out = fusion.drop(cond, mask)
    torch.testing.assert_close(out[~mask], cond[~mask], rtol=0, atol=0)
    torch.testing.assert_close(out[mask], fusion.null.expand(2, -1, -1), rtol=0, atol=0)
    out.sum().backward()
    assert fusion.null.grad is not None
    torch.testing.assert_close(fusion.null.grad, torch.full((N, D), 2.0))  # two dropped rows
    assert cond.grad is not None
    assert not cond.grad[mask].any()
    assert bool((cond.grad[~mask] == 1).all())
    with pytest.raises(ShapeError, match="mask"):
        fusion.drop(cond, torch.tensor([True, False]))


def test_gradient_flow_and_shapes():
    fusion, time = make()
    lst, readout = tokens().requires_grad_(True), tokens(seed=1).requires_grad_(True)
    u = torch.rand(3)
    out = fusion(lst, readout, u, time(u))
    assert out.shape == (3, N, D)
    out.square().sum().backward()
    for name, p in fusion.named_parameters():
        if name != "null":
            assert p.grad is not None, name
            assert p.grad.abs().sum() > 0, name
    for p in time.parameters():
        assert p.grad is not None
        assert p.grad.abs().sum() > 0
    assert lst.grad is not None
    assert readout.grad is not None
    with pytest.raises(ShapeError, match="readout"):
        fusion(lst, torch.randn(3, N - 1, D), u, time(u))
    with pytest.raises(ShapeError, match="lst"):
        fusion(torch.randn(3, N, D + 2), readout, u, time(u))
    with pytest.raises(ShapeError, match="u"):
        fusion(lst, readout, torch.rand(2), time(u))
