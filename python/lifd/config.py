"""Typed configuration of the whole LIFD model: sections, presets, files and overrides.

A :class:`LifdConfig` composes one frozen dataclass per part of the pipeline (``encoder``,
``teacher``, ``imagine``, ``focus``, ``policy``), the ablation switches of paper Table II
(``ablation``), the Scene Contradiction Index protocol (``sci``) and the optimisation settings
(``train``). Every field has a type and a default; construction coerces ints to floats and lists
to tuples where the field asks for them, then checks every range, so an invalid config cannot
exist. Errors are :class:`lifd.errors.ConfigError` and name the field path (``imagine.alpha_min``).

Three presets ship (:data:`PRESETS`): ``tiny`` (CPU: tests and the demo), ``base`` (one GPU; the
defaults of docs/design.md §2, also what ``LifdConfig()`` gives) and ``paper`` (the VGGT-1B
backbone). Files are YAML or JSON; a file may name a ``preset`` and override only some fields::

    preset: tiny
    imagine:
      dit_depth: 3

Comments beside the fields say where each default comes from: "paper" (the paper,
docs/paper.md), "design" (docs/design.md, the project's reading of the paper), "VGGT" (the
VGGT-1B architecture) or "ours" (the paper is silent and we chose).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import reprlib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import yaml

from lifd.errors import ConfigError
from lifd.files import write_text_atomic

__all__ = [
    "PAPER_EXACT",
    "PRESETS",
    "PROFILES",
    "AblationConfig",
    "ConfigSection",
    "EncoderConfig",
    "FocusConfig",
    "ImagineConfig",
    "LifdConfig",
    "PolicyConfig",
    "SciConfig",
    "TeacherConfig",
    "TrainConfig",
    "apply_overrides",
    "from_dict",
    "load",
    "preset",
    "profile",
    "save",
    "to_dict",
]

PRESETS: tuple[str, ...] = ("tiny", "base", "paper")
"""Names accepted by :func:`preset`."""

_SectionT = TypeVar("_SectionT", bound="ConfigSection")

# The seven training views of paper appendix B, anchor first.
_VIEWS: tuple[str, ...] = ("front", "top", "back", "left", "right", "front_left", "front_right")


# --------------------------------------------------------------------------------------------
# Values in error messages: bounded, whatever a file or an override holds.
# --------------------------------------------------------------------------------------------

_SHOWN_CHARS = 200
"""The most characters of one value that an error message shows."""

_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = 120


def _show(value: object) -> str:
    """``repr(value)`` cut to a few hundred characters (containers, strings and ints alike)."""
    try:
        text = _REPR.repr(value)
    except ValueError:  # an int too long for str(), which reprlib still converts whole
        text = f"<{type(value).__name__} too long to show>"
    if len(text) > _SHOWN_CHARS:
        text = text[: _SHOWN_CHARS - 3] + "..."
    return text


# --------------------------------------------------------------------------------------------
# Field typing: the one place that knows which Python values a field type accepts.
# --------------------------------------------------------------------------------------------


_FIELD_TYPES: dict[type, dict[str, object]] = {}


def _field_types(cls: type[ConfigSection]) -> dict[str, object]:
    # `from __future__ import annotations` leaves dataclass field types as strings;
    # get_type_hints resolves them against this module (once per class).
    hints = _FIELD_TYPES.get(cls)
    if hints is None:
        hints = _FIELD_TYPES[cls] = typing.get_type_hints(cls)
    return hints


def _describe(tp: object) -> str:
    """Name a field type the way error messages show it."""
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(choice) for choice in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"a list of {_describe(typing.get_args(tp)[0])}"
    if tp is bool:
        return "a bool (true/false)"
    if isinstance(tp, type):
        article = "an" if tp.__name__[0] in "aeiouAEIOU" else "a"
        return f"{article} {tp.__name__}"
    return repr(tp)


def _coerce(value: object, tp: object, path: str) -> object:
    """Check ``value`` against the field type ``tp`` and return it in canonical form.

    Canonical forms: ints stay ints, a float field turns an int into a float, a tuple field turns
    a list into a tuple. A bool is never accepted as an int or a float.

    Raises:
        ConfigError: The value does not fit the type, or a float is not finite.
        TypeError: ``tp`` is a type this module does not support (a bug in a field declaration).
    """
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise ConfigError(f"{path} must be a finite number, got {_show(value)}")
            return number
    elif tp is str:
        if isinstance(value, str):
            return value
    elif origin is Literal:
        if isinstance(value, str) and value in typing.get_args(tp):
            return value
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            item_type = typing.get_args(tp)[0]
            return tuple(_coerce(item, item_type, f"{path}[{i}]") for i, item in enumerate(value))
    elif isinstance(tp, type) and issubclass(tp, ConfigSection):
        if isinstance(value, tp):
            return value
    else:
        raise TypeError(f"lifd.config cannot check fields of type {tp!r} ({path})")
    hint = ""
    if tp is float and isinstance(value, str) and _parses_as_float(value):
        hint = " (YAML 1.1 reads a number without a dot, like 1e-4, as a string: write 1.0e-4)"
    raise ConfigError(
        f"{path} must be {_describe(tp)}, got {type(value).__name__} {_show(value)}{hint}"
    )


def _parses_as_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConfigSection:
    """Base of every config dataclass: type coercion and range checks on construction.

    Subclasses are frozen, keyword-only dataclasses whose fields all have defaults. They set
    :attr:`SECTION` to their key in :class:`LifdConfig`, so that errors name the full field path,
    and override :meth:`_validate` with their range checks. Change a field with
    :func:`dataclasses.replace`, which validates the result again.
    """

    SECTION: ClassVar[str] = ""

    def __post_init__(self) -> None:
        """Coerce every field to its declared type, then check ranges.

        Raises:
            ConfigError: A field has the wrong type or an out-of-range value.
        """
        hints = _field_types(type(self))
        for f in dataclasses.fields(self):
            value = _coerce(getattr(self, f.name), hints[f.name], self._path(f.name))
            object.__setattr__(self, f.name, value)
        self._validate()

    def _validate(self) -> None:
        """Check value ranges and relations between fields (each section overrides this)."""

    def _path(self, name: str) -> str:
        return f"{self.SECTION}.{name}" if self.SECTION else name

    def _require(self, ok: bool, name: str, requirement: str) -> None:
        if not ok:
            raise ConfigError(f"{self._path(name)} {requirement}, got {_show(getattr(self, name))}")

    def _positive(self, *names: str) -> None:
        for name in names:
            self._require(getattr(self, name) > 0, name, "must be > 0")

    def _non_negative(self, *names: str) -> None:
        for name in names:
            self._require(getattr(self, name) >= 0, name, "must be >= 0")

    def _steps(self, name: str) -> None:
        """Check that a tuple of step indices is non-empty, non-negative and increasing."""
        steps: tuple[int, ...] = getattr(self, name)
        self._require(len(steps) > 0, name, "must not be empty")
        self._require(all(s >= 0 for s in steps), name, "must hold steps >= 0")
        self._require(
            all(a < b for a, b in itertools.pairwise(steps)), name, "must be strictly increasing"
        )


@dataclass(frozen=True, kw_only=True)
class EncoderConfig(ConfigSection):
    """The Look encoder ``E`` (GeoVGGT-R): a VGGT-style transformer adapted with LoRA (stage 1).

    The architecture follows VGGT: a DINOv2-style patch embedding with its own blocks and register
    tokens, then ``depth`` pairs of frame-wise and global attention blocks, then camera, depth,
    point-map and track heads used for geometric supervision (paper eq. 9-11). The deployed
    output is the LST: the final patch tokens projected to ``lst_dim``; there are
    ``num_tokens = (image_size / patch_size) ** 2`` of them per view.
    """

    SECTION: ClassVar[str] = "encoder"

    # Side of the square RGB input in pixels (paper: one 224x224 RGB per step; design: 224).
    # Any multiple of patch_size works for a VGGT backbone: N = (image_size / 14)^2 tokens.
    image_size: int = 224
    # Side in pixels of the training resolution the patch embedding's positional table is
    # sized for; 0 means image_size. VGGT-1B's checkpoint was trained at 518 (a 37 x 37
    # table): its presets keep 518 here so the official weights load, and inputs of another
    # size interpolate the table (bicubic, as DINOv2 and VGGT do).
    pos_embed_size: int = 0
    patch_size: int = 14
    # Backbone width C (VGGT-1B: 1024). The DPT and camera heads read 2C channels: VGGT
    # concatenates the frame-block and global-block outputs of each layer.
    embed_dim: int = 384
    # Alternating-attention depth: pairs of one frame block and one global block, as VGGT's
    # aa_order = (frame, global) with aa_block_size 1 (VGGT-1B: 24 pairs, 48 blocks).
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    # Register tokens, both in the patch embedding and per frame in the aggregator (VGGT: 4).
    num_register_tokens: int = 4
    # Blocks of the DINOv2-style patch embedding (VGGT-1B: 24, ViT-L/14).
    patch_embed_depth: int = 12
    # Camera head trunk blocks (VGGT-1B: 4); its heads equal num_heads, as in VGGT.
    camera_trunk_depth: int = 4
    # DPT heads for depth and point maps (VGGT-1B: 256 features, channels (256, 512, 1024, 1024)
    # read at aggregator layers (4, 11, 17, 23)).
    dpt_features: int = 128
    dpt_out_channels: tuple[int, ...] = (96, 192, 384, 384)
    dpt_layers: tuple[int, ...] = (2, 5, 8, 11)
    # Track head (VGGT-1B: 128 features, tracker hidden 384, 7 correlation levels, radius 4,
    # 4 iterations); its feature extractor shares dpt_out_channels and dpt_layers.
    track_features: int = 64
    track_hidden: int = 192
    track_corr_levels: int = 4
    track_corr_radius: int = 3
    track_iters: int = 4
    # LoRA adapters on the backbone's linear layers (paper: "LoRA-adapting"; rank, alpha and
    # dropout are ours). Rank 0 disables the adapters. Scale = lora_alpha / lora_rank.
    lora_rank: int = 8
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    # Module-name suffixes inside ``aggregator`` (patch embedding and frame/global blocks) that
    # get adapters: the attention and MLP projections.
    lora_targets: tuple[str, ...] = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
    # d: LST width after the linear projection of the final patch tokens (design: 256). Every
    # later stage (teacher, memory, DiT, slots) works at this width.
    lst_dim: int = 256
    # Encoder loss (paper eq. 9): weight of the track loss (ours, VGGT's 0.05), of the dense
    # confidence regulariser lambda_conf > 0 (ours) and the camera Huber threshold delta (ours).
    lambda_track: float = 0.05
    lambda_conf: float = 0.2
    huber_delta: float = 1.0
    # Backbone checkpoint (a VGGT state_dict file) to start from; "" means random init.
    weights: str = ""

    @property
    def grid_size(self) -> int:
        """Patches along each image side, ``image_size // patch_size``."""
        return self.image_size // self.patch_size

    @property
    def num_tokens(self) -> int:
        """N: LST tokens per view, the number of patches."""
        return self.grid_size**2

    def _validate(self) -> None:
        self._positive(
            "image_size",
            "patch_size",
            "embed_dim",
            "depth",
            "num_heads",
            "mlp_ratio",
            "patch_embed_depth",
            "camera_trunk_depth",
            "dpt_features",
            "track_features",
            "track_hidden",
            "track_corr_levels",
            "track_corr_radius",
            "track_iters",
            "lora_alpha",
            "lst_dim",
            "lambda_conf",
            "huber_delta",
        )
        self._non_negative("num_register_tokens", "lora_rank", "lambda_track", "pos_embed_size")
        self._require(
            self.pos_embed_size % self.patch_size == 0,
            "pos_embed_size",
            f"must be 0 or divisible by encoder.patch_size ({self.patch_size})",
        )
        self._require(
            self.image_size % self.patch_size == 0,
            "image_size",
            f"must be divisible by encoder.patch_size ({self.patch_size})",
        )
        self._require(
            self.embed_dim % self.num_heads == 0,
            "embed_dim",
            f"must be divisible by encoder.num_heads ({self.num_heads})",
        )
        self._require(0.0 <= self.lora_dropout < 1.0, "lora_dropout", "must be in [0, 1)")
        self._require(
            bool(self.lora_targets) and all(t.strip(".") == t and t for t in self.lora_targets),
            "lora_targets",
            "must list non-empty module-name suffixes such as 'attn.qkv'",
        )
        self._require(len(self.dpt_out_channels) == 4, "dpt_out_channels", "must hold 4 values")
        self._require(
            all(c > 0 for c in self.dpt_out_channels), "dpt_out_channels", "must all be > 0"
        )
        self._require(len(self.dpt_layers) == 4, "dpt_layers", "must hold 4 layer indices")
        self._steps("dpt_layers")
        self._require(
            self.dpt_layers[-1] < self.depth,
            "dpt_layers",
            f"must index layers below encoder.depth ({self.depth})",
        )


@dataclass(frozen=True, kw_only=True)
class TeacherConfig(ConfigSection):
    """The Look teacher ``A_phi``: a learned-query aggregator with an EMA target (stage 2).

    ``M`` learned queries alternate cross-attention to the encoded views and self-attention
    (paper eq. 12) for ``depth`` blocks; two anchor-containing view subsets are aligned by the
    symmetric self-distillation loss of eq. 2 with an online predictor ``h_phi`` and an EMA target.
    The EMA copy supplies the scene-token targets ``S*_t`` of shape ``(M, d)``.
    """

    SECTION: ClassVar[str] = "teacher"

    # M: GST / teacher query count (design: 64). Fixed so the target size does not change with
    # the number of support views (paper section III-A).
    num_queries: int = 64
    # L_agg: aggregator blocks, each cross- then self-attention (design: 4).
    depth: int = 4
    # Attention heads (ours); must divide encoder.lst_dim. The blocks are exactly eq. 12:
    # cross-attention then self-attention, each pre-norm with a residual, no feed-forward.
    num_heads: int = 8
    # Hidden width of the online predictor MLP h_phi (ours, BYOL-style).
    predictor_hidden: int = 512
    # Amplitude of the fixed patch-position code added to the cross-attention keys (ours; 0 turns
    # it off). Without it the queries' attention over all view tokens starts uniform and S*
    # loses where objects are (docs/experiments.md).
    key_position_scale: float = 10.0
    # Training views, anchor (the policy camera) first; n = len(view_names) = 7 (paper
    # appendix B). Subsets always contain the anchor; curriculum level k adds k - 1 support views
    # (paper eq. 13).
    view_names: tuple[str, ...] = _VIEWS
    # EMA coefficient beta, scheduled from start to end by a cosine schedule (paper appendix B:
    # [0.99, 0.999]; the cosine shape is docs/design.md's reading).
    ema_beta_start: float = 0.99
    ema_beta_end: float = 0.999

    @property
    def num_views(self) -> int:
        """n: the number of training views, anchor included."""
        return len(self.view_names)

    @property
    def anchor_view(self) -> str:
        """The anchor (policy) view, the first of :attr:`view_names`."""
        return self.view_names[0]

    def _validate(self) -> None:
        self._positive("num_queries", "depth", "num_heads", "predictor_hidden")
        self._require(
            len(self.view_names) >= 2, "view_names", "must name the anchor and >= 1 support view"
        )
        self._require(all(self.view_names), "view_names", "must not hold empty names")
        self._require(
            len(set(self.view_names)) == len(self.view_names), "view_names", "must be unique"
        )
        self._non_negative("key_position_scale")
        self._require(0.0 < self.ema_beta_start < 1.0, "ema_beta_start", "must be in (0, 1)")
        self._require(0.0 < self.ema_beta_end < 1.0, "ema_beta_end", "must be in (0, 1)")
        self._require(
            self.ema_beta_start <= self.ema_beta_end,
            "ema_beta_start",
            f"must be <= teacher.ema_beta_end ({self.ema_beta_end})",
        )


@dataclass(frozen=True, kw_only=True)
class ImagineConfig(ConfigSection):
    """Imagine: recurrent memory, FiLM fusion, a DiT with AGCA and rectified flow (stage 3).

    ``m_t = GRU(T_t, m_{t-1})`` is one GRU cell shared across the N tokens; memory-to-LST
    attention aligns it with the current LST; ``C_t(u) = alpha(u) FiLM_vis(T_t) + (1 - alpha(u))
    FiLM_mem(m_bar_t)`` with ``alpha(u) = alpha_min + u (alpha_max - alpha_min)`` (paper eq. 4)
    conditions every DiT block through Anchor-Guided Cross-Attention; the DiT's velocity field is
    trained with the rectified-flow loss (eq. 6) toward ``S*_t`` and integrated with CFG by Euler
    steps at inference.
    """

    SECTION: ClassVar[str] = "imagine"

    # alpha(u) bounds; paper requires 0 <= alpha_min <= alpha_max <= 1 (design: 0.2, 0.8).
    alpha_min: float = 0.2
    alpha_max: float = 0.8
    # DiT depth / heads (design: 6 / 8). Blocks: AdaLN(u) self-attention, AGCA, feedforward.
    dit_depth: int = 6
    dit_heads: int = 8
    mlp_ratio: float = 4.0
    # Heads of the memory-to-LST attention Attn(m_t, T_t, T_t) (ours).
    memory_heads: int = 8
    # Width of the sinusoidal flow-time features fed to f_time (ours).
    time_embed_dim: int = 256
    # Amplitude of the fixed patch-position code added to both FiLM streams' projections, so
    # AGCA's keys know where each token sits (ours; 0 turns it off; see lifd.imagine.fusion).
    position_scale: float = 1.0
    # Condition dropout: with this probability C is replaced by a learned null condition
    # (design: 0.1).
    p_drop: float = 0.1
    # CFG weight w in v = v_c + w (v_c - v_u) (design: 1.5; 0 gives the conditional field).
    cfg_weight: float = 1.5
    # J: Euler steps from u = 0 to u = 1 at inference (paper: 50 by default; 35 and 20 timed).
    euler_steps: int = 50
    # Sampling of the flow progress u during training (design: uniform on [0, 1] unless a
    # config says otherwise; "logit_normal" is the offered alternative).
    u_sampling: Literal["uniform", "logit_normal"] = "uniform"
    # (u, X_0) draws per target and training step (ours): eq. 6's expectation over u and the
    # noise estimated from this many draws instead of one, for less gradient noise when a batch
    # holds few targets (the tiny preset: a CPU batch has ~26; see lifd.imagine.model).
    flow_draws: int = 1

    def _validate(self) -> None:
        self._require(0.0 <= self.alpha_min <= 1.0, "alpha_min", "must be in [0, 1]")
        self._require(0.0 <= self.alpha_max <= 1.0, "alpha_max", "must be in [0, 1]")
        self._require(
            self.alpha_min <= self.alpha_max,
            "alpha_min",
            f"must be <= imagine.alpha_max ({self.alpha_max})",
        )
        self._positive(
            "dit_depth",
            "dit_heads",
            "mlp_ratio",
            "memory_heads",
            "time_embed_dim",
            "euler_steps",
            "flow_draws",
        )
        self._require(self.time_embed_dim % 2 == 0, "time_embed_dim", "must be even (sin, cos)")
        self._require(0.0 <= self.p_drop < 1.0, "p_drop", "must be in [0, 1)")
        self._non_negative("cfg_weight", "position_scale")


@dataclass(frozen=True, kw_only=True)
class FocusConfig(ConfigSection):
    """Focus: slot attention over the completed scene tokens (stage 4, paper eq. 16-18).

    Slots start from a scene-conditioned Gaussian, attend with a softmax over slots (not tokens),
    take the weighted mean of values stabilised by ``eps_attn`` and are updated by a GRU plus a
    residual MLP, ``iterations`` times. Output ``Z_t`` has shape ``(num_slots, d)``.
    """

    SECTION: ClassVar[str] = "focus"

    # K_s: number of slots (design: 8).
    num_slots: int = 8
    # L_s: slot-attention iterations (design: 3).
    iterations: int = 3
    # epsilon_attn > 0 in the weighted mean of eq. 17 (ours: 1e-8, as Locatello et al.).
    eps_attn: float = 1e-8
    # Hidden width of the residual MLP f_res, and of the global-readout MLP that replaces the
    # slots in the no_slots ablation (ours).
    mlp_hidden: int = 512
    # Weight of an auxiliary loss while Focus trains (ours; lifd.train.policy): a linear map from
    # vec(Z_t) must reconstruct the standardised scene tokens (mean squared error per element),
    # so the slots keep what the completed scene says about where things are. The paper trains
    # the slots from the policy loss alone: 0 (docs/experiments.md has the comparison).
    reconstruction_weight: float = 1.0

    def _validate(self) -> None:
        self._positive("num_slots", "iterations", "eps_attn", "mlp_hidden")
        self._non_negative("reconstruction_weight")


@dataclass(frozen=True, kw_only=True)
class PolicyConfig(ConfigSection):
    """Do: the MLP policy ``A_t = pi_psi([vec(Z_t); P_t; e_L])`` (stage 5, paper eq. 7-8).

    Trained with an L1 loss to the demonstrated action plus ``lambda_tv`` times the squared
    difference between consecutive predicted actions.
    """

    SECTION: ClassVar[str] = "policy"

    # Hidden layer widths of the MLP (ours).
    hidden_sizes: tuple[int, ...] = (512, 512)
    # UR5e action: TCP position (3) + rotation vector (3) + gripper opening (1) (docs/design.md §8).
    # MetaWorld uses 4 (delta xyz + gripper).
    action_dim: int = 7
    # UR5e proprioception: joint positions (6) + TCP pose (6) + gripper opening (1)
    # (docs/design.md §8). MetaWorld uses 4 (hand position + gripper state).
    proprio_dim: int = 13
    # e_L width: all-MiniLM-L6-v2 sentence embeddings, frozen and cached (design: 384).
    language_dim: int = 384
    language_encoder: str = "all-MiniLM-L6-v2"
    # lambda_tv >= 0: temporal-smoothness weight (design: 0.01).
    lambda_tv: float = 0.01
    # How the network codes actions (ours; lifd.do.actions): "absolute" as the environment takes
    # them, or "tcp_relative" (UR5e): position relative to the TCP position found in the
    # proprioception at tcp_index (rotation vector after it). gripper_levels: the commands the
    # last action component snaps to (empty: continuous); set from the demos by training.
    action_coding: Literal["absolute", "tcp_relative"] = "absolute"
    tcp_index: int = 6
    gripper_levels: tuple[float, ...] = ()
    # Action chunking (ours; lifd.do.policy): the head predicts the next `chunk` actions of
    # every step (all in the coding of the step's own proprioception), eq. 8's L1 covers them
    # all, and the stateful policy executes the average of every prediction made for the
    # current step (temporal ensembling), the prediction made i steps ago weighted
    # exp(-ensemble_decay * i). 1 is eq. 7 as written: one action per step; ACT and Diffusion
    # Policy predict 8-100 steps ahead. A decay of 1 weighs the newest prediction most (1, then
    # 0.37, 0.14, ...), so the corrections DART demos teach are not damped by the lag of a plain
    # average (docs/experiments.md has the measurements behind both defaults).
    chunk: int = 8
    ensemble_decay: float = 1.0
    # The gripper classification head (ours; lifd.do.policy): trainers that read a demo store's
    # few-valued gripper commands (lifd demo) set gripper_levels from them and the head scores
    # the levels. False keeps eq. 7's regression head for every action component.
    gripper_head: bool = True

    def _validate(self) -> None:
        self._require(len(self.hidden_sizes) > 0, "hidden_sizes", "must not be empty")
        self._positive("chunk")
        self._require(
            math.isfinite(self.ensemble_decay), "ensemble_decay", "must be a finite number"
        )
        self._require(all(h > 0 for h in self.hidden_sizes), "hidden_sizes", "must all be > 0")
        self._positive("action_dim", "language_dim")
        self._non_negative("proprio_dim", "lambda_tv")
        self._require(bool(self.language_encoder), "language_encoder", "must not be empty")
        if self.action_coding == "tcp_relative":
            self._require(
                0 <= self.tcp_index <= self.proprio_dim - 6,
                "tcp_index",
                f"must leave room for a TCP position and rotation vector in the "
                f"{self.proprio_dim} proprioception values",
            )
            self._require(self.action_dim >= 3, "action_dim", "must be >= 3 for tcp_relative")


@dataclass(frozen=True, kw_only=True)
class AblationConfig(ConfigSection):
    """The six ablation switches of paper Table II (docs/design.md §3); all off is the full model.

    Combinations that leave a part with nothing to do are rejected: ``no_anchor`` with
    ``no_memory`` (AGCA would see neither the current view nor memory) and ``film_only`` with
    ``no_cfg`` (without the flow there is no guidance to switch off).
    """

    SECTION: ClassVar[str] = "ablation"

    # Without anchor in AGCA: memory only, alpha(u) == 0.
    no_anchor: bool = False
    # FiLM-only (no RF): the fused condition is read out deterministically to M tokens.
    film_only: bool = False
    # Half-blind teacher: the teacher aggregates the anchor (policy) view only.
    half_blind_teacher: bool = False
    # Without memory in AGCA: current view only, alpha(u) == 1.
    no_memory: bool = False
    # Without slot attention: pooled tokens + MLP instead of slots.
    no_slots: bool = False
    # Without CFG: conditional field only at inference (w = 0); dropout is kept in training.
    no_cfg: bool = False

    def _validate(self) -> None:
        if self.no_anchor and self.no_memory:
            raise ConfigError(
                "ablation.no_anchor and ablation.no_memory cannot both be true: AGCA would see "
                "neither the current view nor memory"
            )
        if self.film_only and self.no_cfg:
            raise ConfigError(
                "ablation.film_only and ablation.no_cfg cannot both be true: FiLM-only has no "
                "flow, so there is no guidance to disable"
            )


@dataclass(frozen=True, kw_only=True)
class SciConfig(ConfigSection):
    """Scene Contradiction Index protocol (paper eq. 19 and appendix B; docs/design.md §4).

    ``SCI = 1 - mean_{t > warmup} c_t``; the ROI-mask summary uses ``SCI_pre`` (mean over
    ``pre_steps``), ``Delta SCI_mask`` (mean over ``mask_steps`` minus ``SCI_pre``) and recovery,
    the first step after ``release_step`` with ``SCI_t <= recovery_tolerance * SCI_pre``.
    """

    SECTION: ClassVar[str] = "sci"

    # W: warm-up steps excluded from the episode SCI (paper: 10).
    warmup: int = 10
    # Steps averaged into SCI_pre (paper: {0, 4, 8}).
    pre_steps: tuple[int, ...] = (0, 4, 8)
    # Steps averaged during the ROI mask (paper: {12, 16, 20, 24}; the mask covers 12-24).
    mask_steps: tuple[int, ...] = (12, 16, 20, 24)
    # Last masked step; recovery is searched after it and T_rec = t_recover - release_step.
    release_step: int = 24
    # Recovery threshold factor on SCI_pre (paper: 1.2).
    recovery_tolerance: float = 1.2

    def _validate(self) -> None:
        self._non_negative("warmup", "release_step")
        self._steps("pre_steps")
        self._steps("mask_steps")
        self._require(
            self.pre_steps[-1] < self.mask_steps[0],
            "pre_steps",
            f"must all come before the first of sci.mask_steps ({self.mask_steps[0]})",
        )
        self._require(
            self.release_step >= self.mask_steps[-1],
            "release_step",
            f"must be >= the last of sci.mask_steps ({self.mask_steps[-1]})",
        )
        self._positive("recovery_tolerance")


@dataclass(frozen=True, kw_only=True)
class TrainConfig(ConfigSection):
    """Optimisation settings shared by the training schedules (paper section III-D).

    ``staged`` trains encoder, teacher, Imagine and Focus + Do one after another, freezing each;
    ``joint`` keeps the encoder frozen and optimises the rest together under the sum of losses.
    """

    SECTION: ClassVar[str] = "train"

    schedule: Literal["staged", "joint"] = "staged"
    seed: int = 0
    batch_size: int = 32
    # AdamW learning rate and weight decay (ours).
    lr: float = 1e-4
    weight_decay: float = 0.01
    # Linear learning-rate warm-up steps, then cosine decay (ours).
    warmup_steps: int = 1000
    # Gradient-norm clip; 0 disables clipping (ours).
    grad_clip: float = 1.0
    # Optimiser steps per trained stage (staged) or in total (joint).
    steps: int = 50_000
    # Length of the observation windows the recurrent memory is trained on (ours).
    window: int = 16
    # Occluded copies of every demo episode in the frames cache: its policy images under one
    # random gray square per step covering U(0, 0.6) of the image, with the unmasked teacher's
    # targets (ours; lifd.train.cache.build_frames). 0 trains on the clean demos only.
    occluded_copies: int = 0
    # The token standardisations (ours; lifd.train.statistics): the condition (LST), target
    # (S*) and scene (Ŝ) statistics the trainers set. False leaves all three the identity.
    standardize_tokens: bool = True

    def _validate(self) -> None:
        self._non_negative("seed", "weight_decay", "warmup_steps", "grad_clip", "occluded_copies")
        self._positive("batch_size", "lr", "steps", "window")


@dataclass(frozen=True, kw_only=True)
class LifdConfig(ConfigSection):
    """The whole LIFD configuration: one section per part plus a name.

    ``LifdConfig()`` is the ``base`` preset. Besides the per-section checks, construction checks
    that every attention width divides the LST width ``d``.
    """

    SECTION: ClassVar[str] = ""

    # Run / preset name, written into saved configs.
    name: str = "base"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    imagine: ImagineConfig = field(default_factory=ImagineConfig)
    focus: FocusConfig = field(default_factory=FocusConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    sci: SciConfig = field(default_factory=SciConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def d(self) -> int:
        """d: the token width shared by every stage after the encoder."""
        return self.encoder.lst_dim

    @property
    def num_tokens(self) -> int:
        """N: LST tokens per view."""
        return self.encoder.num_tokens

    @property
    def alpha_bounds(self) -> tuple[float, float]:
        """``(alpha_min, alpha_max)`` after the AGCA ablations.

        ``no_anchor`` forces alpha to 0 (memory only); ``no_memory`` forces it to 1 (current view
        only).
        """
        if self.ablation.no_anchor:
            return (0.0, 0.0)
        if self.ablation.no_memory:
            return (1.0, 1.0)
        return (self.imagine.alpha_min, self.imagine.alpha_max)

    @property
    def guidance_weight(self) -> float:
        """The CFG weight used at inference: 0 under ``no_cfg``, else ``imagine.cfg_weight``."""
        return 0.0 if self.ablation.no_cfg else self.imagine.cfg_weight

    def _validate(self) -> None:
        self._require(bool(self.name.strip()), "name", "must not be empty")
        d = self.encoder.lst_dim
        for path, heads in (
            ("teacher.num_heads", self.teacher.num_heads),
            ("imagine.dit_heads", self.imagine.dit_heads),
            ("imagine.memory_heads", self.imagine.memory_heads),
        ):
            if d % heads:
                raise ConfigError(f"{path} ({heads}) must divide encoder.lst_dim ({d})")


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------


def _tiny() -> LifdConfig:
    # The encoder matches the tiny VGGT reference config (shared/reference/vggt), so its
    # reference weights load into it: 112 px, width 64, 6 pairs, 4 heads, 2 patch-embed blocks.
    return LifdConfig(
        name="tiny",
        encoder=EncoderConfig(
            image_size=112,
            patch_size=14,
            embed_dim=64,
            depth=6,
            num_heads=4,
            num_register_tokens=4,
            patch_embed_depth=2,
            camera_trunk_depth=2,
            dpt_features=32,
            dpt_out_channels=(16, 32, 64, 64),
            dpt_layers=(1, 3, 4, 5),
            track_features=16,
            track_hidden=32,
            track_corr_levels=4,
            track_corr_radius=2,
            track_iters=4,
            lora_rank=4,
            lora_alpha=8.0,
            lst_dim=64,
        ),
        teacher=TeacherConfig(num_queries=16, depth=2, num_heads=4, predictor_hidden=128),
        imagine=ImagineConfig(
            dit_depth=2,
            dit_heads=4,
            memory_heads=4,
            time_embed_dim=64,
            euler_steps=10,
            flow_draws=4,
        ),
        focus=FocusConfig(num_slots=4, iterations=3, mlp_hidden=128),
        policy=PolicyConfig(hidden_sizes=(128, 128)),
        train=TrainConfig(batch_size=8, lr=1e-3, warmup_steps=20, steps=200, window=8),
    )


def _base() -> LifdConfig:
    return LifdConfig(name="base")


def _paper() -> LifdConfig:
    # VGGT-1B backbone (facebook/VGGT-1B): C = 1024, 24 frame/global pairs, 16 heads, patch 14,
    # 4 registers, ViT-L/14 patch embedding with 24 blocks, and its heads' sizes. Input at the
    # paper's resolution, one 224x224 RGB per step (N = 16 x 16 = 256 tokens); 518 px stays
    # only as the positional table's size, the official checkpoint's training resolution (its
    # reference outputs in tests/artifacts/vggt are at that size too).
    return LifdConfig(
        name="paper",
        encoder=EncoderConfig(
            image_size=224,
            pos_embed_size=518,
            patch_size=14,
            embed_dim=1024,
            depth=24,
            num_heads=16,
            num_register_tokens=4,
            patch_embed_depth=24,
            camera_trunk_depth=4,
            dpt_features=256,
            dpt_out_channels=(256, 512, 1024, 1024),
            dpt_layers=(4, 11, 17, 23),
            track_features=128,
            track_hidden=384,
            track_corr_levels=7,
            track_corr_radius=4,
            track_iters=4,
            lora_rank=16,
            lora_alpha=32.0,
        ),
    )


_BUILDERS = {"tiny": _tiny, "base": _base, "paper": _paper}


PAPER_EXACT: tuple[str, ...] = (
    "policy.chunk=1",
    "policy.gripper_head=false",
    "focus.reconstruction_weight=0",
    "train.occluded_copies=0",
    "train.standardize_tokens=false",
    "imagine.position_scale=0",
    "teacher.key_position_scale=0",
    "imagine.flow_draws=1",
)
"""The overrides of the ``paper_exact`` profile: every addition of ours switched off (action
chunks with temporal ensembling, the gripper classification head, the slots' reconstruction
loss, the occluded training copies, the token standardisations, the position codes, several
flow draws per target), leaving the paper's losses and heads. The demos' DART noise is a
setting of the demos, not of the model: `lifd.demo.DemoScale.action_noise` (0 under the
profile, with ``occluded_copies``)."""

PROFILES: dict[str, tuple[str, ...]] = {"paper_exact": PAPER_EXACT}
"""Named override lists (:func:`profile`)."""


def profile(name: str, cfg: LifdConfig | None = None) -> LifdConfig:
    """A config with a named profile's overrides applied (docs/design.md §3).

    Args:
        name: ``paper_exact``.
        cfg: the config to change (default: the ``tiny`` preset).

    Raises:
        ConfigError: an unknown profile.
    """
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return apply_overrides(cfg if cfg is not None else preset("tiny"), list(PROFILES[name]))


def preset(name: str) -> LifdConfig:
    """Build a named preset.

    Args:
        name: One of :data:`PRESETS`: ``"tiny"``, ``"base"`` or ``"paper"``.

    Returns:
        A new validated config whose ``name`` is the preset's name.

    Raises:
        ConfigError: ``name`` is not a preset.
    """
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {_show(name)}; valid presets: {', '.join(PRESETS)}")
    return _BUILDERS[name]()


# --------------------------------------------------------------------------------------------
# Dictionaries
# --------------------------------------------------------------------------------------------


def to_dict(cfg: ConfigSection) -> dict[str, Any]:
    """Convert a config (or one section) to nested plain dictionaries.

    Args:
        cfg: A :class:`LifdConfig` or one of its sections.

    Returns:
        A dictionary of ``str``, ``int``, ``float``, ``bool``, lists and dictionaries, safe for
        JSON and YAML; tuples become lists. Keys follow the field order.
    """
    return {f.name: _plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def _plain(value: object) -> object:
    if isinstance(value, ConfigSection):
        return to_dict(value)
    if isinstance(value, tuple):
        return [_plain(item) for item in value]
    return value


def from_dict(data: Mapping[str, object], default: LifdConfig | str | None = None) -> LifdConfig:
    """Build a config from nested dictionaries, strictly.

    Keys that are missing keep their default, so a dictionary may hold only overrides. The
    defaults come from the preset named by a top-level ``"preset"`` key if there is one, else
    from ``default``, else from ``base``.

    Args:
        data: Nested mapping shaped like :func:`to_dict`'s output, optionally with ``"preset"``.
        default: The config (or preset name) that supplies missing keys when ``data`` names no
            preset.

    Returns:
        A new validated config.

    Raises:
        ConfigError: An unknown key (the message names its full path and lists the valid keys),
            a value of the wrong type, a value out of range, or an unknown preset.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"a config must be a mapping, got {type(data).__name__}")
    body = dict(data)
    preset_name = body.pop("preset", None)
    if preset_name is not None:
        if not isinstance(preset_name, str):
            raise ConfigError(f"preset must be a str, got {type(preset_name).__name__}")
        base = preset(preset_name)
    elif default is None:
        base = LifdConfig()
    elif isinstance(default, str):
        base = preset(default)
    else:
        base = default
    return _merge(base, body, "", extra_keys=("preset",))


def _merge(
    base: _SectionT, data: Mapping[Any, Any], prefix: str, extra_keys: tuple[str, ...] = ()
) -> _SectionT:
    """Return ``base`` with the fields in ``data`` replaced, recursing into sections."""
    names = [f.name for f in dataclasses.fields(base)]
    for key in data:
        if not isinstance(key, str) or key not in names:
            where = f"in {prefix!r}" if prefix else "at the top level"
            raise ConfigError(
                f"unknown config key {_show(_join(prefix, str(key)))}; valid keys {where}: "
                f"{', '.join(names + list(extra_keys))}"
            )
    changes: dict[str, object] = {}
    for key, value in data.items():
        assert isinstance(key, str)  # checked above
        path = _join(prefix, key)
        current = getattr(base, key)
        if isinstance(current, ConfigSection):
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"{path} must be a mapping of its fields, "
                    f"got {type(value).__name__} {_show(value)}"
                )
            changes[key] = _merge(current, value, path)
        else:
            changes[key] = value
    return dataclasses.replace(base, **changes)


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


_MAX_DEPTH = 16
"""Nesting a config file or an override value may have (a real config needs four levels)."""


class _ConfigLoader(yaml.SafeLoader):
    """Safe YAML loader that refuses anchors and aliases and nesting beyond `_MAX_DEPTH`.

    Aliases let a few hundred bytes expand into gigabytes ("billion laughs"); a config never
    needs them. The depth check runs before the composer recurses, so no document can exhaust
    the interpreter's stack.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: yaml.Node | None, index: int) -> yaml.Node | None:
        """Compose one node after checking it carries no anchor or alias and is not too deep."""
        event: yaml.Event = self.peek_event()  # type: ignore[no-untyped-call]
        line = event.start_mark.line + 1 if event.start_mark is not None else 0
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise ConfigError(
                f"line {line}: YAML anchors and aliases (&name, *name, <<: *name) are not "
                "allowed in a config; write the value out"
            )
        self._depth += 1
        try:
            if self._depth > _MAX_DEPTH:
                raise ConfigError(f"line {line}: nested deeper than {_MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _parse_yaml(text: str) -> object:
    """Parse YAML with `_ConfigLoader`.

    Raises:
        ConfigError: An anchor, an alias or too deep a nesting (the line named, not the file).
        yaml.YAMLError: Malformed YAML.
        ValueError: An integer too long to convert.
    """
    loader = _ConfigLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _parse_json(text: str) -> object:
    """Parse JSON, refusing nesting beyond `_MAX_DEPTH` (checked without recursion)."""
    try:
        data: object = json.loads(text)
    except RecursionError:
        raise ConfigError(f"nested deeper than {_MAX_DEPTH} levels") from None
    stack: list[tuple[object, int]] = [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > _MAX_DEPTH:
            raise ConfigError(f"nested deeper than {_MAX_DEPTH} levels")
        children = (
            node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        )
        stack.extend((child, depth + 1) for child in children)
    return data


class _YamlDumper(yaml.SafeDumper):
    """Safe YAML dumper that writes sections in block style and lists on one line."""


def _represent_list(dumper: yaml.SafeDumper, value: list[object]) -> yaml.Node:
    return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=True)


_YamlDumper.add_representer(list, _represent_list)


def _format_of(path: Path) -> Literal["yaml", "json"]:
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return "yaml"
    if suffix == ".json":
        return "json"
    raise ConfigError(
        f"config file {str(path)!r} must end in .yaml, .yml or .json, not {suffix or '(none)'!r}"
    )


def save(cfg: LifdConfig, path: str | os.PathLike[str]) -> None:
    """Write a config to a YAML or JSON file, atomically (:func:`lifd.files.write_text_atomic`).

    A reader never sees a half-written file, and a failure leaves the old file (if any) in
    place and no temporary file behind. The file's permissions follow the user's umask, as a
    file created by :func:`open` would.

    Args:
        cfg: The config to write.
        path: Destination; the suffix picks the format (``.yaml``/``.yml`` or ``.json``).

    Raises:
        ConfigError: The suffix is none of the supported ones, or the folder does not exist.
        OSError: The file cannot be written (no permission, the disk is full).
    """
    target = Path(path)
    data = to_dict(cfg)
    if _format_of(target) == "json":
        text = json.dumps(data, indent=2) + "\n"
    else:
        text = yaml.dump(data, Dumper=_YamlDumper, sort_keys=False, default_flow_style=False)
    if not target.parent.is_dir():
        raise ConfigError(
            f"cannot save config {str(target)!r}: its folder {str(target.parent)!r} "
            "does not exist or is not a folder"
        )
    write_text_atomic(target, text)


def load(path: str | os.PathLike[str]) -> LifdConfig:
    """Read a config from a YAML or JSON file written by :func:`save` or by hand.

    The file may hold a complete config or only overrides on top of a ``preset`` key (``base``
    when there is none); see :func:`from_dict`.

    Args:
        path: A ``.yaml``, ``.yml`` or ``.json`` file.

    Returns:
        The validated config.

    Raises:
        ConfigError: The file is missing, unreadable, malformed, not a mapping, or holds an
            invalid config; the message names the file.
    """
    source = Path(path)
    fmt = _format_of(source)
    try:
        text = source.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise ConfigError(f"config file {str(source)!r} does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file {str(source)!r}: {e}") from e
    try:
        data = _parse_json(text) if fmt == "json" else _parse_yaml(text)
    except ConfigError as e:
        raise ConfigError(f"config file {str(source)!r}: {e}") from None
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise ConfigError(f"config file {str(source)!r} is not valid {fmt.upper()}: {e}") from e
    except ValueError as e:  # an integer with more digits than int() converts
        raise ConfigError(f"config file {str(source)!r}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {str(source)!r} must hold a mapping, got {type(data).__name__}"
        )
    try:
        return from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"config file {str(source)!r}: {e}") from e


# --------------------------------------------------------------------------------------------
# Command-line overrides
# --------------------------------------------------------------------------------------------


def apply_overrides(cfg: LifdConfig, overrides: Sequence[str]) -> LifdConfig:
    """Apply ``section.field=value`` overrides, as given on a command line.

    Each value is parsed as safe YAML (``true``, ``4``, ``0.5``, ``[0, 4, 8]``; no anchors) and
    checked against the field's type. For convenience a ``str`` field takes the raw text when
    YAML reads something else (``name=2024``), and a ``float`` field takes text that Python
    reads as a float (``train.lr=1e-4``, which YAML 1.1 leaves a string). All overrides are
    applied together and the result is validated once, so their order does not matter; a later
    override of the same field wins.

    Args:
        cfg: The config to start from; it is not changed.
        overrides: Strings like ``"imagine.dit_depth=4"`` or ``"name=run1"``.

    Returns:
        A new validated config.

    Raises:
        ConfigError: An override lacks ``=``, names no field, or gives a value of the wrong type
            (the message quotes the override), or the overridden config is invalid.
    """
    if isinstance(overrides, str):
        raise ConfigError(
            f"overrides must be a list of 'key=value' strings, got {_show(overrides)}"
        )
    nested: dict[str, object] = {}
    for text in overrides:
        if not isinstance(text, str):
            raise ConfigError(f"override {_show(text)} must be a 'key=value' string")
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {_show(text)} must have the form 'section.field=value'")
        try:
            parts, tp = _resolve(cfg, key)
            value = _coerce(_parse_value(raw, tp), tp, key)
        except ConfigError as e:
            raise ConfigError(f"override {_show(text)}: {e}") from e
        level = nested
        for part in parts[:-1]:
            child = level.setdefault(part, {})
            assert isinstance(child, dict)  # only sections hold dicts here
            level = child
        level[parts[-1]] = value
    try:
        return _merge(cfg, nested, "")
    except ConfigError as e:
        raise ConfigError(f"overrides {_show(list(overrides))} give an invalid config: {e}") from e


def _resolve(cfg: LifdConfig, key: str) -> tuple[list[str], object]:
    """Split a dotted key into field names and return them with the leaf field's type."""
    parts = key.split(".")
    node: ConfigSection = cfg
    for depth, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(node)]
        prefix = ".".join(parts[:depth])
        if part not in names:
            where = f"in {prefix!r}" if prefix else "at the top level"
            raise ConfigError(
                f"unknown config key {_show(_join(prefix, part))}; valid keys {where}: "
                f"{', '.join(names)}"
            )
        value = getattr(node, part)
        last = depth == len(parts) - 1
        if isinstance(value, ConfigSection):
            if last:
                fields = ", ".join(f.name for f in dataclasses.fields(value))
                raise ConfigError(
                    f"{_show(key)} is a section; override one of its fields: {fields}"
                )
            node = value
        elif not last:
            raise ConfigError(f"{_show(_join(prefix, part))} is a field, not a section")
    # The loop returns or raises at the last part: a section there raises, a field ends it.
    return parts, _field_types(type(node))[parts[-1]]


def _parse_value(raw: str, tp: object) -> object:
    try:
        value = _parse_yaml(raw)
    except ConfigError as e:
        raise ConfigError(f"value {_show(raw)}: {e}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"cannot parse value {_show(raw)}: {e}") from e
    except ValueError as e:  # an integer with more digits than int() converts
        raise ConfigError(f"value {_show(raw)}: {e}") from None
    if tp is str and not isinstance(value, str):
        return raw.strip()
    if tp is float and isinstance(value, str) and _parses_as_float(value):
        return float(value)
    return value
