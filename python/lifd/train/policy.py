"""Stage 4: slots and the Do policy on frozen perception and completion (``lifd train policy``).

Shapes: B windows, T steps per window, M scene tokens, d width, P proprioception, A action,
L language width.

E, the teacher and Imagine are frozen, so the completed scene ``Ŝ_t`` of every frame is computed
once: Imagine runs over each whole episode with its memory carried from the first step (as the
deployed policy runs) and samples ``Ŝ_t`` with a small number J of Euler steps from a fixed seed
(cached, :func:`lifd.train.cache.build_scenes`). Each optimiser step then reads B windows of T
steps of ``Ŝ_t``, proprioception, ``e_L`` and actions, runs slot attention (or the no-slots
readout) and the policy head, and minimises eq. 8 (L1 + ``lambda_tv`` smoothness) on normalised
actions, plus ``focus.reconstruction_weight`` times an auxiliary loss of ours: a linear decoder
must rebuild the standardised ``Ŝ_t`` from ``vec(Z_t)`` (probes showed the slots losing the
block's position that ``Ŝ_t`` carries; the decoder is not part of the exported model).
Actions and proprioception are normalised per dimension with the training episodes' mean and
standard deviation (:class:`~lifd.train.windows.Normalizer`), saved with the weights.

Held-out episodes are scored before and after: the L1 term of eq. 8 in the actions' own units
(the sum of absolute errors over the A components, mean over steps).

Under ``ablation.film_only`` (no completion objective, :mod:`lifd.imagine.model`) Imagine is not
frozen: its memory, fusion and readout train here with the slots and head. Each window runs the
memory from zero over its T steps (truncated BPTT, as stage 3) and the readout's scene of every
step, with gradient, feeds Focus; the cached scenes of the untrained readout give only the
slots' standardisation and the "before" score, and the trained readout's scenes are cached again
for the "after" score. Both scores then carry ``sci``, the readout's SCI against the teacher,
and the folder also holds the trained ``imagine.safetensors``.

Output folder: ``metrics.jsonl``, ``tb/``, ``ckpt-*/``, ``policy.safetensors`` (readout, head
and normalisation), ``model/`` (the whole :class:`lifd.model.LifdModel`: E, teacher, Imagine,
Focus, Do and the normalisation, for ``lifd eval``), ``config.yaml``, ``report.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from lifd.config import LifdConfig
from lifd.config import save as save_config
from lifd.do.policy import (
    PolicyHead,
    chunk_loss,
    gripper_classes,
    make_policy_head,
    policy_loss,
)
from lifd.errors import InvalidInputError
from lifd.files import save_tensors_atomic
from lifd.focus.slots import SceneReadout, make_readout
from lifd.imagine.model import Imagine
from lifd.train.cache import build_scenes, module_fingerprint
from lifd.train.imagine import evaluate_imagine
from lifd.train.loop import train_loop
from lifd.train.options import RunOptions, StoreOptions
from lifd.train.parts import (
    export_model,
    fresh_imagine,
    load_module,
    run_report,
    scored_episodes,
    setup_run,
)
from lifd.train.statistics import (
    set_imagine_statistics,
    set_scene_statistics,
    store_trained_with,
)
from lifd.train.windows import Normalizer, TrainData, WindowBatch

__all__ = [
    "PolicyObjective",
    "PolicyRun",
    "evaluate_policy",
    "film_scenes",
    "fresh_policy",
    "train_policy",
]


@dataclass
class PolicyRun:
    """What a stage-4 run did (held-out L1 before and after, steps, wall time)."""

    out_dir: Path
    steps: int
    before: dict[str, float]
    after: dict[str, float]
    seconds: float
    samples_per_s: float
    resumed_from: int | None = None


class PolicyParts(nn.Module):
    """Focus readout, Do head and the normalisation buffers: what stage 4 trains and saves.

    Attributes:
        readout: slot attention (or the no-slots global readout).
        head: the policy MLP.
        decoder: the linear map vec(Z_t) (K·d) -> standardised scene (M·d) of the auxiliary
            reconstruction loss (``focus.reconstruction_weight``), or None without it. Training
            only: the exported model has no decoder.
        action_mean, action_std: (A,) buffers.
        proprio_mean, proprio_std: (P,) buffers.
    """

    action_mean: Tensor
    action_std: Tensor
    proprio_mean: Tensor
    proprio_std: Tensor

    def __init__(
        self,
        readout: SceneReadout,
        head: PolicyHead,
        norm: Normalizer,
        decoder: nn.Linear | None = None,
    ) -> None:
        super().__init__()
        self.readout = readout
        self.head = head
        self.decoder = decoder
        for name, value in norm.as_dict().items():
            self.register_buffer(name, value.clone())

    @property
    def normalizer(self) -> Normalizer:
        """The normalisation held in the buffers."""
        return Normalizer(self.action_mean, self.action_std, self.proprio_mean, self.proprio_std)

    def predict(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Normalised actions of windows.

        Args:
            scene: (B, T, M, d) ``Ŝ_t``.
            proprio: (B, T, P) raw proprioception.
            language: (B, T, L) ``e_L``.
            generator: slot-init noise in training mode.

        Returns:
            (B, T, H) the head's raw output (normalised actions, H = A; with gripper levels the
            continuous components and the level scores: :meth:`actions`).
        """
        return self.predict_chunk(scene, proprio, language, generator)[:, :, 0]

    def predict_chunk(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """(B, T, C, H) raw head output of each step's chunk (:meth:`predict`'s arguments)."""
        return self._chunk_and_features(scene, proprio, language, generator)[0]

    def predict_and_reconstruct(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`predict_chunk` and the () auxiliary reconstruction loss of the same slots.

        The loss is the mean squared error between ``decoder(vec(Z_t))`` and the readout's
        standardised ``Ŝ_t`` (a target without gradient), over every step and element; 0
        without a decoder.
        """
        out, features = self._chunk_and_features(scene, proprio, language, generator)
        if self.decoder is None:
            return out, out.new_zeros(())
        target = self.readout.standardize(scene.flatten(0, 1)).detach().flatten(1)  # (B·T, M·d)
        return out, (self.decoder(features) - target).square().mean()

    def _chunk_and_features(
        self,
        scene: Tensor,
        proprio: Tensor,
        language: Tensor,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor]:
        """(B, T, C, H) raw head output and the (B·T, K·d) Focus features it read."""
        b, t = scene.shape[:2]
        focus = self.readout(scene.flatten(0, 1), generator=generator)
        out: Tensor = self.head.chunk(
            focus.features.reshape(b, t, -1), self.normalizer.proprio(proprio), language
        )
        return out, focus.features

    def actions(self, out: Tensor) -> Tensor:
        """(..., H) raw head output -> (..., A) normalised actions (the best-scored level)."""
        return self.head.actions(out, self.action_mean, self.action_std)

    def gripper(self, action: Tensor) -> Tensor | None:
        """(...) level indices of raw demo actions (..., A); None without gripper levels."""
        return gripper_classes(action, self.head.levels) if self.head.num_levels else None


def chunking(config: LifdConfig) -> dict[str, Any]:
    """``TrainData``'s ``chunk`` and ``tcp_index`` arguments for a policy config."""
    relative = config.policy.action_coding == "tcp_relative"
    tcp_index = config.policy.tcp_index if relative else None
    return {"chunk": config.policy.chunk, "tcp_index": tcp_index}


def fresh_policy(config: LifdConfig, norm: Normalizer) -> PolicyParts:
    """Readout and head initialised from ``train.seed`` with the given normalisation."""
    torch.manual_seed(config.train.seed + 3)
    readout, head = make_readout(config), make_policy_head(config)
    decoder = None
    if config.focus.reconstruction_weight > 0:
        scene = config.teacher.num_queries * config.d
        decoder = nn.Linear(config.focus.num_slots * config.d, scene)
    return PolicyParts(readout, head, norm, decoder)


def film_scenes(imagine: Imagine, lst: Tensor) -> Tensor:
    """FiLM-only scenes of windows with gradient, the memory from zero at each window's start.

    Args:
        imagine: a ``film_only`` Imagine.
        lst: (B, T, N, d) LST of the windows' frames.

    Returns:
        (B, T, M, d) :meth:`Imagine.film_scene` of every step.
    """
    memory: Tensor | None = None
    scenes = []
    for i in range(lst.shape[1]):
        memory, ctx = imagine.step(lst[:, i], memory)
        scenes.append(imagine.film_scene(ctx))
    return torch.stack(scenes, dim=1)


class PolicyObjective(nn.Module):
    """Eq. 8 on normalised actions over windows of scenes, plus the slots' auxiliary loss.

    The scenes are the windows' cached ``Ŝ_t``, or, given a FiLM-only ``imagine``, its
    :func:`film_scenes` of the windows' LST (trained through). The auxiliary reconstruction loss
    is weighted by ``reconstruction_weight`` (a module, for DDP).
    """

    def __init__(
        self,
        parts: PolicyParts,
        lambda_tv: float,
        reconstruction_weight: float = 0.0,
        imagine: Imagine | None = None,
    ) -> None:
        super().__init__()
        if imagine is not None and not imagine.film_only:
            raise InvalidInputError("only a film_only Imagine trains through the policy's loss")
        self.parts = parts
        self.imagine = imagine
        self.lambda_tv = lambda_tv
        self.reconstruction_weight = reconstruction_weight

    def forward(
        self, batch: WindowBatch, generator: torch.Generator
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``(total, {"l1", "smooth", "gripper", "recon"})`` of one batch of windows."""
        assert batch.future is not None
        assert batch.future_valid is not None
        if self.imagine is not None:
            scene = film_scenes(self.imagine, batch.lst)
        else:
            assert batch.scene is not None
            scene = batch.scene
        pred, recon = self.parts.predict_and_reconstruct(
            scene, batch.proprio, batch.language, generator
        )
        loss = chunk_loss(
            pred,
            self.parts.normalizer.action(batch.future),
            lambda_tv=self.lambda_tv,
            valid=batch.future_valid,
            gripper=self.parts.gripper(batch.future),
        )
        total = loss.total + self.reconstruction_weight * recon
        scalars = {"l1": loss.l1, "smooth": loss.smoothness, "gripper": loss.gripper}
        return total, {**scalars, "recon": recon}


@torch.no_grad()
def evaluate_policy(
    parts: PolicyParts, data: TrainData, episodes: np.ndarray[Any, np.dtype[np.int64]]
) -> dict[str, float]:
    """Held-out eq. 8 L1 in raw action units (eval mode; the previous mode is restored).

    Returns:
        ``l1``: mean over valid steps of ``||Â_t - A*_t||_1``; ``l1_normalized``: the same on
        normalised actions; ``steps``: how many steps were scored.
    """
    was = parts.training
    parts.eval()
    device = parts.action_mean.device
    batch = data.episodes_whole(episodes).to(device)
    assert batch.scene is not None
    pred = parts.actions(parts.predict(batch.scene, batch.proprio, batch.language))
    parts.train(was)
    raw = policy_loss(
        parts.normalizer.unaction(pred), batch.action, lambda_tv=0.0, valid=batch.valid
    )
    norm = policy_loss(
        pred, parts.normalizer.action(batch.action), lambda_tv=0.0, valid=batch.valid
    )
    return {
        "l1": float(raw.l1),
        "l1_normalized": float(norm.l1),
        "steps": float(batch.valid.sum()),
    }


def train_policy(
    config: LifdConfig,
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    encoder_path: str | os.PathLike[str] | None = None,
    teacher_path: str | os.PathLike[str] | None = None,
    imagine_path: str | os.PathLike[str] | None = None,
    scene_steps: int = 4,
    options: RunOptions | None = None,
    demos: StoreOptions | None = None,
) -> PolicyRun:
    """Train slots and policy on scenes from the frozen Imagine; write the run folder.

    Under ``ablation.film_only`` the FiLM-only Imagine trains with them (module docstring).

    Args:
        config: the whole config (``focus``, ``policy``, ``ablation.no_slots``, ``train``).
        store: the demo store.
        out_dir: run folder (resumed when ``resume``).
        encoder_path: stage-1 ``encoder.safetensors`` (None: unadapted E).
        teacher_path: stage-2 ``teacher.safetensors`` (only part of the cache key here).
        imagine_path: stage-3 ``imagine.safetensors`` (None: an untrained Imagine; under
            ``film_only`` its start, LST statistics set from the training frames).
        options: how the call runs (`RunOptions`: steps, batch, checkpoints, resume,
            progress, process group, stop_after, evaluate).
        demos: how the demo store is read (`StoreOptions`: window, held-out fraction,
            language encoder, cache folder).
        scene_steps: J of the cached ``Ŝ_t`` (small: the scenes are computed once).

    Returns:
        A :class:`PolicyRun`.
    """
    options = options or RunOptions()
    steps, batch_size, resume, checkpoint_every, progress, where, stop_after = (
        options.steps,
        options.batch_size,
        options.resume,
        options.checkpoint_every,
        options.progress,
        options.where,
        options.stop_after,
    )
    demos = demos or StoreOptions()
    window, held_out, language, cache_dir = (
        demos.window,
        demos.held_out,
        demos.language,
        demos.cache_dir,
    )
    started = time.perf_counter()
    run = setup_run(
        config,
        store,
        out_dir,
        where=where,
        steps=steps,
        batch_size=batch_size,
        window=window,
        encoder_path=encoder_path,
        teacher_path=teacher_path,
        with_teacher=True,
        cache_dir=cache_dir,
        language=language,
        progress=progress,
    )
    where, out, caches = run.where, run.out, run.caches
    steps, batch_size, window = run.steps, run.batch_size, run.window
    encoder, teacher = run.encoder, run.teacher
    assert teacher is not None
    film = config.ablation.film_only
    imagine = fresh_imagine(config).to(where.device)
    if imagine_path is not None:
        load_module(imagine, imagine_path, "Imagine")
    elif film:
        lst_data = TrainData(caches.frames, held_out=held_out, seed=config.train.seed)
        set_imagine_statistics(imagine, lst_data)
    imagine.requires_grad_(False)

    def policy_data() -> TrainData:
        """The windows with the current Imagine's cached scenes (built on rank 0 first)."""
        imagine.eval()
        key = module_fingerprint(imagine)

        def scenes() -> Path:
            return build_scenes(
                caches.frames,
                imagine,
                key,
                steps=scene_steps,
                seed=config.train.seed,
                progress=progress and where.is_main,
            )

        if where.is_main:
            scene_dir = scenes()
            where.barrier()
        else:
            where.barrier()
            scene_dir = scenes()
        data = TrainData(
            caches.frames,
            caches.targets,
            scene_dir,
            held_out=held_out,
            seed=config.train.seed,
            **chunking(config),
        )
        return data

    def score(data: TrainData) -> dict[str, float]:
        scores = evaluate_policy(parts, data, held)
        if film:
            scores["sci"] = evaluate_imagine(imagine, data, held, steps=scene_steps)["sci"]
        return scores

    data = policy_data()
    parts = fresh_policy(config, data.normalizer()).to(where.device).train()
    set_scene_statistics(parts.readout, data, standardize=config.train.standardize_tokens)
    held = scored_episodes(data)
    before = score(data)
    trained: nn.Module = parts
    if film:
        imagine.requires_grad_(True).train()
        trained = nn.ModuleDict({"policy": parts, "imagine": imagine})
    result = train_loop(
        config=config,
        objective=PolicyObjective(
            parts,
            config.policy.lambda_tv,
            config.focus.reconstruction_weight,
            imagine if film else None,
        ),
        trained=trained,
        params=[p for p in trained.parameters() if p.requires_grad],
        batches=lambda s: data.sample(batch_size, window, s, where.rank).to(where.device),
        batch_size=batch_size,
        steps=steps,
        out=out,
        where=where,
        desc="policy" + (" (film-only)" if film else ""),
        state={"before": before},
        resume=resume,
        checkpoint_every=checkpoint_every,
        progress=progress,
        stop_after=stop_after,
    )
    before = result.state.get("before", before)
    imagine.requires_grad_(False)
    after = score(policy_data() if film else data)
    seconds = time.perf_counter() - started
    rate = result.samples / max(result.seconds, 1e-9)
    if where.is_main:
        save_tensors_atomic(parts.state_dict(), out / "policy.safetensors")
        if film:
            save_tensors_atomic(imagine.state_dict(), out / "imagine.safetensors")
        export_model(
            config,
            out / "model",
            encoder=encoder,
            teacher=teacher,
            imagine=imagine,
            readout=parts.readout,
            head=parts.head,
            norm=parts.normalizer,
            trained_with=store_trained_with(config, store, scene_steps, "staged"),
        )
        save_config(config, out / "config.yaml")
        extra = {"scene_steps": scene_steps, "film_only": film}
        report = run_report(run, result, extra, before, after, rate, seconds)
        (out / "report.json").write_text(json.dumps(report, indent=1))
    return PolicyRun(out, steps, before, after, seconds, rate, result.resumed_from)
