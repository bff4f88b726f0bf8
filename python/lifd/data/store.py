"""The episode store: typed per-step fields on disk, crash-safe, with window sampling.

A store is a directory written by one process and read by any number (DataLoader workers read a
store that is still being written). An episode becomes visible when :meth:`EpisodeStore.end_episode`
returns; a writer killed at any moment loses at most the episode it had open. The storage and
sampling run in Rust (``lifd._core.EpisodeStore``); this module checks names, dtypes and shapes
and hands out numpy arrays (memory-mapped, without copies, for whole episodes of uncompressed
fields).

Every read returns only checked bytes: each step of a compressed field, and each block of steps
of an uncompressed one, carries a CRC-32 that :meth:`EpisodeStore.read`, the window gathers and
the datasets check, raising :class:`~lifd.errors.CorruptDataError` naming the episode, field and
step; a memory-mapped episode field is checked whole once, when it is first looked up. A damaged
commit log is refused (never cut) on every open; :meth:`EpisodeStore.repair` (``lifd data repair
STORE``) rebuilds it from the segments. docs/store.md describes the format and the rules.

A field may be stored compressed on disk (``Field(..., compression="lz4")``, meant for images):
each step becomes one LZ4 chunk with its own CRC-32, checked and decoded on every read, so a
window of T steps decodes exactly T chunks and a single step one. A step that does not shrink
(sensor noise defeats LZ4) is kept raw, costing a copy instead of a decode. Uncompressed fields
keep the zero-copy memory-mapped path. A store with a compressed field is format version 2 (a
lifd that reads only version 1 refuses it); stores without one stay version 1.

NaN is refused in float fields unless the field declares ``allow_nan=True`` (then NaN is data,
e.g. a missing value, and its bits are kept): a NaN that slips into observations or actions is
almost always a bug, so it raises :class:`~lifd.errors.NonFiniteError` naming the field and
step. Infinities are always accepted: they are values (the depth of a ray that hits nothing, an
open joint limit), not the absence of one.

Example::

    fields = [
        Field("rgb", "u8", (224, 224, 3), compression="lz4"),
        Field("action", "f32", (7,)),
    ]
    with EpisodeStore.create("runs/demos", fields) as store:
        store.begin_episode({"task": "OM", "seed": 0})
        store.extend({"rgb": rgb, "action": actions})  # (T, 224, 224, 3), (T, 7)
        store.end_episode()
    windows = EpisodeStore.open("runs/demos").sample_windows(batch=64, length=16, seed=0)
"""

from __future__ import annotations

import json
import operator
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lifd import _core
from lifd.errors import (
    CorruptDataError,
    InvalidDtypeError,
    InvalidInputError,
    SchemaMismatchError,
    ShapeError,
    UnknownFieldError,
)

__all__ = [
    "CompressionName",
    "DTypeName",
    "Episode",
    "EpisodeStore",
    "Field",
    "RepairReport",
    "Windows",
]

DTypeName = Literal["u8", "i32", "i64", "f16", "f32", "f64", "bool"]
CompressionName = Literal["lz4"]
"""On-disk codecs of a field (None: uncompressed). zstd is not built in: on noisy camera frames
it saves 1.2-1.4x where LZ4 saves nothing, on rendered frames it saves 20% more than LZ4 at
half LZ4's decoding speed; LZ4 alone keeps the core free of a C library."""

_CODECS: tuple[str, ...] = ("lz4",)

_NUMPY: dict[str, np.dtype[Any]] = {
    "u8": np.dtype(np.uint8),
    "i32": np.dtype("<i4"),
    "i64": np.dtype("<i8"),
    "f16": np.dtype("<f2"),
    "f32": np.dtype("<f4"),
    "f64": np.dtype("<f8"),
    "bool": np.dtype(np.bool_),
}


@dataclass(frozen=True)
class Field:
    """One per-step field of a store.

    Attributes:
        name: ``[A-Za-z0-9_]+``, at most 64 characters.
        dtype: element type: u8, i32, i64, f16, f32, f64 or bool.
        shape: per-step shape, e.g. ``(224, 224, 3)``; ``()`` for a scalar.
        allow_nan: accept NaN in a float field (rejected by default with NonFiniteError;
            infinities are always accepted).
        compression: ``"lz4"`` to store the field compressed on disk, one checksummed chunk
            per step (worth it for images: rendered frames shrink several times, noisy camera
            frames hardly); None (default) stores raw bytes, read back memory-mapped. An
            in-memory store keeps every field uncompressed.
    """

    name: str
    dtype: DTypeName
    shape: tuple[int, ...] = ()
    allow_nan: bool = False
    compression: CompressionName | None = None

    def __post_init__(self) -> None:
        """Checks the dtype name, the shape and the codec name."""
        if self.dtype not in _NUMPY:
            raise InvalidInputError(
                f"field {self.name!r}: unknown dtype {self.dtype!r}; use one of {list(_NUMPY)}"
            )
        codec: object = self.compression  # checked at run time: any value may come in
        if codec is not None and codec not in _CODECS:
            hint = " (zstd is not built in)" if codec == "zstd" else ""
            raise InvalidInputError(
                f"field {self.name!r}: unknown compression {codec!r}{hint}; use one of "
                f"{list(_CODECS)} or None"
            )
        if not isinstance(self.shape, tuple | list):
            raise ShapeError(
                f"field {self.name!r}: shape must be a tuple of ints, got {self.shape!r}"
            )
        shape: tuple[object, ...] = tuple(self.shape)
        ok = all(
            isinstance(s, int | np.integer) and not isinstance(s, bool | np.bool_) and s > 0
            for s in shape
        )
        if not ok:
            raise ShapeError(f"field {self.name!r}: shape must be positive ints, got {shape}")
        object.__setattr__(self, "shape", tuple(operator.index(s) for s in self.shape))

    @property
    def numpy_dtype(self) -> np.dtype[Any]:
        """The little-endian numpy dtype of the field."""
        return _NUMPY[self.dtype]


@dataclass(frozen=True)
class Windows:
    """A batch of windows.

    Attributes:
        data: field name -> (B, T, *shape) array.
        valid: (B, T) bool, false on padded steps (before an episode's start or past its end).
        episode: (B,) int64 episode of each window.
        start: (B,) int64 first step of each window (negative when padded).
    """

    data: dict[str, NDArray[Any]]
    valid: NDArray[np.bool_]
    episode: NDArray[np.int64]
    start: NDArray[np.int64]


@dataclass(frozen=True)
class RepairReport:
    """What :meth:`EpisodeStore.repair` found and did.

    Attributes:
        store: the store's directory.
        changed: whether anything was written (False: the log already listed every provable
            episode and no segment held bytes past them).
        log_records_before: intact records the old log started with.
        episodes: episodes in the rebuilt log.
        from_log: of those, records taken from the old log (anywhere in it, past damage too).
        from_footers: records rebuilt from the footers the segments carry.
        excluded: records found but left out, each with its reason (their bytes stay).
        tails: segment bytes past the last proven episode, each a dict with ``field``,
            ``offset``, ``bytes`` and ``saved_to`` (a copy; the segment keeps them too).
        damaged_log: where the old log was kept (``commits.log.damaged-<n>``).
        report: where this report was written (``repair-<n>.json``).
    """

    store: str
    changed: bool
    log_records_before: int
    episodes: int
    from_log: int
    from_footers: int
    excluded: tuple[str, ...]
    tails: tuple[dict[str, Any], ...]
    damaged_log: str | None
    report: str | None


class Episode(Mapping[str, NDArray[Any]]):
    """One committed episode: a read-only mapping from field name to a (T, *shape) array.

    Arrays of uncompressed fields are memory-mapped from the store's segment files: nothing is
    copied until used, and each field's bytes are checked against their checksums once, on
    its first lookup through this object (CorruptDataError names the episode, field and step).
    A compressed field is decoded whole into a new read-only array on every lookup (every chunk
    checked); for a few steps of it use :meth:`EpisodeStore.read`.
    """

    def __init__(self, store: EpisodeStore, index: int) -> None:
        """Use :meth:`EpisodeStore.episode`."""
        self._store = store
        self.index = index
        self.length = int(store.lengths[index])
        self._mapped: dict[str, NDArray[Any]] = {}

    def __getitem__(self, name: str) -> NDArray[Any]:
        """(T, *shape) array of field ``name``."""
        a = self._mapped.get(name)
        if a is None:
            a = self._store._field_array(self.index, name)
            if self._store._field(name).compression is None:
                self._mapped[name] = a
        return a

    def __iter__(self) -> Iterator[str]:
        """Field names in schema order."""
        return (f.name for f in self._store.fields)

    def __len__(self) -> int:
        """Number of fields."""
        return len(self._store.fields)

    @property
    def meta(self) -> dict[str, Any]:
        """The episode's metadata."""
        return self._store.meta(self.index)


class EpisodeStore:
    """An on-disk store of episodes; build one with :meth:`create` or :meth:`open`."""

    def __init__(self, core: _core.EpisodeStore) -> None:
        """Wraps a native store; use :meth:`create` or :meth:`open`."""
        self._core = core
        schema = json.loads(core.schema_json())
        self.fields: tuple[Field, ...] = tuple(
            Field(
                f["name"],
                f["dtype"],
                tuple(f["shape"]),
                bool(f.get("allow_nan", False)),
                f.get("compression"),
            )
            for f in schema["fields"]
        )
        self._index = {f.name: i for i, f in enumerate(self.fields)}

    # --- opening -------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike[str], fields: Sequence[Field]) -> EpisodeStore:
        """Creates a store at ``path`` (absent or an empty directory), open for writing.

        Args:
            path: the store's directory.
            fields: the per-step fields, fixed for the store's life.

        Returns:
            The writable store.

        Raises:
            InvalidInputError: a bad schema (no fields, duplicate or invalid names).
            StoreStateError: ``path`` is a non-empty directory.
        """
        return cls(_core.EpisodeStore.create(os.fspath(path), _schema_json(fields)))

    @classmethod
    def in_memory(cls, fields: Sequence[Field], capacity: int) -> EpisodeStore:
        """An in-memory store keeping the ``capacity`` most recent episodes.

        It is the online memory of rollouts and deployment: committing one more episode than
        ``capacity`` evicts the oldest.

        Args:
            fields: the per-step fields.
            capacity: the most committed episodes kept.

        Returns:
            The store; reading, sampling and writing work as on disk, episode arrays are copies.
            Fields declaring compression are kept uncompressed in memory.
        """
        if not 0 < capacity < 2**63:
            raise InvalidInputError(
                f"capacity must be a positive number of episodes, got {capacity}"
            )
        return cls(_core.EpisodeStore.memory(_schema_json(fields), capacity))

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        *,
        writable: bool = False,
        fields: Sequence[Field] | None = None,
    ) -> EpisodeStore:
        """Opens an existing store.

        Args:
            path: the store's directory.
            writable: take the (single) writer's lock to append; an uncommitted tail left by a
                killed writer is cut first.
            fields: if given, the schema the caller expects; a different one raises.

        Returns:
            The store, showing the episodes committed so far (see :meth:`refresh`).

        Raises:
            StoreIOError: ``path`` is not a store.
            StoreStateError: another process is writing (with ``writable``).
            SchemaMismatchError: the store's fields differ from ``fields``.
            CorruptDataError: the commit log and the segments disagree by more than a killed
                writer can leave (a zeroed, emptied, cut or altered log, junk after it), in
                either mode, so that nothing is cut and no episode silently disappears; the
                message says what was found and to run ``lifd data repair PATH``. Also a
                damaged schema file or a missing segment.
        """
        # Compare schemas on a read-only handle first, so a refused open never holds the lock.
        store = cls(_core.EpisodeStore.open(os.fspath(path), False))
        if fields is not None and tuple(fields) != store.fields:
            raise SchemaMismatchError(
                f"{os.fspath(path)} has fields {list(store.fields)}, expected {list(fields)}"
            )
        if writable:
            store = cls(_core.EpisodeStore.open(os.fspath(path), True))
        return store

    @staticmethod
    def repair(path: str | os.PathLike[str]) -> RepairReport:
        """Rebuilds a damaged store's commit log from what its segments prove; deletes nothing.

        Every episode written by this lifd carries a copy of its commit record (a footer) in one
        segment. Repair collects the intact records of the old log (before and after any damage)
        and the intact footers, keeps those whose bytes match all their checksums and overlap no
        earlier one, renumbers them densely in segment order, and writes them as the new log
        (atomically). The old log stays as ``commits.log.damaged-<n>``, segment bytes past the
        last proven episode are copied to ``repair-<n>.tails/``, and the report goes to
        ``repair-<n>.json``. Episodes of stores written before footers existed can only be
        recovered from intact records of the old log.

        Args:
            path: the store's directory (no writer may hold it).

        Returns:
            The :class:`RepairReport`.

        Raises:
            StoreStateError: a writer holds the store.
            StoreIOError: ``path`` is not a store.
            CorruptDataError: the schema is damaged or a segment is missing.
        """
        d = json.loads(_core.EpisodeStore.repair(os.fspath(path)))
        return RepairReport(
            store=d["store"],
            changed=bool(d["changed"]),
            log_records_before=int(d["log_records_before"]),
            episodes=int(d["episodes"]),
            from_log=int(d["from_log"]),
            from_footers=int(d["from_footers"]),
            excluded=tuple(d["excluded"]),
            tails=tuple(d["tails"]),
            damaged_log=d["damaged_log"],
            report=d["report"],
        )

    def __enter__(self) -> EpisodeStore:
        """Context-managed use; see :meth:`__exit__`."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Closes the store (see :meth:`close`)."""
        self.close()

    def close(self) -> None:
        """Drops an episode left open and releases the writer's lock; reading still works.

        Committed episodes are never affected.
        """
        self._core.close_writer()

    # --- reading -------------------------------------------------------------------------

    @property
    def path(self) -> str | None:
        """The store's directory; None for an in-memory store."""
        p = self._core.path
        return None if p is None else os.fspath(p)

    @property
    def in_memory_store(self) -> bool:
        """Whether the store lives in memory (see :meth:`in_memory`)."""
        return self._core.is_memory()

    @property
    def evicted(self) -> int:
        """Episodes an in-memory store has evicted so far (0 on disk)."""
        return self._core.evicted()

    def __len__(self) -> int:
        """Number of committed episodes visible to this handle."""
        return len(self._core)

    @property
    def lengths(self) -> NDArray[np.int64]:
        """(E,) steps of every committed episode."""
        return self._core.lengths()

    def refresh(self) -> int:
        """Picks up episodes committed by the writer since opening; returns the count."""
        return self._core.refresh()

    def meta(self, index: int) -> dict[str, Any]:
        """Episode ``index``'s metadata."""
        out: dict[str, Any] = json.loads(self._core.meta_json(self._check_index(index)))
        return out

    def episode(self, index: int) -> Episode:
        """Episode ``index`` as a mapping of field name to (T, *shape) memory-mapped arrays."""
        return Episode(self, self._check_index(index))

    def __iter__(self) -> Iterator[Episode]:
        """Every committed episode, in order."""
        return (Episode(self, i) for i in range(len(self)))

    def filter(self, **meta: Any) -> list[int]:  # noqa: ANN401 - metadata values are any JSON
        """Indices of the episodes whose metadata has every given key equal to the given value."""
        metas = (self.meta(i) for i in range(len(self)))
        return [
            i for i, m in enumerate(metas) if all(k in m and m[k] == v for k, v in meta.items())
        ]

    def verify(self, index: int | None = None) -> None:
        """Recomputes checksums of one episode or of all.

        For a compressed field every chunk is also checked on its own and decoded, so a store
        that verifies is one whose reads succeed.

        Raises:
            CorruptDataError: naming the first episode and field whose bytes changed (and, for a
                compressed field, the step whose chunk changed).
        """
        for i in range(len(self)) if index is None else [self._check_index(index)]:
            self._core.verify(i)

    def _check_index(self, index: int) -> int:
        n = len(self)
        try:
            i = operator.index(index)
        except TypeError:
            raise InvalidInputError(f"episode index must be an int, got {index!r}") from None
        if not -n <= i < n:
            raise InvalidInputError(f"episode index {i} is out of range; {n} episodes")
        return i % n

    def read(self, index: int, name: str, start: int = 0, stop: int | None = None) -> NDArray[Any]:
        """Steps ``start:stop`` of one field of one episode, as a new read-only array.

        Unlike ``episode(index)[name]`` this copies, and for a compressed field it decodes only
        the steps asked for (one chunk per step), so it is the way to read single steps.

        Args:
            index: the episode (negative counts from the end).
            name: the field.
            start: first step, ``0 <= start <= stop``.
            stop: one past the last step (default: the episode's length).

        Returns:
            (stop - start, *shape) array of the field's dtype.

        Raises:
            InvalidInputError: an index or step range outside the episode.
            UnknownFieldError: ``name`` is not a field.
            CorruptDataError: stored bytes fail their checksum (a compressed chunk, or a
                checksum block of an uncompressed field), a chunk does not decode, or the
                segment was truncated (the message names the episode, field and step).
        """
        i = self._check_index(index)
        f = self._field(name)
        steps = int(self.lengths[i])
        stop = steps if stop is None else stop
        try:
            lo, hi = operator.index(start), operator.index(stop)
        except TypeError:
            raise InvalidInputError(
                f"start and stop must be ints, got {start!r}, {stop!r}"
            ) from None
        if not 0 <= lo <= hi <= steps:
            raise InvalidInputError(
                f"steps {lo}:{hi} are outside episode {i}, which has {steps} steps"
            )
        out = np.empty((hi - lo, *f.shape), dtype=f.numpy_dtype)
        if hi > lo:
            self._core.read(i, self._index[name], out.reshape(-1).view(np.uint8), lo)
        out.flags.writeable = False
        return out

    def _field_array(self, index: int, name: str) -> NDArray[Any]:
        f = self._field(name)
        steps = int(self.lengths[index])
        if self._core.is_memory() or f.compression is not None:
            return self.read(index, name)
        path, offset, nbytes = self._core.extent(index, self._index[name])
        if os.path.getsize(path) < offset + nbytes:
            raise CorruptDataError(
                f"episode {index}, field {name!r}: the segment file is shorter than the committed "
                "data (it was truncated)"
            )
        # The mapped bytes are checked once here; Episode keeps the map for later lookups.
        self._core.verify_field(index, self._index[name])
        return np.memmap(
            path, dtype=f.numpy_dtype, mode="r", offset=offset, shape=(steps, *f.shape)
        )

    def _field(self, name: str) -> Field:
        if name not in self._index:
            raise UnknownFieldError(
                f"no field {name!r} in this store; fields: {[f.name for f in self.fields]}"
            )
        return self.fields[self._index[name]]

    # --- sampling ------------------------------------------------------------------------

    def sample_windows(
        self,
        batch: int,
        length: int,
        fields: Sequence[str] | None = None,
        *,
        seed: int = 0,
        pad: bool = False,
        per_episode: bool = False,
    ) -> Windows:
        """Draws ``batch`` windows of ``length`` consecutive steps, reproducibly from ``seed``.

        Args:
            batch: B.
            length: T.
            fields: which fields to gather (default: all).
            seed: the same seed draws the same windows from the same episodes.
            pad: allow windows that start before step 0 (zero-filled, ``valid`` false), so every
                step can end a window and episodes shorter than T are usable.
            per_episode: draw the episode uniformly first, instead of uniformly over windows.

        Returns:
            :class:`Windows` with (B, T, *shape) arrays.

        Raises:
            CorruptDataError: a gathered step fails its checksum (naming episode, field, step).
        """
        if not 0 <= seed < 2**64:
            raise InvalidInputError(f"seed must be in [0, 2**64), got {seed}")
        if batch <= 0 or length <= 0:
            raise InvalidInputError(
                f"batch ({batch}) and window length ({length}) must both be positive"
            )
        episodes, starts = self._core.draw(batch, length, pad, per_episode, seed)
        return self.gather_windows(episodes, starts, length, fields)

    def gather_windows(
        self,
        episodes: ArrayLike,
        starts: ArrayLike,
        length: int,
        fields: Sequence[str] | None = None,
    ) -> Windows:
        """Reads given windows: ``episodes[b]`` from step ``starts[b]``, ``length`` steps each.

        Args:
            episodes: (B,) episode indices.
            starts: (B,) first steps (may be negative or run past the end: padded).
            length: T.
            fields: which fields to gather (default: all).

        Returns:
            :class:`Windows`; every step was checked against its checksum on the way.

        Raises:
            CorruptDataError: a gathered step fails its checksum (naming episode, field, step).
        """
        eps = np.ascontiguousarray(episodes, dtype=np.int64)
        sts = np.ascontiguousarray(starts, dtype=np.int64)
        if eps.ndim != 1 or eps.shape != sts.shape:
            raise ShapeError(f"episodes {eps.shape} and starts {sts.shape} must be equal (B,)")
        if length <= 0:
            raise InvalidInputError(f"window length must be positive, got {length}")
        names = [f.name for f in self.fields] if fields is None else list(fields)
        b = eps.shape[0]
        lengths = self.lengths
        bad = eps[(eps < 0) | (eps >= len(lengths))]
        if bad.size:
            raise InvalidInputError(
                f"episode index {bad[0]} is out of range; the store has {len(lengths)} episodes"
            )
        # Which steps exist does not depend on the field: (B, T) from starts and lengths.
        t = sts[:, None] + np.arange(length)[None, :]
        valid = (t >= 0) & (t < lengths[eps][:, None]) if b else np.zeros((0, length), np.bool_)
        data: dict[str, NDArray[Any]] = {}
        flags = np.empty((b, length), dtype=np.bool_)
        for name in names:
            f = self._field(name)
            out = np.empty((b, length, *f.shape), dtype=f.numpy_dtype)
            self._core.gather(
                self._index[name],
                eps,
                sts,
                length,
                out.reshape(-1).view(np.uint8),
                flags.reshape(-1),
            )
            data[name] = out
        return Windows(data=data, valid=valid, episode=eps, start=sts)

    # --- writing -------------------------------------------------------------------------

    def begin_episode(self, meta: Mapping[str, Any] | None = None) -> None:
        """Starts an episode.

        Args:
            meta: JSON-serialisable episode metadata (task, instruction, seed, success, ...).

        Raises:
            StoreStateError: an episode is already open, or the store is read-only.
            InvalidInputError: ``meta`` cannot be stored as JSON.
        """
        try:
            text = json.dumps(dict(meta or {}), allow_nan=False)
        except (TypeError, ValueError) as e:
            raise InvalidInputError(f"episode metadata must be JSON-serialisable: {e}") from e
        _check_json_ints(meta or {}, "meta")
        self._core.begin_episode(text)

    def append(self, step: Mapping[str, ArrayLike]) -> None:
        """Appends one step: ``step[name]`` has the field's shape and dtype.

        A rejected step writes nothing.

        Raises:
            StoreStateError: no episode is open, or the store is read-only.
            InvalidInputError: a field is missing or extra.
            ShapeError: a field has the wrong shape.
            InvalidDtypeError: a field has the wrong dtype (no silent casts).
            NonFiniteError: NaN in a float field without ``allow_nan`` (infinities are fine).
        """
        self._write(step, batched=False)

    def extend(self, steps: Mapping[str, ArrayLike]) -> None:
        """Appends several steps: ``steps[name]`` is (n, *shape) for every field.

        Compressed fields are encoded in parallel over the steps, so extending by a batch is
        faster than appending them one by one. Raises as :meth:`append`.
        """
        self._write(steps, batched=True)

    def end_episode(self) -> int:
        """Commits the open episode (durable when this returns); returns its index."""
        return self._core.end_episode()

    def abort_episode(self) -> None:
        """Drops the open episode."""
        self._core.abort_episode()

    def _write(self, values: Mapping[str, ArrayLike], batched: bool) -> None:
        names = set(values)
        expected = {f.name for f in self.fields}
        if names != expected:
            missing, extra = sorted(expected - names), sorted(names - expected)
            raise InvalidInputError(
                f"step fields differ from the schema: missing {missing}, extra {extra}"
            )
        flat: list[NDArray[np.uint8]] = []
        steps: int | None = None
        for f in self.fields:
            a = _as_field_array(values[f.name], f)
            shape = a.shape[1:] if batched else a.shape
            n = (a.shape[0] if a.ndim else 0) if batched else 1
            if shape != f.shape or (batched and a.ndim == 0):
                want = f"(n, {', '.join(map(str, f.shape))})" if batched else str(f.shape)
                raise ShapeError(f"field {f.name!r} has shape {a.shape}, expected {want}")
            if steps is not None and n != steps:
                raise ShapeError(f"field {f.name!r} has {n} steps but an earlier field has {steps}")
            steps = n
            flat.append(np.ascontiguousarray(a).reshape(-1).view(np.uint8))
        if not steps:
            raise ShapeError("extend needs at least one step")
        self._core.append(flat, steps)


def _schema_json(fields: Sequence[Field]) -> str:
    if not fields:
        raise InvalidInputError("a store needs at least one field")
    entries: list[dict[str, Any]] = []
    for f in fields:
        entry: dict[str, Any] = {
            "name": f.name,
            "dtype": f.dtype,
            "shape": list(f.shape),
            "allow_nan": f.allow_nan,
        }
        if f.compression is not None:
            entry["compression"] = f.compression
        entries.append(entry)
    # Version 2 only when something is compressed, so that other stores stay readable by a lifd
    # that reads version 1 (the core derives the same version from the fields).
    version = 1 if all(f.compression is None for f in fields) else 2
    return json.dumps({"version": version, "fields": entries})


def _check_json_ints(value: object, where: str) -> None:
    """Refuses what the store's JSON cannot give back as it was given.

    Integers beyond 64 bits, and mapping keys that JSON would write as the same text (``1`` and
    ``"1"``, ``True`` and ``"true"``), of which a reader would see only the last.
    """
    if isinstance(value, bool):
        return
    if isinstance(value, int) and not -(2**63) <= value < 2**64:
        raise InvalidInputError(f"{where} = {value} does not fit in 64 bits; store it as a string")
    if isinstance(value, Mapping):
        seen: dict[str, object] = {}
        for k in value:
            text = k if isinstance(k, str) else json.dumps(k)
            if text in seen:
                raise InvalidInputError(
                    f"{where} has the keys {seen[text]!r} and {k!r}, which JSON writes as the "
                    f"same text {text!r}: one of them would be lost; use one key"
                )
            seen[text] = k
        for k, v in value.items():
            _check_json_ints(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_json_ints(v, f"{where}[{i}]")


def _as_field_array(value: ArrayLike, field: Field) -> NDArray[Any]:
    """``value`` as an array of the field's dtype.

    Numpy arrays and scalars must already have it (no silent casts); Python numbers and lists
    are converted when nothing is lost: integer fields need exact values, float fields accept
    rounding but not overflow.
    """
    target = field.numpy_dtype
    if isinstance(value, np.ndarray | np.generic):
        if value.dtype != target:
            raise InvalidDtypeError(
                f"field {field.name!r} is {field.dtype} but got {value.dtype}; convert it with "
                f".astype(np.{target.name})"
            )
        return np.asarray(value)
    src = np.asarray(value)
    if src.dtype.kind not in "biuf" or (target.kind == "b" and src.dtype.kind != "b"):
        raise InvalidDtypeError(f"field {field.name!r} is {field.dtype}; got values of {src.dtype}")
    with np.errstate(all="ignore"):
        out = src.astype(target)
        if target.kind == "f":
            lossless = bool(np.all(np.isfinite(out) | ~np.isfinite(src)))
        else:
            lossless = bool(np.array_equal(out.astype(src.dtype), src))
    if not lossless:
        raise InvalidDtypeError(
            f"field {field.name!r} is {field.dtype}; the given values do not fit it without loss"
        )
    return out
