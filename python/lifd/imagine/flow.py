"""Rectified flow toward the teacher's scene tokens: loss, guidance and Euler sampling (eq. 6, 15).

Shapes: B batch, M scene tokens, d width, J Euler steps.

::

    X(u)     = (1 - u) X_0 + u X_1,        X_0 ~ N(0, I) noise, X_1 = S*_t
    L_RF     = E || v_theta(X(u), u, C_t(u)) - (X_1 - X_0) ||^2
    v_cfg    = v_cond + w (v_cond - v_uncond)
    X_{j+1}  = X_j + (1 / J) v_cfg(X_j, u_j),   u_j = j / J,  j = 0 .. J - 1

Our readings:

- The loss is the mean squared error over every element (eq. 6's squared Frobenius norm divided
  by M d, averaged over the batch): the same minimiser, a scale that does not grow with M and d.
- ``u`` is drawn per sample, uniform on [0, 1] (docs/design.md §2) or logit-normal, ``sigmoid(n)``
  with ``n ~ N(0, 1)`` (``imagine.u_sampling``).
- Euler integration uses the left end of each interval: J evaluations at ``0, 1/J, ...,
  (J-1)/J``, never at u = 1. The state is summed in float64 (the field runs in the model's
  dtype), so the integrator adds no drift of its own over J steps.
- The FiLM-only ablation (paper Table II) has no flow: :class:`FilmReadout` decodes the fused
  condition at the fixed progress :data:`FILM_ONLY_U` into M tokens by running learned queries
  through a DiT of the same size as the flow's (so the ablation changes the generative
  mechanism, not the capacity), trained with MSE to ``S*_t``. Condition dropout and guidance do
  not apply to it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lifd.errors import InvalidInputError, ShapeError
from lifd.imagine.dit import DiT

__all__ = [
    "FILM_ONLY_U",
    "FilmReadout",
    "Velocity",
    "cfg_combine",
    "dropout_mask",
    "euler_grid",
    "euler_integrate",
    "interpolate",
    "rf_loss",
    "sample_flow_time",
    "target_velocity",
]

FILM_ONLY_U = 1.0
"""Flow progress at which the FiLM-only ablation evaluates ``C_t(u)`` (ours): the end of the
flow, where the completed tokens are read; alpha there is ``alpha_max``."""

Velocity = Callable[[Tensor, int, float], Tensor]
"""A velocity field for :func:`euler_integrate`: ``(X_j (B, M, d), j, u_j) -> (B, M, d)``."""


def sample_flow_time(
    batch: int,
    mode: str = "uniform",
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Draw the flow progress of each training sample.

    Args:
        batch: B.
        mode: ``"uniform"`` (U[0, 1]) or ``"logit_normal"`` (``sigmoid(N(0, 1))``).
        generator: randomness source (on ``device``).
        device: where the result lives.

    Returns:
        (B,) float32 in [0, 1] (logit-normal: in (0, 1)).
    """
    if mode == "uniform":
        return torch.rand(batch, generator=generator, device=device)
    if mode == "logit_normal":
        return torch.sigmoid(torch.randn(batch, generator=generator, device=device))
    raise InvalidInputError(f"u sampling mode must be 'uniform' or 'logit_normal', got {mode!r}")


def interpolate(x0: Tensor, x1: Tensor, u: Tensor) -> Tensor:
    """``X(u) = (1 - u) X_0 + u X_1`` per sample.

    Args:
        x0: (B, M, d) noise.
        x1: (B, M, d) targets.
        u: (B,) flow progress.

    Returns:
        (B, M, d).
    """
    if x0.shape != x1.shape:
        raise ShapeError(f"x0 {tuple(x0.shape)} and x1 {tuple(x1.shape)} must have one shape")
    if u.ndim != 1 or u.shape[0] != x0.shape[0]:
        raise ShapeError(f"u must be (B={x0.shape[0]},), got {tuple(u.shape)}")
    w = u.to(x0.dtype)[:, None, None]
    return torch.lerp(x0, x1, w)


def target_velocity(x0: Tensor, x1: Tensor) -> Tensor:
    """The rectified-flow regression target ``X_1 - X_0``, (B, M, d)."""
    return x1 - x0


def rf_loss(velocity: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
    """Eq. 6: mean squared error between the predicted and the straight-line velocity.

    Args:
        velocity: (B, M, d) ``v_theta(X(u), u, C_t(u))``.
        x0: (B, M, d) the noise the sample started from.
        x1: (B, M, d) the targets ``S*_t``.

    Returns:
        () scalar.
    """
    return F.mse_loss(velocity, target_velocity(x0, x1))


def cfg_combine(v_cond: Tensor, v_uncond: Tensor, weight: float) -> Tensor:
    """Classifier-free guidance (eq. 15): ``v_cond + w (v_cond - v_uncond)``.

    Args:
        v_cond: (B, M, d) conditional field.
        v_uncond: (B, M, d) unconditional (null-condition) field at the same X and u.
        weight: guidance weight w >= 0; 0 returns ``v_cond``.

    Returns:
        (B, M, d).
    """
    if weight == 0.0:
        return v_cond
    return torch.lerp(v_uncond, v_cond, 1.0 + weight)


def dropout_mask(
    batch: int,
    p: float,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Which samples lose their condition: independent Bernoulli(p) draws.

    Args:
        batch: B.
        p: dropout probability in [0, 1).
        generator: randomness source (on ``device``).
        device: where the result lives.

    Returns:
        (B,) bool, True where the condition is replaced by the null condition.
    """
    if not 0.0 <= p < 1.0:
        raise InvalidInputError(f"condition dropout p must be in [0, 1), got {p}")
    return torch.rand(batch, generator=generator, device=device) < p


def euler_grid(steps: int) -> Tensor:
    """The J left endpoints ``u_j = j / J``, (J,) float64 (cast to the model's dtype to use)."""
    if steps < 1:
        raise InvalidInputError(f"Euler steps must be >= 1, got {steps}")
    return torch.arange(steps, dtype=torch.float64) / steps


def euler_integrate(field: Velocity, x0: Tensor, steps: int) -> Tensor:
    """Integrate ``dX/du = field(X, u)`` from u = 0 to u = 1 with J explicit Euler steps.

    The state is accumulated in float64 and handed to the field in ``x0``'s dtype: J rounded
    additions in float32 (or bf16) would drift by many ulps, float64 keeps the integrator itself
    exact to the output dtype's rounding.

    Args:
        field: ``(X_j, j, u_j) -> velocity`` (shapes as ``x0``), with ``u_j = j / J``.
        x0: (B, M, d) start (the noise).
        steps: J >= 1.

    Returns:
        (B, M, d) ``X_J`` in ``x0``'s dtype. For a field that is constant in X and u (such as
        ``X_1 - X_0``) or the exact straight-line field ``(X_1 - X) / (1 - u)``, this is
        ``X_1`` up to rounding.
    """
    if steps < 1:
        raise InvalidInputError(f"Euler steps must be >= 1, got {steps}")
    h = 1.0 / steps
    state = x0.to(torch.float64)
    x = x0
    for j in range(steps):
        state = state.add(field(x, j, j / steps).to(torch.float64), alpha=h)
        x = state.to(x0.dtype)
    return x


class FilmReadout(nn.Module):
    """FiLM-only ablation: a deterministic map from the fused condition to M scene tokens.

    M learned queries go through a :class:`~lifd.imagine.dit.DiT` (AdaLN at the fixed
    ``FILM_ONLY_U``, AGCA to the condition); its output is the token estimate.

    Args:
        transformer: the DiT that decodes (same size as the flow's field).
    """

    def __init__(self, transformer: DiT) -> None:
        super().__init__()
        self.transformer = transformer
        self.queries = nn.Parameter(torch.randn(transformer.num_tokens, transformer.dim) * 0.02)

    def forward(self, temb: Tensor, cond: Tensor) -> Tensor:
        """Read the condition out.

        Args:
            temb: (1, time_dim) time features of ``FILM_ONLY_U``.
            cond: (B, N, d) condition ``C_t(FILM_ONLY_U)``.

        Returns:
            (B, M, d) token estimate.
        """
        queries = self.queries.expand(cond.shape[0], -1, -1)
        out: Tensor = self.transformer(queries, temb, cond)
        return out
