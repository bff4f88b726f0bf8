"""Focus: slot attention over the completed scene tokens (paper §III-C, eq. 16-18).

Shapes: B scenes, M scene tokens (the GST ``Ŝ_t``), d token width, K = K_s slots.

The slots ``Z_t`` (B, K, d) are read out of ``Ŝ_t`` (B, M, d); the policy sees ``vec(Z_t)``,
(B, K·d). :func:`make_readout` picks :class:`SlotAttention` or, for the ``no_slots`` ablation
(paper Table II, docs/design.md §3), :class:`GlobalReadout`, which gives a vector of the same size.

Our readings, where the paper leaves room:

- Eq. 16: ``c_t`` is the plain mean of the raw tokens and ``g_init`` is a two-layer GELU MLP
  ``d -> mlp_hidden -> 2d`` whose output is split into ``[mu_0, log sigma_0]``; slots are drawn
  by reparameterisation, ``z_k = mu_0 + sigma_0 * eps_k`` with ``eps_k ~ N(0, I)``, so gradients
  reach ``g_init``. Every slot of a scene shares ``mu_0, sigma_0``; only ``eps_k`` tells them
  apart.
- Noise in evaluation mode: initialising every slot at ``mu_0`` would make the slots identical,
  and identical slots stay identical (the softmax over slots hands each the same share of every
  token, so each gets the same update). So evaluation also uses noise, but a *fixed* draw: the
  buffer ``eval_noise`` (K, d), drawn once from ``eval_seed`` at construction and saved with the
  weights. The same ``eps`` then serves every scene and call, and a deployed policy is
  deterministic. Training mode draws fresh noise (from ``generator`` when given, for
  reproducibility); an explicit ``noise`` argument overrides both.
- Eq. 17 is single-head with bias-free ``W_q, W_k, W_v`` (d -> d), logits scaled by
  ``1/sqrt(d)``. The tokens enter the keys and values without a LayerNorm, as the equation
  writes ``k_i = W_k x_i``; the slots are normalised before the query.
- Eq. 18 is taken literally: ``z^(l+1) = GRU(z^(l), r^(l)) + f_res(LN(z^(l)))``, the residual
  MLP reading the *previous* slot state (not the GRU output, as Locatello et al. do). The
  ``LN(z^(l))`` of eq. 17 and eq. 18 is one LayerNorm, applied once per iteration.
- The attention returned for diagnostics is that of the last iteration, the one that produced
  the final slots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lifd.config import LifdConfig
from lifd.errors import InvalidInputError, ShapeError
from lifd.layers.attention import Mlp
from lifd.layers.standardize import element_statistics

__all__ = [
    "FocusOutput",
    "GlobalReadout",
    "SceneReadout",
    "SlotAttention",
    "make_readout",
    "slot_softmax",
    "weighted_mean",
]


@dataclass(frozen=True)
class FocusOutput:
    """What Focus hands the policy, plus diagnostics.

    Attributes:
        features: (B, K·d) ``vec(Z_t)``, the policy's scene input (row-major: slot k occupies
            ``features[:, k*d:(k+1)*d]``).
        slots: (B, K, d) ``Z_t``, or None for the global readout.
        attention: (B, K, M) the last iteration's attention ``a_ik`` (it sums to 1 over the slot
            axis for each token), or None for the global readout.
    """

    features: Tensor
    slots: Tensor | None = None
    attention: Tensor | None = None


def slot_softmax(queries: Tensor, keys: Tensor) -> Tensor:
    """Eq. 17 attention: a softmax over the *slots* of ``q_k · k_i / sqrt(d)``.

    Slots compete for each token: for every token ``i`` the weights over ``k`` sum to 1 (a
    token-axis softmax, as in ordinary attention, would let every slot take every token).

    Args:
        queries: (B, K, d) slot queries ``q_k``.
        keys: (B, M, d) token keys ``k_i``.

    Returns:
        (B, K, M) attention ``a_ik`` (slot k, token i), summing to 1 over the K axis.
    """
    logits = queries @ keys.transpose(-2, -1) / math.sqrt(queries.shape[-1])  # (B, K, M)
    return logits.softmax(dim=-2)


def weighted_mean(attn: Tensor, values: Tensor, eps: float) -> Tensor:
    """Eq. 17 evidence: ``r_k = sum_i a_ik v_i / (sum_i a_ik + eps_attn)``.

    ``eps_attn`` keeps the mean finite for a slot that wins (almost) no token.

    Args:
        attn: (B, K, M) attention weights.
        values: (B, M, d) token values ``v_i``.
        eps: ``eps_attn > 0``.

    Returns:
        (B, K, d) aggregated token features ``r_k``.
    """
    mass = attn.sum(dim=-1, keepdim=True)  # (B, K, 1)
    return (attn @ values) / (mass + eps)


class SceneReadout(nn.Module):
    """Base of the two Focus readouts: scene tokens (B, M, d) in, :class:`FocusOutput` out.

    Both readouts first standardise each scene element with training statistics,
    ``(Ŝ - mu) / sigma`` with ``mu`` and ``sigma`` (M, d) (:meth:`set_scene_statistics`;
    identity until set). Why (ours; the paper is silent): the teacher's tokens are a large
    per-token pattern that every scene shares plus a small part that differs between scenes
    (the block's place among it), so raw tokens hand the slots and the MLP a near-constant
    input; standardised, the part that differs is what they see (the measurements are in
    docs/experiments.md). Stage 4 sets the statistics from the cached
    training scenes; the Joint schedule, whose teacher moves while it trains, leaves them at
    the identity.

    Attributes:
        dim: token width d.
        num_slots: K_s.
        num_tokens: M, the scene tokens per scene.
        output_dim: width of ``FocusOutput.features``, ``K_s * d`` for both readouts.
        scene_mean, scene_std: (M, d) buffers of the standardisation.
    """

    scene_mean: Tensor
    scene_std: Tensor

    def __init__(self, dim: int, num_slots: int, num_tokens: int) -> None:
        super().__init__()
        if dim <= 0 or num_slots <= 0 or num_tokens <= 0:
            raise InvalidInputError(
                f"dim ({dim}), num_slots ({num_slots}) and num_tokens ({num_tokens}) must be "
                "positive"
            )
        self.dim = dim
        self.num_slots = num_slots
        self.num_tokens = num_tokens
        self.output_dim = dim * num_slots
        self.register_buffer("scene_mean", torch.zeros(num_tokens, dim))
        self.register_buffer("scene_std", torch.ones(num_tokens, dim))

    @torch.no_grad()
    def set_scene_statistics(self, scenes: Tensor) -> None:
        """Standardise with the per-element mean and spread of training scenes.

        A spread below :data:`lifd.layers.standardize.SPREAD_FLOOR` of the mean spread is
        raised to it.

        Args:
            scenes: (S, M, d) training scenes, S >= 2, finite.
        """
        if scenes.ndim != 3 or tuple(scenes.shape[1:]) != (self.num_tokens, self.dim):
            raise ShapeError(
                f"scenes must be (S, M, d) = (S, {self.num_tokens}, {self.dim}), "
                f"got {tuple(scenes.shape)}"
            )
        mean, spread = element_statistics(scenes.to(self.scene_mean.device), "scene")
        self.scene_mean.copy_(mean)
        self.scene_std.copy_(spread)

    def standardize(self, scene: Tensor) -> Tensor:
        """(B, M, d) scene tokens -> ``(scene - mu) / sigma``, after checking the shape."""
        self._check_scene(scene)
        return (scene - self.scene_mean.to(scene.dtype)) / self.scene_std.to(scene.dtype)

    def forward(self, scene: Tensor, *, generator: torch.Generator | None = None) -> FocusOutput:
        """Read out a scene (see the subclasses)."""
        raise NotImplementedError

    def _check_scene(self, scene: Tensor) -> None:
        if scene.ndim != 3 or tuple(scene.shape[1:]) != (self.num_tokens, self.dim):
            raise ShapeError(
                f"scene tokens must be (B, M, d) = (B, {self.num_tokens}, {self.dim}), "
                f"got {tuple(scene.shape)}"
            )


class SlotAttention(SceneReadout):
    """Slot attention with scene-conditioned Gaussian init (eq. 16-18).

    Args:
        dim: token and slot width d.
        num_slots: K_s.
        num_tokens: M, scene tokens per scene.
        iterations: L_s, attention-and-update rounds.
        eps_attn: ``eps_attn > 0`` of the weighted mean.
        mlp_hidden: hidden width of ``g_init`` and ``f_res``.
        eval_seed: seed of the fixed evaluation noise ``eval_noise`` (see the module notes).
    """

    def __init__(
        self,
        dim: int,
        num_slots: int,
        num_tokens: int,
        iterations: int,
        eps_attn: float,
        mlp_hidden: int,
        *,
        eval_seed: int = 0,
    ) -> None:
        super().__init__(dim, num_slots, num_tokens)
        if iterations <= 0 or not eps_attn > 0:
            raise InvalidInputError(
                f"iterations ({iterations}) and eps_attn ({eps_attn}) must be positive"
            )
        self.iterations = iterations
        self.eps_attn = eps_attn
        self.init_mlp = Mlp(dim, mlp_hidden, 2 * dim)  # g_init: c_t -> [mu_0, log sigma_0]
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(dim, dim, bias=False)
        self.to_v = nn.Linear(dim, dim, bias=False)
        self.norm_slots = nn.LayerNorm(dim)
        self.gru = nn.GRUCell(dim, dim)  # G_slot: input r_k, hidden state z_k
        self.res_mlp = Mlp(dim, mlp_hidden, dim)  # f_res
        noise = torch.randn(num_slots, dim, generator=torch.Generator().manual_seed(eval_seed))
        self.eval_noise: Tensor
        self.register_buffer("eval_noise", noise)

    def init_params(self, scene: Tensor) -> tuple[Tensor, Tensor]:
        """Eq. 16 parameters ``[mu_0, log sigma_0] = g_init(c_t)``, ``c_t`` the token mean.

        Args:
            scene: (B, M, d) scene tokens, standardised (:meth:`standardize`).

        Returns:
            ``mu_0`` (B, d) and ``log sigma_0`` (B, d).
        """
        self._check_scene(scene)
        mu, log_sigma = self.init_mlp(scene.mean(dim=1)).chunk(2, dim=-1)
        return mu, log_sigma

    def initial_slots(
        self,
        scene: Tensor,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """Eq. 16 slots ``z_k^(0) = mu_0 + sigma_0 * eps_k``.

        Args:
            scene: (B, M, d) scene tokens, standardised (:meth:`standardize`).
            generator: source of the training-mode noise (global RNG when None); its device
                may differ from the scene's.
            noise: (B, K, d) or (K, d) standard-normal ``eps`` to use instead of drawing.

        Returns:
            (B, K, d) initial slots.

        Raises:
            ShapeError: ``scene`` is not (B, M, d) or ``noise`` has the wrong shape.
        """
        mu, log_sigma = self.init_params(scene)
        b = scene.shape[0]
        if noise is not None:
            if noise.shape not in ((b, self.num_slots, self.dim), (self.num_slots, self.dim)):
                raise ShapeError(
                    f"noise must be (B, K, d) = ({b}, {self.num_slots}, {self.dim}) or "
                    f"(K, d), got {tuple(noise.shape)}"
                )
            eps = noise.to(device=scene.device, dtype=scene.dtype)
        elif self.training:
            device = generator.device if generator is not None else scene.device
            eps = torch.randn(
                b, self.num_slots, self.dim, generator=generator, device=device, dtype=scene.dtype
            ).to(scene.device)
        else:
            eps = self.eval_noise.to(scene.dtype)
        return mu[:, None] + log_sigma.exp()[:, None] * eps  # (B, K, d)

    def forward(
        self,
        scene: Tensor,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> FocusOutput:
        """Group scene tokens into slots.

        Args:
            scene: (B, M, d) completed scene tokens ``Ŝ_t`` (as they come; standardised here).
            generator: source of the training-mode init noise (see :meth:`initial_slots`).
            noise: (B, K, d) or (K, d) explicit init noise, overriding the mode's choice.

        Returns:
            ``features`` (B, K·d), ``slots`` (B, K, d) and the last iteration's ``attention``
            (B, K, M).

        Raises:
            ShapeError: ``scene`` is not (B, M, d) or ``noise`` has the wrong shape.
        """
        scene = self.standardize(scene)
        slots = self.initial_slots(scene, generator=generator, noise=noise)
        b, k, d = slots.shape
        keys, values = self.to_k(scene), self.to_v(scene)  # (B, M, d) each
        attn = scene.new_empty(0)
        for _ in range(self.iterations):
            normed = self.norm_slots(slots)  # LN(z^(l)), shared by eq. 17 and eq. 18
            attn = slot_softmax(self.to_q(normed), keys)  # (B, K, M)
            evidence = weighted_mean(attn, values, self.eps_attn)  # (B, K, d)
            updated = self.gru(evidence.reshape(b * k, d), slots.reshape(b * k, d))
            slots = updated.reshape(b, k, d) + self.res_mlp(normed)
        return FocusOutput(features=slots.reshape(b, k * d), slots=slots, attention=attn)


class GlobalReadout(SceneReadout):
    """The ``no_slots`` ablation: mean-pooled tokens through an MLP, sized like ``vec(Z_t)``.

    Args:
        dim: token width d.
        num_slots: K_s; only fixes the output width ``K_s * d``, so the policy is unchanged.
        num_tokens: M, scene tokens per scene.
        mlp_hidden: hidden width of the MLP ``d -> mlp_hidden -> K_s * d``.
    """

    def __init__(self, dim: int, num_slots: int, num_tokens: int, mlp_hidden: int) -> None:
        super().__init__(dim, num_slots, num_tokens)
        self.mlp = Mlp(dim, mlp_hidden, self.output_dim)

    def forward(self, scene: Tensor, *, generator: torch.Generator | None = None) -> FocusOutput:
        """Pool and project.

        Args:
            scene: (B, M, d) completed scene tokens.
            generator: unused (the readout is deterministic); accepted so both readouts share
                one call signature.

        Returns:
            ``features`` (B, K·d); ``slots`` and ``attention`` are None.

        Raises:
            ShapeError: ``scene`` is not (B, M, d).
        """
        return FocusOutput(features=self.mlp(self.standardize(scene).mean(dim=1)))


def make_readout(config: LifdConfig) -> SceneReadout:
    """The Focus module a config asks for.

    Args:
        config: uses ``d``, ``focus`` and ``ablation.no_slots``.

    Returns:
        :class:`GlobalReadout` under ``ablation.no_slots``, else :class:`SlotAttention`; both
        produce ``features`` of width ``focus.num_slots * d``.
    """
    focus, m = config.focus, config.teacher.num_queries
    if config.ablation.no_slots:
        return GlobalReadout(config.d, focus.num_slots, m, focus.mlp_hidden)
    return SlotAttention(
        config.d, focus.num_slots, m, focus.iterations, focus.eps_attn, focus.mlp_hidden
    )
