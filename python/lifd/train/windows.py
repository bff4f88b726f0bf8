"""Training windows over the frozen-feature caches (truncated BPTT), split by episode.

Shapes: B windows, T steps per window, N LST tokens, M scene tokens, d width, P proprioception,
A action, L language width.

A :class:`TrainData` ties the aligned caches of one demo store together (frames, targets and,
for the policy stage, scenes; see :mod:`lifd.train.cache`), splits the episodes into a training
and a held-out set (by episode, reproducibly from a seed) and draws windows of T consecutive
steps of training episodes. The draw of step ``s`` on rank ``r`` depends only on ``(seed, s,
r)`` (the analogue of ``DistributedSampler``'s per-rank seeding), so a resumed run sees exactly
the windows an uninterrupted one would, without saving any sampler state, and the ranks of a
DDP run see different windows.

Our readings: a window never crosses an episode boundary; it starts uniformly among the
positions that keep it inside its episode (episodes are drawn in proportion to how many such
positions they have), and an episode shorter than T gives one window padded at its end
(``valid`` false there). The memory starts from zero at the first step of every window
(truncated BPTT); ``episode_start`` marks windows that begin at an episode's first step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from lifd.data.store import EpisodeStore
from lifd.errors import InvalidInputError

__all__ = ["Normalizer", "TrainData", "WindowBatch", "split_episodes"]

# Fields read from each cache.
_FRAME_FIELDS = ("lst", "proprio", "action", "language", "view_row")
_TARGET_FIELDS = ("target", "target_mask")


@dataclass(frozen=True)
class WindowBatch:
    """A batch of windows as torch tensors (on the CPU until :meth:`to`).

    Attributes:
        lst: (B, T, N, d) LST ``T_t`` of the policy frames.
        proprio: (B, T, P) proprioception (raw units; normalise with :class:`Normalizer`).
        action: (B, T, A) demonstrated actions (raw units).
        language: (B, T, L) instruction embedding ``e_L``.
        valid: (B, T) bool, false on padded steps.
        episode_start: (B, T) bool, true where the step is its episode's first.
        episode: (B,) int64 cache episode of each window.
        start: (B,) int64 first step of each window.
        view_row: (B, T) int64 row of the step in the views cache, -1 without views.
        target: (B, T, M, d) ``S*_t`` (zeros where ``target_mask`` is false), or None.
        target_mask: (B, T) bool, true on valid steps with a teacher target, or None.
        scene: (B, T, M, d) cached ``Ŝ_t``, or None.
        future: (B, T, C, A) each step's action and the C - 1 after it (C = ``TrainData``'s
            ``chunk``), positions rebased onto the step's TCP when the data has a
            ``tcp_index``; zeros where ``future_valid`` is false. C = 1: ``action[:, :, None]``.
        future_valid: (B, T, C) bool: the step is valid and its episode reaches ``t + k``.
    """

    lst: Tensor
    proprio: Tensor
    action: Tensor
    language: Tensor
    valid: Tensor
    episode_start: Tensor
    episode: Tensor
    start: Tensor
    view_row: Tensor
    target: Tensor | None = None
    target_mask: Tensor | None = None
    scene: Tensor | None = None
    future: Tensor | None = None
    future_valid: Tensor | None = None

    def to(self, device: torch.device) -> WindowBatch:
        """The same batch with every tensor on ``device``."""
        if device.type == "cpu":
            return self
        moved: dict[str, Any] = {
            k: None if v is None else v.to(device) for k, v in vars(self).items()
        }
        return WindowBatch(**moved)


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension statistics of actions and proprioception of the training episodes.

    Attributes:
        action_mean: (A,) mean.
        action_std: (A,) standard deviation (at least ``1e-3``, so constant dimensions pass).
        proprio_mean: (P,) mean.
        proprio_std: (P,) standard deviation (at least ``1e-3``).
    """

    action_mean: Tensor
    action_std: Tensor
    proprio_mean: Tensor
    proprio_std: Tensor

    def action(self, action: Tensor) -> Tensor:
        """Normalised actions, (..., A)."""
        return (action - self.action_mean.to(action)) / self.action_std.to(action)

    def unaction(self, action: Tensor) -> Tensor:
        """Actions in raw units from normalised ones, (..., A)."""
        return action * self.action_std.to(action) + self.action_mean.to(action)

    def proprio(self, proprio: Tensor) -> Tensor:
        """Normalised proprioception, (..., P)."""
        return (proprio - self.proprio_mean.to(proprio)) / self.proprio_std.to(proprio)

    def as_dict(self) -> dict[str, Tensor]:
        """The four tensors by name (for checkpoints and model buffers)."""
        return dict(vars(self))


def split_episodes(
    count: int, held_out: float, seed: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Training and held-out episode indices, a reproducible random split.

    Args:
        count: episodes in the store (>= 2 when ``held_out > 0``).
        held_out: fraction of episodes held out, in [0, 1); at least one when positive.
        seed: the split's seed.

    Returns:
        ``(train, held_out)`` sorted int64 arrays.
    """
    if not 0.0 <= held_out < 1.0:
        raise InvalidInputError(f"held-out fraction must be in [0, 1), got {held_out}")
    if count < 1 or (held_out > 0 and count < 2):
        raise InvalidInputError(
            f"{count} episode(s) cannot be split into training and held-out episodes"
        )
    order = np.random.default_rng([seed, 7]).permutation(count)
    n_held = 0 if held_out == 0 else min(max(1, round(held_out * count)), count - 1)
    return np.sort(order[n_held:]).astype(np.int64), np.sort(order[:n_held]).astype(np.int64)


def _split_by_source(
    frames: EpisodeStore, held_out: float, seed: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """:func:`split_episodes` over the demo episodes of a frames cache, copies kept together.

    An occluded copy (metadata ``occluded`` > 0) goes where its source demo episode goes, so no
    held-out scene is trained on; the held-out episodes are the unoccluded ones only, so their
    scores mean the same with and without copies. Without copies this is
    ``split_episodes(len(frames), held_out, seed)``.
    """
    metas = [frames.meta(i) for i in range(len(frames))]
    source = np.array([int(m.get("source", i)) for i, m in enumerate(metas)], np.int64)
    occluded = np.array([int(m.get("occluded", 0)) for m in metas], np.int64)
    demos = np.unique(source)
    train, held = split_episodes(len(demos), held_out, seed)
    in_train = np.isin(source, demos[train])
    in_held = np.isin(source, demos[held]) & (occluded == 0)
    return np.flatnonzero(in_train).astype(np.int64), np.flatnonzero(in_held).astype(np.int64)


class TrainData:
    """Aligned caches of one demo store, split by episode, with window sampling.

    Args:
        frames: the frames cache folder (``lifd.train.cache.build_frames``).
        targets: the targets cache folder, or None (the policy stage needs none).
        scenes: the scenes cache folder, or None.
        held_out: fraction of episodes held out.
        seed: split and window seed.
        chunk: C, the actions per step of ``WindowBatch.future`` (``policy.chunk``).
        tcp_index: where the TCP position sits in the proprioception when the cached actions
            are coded relative to it (``tcp_relative``): ``future`` then holds each step's
            later positions relative to the step's own TCP. None: actions are used as stored.
    """

    def __init__(
        self,
        frames: Path,
        targets: Path | None = None,
        scenes: Path | None = None,
        *,
        held_out: float = 0.2,
        seed: int = 0,
        chunk: int = 1,
        tcp_index: int | None = None,
    ) -> None:
        if isinstance(chunk, bool) or chunk < 1:
            raise InvalidInputError(f"chunk must be an int >= 1, got {chunk!r}")
        self.chunk = chunk
        self.tcp_index = tcp_index
        self.frames = EpisodeStore.open(frames / "store")
        self.targets = None if targets is None else EpisodeStore.open(targets / "store")
        self.scenes = None if scenes is None else EpisodeStore.open(scenes / "store")
        lengths = self.frames.lengths
        for name, other in (("targets", self.targets), ("scenes", self.scenes)):
            if other is not None and not np.array_equal(other.lengths, lengths):
                raise InvalidInputError(f"the {name} cache does not match the frames cache")
        self.lengths = lengths
        self.seed = seed
        self.train_episodes, self.held_out_episodes = _split_by_source(self.frames, held_out, seed)

    def normalizer(self) -> Normalizer:
        """Action and proprioception statistics of the training episodes."""
        acts = np.concatenate([self.frames.read(int(e), "action") for e in self.train_episodes])
        props = np.concatenate([self.frames.read(int(e), "proprio") for e in self.train_episodes])

        def stats(x: NDArray[np.float32]) -> tuple[Tensor, Tensor]:
            t = torch.from_numpy(np.asarray(x, np.float64))
            return t.mean(0).float(), t.std(0, correction=0).clamp(min=1e-3).float()

        am, ast = stats(acts)
        pm, pst = stats(props)
        return Normalizer(am, ast, pm, pst)

    def train_targets(self) -> Tensor:
        """(S, M, d) every teacher target ``S*_t`` of the training episodes (masked steps only)."""
        if self.targets is None:
            raise InvalidInputError("this TrainData has no targets cache")
        rows = []
        for e in self.train_episodes:
            mask = np.asarray(self.targets.read(int(e), "target_mask"), dtype=bool)
            if mask.any():
                rows.append(np.asarray(self.targets.read(int(e), "target"))[mask])
        if not rows:
            raise InvalidInputError("the training episodes have no step with a teacher target")
        return torch.from_numpy(np.concatenate(rows).astype(np.float32))

    def train_lst(self, limit: int = 4096) -> Tensor:
        """(S, N, d) LST of training frames: every k-th step, k the smallest with S <= ``limit``."""
        return self._every_kth(self.frames, "lst", limit)

    def train_scenes(self, limit: int = 4096) -> Tensor:
        """(S, M, d) cached ``Ŝ_t`` of training frames, thinned as :meth:`train_lst`."""
        if self.scenes is None:
            raise InvalidInputError("this TrainData has no scenes cache")
        return self._every_kth(self.scenes, "scene", limit)

    def _every_kth(self, store: EpisodeStore, field: str, limit: int) -> Tensor:
        # Frames of the training episodes counted in order; keep those at multiples of k, read
        # one episode at a time so that only the kept rows are held.
        stride = max(1, -(-int(self.lengths[self.train_episodes].sum()) // max(limit, 1)))
        rows, offset = [], 0
        for e in self.train_episodes:
            first = -offset % stride
            rows.append(np.asarray(store.read(int(e), field))[first::stride])
            offset += int(self.lengths[e])
        return torch.from_numpy(np.concatenate(rows).astype(np.float32))

    def draw(
        self, batch: int, length: int, step: int, rank: int = 0
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """The windows of training step ``step`` on rank ``rank``: (B,) episodes and starts."""
        if batch <= 0 or length <= 0:
            raise InvalidInputError(f"batch ({batch}) and window ({length}) must be positive")
        eps = self.train_episodes
        positions = np.maximum(self.lengths[eps] - length + 1, 1)
        rng = np.random.default_rng([self.seed, step, rank, 11])
        chosen = rng.choice(eps, size=batch, p=positions / positions.sum())
        top = np.maximum(self.lengths[chosen] - length, 0)
        starts = (rng.random(batch) * (top + 1)).astype(np.int64)
        return chosen.astype(np.int64), starts

    def sample(self, batch: int, length: int, step: int, rank: int = 0) -> WindowBatch:
        """B training windows of T steps for one optimiser step (see :meth:`draw`)."""
        episodes, starts = self.draw(batch, length, step, rank)
        return self.gather(episodes, starts, length)

    def gather(
        self, episodes: NDArray[np.int64], starts: NDArray[np.int64], length: int
    ) -> WindowBatch:
        """Given windows: ``episodes[b]`` from ``starts[b]``, T = ``length`` steps each."""
        win = self.frames.gather_windows(episodes, starts, length, list(_FRAME_FIELDS))
        data = {k: torch.from_numpy(v) for k, v in win.data.items()}
        valid = torch.from_numpy(win.valid)
        t = torch.from_numpy(win.start)[:, None] + torch.arange(length)[None, :]
        target = mask = scene = None
        if self.targets is not None:
            tw = self.targets.gather_windows(episodes, starts, length, list(_TARGET_FIELDS))
            target = torch.from_numpy(tw.data["target"])
            mask = torch.from_numpy(tw.data["target_mask"]) & valid
        if self.scenes is not None:
            scene = torch.from_numpy(
                self.scenes.gather_windows(episodes, starts, length, ["scene"]).data["scene"]
            )
        future, future_valid = self._future(episodes, starts, length, data, valid)
        return WindowBatch(
            lst=data["lst"],
            proprio=data["proprio"],
            action=data["action"],
            language=data["language"],
            valid=valid,
            episode_start=(t == 0) & valid,
            episode=torch.from_numpy(win.episode),
            start=torch.from_numpy(win.start),
            view_row=torch.where(valid, data["view_row"], torch.full_like(data["view_row"], -1)),
            target=target,
            target_mask=mask,
            scene=scene,
            future=future,
            future_valid=future_valid,
        )

    def _future(
        self,
        episodes: NDArray[np.int64],
        starts: NDArray[np.int64],
        length: int,
        window: dict[str, Tensor],
        valid: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """(B, T, C, A) chunk targets and their (B, T, C) validity (see ``WindowBatch``)."""
        c = self.chunk
        if c == 1:
            future, future_valid = window["action"][:, :, None], valid[:, :, None]
            return torch.where(future_valid[..., None], future, 0.0), future_valid
        ext = self.frames.gather_windows(episodes, starts, length + c - 1, ["action", "proprio"])
        action = torch.from_numpy(ext.data["action"])  # (B, T + C - 1, A)
        future = action.unfold(1, c, 1).transpose(-1, -2).clone()  # (B, T, C, A)
        future_valid = torch.from_numpy(ext.valid).unfold(1, c, 1) & valid[:, :, None]
        if self.tcp_index is not None:
            i = self.tcp_index
            tcp = torch.from_numpy(ext.data["proprio"])[..., i : i + 3]  # (B, T + C - 1, 3)
            later = tcp.unfold(1, c, 1).transpose(-1, -2)  # (B, T, C, 3): TCP at t + k
            future[..., :3] += later - tcp[:, :length, None]
        future = torch.where(future_valid[..., None], future, torch.zeros_like(future))
        return future, future_valid

    def episodes_whole(self, episodes: NDArray[np.int64]) -> WindowBatch:
        """Whole episodes as one batch, padded at the end to the longest (for evaluation)."""
        if len(episodes) == 0:
            raise InvalidInputError("no episode to gather")
        horizon = int(self.lengths[episodes].max())
        return self.gather(episodes, np.zeros_like(episodes), horizon)

    def view_lst(self, views_dir: Path) -> dict[int, Tensor]:
        """Every episode's training-view LST in memory: episode -> (K, V, N, d)."""
        views = EpisodeStore.open(views_dir / "store")
        return {
            index: torch.from_numpy(np.array(views.read(index, "views_lst")))
            for index in range(len(views))
            if views.lengths[index]
        }
