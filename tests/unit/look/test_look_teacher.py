"""The teacher A_phi: eq. 12 blocks, eq. 2 loss, EMA rule, view curriculum, collapse check."""

from __future__ import annotations

import itertools

import pytest
import torch

from lifd.config import preset
from lifd.errors import ShapeError
from lifd.look.teacher import (
    SceneAggregator,
    Teacher,
    collapse_metrics,
    cosine_distance,
    curriculum_level,
    ema_beta,
    patch_position_code,
    sample_subsets,
)

CFG = preset("tiny").teacher
D = preset("tiny").d


def views(b=3, v=7, n=5, seed=0):
    return torch.randn(b, v, n, D, generator=torch.Generator().manual_seed(seed))


def test_aggregator_output_has_fixed_size_whatever_the_subset():
    agg = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads)
    for k in (1, 3, 7):
        assert agg(views()[:, :k]).shape == (3, CFG.num_queries, D)
    with pytest.raises(ShapeError, match=r"\(B, K, N, d\)"):
        agg(torch.randn(3, 5, D))


def test_anchor_and_support_views_are_told_apart():
    agg = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads)
    with torch.no_grad():
        agg.view_type.normal_()
        x = views()[:, :2]
        swapped = x.flip(1)  # same tokens, other view is now the anchor
        assert not torch.allclose(agg(x), agg(swapped), atol=1e-5)


def test_cosine_distance_matches_definition():
    p, z = torch.randn(2, 4, 8), torch.randn(2, 4, 8)
    expected = (
        sum(
            1 - torch.dot(p[b, m], z[b, m]) / (p[b, m].norm() * z[b, m].norm())
            for b in range(2)
            for m in range(4)
        )
        / 8
    )
    torch.testing.assert_close(cosine_distance(p, z), expected)
    assert float(cosine_distance(p, 3 * p)) == pytest.approx(0.0, abs=1e-6)


def test_ema_update_rule_is_exact():
    teacher = Teacher(CFG, D)
    with torch.no_grad():
        for p in teacher.online.parameters():
            p.add_(torch.randn_like(p))
    old = [p.clone() for p in teacher.target.parameters()]
    teacher.update_target(0.9)
    for before, tgt, src in zip(
        old, teacher.target.parameters(), teacher.online.parameters(), strict=True
    ):
        torch.testing.assert_close(tgt, 0.9 * before + 0.1 * src)


def test_beta_schedule_rises_from_start_to_end():
    betas = [ema_beta(s, 100, 0.99, 0.999) for s in range(0, 101, 10)]
    assert betas[0] == pytest.approx(0.99)
    assert betas[-1] == pytest.approx(0.999)
    assert all(a <= b for a, b in itertools.pairwise(betas))


def test_curriculum_grows_from_two_to_all_views():
    levels = [curriculum_level(s, 1000, 7) for s in range(0, 1001, 50)]
    assert levels[0] == 2
    assert levels[-1] == 7
    assert all(a <= b for a, b in itertools.pairwise(levels))
    assert set(levels) == set(range(2, 8))


def test_subsets_contain_the_anchor_and_k_distinct_views():
    gen = torch.Generator().manual_seed(0)
    for k in range(1, 8):
        a, b = sample_subsets(7, k, gen)
        for s in (a, b):
            assert s[0] == 0
            assert len(s) == len(set(s)) == k
            assert all(1 <= i < 7 for i in s[1:])
    again = sample_subsets(7, 4, torch.Generator().manual_seed(5))
    assert again == sample_subsets(7, 4, torch.Generator().manual_seed(5))
    with pytest.raises(ValueError, match="subset size"):
        sample_subsets(7, 8)


def test_gradients_reach_online_and_predictor_never_the_target():
    teacher = Teacher(CFG, D)
    loss = teacher.distillation_loss(views(), [0, 1, 2], [0, 3, 4])
    loss.backward()
    assert all(p.grad is not None for p in teacher.online.parameters())
    assert all(p.grad is not None for p in teacher.predictor.parameters())
    assert all(p.grad is None and not p.requires_grad for p in teacher.target.parameters())


def test_half_blind_teacher_sees_only_the_anchor():
    teacher = Teacher(CFG, D, half_blind=True)
    x = views()
    y = x.clone()
    y[:, 1:] = torch.randn_like(y[:, 1:])
    torch.testing.assert_close(teacher.targets(x), teacher.targets(y))
    torch.testing.assert_close(
        teacher.distillation_loss(x, [0, 1], [0, 2]), teacher.distillation_loss(y, [0, 5], [0, 6])
    )
    full = Teacher(CFG, D)
    assert not torch.allclose(full.targets(x), full.targets(y))


def test_collapse_metrics_tell_collapsed_from_spread_tokens():
    collapsed = collapse_metrics(torch.ones(8, 4, 16))
    assert collapsed["scene_std"] == pytest.approx(0.0, abs=1e-6)
    assert collapsed["effective_rank"] == pytest.approx(1.0, abs=1e-3)
    spread = collapse_metrics(torch.randn(8, 4, 16))
    assert spread["scene_std"] > 0.15
    assert spread["effective_rank"] > 8


def test_distillation_improves_agreement_without_collapse():
    # Scenes are latent token sets; each view sees its scene through view-specific noise.
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    teacher = Teacher(CFG, D)
    opt = torch.optim.AdamW(
        [*teacher.online.parameters(), *teacher.predictor.parameters()], lr=1e-3
    )

    def batch(seed):
        g = torch.Generator().manual_seed(seed)
        scene = torch.randn(8, 1, 4, D, generator=g)
        return scene + 0.3 * torch.randn(8, 7, 4, D, generator=g)

    held = batch(10_000)
    a, b = sample_subsets(7, 3, gen)
    with torch.no_grad():
        before = float(teacher.distillation_loss(held, a, b))
    for step in range(40):
        sa, sb = sample_subsets(7, curriculum_level(step, 40, 7), gen)
        loss = teacher.distillation_loss(batch(step), sa, sb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        teacher.update_target(ema_beta(step, 40, CFG.ema_beta_start, CFG.ema_beta_end))
    with torch.no_grad():
        after = float(teacher.distillation_loss(held, a, b))
        metrics = collapse_metrics(teacher.targets(held))
    assert after < 0.5 * before
    assert metrics["scene_std"] > 0.02
    assert metrics["effective_rank"] > 4


def test_patch_position_code_tells_every_patch_apart():
    code = patch_position_code(64, D)  # an 8 x 8 grid
    assert code.shape == (64, D)
    assert float(code.abs().max()) <= 1.0
    distances = torch.cdist(code, code) + torch.eye(64) * 1e3
    assert float(distances.min()) > 0.1  # no two patches share a code
    line = patch_position_code(5, D)  # not a square: one row
    assert line.shape == (5, D)
    assert float((torch.cdist(line, line) + torch.eye(5) * 1e3).min()) > 0.1


def test_key_position_code_makes_the_aggregator_see_where_tokens_are():
    x = torch.randn(2, 2, 64, D, generator=torch.Generator().manual_seed(3))
    moved = x.roll(5, dims=2)  # the same tokens at other patch positions
    blind = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads, 0.0)
    torch.testing.assert_close(blind(x), blind(moved), atol=1e-5, rtol=1e-5)
    seeing = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads, 10.0)
    seeing.load_state_dict(blind.state_dict())
    assert not torch.allclose(seeing(x), seeing(moved), atol=1e-3)


def test_key_position_code_reaches_the_keys_only():
    # Every token the same: whatever the attention weights, each value is the same vector, so
    # a code that stays out of the values cannot change the output.
    same = torch.randn(D).expand(2, 3, 64, D)
    blind = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads, 0.0)
    seeing = SceneAggregator(D, CFG.num_queries, CFG.depth, CFG.num_heads, 10.0)
    seeing.load_state_dict(blind.state_dict())
    torch.testing.assert_close(seeing(same), blind(same), atol=1e-5, rtol=1e-5)
