"""The stateful LIFD policy for rollouts and deployment: one RGB image in, one action out.

Per call of :meth:`LifdPolicy.act` (paper §III, docs/design.md §1, deploy time)::

    I_t (H, W, 3) uint8 --resize, /255--> (1, 3, S, S) --E--> T_t (1, N, d)
    m_t = GRU(T_t, m_{t-1});  m_bar_t = Attn(m_t, T_t, T_t)       (memory kept across calls)
    Ŝ_t = Euler_J(v_cfg, X_0 ~ N(0, I))                            (1, M, d)
    Z_t = Focus(Ŝ_t);  Â_t = pi_psi([vec Z_t; norm(P_t); e_L])    (1, A), back to robot units

``P_t`` and ``Â_t`` pass through the checkpoint's action coding (`lifd.do.actions`: e.g. the
position relative to the tool, the gripper snapped to the demonstrated commands), so the action
returned is in the environment's units whatever the network predicts.

Our readings, where the brief leaves room:

- Images of another size are resized to the encoder's square input (bilinear, antialiased), so
  a non-square image is stretched, not cropped: crop before calling if the aspect ratio matters.
- Start noise comes from the policy's own generator, seeded with ``seed`` at construction and
  again at every :meth:`LifdPolicy.reset`: an episode is reproducible from its seed, and
  :meth:`LifdPolicy.zero_memory` (the memory-zeroing diagnostic) zeroes the memory only.
- The instruction of an observation (``"instruction"``) wins over the one given to the
  constructor or :meth:`LifdPolicy.reset`; it may be left out when one was given there.
  Embeddings are cached per string (by :class:`lifd.do.language.LanguageEncoder` and here).
- A non-finite action raises :class:`lifd.errors.NonFiniteError` and leaves the memory as it
  was before the call: the caller must hold the robot, and may retry or reset.
- With action chunks (``policy.chunk`` = C > 1) every call predicts C actions from its own
  step on, in robot units; the action returned is the weighted mean of every prediction made
  for the current step by this call and the C - 1 before it (ACT's temporal ensembling), with
  weight ``exp(-ensemble_decay * i)`` for the i-th newest prediction (i = 0: this call's); the
  gripper takes the level nearest the weighted mean. :meth:`reset` forgets the predictions,
  :meth:`zero_memory` does not.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from lifd.config import PolicyConfig
from lifd.do.actions import ActionCoding
from lifd.do.language import LanguageEncoder
from lifd.errors import InvalidDtypeError, InvalidInputError, NonFiniteError, ShapeError
from lifd.look.images import images_to_tensor
from lifd.model import LifdModel
from lifd.policy.trained import TrainedWith

__all__ = ["LifdPolicy", "PolicyDiagnostics", "Sampler"]

Sampler = Literal["fast", "naive"]
"""Which Imagine sampler :meth:`LifdPolicy.act` runs: ``Imagine.sample`` or the reference
``Imagine.sample_naive`` (same result; the benchmark's baseline)."""


@dataclass(frozen=True)
class PolicyDiagnostics:
    """What the last :meth:`LifdPolicy.act` computed besides the action (CPU tensors).

    Attributes:
        step: calls of ``act`` since the last reset, this one included (1 after the first).
        scene: (M, d) completed scene tokens ``Ŝ_t`` (for the SCI against ``S*_t``).
        slots: (K, d) slots ``Z_t``, or None under the ``no_slots`` ablation.
        attention: (K, M) last slot-attention map (sums to 1 over slots), or None.
    """

    step: int
    scene: Tensor
    slots: Tensor | None
    attention: Tensor | None


class LifdPolicy:
    """A LIFD model wrapped for closed-loop control, holding the memory ``m_t`` across steps.

    Args:
        model: the trained model; it is moved to ``device`` and put in eval mode, and E's LoRA
            adapters are folded into its weights (:meth:`LifdModel.merge_adapters`: the same
            encoder up to float rounding, at the base model's cost). Build policies from a
            loaded model: it can no longer be saved (the folder on disk is untouched).
        instruction: the task sentence, used when an observation carries none.
        steps: J Euler steps; None for the J the policy was trained with (the model folder's
            ``trained_with``, `lifd.policy.trained`), or ``imagine.euler_steps`` for a model
            that records none. Settable later.
        cfg_weight: guidance weight w; None for the w the policy was trained with, or the
            config's (0 under ``no_cfg``) for a model that records none. Settable.
        device: where the model runs.
        language: the instruction encoder; None uses the configured one (all-MiniLM-L6-v2,
            offline), built on the first instruction and shared by every policy of the process.
        seed: seed of the start-noise generator (re-applied by :meth:`reset`); None draws from
            torch's global generator.
        sampler: ``"fast"`` (the default) or ``"naive"`` (the reference sampler).

    Raises:
        InvalidInputError: invalid ``steps``, ``cfg_weight``, ``sampler`` or instruction.
    """

    def __init__(
        self,
        model: LifdModel,
        instruction: str | None = None,
        *,
        steps: int | None = None,
        cfg_weight: float | None = None,
        device: str | torch.device = "cpu",
        language: LanguageEncoder | None = None,
        seed: int | None = 0,
        sampler: Sampler = "fast",
    ) -> None:
        if sampler not in ("fast", "naive"):
            raise InvalidInputError(f"sampler must be 'fast' or 'naive', got {sampler!r}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        model.merge_adapters()
        self.config = model.config
        self.coding = ActionCoding(model.config.policy)
        self.sampler: Sampler = sampler
        self.trained_with: TrainedWith | None = None
        if model.trained_with is not None:
            try:
                self.trained_with = TrainedWith.from_dict(model.trained_with)
            except (KeyError, TypeError, ValueError):
                self.trained_with = None
        self._steps = self._check_steps(steps)
        self._cfg_weight = self._check_cfg_weight(cfg_weight)
        self._language = language
        self._embeddings: dict[str, Tensor] = {}
        self._seed = seed
        self._generator: torch.Generator | None = None
        self._instruction: str | None = None
        self._memory: Tensor | None = None
        self._diagnostics: PolicyDiagnostics | None = None
        self._step = 0
        self._plans: list[NDArray[np.float32]] = []  # (C, A) robot units, oldest first
        self._decay = float(model.config.policy.ensemble_decay)
        self.reset(instruction)

    # ------------------------------------------------------------------------------------------
    # Run-time settings
    # ------------------------------------------------------------------------------------------

    @property
    def steps(self) -> int:
        """J, the Euler steps per action (set an int >= 1, or None for the default).

        The default is the training J (``trained_with.scene_steps``), or the config's
        ``imagine.euler_steps`` for a model that records none.
        """
        return self._steps

    @steps.setter
    def steps(self, value: int | None) -> None:
        self._steps = self._check_steps(value)

    @property
    def cfg_weight(self) -> float:
        """w, the guidance weight (a float >= 0, or None for the default).

        The default is the training w (``trained_with.cfg_weight``), or the config's for a model
        that records none. 0 runs the conditional field alone, with no unconditional pass.
        """
        return self._cfg_weight

    @cfg_weight.setter
    def cfg_weight(self, value: float | None) -> None:
        self._cfg_weight = self._check_cfg_weight(value)

    def settings(self) -> str:
        """One line saying which J and w the policy acts with, and where each comes from."""
        trained = self.trained_with

        def origin(value: float, default: float | None, config: float) -> str:
            if default is not None and value == default:
                return "as trained"
            if default is None and value == config:
                return "the config's: the model folder records no training settings"
            return "given"

        j_from = origin(
            self._steps,
            None if trained is None else trained.scene_steps,
            self.config.imagine.euler_steps,
        )
        w_from = origin(
            self._cfg_weight,
            None if trained is None else trained.cfg_weight,
            self.config.guidance_weight,
        )
        return f"J = {self._steps} ({j_from}), w = {self._cfg_weight:g} ({w_from})"

    @property
    def ensemble_decay(self) -> float:
        """How fast older chunk predictions lose weight (a finite float; 0 weighs all equally).

        Starts at ``policy.ensemble_decay``; only matters with ``policy.chunk`` > 1 (module doc).
        """
        return self._decay

    @ensemble_decay.setter
    def ensemble_decay(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
            raise InvalidInputError(f"ensemble_decay must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise InvalidInputError(f"ensemble_decay must be finite, got {value!r}")
        self._decay = float(value)

    @property
    def instruction(self) -> str | None:
        """The instruction used when an observation carries none."""
        return self._instruction

    @property
    def memory(self) -> Tensor | None:
        """(1, N, d) a copy of the memory ``m_t``.

        None (the zero state ``m_0``) before the first step after :meth:`reset` or
        :meth:`zero_memory`.
        """
        return None if self._memory is None else self._memory.clone()

    @property
    def diagnostics(self) -> PolicyDiagnostics | None:
        """What the last :meth:`act` computed (``Ŝ_t``, slots, attention); None before it."""
        return self._diagnostics

    # ------------------------------------------------------------------------------------------
    # Episode control
    # ------------------------------------------------------------------------------------------

    def reset(self, instruction: str | None = None) -> None:
        """Start an episode: zero memory, no diagnostics, the noise generator re-seeded.

        Args:
            instruction: the new default instruction; None keeps the current one.
        """
        if instruction is not None:
            self._instruction = _check_instruction(instruction)
        self._memory = None
        self._diagnostics = None
        self._step = 0
        self._plans = []
        if self._seed is None:
            self._generator = None
        else:
            self._generator = torch.Generator(device=self.device).manual_seed(self._seed)

    def seed(self, value: int | None) -> None:
        """Set the start-noise seed that the next :meth:`reset` applies.

        Evaluation calls this with each episode's seed, so that every arm of a comparison
        draws the same noise.

        Args:
            value: the seed, or None for torch's global generator.
        """
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise InvalidInputError(f"seed must be an int or None, got {value!r}")
        self._seed = value

    def zero_memory(self) -> None:
        """Zero the memory only (the memory-zeroing diagnostic); noise and step count go on."""
        self._memory = None

    # ------------------------------------------------------------------------------------------
    # Acting
    # ------------------------------------------------------------------------------------------

    def act(self, observation: Mapping[str, Any]) -> NDArray[np.float32]:
        """One policy update: image, proprioception and instruction in, action out.

        Args:
            observation: ``{"rgb": (H, W, 3) uint8, "proprio": (P,) float, "instruction":
                str}``; ``"instruction"`` may be left out when the policy has one.

        Returns:
            (A,) float32 action in robot units (de-normalised with the model's statistics).

        Raises:
            InvalidInputError: a missing key or no instruction at all.
            InvalidDtypeError: ``rgb`` is not uint8.
            ShapeError: ``rgb`` is not (H, W, 3) or ``proprio`` is not (P,).
            NonFiniteError: ``proprio`` or the computed action holds NaN or inf (the memory
                keeps its previous state).
        """
        if not isinstance(observation, Mapping):
            raise InvalidInputError(
                f"observation must be a mapping with 'rgb' and 'proprio', got "
                f"{type(observation).__name__}"
            )
        for key in ("rgb", "proprio"):
            if key not in observation:
                raise InvalidInputError(f"observation has no {key!r} (keys: {list(observation)})")
        image = self._image(observation["rgb"])
        raw = self._proprio(observation["proprio"])  # (1, P) environment units
        proprio = torch.from_numpy(self.coding.observe(raw[0].cpu().numpy())).to(self.device)[None]
        language = self._embedding(observation.get("instruction"))
        model = self.model
        with torch.inference_mode():
            lst = model.lst(image)  # (1, N, d)
            memory, context = model.imagine.step(lst, self._memory)
            sample = model.imagine.sample if self.sampler == "fast" else model.imagine.sample_naive
            scene = sample(context, self._steps, self._cfg_weight, generator=self._generator)
            chunk, focus = model.act_chunk_from_scene(
                scene, model.normalize_proprio(proprio), language
            )
            chunk = model.denormalize_action(chunk)[0]  # (C, A)
        if not bool(torch.isfinite(chunk).all()):
            raise NonFiniteError(
                f"the policy produced a non-finite action {chunk[0].tolist()}; hold the robot "
                "(the memory was left at its previous state)"
            )
        here = raw.cpu().numpy().repeat(chunk.shape[0], axis=0)  # (C, P)
        plan = self.coding.decode(here, chunk.cpu().numpy())  # (C, A) robot units
        self._plans = [*self._plans[-(plan.shape[0] - 1) :], plan] if plan.shape[0] > 1 else [plan]
        decoded = self._ensemble()
        self._memory = memory
        self._step += 1
        self._diagnostics = PolicyDiagnostics(
            step=self._step,
            scene=scene[0].cpu(),
            slots=None if focus.slots is None else focus.slots[0].cpu(),
            attention=None if focus.attention is None else focus.attention[0].cpu(),
        )
        return decoded

    # ------------------------------------------------------------------------------------------

    def _ensemble(self) -> NDArray[np.float32]:
        """(A,) the weighted mean of the held plans' predictions for the current step."""
        newest = len(self._plans) - 1
        # The plan made i calls ago predicted the current step at its position i.
        rows = np.stack([plan[newest - j] for j, plan in enumerate(self._plans)])  # oldest first
        age = np.arange(newest, -1, -1, dtype=np.float64)
        weight = np.exp(-self._decay * age)
        mean = (weight[:, None] * rows).sum(axis=0) / weight.sum()
        return self.coding.snap(mean.astype(np.float32))

    def _image(self, rgb: object) -> Tensor:
        array = np.asarray(rgb)
        if array.ndim != 3:
            raise ShapeError(f"observation['rgb'] must be (H, W, 3), got {array.shape}")
        return images_to_tensor(  # (1, 3, S, S)
            array[None],
            self.config.encoder.image_size,
            device=self.device,
            name="observation['rgb']",
        )

    def _proprio(self, proprio: object) -> Tensor:
        width = self.config.policy.proprio_dim
        if isinstance(proprio, Tensor):
            value = proprio.detach().to(device="cpu", dtype=torch.float32)
        else:
            try:
                value = torch.from_numpy(np.array(proprio, dtype=np.float32))
            except (TypeError, ValueError) as exc:
                raise InvalidDtypeError(
                    f"observation['proprio'] must be an array of numbers, got {proprio!r}"
                ) from exc
        if value.shape != (width,):
            raise ShapeError(f"observation['proprio'] must be ({width},), got {tuple(value.shape)}")
        if not bool(torch.isfinite(value).all()):
            raise NonFiniteError(f"observation['proprio'] holds NaN or inf: {value.tolist()}")
        return value.to(self.device)[None]  # (1, P)

    def _embedding(self, instruction: object) -> Tensor:
        text = self._instruction if instruction is None else _check_instruction(instruction)
        if text is None:
            raise InvalidInputError(
                "no instruction: give observation['instruction'] or LifdPolicy(instruction=...)"
            )
        cached = self._embeddings.get(text)
        if cached is None:
            if self._language is None:
                self._language = _shared_language(self.config.policy)
            cached = self._language.encode_one(text).to(self.device)[None]  # (1, E)
            self._embeddings[text] = cached
        return cached

    def _check_steps(self, steps: object) -> int:
        if steps is None:
            if self.trained_with is not None:
                return self.trained_with.scene_steps
            return self.config.imagine.euler_steps
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or int(steps) < 1:
            raise InvalidInputError(f"steps must be an int >= 1, got {steps!r}")
        return int(steps)

    def _check_cfg_weight(self, weight: object) -> float:
        if weight is None:
            if self.trained_with is not None and not (
                self.config.ablation.no_cfg and self.trained_with.cfg_weight != 0.0
            ):
                return self.trained_with.cfg_weight
            return self.config.guidance_weight
        if isinstance(weight, bool) or not isinstance(weight, (int, float, np.floating)):
            raise InvalidInputError(f"cfg_weight must be a number >= 0, got {weight!r}")
        w = float(weight)
        if not math.isfinite(w) or w < 0.0:
            raise InvalidInputError(f"cfg_weight must be a finite number >= 0, got {weight!r}")
        if w != 0.0 and self.config.ablation.no_cfg:
            raise InvalidInputError(
                f"the no_cfg ablation runs the conditional field only; cfg_weight {w} would "
                "bring guidance back"
            )
        return w


@functools.lru_cache(maxsize=4)
def _shared_language(config: PolicyConfig) -> LanguageEncoder:
    """One configured sentence encoder per process and config, shared by every policy."""
    return LanguageEncoder(config)


def _check_instruction(instruction: object) -> str:
    if not isinstance(instruction, str):
        raise InvalidDtypeError(
            f"instruction must be a str, got {type(instruction).__name__} {instruction!r}"
        )
    if not instruction.strip():
        raise InvalidInputError(f"instruction is empty or whitespace only: {instruction!r}")
    return instruction
