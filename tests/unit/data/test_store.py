"""Tests of lifd.data.store: the on-disk episode store.

Round trips for every dtype, commit visibility, crash-safe reopening, cross-process readers and
the single-writer lock, window sampling, bad input (each rejected with its lifd.errors class and
nothing written) and corruption detection.
"""

from __future__ import annotations

import gc
import hashlib
import json
import math
import os
import struct
import subprocess
import sys
import textwrap
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lifd.data import Episode, EpisodeStore, Field, Windows
from lifd.errors import (
    CorruptDataError,
    InvalidDtypeError,
    InvalidInputError,
    LifdError,
    NonFiniteError,
    SchemaMismatchError,
    ShapeError,
    StoreError,
    StoreIOError,
    StoreStateError,
)

DTYPES = ("u8", "i32", "i64", "f16", "f32", "f64", "bool")

# One field of every dtype, scalar and multi-dimensional shapes mixed.
ALL_FIELDS = (
    Field("rgb", "u8", (2, 3, 3)),
    Field("step_i32", "i32", ()),
    Field("grid_i64", "i64", (2, 2, 2)),
    Field("lst", "f16", (5,)),
    Field("reward", "f32", ()),
    Field("pose", "f64", (3, 2)),
    Field("done", "bool", ()),
    Field("mask", "bool", (4,)),
)


# --- helpers -------------------------------------------------------------------------------


def make_values(field: Field, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, *shape) values of the field's dtype, covering the whole range (and specials)."""
    shape = (n, *field.shape)
    dt = field.numpy_dtype
    if field.dtype == "bool":
        return rng.random(shape) < 0.5
    if dt.kind in "iu":
        info = np.iinfo(dt)
        return rng.integers(info.min, info.max, size=shape, dtype=dt, endpoint=True)
    if field.allow_nan:
        # Arbitrary bit patterns: NaNs with payloads, infinities, subnormals.
        raw = rng.integers(0, 256, size=(*shape, dt.itemsize), dtype=np.uint8)
        return np.ascontiguousarray(raw).view(dt).reshape(shape)
    out = (rng.standard_normal(shape) * 100).astype(dt)
    flat = out.reshape(-1)
    specials = [np.inf, -0.0, np.finfo(dt).smallest_subnormal, -np.inf]
    for k, v in enumerate(specials[: flat.size]):
        flat[k] = v
    return out


def make_episode(
    fields: tuple[Field, ...] | list[Field], n: int, seed: int
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f.name: make_values(f, n, rng) for f in fields}


def same_bytes(got: np.ndarray, want: np.ndarray) -> bool:
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def footer_bytes(data: bytes) -> int:
    """Bytes of the episode footers in a segment: intact commit frames (b"LFDR", length,
    payload, CRC-32), found by their magic."""
    total, at = 0, data.find(b"LFDR")
    while at >= 0:
        n = struct.unpack_from("<I", data, at + 4)[0] if at + 8 <= len(data) else -1
        end = at + 8 + n + 4
        if n >= 0 and end <= len(data):
            (crc,) = struct.unpack_from("<I", data, at + 8 + n)
            if zlib.crc32(data[at + 8 : at + 8 + n]) == crc:
                total += end - at
                at = data.find(b"LFDR", end)
                continue
        at = data.find(b"LFDR", at + 1)
    return total


def file_sizes(path: Path | str) -> dict[str, int]:
    """Sizes of the segment files (their episodes' bytes, without the footers that copy each
    commit record) and the commit log of a store."""
    p = Path(path)
    return {
        f.name: f.stat().st_size - (footer_bytes(f.read_bytes()) if f.suffix == ".seg" else 0)
        for f in sorted(p.iterdir())
        if f.suffix in (".seg", ".log")
    }


def step_bytes(field: Field) -> int:
    return field.numpy_dtype.itemsize * math.prod(field.shape)


def write_episode(
    store: EpisodeStore, data: Mapping[str, np.ndarray], meta: dict[str, Any] | None = None
) -> int:
    store.begin_episode(meta)
    store.extend(data)
    return store.end_episode()


def log_frames(path: Path) -> list[tuple[int, int]]:
    """(offset, payload length) of every frame of a commit log."""
    log = (path / "commits.log").read_bytes()
    frames, at = [], 0
    while at < len(log):
        assert log[at : at + 4] == b"LFDR"
        (n,) = struct.unpack("<I", log[at + 4 : at + 8])
        frames.append((at, n))
        at += 12 + n
    assert at == len(log)
    return frames


def flip_byte(path: Path, offset: int, mask: int = 0x01) -> None:
    with path.open("r+b") as f:
        f.seek(offset)
        b = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([b ^ mask]))


def run_python(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


# --- round trips -----------------------------------------------------------------------------


def test_every_dtype_round_trips_bit_identical_with_append_and_extend_mixed(tmp_path: Path) -> None:
    path = tmp_path / "store"
    ep0 = make_episode(ALL_FIELDS, 7, seed=0)
    ep1 = make_episode(ALL_FIELDS, 1, seed=1)
    ep2 = make_episode(ALL_FIELDS, 5, seed=2)
    store = EpisodeStore.create(path, ALL_FIELDS)
    assert store.fields == ALL_FIELDS
    assert store.path == os.fspath(path)

    # Episode 0: extend 3, append 1 (0-d/ndarray views), extend 2, append 1 (numpy scalars).
    store.begin_episode({"task": "OM", "seed": 0})
    store.extend({k: v[0:3] for k, v in ep0.items()})
    store.append({k: v[3, ...] for k, v in ep0.items()})
    store.extend({k: v[4:6] for k, v in ep0.items()})
    store.append({k: v[6] for k, v in ep0.items()})
    assert store.end_episode() == 0
    # Episode 1: a single appended step.
    store.begin_episode({"task": "CS", "seed": 1})
    store.append({k: v[0] for k, v in ep1.items()})
    assert store.end_episode() == 1
    assert write_episode(store, ep2, {"task": "OM", "seed": 2}) == 2

    want = [ep0, ep1, ep2]
    reader = EpisodeStore.open(path)
    for handle in (store, reader):
        assert len(handle) == 3
        assert handle.lengths.dtype == np.int64
        np.testing.assert_array_equal(handle.lengths, [7, 1, 5])
        episodes = list(handle)
        assert [e.index for e in episodes] == [0, 1, 2]
        for i, ep in enumerate(episodes):
            assert isinstance(ep, Episode)
            assert ep.length == len(want[i]["rgb"])
            assert list(ep) == [f.name for f in ALL_FIELDS]
            assert len(ep) == len(ALL_FIELDS)
            for f in ALL_FIELDS:
                got = handle.episode(i)[f.name]
                assert isinstance(got, np.memmap)
                assert same_bytes(got, want[i][f.name]), (i, f.name)
                assert same_bytes(ep[f.name], want[i][f.name]), (i, f.name)
        # Negative indices count from the end.
        assert handle.episode(-1).index == 2
        assert handle.episode(-3).index == 0
        assert same_bytes(handle.episode(-2)["pose"], ep1["pose"])
        assert handle.meta(-1) == {"task": "OM", "seed": 2}
        handle.verify()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(), (3,), (2, 1, 3)], ids=["scalar", "vector", "3d"])
def test_each_dtype_and_shape_round_trips(
    tmp_path: Path, dtype: str, shape: tuple[int, ...]
) -> None:
    field = Field("v", dtype, shape)  # type: ignore[arg-type]
    data = make_episode([field], 6, seed=len(shape))
    with EpisodeStore.create(tmp_path / "s", [field]) as store:
        store.begin_episode()
        store.append({"v": data["v"][0]})
        store.extend({"v": data["v"][1:4]})
        store.append({"v": data["v"][4, ...]})
        store.extend({"v": data["v"][5:]})
        store.end_episode()
    got = EpisodeStore.open(tmp_path / "s").episode(0)["v"]
    assert got.shape == (6, *shape)
    assert got.dtype == field.numpy_dtype
    assert same_bytes(got, data["v"])
    assert file_sizes(tmp_path / "s")["v.seg"] == 6 * step_bytes(field)


@pytest.mark.parametrize("dtype", ["f16", "f32", "f64"])
def test_allow_nan_keeps_arbitrary_float_bit_patterns(tmp_path: Path, dtype: str) -> None:
    field = Field("x", dtype, (8,), allow_nan=True)  # type: ignore[arg-type]
    data = make_episode([field], 64, seed=3)
    assert np.isnan(data["x"]).any()
    with EpisodeStore.create(tmp_path / "s", [field]) as store:
        write_episode(store, data)
    assert same_bytes(EpisodeStore.open(tmp_path / "s").episode(0)["x"], data["x"])


def test_non_contiguous_inputs_are_stored_in_logical_order(tmp_path: Path) -> None:
    fields = [Field("m", "i32", (3, 2)), Field("v", "f64", (2,))]
    base = np.arange(4 * 2 * 3, dtype=np.int32).reshape(4, 2, 3)
    m = base.transpose(0, 2, 1)  # (4, 3, 2), not C-contiguous
    v_base = np.arange(16, dtype=np.float64).reshape(4, 4)
    v = v_base[:, ::2]  # strided
    f_order = np.asfortranarray(np.arange(6, dtype=np.int32).reshape(3, 2))
    with EpisodeStore.create(tmp_path / "s", fields) as store:
        store.begin_episode()
        store.extend({"m": m, "v": v})
        store.append({"m": f_order, "v": v_base[0, 1::2]})
        store.end_episode()
        ep = store.episode(0)
        np.testing.assert_array_equal(ep["m"][:4], m)
        np.testing.assert_array_equal(ep["m"][4], f_order)
        np.testing.assert_array_equal(ep["v"][:4], v)
        np.testing.assert_array_equal(ep["v"][4], [1.0, 3.0])


def test_episode_arrays_are_read_only_memmaps(tmp_path: Path) -> None:
    data = make_episode(ALL_FIELDS, 3, seed=4)
    with EpisodeStore.create(tmp_path / "s", ALL_FIELDS) as store:
        write_episode(store, data)
        for handle in (store, EpisodeStore.open(tmp_path / "s")):
            for f in ALL_FIELDS:
                arr = handle.episode(0)[f.name]
                assert isinstance(arr, np.memmap)
                assert not arr.flags.writeable
                with pytest.raises(ValueError, match="read-only"):
                    arr[0] = arr[1]
                with pytest.raises(ValueError, match="read-only"):
                    arr.fill(0)
    # Nothing changed on disk.
    assert same_bytes(EpisodeStore.open(tmp_path / "s").episode(0)["rgb"], data["rgb"])


def test_episode_mapping_protocol_for_unknown_names(tmp_path: Path) -> None:
    """Episode is a Mapping: ``in`` and ``get`` must not raise for a name it lacks."""
    with EpisodeStore.create(tmp_path / "s", [Field("a", "u8")]) as store:
        write_episode(store, {"a": np.zeros(2, np.uint8)})
        ep = store.episode(0)
        assert "a" in ep
        assert dict(ep).keys() == {"a"}
        with pytest.raises(LifdError, match="no field 'nope'"):
            ep["nope"]
        assert "nope" not in ep
        assert ep.get("nope") is None


NESTED_META: dict[str, Any] = {
    "task": "open microwave",
    "instruction": "Öffne die Mikrowelle ✓ 🙂",
    "seed": 12345,
    "success": True,
    "failure": None,
    "score": -0.125,
    "neg_zero": -0.0,
    "tiny": 5e-324,
    "big": 2**63 - 1,
    "cameras": {
        "front": {"K": [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]], "id": 0},
        "wrist": {"K": [], "tags": ["a", "b", {"deep": [1, [2, [3]]]}]},
    },
}


def test_metadata_round_trips_and_filters(tmp_path: Path) -> None:
    one = {"x": np.zeros(1, np.uint8)}
    with EpisodeStore.create(tmp_path / "s", [Field("x", "u8")]) as store:
        write_episode(store, one, NESTED_META)
        write_episode(store, one, {"task": "close drawer", "seed": 1, "success": False})
        write_episode(store, one, None)
        write_episode(store, one, {"task": "open microwave", "seed": 2, "success": True})
    reader = EpisodeStore.open(tmp_path / "s")
    assert reader.meta(0) == NESTED_META
    assert math.copysign(1.0, reader.meta(0)["neg_zero"]) == -1.0
    assert reader.episode(0).meta == NESTED_META
    assert reader.meta(2) == {}
    assert reader.filter(task="open microwave") == [0, 3]
    assert reader.filter(task="open microwave", seed=2) == [3]
    assert reader.filter(success=False) == [1]
    assert reader.filter(cameras=NESTED_META["cameras"]) == [0]
    assert reader.filter(task="nothing") == []
    assert reader.filter() == [0, 1, 2, 3]


def test_filter_needs_the_key_to_be_present(tmp_path: Path) -> None:
    """filter() matches episodes whose metadata *has* the key; an absent key is not None."""
    one = {"x": np.zeros(1, np.uint8)}
    with EpisodeStore.create(tmp_path / "s", [Field("x", "u8")]) as store:
        write_episode(store, one, {"failure": None})
        write_episode(store, one, {"task": "a"})
        write_episode(store, one, None)
        assert store.filter(failure=None) == [0]
        assert store.filter(task=None) == []


def test_metadata_integers_beyond_64_bits_are_not_silently_changed(tmp_path: Path) -> None:
    """A 128-bit seed (e.g. SeedSequence entropy) is either kept exactly or refused."""
    seed = 2**100 + 1
    with EpisodeStore.create(tmp_path / "s", [Field("x", "u8")]) as store:
        try:
            store.begin_episode({"seed": seed})
        except InvalidInputError:
            return
        store.append({"x": np.uint8(0)})
        store.end_episode()
        assert store.meta(0) == {"seed": seed}
        assert type(store.meta(0)["seed"]) is int


@pytest.mark.parametrize(
    "meta",
    [{1: "a", "1": "b"}, {"task": "OM", "x": {True: 1, "true": 2}}, {"n": [{None: 0, "null": 1}]}],
)
def test_metadata_keys_json_would_merge_are_refused(tmp_path: Path, meta: dict[Any, Any]) -> None:
    """Two keys written as the same JSON text would come back as one: refused, nothing written."""
    with EpisodeStore.create(tmp_path / "s", [Field("x", "u8")]) as store:
        with pytest.raises(InvalidInputError, match="same text"):
            store.begin_episode(meta)
        store.begin_episode({"1": "b"})
        store.append({"x": np.uint8(0)})
        store.end_episode()
        assert store.meta(0) == {"1": "b"}


def test_an_empty_store(tmp_path: Path) -> None:
    with EpisodeStore.create(tmp_path / "s", [Field("x", "f32", (2,))]) as store:
        assert len(store) == 0
        assert store.lengths.shape == (0,)
        assert list(store) == []
        assert store.filter() == []
        store.verify()
        with pytest.raises(InvalidInputError, match="out of range"):
            store.episode(0)
        with pytest.raises(InvalidInputError, match="no episode holds a window"):
            store.sample_windows(2, 1)
        with pytest.raises(InvalidInputError, match="no episode holds a window"):
            store.sample_windows(2, 1, pad=True)
    assert file_sizes(tmp_path / "s") == {"commits.log": 0, "x.seg": 0}


# --- visibility, abort, context manager -------------------------------------------------------


def test_readers_see_only_committed_episodes_until_refresh(tmp_path: Path) -> None:
    path = tmp_path / "s"
    fields = [Field("a", "i64", (2,))]
    writer = EpisodeStore.create(path, fields)
    early = EpisodeStore.open(path)
    assert len(early) == 0
    data = {"a": np.arange(10, dtype=np.int64).reshape(5, 2)}

    writer.begin_episode({"n": 0})
    writer.extend(data)
    during = EpisodeStore.open(path)
    assert len(during) == 0
    assert early.refresh() == 0
    assert len(writer) == 0  # the open episode is not counted by the writer either
    with pytest.raises(InvalidInputError, match="out of range"):
        writer.episode(0)
    assert writer.end_episode() == 0
    assert len(writer) == 1

    # Committed, but handles opened before it only see it after refresh.
    assert len(early) == 0
    assert len(during) == 0
    assert early.refresh() == 1
    assert during.refresh() == 1
    assert early.refresh() == 1  # idempotent
    late = EpisodeStore.open(path)
    for r in (early, during, late):
        assert len(r) == 1
        np.testing.assert_array_equal(r.lengths, [5])
        assert same_bytes(r.episode(0)["a"], data["a"])
        assert r.meta(0) == {"n": 0}

    # A second open episode stays invisible, even to a fresh reader and to refresh.
    writer.begin_episode({"n": 1})
    writer.extend(data)
    assert early.refresh() == 1
    assert len(EpisodeStore.open(path)) == 1
    writer.abort_episode()
    assert early.refresh() == 1
    write_episode(writer, {"a": data["a"][:2]}, {"n": 2})
    assert early.refresh() == 2
    assert early.meta(1) == {"n": 2}
    np.testing.assert_array_equal(early.lengths, [5, 2])


def test_windows_never_come_from_an_open_episode(tmp_path: Path) -> None:
    with EpisodeStore.create(tmp_path / "s", [Field("a", "i64")]) as store:
        write_episode(store, {"a": np.arange(3, dtype=np.int64)})
        store.begin_episode()
        store.extend({"a": np.arange(100, 200, dtype=np.int64)})
        w = store.sample_windows(64, 2, seed=1)
        assert (w.episode == 0).all()
        assert (w.data["a"] < 3).all()
        with pytest.raises(InvalidInputError, match="out of range"):
            store.gather_windows([1], [0], 2)


BIG = (Field("big", "u8", (1024,)), Field("t", "i64"))


def big_episode(n: int, value: int) -> dict[str, np.ndarray]:
    return {
        "big": np.full((n, 1024), value, np.uint8),
        "t": np.arange(n, dtype=np.int64) + 1000 * value,
    }


def test_abort_leaves_no_trace(tmp_path: Path) -> None:
    path = tmp_path / "s"
    store = EpisodeStore.create(path, BIG)
    write_episode(store, big_episode(3, 1), {"e": 0})
    committed = file_sizes(path)
    reader = EpisodeStore.open(path)

    # More than the writer's buffer, so the open episode's bytes really reach the segment.
    store.begin_episode({"e": "aborted"})
    store.extend(big_episode(1100, 7))
    store.append({"big": np.full(1024, 7, np.uint8), "t": np.int64(5)})
    assert file_sizes(path)["big.seg"] > committed["big.seg"]
    store.abort_episode()
    assert file_sizes(path) == committed
    assert len(store) == 1
    assert reader.refresh() == 1
    with pytest.raises(StoreStateError, match="outside an episode"):
        store.append({"big": np.zeros(1024, np.uint8), "t": np.int64(1)})

    # The next episode goes exactly where the aborted one was.
    assert write_episode(store, big_episode(2, 2), {"e": 1}) == 1
    sizes = file_sizes(path)
    assert sizes["big.seg"] == 5 * 1024
    assert sizes["t.seg"] == 5 * 8
    assert reader.refresh() == 2
    assert same_bytes(reader.episode(1)["big"], big_episode(2, 2)["big"])
    assert same_bytes(reader.episode(1)["t"], big_episode(2, 2)["t"])
    assert reader.meta(1) == {"e": 1}
    reader.verify()


def test_context_manager_aborts_the_open_episode(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BIG) as store:
        write_episode(store, big_episode(2, 1))
        store.begin_episode()
        store.extend(big_episode(1100, 9))
    committed = {"big.seg": 2 * 1024, "t.seg": 16}
    assert {k: v for k, v in file_sizes(path).items() if k.endswith(".seg")} == committed
    # Leaving the block closes the writer: the handle stays readable, writing is refused.
    with pytest.raises(StoreStateError, match="read-only"):
        store.begin_episode()
    assert len(store) == 1
    # ... and the lock is free for the next writer without waiting for garbage collection.
    EpisodeStore.open(path, writable=True).close()
    log_size = file_sizes(path)["commits.log"]
    del store
    gc.collect()

    class BoomError(Exception):
        pass

    opened: list[EpisodeStore] = []

    def write_then_fail() -> None:
        with EpisodeStore.open(path, writable=True) as store:
            opened.append(store)
            write_episode(store, big_episode(3, 2))
            store.begin_episode()
            store.extend(big_episode(1100, 9))
            raise BoomError

    with pytest.raises(BoomError):
        write_then_fail()
    store = opened[0]
    sizes = file_sizes(path)
    assert sizes["big.seg"] == 5 * 1024
    assert sizes["t.seg"] == 5 * 8
    assert sizes["commits.log"] > log_size
    reader = EpisodeStore.open(path)
    np.testing.assert_array_equal(reader.lengths, [2, 3])
    assert same_bytes(reader.episode(1)["t"], big_episode(3, 2)["t"])
    reader.verify()

    # Exiting with no episode open is a no-op.
    with store:
        pass
    assert len(store) == 2


def test_a_dropped_writer_with_an_open_episode_is_cut_on_reopen(tmp_path: Path) -> None:
    path = tmp_path / "s"
    writer = EpisodeStore.create(path, BIG)
    write_episode(writer, big_episode(4, 1))
    committed = file_sizes(path)
    writer.begin_episode()
    writer.extend(big_episode(1100, 3))
    del writer  # like a killed writer: the buffered tail reaches the files, no commit
    gc.collect()
    assert file_sizes(path)["big.seg"] > committed["big.seg"]
    assert len(EpisodeStore.open(path)) == 1

    writer = EpisodeStore.open(path, writable=True, fields=BIG)
    assert file_sizes(path) == committed
    assert len(writer) == 1
    assert write_episode(writer, big_episode(2, 5)) == 1
    reader = EpisodeStore.open(path)
    np.testing.assert_array_equal(reader.lengths, [4, 2])
    assert same_bytes(reader.episode(0)["big"], big_episode(4, 1)["big"])
    assert same_bytes(reader.episode(1)["big"], big_episode(2, 5)["big"])
    assert same_bytes(reader.episode(1)["t"], big_episode(2, 5)["t"])
    reader.verify()


def test_reopening_for_writing_continues_at_the_right_offsets(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = [make_episode(ALL_FIELDS, n, seed=10 + n) for n in (3, 4, 1, 6)]
    writer = EpisodeStore.create(path, ALL_FIELDS)
    write_episode(writer, eps[0], {"i": 0})
    write_episode(writer, eps[1], {"i": 1})
    del writer
    gc.collect()

    writer = EpisodeStore.open(path, writable=True)
    assert len(writer) == 2
    writer.begin_episode({"i": 2})
    writer.append({k: v[0] for k, v in eps[2].items()})
    assert writer.end_episode() == 2
    writer.begin_episode({"i": 3})
    writer.extend({k: v[:2] for k, v in eps[3].items()})
    writer.append({k: v[2] for k, v in eps[3].items()})
    writer.extend({k: v[3:] for k, v in eps[3].items()})
    assert writer.end_episode() == 3

    total = sum(len(e["rgb"]) for e in eps)
    sizes = file_sizes(path)
    for f in ALL_FIELDS:
        assert sizes[f"{f.name}.seg"] == total * step_bytes(f)
    reader = EpisodeStore.open(path)
    np.testing.assert_array_equal(reader.lengths, [3, 4, 1, 6])
    for i, e in enumerate(eps):
        assert reader.meta(i) == {"i": i}
        for f in ALL_FIELDS:
            assert same_bytes(reader.episode(i)[f.name], e[f.name]), (i, f.name)
    reader.verify()


# --- writers and processes -----------------------------------------------------------------

READER_SCRIPT = """
import hashlib, json, sys
from lifd.data import EpisodeStore
from lifd.errors import LifdError
store = EpisodeStore.open(sys.argv[1])
store.verify()
out = {
    "len": len(store),
    "lengths": store.lengths.tolist(),
    "meta": [store.meta(i) for i in range(len(store))],
    "sha": [
        {name: hashlib.sha256(ep[name].tobytes()).hexdigest() for name in ep} for ep in store
    ],
}
try:
    EpisodeStore.open(sys.argv[1], writable=True)
    out["writer"] = "opened"
except LifdError as e:
    out["writer"] = [type(e).__name__, str(e)]
print(json.dumps(out))
"""


def sha(data: Mapping[str, np.ndarray]) -> dict[str, str]:
    return {k: hashlib.sha256(v.tobytes()).hexdigest() for k, v in data.items()}


def test_a_reader_in_another_process_gets_identical_bytes_and_cannot_write(
    tmp_path: Path,
) -> None:
    path = tmp_path / "s"
    eps = [make_episode(ALL_FIELDS, n, seed=20 + n) for n in (2, 5)]
    writer = EpisodeStore.create(path, ALL_FIELDS)
    for i, e in enumerate(eps):
        write_episode(writer, e, {"i": i})
    writer.begin_episode({"i": "open"})  # uncommitted: invisible to the other process
    writer.extend(make_episode(ALL_FIELDS, 3, seed=99))
    before = file_sizes(path)

    proc = run_python(READER_SCRIPT, os.fspath(path))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["len"] == 2
    assert out["lengths"] == [2, 5]
    assert out["meta"] == [{"i": 0}, {"i": 1}]
    assert out["sha"] == [sha(e) for e in eps]
    assert out["writer"][0] == "StoreStateError"
    assert "writing" in out["writer"][1]
    assert str(path) in out["writer"][1]

    # The refused writer changed nothing; the open episode still commits.
    assert file_sizes(path) == before
    assert writer.end_episode() == 2
    assert len(EpisodeStore.open(path)) == 3


WRITER_SCRIPT = """
import sys
import numpy as np
from lifd.data import EpisodeStore
store = EpisodeStore.open(sys.argv[1], writable=True)
store.begin_episode({"from": "child"})
store.extend({"a": np.arange(12, dtype=np.float32).reshape(4, 3)})
store.append({"a": [100, 200, 300]})
print(store.end_episode())
"""


def test_a_writer_in_another_process_after_ours_is_released(tmp_path: Path) -> None:
    path = tmp_path / "s"
    writer = EpisodeStore.create(path, [Field("a", "f32", (3,))])
    write_episode(writer, {"a": np.ones((2, 3), np.float32)})
    reader = EpisodeStore.open(path)

    proc = run_python(WRITER_SCRIPT, os.fspath(path))
    assert proc.returncode != 0
    assert "StoreStateError" in proc.stderr

    del writer
    gc.collect()
    proc = run_python(WRITER_SCRIPT, os.fspath(path))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "1"
    assert reader.refresh() == 2
    want = np.concatenate(
        [np.arange(12, dtype=np.float32).reshape(4, 3), np.array([[100, 200, 300]], np.float32)]
    )
    assert same_bytes(reader.episode(1)["a"], want)
    assert reader.meta(1) == {"from": "child"}
    reader.verify()
    # The child exited, so its lock is gone.
    assert len(EpisodeStore.open(path, writable=True)) == 2


def test_a_second_writer_in_the_same_process_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s"
    first = EpisodeStore.create(path, [Field("a", "u8", (2,))])
    write_episode(first, {"a": np.ones((2, 2), np.uint8)})
    first.begin_episode()
    first.append({"a": np.full(2, 3, np.uint8)})
    before = file_sizes(path)
    # The lock belongs to an open file description, so the same process conflicts too.
    with pytest.raises(StoreStateError, match="one writer at a time"):
        EpisodeStore.open(path, writable=True)
    with pytest.raises(StoreStateError, match="one writer at a time"):
        EpisodeStore.open(path, writable=True, fields=[Field("a", "u8", (2,))])
    with pytest.raises(StoreStateError, match="not empty"):
        EpisodeStore.create(path, [Field("a", "u8", (2,))])
    assert file_sizes(path) == before
    # Readers are not refused, and the first writer is undisturbed.
    assert len(EpisodeStore.open(path)) == 1
    assert first.end_episode() == 1
    np.testing.assert_array_equal(EpisodeStore.open(path).lengths, [2, 1])

    del first
    gc.collect()
    second = EpisodeStore.open(path, writable=True)
    assert write_episode(second, {"a": np.zeros((1, 2), np.uint8)}) == 2


# --- windows -------------------------------------------------------------------------------

WIN_FIELDS = (
    Field("idx", "i64"),  # 1000 * episode + step
    Field("x", "f32", (2,)),
    Field("img", "u8", (2, 2)),
    Field("flag", "bool"),
    Field("h", "f16", (3,)),
)
WIN_LENGTHS = (12, 5, 30, 1)


def window_episode(e: int, n: int) -> dict[str, np.ndarray]:
    steps = np.arange(n)
    idx = 1000 * e + steps
    return {
        "idx": idx.astype(np.int64),
        "x": np.stack([idx, -idx], axis=1).astype(np.float32),
        "img": (np.arange(n * 4).reshape(n, 2, 2) % 251 + 1).astype(np.uint8),
        "flag": (steps % 3 == 0),
        "h": (np.arange(n * 3).reshape(n, 3) + 1).astype(np.float16),
    }


@pytest.fixture(scope="module")
def win_store(tmp_path_factory: pytest.TempPathFactory) -> EpisodeStore:
    path = tmp_path_factory.mktemp("windows") / "s"
    with EpisodeStore.create(path, WIN_FIELDS) as w:
        for e, n in enumerate(WIN_LENGTHS):
            write_episode(w, window_episode(e, n), {"e": e})
    return EpisodeStore.open(path)


def check_windows(store: EpisodeStore, w: Windows, length: int) -> None:
    """Every window equals the episode slice it claims; padded steps are zero and invalid."""
    b = len(w.episode)
    assert w.valid.shape == (b, length)
    assert w.valid.dtype == np.bool_
    assert w.episode.dtype == np.int64
    assert w.start.dtype == np.int64
    assert w.start.shape == (b,)
    for name, arr in w.data.items():
        f = next(f for f in store.fields if f.name == name)
        assert arr.shape == (b, length, *f.shape)
        assert arr.dtype == f.numpy_dtype
    for k in range(b):
        e, s = int(w.episode[k]), int(w.start[k])
        ep = store.episode(e)
        steps = s + np.arange(length)
        inside = (steps >= 0) & (steps < ep.length)
        np.testing.assert_array_equal(w.valid[k], inside)
        for name, arr in w.data.items():
            src = ep[name]
            np.testing.assert_array_equal(arr[k][inside], src[steps[inside]])
            assert not arr[k][~inside].any(), (k, name)


def test_sample_windows_shapes_dtypes_and_content(win_store: EpisodeStore) -> None:
    w = win_store.sample_windows(batch=64, length=4, seed=7)
    assert isinstance(w, Windows)
    assert set(w.data) == {f.name for f in WIN_FIELDS}
    assert w.data["img"].shape == (64, 4, 2, 2)
    assert w.data["idx"].shape == (64, 4)
    assert w.data["h"].dtype == np.float16
    assert w.valid.all()
    lengths = np.asarray(WIN_LENGTHS)
    assert (w.start >= 0).all()
    assert (w.start + 4 <= lengths[w.episode]).all()
    assert set(w.episode.tolist()) <= {0, 1, 2}  # episode 3 (1 step) holds no window
    np.testing.assert_array_equal(
        w.data["idx"], 1000 * w.episode[:, None] + w.start[:, None] + np.arange(4)
    )
    check_windows(win_store, w, 4)


def test_sample_windows_are_reproducible_from_the_seed(win_store: EpisodeStore) -> None:
    a = win_store.sample_windows(32, 3, seed=11)
    b = win_store.sample_windows(32, 3, seed=11)
    c = win_store.sample_windows(32, 3, seed=12)
    np.testing.assert_array_equal(a.episode, b.episode)
    np.testing.assert_array_equal(a.start, b.start)
    for name in a.data:
        assert same_bytes(a.data[name], b.data[name])
    assert not (np.array_equal(a.episode, c.episode) and np.array_equal(a.start, c.start))
    # Also reproducible across handles (another reader of the same store).
    d = EpisodeStore.open(win_store.path).sample_windows(32, 3, seed=11, pad=False)
    np.testing.assert_array_equal(a.start, d.start)


def test_padded_windows(win_store: EpisodeStore) -> None:
    w = win_store.sample_windows(400, 8, seed=3, pad=True)
    check_windows(win_store, w, 8)
    lengths = np.asarray(WIN_LENGTHS)
    # Every window ends on a real step; starts reach down to -(T - 1).
    last = w.start + 7
    assert (last >= 0).all()
    assert (last < lengths[w.episode]).all()
    assert (w.start < 0).any()
    assert w.start.min() >= -7
    assert w.valid[:, -1].all()
    assert not w.valid.all()
    # Episodes shorter than T are usable with padding.
    assert {1, 3} <= set(w.episode.tolist())
    one = w.episode == 3
    assert (w.start[one] == -7).all()
    assert (w.valid[one].sum(axis=1) == 1).all()
    np.testing.assert_array_equal(w.data["idx"][one][:, -1], 3000)
    # A padded flag/img step is zero, not a neighbour's value.
    assert not w.data["img"][~w.valid].any()
    assert not w.data["flag"][~w.valid].any()


def test_without_padding_a_window_longer_than_every_episode_is_an_error(
    win_store: EpisodeStore,
) -> None:
    with pytest.raises(InvalidInputError, match=r"no episode holds a window of 31 steps"):
        win_store.sample_windows(4, 31)
    w = win_store.sample_windows(4, 30)
    assert (w.episode == 2).all()
    assert (w.start == 0).all()
    w = win_store.sample_windows(4, 31, pad=True)
    check_windows(win_store, w, 31)
    with pytest.raises(InvalidInputError, match="no episode holds a window"):
        win_store.sample_windows(4, 31, per_episode=True)


def test_per_episode_balances_episodes_of_different_length(tmp_path: Path) -> None:
    fields = [Field("idx", "i64")]
    with EpisodeStore.create(tmp_path / "s", fields) as store:
        write_episode(store, {"idx": np.arange(200, dtype=np.int64)})
        write_episode(store, {"idx": np.arange(5, dtype=np.int64) + 1000})
        uniform = store.sample_windows(4000, 4, seed=5)
        balanced = store.sample_windows(4000, 4, seed=5, per_episode=True)
    # Over windows, the short episode offers 2 of 199 windows (about 1%); over episodes, half.
    short_uniform = (uniform.episode == 1).mean()
    short_balanced = (balanced.episode == 1).mean()
    assert 0.002 < short_uniform < 0.03, short_uniform
    assert 0.45 < short_balanced < 0.55, short_balanced
    for w in (uniform, balanced):
        assert w.valid.all()
        np.testing.assert_array_equal(
            w.data["idx"], 1000 * w.episode[:, None] + w.start[:, None] + np.arange(4)
        )
    # Starts within the long episode are spread over all 197 of them.
    assert len(set(uniform.start[uniform.episode == 0].tolist())) > 150


def test_windows_of_a_subset_of_fields(win_store: EpisodeStore) -> None:
    w = win_store.sample_windows(8, 2, ["img", "idx"], seed=1)
    assert list(w.data) == ["img", "idx"]
    check_windows(win_store, w, 2)
    full = win_store.sample_windows(8, 2, seed=1)
    assert same_bytes(w.data["img"], full.data["img"])
    with pytest.raises(InvalidInputError, match="no field 'nope'"):
        win_store.sample_windows(8, 2, ["idx", "nope"], seed=1)
    with pytest.raises(InvalidInputError, match="no field 'nope'"):
        win_store.gather_windows([0], [0], 2, ["nope"])


def test_gather_windows_with_explicit_indices(win_store: EpisodeStore) -> None:
    eps = [0, 0, 2, 1, 3, 1, 0]
    starts = [0, 10, 28, -2, 0, 5, -50]
    w = win_store.gather_windows(eps, starts, 4)
    check_windows(win_store, w, 4)
    np.testing.assert_array_equal(
        w.valid,
        [
            [1, 1, 1, 1],
            [1, 1, 0, 0],  # episode 0 has 12 steps: 10, 11, then past the end
            [1, 1, 0, 0],
            [0, 0, 1, 1],  # before the start
            [1, 0, 0, 0],
            [0, 0, 0, 0],  # entirely past the end
            [0, 0, 0, 0],  # entirely before the start
        ],
    )
    np.testing.assert_array_equal(w.data["idx"][1], [10, 11, 0, 0])
    np.testing.assert_array_equal(w.data["idx"][3], [0, 0, 1000, 1001])
    np.testing.assert_array_equal(w.episode, eps)
    np.testing.assert_array_equal(w.start, starts)
    # A numpy (B,) input works the same.
    v = win_store.gather_windows(np.array(eps), np.array(starts), 4, ["x"])
    assert same_bytes(v.data["x"], w.data["x"])
    np.testing.assert_array_equal(v.valid, w.valid)


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda s: s.gather_windows([9], [0], 2), InvalidInputError, "episode index 9"),
        (lambda s: s.gather_windows([-1], [0], 2), InvalidInputError, "episode index -1"),
        (lambda s: s.gather_windows([0, 1], [0], 2), ShapeError, "must be equal"),
        (lambda s: s.gather_windows([[0]], [[0]], 2), ShapeError, "must be equal"),
        (lambda s: s.gather_windows([0], [0], 0), InvalidInputError, "length must be positive"),
        (lambda s: s.sample_windows(0, 2), InvalidInputError, r"batch \(0\)"),
        (lambda s: s.sample_windows(2, 0), InvalidInputError, r"window length \(0\)"),
        (lambda s: s.sample_windows(2, 2, seed=-1), InvalidInputError, "seed must be in"),
    ],
    ids=[
        "episode-out-of-range",
        "negative-episode",
        "mismatched",
        "2d",
        "zero-length",
        "zero-batch",
        "zero-window",
        "negative-seed",
    ],
)
def test_bad_window_requests(
    win_store: EpisodeStore,
    call: Callable[[EpisodeStore], object],
    exc: type[Exception],
    match: str,
) -> None:
    with pytest.raises(exc, match=match):
        call(win_store)


# --- bad input: nothing written -------------------------------------------------------------

BAD_FIELDS = (
    Field("a", "f32", (2,)),
    Field("b", "u8", ()),
    Field("c", "i64", (3,)),
    Field("h", "f16", (2,)),
)


def good_steps(n: int) -> dict[str, np.ndarray]:
    return {
        "a": np.arange(2 * n, dtype=np.float32).reshape(n, 2),
        "b": np.arange(n, dtype=np.uint8),
        "c": np.arange(3 * n, dtype=np.int64).reshape(n, 3),
        "h": np.ones((n, 2), np.float16),
    }


def good_step() -> dict[str, Any]:
    return {k: v[0] for k, v in good_steps(1).items()}


def with_(base: dict[str, Any], **changes: Any) -> dict[str, Any]:
    out = dict(base)
    for k, v in changes.items():
        if v is None:
            del out[k]
        else:
            out[k] = v
    return out


def nan_at_end(n: int) -> np.ndarray:
    a = good_steps(n)["a"]
    a[-1, 1] = np.nan
    return a


BAD_WRITES: list[tuple[str, bool, dict[str, Any], type[Exception], str]] = [
    (
        "missing",
        False,
        with_(good_step(), b=None),
        InvalidInputError,
        r"missing \['b'\], extra \[\]",
    ),
    ("extra", False, with_(good_step(), z=np.uint8(1)), InvalidInputError, r"extra \['z'\]"),
    (
        "missing-and-extra",
        True,
        with_(good_steps(2), a=None, aa=good_steps(2)["a"]),
        InvalidInputError,
        r"missing \['a'\], extra \['aa'\]",
    ),
    (
        "dtype",
        False,
        with_(good_step(), a=np.zeros(2, np.float64)),
        InvalidDtypeError,
        r"field 'a' is f32 but got float64",
    ),
    (
        "dtype-extend",
        True,
        with_(good_steps(3), c=np.zeros((3, 3), np.int32)),
        InvalidDtypeError,
        r"field 'c' is i64 but got int32",
    ),
    (
        "big-endian",
        False,
        with_(good_step(), a=np.zeros(2, ">f4")),
        InvalidDtypeError,
        r"field 'a' is f32 but got >f4",
    ),
    (
        "float-list-into-u8",
        False,
        with_(good_step(), b=1.5),
        InvalidDtypeError,
        r"field 'b' is u8",
    ),
    (
        "float-list-into-i64",
        True,
        with_(good_steps(1), c=[[1.0, 2.0, 3.5]]),
        InvalidDtypeError,
        r"field 'c' is i64",
    ),
    (
        "shape",
        False,
        with_(good_step(), a=np.zeros(3, np.float32)),
        ShapeError,
        r"field 'a' has shape \(3,\), expected \(2,\)",
    ),
    (
        "scalar-shape",
        False,
        with_(good_step(), b=np.zeros(1, np.uint8)),
        ShapeError,
        r"field 'b' has shape \(1,\), expected \(\)",
    ),
    (
        "append-given-a-batch",
        False,
        good_steps(2),
        ShapeError,
        r"field 'a' has shape \(2, 2\), expected \(2,\)",
    ),
    (
        "extend-given-a-step",
        True,
        good_step(),
        ShapeError,
        r"field 'a' has shape \(2,\), expected \(n, 2\)",
    ),
    (
        "extend-scalar-0d",
        True,
        with_(good_steps(1), b=np.uint8(3)),
        ShapeError,
        r"field 'b' has shape \(\), expected \(n, \)",
    ),
    (
        "steps-mismatch",
        True,
        with_(good_steps(3), c=good_steps(2)["c"]),
        ShapeError,
        r"field 'c' has 2 steps but an earlier field has 3",
    ),
    ("zero-steps", True, good_steps(0), ShapeError, "at least one step"),
    (
        "nan-f32",
        True,
        with_(good_steps(3), a=nan_at_end(3)),
        NonFiniteError,
        r"field \"a\" holds a non-finite value .* at episode step 3: NaN, which its schema forbids",
    ),
    (
        "nan-f16",
        False,
        with_(good_step(), h=np.array([1.0, np.nan], np.float16)),
        NonFiniteError,
        r"field \"h\" holds .* at episode step 1: NaN",
    ),
    (
        "nan-python-float",
        False,
        with_(good_step(), a=[0.0, float("nan")]),
        NonFiniteError,
        r"field \"a\" holds .* at episode step 1: NaN",
    ),
]


@pytest.mark.parametrize(
    ("batched", "values", "exc", "match"),
    [case[1:] for case in BAD_WRITES],
    ids=[case[0] for case in BAD_WRITES],
)
def test_a_rejected_write_writes_nothing(
    tmp_path: Path,
    batched: bool,
    values: dict[str, Any],
    exc: type[Exception],
    match: str,
) -> None:
    path = tmp_path / "s"
    store = EpisodeStore.create(path, BAD_FIELDS)
    write_episode(store, good_steps(2))
    store.begin_episode({"k": 1})
    store.append(good_step())
    before = file_sizes(path)
    call = store.extend if batched else store.append
    with pytest.raises(exc, match=match) as info:
        call(values)
    assert isinstance(info.value, LifdError)
    if exc is InvalidDtypeError:
        assert isinstance(info.value, TypeError)
    if issubclass(exc, InvalidInputError):
        assert isinstance(info.value, ValueError)
    assert file_sizes(path) == before
    # The episode is still open and holds exactly the one good step.
    store.append(good_step())
    assert store.end_episode() == 1
    np.testing.assert_array_equal(store.lengths, [2, 2])
    sizes = file_sizes(path)
    for f in BAD_FIELDS:
        assert sizes[f"{f.name}.seg"] == 4 * step_bytes(f)
    ep = EpisodeStore.open(path).episode(1)
    for name, v in good_step().items():
        np.testing.assert_array_equal(ep[name][0], v)
        np.testing.assert_array_equal(ep[name][1], v)
    store.verify()


def test_nan_and_inf_rules(tmp_path: Path) -> None:
    fields = [Field("strict", "f64", (2,)), Field("loose", "f32", (2,), allow_nan=True)]
    with EpisodeStore.create(tmp_path / "s", fields) as store:
        store.begin_episode()
        # Infinity is not NaN: accepted everywhere.
        store.append({"strict": [np.inf, -np.inf], "loose": [np.nan, np.inf]})
        store.extend(
            {
                "strict": np.zeros((2, 2)),
                "loose": np.array([[np.nan, 1], [2, -np.nan]], np.float32),
            }
        )
        # NaN where the schema forbids it is a NonFiniteError (still an InvalidInputError and a
        # ValueError), naming the field and the episode step it would have been.
        with pytest.raises(NonFiniteError, match=r"field \"strict\" holds .* episode step 3: NaN"):
            store.append({"strict": [np.nan, 0.0], "loose": [0.0, 0.0]})
        store.end_episode()
        ep = store.episode(0)
        np.testing.assert_array_equal(ep["strict"][0], [np.inf, -np.inf])
        loose = ep["loose"]
        assert np.isnan([loose[0, 0], loose[1, 0], loose[2, 1]]).all()
        np.testing.assert_array_equal(loose[:, 1][:2], [np.inf, 1.0])
        assert ep.length == 3


@pytest.mark.parametrize(
    ("name", "call", "match"),
    [
        ("append", lambda s: s.append(good_step()), "append outside an episode"),
        ("extend", lambda s: s.extend(good_steps(2)), "append outside an episode"),
        ("end", lambda s: s.end_episode(), "end_episode without begin_episode"),
        ("abort", lambda s: s.abort_episode(), "abort_episode without begin_episode"),
    ],
)
def test_calls_outside_an_episode(
    tmp_path: Path, name: str, call: Callable[[EpisodeStore], object], match: str
) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        write_episode(store, good_steps(1))
        before = file_sizes(path)
        with pytest.raises(StoreStateError, match=match):
            call(store)
        assert file_sizes(path) == before
        assert len(store) == 1
        # The store still works afterwards.
        assert write_episode(store, good_steps(1)) == 1


def test_begin_twice_and_end_without_steps(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        store.begin_episode({"first": True})
        with pytest.raises(StoreStateError, match="no steps"):
            store.end_episode()
        with pytest.raises(StoreStateError, match="already open"):
            store.begin_episode({"second": True})
        assert len(store) == 0
        assert file_sizes(path)["commits.log"] == 0
        # The first episode is still open, with its own metadata.
        store.append(good_step())
        assert store.end_episode() == 0
        assert store.meta(0) == {"first": True}
        np.testing.assert_array_equal(store.lengths, [1])


class _Unserialisable:
    pass


@pytest.mark.parametrize(
    "meta",
    [
        {"tags": {"a", "b"}},
        {"score": float("nan")},
        {"score": float("inf")},
        {"obj": _Unserialisable()},
        {"arr": np.zeros(2)},
        {"nested": {"deep": [1, {"x": {1, 2}}]}},
        [1, 2],
    ],
    ids=["set", "nan", "inf", "object", "ndarray", "nested-set", "not-a-mapping"],
)
def test_non_json_metadata_is_refused(tmp_path: Path, meta: Any) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        with pytest.raises(InvalidInputError, match="JSON"):
            store.begin_episode(meta)
        # No episode was opened.
        with pytest.raises(StoreStateError):
            store.append(good_step())
        assert file_sizes(path) == {
            "a.seg": 0,
            "b.seg": 0,
            "c.seg": 0,
            "commits.log": 0,
            "h.seg": 0,
        }


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda s: s.episode(2), "episode index 2 is out of range; 2 episodes"),
        (lambda s: s.episode(-3), "episode index -3 is out of range"),
        (lambda s: s.episode(10**30), "out of range"),
        (lambda s: s.meta(2), "out of range"),
        (lambda s: s.meta(-3), "out of range"),
        (lambda s: s.verify(2), "out of range"),
        (lambda s: s.episode(1.0), "must be an int"),
        (lambda s: s.episode("0"), "must be an int"),
    ],
)
def test_episode_index_out_of_range(
    tmp_path: Path, call: Callable[[EpisodeStore], object], match: str
) -> None:
    with EpisodeStore.create(tmp_path / "s", BAD_FIELDS) as store:
        write_episode(store, good_steps(1))
        write_episode(store, good_steps(2))
        for handle in (store, EpisodeStore.open(tmp_path / "s")):
            with pytest.raises(InvalidInputError, match=match):
                call(handle)
        assert store.episode(np.int64(1)).length == 2


def test_create_refuses_a_non_empty_directory(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(StoreStateError, match="not empty"):
        EpisodeStore.create(tmp_path, BAD_FIELDS)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    # An existing store is non-empty too.
    with EpisodeStore.create(tmp_path / "s", BAD_FIELDS) as store:
        write_episode(store, good_steps(1))
    del store
    gc.collect()
    with pytest.raises(StoreStateError, match="not empty"):
        EpisodeStore.create(tmp_path / "s", BAD_FIELDS)
    assert len(EpisodeStore.open(tmp_path / "s")) == 1
    # An empty directory is fine.
    (tmp_path / "empty").mkdir()
    assert len(EpisodeStore.create(tmp_path / "empty", BAD_FIELDS)) == 0


@pytest.mark.parametrize("writable", [False, True])
def test_open_refuses_a_non_store(tmp_path: Path, writable: bool) -> None:
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "data.bin").write_bytes(b"\0" * 8)
    for path in (tmp_path / "plain", tmp_path / "absent"):
        with pytest.raises(StoreIOError, match="is this an episode store") as info:
            EpisodeStore.open(path, writable=writable)
        assert isinstance(info.value, OSError)
        assert isinstance(info.value, StoreError)
    assert [p.name for p in (tmp_path / "plain").iterdir()] == ["data.bin"]
    assert not (tmp_path / "absent").exists()


def test_open_refuses_a_damaged_or_newer_schema(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        write_episode(store, good_steps(1))
    del store
    gc.collect()
    schema_file = path / "schema.json"
    text = schema_file.read_text()
    schema = json.loads(text)
    schema["version"] = 3
    schema_file.write_text(json.dumps(schema))
    with pytest.raises(SchemaMismatchError, match="version 3"):
        EpisodeStore.open(path)
    schema_file.write_text(text[: len(text) // 2])
    with pytest.raises(CorruptDataError, match=r"schema\.json: the schema is not valid"):
        EpisodeStore.open(path)
    schema_file.write_text(text)
    assert len(EpisodeStore.open(path, fields=BAD_FIELDS)) == 1


@pytest.mark.parametrize(
    "expected",
    [
        [Field("a", "f32", (2,))],
        [*BAD_FIELDS, Field("z", "u8")],
        [Field("a", "f64", (2,)), *BAD_FIELDS[1:]],
        [Field("a", "f32", (3,)), *BAD_FIELDS[1:]],
        [Field("a", "f32", (2,), allow_nan=True), *BAD_FIELDS[1:]],
        [Field("A", "f32", (2,)), *BAD_FIELDS[1:]],
        list(reversed(BAD_FIELDS)),
    ],
    ids=["fewer", "more", "dtype", "shape", "allow_nan", "name", "order"],
)
@pytest.mark.parametrize("writable", [False, True])
def test_open_with_other_fields_is_a_schema_mismatch(
    tmp_path: Path, expected: list[Field], writable: bool
) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        write_episode(store, good_steps(2))
    del store
    gc.collect()
    before = file_sizes(path)
    with pytest.raises(SchemaMismatchError, match="expected") as info:
        EpisodeStore.open(path, writable=writable, fields=expected)
    assert isinstance(info.value, ValueError)
    del info
    gc.collect()
    assert file_sizes(path) == before
    # The same fields (as a list, shapes as lists) are accepted.
    same = [Field(f.name, f.dtype, list(f.shape), f.allow_nan) for f in BAD_FIELDS]  # type: ignore[arg-type]
    assert len(EpisodeStore.open(path, writable=writable, fields=same)) == 1


def test_a_writable_open_refused_for_its_schema_leaves_no_writer_behind(tmp_path: Path) -> None:
    """Retrying inside the except block (e.g. after a migration) must not meet a ghost writer."""
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        write_episode(store, good_steps(2))
    del store
    gc.collect()
    try:
        EpisodeStore.open(path, writable=True, fields=[Field("a", "f32", (2,))])
    except SchemaMismatchError:
        writer = EpisodeStore.open(path, writable=True)
    else:
        pytest.fail("the schema mismatch was not detected")
    assert write_episode(writer, good_steps(1)) == 1


@pytest.mark.parametrize(
    ("make", "exc", "match"),
    [
        (lambda: Field("x", "float32"), InvalidInputError, "unknown dtype 'float32'"),
        (lambda: Field("x", "u16"), InvalidInputError, "unknown dtype 'u16'"),
        (lambda: Field("x", "u8", (0,)), ShapeError, "shape must be positive ints"),
        (lambda: Field("x", "u8", (3, 0)), ShapeError, "shape must be positive ints"),
        (lambda: Field("x", "u8", (-1,)), ShapeError, "shape must be positive ints"),
        (lambda: Field("x", "u8", (2.0,)), ShapeError, "shape must be positive ints"),
        (lambda: Field("x", "u8", ("2",)), ShapeError, "shape must be positive ints"),
    ],
    ids=["float32", "u16", "zero", "zero-inner", "negative", "float-dim", "str-dim"],
)
def test_bad_field_definitions(make: Callable[[], Field], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        make()


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ([Field("a/b", "u8")], r"field name \"a/b\" must be 1-64 characters"),
        ([Field("", "u8")], r"field name \"\" must be"),
        ([Field("a b", "u8")], r"field name \"a b\""),
        ([Field("..", "u8")], r"field name \"\.\.\""),
        ([Field("über", "u8")], "must be 1-64 characters"),
        ([Field("x" * 65, "u8")], "must be 1-64 characters"),
        ([Field("a", "u8"), Field("a", "f32", (2,))], r"field \"a\" appears twice"),
        ([Field("i", "i32", allow_nan=True)], "allow_nan only applies to float fields"),
        ([Field("b", "bool", allow_nan=True)], "allow_nan only applies to float fields"),
        ([], "at least one field"),
    ],
    ids=[
        "slash",
        "empty",
        "space",
        "dots",
        "non-ascii",
        "too-long",
        "dup",
        "nan-int",
        "nan-bool",
        "none",
    ],
)
def test_bad_schemas_create_nothing(tmp_path: Path, fields: list[Field], match: str) -> None:
    path = tmp_path / "s"
    with pytest.raises(InvalidInputError, match=match):
        EpisodeStore.create(path, fields)
    assert not path.exists()


def test_longest_field_name_is_accepted(tmp_path: Path) -> None:
    name = "x" * 64
    with EpisodeStore.create(tmp_path / "s", [Field(name, "u8")]) as store:
        write_episode(store, {name: np.arange(3, dtype=np.uint8)})
    assert file_sizes(tmp_path / "s")[f"{name}.seg"] == 3


def test_a_read_only_store_refuses_writes(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, BAD_FIELDS) as store:
        write_episode(store, good_steps(2))
    reader = EpisodeStore.open(path)
    before = file_sizes(path)
    for call in (
        lambda: reader.begin_episode({}),
        lambda: reader.append(good_step()),
        lambda: reader.extend(good_steps(2)),
        lambda: reader.end_episode(),
        lambda: reader.abort_episode(),
    ):
        with pytest.raises(StoreStateError, match="read-only"):
            call()
    assert file_sizes(path) == before
    assert len(reader) == 1
    with reader:  # exiting a read-only store's context is harmless
        pass
    reader.verify()


# --- python values -------------------------------------------------------------------------


def test_lossless_python_values_are_converted(tmp_path: Path) -> None:
    fields = [
        Field("f32", "f32", (3,)),
        Field("f64", "f64"),
        Field("i64", "i64", (2,)),
        Field("i32", "i32"),
        Field("flag", "bool", (2,)),
        Field("f16", "f16"),
    ]
    with EpisodeStore.create(tmp_path / "s", fields) as store:
        store.begin_episode()
        store.append(
            {
                "f32": [1, 2, 3],
                "f64": 7,
                "i64": [-(2**62), 2**62],
                "i32": -5,
                "flag": [True, False],
                "f16": 2,
            }
        )
        store.extend(
            {
                "f32": [[0.5, -1.5, 2**20], [4, 5, 6]],
                "f64": [0.1, 1e300],
                "i64": [[1, 2], [3, 4]],
                "i32": [2**31 - 1, -(2**31)],
                "flag": [[False, False], [True, True]],
                "f16": [0.5, -2.0],
            }
        )
        store.end_episode()
        ep = store.episode(0)
        assert same_bytes(
            ep["f32"], np.array([[1, 2, 3], [0.5, -1.5, 2**20], [4, 5, 6]], np.float32)
        )
        assert same_bytes(ep["f64"], np.array([7.0, 0.1, 1e300]))
        assert same_bytes(ep["i64"], np.array([[-(2**62), 2**62], [1, 2], [3, 4]], np.int64))
        assert same_bytes(ep["i32"], np.array([-5, 2**31 - 1, -(2**31)], np.int32))
        assert same_bytes(ep["flag"], np.array([[1, 0], [0, 0], [1, 1]], bool))
        assert same_bytes(ep["f16"], np.array([2, 0.5, -2], np.float16))


def test_python_ints_fit_a_u8_field(tmp_path: Path) -> None:
    """Python ints 0..255 are lossless in u8 and must be converted like ints into f32."""
    with EpisodeStore.create(tmp_path / "s", [Field("u", "u8", (3,))]) as store:
        store.begin_episode()
        store.append({"u": [0, 7, 255]})
        store.extend({"u": [[1, 2, 3]]})
        store.end_episode()
        assert same_bytes(store.episode(0)["u"], np.array([[0, 7, 255], [1, 2, 3]], np.uint8))


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        (Field("u", "u8", (2,)), [1.0, 2.5], "field 'u' is u8"),
        (Field("u", "u8", (2,)), [-1, 3], "field 'u' is u8"),
        (Field("u", "u8", (2,)), [256, 3], "field 'u' is u8"),
        (Field("i", "i32", (2,)), [0.5, 1.0], "field 'i' is i32"),
        (Field("i", "i32", (2,)), [2**40, 1], "field 'i' is i32"),
        (Field("i", "i64", (2,)), [1, 2.5], "field 'i' is i64"),
        (Field("b", "bool", (2,)), [0.0, 1.0], "field 'b' is bool"),
        (Field("b", "bool", (2,)), [0, 2], "field 'b' is bool"),
        (Field("h", "f16", (2,)), [1e6, 0.0], "field 'h' is f16"),
        (Field("c", "f32", (2,)), [1j, 0.0], "field 'c' is f32"),
    ],
    ids=[
        "float-u8",
        "negative-u8",
        "256-u8",
        "float-i32",
        "overflow-i32",
        "float-i64",
        "float-bool",
        "int-bool",
        "overflow-f16",
        "complex-f32",
    ],
)
def test_lossy_python_values_are_refused(
    tmp_path: Path, field: Field, value: Any, match: str
) -> None:
    path = tmp_path / "s"
    with EpisodeStore.create(path, [field]) as store:
        store.begin_episode()
        with pytest.raises(InvalidDtypeError, match=match) as info:
            store.append({field.name: value})
        assert isinstance(info.value, TypeError)
        with pytest.raises(StoreStateError, match="no steps"):
            store.end_episode()
        assert file_sizes(path) == {f"{field.name}.seg": 0, "commits.log": 0}


# --- corruption ----------------------------------------------------------------------------

CORRUPT_FIELDS = (Field("x", "f32", (3,)), Field("y", "i64"))
CORRUPT_LENGTHS = (4, 6, 5)


def y_offset(path: Path, episode: int) -> int:
    """Where episode ``episode`` of field y starts in y.seg (footers lie between episodes)."""
    return EpisodeStore.open(path)._core.extent(episode, 1)[1]


def corrupt_store(path: Path) -> list[dict[str, np.ndarray]]:
    eps = [make_episode(CORRUPT_FIELDS, n, seed=40 + i) for i, n in enumerate(CORRUPT_LENGTHS)]
    with EpisodeStore.create(path, CORRUPT_FIELDS) as store:
        for i, e in enumerate(eps):
            write_episode(store, e, {"i": i})
    del store
    gc.collect()
    return eps


def test_a_flipped_segment_byte_names_episode_and_field(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = corrupt_store(path)
    # Byte 3 of episode 1 of y.
    flip_byte(path / "y.seg", y_offset(path, 1) + 3, 0x10)
    reader = EpisodeStore.open(path)
    with pytest.raises(CorruptDataError, match=r'episode 1, field "y": checksum mismatch'):
        reader.verify()
    with pytest.raises(CorruptDataError, match=r'episode 1, field "y"'):
        reader.verify(1)
    with pytest.raises(CorruptDataError, match=r'episode 1, field "y"'):
        reader.verify(-2)
    reader.verify(0)
    reader.verify(2)
    for i in (0, 2):
        for f in CORRUPT_FIELDS:
            assert same_bytes(reader.episode(i)[f.name], eps[i][f.name])
    # The intact field of the damaged episode still reads back; no read path hands out the
    # damaged one, each names the episode, field and step.
    assert same_bytes(reader.episode(1)["x"], eps[1]["x"])
    for read in (
        lambda: reader.episode(1)["y"],
        lambda: reader.read(1, "y", 0, 1),
        lambda: reader.gather_windows([1], [0], 2, ["y"]),
        lambda: reader.sample_windows(64, 6, ["y"], seed=0),
    ):
        with pytest.raises(CorruptDataError, match=r'episode 1, field "y".*step'):
            read()
    w = reader.gather_windows([0, 2], [0, 1], 4)
    np.testing.assert_array_equal(w.data["y"][0], eps[0]["y"])
    np.testing.assert_array_equal(w.data["y"][1], eps[2]["y"][1:5])
    # A writer reopening the store sees the same verdict and can still append.
    writer = EpisodeStore.open(path, writable=True)
    with pytest.raises(CorruptDataError, match=r'episode 1, field "y"'):
        writer.verify(1)
    assert write_episode(writer, make_episode(CORRUPT_FIELDS, 2, seed=0)) == 3
    writer.verify(3)


def test_a_flipped_byte_in_the_first_field_of_the_first_episode(tmp_path: Path) -> None:
    path = tmp_path / "s"
    corrupt_store(path)
    flip_byte(path / "x.seg", 0, 0x80)
    reader = EpisodeStore.open(path)
    with pytest.raises(CorruptDataError, match=r'episode 0, field "x"'):
        reader.verify()
    reader.verify(1)
    reader.verify(2)


def test_a_truncated_segment_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = corrupt_store(path)
    # Cut y into episode 2 (which starts at (4 + 6) * 8 bytes).
    os.truncate(path / "y.seg", y_offset(path, 2) + 8)
    reader = EpisodeStore.open(path)
    with pytest.raises(CorruptDataError, match=r'episode 2, field "y".*truncated'):
        reader.verify()
    with pytest.raises(CorruptDataError, match=r'episode 2, field "y"'):
        reader.verify(2)
    reader.verify(0)
    reader.verify(1)
    for i in (0, 1):
        for f in CORRUPT_FIELDS:
            assert same_bytes(reader.episode(i)[f.name], eps[i][f.name])
    assert same_bytes(reader.episode(2)["x"], eps[2]["x"])
    with pytest.raises(CorruptDataError, match=r'episode 2, field "y".*truncated'):
        reader.gather_windows([2], [0], 5, ["y"])


def test_reading_a_truncated_episode_raises_a_store_error(tmp_path: Path) -> None:
    """The memory-mapped read of an extent past the end of its segment is a lifd error."""
    path = tmp_path / "s"
    corrupt_store(path)
    os.truncate(path / "y.seg", y_offset(path, 2) + 8)
    reader = EpisodeStore.open(path)
    with pytest.raises(StoreError, match="y"):
        reader.episode(2)["y"]


def test_a_flipped_byte_in_the_last_commit_is_refused_and_repaired(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = corrupt_store(path)
    frames = log_frames(path)
    assert len(frames) == 3
    last_at, last_len = frames[-1]
    old_reader = EpisodeStore.open(path)
    assert len(old_reader) == 3
    flip_byte(path / "commits.log", last_at + 8 + last_len // 2)

    # A whole record that fails its checks is damage, not an interrupted append: neither a
    # reader (which would show one episode fewer) nor a writer (which would cut it) opens the
    # store, and nothing on disk changes.
    before = file_sizes(path)
    for writable in (False, True):
        with pytest.raises(CorruptDataError, match=r"commits\.log.*lifd data repair"):
            EpisodeStore.open(path, writable=writable)
    assert file_sizes(path) == before
    del old_reader
    gc.collect()
    report = EpisodeStore.repair(path)
    assert (report.episodes, report.from_log, report.from_footers) == (3, 2, 1)
    reader = EpisodeStore.open(path)
    np.testing.assert_array_equal(reader.lengths, CORRUPT_LENGTHS)
    reader.verify()
    for i, e in enumerate(eps):
        assert reader.meta(i) == {"i": i}
        assert same_bytes(reader.episode(i)["y"], e["y"])


@pytest.mark.parametrize(
    "tail", [b"L", b"LFDR", b"LFDR\x10\x00", b"LFDR\x05\x00\x00\x00{}", b"\x00" * 40]
)
def test_a_torn_commit_tail_is_ignored_and_cut(tmp_path: Path, tail: bytes) -> None:
    """A writer killed mid-commit leaves a partial frame: readers ignore it, a writer cuts it."""
    path = tmp_path / "s"
    eps = corrupt_store(path)
    log_size = file_sizes(path)["commits.log"]
    with (path / "commits.log").open("ab") as f:
        f.write(tail)
    with (path / "y.seg").open("ab") as f:  # and the episode's uncommitted steps
        f.write(b"\x07" * 24)
    reader = EpisodeStore.open(path)
    assert len(reader) == 3
    writer = EpisodeStore.open(path, writable=True)
    assert file_sizes(path)["commits.log"] == log_size
    assert file_sizes(path)["y.seg"] == sum(CORRUPT_LENGTHS) * 8
    new = make_episode(CORRUPT_FIELDS, 2, seed=5)
    assert write_episode(writer, new) == 3
    # The reader that had stopped before the torn tail picks up the new record.
    assert reader.refresh() == 4
    assert same_bytes(reader.episode(3)["y"], new["y"])
    assert same_bytes(reader.episode(1)["x"], eps[1]["x"])
    reader.verify()
