"""Torch datasets over an episode store: single steps for the encoder, windows for the memory.

Both datasets keep only the store's path; each process opens its own read-only handle on first
use (the native handle holds files and is never pickled), so they work with
``DataLoader(num_workers=k)`` under every start method (fork, spawn, forkserver). A store that is
still being written is fine: committed episodes become visible on :meth:`StepDataset.refresh`,
and :class:`WindowDataset` refreshes at the start of every epoch.

Example::

    steps = StepDataset("runs/demos", fields=["rgb", "proprio"])
    for batch in DataLoader(steps, batch_size=256, shuffle=True, num_workers=4):
        ...  # batch["rgb"]: (256, 224, 224, 3) uint8; batch["episode"], batch["step"]: (256,)

    windows = WindowDataset("runs/demos", batch=64, length=16, seed=0, batches_per_epoch=1000)
    loader = DataLoader(windows, batch_size=None, num_workers=4)
    for epoch in range(epochs):
        windows.set_epoch(epoch)
        for batch in loader:
            ...  # batch["rgb"]: (64, 16, 224, 224, 3); batch["valid"]: (64, 16) bool

Fork: the native core keeps one thread pool per process and builds a new one in a forked
child, so ``fork`` DataLoader workers use the parallel native gather like any other process.
"""

from __future__ import annotations

import operator
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from lifd.data.store import EpisodeStore, Field
from lifd.errors import InvalidInputError

__all__ = ["Sample", "StepDataset", "Transform", "WindowDataset"]

Sample = dict[str, torch.Tensor]
"""What the datasets yield: field name (and index keys) -> tensor."""

Transform = Callable[[Sample], Sample]
"""A callable applied to every item (a step, or a batch of windows) before it is returned."""

# Memory-mapped episodes kept open per process by a dataset (each costs a file mapping per field).
_CACHED_EPISODES = 64


class _LazyStore:
    """A read-only store handle opened by path on first use in each process.

    Pickling keeps the path only. A handle inherited through ``fork`` is replaced by a fresh one
    in the child.
    """

    def __init__(self, path: str) -> None:
        self._reset(path)

    def _reset(self, path: str) -> None:
        self.path = path
        self._pid = -1
        self._store: EpisodeStore | None = None
        self._arrays: OrderedDict[int, dict[str, NDArray[Any]]] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._reset(state["path"])

    def get(self) -> EpisodeStore:
        """This process's handle, opened now if needed."""
        pid = os.getpid()
        if self._store is None or self._pid != pid:
            self._store = EpisodeStore.open(self.path)
            self._pid = pid
            self._arrays = OrderedDict()
        return self._store

    def step(self, episode: int, t: int, name: str) -> NDArray[Any]:
        """(*shape) step ``t`` of one field of one episode.

        Uncompressed fields come from the cached memory map of the episode; a compressed field
        decodes that one step (caching decoded episodes would cost a whole episode of decoding
        and memory per item of a shuffled epoch).
        """
        store = self.get()
        if store._field(name).compression is None:
            mapped: NDArray[Any] = self.array(episode, name)[t]
            return mapped
        if episode >= len(store):
            store.refresh()  # an index taken from a newer view of the store
        decoded: NDArray[Any] = store.read(episode, name, t, t + 1)[0]
        return decoded

    def array(self, episode: int, name: str) -> NDArray[Any]:
        """(T, *shape) read-only memory map of one field of one episode (cached)."""
        store = self.get()
        arrays = self._arrays.get(episode)
        if arrays is None:
            if episode >= len(store):
                store.refresh()  # an index taken from a newer view of the store
            arrays = {}
            self._arrays[episode] = arrays
            while len(self._arrays) > _CACHED_EPISODES:
                self._arrays.popitem(last=False)
        else:
            self._arrays.move_to_end(episode)
        a = arrays.get(name)
        if a is None:
            a = store.episode(episode)[name]
            arrays[name] = a
        return a


def _store_path(store: EpisodeStore | str | os.PathLike[str]) -> str:
    """The directory of ``store``, which worker processes reopen."""
    if isinstance(store, EpisodeStore):
        if store.path is None:
            raise InvalidInputError(
                "an in-memory store cannot be reopened by DataLoader workers; use an on-disk "
                "store, or sample it directly with EpisodeStore.sample_windows"
            )
        return store.path
    if isinstance(store, str):
        return store
    if isinstance(store, os.PathLike):
        path = os.fspath(store)
        if isinstance(path, str):
            return path
    raise InvalidInputError(f"store must be an EpisodeStore or a path, got {type(store).__name__}")


def _check_fields(
    store: EpisodeStore, fields: Sequence[str] | None, reserved: tuple[str, ...]
) -> tuple[str, ...]:
    """The chosen field names, checked against the store and the keys the dataset adds."""
    if isinstance(fields, str):
        raise InvalidInputError(f"fields must be a sequence of names, not the string {fields!r}")
    names = tuple(f.name for f in store.fields) if fields is None else tuple(fields)
    if not names:
        raise InvalidInputError("fields must name at least one field")
    if len(set(names)) != len(names):
        raise InvalidInputError(f"fields has duplicates: {list(names)}")
    for name in names:
        store._field(name)  # raises UnknownFieldError
    clash = sorted(set(names) & set(reserved))
    if clash:
        raise InvalidInputError(
            f"field(s) {clash} clash with the keys {list(reserved)} the dataset adds; leave them "
            "out with fields="
        )
    return names


def _positive_int(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidInputError(f"{what} must be a positive int, got {value!r}")
    if value <= 0:
        raise InvalidInputError(f"{what} must be positive, got {value}")
    return int(value)


def _non_negative_int(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InvalidInputError(f"{what} must be a non-negative int, got {value!r}")
    if value < 0:
        raise InvalidInputError(f"{what} must be non-negative, got {value}")
    return int(value)


def _tensor(a: NDArray[Any]) -> torch.Tensor:
    """A tensor owning a copy of ``a`` (which may be a read-only memory map)."""
    return torch.from_numpy(np.array(a, copy=True, order="C"))


class StepDataset(Dataset[Sample]):
    """Map-style dataset of every step of every committed episode, in store order.

    Item ``i`` is step ``t`` of episode ``e``, counting steps episode after episode. Indices are
    fixed for the dataset's view of the store (taken at construction and at :meth:`refresh`), so
    a sampler's permutation stays valid while a writer appends.

    Each item is a dict of tensors that own their memory:

    - ``name``: (*shape) one step of each chosen field, with the field's dtype;
    - ``"episode"``: () int64, ``e``;
    - ``"step"``: () int64, ``t``.

    A DataLoader's default collation stacks them to (N, *shape) and (N,).

    Args:
        store: an on-disk :class:`EpisodeStore` (only its path is kept) or its directory.
        fields: which fields to read (default: all). None may be named "episode" or "step".
        transform: applied to every item before it is returned (it must be picklable for
            ``spawn`` workers).

    Raises:
        StoreIOError: ``store`` is not a store.
        UnknownFieldError: a name in ``fields`` is not a field of the store.
        InvalidInputError: ``fields`` is empty, has duplicates or clashes with the index keys;
            ``store`` is in memory.
    """

    def __init__(
        self,
        store: EpisodeStore | str | os.PathLike[str],
        fields: Sequence[str] | None = None,
        transform: Transform | None = None,
    ) -> None:
        """See the class docstring."""
        self._handle = _LazyStore(_store_path(store))
        self.fields: tuple[str, ...] = _check_fields(
            self._handle.get(), fields, ("episode", "step")
        )
        self.transform = transform
        self._offsets: NDArray[np.int64] = np.zeros(1, dtype=np.int64)
        self.refresh()

    @property
    def path(self) -> str:
        """The store's directory."""
        return self._handle.path

    @property
    def num_episodes(self) -> int:
        """E, the committed episodes in this dataset's view."""
        return len(self._offsets) - 1

    @property
    def offsets(self) -> NDArray[np.int64]:
        """(E + 1,) int64: episode ``e`` holds items ``offsets[e]`` to ``offsets[e + 1] - 1``."""
        return self._offsets.copy()

    def refresh(self) -> int:
        """Includes the episodes committed since the last refresh; returns the episode count.

        Existing indices keep their meaning (new steps get new, higher indices). A DataLoader
        copies the dataset when it starts an iteration, so refresh before that; workers kept
        alive with ``persistent_workers=True`` keep the view they started with.
        """
        store = self._handle.get()
        store.refresh()
        lengths = store.lengths.astype(np.int64, copy=False)
        offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        self._offsets = offsets
        return len(lengths)

    def __len__(self) -> int:
        """Total number of steps in this dataset's view."""
        return int(self._offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """The (episode, step) of item ``index`` (negative counts from the end).

        Raises:
            IndexError: ``index`` is out of range.
        """
        n = len(self)
        i = operator.index(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"step index {index} is out of range; the dataset has {n} steps")
        e = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return e, i - int(self._offsets[e])

    def __getitem__(self, index: int) -> Sample:
        """Item ``index``: a dict of (*shape) tensors plus () int64 "episode" and "step"."""
        e, t = self.locate(index)
        item = {name: _tensor(self._handle.step(e, t, name)) for name in self.fields}
        item["episode"] = torch.tensor(e, dtype=torch.int64)
        item["step"] = torch.tensor(t, dtype=torch.int64)
        return item if self.transform is None else self.transform(item)


class WindowDataset(IterableDataset[Sample]):
    """Iterable dataset of batches of windows, drawn by the store's sampler.

    Every element is already a whole batch (the store draws and gathers one in parallel), so use
    it with ``DataLoader(dataset, batch_size=None, num_workers=k)``. A batch is a dict of tensors:

    - ``name``: (B, T, *shape) each chosen field (zero on padded steps);
    - ``"valid"``: (B, T) bool, false on padded steps;
    - ``"episode"``: (B,) int64 episode of each window;
    - ``"start"``: (B,) int64 first step of each window (negative when padded).

    Batch ``j`` of epoch ``n`` is drawn from a seed derived from ``(seed, n, j)``. With ``k``
    workers, worker ``w`` makes batches ``w, w + k, w + 2k, ...``, and the DataLoader returns
    them in order ``0, 1, 2, ...``: no two workers make the same batch, and an epoch is the same
    sequence of batches for any number of workers (given the same committed episodes).

    Every iteration (epoch) refreshes the store first, so episodes committed since are drawn.
    Call :meth:`set_epoch` before each epoch to draw new batches (persistent workers do not see
    it: keep ``persistent_workers=False``).

    Args:
        store: an on-disk :class:`EpisodeStore` (only its path is kept) or its directory.
        batch: B, windows per batch.
        length: T, steps per window.
        fields: which fields to gather (default: all). None may be named "valid", "episode" or
            "start".
        seed: base seed of every draw.
        pad: allow windows that start before step 0 (see :meth:`EpisodeStore.sample_windows`).
        per_episode: draw the episode uniformly first, instead of uniformly over windows.
        batches_per_epoch: batches in an epoch, over all workers; None for an endless stream
            (then the store is refreshed only when an iteration starts).
        transform: applied to every batch before it is returned.

    Raises:
        StoreIOError: ``store`` is not a store.
        UnknownFieldError: a name in ``fields`` is not a field of the store.
        InvalidInputError: a non-positive ``batch``, ``length`` or ``batches_per_epoch``, a
            negative ``seed``, bad ``fields`` or an in-memory ``store``. Drawing from a store
            where no episode holds a window raises it when iterating.
    """

    def __init__(
        self,
        store: EpisodeStore | str | os.PathLike[str],
        batch: int,
        length: int,
        fields: Sequence[str] | None = None,
        *,
        seed: int = 0,
        pad: bool = False,
        per_episode: bool = False,
        batches_per_epoch: int | None = None,
        transform: Transform | None = None,
    ) -> None:
        """See the class docstring."""
        self.batch = _positive_int(batch, "batch")
        self.length = _positive_int(length, "window length")
        self.seed = _non_negative_int(seed, "seed")
        self.batches_per_epoch = (
            None
            if batches_per_epoch is None
            else _positive_int(batches_per_epoch, "batches_per_epoch")
        )
        self.pad = bool(pad)
        self.per_episode = bool(per_episode)
        self.transform = transform
        self.epoch = 0
        self._handle = _LazyStore(_store_path(store))
        store_ = self._handle.get()
        self.fields: tuple[str, ...] = _check_fields(store_, fields, ("valid", "episode", "start"))
        self._schema: dict[str, Field] = {f.name: f for f in store_.fields}

    @property
    def path(self) -> str:
        """The store's directory."""
        return self._handle.path

    def __len__(self) -> int:
        """Batches per epoch.

        Raises:
            TypeError: the dataset is endless (``batches_per_epoch=None``).
        """
        if self.batches_per_epoch is None:
            raise TypeError("an endless WindowDataset (batches_per_epoch=None) has no length")
        return self.batches_per_epoch

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch whose batches the next iteration yields (and refreshes the store).

        Raises:
            InvalidInputError: ``epoch`` is negative or not an int.
        """
        self.epoch = _non_negative_int(epoch, "epoch")
        self._handle.get().refresh()

    def seed_of(self, index: int, epoch: int | None = None) -> int:
        """The sampler seed, in [0, 2**64), of batch ``index`` of ``epoch`` (default: current)."""
        e = self.epoch if epoch is None else _non_negative_int(epoch, "epoch")
        entropy = [self.seed, e, _non_negative_int(index, "batch index")]
        return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint64)[0])

    def get_batch(self, index: int, epoch: int | None = None) -> Sample:
        """Batch ``index`` of ``epoch`` (default: the current epoch), as iteration yields it.

        Returns:
            Dict of (B, T, *shape) field tensors, (B, T) bool "valid", (B,) int64 "episode" and
            "start".
        """
        seed = self.seed_of(index, epoch)
        store = self._handle.get()
        w = store.sample_windows(
            self.batch,
            self.length,
            self.fields,
            seed=seed,
            pad=self.pad,
            per_episode=self.per_episode,
        )
        data, valid, episodes, starts = w.data, w.valid, w.episode, w.start
        out = {name: torch.from_numpy(data[name]) for name in self.fields}
        out["valid"] = torch.from_numpy(valid)
        out["episode"] = torch.from_numpy(np.array(episodes, dtype=np.int64))
        out["start"] = torch.from_numpy(np.array(starts, dtype=np.int64))
        return out if self.transform is None else self.transform(out)

    def __iter__(self) -> Iterator[Sample]:
        """This worker's share of the epoch's batches (all of them outside a DataLoader worker).

        Yields:
            Batches as :meth:`get_batch` returns them.
        """
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        epoch = self.epoch
        self._handle.get().refresh()
        j = worker
        while self.batches_per_epoch is None or j < self.batches_per_epoch:
            yield self.get_batch(j, epoch)
            j += workers
