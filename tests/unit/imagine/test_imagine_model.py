"""Imagine end to end: step / loss / sample, both samplers, ablations, seeds, a tiny overfit."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from lifd.config import AblationConfig, apply_overrides, preset
from lifd.errors import InvalidInputError, ShapeError
from lifd.imagine.model import Imagine, ImagineContext

BASE = preset("tiny")
D, N, M = BASE.d, BASE.num_tokens, BASE.teacher.num_queries


def with_ablation(**flags):
    return dataclasses.replace(BASE, ablation=AblationConfig(**flags))


def randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def make(cfg=BASE, seed=0):
    torch.manual_seed(seed)
    model = Imagine(cfg)
    with torch.no_grad():  # visibly u-dependent FiLM (the init is near the identity)
        model.fusion.film.weight.normal_(std=0.3)
    return model.eval()


def context(model, b=2, seed=0):
    with torch.no_grad():
        _, ctx = model.step(randn(b, N, D, seed=seed), randn(b, N, D, seed=seed + 1).tanh())
    return ctx


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_step_carries_the_memory():
    model = make()
    lst = randn(2, N, D)
    m1, ctx1 = model.step(lst)
    assert m1.shape == ctx1.lst.shape == ctx1.readout.shape == (2, N, D)
    m2, ctx2 = model.step(lst, m1)
    assert not torch.equal(m1, m2)
    assert not torch.equal(ctx1.readout, ctx2.readout)
    assert not model.initial_memory(3).any()
    reset = model.reset_memory(m2, torch.tensor([True, False]))
    assert not reset[0].any()
    assert torch.equal(reset[1], m2[1])


def test_loss_reaches_every_module():
    model = make().train()
    lst = randn(3, N, D)
    _memory, ctx = model.step(lst, randn(3, N, D, seed=1).tanh())
    loss = model.loss(ctx.lst, ctx.readout, randn(3, M, D, seed=2), generator=gen())
    assert loss.ndim == 0
    assert torch.isfinite(loss)
    loss.backward()
    for name, p in model.named_parameters():
        if name == "fusion.null":
            continue  # only dropped samples reach it (tested below)
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name


def test_loss_is_reproducible_and_dropout_only_in_training():
    model = make().train()
    ctx, target = context(model, 4), randn(4, M, D, seed=5)
    a = model.loss(ctx.lst, ctx.readout, target, generator=gen(1))
    b = model.loss(ctx.lst, ctx.readout, target, generator=gen(1))
    assert a.item() == b.item()
    # The dropped rows see the null condition: a batch loss with rows [drop, keep] is the mean
    # of the two single-row losses, one computed on the null condition.
    u, noise = torch.tensor([0.3, 0.6]), randn(2, M, D, seed=6)
    kw = {"u": u, "noise": noise}
    mixed = model.loss(
        ctx.lst[:2], ctx.readout[:2], target[:2], drop_mask=torch.tensor([True, False]), **kw
    )
    dit, fusion = model.dit, model.fusion
    temb = model.time(u)
    xu = (1 - u[:, None, None]) * noise + u[:, None, None] * target[:2]
    cond = fusion(ctx.lst[:2], ctx.readout[:2], u, temb)
    cond = torch.stack([fusion.null, cond[1]])
    expected = F.mse_loss(dit(xu, temb, cond), target[:2] - noise)
    torch.testing.assert_close(mixed, expected, atol=1e-5, rtol=1e-5)
    mixed.backward()
    assert model.fusion.null.grad is not None
    assert model.fusion.null.grad.abs().sum() > 0
    # Eval mode draws no dropout: the loss equals the explicit no-drop loss.
    model.eval()
    none = model.loss(ctx.lst[:2], ctx.readout[:2], target[:2], **kw)
    kept = model.loss(
        ctx.lst[:2], ctx.readout[:2], target[:2], drop_mask=torch.tensor([False, False]), **kw
    )
    assert none.item() == kept.item()


def test_flow_draws_average_k_independent_draws_per_target():
    single = dataclasses.replace(BASE, imagine=dataclasses.replace(BASE.imagine, flow_draws=1))
    assert BASE.imagine.flow_draws == 4  # the tiny preset's CPU batches hold few targets
    k4, k1 = make(BASE).train(), make(single).train()
    k1.load_state_dict(k4.state_dict())
    ctx, target = context(k4, 3), randn(3, M, D, seed=5)
    # K draws per target are the batch repeated K times, each copy with its own u, X_0, dropout.
    drawn = k4.loss(ctx.lst, ctx.readout, target, generator=gen(2))
    repeated = [x.repeat(4, 1, 1) for x in (ctx.lst, ctx.readout, target)]
    assert drawn.item() == pytest.approx(k1.loss(*repeated, generator=gen(2)).item(), rel=1e-6)
    assert drawn.item() != pytest.approx(
        k1.loss(ctx.lst, ctx.readout, target, generator=gen(2)).item()
    )
    # A given drop mask follows its sample into every copy; given u and noise mean one draw.
    mask = torch.tensor([True, False, False])
    masked = k4.loss(ctx.lst, ctx.readout, target, generator=gen(3), drop_mask=mask)
    expected = k1.loss(*repeated, generator=gen(3), drop_mask=mask.repeat(4))
    assert masked.item() == pytest.approx(expected.item(), rel=1e-6)
    kw = {"u": torch.tensor([0.2, 0.5, 0.9]), "noise": randn(3, M, D, seed=7)}
    k4.eval()
    k1.eval()
    one = k1.loss(ctx.lst, ctx.readout, target, **kw).item()
    assert k4.loss(ctx.lst, ctx.readout, target, **kw).item() == pytest.approx(one, rel=1e-6)


@pytest.mark.parametrize(
    "flags",
    [{}, {"no_cfg": True}, {"no_anchor": True}, {"no_memory": True}],
    ids=["full", "no_cfg", "no_anchor", "no_memory"],
)
def test_fast_sampler_equals_the_naive_one(flags):
    model = make(with_ablation(**flags))
    ctx = context(model)
    for steps in (1, 7):
        fast = model.sample(ctx, steps, generator=gen(3))
        naive = model.sample_naive(ctx, steps, generator=gen(3))
        assert fast.shape == (2, M, D)
        torch.testing.assert_close(fast, naive, atol=1e-5, rtol=1e-5)
    if not flags:
        for w in (0.0, 3.0):
            torch.testing.assert_close(
                model.sample(ctx, 5, w, generator=gen(4)),
                model.sample_naive(ctx, 5, w, generator=gen(4)),
                atol=1e-5,
                rtol=1e-5,
            )


def test_sampling_is_reproducible_from_a_seed():
    model = make()
    ctx = context(model)
    a = model.sample(ctx, 4, generator=gen(7))
    b = model.sample(ctx, 4, generator=gen(7))
    c = model.sample(ctx, 4, generator=gen(8))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    noise = randn(2, M, D, seed=9)
    torch.testing.assert_close(model.sample(ctx, 4, noise=noise), model.sample(ctx, 4, noise=noise))
    out = model.sample(ctx, 2)
    assert not out.requires_grad
    assert not out.is_inference()  # usable as an input to modules that train


def test_cfg_is_the_eq15_combination_of_the_two_fields():
    model = make()
    ctx = context(model)
    x0 = randn(2, M, D, seed=2)
    # One Euler step from u = 0 is X_0 + v_cfg(X_0, 0).
    one = model.sample(ctx, 1, 1.5, noise=x0)
    u = torch.zeros(2)
    temb = model.time(u)
    with torch.no_grad():
        v_c = model.velocity(x0, u, ctx)
        v_u = model.dit(x0, temb, model.fusion.null_condition(2))
    torch.testing.assert_close(one, x0 + v_c + 1.5 * (v_c - v_u), atol=1e-5, rtol=1e-5)


def test_no_cfg_changes_only_the_inference_weight():
    full, ablated = make(), make(with_ablation(no_cfg=True))
    ablated.load_state_dict(full.state_dict())
    ctx = context(full)
    torch.testing.assert_close(
        ablated.sample(ctx, 5, generator=gen(1)), full.sample(ctx, 5, 0.0, generator=gen(1))
    )
    assert not torch.allclose(full.sample(ctx, 5, generator=gen(1)), ablated.sample(ctx, 5))
    with pytest.raises(InvalidInputError, match="no_cfg"):
        ablated.sample(ctx, 5, 1.5)
    # Training is untouched: the same loss, condition dropout included.
    full.train()
    ablated.train()
    target = randn(2, M, D, seed=3)
    same = full.loss(ctx.lst, ctx.readout, target, generator=gen(2))
    assert same.item() == ablated.loss(ctx.lst, ctx.readout, target, generator=gen(2)).item()


def test_no_memory_ignores_memory_and_no_anchor_ignores_the_view():
    lst, other = randn(2, N, D), randn(2, N, D, seed=5)
    readout, other_readout = randn(2, N, D, seed=1), randn(2, N, D, seed=6)
    model = make(with_ablation(no_memory=True))
    a = model.sample(ImagineContext(lst, readout), 3, generator=gen(1))
    b = model.sample(ImagineContext(lst, other_readout), 3, generator=gen(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, model.sample(ImagineContext(other, readout), 3, generator=gen(1)))
    model = make(with_ablation(no_anchor=True))
    a = model.sample(ImagineContext(lst, readout), 3, generator=gen(1))
    b = model.sample(ImagineContext(other, readout), 3, generator=gen(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(
        a, model.sample(ImagineContext(lst, other_readout), 3, generator=gen(1))
    )
    # Only alpha changed: with the full model's weights, no_memory's condition is FiLM_vis.
    full = make()
    ablated = make(with_ablation(no_memory=True))
    ablated.load_state_dict(full.state_dict())
    u = torch.rand(2)
    temb = full.time(u)
    g_vis, b_vis, _, _ = full.fusion.film_params(temb)
    film_vis = (1 + g_vis[:, None]) * (full.fusion.proj_vis(lst) + full.fusion.position) + b_vis[
        :, None
    ]
    torch.testing.assert_close(ablated.fusion(lst, readout, u, temb), film_vis)


def test_film_only_reads_the_condition_out_deterministically():
    model = make(with_ablation(film_only=True)).train()
    assert model.dit is None
    assert model.readout is not None
    ctx, target = context(model), randn(2, M, D, seed=4)
    out = model.sample(ctx, generator=gen(1))
    torch.testing.assert_close(out, model.sample(ctx, 3, generator=gen(2)), rtol=0, atol=0)
    assert out.shape == (2, M, D)
    # No completion objective toward the teacher: the readout learns from the policy's loss.
    with pytest.raises(InvalidInputError, match="no completion loss"):
        model.loss(ctx.lst, ctx.readout, target, generator=gen(0))
    scene = model.film_scene(ctx)
    torch.testing.assert_close(scene.detach(), out)
    scene.square().sum().backward()
    for name, p in model.named_parameters():
        if name.startswith(("memory.", "fusion.null")):
            continue  # the context was computed without gradient; no dropout without CFG
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name
    with pytest.raises(InvalidInputError, match="film_only"):
        model.velocity(randn(2, M, D), torch.rand(2), ctx)
    with pytest.raises(InvalidInputError, match="film_only"):
        make().film_scene(ctx)


def test_bad_shapes_name_the_argument():
    model = make()
    with pytest.raises(ShapeError, match="lst"):
        model.step(randn(2, N - 1, D))
    with pytest.raises(ShapeError, match="memory"):
        model.step(randn(2, N, D), randn(3, N, D))
    ctx = context(model)
    with pytest.raises(ShapeError, match="target"):
        model.loss(ctx.lst, ctx.readout, randn(2, M + 1, D))
    with pytest.raises(ShapeError, match="readout"):
        model.loss(ctx.lst, ctx.readout[:1], randn(2, M, D))
    with pytest.raises(ShapeError, match=r"context\.readout"):
        model.sample(ImagineContext(ctx.lst, ctx.readout[:, :3]))
    with pytest.raises(ShapeError, match="noise"):
        model.sample(ctx, 2, noise=randn(2, M, D + 1))
    with pytest.raises(ShapeError, match="u"):
        model.loss(ctx.lst, ctx.readout, randn(2, M, D), u=torch.rand(3))
    with pytest.raises(InvalidInputError, match="steps"):
        model.sample(ctx, 0)


@pytest.mark.slow
def test_tiny_overfit_lowers_the_loss_and_samples_approach_the_targets():
    # Smaller than tiny (N = 16, d = 32, M = 8) so that a few hundred steps stay fast.
    cfg = apply_overrides(
        BASE,
        [
            "encoder.image_size=56",
            "encoder.lst_dim=32",
            "teacher.num_queries=8",
            "imagine.time_embed_dim=32",
        ],
    )
    torch.manual_seed(0)
    model = Imagine(cfg).train()
    g = gen(0)
    lst = torch.randn(4, cfg.num_tokens, cfg.d, generator=g)
    targets = torch.randn(4, cfg.teacher.num_queries, cfg.d, generator=g)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3, foreach=True)
    losses = []
    for _ in range(300):
        _, ctx = model.step(lst)
        loss = model.loss(ctx.lst, ctx.readout, targets, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.6 * first
    model.eval()
    with torch.no_grad():
        _, ctx = model.step(lst)
    out = model.sample(ctx, generator=gen(1))
    cos = F.cosine_similarity(out, targets, dim=-1).mean()
    cos_wrong = F.cosine_similarity(out, targets.roll(1, dims=0), dim=-1).mean()
    assert float(cos) > 0.5, float(cos)
    assert float(cos) > float(cos_wrong) + 0.4


def test_position_code_tells_the_condition_where_each_token_is():
    model = make()
    lst, readout = randn(1, N, D), randn(1, N, D, seed=1)
    moved = (lst.roll(3, dims=1), readout.roll(3, dims=1))
    proj = model.fusion.project(lst, readout)
    proj_moved = model.fusion.project(*moved)
    assert proj.vis is not None
    assert proj_moved.vis is not None
    # Content moves with the tokens, the code stays with the positions.
    code = model.fusion.position
    assert float(code.abs().max()) > 0.1
    torch.testing.assert_close(proj_moved.vis - code, (proj.vis - code).roll(3, dims=1))
    off = make(
        dataclasses.replace(BASE, imagine=dataclasses.replace(BASE.imagine, position_scale=0.0))
    )
    assert float(off.fusion.position.abs().max()) == 0.0


def test_target_statistics_scale_the_flow_and_travel_with_the_weights():
    model = make()
    targets = 3.0 + 0.1 * randn(16, M, D, seed=7)
    model.set_target_statistics(targets)
    scaled = model.to_flow_space(targets)
    assert float(scaled.mean(0).abs().max()) < 1e-4
    assert float(scaled.pow(2).mean().sqrt()) == pytest.approx(1.0, rel=1e-4)
    torch.testing.assert_close(model.from_flow_space(scaled), targets)
    # Samples come back in the teacher's space: near the targets' mean, not near zero.
    out = model.sample(context(model), 3, generator=gen(0))
    assert float(out.mean()) == pytest.approx(3.0, abs=0.5)
    again = make(seed=1)
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.target_mean, model.target_mean)
    torch.testing.assert_close(again.target_scale, model.target_scale)
    with pytest.raises(InvalidInputError, match="2 finite targets"):
        model.set_target_statistics(targets[:1])


def test_condition_statistics_standardise_the_lst_before_memory_and_fusion():
    # LST that are a large shared pattern plus a small per-frame part: with the statistics
    # set, memory, context, loss and samples are what the same weights give on the
    # standardised part directly.
    model = make()
    plain = make(seed=1)
    plain.load_state_dict(model.state_dict())
    pattern, spread = 4.0 * randn(N, D, seed=3), 0.02 + 0.1 * randn(N, D, seed=4).abs()
    z = randn(300, N, D, seed=5).double()
    z = ((z - z.mean(0)) / z.std(0, correction=0)).float()  # exactly standard per element
    lst = pattern + spread * z
    model.set_condition_statistics(lst)
    torch.testing.assert_close(model.lst_std, spread, atol=1e-5, rtol=1e-4)
    m_a, ctx_a = model.step(lst[:2])
    m_b, ctx_b = plain.step(z[:2])
    for a, b in ((m_a, m_b), (ctx_a.lst, ctx_b.lst), (ctx_a.readout, ctx_b.readout)):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    m_a, _ = model.step(lst[2:4], m_a)
    m_b, _ = plain.step(z[2:4], m_b)
    torch.testing.assert_close(m_a, m_b, atol=1e-4, rtol=1e-4)
    noise = randn(2, M, D, seed=6)
    torch.testing.assert_close(
        model.sample(ctx_a, 3, noise=noise),
        plain.sample(ctx_b, 3, noise=noise),
        atol=1e-4,
        rtol=1e-4,
    )
    again = make(seed=2)
    again.load_state_dict(model.state_dict())
    torch.testing.assert_close(again.lst_mean, model.lst_mean)
    with pytest.raises(ShapeError, match="lst"):
        model.set_condition_statistics(randn(5, N + 1, D))
    with pytest.raises(InvalidInputError, match=">= 2 finite samples"):
        model.set_condition_statistics(lst[:1])
