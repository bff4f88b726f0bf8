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
- A discrete gripper (``policy.gripper_levels`` not empty: the demos command a few openings
  only) is a choice, not a quantity: the head scores each level (K logits in place of the last
  action component), the gripper term of the loss is the cross-entropy to the demonstrated
  level, and the action takes the best-scored level. Eq. 8's L1 stays on the continuous
  components; the smoothness term covers them only. Why: L1 regression fits the median of the
  demonstrated commands near a state, and a grasp is one "close" step after a run of "open"
  steps that differ from it by a centimetre of height, so the median never flips (measured in
  docs/experiments.md).
- Action chunks (``policy.chunk`` = C > 1; ours, after ACT and Diffusion Policy, which predict
  several future actions per observation): the last layer outputs C actions, the step's own
  and the next C - 1, each coded against the step's own proprioception (with ``tcp_relative``:
  positions relative to the TCP of the step that predicts them). :meth:`PolicyHead.forward`
  gives the first, as eq. 7; :meth:`PolicyHead.chunk` all C; :func:`chunk_loss` is eq. 8 with
  its L1 (and the gripper term) over every predicted action that has a demonstrated one, and
  its smoothness term on the first actions, as with C = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lifd.config import LifdConfig, PolicyConfig
from lifd.errors import InvalidDtypeError, InvalidInputError, ShapeError

__all__ = [
    "PolicyHead",
    "PolicyLoss",
    "chunk_loss",
    "gripper_classes",
    "make_policy_head",
    "policy_loss",
]


class PolicyHead(nn.Module):
    """``pi_psi``: an MLP from ``[vec(Z_t); P_t; e_L]`` to an action (eq. 7), or C of them.

    The output (``forward``) is the head's raw output, H = A wide, or A - 1 + K with K gripper
    levels (the continuous components, then one score per level); :meth:`actions` turns it into
    (normalised) actions. With ``chunk`` = C > 1 the last layer is C times as wide and
    :meth:`chunk` gives all C raw outputs; ``forward`` the first of them.

    Args:
        config: hidden sizes, the proprioception, language and action widths, gripper levels.
        feature_dim: F, the width of the Focus features (``K_s * d``).
    """

    def __init__(self, config: PolicyConfig, feature_dim: int) -> None:
        super().__init__()
        if feature_dim <= 0:
            raise InvalidInputError(f"feature_dim must be > 0, got {feature_dim}")
        self.config = config
        self.feature_dim = feature_dim
        self.input_dim = feature_dim + config.proprio_dim + config.language_dim
        self.num_levels = len(config.gripper_levels)
        self.output_dim = config.action_dim + max(self.num_levels - 1, 0)
        self.num_chunk = config.chunk
        self.levels: Tensor
        self.register_buffer(
            "levels", torch.tensor(config.gripper_levels, dtype=torch.float32), persistent=False
        )
        layers: list[nn.Module] = []
        width = self.input_dim
        for hidden in config.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        layers.append(nn.Linear(width, self.num_chunk * self.output_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, features: Tensor, proprio: Tensor, language: Tensor) -> Tensor:
        """Predict actions: (..., H), the first of :meth:`chunk`'s C (the only one with C = 1)."""
        return self.chunk(features, proprio, language)[..., 0, :]

    def chunk(self, features: Tensor, proprio: Tensor, language: Tensor) -> Tensor:
        """Predict the step's action and the next C - 1.

        The three inputs share their leading dimensions (``(B,)`` for single steps, ``(B, T)``
        for windows); expand a per-episode ``e_L`` over T before calling.

        Args:
            features: (..., F) ``vec(Z_t)`` (``FocusOutput.features``).
            proprio: (..., P) proprioception ``P_t``.
            language: (..., L) instruction embedding ``e_L``.

        Returns:
            (..., C, H) the raw output: predicted actions ``Â_t`` (H = A) or, with gripper
            levels, the continuous components and the K level scores (H = A - 1 + K), for the
            step and the C - 1 after it, coded against this step's proprioception.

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
        return out.reshape(*out.shape[:-1], self.num_chunk, self.output_dim)

    def actions(self, out: Tensor, action_mean: Tensor, action_std: Tensor) -> Tensor:
        """Normalised actions from the raw output: the best-scored gripper level, normalised.

        Args:
            out: (..., H) from :meth:`forward`.
            action_mean: (A,) mean of the action normalisation.
            action_std: (A,) its standard deviation (the level is put in these units, so
                denormalising gives the level exactly).

        Returns:
            (..., A) normalised actions (``out`` itself without gripper levels).
        """
        if self.num_levels == 0:
            return out
        a = self.config.action_dim
        best = self.levels.to(out.device, out.dtype)[out[..., a - 1 :].argmax(dim=-1)]
        grip = (best - action_mean[-1].to(out.dtype)) / action_std[-1].to(out.dtype)
        return torch.cat((out[..., : a - 1], grip.unsqueeze(-1)), dim=-1)


def make_policy_head(config: LifdConfig) -> PolicyHead:
    """The policy head for a whole config: ``feature_dim = focus.num_slots * d``.

    The ``no_slots`` readout has the same width, so this holds for both Focus variants.
    """
    return PolicyHead(config.policy, config.focus.num_slots * config.d)


@dataclass(frozen=True)
class PolicyLoss:
    """Eq. 8 and its terms, each a () tensor.

    Attributes:
        total: ``l1 + gripper + lambda_tv * smoothness``.
        l1: ``E_t ||Â_t - A*_t||_1`` (over the continuous components with gripper levels).
        smoothness: ``E_t ||Â_t - Â_{t-1}||_2^2`` (unweighted; the same components).
        gripper: mean cross-entropy of the level scores to the demonstrated levels (0 without
            levels).
    """

    total: Tensor
    l1: Tensor
    smoothness: Tensor
    gripper: Tensor


def gripper_classes(actions: Tensor, levels: Tensor) -> Tensor:
    """The index of the level nearest each action's gripper command.

    Args:
        actions: (..., A) actions in environment units (not normalised).
        levels: (K,) the gripper levels.

    Returns:
        (...) int64 level indices.
    """
    grip = actions[..., -1:].to(levels.dtype)
    return (grip - levels.to(actions.device)).abs().argmin(dim=-1)


def policy_loss(
    predicted: Tensor,
    target: Tensor,
    *,
    lambda_tv: float,
    valid: Tensor | None = None,
    gripper: Tensor | None = None,
) -> PolicyLoss:
    """Eq. 8: ``E_t ||Â_t - A*_t||_1 + lambda_tv E_t ||Â_t - Â_{t-1}||_2^2`` (+ gripper term).

    Args:
        predicted: (B, T, H) the head's raw output over windows of T consecutive steps: H = A
            predicted actions, or with ``gripper`` the A - 1 continuous components and K level
            scores.
        target: (B, T, A) demonstrated actions ``A*_t`` (its gripper component is unused when
            ``gripper`` is given).
        lambda_tv: ``lambda_tv >= 0`` (``policy.lambda_tv``); 0 gives the L1 term alone.
        valid: optional (B, T) bool mask, false on padded steps.
        gripper: optional (B, T) int64 demonstrated level indices (:func:`gripper_classes`).

    Returns:
        The total and its terms. A term with nothing to average (no valid step, or no valid
        consecutive pair) is 0.

    Raises:
        ShapeError: ``predicted`` is not (B, T, H), ``target`` is not (B, T, A) with H = A (or
            H > A - 1 with ``gripper``), or ``valid`` / ``gripper`` is not (B, T).
        InvalidDtypeError: ``valid`` is not bool, or ``gripper`` not int64.
        InvalidInputError: ``lambda_tv`` is negative, or a level index is out of range.
    """
    if predicted.ndim != 3 or 0 in predicted.shape:
        raise ShapeError(
            f"predicted must be (B, T, H) with no empty axis, got {tuple(predicted.shape)}"
        )
    b, t, h = predicted.shape
    a = target.shape[-1] if target.ndim == 3 else -1
    if target.shape[:2] != (b, t) or target.ndim != 3 or (gripper is None and a != h):
        raise ShapeError(
            f"target must be (B, T, A) = ({b}, {t}, {h}) like predicted, got {tuple(target.shape)}"
        )
    if gripper is not None:
        if gripper.shape != (b, t):
            raise ShapeError(f"gripper must be (B, T) = ({b}, {t}), got {tuple(gripper.shape)}")
        if gripper.dtype != torch.int64:
            raise InvalidDtypeError(f"gripper must hold int64 level indices, got {gripper.dtype}")
        if h < a:
            raise ShapeError(
                f"predicted must hold A - 1 = {a - 1} components and at least one level score, "
                f"got {h} values"
            )
        if bool(((gripper < 0) | (gripper >= h - a + 1)).any()):
            raise InvalidInputError(f"gripper indices must be in [0, {h - a + 1})")
    if not lambda_tv >= 0:
        raise InvalidInputError(f"lambda_tv must be >= 0, got {lambda_tv}")
    if valid is None:
        mask = torch.ones(b, t, dtype=torch.bool, device=predicted.device)
    elif valid.shape != (b, t):
        raise ShapeError(f"valid must be (B, T) = ({b}, {t}), got {tuple(valid.shape)}")
    elif valid.dtype != torch.bool:
        raise InvalidDtypeError(f"valid must be a bool mask, got {valid.dtype}")
    else:
        mask = valid.to(predicted.device)

    if gripper is None:
        cont, cont_target = predicted, target
        grip = predicted.new_zeros(())
    else:
        cont, cont_target = predicted[..., : a - 1], target[..., : a - 1]
        step_ce = F.cross_entropy(
            predicted[..., a - 1 :].flatten(0, 1), gripper.flatten(), reduction="none"
        )
        grip = _masked_mean(step_ce.view(b, t), mask)
    step_l1 = (cont - cont_target).abs().sum(dim=-1)  # (B, T): ||Â_t - A*_t||_1
    l1 = _masked_mean(step_l1, mask)
    step_tv = (cont[:, 1:] - cont[:, :-1]).square().sum(dim=-1)  # (B, T-1)
    smoothness = _masked_mean(step_tv, mask[:, 1:] & mask[:, :-1])
    return PolicyLoss(
        total=l1 + grip + lambda_tv * smoothness, l1=l1, smoothness=smoothness, gripper=grip
    )


def chunk_loss(
    predicted: Tensor,
    target: Tensor,
    *,
    lambda_tv: float,
    valid: Tensor,
    gripper: Tensor | None = None,
) -> PolicyLoss:
    """Eq. 8 over action chunks: L1 (and gripper) terms on every demonstrated action of a chunk.

    The L1 and gripper terms are :func:`policy_loss`'s over all (step, chunk position) pairs
    that ``valid`` marks; the smoothness term is its term on the first action of each chunk
    (consecutive steps' own actions). With C = 1 this is :func:`policy_loss` exactly.

    Args:
        predicted: (B, T, C, H) raw head output (:meth:`PolicyHead.chunk`).
        target: (B, T, C, A) demonstrated actions of each step and the C - 1 after it, coded
            against the step's proprioception.
        lambda_tv: the smoothness weight (>= 0).
        valid: (B, T, C) bool: the step is valid and the episode reaches the chunk position.
            The first position must be the step's own validity.
        gripper: optional (B, T, C) int64 demonstrated level indices.

    Returns:
        The total and its terms, as :class:`PolicyLoss`.

    Raises:
        ShapeError: the leading (B, T, C) dimensions differ between the arguments.
    """
    if predicted.ndim != 4:
        raise ShapeError(f"predicted must be (B, T, C, H), got {tuple(predicted.shape)}")
    lead = predicted.shape[:3]
    for name, x in (("target", target), ("valid", valid), ("gripper", gripper)):
        if x is not None and tuple(x.shape[:3]) != tuple(lead):
            raise ShapeError(
                f"{name} must lead with (B, T, C) = {tuple(lead)}, got {tuple(x.shape)}"
            )
    every = policy_loss(
        predicted.flatten(1, 2),
        target.flatten(1, 2),
        lambda_tv=0.0,
        valid=valid.flatten(1, 2),
        gripper=None if gripper is None else gripper.flatten(1, 2),
    )
    first = policy_loss(
        predicted[:, :, 0],
        target[:, :, 0],
        lambda_tv=lambda_tv,
        valid=valid[:, :, 0],
        gripper=None if gripper is None else gripper[:, :, 0],
    )
    return PolicyLoss(
        total=every.l1 + every.gripper + lambda_tv * first.smoothness,
        l1=every.l1,
        smoothness=first.smoothness,
        gripper=every.gripper,
    )


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` where ``mask`` holds, 0 (with gradient paths kept) when it never does."""
    count = mask.sum()
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / count.clamp(min=1).to(values.dtype)
