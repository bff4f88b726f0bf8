"""Imagine: memory, fusion and the rectified-flow DiT tied together (paper §III-B, stage 3).

Shapes: B batch, N LST tokens, M scene tokens, d width, J Euler steps.

Per environment step, :meth:`Imagine.step` updates the memory and returns the
:class:`ImagineContext` of that observation; :meth:`Imagine.sample` completes the scene tokens
``S_hat_t`` (B, M, d) from it, and :meth:`Imagine.loss` is the training objective toward the
teacher's ``S*_t``. Memory stays fixed within the J flow steps of one observation; only its
weight against the current view changes with u (paper §III-B).

Two samplers give the same result (up to float rounding) from the same noise:

- :meth:`Imagine.sample`, the one to use: stream projections once per observation, every
  u-dependent table for the J steps at once, one stacked AGCA key/value product per step, the
  null condition's keys/values once, and the conditional and unconditional fields as one batch
  (the algebra is in :mod:`lifd.imagine.dit`).
- :meth:`Imagine.sample_naive`, the benchmark's reference: eq. 4 and every block's keys/values
  recomputed at every step, conditional and unconditional fields in separate passes.

Ablations (docs/design.md §3) act here as follows: ``no_anchor`` / ``no_memory`` through alpha's
bounds (see :mod:`lifd.imagine.fusion`); ``no_cfg`` sets the default guidance weight to 0 and
skips the unconditional pass (training keeps condition dropout); ``film_only`` replaces the flow
by :class:`~lifd.imagine.flow.FilmReadout`: ``sample`` returns the readout (steps, guidance and
noise do not apply), :meth:`Imagine.film_scene` the same with gradient, and there is no ``loss``.
Our reading of the paper's FiLM-only ("removes generative completion, passing the deterministic
representation directly to scene readout and control"): no completion objective toward the
teacher at all; memory, fusion and readout learn from the policy's loss (stage 4 under Staged,
the joint objective without its RF term under Joint), and the target statistics stay the
identity, so its tokens are in a space of their own. An earlier reading regressed the readout
on ``S*_t`` (MSE): the conditional mean, which on SCI no sampler can beat, so the comparison the
paper draws (its Table II: FiLM-only SCI 0.62 against 0.14) could not appear.

Target scaling (ours; the paper is silent): the flow runs on ``(S* - mu) / sigma`` with ``mu``
the (M, d) mean of the training targets and ``sigma`` one scalar, their spread around it
(:meth:`Imagine.set_target_statistics`; identity until set), and ``sample`` maps back. The
teacher's tokens differ between scenes by far less than the unit noise the flow starts from,
so unscaled, a short training leaves the samples' noise larger than the scene signal and the
policy sees noise (docs/experiments.md).

Condition standardisation (ours; the paper is silent): :meth:`Imagine.step` standardises the LST
element by element with training statistics, ``(T_t - mu_T) / sigma_T`` (both (N, d);
:meth:`Imagine.set_condition_statistics`, identity until set), before memory and fusion read it.
The LST are a large per-token pattern every frame shares plus a small part that says where
things are; unstandardised, that small part drowns in the shared pattern, and linear probes
of ``Ŝ_t`` read the objects' places far better with it (docs/experiments.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lifd.config import LifdConfig
from lifd.errors import InvalidInputError, ShapeError
from lifd.imagine._shapes import check_batch_vector, check_tokens
from lifd.imagine.dit import DiT, TimeEmbedding
from lifd.imagine.flow import (
    FILM_ONLY_U,
    FilmReadout,
    cfg_combine,
    dropout_mask,
    euler_grid,
    euler_integrate,
    interpolate,
    rf_loss,
    sample_flow_time,
)
from lifd.imagine.fusion import ConditionFusion
from lifd.imagine.memory import TokenMemory
from lifd.layers.standardize import element_statistics

__all__ = ["Imagine", "ImagineContext"]


@dataclass(frozen=True)
class ImagineContext:
    """What one observation gives the flow: the current LST and the aligned memory.

    Attributes:
        lst: (B, N, d) current LST ``T_t``, standardised (:meth:`Imagine.standardize_lst`).
        readout: (B, N, d) aligned memory ``m_bar_t = Attn(m_t, T_t, T_t)``.
    """

    lst: Tensor
    readout: Tensor


class Imagine(nn.Module):
    """Anchored completion with temporal memory: GRU memory, FiLM fusion, RF DiT with AGCA.

    Args:
        config: the whole LIFD config; reads ``d``, ``num_tokens`` (N),
            ``teacher.num_queries`` (M), the ``imagine`` section and the ``ablation`` switches.

    Attributes:
        memory: the token-wise GRU and memory-to-LST attention.
        time: the flow-time embedding shared by AdaLN and FiLM.
        fusion: FiLM fusion and the null condition.
        dit: the velocity field (None under ``film_only``).
        readout: the FiLM-only decoder (None unless ``film_only``).
    """

    def __init__(self, config: LifdConfig) -> None:
        super().__init__()
        cfg = config.imagine
        self.config = config
        self.dim = d = config.d
        self.num_tokens = config.num_tokens
        self.num_scene_tokens = m = config.teacher.num_queries
        self.film_only = config.ablation.film_only
        self.memory = TokenMemory(d, self.num_tokens, cfg.memory_heads)
        self.time = TimeEmbedding(cfg.time_embed_dim, d)
        self.fusion = ConditionFusion(
            d, self.num_tokens, d, config.alpha_bounds, cfg.position_scale
        )
        transformer = DiT(d, m, cfg.dit_depth, cfg.dit_heads, cfg.mlp_ratio, d)
        self.dit: DiT | None = None if self.film_only else transformer
        self.readout: FilmReadout | None = FilmReadout(transformer) if self.film_only else None
        self.target_mean: Tensor
        self.target_scale: Tensor
        self.register_buffer("target_mean", torch.zeros(m, d))
        self.register_buffer("target_scale", torch.ones(()))
        self.lst_mean: Tensor
        self.lst_std: Tensor
        self.register_buffer("lst_mean", torch.zeros(self.num_tokens, d))
        self.register_buffer("lst_std", torch.ones(self.num_tokens, d))

    @torch.no_grad()
    def set_target_statistics(self, targets: Tensor) -> None:
        """Scale the flow's space from training targets (see the module docstring).

        Args:
            targets: (S, M, d) teacher targets ``S*`` of the training set, S >= 2.
        """
        check_tokens(
            "targets", targets, tokens=self.num_scene_tokens, dim=self.dim, tokens_symbol="M"
        )
        if targets.shape[0] < 2 or not bool(torch.isfinite(targets).all()):
            raise InvalidInputError("target statistics need >= 2 finite targets")
        t = targets.to(self.target_mean.device, torch.float64)
        mean = t.mean(0)
        self.target_mean.copy_(mean)
        self.target_scale.copy_((t - mean).pow(2).mean().sqrt().clamp(min=1e-6))

    @torch.no_grad()
    def set_condition_statistics(self, lst: Tensor) -> None:
        """Standardise each LST element before memory and fusion (see the module docstring).

        Args:
            lst: (S, N, d) LST of training frames, S >= 2.
        """
        check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        mean, spread = element_statistics(lst.to(self.lst_mean.device), "LST")
        self.lst_mean.copy_(mean)
        self.lst_std.copy_(spread)

    def standardize_lst(self, lst: Tensor) -> Tensor:
        """(B, N, d) LST ``T_t`` -> ``(T_t - mu_T) / sigma_T``, what memory and fusion read."""
        return (lst - self.lst_mean.to(lst.dtype)) / self.lst_std.to(lst.dtype)

    def to_flow_space(self, target: Tensor) -> Tensor:
        """(..., M, d) teacher-space tokens to the flow's scaled space: ``(S - mu) / sigma``."""
        return (target - self.target_mean.to(target.dtype)) / self.target_scale.to(target.dtype)

    def from_flow_space(self, x: Tensor) -> Tensor:
        """(..., M, d) flow-space tokens back to the teacher's space: ``mu + sigma x``."""
        return torch.addcmul(self.target_mean.to(x.dtype), x, self.target_scale.to(x.dtype))

    # ------------------------------------------------------------------------------------------
    # Memory (once per environment step)
    # ------------------------------------------------------------------------------------------

    def initial_memory(self, batch: int) -> Tensor:
        """The zero memory ``m_0``, (B, N, d), on the parameters' device and dtype."""
        return self.memory.initial_state(batch)

    def reset_memory(self, memory: Tensor, mask: Tensor | None = None) -> Tensor:
        """Zero the memory of restarting episodes: see :meth:`TokenMemory.reset`."""
        return self.memory.reset(memory, mask)

    def step(self, lst: Tensor, memory: Tensor | None = None) -> tuple[Tensor, ImagineContext]:
        """One observation: ``m_t = GRU(T_t, m_{t-1})``, ``m_bar_t = Attn(m_t, T_t, T_t)``.

        Args:
            lst: (B, N, d) current LST ``T_t`` (the encoder's output, as it comes: it is
                standardised here, :meth:`standardize_lst`).
            memory: (B, N, d) previous memory ``m_{t-1}``; None starts from zeros.

        Returns:
            ``(m_t, context)``: the new memory (B, N, d), to pass to the next step, and the
            context for :meth:`sample` / :meth:`loss` (its ``lst`` standardised).
        """
        check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        lst = self.standardize_lst(lst)
        state, readout = self.memory(lst, memory)
        return state, ImagineContext(lst, readout)

    # ------------------------------------------------------------------------------------------
    # Training objective
    # ------------------------------------------------------------------------------------------

    def loss(
        self,
        lst: Tensor,
        readout: Tensor,
        target: Tensor,
        *,
        generator: torch.Generator | None = None,
        u: Tensor | None = None,
        noise: Tensor | None = None,
        drop_mask: Tensor | None = None,
    ) -> Tensor:
        """The completion loss toward the teacher's tokens.

        RF (eq. 6): draw ``u`` and noise ``X_0``, regress ``v_theta(X(u), u, C_t(u))`` on
        ``S* - X_0``; in training mode each sample's condition is dropped with probability
        ``p_drop``. With ``imagine.flow_draws`` K > 1 (and neither ``u`` nor ``noise`` given)
        each target gets K independent draws of ``u``, ``X_0`` and the dropout, and the loss is
        their mean. FiLM-only has none (:class:`InvalidInputError`).

        Args:
            lst: (B, N, d) current LST ``T_t``.
            readout: (B, N, d) aligned memory ``m_bar_t`` (``context.readout``).
            target: (B, M, d) ``S*_t``.
            generator: randomness for ``u``, the noise and the dropout mask.
            u: (B,) flow progress to use instead of drawing it.
            noise: (B, M, d) ``X_0`` to use instead of drawing it.
            drop_mask: (B,) bool, the samples whose condition is dropped, instead of drawing
                it; drawing happens only in training mode (eval mode drops nothing).

        Returns:
            () scalar loss.
        """
        b = check_tokens("lst", lst, tokens=self.num_tokens, dim=self.dim)
        check_tokens("readout", readout, tokens=self.num_tokens, dim=self.dim, batch=b)
        check_tokens(
            "target", target, tokens=self.num_scene_tokens, dim=self.dim, batch=b, tokens_symbol="M"
        )
        if self.dit is None:
            raise InvalidInputError(
                "the film_only ablation has no completion loss: its readout learns from the "
                "policy's loss (lifd train policy, staged or joint)"
            )
        target = self.to_flow_space(target)
        device = lst.device
        draws = self.config.imagine.flow_draws
        if draws > 1 and u is None and noise is None:
            # K draws of (u, X_0) per target: the batch repeated K times (sample i's copies at
            # i, i + B, ...); a given drop mask applies to every copy of its sample.
            lst, readout, target = (x.repeat(draws, 1, 1) for x in (lst, readout, target))
            if drop_mask is not None:
                check_batch_vector("drop_mask", drop_mask, b)
                drop_mask = drop_mask.repeat(draws)
            b *= draws
        if u is None:
            u = sample_flow_time(
                b, self.config.imagine.u_sampling, generator=generator, device=device
            )
        check_batch_vector("u", u, b)
        u = u.to(lst.dtype)
        if noise is None:
            noise = torch.randn(
                target.shape, generator=generator, device=device, dtype=target.dtype
            )
        elif noise.shape != target.shape:
            raise ShapeError(f"noise must have the shape of target, {tuple(target.shape)}")
        if drop_mask is None and self.training and self.config.imagine.p_drop > 0.0:
            drop_mask = dropout_mask(
                b, self.config.imagine.p_drop, generator=generator, device=device
            )
        temb = self.time(u)  # (B, d)
        cond = self.fusion(lst, readout, u, temb)  # (B, N, d)
        if drop_mask is not None:
            cond = self.fusion.drop(cond, drop_mask)
        velocity = self.dit(interpolate(noise, target, u), temb, cond)
        return rf_loss(velocity, noise, target)

    # ------------------------------------------------------------------------------------------
    # Inference
    # ------------------------------------------------------------------------------------------

    def sample(
        self,
        context: ImagineContext,
        steps: int | None = None,
        cfg_weight: float | None = None,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """Complete the scene tokens: J Euler steps of the guided field from noise to u = 1.

        Args:
            context: the observation's context from :meth:`step`.
            steps: J; default ``imagine.euler_steps``.
            cfg_weight: w; default ``imagine.cfg_weight`` (0 under ``no_cfg``, which rejects
                any other value).
            generator: randomness for the start noise (reproducible from its seed).
            noise: (B, M, d) start ``X_0`` instead of drawing it.

        Returns:
            (B, M, d) ``S_hat_t``, without gradient (computed in inference mode, returned as an
            ordinary tensor).
        """
        b = self._check_context(context)
        j_steps, w = self._sampling_args(steps, cfg_weight)
        with torch.inference_mode():
            if self.readout is not None:
                out = self._film_readout(context.lst, context.readout)
            else:
                x0 = self._start_noise(b, context.lst, generator, noise)
                out = self._sample_fast(context, x0, j_steps, w)
            out = self.from_flow_space(out)
        return out.clone()

    def sample_naive(
        self,
        context: ImagineContext,
        steps: int | None = None,
        cfg_weight: float | None = None,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """The reference sampler: the same result as :meth:`sample`, computed the plain way.

        Every step evaluates eq. 4 from ``T_t`` and ``m_bar_t`` (FiLM projections included),
        every block projects its own keys and values, and the conditional and unconditional
        fields are two separate passes. Arguments and result as :meth:`sample` (also in
        inference mode, so that the benchmark compares the algorithms only).
        """
        b = self._check_context(context)
        j_steps, w = self._sampling_args(steps, cfg_weight)
        with torch.inference_mode():
            if self.readout is not None:
                out = self._film_readout(context.lst, context.readout)
            else:
                x0 = self._start_noise(b, context.lst, generator, noise)
                out = self._sample_naive(context, x0, j_steps, w)
            out = self.from_flow_space(out)
        return out.clone()

    def _sample_fast(self, context: ImagineContext, x0: Tensor, j_steps: int, w: float) -> Tensor:
        assert self.dit is not None
        dit, fusion = self.dit, self.fusion
        b = x0.shape[0]
        grid = euler_grid(j_steps).to(device=x0.device, dtype=x0.dtype)  # (J,)
        temb = self.time(grid)  # (J, d)
        mods = dit.modulations(temb)  # (J, 4L+2, d)
        coeffs = fusion.coefficients(grid, temb)  # each (J, d)
        proj = fusion.project(context.lst, context.readout)  # each (B, N, d), once
        weight, bias = dit.stacked_kv()  # (2Ld, d), (2Ld,)
        # Token-independent part of every block's keys/values at every step: W c(u_j) + beta.
        offsets = torch.addmm(bias, coeffs.offset, weight.T)  # (J, 2Ld)
        guided = w != 0.0
        n, width = self.num_tokens, weight.shape[0]
        rows = 2 * b if guided else b
        kv = torch.empty(rows, n, width, device=x0.device, dtype=x0.dtype)  # (rows, N, 2Ld)
        if guided:
            # The null condition depends on neither u nor the observation: project it once.
            kv[b:] = torch.addmm(bias, fusion.null.to(x0.dtype), weight.T)
        kv_cond = kv[:b].view(b * n, width)  # contiguous: the first b rows
        kv_blocks = dit.split_stacked_kv(kv)  # L (rows, H, N, d/H) views, refilled per step

        def field(x: Tensor, j: int, _u: float) -> Tensor:
            a_vis = None if coeffs.vis is None else coeffs.vis[j : j + 1]
            a_mem = None if coeffs.mem is None else coeffs.mem[j : j + 1]
            combined = fusion.combine(proj, a_vis, a_mem)  # (B, N, d), offset left out
            torch.addmm(offsets[j], combined.view(b * n, -1), weight.T, out=kv_cond)
            xs = torch.cat((x, x)) if guided else x  # (rows, M, d)
            v = dit.forward_kv(xs, mods[j : j + 1], kv_blocks)
            return cfg_combine(v[:b], v[b:], w) if guided else v

        return euler_integrate(field, x0, j_steps)

    def _sample_naive(self, context: ImagineContext, x0: Tensor, j_steps: int, w: float) -> Tensor:
        assert self.dit is not None
        dit = self.dit
        b = x0.shape[0]

        def field(x: Tensor, _j: int, u: float) -> Tensor:
            us = torch.full((b,), u, device=x.device, dtype=x.dtype)
            temb = self.time(us)
            cond = self.fusion(context.lst, context.readout, us, temb)
            v_cond: Tensor = dit(x, temb, cond)
            if w == 0.0:
                return v_cond
            v_uncond = dit(x, temb, self.fusion.null_condition(b))
            return cfg_combine(v_cond, v_uncond, w)

        return euler_integrate(field, x0, j_steps)

    def velocity(self, x: Tensor, u: Tensor, context: ImagineContext) -> Tensor:
        """The conditional field ``v_theta(X, u, C_t(u))`` (reference path, with gradient).

        Args:
            x: (B, M, d) token state.
            u: (B,) flow progress.
            context: the observation's context.

        Returns:
            (B, M, d).
        """
        b = self._check_context(context)
        check_tokens("x", x, tokens=self.num_scene_tokens, dim=self.dim, batch=b, tokens_symbol="M")
        check_batch_vector("u", u, b)
        if self.dit is None:
            raise InvalidInputError("the film_only ablation has no velocity field")
        temb = self.time(u)
        out: Tensor = self.dit(x, temb, self.fusion(context.lst, context.readout, u, temb))
        return out

    def film_scene(self, context: ImagineContext) -> Tensor:
        """The FiLM-only scene tokens with gradient (what :meth:`sample` returns without it).

        Args:
            context: the observation's context from :meth:`step`.

        Returns:
            (B, M, d) the readout of the fused condition, mapped by the target statistics.
        """
        self._check_context(context)
        if self.readout is None:
            raise InvalidInputError("film_scene needs the film_only ablation (it has a readout)")
        return self.from_flow_space(self._film_readout(context.lst, context.readout))

    # ------------------------------------------------------------------------------------------

    def _film_readout(self, lst: Tensor, readout: Tensor) -> Tensor:
        assert self.readout is not None
        u = torch.full((lst.shape[0],), FILM_ONLY_U, device=lst.device, dtype=lst.dtype)
        temb = self.time(u)
        cond = self.fusion(lst, readout, u, temb)
        out: Tensor = self.readout(temb[:1], cond)
        return out

    def _sampling_args(self, steps: int | None, cfg_weight: float | None) -> tuple[int, float]:
        j = self.config.imagine.euler_steps if steps is None else int(steps)
        if j < 1:
            raise InvalidInputError(f"steps must be >= 1, got {steps}")
        if cfg_weight is None:
            w = self.config.guidance_weight
        else:
            w = float(cfg_weight)
            if w < 0.0:
                raise InvalidInputError(f"cfg_weight must be >= 0, got {cfg_weight}")
            if self.config.ablation.no_cfg and w != 0.0:
                raise InvalidInputError(
                    f"the no_cfg ablation samples the conditional field only; cfg_weight {w} "
                    "would bring guidance back"
                )
        return j, w

    def _start_noise(
        self, batch: int, like: Tensor, generator: torch.Generator | None, noise: Tensor | None
    ) -> Tensor:
        shape = (batch, self.num_scene_tokens, self.dim)
        if noise is None:
            return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)
        if tuple(noise.shape) != shape:
            raise ShapeError(f"noise must be (B, M, d) = {shape}, got {tuple(noise.shape)}")
        out: Tensor = noise.to(like.dtype)
        return out

    def _check_context(self, context: ImagineContext) -> int:
        b = check_tokens("context.lst", context.lst, tokens=self.num_tokens, dim=self.dim)
        check_tokens(
            "context.readout", context.readout, tokens=self.num_tokens, dim=self.dim, batch=b
        )
        return b
