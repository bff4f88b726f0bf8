"""Do: the policy head ``A_t = pi_psi([vec(Z_t); P_t; e_L])`` and its loss (paper eq. 7-8).

Shapes: B windows (or samples), T steps per window, F = K_s·d Focus features, P proprioception
width, L language width, A action width.

Our readings, where the paper leaves room:

- ``pi_psi`` is a plain MLP: ``Linear -> GELU`` per entry of ``policy.hidden_sizes``, then a
  linear layer to the action. The three inputs are concatenated as they come, in the order of
  eq. 7; normalising proprioception (and actions) with dataset statistics is the data
  pipeline's job, not the head's.
- Eq. 8 norms are the vector norms of the equation: ``||.||_1`` *sums* the absolute errors over
  the action components (it is not ``F.l1_loss``'s mean over them) and ``||.||_2^2`` sums the
  squared components of ``A_t - A_{t-1}``. ``E_t`` is the mean over every (window, step) pair
  for the first term and over every consecutive pair ``(t-1, t)`` of the *predicted* actions
  for the second (so a window of T steps has T - 1 such pairs; with T = 1 the term is 0).
- Windows from :class:`lifd.data.dataset.WindowDataset` carry a ``valid`` (B, T) mask; padded
  steps are left out of the first mean, and a pair counts in the second only when both of its
  steps are valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lifd.config import LifdConfig, PolicyConfig
from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError

__all__ = ["PolicyHead", "PolicyLoss", "make_policy_head", "policy_loss"]


class PolicyHead(nn.Module):
    """``pi_psi``: an MLP from ``[vec(Z_t); P_t; e_L]`` to an action (eq. 7).

    Args:
        config: hidden sizes and the proprioception, language and action widths.
        feature_dim: F, the width of the Focus features (``K_s * d``).
    """

    def __init__(self, config: PolicyConfig, feature_dim: int) -> None:
        super().__init__()
        if feature_dim <= 0:
            raise InvalidInputError(f"feature_dim must be > 0, got {feature_dim}")
        self.config = config
        self.feature_dim = feature_dim
        self.input_dim = feature_dim + config.proprio_dim + config.language_dim
        layers: list[nn.Module] = []
        width = self.input_dim
        for hidden in config.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        layers.append(nn.Linear(width, config.action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, features: Tensor, proprio: Tensor, language: Tensor) -> Tensor:
        """Predict actions.

        The three inputs share their leading dimensions (``(B,)`` for single steps, ``(B, T)``
        for windows); expand a per-episode ``e_L`` over T before calling.

        Args:
            features: (..., F) ``vec(Z_t)`` (``FocusOutput.features``).
            proprio: (..., P) proprioception ``P_t``.
            language: (..., L) instruction embedding ``e_L``.

        Returns:
            (..., A) predicted actions ``Â_t``.

        Raises:
            ShapeError: a last dimension differs from the configured width, or the leading
                dimensions differ between the inputs.
        """
        cfg = self.config
        lead = features.shape[:-1]
        for name, x, width in (
            ("features", features, self.feature_dim),
            ("proprio", proprio, cfg.proprio_dim),
            ("language", language, cfg.language_dim),
        ):
            if x.ndim == 0 or x.shape[-1] != width or x.shape[:-1] != lead:
                raise ShapeError(
                    f"{name} must be (..., {width}) with the leading dimensions of features "
                    f"{tuple(lead)}, got {tuple(x.shape)}"
                )
        out: Tensor = self.mlp(torch.cat((features, proprio, language), dim=-1))
        return out


def make_policy_head(config: LifdConfig) -> PolicyHead:
    """The policy head for a whole config: ``feature_dim = focus.num_slots * d``.

    The ``no_slots`` readout has the same width, so this holds for both Focus variants.
    """
    return PolicyHead(config.policy, config.focus.num_slots * config.d)


@dataclass(frozen=True)
class PolicyLoss:
    """Eq. 8 and its two terms, each a () tensor.

    Attributes:
        total: ``l1 + lambda_tv * smoothness``.
        l1: ``E_t ||Â_t - A*_t||_1``.
        smoothness: ``E_t ||Â_t - Â_{t-1}||_2^2`` (unweighted).
    """

    total: Tensor
    l1: Tensor
    smoothness: Tensor


def policy_loss(
    predicted: Tensor,
    target: Tensor,
    *,
    lambda_tv: float,
    valid: Tensor | None = None,
) -> PolicyLoss:
    """Eq. 8: ``E_t ||Â_t - A*_t||_1 + lambda_tv E_t ||Â_t - Â_{t-1}||_2^2``.

    Args:
        predicted: (B, T, A) predicted actions over windows of T consecutive steps.
        target: (B, T, A) demonstrated actions ``A*_t``.
        lambda_tv: ``lambda_tv >= 0`` (``policy.lambda_tv``); 0 gives the L1 term alone.
        valid: optional (B, T) bool mask, false on padded steps.

    Returns:
        The total and both terms. A term with nothing to average (no valid step, or no valid
        consecutive pair) is 0.

    Raises:
        ShapeError: ``predicted`` is not (B, T, A), ``target`` has another shape, or ``valid``
            is not (B, T).
        InvalidDtypeError: ``valid`` is not bool.
        InvalidInputError: ``lambda_tv`` is negative.
    """
    if predicted.ndim != 3 or 0 in predicted.shape:
        raise ShapeError(
            f"predicted must be (B, T, A) with no empty axis, got {tuple(predicted.shape)}"
        )
    if target.shape != predicted.shape:
        raise ShapeError(
            f"target must have the shape of predicted {tuple(predicted.shape)}, "
            f"got {tuple(target.shape)}"
        )
    if not lambda_tv >= 0:
        raise InvalidInputError(f"lambda_tv must be >= 0, got {lambda_tv}")
    b, t, _ = predicted.shape
    if valid is None:
        mask = torch.ones(b, t, dtype=torch.bool, device=predicted.device)
    elif valid.shape != (b, t):
        raise ShapeError(f"valid must be (B, T) = ({b}, {t}), got {tuple(valid.shape)}")
    elif valid.dtype != torch.bool:
        raise InvalidDtypeError(f"valid must be a bool mask, got {valid.dtype}")
    else:
        mask = valid.to(predicted.device)

    step_l1 = (predicted - target).abs().sum(dim=-1)  # (B, T): ||Â_t - A*_t||_1
    l1 = _masked_mean(step_l1, mask)
    step_tv = (predicted[:, 1:] - predicted[:, :-1]).square().sum(dim=-1)  # (B, T-1)
    smoothness = _masked_mean(step_tv, mask[:, 1:] & mask[:, :-1])
    return PolicyLoss(total=l1 + lambda_tv * smoothness, l1=l1, smoothness=smoothness)


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask`` holds, 0 (with gradient paths kept) when it never does."""
    count = mask.sum()
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / count.clamp(min=1).to(values.dtype)
