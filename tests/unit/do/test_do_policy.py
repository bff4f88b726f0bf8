"""Do: the policy head pi_psi (eq. 7) and the policy loss (eq. 8)."""

from __future__ import annotations

import pytest
import torch

from lifd.config import preset
from lifd.do.policy import (
    PolicyHead,
    chunk_loss,
    gripper_classes,
    make_policy_head,
    policy_loss,
)
from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError

CFG = preset("tiny")
P, L, A = CFG.policy.proprio_dim, CFG.policy.language_dim, CFG.policy.action_dim
F = CFG.focus.num_slots * CFG.d


def inputs(*lead, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(*lead, F, generator=g), torch.randn(*lead, P, generator=g),
            torch.randn(*lead, L, generator=g))  # fmt: skip


def test_head_maps_steps_and_windows_to_actions_with_gradients():
    head = make_policy_head(CFG)
    assert head.input_dim == F + P + L
    assert head(*inputs(4)).shape == (4, A)
    feats, proprio, lang = inputs(2, 5)
    feats.requires_grad_(True)
    actions = head(feats, proprio, lang)
    assert actions.shape == (2, 5, A)
    actions.sum().backward()
    assert feats.grad is not None
    assert all(p.grad is not None for p in head.parameters())
    # Window rows are independent steps: the window equals its steps one by one.
    torch.testing.assert_close(actions[1, 3], head(feats[1, 3], proprio[1, 3], lang[1, 3]))


def test_head_has_the_configured_hidden_layers():
    head = PolicyHead(CFG.policy, F)
    linears = [m for m in head.mlp if isinstance(m, torch.nn.Linear)]
    widths = [(m.in_features, m.out_features) for m in linears]
    h1, h2 = CFG.policy.hidden_sizes
    assert widths == [(F + P + L, h1), (h1, h2), (h2, CFG.policy.chunk * A)]


def test_head_rejects_wrong_widths_and_mismatched_leading_dims():
    head = make_policy_head(CFG)
    feats, proprio, lang = inputs(3)
    with pytest.raises(ShapeError, match="features"):
        head(feats[:, :-1], proprio, lang)
    with pytest.raises(ShapeError, match="proprio"):
        head(feats, proprio[:, :-1], lang)
    with pytest.raises(ShapeError, match="language"):
        head(feats, proprio, lang[:2])
    with pytest.raises(ShapeError, match="language"):
        head(feats[:, None].expand(3, 4, F), proprio[:, None].expand(3, 4, P), lang)
    with pytest.raises(InvalidInputError, match="feature_dim"):
        PolicyHead(CFG.policy, 0)


def eq8_by_hand(pred, target, lambda_tv):
    b, t, a = pred.shape
    l1 = sum(
        sum(abs(float(pred[i, s, j] - target[i, s, j])) for j in range(a))
        for i in range(b)
        for s in range(t)
    ) / (b * t)
    tv = sum(
        sum(float(pred[i, s, j] - pred[i, s - 1, j]) ** 2 for j in range(a))
        for i in range(b)
        for s in range(1, t)
    ) / (b * (t - 1))
    return l1 + lambda_tv * tv, l1, tv


def test_loss_equals_eq_8_computed_by_hand():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 4, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    loss = policy_loss(pred, target, lambda_tv=0.3)
    total, l1, tv = eq8_by_hand(pred, target, 0.3)
    assert loss.l1.item() == pytest.approx(l1, rel=1e-6)
    assert loss.smoothness.item() == pytest.approx(tv, rel=1e-6)
    assert loss.total.item() == pytest.approx(total, rel=1e-6)


def test_l1_term_sums_over_action_components():
    pred, target = torch.zeros(1, 1, 3), torch.tensor([[[1.0, -2.0, 3.0]]])
    assert policy_loss(pred, target, lambda_tv=0.0).l1.item() == pytest.approx(6.0)


def test_smoothness_term_uses_predicted_actions_only():
    pred = torch.tensor([[[0.0, 0.0], [1.0, 2.0], [1.0, 2.0]]])  # steps: +(1, 2), then 0
    target = torch.randn(1, 3, 2)
    loss = policy_loss(pred, target, lambda_tv=1.0)
    assert loss.smoothness.item() == pytest.approx((1.0 + 4.0 + 0.0) / 2)
    again = policy_loss(pred, target * 10.0, lambda_tv=1.0)
    torch.testing.assert_close(again.smoothness, loss.smoothness)


def test_lambda_zero_is_l1_alone_and_the_tv_gradient_flows():
    pred = torch.randn(3, 5, A, requires_grad=True)
    target = torch.randn(3, 5, A)
    loss = policy_loss(pred, target, lambda_tv=0.0)
    torch.testing.assert_close(loss.total, loss.l1)
    torch.testing.assert_close(loss.l1, (pred - target).abs().sum(-1).mean())
    smooth_only = policy_loss(pred, pred.detach(), lambda_tv=1.0)
    smooth_only.total.backward()
    assert pred.grad is not None
    assert pred.grad.abs().sum() > 0


def test_single_step_windows_have_no_smoothness_term():
    loss = policy_loss(torch.randn(4, 1, A), torch.randn(4, 1, A), lambda_tv=5.0)
    assert loss.smoothness.item() == 0.0
    torch.testing.assert_close(loss.total, loss.l1)


def test_valid_mask_drops_padded_steps_and_their_pairs():
    g = torch.Generator().manual_seed(1)
    pred, target = torch.randn(2, 4, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    valid = torch.tensor([[False, True, True, True], [True, True, True, True]])
    loss = policy_loss(pred, target, lambda_tv=0.5, valid=valid)
    # Window 0 padded at its start: its three real steps and two real pairs count.
    _, l1_0, tv_0 = eq8_by_hand(pred[:1, 1:], target[:1, 1:], 0.5)
    _, l1_1, tv_1 = eq8_by_hand(pred[1:], target[1:], 0.5)
    assert loss.l1.item() == pytest.approx((3 * l1_0 + 4 * l1_1) / 7, rel=1e-6)
    assert loss.smoothness.item() == pytest.approx((2 * tv_0 + 3 * tv_1) / 5, rel=1e-6)
    nothing = policy_loss(pred, target, lambda_tv=0.5, valid=torch.zeros(2, 4, dtype=torch.bool))
    assert nothing.total.item() == 0.0


def test_loss_rejects_bad_inputs():
    pred = torch.randn(2, 3, A)
    with pytest.raises(ShapeError, match=r"\(B, T, H\)"):
        policy_loss(pred[0], pred[0], lambda_tv=0.0)
    with pytest.raises(ShapeError, match="empty"):
        policy_loss(pred[:, :0], pred[:, :0], lambda_tv=0.0)
    with pytest.raises(ShapeError, match="target"):
        policy_loss(pred, pred[:, :2], lambda_tv=0.0)
    with pytest.raises(ShapeError, match="valid"):
        policy_loss(pred, pred, lambda_tv=0.0, valid=torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(InvalidDtypeError, match="bool"):
        policy_loss(pred, pred, lambda_tv=0.0, valid=torch.ones(2, 3))
    with pytest.raises(InvalidInputError, match="lambda_tv"):
        policy_loss(pred, pred, lambda_tv=-0.1)
    with pytest.raises(InvalidInputError, match="lambda_tv"):
        policy_loss(pred, pred, lambda_tv=float("nan"))


LEVELS = (0.0, 0.647, 0.765)


def level_head():
    from dataclasses import replace

    return PolicyHead(replace(CFG.policy, gripper_levels=LEVELS), F)


def test_level_head_scores_each_gripper_level_and_acts_with_the_best():
    head = level_head()
    out = head(*inputs(2, 5))
    assert out.shape == (2, 5, A - 1 + len(LEVELS))
    mean, std = torch.linspace(-1, 1, A), torch.linspace(0.5, 2.0, A)
    actions = head.actions(out, mean, std)
    assert actions.shape == (2, 5, A)
    torch.testing.assert_close(actions[..., :-1], out[..., : A - 1])
    # Denormalised, the gripper component is exactly the best-scored level.
    best = torch.tensor(LEVELS)[out[..., A - 1 :].argmax(-1)]
    torch.testing.assert_close(actions[..., -1] * std[-1] + mean[-1], best)
    # Without levels the raw output is the action.
    plain = make_policy_head(CFG)
    raw = plain(*inputs(3))
    assert plain.actions(raw, mean, std) is raw


def test_gripper_classes_pick_the_nearest_level():
    acts = torch.zeros(2, 3, A)
    acts[..., -1] = torch.tensor([[0.0, 0.6, 0.7], [0.8, 0.3, 0.33]])
    got = gripper_classes(acts, torch.tensor(LEVELS))
    assert got.tolist() == [[0, 1, 1], [2, 0, 1]]


def test_loss_with_levels_is_l1_on_the_continuous_part_plus_cross_entropy():
    g = torch.Generator().manual_seed(3)
    k = len(LEVELS)
    pred = torch.randn(2, 4, A - 1 + k, generator=g)
    target = torch.randn(2, 4, A, generator=g)
    classes = torch.tensor([[0, 1, 2, 1], [2, 2, 0, 1]])
    loss = policy_loss(pred, target, lambda_tv=0.5, gripper=classes)
    cont = pred[..., : A - 1]
    l1 = (cont - target[..., : A - 1]).abs().sum(-1).mean()
    tv = (cont[:, 1:] - cont[:, :-1]).square().sum(-1).mean()
    ce = torch.nn.functional.cross_entropy(pred[..., A - 1 :].reshape(-1, k), classes.reshape(-1))
    torch.testing.assert_close(loss.l1, l1)
    torch.testing.assert_close(loss.smoothness, tv)
    torch.testing.assert_close(loss.gripper, ce)
    torch.testing.assert_close(loss.total, l1 + ce + 0.5 * tv)
    # A confident right score costs nearly nothing; a confident wrong one a lot.
    sure = pred.clone()
    sure[..., A - 1 :] = -20.0
    sure[..., A - 1 :].scatter_(-1, classes.unsqueeze(-1), 20.0)
    assert policy_loss(sure, target, lambda_tv=0.0, gripper=classes).gripper.item() < 1e-6
    wrong = policy_loss(sure, target, lambda_tv=0.0, gripper=(classes + 1) % k).gripper.item()
    assert wrong > 30.0
    # The gripper term follows the valid mask like the L1 term.
    valid = torch.tensor([[True, True, False, False], [True, False, False, False]])
    masked = policy_loss(pred, target, lambda_tv=0.0, valid=valid, gripper=classes)
    steps = torch.nn.functional.cross_entropy(
        pred[..., A - 1 :].reshape(-1, k), classes.reshape(-1), reduction="none"
    ).view(2, 4)
    torch.testing.assert_close(masked.gripper, steps[valid].mean())


def test_loss_with_levels_rejects_bad_indices():
    pred = torch.randn(2, 3, A - 1 + len(LEVELS))
    target = torch.randn(2, 3, A)
    with pytest.raises(InvalidInputError, match="gripper indices"):
        policy_loss(pred, target, lambda_tv=0.0, gripper=torch.full((2, 3), 3))
    with pytest.raises(InvalidDtypeError, match="int64"):
        policy_loss(pred, target, lambda_tv=0.0, gripper=torch.zeros(2, 3))
    with pytest.raises(ShapeError, match="gripper"):
        policy_loss(pred, target, lambda_tv=0.0, gripper=torch.zeros(2, 2, dtype=torch.int64))
    with pytest.raises(ShapeError, match="target"):
        policy_loss(pred, target, lambda_tv=0.0)  # scores but no level indices


def chunk_head(chunk, levels=()):
    from dataclasses import replace

    return PolicyHead(replace(CFG.policy, chunk=chunk, gripper_levels=levels), F)


def test_chunk_head_predicts_c_actions_and_forward_is_the_first():
    head = chunk_head(4, LEVELS)
    h = A - 1 + len(LEVELS)
    assert head.mlp[-1].out_features == 4 * h
    x = inputs(2, 5)
    out = head.chunk(*x)
    assert out.shape == (2, 5, 4, h)
    torch.testing.assert_close(head(*x), out[:, :, 0])
    assert head.actions(out, torch.zeros(A), torch.ones(A)).shape == (2, 5, 4, A)
    assert chunk_head(1).chunk(*x).shape == (2, 5, 1, A)


def test_chunk_loss_covers_every_demonstrated_position_and_smooths_first_actions():
    g = torch.Generator().manual_seed(5)
    k = len(LEVELS)
    pred = torch.randn(2, 4, 3, A - 1 + k, generator=g)
    target = torch.randn(2, 4, 3, A, generator=g)
    classes = torch.randint(0, k, (2, 4, 3), generator=g)
    valid = torch.ones(2, 4, 3, dtype=torch.bool)
    valid[0, 3, 1:] = False  # the episode ends at step 3 of window 0
    valid[0, 2, 2] = False
    valid[1, 0] = False  # a padded step
    loss = chunk_loss(pred, target, lambda_tv=0.5, valid=valid, gripper=classes)
    cont = pred[..., : A - 1]
    l1 = (cont - target[..., : A - 1]).abs().sum(-1)[valid].mean()
    ce = (
        torch.nn.functional.cross_entropy(
            pred[..., A - 1 :].reshape(-1, k), classes.reshape(-1), reduction="none"
        )
        .view(2, 4, 3)[valid]
        .mean()
    )
    first = cont[:, :, 0]
    pairs = valid[:, 1:, 0] & valid[:, :-1, 0]
    tv = (first[:, 1:] - first[:, :-1]).square().sum(-1)[pairs].mean()
    torch.testing.assert_close(loss.l1, l1)
    torch.testing.assert_close(loss.gripper, ce)
    torch.testing.assert_close(loss.smoothness, tv)
    torch.testing.assert_close(loss.total, l1 + ce + 0.5 * tv)
    # One position per step is eq. 8 itself.
    plain_pred = torch.randn(2, 4, 1, A, generator=g)
    plain = chunk_loss(plain_pred, target[:, :, :1], lambda_tv=0.5, valid=valid[:, :, :1])
    ref = policy_loss(plain_pred[:, :, 0], target[:, :, 0], lambda_tv=0.5, valid=valid[:, :, 0])
    torch.testing.assert_close(plain.total, ref.total)
    with pytest.raises(ShapeError, match="valid"):
        chunk_loss(pred, target, lambda_tv=0.0, valid=valid[:, :, :2], gripper=classes)
    with pytest.raises(ShapeError, match="predicted"):
        chunk_loss(pred[:, :, 0], target[:, :, 0], lambda_tv=0.0, valid=valid[:, :, 0])
