"""One closed-loop episode: perturb the policy image, step, and collect outcomes and SCI inputs.

Per step ``t`` (0-based control steps, the numbering of the paper's protocol):

1. memory zeroing: at every ``t`` in ``Perturbation.zero_memory_at`` the policy's
   ``zero_memory()`` is called before it sees the observation;
2. the policy image is perturbed: random squares cover ``Perturbation.occlusion`` of it (a new
   draw each step, from a generator seeded by the episode's reset seed, so every method sees
   the same squares), then the fixed gray ROI mask is applied at its active steps;
3. the policy acts; a non-finite or mis-shaped action stops the run with a clear error;
4. with a teacher, the unmasked training views of the *same* state are rendered and turned into
   ``S*_t`` by the frozen teacher; the policy's ``Ŝ_t`` is read from its diagnostics. These
   views never reach the policy;
5. the environment steps.

The episode's SCI uses the Rust core (`lifd.sci.scene_contradiction`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd import sci
from lifd.envs.occlusion import MAX_OCCLUDED_FRACTION, RoiMask, occlude_squares
from lifd.errors import ConfigError, NonFiniteError, ShapeError
from lifd.eval.envs import EvalEnv, Observation
from lifd.eval.seeds import EpisodeKey
from lifd.policy.protocol import Policy, scene_tokens

__all__ = ["Perturbation", "RolloutResult", "TeacherFn", "run_rollout"]

TeacherFn = Callable[[npt.NDArray[np.uint8]], npt.NDArray[np.float32]]
"""The frozen teacher: ``(V, h, w, 3)`` uint8 unmasked views (anchor first) -> ``(M, d)``
``S*_t``."""


@dataclass(frozen=True)
class Perturbation:
    """Interventions on the policy's input (none by default).

    Attributes:
        occlusion: fraction of each policy image covered by random squares, in [0, 0.6].
        occluder_squares: squares per image.
        roi: the fixed gray ROI mask and its steps, or None.
        zero_memory_at: steps at which the policy's memory is zeroed.
    """

    occlusion: float = 0.0
    occluder_squares: int = 1
    roi: RoiMask | None = None
    zero_memory_at: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        """Check the ranges (raises `lifd.errors.ConfigError`)."""
        if not 0.0 <= self.occlusion <= MAX_OCCLUDED_FRACTION:
            raise ConfigError(
                f"occlusion must be in [0, {MAX_OCCLUDED_FRACTION}], got {self.occlusion!r}"
            )
        if self.occluder_squares < 1:
            raise ConfigError(f"occluder_squares must be >= 1, got {self.occluder_squares!r}")
        if any(s < 0 for s in self.zero_memory_at):
            raise ConfigError(f"zero_memory_at steps must be >= 0, got {self.zero_memory_at!r}")

    @property
    def label(self) -> str:
        """A short description, e.g. ``"occlusion 30%"`` or ``"none"``."""
        parts = []
        if self.occlusion > 0:
            parts.append(f"occlusion {self.occlusion:.0%}")
        if self.roi is not None:
            parts.append(f"ROI mask {self.roi.first_step}-{self.roi.last_step}")
        if self.zero_memory_at:
            parts.append("zero memory at " + ",".join(str(s) for s in self.zero_memory_at))
        return ", ".join(parts) or "none"

    def to_json(self) -> dict[str, Any]:
        """The fields as a JSON object."""
        roi = None
        if self.roi is not None:
            roi = {"box": list(self.roi.box), "steps": [self.roi.first_step, self.roi.last_step]}
        return {
            "occlusion": self.occlusion,
            "occluder_squares": self.occluder_squares,
            "roi": roi,
            "zero_memory_at": list(self.zero_memory_at),
        }


@dataclass
class RolloutResult:
    """The outcome of one episode.

    Attributes:
        key: which episode.
        method: the policy's label.
        perturbation: what was done to the policy's input.
        success: the task was solved at some step.
        steps: steps taken H.
        first_success: the first successful step, or None.
        act_seconds: (H,) wall time of each ``policy.act`` [s].
        c: (H,) matched cosine ``c_t`` per step, with a teacher and a policy exposing tokens.
        sci: the episode SCI (needs H > warm-up), else None.
        frames: (H, h, w, 3) uint8 policy images as the policy saw them (when kept).
        proprio: (H, P) float32 (when kept).
        actions: (H, A) float32 (when kept).
        instruction: the episode's instruction.
        closest_approach: the least distance [m] between the gripper and a task object over
            the episode, from the environment's ``approach_distance`` (None without one).
        extra: anything else (``"video"``: the MP4 written for this episode).
    """

    key: EpisodeKey
    method: str
    perturbation: Perturbation
    success: bool
    steps: int
    first_success: int | None
    act_seconds: npt.NDArray[np.float64]
    c: npt.NDArray[np.float64] | None = None
    sci: float | None = None
    frames: npt.NDArray[np.uint8] | None = None
    proprio: npt.NDArray[np.float32] | None = None
    actions: npt.NDArray[np.float32] | None = None
    instruction: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    closest_approach: float | None = None

    @property
    def stepwise_sci(self) -> npt.NDArray[np.float64] | None:
        """(H,) ``SCI_t = 1 - c_t``, or None without SCI."""
        return None if self.c is None else 1.0 - self.c

    def summary(self) -> dict[str, Any]:
        """A JSON object of the scalar outcomes (no arrays but the stepwise SCI)."""
        return {
            "task": self.key.task,
            "seed_index": self.key.seed_index,
            "rollout": self.key.rollout,
            "episode_seed": self.key.seed,
            "method": self.method,
            "perturbation": self.perturbation.to_json(),
            "success": self.success,
            "steps": self.steps,
            "first_success": self.first_success,
            "mean_act_ms": float(self.act_seconds.mean() * 1e3) if self.steps else None,
            "sci": self.sci,
            "stepwise_sci": None if self.c is None else (1.0 - self.c).tolist(),
            "closest_approach_cm": None
            if self.closest_approach is None
            else 100.0 * self.closest_approach,
        }


def _seed_torch(seed: int) -> None:
    torch = sys.modules.get("torch")  # only when a policy already uses torch
    if torch is not None:
        torch.manual_seed(seed)


def _perturbed_image(
    rgb: npt.NDArray[np.uint8], step: int, perturb: Perturbation, rng: np.random.Generator
) -> npt.NDArray[np.uint8]:
    img = rgb
    if perturb.occlusion > 0:
        img = occlude_squares(
            img, perturb.occlusion, num_squares=perturb.occluder_squares, seed=rng
        ).images
    if perturb.roi is not None:
        img = perturb.roi.apply(img, step)
    return img


def _check_action(
    action: object, env: EvalEnv, step: int, key: EpisodeKey, method: str
) -> npt.NDArray[np.float32]:
    a = np.asarray(action, dtype=np.float32)
    if a.shape != env.action_low.shape:
        raise ShapeError(
            f"{method} on {key.name} step {step}: the policy returned an action of shape "
            f"{a.shape}, expected {env.action_low.shape}"
        )
    if not np.isfinite(a).all():
        raise NonFiniteError(
            f"{method} on {key.name} step {step}: the policy returned a non-finite action "
            f"{a.tolist()}; the episode was stopped before it reached the robot"
        )
    return a


def run_rollout(
    env: EvalEnv,
    policy: Policy,
    key: EpisodeKey,
    *,
    method: str = "policy",
    perturbation: Perturbation | None = None,
    teacher: TeacherFn | None = None,
    keep: bool = False,
    warmup: int = sci.DEFAULT_WARMUP,
) -> RolloutResult:
    """Run one episode to its end.

    Args:
        env: the task's environment.
        policy: the policy (reset here).
        key: the episode (its ``seed`` resets the environment and seeds the policy).
        method: the label stored in the result.
        perturbation: interventions on the policy input (None: none).
        teacher: the frozen teacher for the SCI (None: no SCI).
        keep: keep the policy images, proprioception and actions (for videos and the store).
        warmup: the SCI warm-up W.

    Returns:
        The :class:`RolloutResult`.

    Raises:
        NonFiniteError: the policy returned NaN or inf.
        ShapeError: a wrong action shape, or scene tokens that change shape.
        ConfigError: memory zeroing asked of a policy without ``zero_memory``.
    """
    perturb = perturbation or Perturbation()
    if perturb.zero_memory_at and not callable(getattr(policy, "zero_memory", None)):
        raise ConfigError(f"memory zeroing needs a policy with zero_memory(); {method} has none")
    rng = np.random.default_rng([key.seed, 0x0CC1])
    seed_fn = getattr(policy, "seed", None)
    if callable(seed_fn):
        seed_fn(key.seed)
    _seed_torch(key.seed)
    obs = env.reset(key.seed)
    policy.reset(instruction=obs["instruction"])
    zero_at = set(perturb.zero_memory_at)
    times: list[float] = []
    frames: list[npt.NDArray[np.uint8]] = []
    proprio: list[npt.NDArray[np.float32]] = []
    actions: list[npt.NDArray[np.float32]] = []
    generated: list[npt.NDArray[np.float32]] = []
    targets: list[npt.NDArray[np.float32]] = []
    success, first_success, step = False, None, 0
    instruction = str(obs["instruction"])
    near = _approach(env, None)
    while step < env.max_steps:
        if step in zero_at:
            policy.zero_memory()  # type: ignore[attr-defined]
        seen: Observation = {
            "rgb": _perturbed_image(obs["rgb"], step, perturb, rng),
            "proprio": obs["proprio"],
            "instruction": instruction,
        }
        t0 = time.perf_counter()
        action = _check_action(policy.act(seen), env, step, key, method)
        times.append(time.perf_counter() - t0)
        if teacher is not None:
            tokens = scene_tokens(policy)
            if tokens is not None:
                generated.append(tokens)
                targets.append(np.asarray(teacher(env.teacher_views()), dtype=np.float32))
        if keep:
            frames.append(seen["rgb"])
            proprio.append(np.asarray(obs["proprio"], dtype=np.float32))
            actions.append(action)
        out = env.step(action)
        obs = out.observation
        near = _approach(env, near)
        if out.success and not success:
            success, first_success = True, step
        step += 1
        if out.done:
            break
    c, episode_sci = _episode_sci(generated, targets, warmup, key)
    return RolloutResult(
        key=key,
        method=method,
        perturbation=perturb,
        success=success,
        steps=step,
        first_success=first_success,
        act_seconds=np.asarray(times, dtype=np.float64),
        c=c,
        sci=episode_sci,
        frames=np.stack(frames) if keep and frames else None,
        proprio=np.stack(proprio) if keep and proprio else None,
        actions=np.stack(actions) if keep and actions else None,
        instruction=instruction,
        closest_approach=near,
    )


def _approach(env: Any, best: float | None) -> float | None:  # noqa: ANN401 - an EvalEnv
    """The smaller of ``best`` and the environment's current approach distance (if it has one)."""
    fn = getattr(env, "approach_distance", None)
    now = fn() if callable(fn) else None
    if now is None:
        return best
    return float(now) if best is None else min(best, float(now))


def _episode_sci(
    generated: list[npt.NDArray[np.float32]],
    targets: list[npt.NDArray[np.float32]],
    warmup: int,
    key: EpisodeKey,
) -> tuple[npt.NDArray[np.float64] | None, float | None]:
    if not generated:
        return None, None
    shapes = {g.shape for g in generated}
    if len(shapes) != 1:
        raise ShapeError(f"{key.name}: the policy's scene tokens changed shape: {sorted(shapes)}")
    g, t = np.stack(generated), np.stack(targets)
    if g.shape[0] > warmup:
        res = sci.scene_contradiction(g, t, warmup=warmup)
        return res.c, res.sci
    return sci.scene_contradiction(g, t, warmup=0).c, None
