"""The composed LIFD model: Look encoder and teacher, Imagine, Focus and Do from one config.

:class:`LifdModel` is a thin composition; each part keeps its own module and documentation:

==============  ===============================================  ================================
attribute       module                                           role
==============  ===============================================  ================================
``encoder``     :class:`lifd.look.encoder.LookEncoder` (E)       image -> LST ``T_t`` (B, N, d)
``teacher``     :class:`lifd.look.teacher.Teacher` (A_phi)       views -> targets ``S*_t`` (B, M, d)
``imagine``     :class:`lifd.imagine.model.Imagine`              memory, ``Ŝ_t`` (B, M, d)
``readout``     Focus, :func:`lifd.focus.slots.make_readout`     ``Ŝ_t`` -> ``vec(Z_t)`` (B, K·d)
``head``        :class:`lifd.do.policy.PolicyHead` (pi_psi)      features -> action (B, A)
==============  ===============================================  ================================

Shapes: B batch, V views (anchor first), N LST tokens per view, M scene tokens, d width,
K slots, P proprioception width, E language width (``policy.language_dim``), A action width.

Our readings, where the brief and the paper leave room:

- The encoder is built encode-only (no geometry heads: they serve stage 1 alone, which has its
  own run folder) and is frozen at construction: every stage after stage 1 keeps E frozen
  (docs/design.md §1), so :meth:`LifdModel.lst` runs without gradient. Load stage-1 weights with
  :meth:`LifdModel.load_encoder`.
- Freezing (:meth:`LifdModel.freeze_for`) switches ``requires_grad``; a part left without any
  trainable parameter also stays in eval mode whatever :meth:`LifdModel.train` is asked, so a
  frozen Imagine draws no condition dropout and a frozen Focus uses its fixed evaluation noise.
- The policy head works in *normalised* units: proprioception enters as
  ``(P_t - proprio_mean) / proprio_std`` and the head predicts ``(A_t - action_mean) /
  action_std``. The four statistics are buffers (identity until the trainer sets them with
  :meth:`LifdModel.set_normalization`) and are saved with the weights; the stateful policy
  (:class:`lifd.policy.agent.LifdPolicy`) applies them around :meth:`LifdModel.act_from_scene`.

A checkpoint is a folder: ``model.safetensors`` (the whole state dict, normalisation included),
``config.yaml`` and ``lifd_checkpoint.json`` (format version, preset, lifd version, widths).
Each file is replaced atomically and the JSON record is written last, so a folder whose record
exists holds a complete checkpoint (a crash mid-save leaves the previous record and, at worst,
newer weights beside it, which the shape and key checks of :meth:`LifdModel.load` still vet).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, get_args

import torch
from safetensors import SafetensorError, safe_open
from torch import Tensor, nn

from lifd import __version__
from lifd.config import LifdConfig, to_dict
from lifd.config import load as load_config
from lifd.config import save as save_config
from lifd.do.policy import PolicyHead, make_policy_head
from lifd.errors import CheckpointError, ConfigError, InvalidInputError, NonFiniteError, ShapeError
from lifd.files import save_tensors_atomic, write_text_atomic
from lifd.focus.slots import FocusOutput, SceneReadout, make_readout
from lifd.imagine.model import Imagine
from lifd.look.encoder import LookEncoder
from lifd.look.provenance import encoder_record, stage1_record
from lifd.look.teacher import Teacher

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_RECORD",
    "CONFIG_FILE",
    "WEIGHTS_FILE",
    "LifdModel",
    "Stage",
]

Stage = Literal["teacher", "imagine", "policy", "joint"]
"""What one training run optimises: a Staged stage (2, 3, 4+5) or the Joint schedule."""

CHECKPOINT_FORMAT = 1
"""Layout version of a model folder; :meth:`LifdModel.load` accepts this one only."""

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.yaml"
CHECKPOINT_RECORD = "lifd_checkpoint.json"

_STAGES: tuple[str, ...] = get_args(Stage)
_PARTS: tuple[str, ...] = ("encoder", "teacher", "imagine", "readout", "head")
# Longest key list an error message spells out; the rest is counted.
_MAX_LISTED = 8


class LifdModel(nn.Module):
    """The whole LIFD network, built from one :class:`~lifd.config.LifdConfig`.

    Args:
        config: every section is read; the ablation switches reach the parts that implement
            them (``half_blind_teacher`` the teacher, ``no_anchor`` / ``no_memory`` /
            ``film_only`` / ``no_cfg`` Imagine, ``no_slots`` the Focus readout).

    Attributes:
        config: the config it was built from.
        encoder: E, encode-only, frozen.
        teacher: A_phi with its predictor and EMA target.
        imagine: memory, fusion and the flow (or the FiLM-only readout).
        readout: Focus: slot attention, or the global readout under ``no_slots``.
        head: the policy MLP pi_psi.
        action_mean: (A,) buffer, mean of the demonstrated actions (0 until set).
        action_std: (A,) buffer, their standard deviation (1 until set).
        proprio_mean: (P,) buffer, mean of the proprioception (0 until set).
        proprio_std: (P,) buffer, its standard deviation (1 until set).
        trained_with: what the policy was trained with, from the record (None: not recorded;
            `lifd.policy.trained`).
        encoder_origin: E's encoder record (`lifd.look.provenance`): its starting weights and
            how stage 1 adapted them; set by :meth:`load_encoder`, saved under ``encoder``.
    """

    action_mean: Tensor
    action_std: Tensor
    proprio_mean: Tensor
    proprio_std: Tensor

    def __init__(self, config: LifdConfig) -> None:
        super().__init__()
        if not isinstance(config, LifdConfig):
            raise ConfigError(f"LifdModel needs a LifdConfig, got {type(config).__name__}")
        self.config = config
        self.encoder = LookEncoder(config.encoder, heads=())
        self.encoder.freeze()
        self.teacher = Teacher(
            config.teacher, config.d, half_blind=config.ablation.half_blind_teacher
        )
        self.imagine = Imagine(config)
        self.readout: SceneReadout = make_readout(config)
        self.head: PolicyHead = make_policy_head(config)
        a, p = config.policy.action_dim, config.policy.proprio_dim
        self.register_buffer("action_mean", torch.zeros(a))
        self.register_buffer("action_std", torch.ones(a))
        self.register_buffer("proprio_mean", torch.zeros(p))
        self.register_buffer("proprio_std", torch.ones(p))
        self.trained_with: dict[str, Any] | None = None
        # Where E's weights came from (lifd.look.provenance); recorded under ``encoder``.
        self.encoder_origin: dict[str, Any] = encoder_record("")

    # ------------------------------------------------------------------------------------------
    # Forward paths
    # ------------------------------------------------------------------------------------------

    def lst(self, images: Tensor) -> Tensor:
        """Local Sense Tokens ``T_t`` of single images, each encoded on its own.

        Args:
            images: (B, 3, H, W) float in [0, 1], H = W = ``encoder.image_size``.

        Returns:
            (B, N, d). Without gradient while E is frozen (always, after construction, unless
            a caller unfreezes it).
        """
        if images.ndim != 4:
            raise ShapeError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        if any(p.requires_grad for p in self.encoder.parameters()):
            return self.encoder.encode(images)
        with torch.no_grad():
            return self.encoder.encode(images)

    def teacher_targets(self, view_lst: Tensor) -> Tensor:
        """``S*_t``: the frozen EMA aggregator over every view (the anchor alone if half-blind).

        Args:
            view_lst: (B, V, N, d) LST of the training views, anchor (policy camera) first.

        Returns:
            (B, M, d) scene-token targets, without gradient.
        """
        return self.teacher.targets(view_lst)

    def act_from_scene(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        *,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, FocusOutput]:
        """Focus and Do: ``Â_t = pi_psi([vec(Z_t); P_t; e_L])``, in normalised units.

        Args:
            scene: (B, M, d) scene tokens (``Ŝ_t`` from Imagine, or ``S*_t`` in training).
            proprio: (B, P) *normalised* proprioception (:meth:`normalize_proprio`).
            language: (B, E) instruction embeddings ``e_L``.
            generator: slot-initialisation noise in training mode (Focus); ignored in eval mode.

        Returns:
            ``(action, focus)``: (B, A) *normalised* action (:meth:`denormalize_action` gives
            robot units) and the Focus output (features (B, K·d); slots (B, K, d) and the last
            slot attention (B, K, M), both None under ``no_slots``).
        """
        chunk, focus = self.act_chunk_from_scene(scene, proprio, language, generator=generator)
        return chunk[:, 0], focus

    def act_chunk_from_scene(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        *,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, FocusOutput]:
        """:meth:`act_from_scene` with the whole chunk: (B, C, A) *normalised* actions.

        The step's action and the next C - 1 (``policy.chunk``), all coded against this step's
        proprioception (`lifd.do.policy`); C = 1 gives :meth:`act_from_scene`'s action.
        """
        focus = self.readout(scene, generator=generator)
        out = self.head.chunk(focus.features, proprio, language)
        return self.head.actions(out, self.action_mean, self.action_std), focus

    # ------------------------------------------------------------------------------------------
    # Normalisation of actions and proprioception
    # ------------------------------------------------------------------------------------------

    def set_normalization(
        self,
        *,
        action_mean: Tensor | None = None,
        action_std: Tensor | None = None,
        proprio_mean: Tensor | None = None,
        proprio_std: Tensor | None = None,
    ) -> None:
        """Store per-dimension dataset statistics (the trainer calls this before training).

        Args:
            action_mean: (A,) mean action.
            action_std: (A,) action standard deviation, every entry finite and > 0.
            proprio_mean: (P,) mean proprioception.
            proprio_std: (P,) proprioception standard deviation, finite and > 0.

        Raises:
            ShapeError: a statistic has the wrong shape.
            NonFiniteError: a statistic holds NaN or inf.
            InvalidInputError: a standard deviation is <= 0 (clamp tiny ones before).
        """
        for name, value in (
            ("action_mean", action_mean),
            ("action_std", action_std),
            ("proprio_mean", proprio_mean),
            ("proprio_std", proprio_std),
        ):
            if value is None:
                continue
            buffer: Tensor = getattr(self, name)
            value = torch.as_tensor(value).detach()
            if value.shape != buffer.shape:
                raise ShapeError(f"{name} must be {tuple(buffer.shape)}, got {tuple(value.shape)}")
            if not bool(torch.isfinite(value).all()):
                raise NonFiniteError(f"{name} holds NaN or inf: {value.tolist()}")
            if name.endswith("_std") and not bool((value > 0).all()):
                raise InvalidInputError(f"{name} must be > 0 everywhere, got {value.tolist()}")
            buffer.copy_(value.to(buffer.dtype))

    def normalize_proprio(self, proprio: Tensor) -> Tensor:
        """``(P_t - proprio_mean) / proprio_std``, (..., P) -> (..., P)."""
        return (proprio - self.proprio_mean) / self.proprio_std

    def normalize_action(self, action: Tensor) -> Tensor:
        """``(A_t - action_mean) / action_std``, (..., A) -> (..., A): the head's target units."""
        return (action - self.action_mean) / self.action_std

    def denormalize_action(self, action: Tensor) -> Tensor:
        """``A_t * action_std + action_mean``, (..., A) -> (..., A): robot units."""
        return action * self.action_std + self.action_mean

    # ------------------------------------------------------------------------------------------
    # Stages and freezing
    # ------------------------------------------------------------------------------------------

    def stage_parameters(self, stage: Stage) -> list[nn.Parameter]:
        """The parameters a training stage optimises (docs/design.md §1).

        - ``"teacher"`` (Staged, stage 2): the online aggregator and the predictor ``h_phi``
          (the EMA target follows by :meth:`Teacher.update_target`, never by gradient).
        - ``"imagine"`` (stage 3): memory, fusion, time embedding and the flow (or the
          FiLM-only readout).
        - ``"policy"`` (stages 4-5): Focus and the policy head.
        - ``"joint"``: all three sets together. E is in none of them.

        Args:
            stage: one of ``"teacher"``, ``"imagine"``, ``"policy"``, ``"joint"``.

        Returns:
            The parameters, each once, in module order (``requires_grad`` is not changed).

        Raises:
            InvalidInputError: an unknown stage.
        """
        return list(self._stage_modules_params(stage))

    def freeze_for(self, stage: Stage) -> list[nn.Parameter]:
        """Make exactly :meth:`stage_parameters` trainable; freeze everything else.

        Parts left with no trainable parameter are put (and kept) in eval mode; the trained
        parts keep the mode they had.

        Args:
            stage: as :meth:`stage_parameters`.

        Returns:
            The trainable parameters, ready for the optimiser.
        """
        params = self.stage_parameters(stage)
        self.requires_grad_(False)
        for p in params:
            p.requires_grad_(True)
        self.train(self.training)
        return params

    def train(self, mode: bool = True) -> LifdModel:
        """Set training mode; parts without a trainable parameter stay in eval mode.

        Args:
            mode: True for training, False for evaluation.

        Returns:
            self.
        """
        super().train(mode)
        for name in _PARTS:
            part: nn.Module = getattr(self, name)
            if mode and not any(p.requires_grad for p in part.parameters()):
                part.eval()
        return self

    def _stage_modules_params(self, stage: str) -> Iterator[nn.Parameter]:
        if stage not in _STAGES:
            raise InvalidInputError(f"stage must be one of {', '.join(_STAGES)}, got {stage!r}")
        modules: list[nn.Module] = []
        if stage in ("teacher", "joint"):
            modules += [self.teacher.online, self.teacher.predictor]
        if stage in ("imagine", "joint"):
            modules.append(self.imagine)
        if stage in ("policy", "joint"):
            modules += [self.readout, self.head]
        seen: set[int] = set()
        for module in modules:
            for p in module.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    yield p

    # ------------------------------------------------------------------------------------------
    # Weights of earlier stages
    # ------------------------------------------------------------------------------------------

    def load_encoder(self, path: str | os.PathLike[str]) -> None:
        """Load E from a stage-1 ``encoder.safetensors`` (its geometry heads are skipped).

        Args:
            path: a safetensors file of a whole :class:`LookEncoder` state dict.

        Raises:
            CheckpointError: the file is unreadable, or a backbone, adapter or LST-projection
                key is missing or mis-shaped.
        """
        state = _read_tensors(Path(path), "cpu")
        own = self.encoder.state_dict()
        _check_state(own, {k: v for k, v in state.items() if k in own}, str(path))
        self.encoder.load_state_dict({k: state[k] for k in own}, strict=True)
        self.encoder.freeze()
        self.encoder_origin = stage1_record(path)

    # ------------------------------------------------------------------------------------------
    # Checkpoints
    # ------------------------------------------------------------------------------------------

    def merge_adapters(self) -> None:
        """Fold E's LoRA adapters into its weights, for inference (a no-op without adapters).

        E is frozen in a LifdModel, so this changes its outputs by float rounding only (the tiny
        preset: 1e-6) and makes it cost what the base encoder costs. Irreversible for this
        object: :meth:`save` then refuses (``W + delta - delta`` would not give the weights
        back bit for bit), and the adapters must not be trained (the hooks add nothing while
        merged, :class:`lifd.layers.lora.LoRA`).
        """
        if self.encoder.lora is not None:
            self.encoder.lora.merge()

    def save(
        self, directory: str | os.PathLike[str], *, trained_with: dict[str, Any] | None = None
    ) -> Path:
        """Write the model folder: weights, config and the checkpoint record, each atomically.

        Args:
            directory: the folder (created with its parents if missing); files already there
                are replaced.
            trained_with: what the policy was trained with, stored in the record under
                ``trained_with`` (`lifd.policy.trained.TrainedWith.to_dict`); None keeps
                :attr:`trained_with` (None too: no such entry).

        Returns:
            The folder.

        Raises:
            InvalidInputError: E's adapters were merged (:meth:`merge_adapters`, which a
                :class:`lifd.policy.agent.LifdPolicy` does): save before building a policy.
        """
        if self.encoder.lora is not None and self.encoder.lora.merged:
            raise InvalidInputError(
                "this model's encoder adapters are merged for inference (a LifdPolicy does "
                "that): save the model before building a policy from it, or load it again"
            )
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        if trained_with is not None:
            self.trained_with = dict(trained_with)
        record = self._record()
        if self.trained_with is not None:
            record["trained_with"] = self.trained_with
        save_tensors_atomic(
            self.state_dict(), out / WEIGHTS_FILE, {"lifd_format": str(CHECKPOINT_FORMAT)}
        )
        save_config(self.config, out / CONFIG_FILE)
        _write_json_atomic(out / CHECKPOINT_RECORD, record)
        return out

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike[str],
        *,
        map_location: str | torch.device = "cpu",
        preset: str | None = None,
    ) -> LifdModel:
        """Read a folder written by :meth:`save`.

        Args:
            directory: the model folder.
            map_location: device for the weights and the model.
            preset: the preset the caller expects (``config.name`` at save time); None accepts
                any.

        Returns:
            The model, in eval mode, E frozen, every other parameter trainable (call
            :meth:`freeze_for` to train a stage).

        Raises:
            CheckpointError: a missing or unreadable file; a record of another format version,
                of an incompatible lifd version (another major version, or another minor one
                before 1.0), of another preset than ``preset``, or disagreeing with the config;
                missing, unexpected or mis-shaped weight keys. The message names the problem.
        """
        folder = Path(directory)
        where = str(folder)
        record = _read_record(folder)
        _check_record(record, where, preset)
        try:
            config = load_config(folder / CONFIG_FILE)
        except ConfigError as exc:
            raise CheckpointError(f"checkpoint {where!r}: bad {CONFIG_FILE}: {exc}") from exc
        for key, value in (
            ("preset", config.name),
            ("action_dim", config.policy.action_dim),
            ("proprio_dim", config.policy.proprio_dim),
            ("d", config.d),
        ):
            if record.get(key) != value:
                raise CheckpointError(
                    f"checkpoint {where!r}: {CHECKPOINT_RECORD} says {key} = {record.get(key)!r} "
                    f"but {CONFIG_FILE} gives {value!r}"
                )
        model = cls(config)
        state = _read_tensors(folder / WEIGHTS_FILE, map_location)
        _check_state(model.state_dict(), state, where)
        model.load_state_dict(state, strict=True)
        trained = record.get("trained_with")
        model.trained_with = dict(trained) if isinstance(trained, dict) else None
        origin = record.get("encoder")
        unknown = {"start": "unknown", "adaptation": "unknown"}
        model.encoder_origin = dict(origin) if isinstance(origin, dict) else unknown
        return model.to(map_location).eval()

    def _record(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "format": "lifd.model",
            "format_version": CHECKPOINT_FORMAT,
            "preset": cfg.name,
            "lifd_version": __version__,
            "action_dim": cfg.policy.action_dim,
            "proprio_dim": cfg.policy.proprio_dim,
            "language_dim": cfg.policy.language_dim,
            "d": cfg.d,
            "num_tokens": cfg.num_tokens,
            "num_scene_tokens": cfg.teacher.num_queries,
            "ablation": to_dict(cfg.ablation),
            "encoder": self.encoder_origin,
        }


# ----------------------------------------------------------------------------------------------
# Checkpoint helpers (private)
# ----------------------------------------------------------------------------------------------


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def _read_record(folder: Path) -> dict[str, Any]:
    path = folder / CHECKPOINT_RECORD
    if not path.is_file():
        raise CheckpointError(
            f"{str(folder)!r} is not a model checkpoint: it has no {CHECKPOINT_RECORD}"
        )
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read {str(path)!r}: {exc}") from exc
    if not isinstance(record, dict) or record.get("format") != "lifd.model":
        raise CheckpointError(f"{str(path)!r} is not a lifd model record")
    return record


def _version_key(version: object) -> tuple[int, int] | None:
    """(major, minor) of a version string, or None when it does not parse."""
    if not isinstance(version, str):
        return None
    parts = version.split(".")
    try:
        return int(parts[0]), int(parts[1])
    except (IndexError, ValueError):
        return None


def _check_record(record: dict[str, Any], where: str, preset: str | None) -> None:
    fmt = record.get("format_version")
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {where!r} has format version {fmt!r}; this lifd reads version "
            f"{CHECKPOINT_FORMAT} only"
        )
    saved, ours = _version_key(record.get("lifd_version")), _version_key(__version__)
    compatible = saved is not None and ours is not None and saved[0] == ours[0]
    if compatible and saved is not None and ours is not None and ours[0] == 0:
        compatible = saved[1] == ours[1]  # before 1.0 a minor release may change layouts
    if not compatible:
        raise CheckpointError(
            f"checkpoint {where!r} was written by lifd {record.get('lifd_version')!r}, which "
            f"this lifd {__version__} cannot read (the major version, and before 1.0 the minor "
            "version, must match)"
        )
    if preset is not None and record.get("preset") != preset:
        raise CheckpointError(
            f"checkpoint {where!r} holds preset {record.get('preset')!r}, not the expected "
            f"{preset!r}"
        )


def _read_tensors(path: Path, device: str | torch.device) -> dict[str, Tensor]:
    if not path.is_file():
        raise CheckpointError(f"weights file {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            return {key: f.get_tensor(key) for key in f.keys()}  # noqa: SIM118
    except (OSError, SafetensorError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"cannot read weights {str(path)!r}: {exc}") from exc


def _listed(keys: list[str]) -> str:
    shown = ", ".join(keys[:_MAX_LISTED])
    more = len(keys) - _MAX_LISTED
    return f"{shown} (and {more} more)" if more > 0 else shown


def _check_state(expected: dict[str, Tensor], found: dict[str, Tensor], where: str) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    shapes = sorted(
        f"{k} {tuple(found[k].shape)} (model {tuple(expected[k].shape)})"
        for k in set(expected) & set(found)
        if found[k].shape != expected[k].shape
    )
    problems = []
    if missing:
        problems.append(f"missing keys: {_listed(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listed(unexpected)}")
    if shapes:
        problems.append(f"mis-shaped keys: {_listed(shapes)}")
    if problems:
        raise CheckpointError(f"weights of {where!r} do not fit the model: " + "; ".join(problems))
