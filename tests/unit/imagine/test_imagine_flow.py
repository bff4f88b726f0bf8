"""Imagine flow: interpolation and RF loss (eq. 6), CFG (eq. 15), Euler integration, u sampling."""

from __future__ import annotations

import pytest
import torch

from lifd.errors import InvalidInputError, ShapeError
from lifd.imagine.flow import (
    cfg_combine,
    dropout_mask,
    euler_grid,
    euler_integrate,
    interpolate,
    rf_loss,
    sample_flow_time,
    target_velocity,
)


def randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def test_interpolation_and_target_velocity():
    x0, x1 = randn(3, 4, 8), randn(3, 4, 8, seed=1)
    u = torch.tensor([0.0, 0.25, 1.0])
    xu = interpolate(x0, x1, u)
    torch.testing.assert_close(xu[0], x0[0])
    torch.testing.assert_close(xu[1], 0.75 * x0[1] + 0.25 * x1[1])
    torch.testing.assert_close(xu[2], x1[2])
    torch.testing.assert_close(target_velocity(x0, x1), x1 - x0)
    with pytest.raises(ShapeError, match="u"):
        interpolate(x0, x1, torch.rand(2))


def test_rf_loss_is_the_mse_to_the_straight_line_velocity():
    x0, x1, v = randn(2, 4, 8), randn(2, 4, 8, seed=1), randn(2, 4, 8, seed=2)
    assert float(rf_loss(x1 - x0, x0, x1)) == 0.0
    torch.testing.assert_close(rf_loss(v, x0, x1), ((v - (x1 - x0)) ** 2).mean())


def test_cfg_formula():
    vc, vu = randn(2, 4, 8), randn(2, 4, 8, seed=1)
    for w in (0.0, 1.0, 1.5, 4.0):
        torch.testing.assert_close(cfg_combine(vc, vu, w), vc + w * (vc - vu), atol=1e-5, rtol=1e-5)
    assert cfg_combine(vc, vu, 0.0) is vc


@pytest.mark.parametrize("steps", [1, 7, 50])
def test_euler_reaches_the_target_of_a_constant_field(steps):
    x0, x1 = randn(2, 4, 8), randn(2, 4, 8, seed=1)
    seen = []

    def field(x, j, u):
        seen.append((j, u))
        return x1 - x0

    out = euler_integrate(field, x0, steps)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, x1, atol=1e-6, rtol=0)
    assert [j for j, _ in seen] == list(range(steps))
    assert seen[0][1] == 0.0
    assert seen[-1][1] == (steps - 1) / steps


@pytest.mark.parametrize("steps", [1, 5, 35])
def test_euler_follows_the_exact_straight_line_field(steps):
    # dX/du = (X_1 - X) / (1 - u) moves X straight to X_1; Euler on the grid j / J is exact.
    x0, x1 = randn(2, 4, 8).double(), randn(2, 4, 8, seed=1).double()
    out = euler_integrate(lambda x, j, u: (x1 - x) / (1 - u), x0, steps)
    torch.testing.assert_close(out, x1, atol=1e-12, rtol=0)


def test_euler_grid():
    torch.testing.assert_close(euler_grid(4), torch.tensor([0.0, 0.25, 0.5, 0.75]).double())
    assert euler_grid(35)[1].item() == 1 / 35
    with pytest.raises(InvalidInputError):
        euler_grid(0)


def test_flow_time_sampling():
    g = torch.Generator().manual_seed(0)
    u = sample_flow_time(4000, "uniform", generator=g)
    assert u.shape == (4000,)
    assert float(u.min()) >= 0
    assert float(u.max()) <= 1
    assert abs(float(u.mean()) - 0.5) < 0.03
    ln = sample_flow_time(4000, "logit_normal", generator=g)
    assert float(ln.min()) > 0
    assert float(ln.max()) < 1
    # Logit-normal concentrates mass in the middle.
    middle_ln = float(((ln - 0.5).abs() < 0.25).float().mean())
    assert middle_ln > float(((u - 0.5).abs() < 0.25).float().mean())
    a = sample_flow_time(5, generator=torch.Generator().manual_seed(3))
    b = sample_flow_time(5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(InvalidInputError, match="mode"):
        sample_flow_time(3, "beta")


def test_dropout_mask():
    g = torch.Generator().manual_seed(0)
    mask = dropout_mask(5000, 0.1, generator=g)
    assert mask.dtype == torch.bool
    assert abs(float(mask.float().mean()) - 0.1) < 0.02
    assert not dropout_mask(100, 0.0, generator=g).any()
    with pytest.raises(InvalidInputError):
        dropout_mask(3, 1.0)
