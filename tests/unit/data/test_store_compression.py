"""Tests of per-field compression in the on-disk episode store.

Compressed fields round-trip bit-identical next to uncompressed ones, windows and single steps
decode only what they need, a damaged or forged chunk is reported with its episode, field and
step (never a crash), codec names are checked, and stores written before compression existed
still open and stay in their format.
"""

from __future__ import annotations

import gc
import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lifd.data import EpisodeStore, Field
from lifd.errors import CorruptDataError, InvalidInputError, SchemaMismatchError

H, W = 24, 32

FIELDS = (
    Field("rgb", "u8", (H, W, 3), compression="lz4"),
    Field("depth", "f32", (H, W), compression="lz4"),
    Field("proprio", "f32", (8,)),
    Field("lst", "f16", (4, 4), allow_nan=True, compression="lz4"),
    Field("done", "bool", ()),
)
LENGTHS = (7, 12, 5, 9)


def frames(n: int, seed: int) -> np.ndarray:
    """(n, H, W, 3) flat-shaded moving blocks with sparse noise: compressible, not trivially."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    t = np.arange(n)[:, None, None, None]
    blocks = np.stack([(xx // 8) * 40, (yy // 6) * 50, ((xx + yy) // 10) * 30], -1)[None]
    base = blocks + ((xx[None, ..., None] + t) // 16) * 20 + seed
    noise = rng.integers(0, 4, size=(n, H, W, 3)) * (rng.random((n, H, W, 1)) < 0.05)
    return ((base + noise) % 256).astype(np.uint8)


def episode(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed + 1000)
    depth = np.broadcast_to(np.linspace(0.5, 3.0, W, dtype=np.float32), (n, H, W)).copy()
    depth[:, :2, :] = np.inf  # rays that hit nothing
    lst = rng.integers(0, 2**16, size=(n, 4, 4), dtype=np.uint16).view(np.float16)
    return {
        "rgb": frames(n, seed),
        "depth": depth + np.arange(n, dtype=np.float32)[:, None, None] / 8,
        "proprio": rng.standard_normal((n, 8)).astype(np.float32),
        "lst": lst,  # arbitrary bit patterns, NaN payloads included
        "done": np.arange(n) == n - 1,
    }


def same_bytes(got: np.ndarray, want: np.ndarray) -> bool:
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def write(path: Path, fields: tuple[Field, ...] = FIELDS) -> list[dict[str, np.ndarray]]:
    eps = [episode(n, seed=i) for i, n in enumerate(LENGTHS)]
    with EpisodeStore.create(path, fields) as store:
        for i, e in enumerate(eps):
            store.begin_episode({"i": i})
            # One step alone, then the rest as a batch: the serial and the parallel encoder.
            store.append({k: v[0] for k, v in e.items()})
            store.extend({k: v[1:] for k, v in e.items()})
            store.end_episode()
    del store
    gc.collect()
    return eps


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[EpisodeStore, list[Any]]:
    path = tmp_path_factory.mktemp("compressed") / "s"
    eps = write(path)
    return EpisodeStore.open(path), eps


# --- round trips -----------------------------------------------------------------------------


def test_compressed_and_plain_fields_round_trip_bit_identical(
    written: tuple[EpisodeStore, list[dict[str, np.ndarray]]],
) -> None:
    store, eps = written
    assert store.fields == FIELDS
    np.testing.assert_array_equal(store.lengths, LENGTHS)
    for i, want in enumerate(eps):
        ep = store.episode(i)
        for name, values in want.items():
            got = ep[name]
            assert same_bytes(got, values), (i, name)
            assert not got.flags.writeable
        # Plain fields stay memory-mapped; compressed ones are decoded copies.
        assert isinstance(ep["proprio"], np.memmap)
        assert not isinstance(ep["rgb"], np.memmap)
    store.verify()


def test_read_decodes_any_step_range(
    written: tuple[EpisodeStore, list[dict[str, np.ndarray]]],
) -> None:
    store, eps = written
    for name in ("rgb", "lst", "proprio"):
        for start, stop in [(0, 1), (3, 4), (2, 11), (0, 12), (11, 12), (5, 5)]:
            got = store.read(1, name, start, stop)
            assert same_bytes(got, eps[1][name][start:stop]), (name, start, stop)
    assert same_bytes(store.read(-1, "depth"), eps[-1]["depth"])
    for bad in [(-1, 2), (3, 2), (0, 13)]:
        with pytest.raises(InvalidInputError, match="outside episode 1"):
            store.read(1, "rgb", *bad)
    with pytest.raises(InvalidInputError, match="ints"):
        store.read(1, "rgb", 0.5)  # type: ignore[arg-type]


def test_windows_over_compressed_fields_match_the_episodes(
    written: tuple[EpisodeStore, list[dict[str, np.ndarray]]],
) -> None:
    store, eps = written
    w = store.sample_windows(48, 4, seed=7)
    assert w.data["rgb"].shape == (48, 4, H, W, 3)
    for b in range(48):
        e, s = int(w.episode[b]), int(w.start[b])
        for name in ("rgb", "depth", "lst", "proprio"):
            assert same_bytes(w.data[name][b], eps[e][name][s : s + 4]), (b, name)
    again = store.sample_windows(48, 4, seed=7, fields=["rgb"])
    assert same_bytes(again.data["rgb"], w.data["rgb"])
    # Padded windows: zeros before an episode's start, valid false there.
    padded = store.gather_windows([2, 0], [-3, 5], 6, ["rgb", "depth"])
    np.testing.assert_array_equal(padded.valid[0], [False] * 3 + [True] * 3)
    np.testing.assert_array_equal(padded.valid[1], [True] * 2 + [False] * 4)
    assert not padded.data["rgb"][0, :3].any()
    assert same_bytes(padded.data["rgb"][0, 3:], eps[2]["rgb"][:3])
    assert same_bytes(padded.data["depth"][1, :2], eps[0]["depth"][5:7])


def test_compression_shrinks_smooth_frames_and_stores_noise_raw(tmp_path: Path) -> None:
    n = 20
    smooth = frames(n, seed=3)
    noise = np.random.default_rng(0).integers(0, 256, size=(n, H, W, 3), dtype=np.uint8)
    fields = (
        Field("smooth", "u8", (H, W, 3), compression="lz4"),
        Field("noise", "u8", (H, W, 3), compression="lz4"),
        Field("plain", "u8", (H, W, 3)),
    )
    with EpisodeStore.create(tmp_path / "s", fields) as store:
        store.begin_episode()
        store.extend({"smooth": smooth, "noise": noise, "plain": smooth})
        store.end_episode()
        raw = n * H * W * 3
        # Bytes of the episode in each segment (one segment also holds its footer after them).
        size = {f.name: store._core.extent(0, k)[2] for k, f in enumerate(fields)}
        assert size["plain"] == raw
        assert size["smooth"] < raw / 2, size
        assert size["noise"] == raw, "an incompressible step is kept as it is"
        assert same_bytes(store.episode(0)["noise"], noise)
        assert same_bytes(store.episode(0)["smooth"], smooth)


def test_an_in_memory_store_accepts_compressed_fields(tmp_path: Path) -> None:
    store = EpisodeStore.in_memory(FIELDS, capacity=2)
    eps = [episode(n, seed=i) for i, n in enumerate(LENGTHS[:3])]
    for e in eps:
        store.begin_episode()
        store.extend(e)
        store.end_episode()
    assert store.fields == FIELDS
    assert same_bytes(store.episode(1)["rgb"], eps[2]["rgb"])
    assert same_bytes(store.read(0, "lst", 2, 4), eps[1]["lst"][2:4])


def test_reopening_for_writing_continues_a_compressed_store(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = write(path)
    extra = episode(3, seed=50)
    with EpisodeStore.open(path, writable=True, fields=FIELDS) as store:
        store.begin_episode()
        store.extend(extra)
        assert store.end_episode() == len(LENGTHS)
        store.verify()
    reader = EpisodeStore.open(path)
    assert same_bytes(reader.episode(len(LENGTHS))["rgb"], extra["rgb"])
    assert same_bytes(reader.episode(1)["depth"], eps[1]["depth"])


def test_nan_is_refused_in_a_compressed_float_field_without_allow_nan(tmp_path: Path) -> None:
    from lifd.errors import NonFiniteError

    with EpisodeStore.create(tmp_path / "s", FIELDS) as store:
        store.begin_episode()
        bad = episode(2, seed=1)
        bad["depth"][1, 3, 4] = np.nan
        with pytest.raises(NonFiniteError, match=r'field "depth" .*episode step 1: NaN'):
            store.extend(bad)
        assert (tmp_path / "s" / "rgb.seg").stat().st_size == 0


# --- schema and codec names ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("codec", "match"),
    [
        ("zstd", r"unknown compression 'zstd' \(zstd is not built in\); use one of \['lz4'\]"),
        ("gzip", r"field 'rgb': unknown compression 'gzip'"),
        ("LZ4", "unknown compression 'LZ4'"),
        ("", "unknown compression ''"),
        (4, "unknown compression 4"),
    ],
)
def test_a_bad_codec_name_is_a_clear_error(codec: Any, match: str, tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=match):
        Field("rgb", "u8", (2, 2, 3), compression=codec)
    assert not (tmp_path / "s").exists()


def test_a_store_created_without_compression_keeps_the_version_1_format(tmp_path: Path) -> None:
    path = tmp_path / "s"
    fields = (Field("x", "u8", (3,)), Field("y", "f32", ()))
    with EpisodeStore.create(path, fields) as store:
        store.begin_episode()
        store.extend({"x": np.ones((2, 3), np.uint8), "y": np.zeros(2, np.float32)})
        store.end_episode()
    schema = json.loads((path / "schema.json").read_text())
    assert schema["version"] == 1
    assert all("compression" not in f for f in schema["fields"])
    assert b"chunks" not in (path / "commits.log").read_bytes()
    EpisodeStore.create(tmp_path / "c", FIELDS).close()
    assert json.loads((tmp_path / "c" / "schema.json").read_text())["version"] == 2


def frame(payload: bytes) -> bytes:
    return (
        b"LFDR" + struct.pack("<I", len(payload)) + payload + struct.pack("<I", zlib.crc32(payload))
    )


def test_a_store_in_the_format_before_compression_opens_and_appends(tmp_path: Path) -> None:
    """Files laid out exactly as the first store version wrote them (no compression keys)."""
    path = tmp_path / "old"
    path.mkdir()
    schema = {
        "version": 1,
        "fields": [
            {"name": "rgb", "dtype": "u8", "shape": [2, 2, 3], "allow_nan": False},
            {"name": "action", "dtype": "f32", "shape": [2], "allow_nan": False},
        ],
    }
    (path / "schema.json").write_text(json.dumps(schema, indent=2))
    rgb = np.arange(2 * 12, dtype=np.uint8).reshape(2, 2, 2, 3)
    action = np.array([[1, 2], [3, 4]], np.float32)
    (path / "rgb.seg").write_bytes(rgb.tobytes())
    (path / "action.seg").write_bytes(action.tobytes())
    record = {
        "episode": 0,
        "steps": 2,
        "extents": [
            {"offset": 0, "bytes": 24, "crc32": zlib.crc32(rgb.tobytes())},
            {"offset": 0, "bytes": 16, "crc32": zlib.crc32(action.tobytes())},
        ],
        "meta": {"task": "OM"},
    }
    (path / "commits.log").write_bytes(frame(json.dumps(record).encode()))
    old_fields = (Field("rgb", "u8", (2, 2, 3)), Field("action", "f32", (2,)))

    reader = EpisodeStore.open(path, fields=old_fields)
    assert same_bytes(reader.episode(0)["rgb"], rgb)
    assert reader.meta(0) == {"task": "OM"}
    reader.verify()
    with EpisodeStore.open(path, writable=True) as store:
        store.begin_episode()
        store.append({"rgb": rgb[1], "action": action[0]})
        store.end_episode()
    assert json.loads((path / "schema.json").read_text()) == schema
    assert b"chunks" not in (path / "commits.log").read_bytes()
    assert reader.refresh() == 2
    assert same_bytes(reader.episode(1)["action"], action[:1])


def test_opening_with_another_compression_is_a_schema_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write(path)
    plain = tuple(Field(f.name, f.dtype, f.shape, f.allow_nan) for f in FIELDS)
    with pytest.raises(SchemaMismatchError, match="compression='lz4'"):
        EpisodeStore.open(path, fields=plain)
    with pytest.raises(SchemaMismatchError):
        EpisodeStore.open(path, writable=True, fields=plain)
    EpisodeStore.open(path, writable=True, fields=FIELDS).close()


# --- corruption ------------------------------------------------------------------------------


def records(path: Path) -> list[dict[str, Any]]:
    log, out, at = (path / "commits.log").read_bytes(), [], 0
    while at < len(log):
        (n,) = struct.unpack("<I", log[at + 4 : at + 8])
        out.append(json.loads(log[at + 8 : at + 8 + n]))
        at += 12 + n
    return out


def chunk_span(path: Path, episode: int, field: int, step: int) -> tuple[int, int]:
    """(offset in the segment, length) of one step's compressed chunk."""
    x = records(path)[episode]["extents"][field]
    sizes = x["chunks"]["sizes"]
    return x["offset"] + sum(sizes[:step]), sizes[step]


def flip(path: Path, offset: int, mask: int = 0x04) -> None:
    with path.open("r+b") as f:
        f.seek(offset)
        b = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([b ^ mask]))


def test_a_flipped_byte_in_a_compressed_chunk_is_named(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = write(path)
    at, size = chunk_span(path, episode=1, field=0, step=6)
    assert size < H * W * 3, "the chunk is compressed"
    flip(path / "rgb.seg", at + size // 2)
    store = EpisodeStore.open(path)
    named = r'episode 1, field "rgb": checksum mismatch.*step 6'
    with pytest.raises(CorruptDataError, match=named):
        store.verify()
    with pytest.raises(CorruptDataError, match=named):
        store.episode(1)["rgb"]
    with pytest.raises(CorruptDataError, match=r'episode 1, field "rgb".*step 6'):
        store.read(1, "rgb", 6, 7)
    with pytest.raises(CorruptDataError, match=r'episode 1, field "rgb".*step 6'):
        store.gather_windows([1], [4], 4, ["rgb"])
    # The rest stays readable: the steps around it, other fields, other episodes.
    assert same_bytes(store.read(1, "rgb", 0, 6), eps[1]["rgb"][:6])
    assert same_bytes(store.read(1, "rgb", 7, 12), eps[1]["rgb"][7:])
    assert same_bytes(store.episode(1)["depth"], eps[1]["depth"])
    for i in (0, 2, 3):
        store.verify(i)
    w = store.gather_windows([0, 2, 1], [0, 1, 7], 4, ["rgb"])
    assert same_bytes(w.data["rgb"][2], eps[1]["rgb"][7:11])


def test_a_truncated_compressed_segment_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "s"
    eps = write(path)
    at, size = chunk_span(path, episode=3, field=1, step=4)
    os.truncate(path / "depth.seg", at + size // 2)
    store = EpisodeStore.open(path)
    with pytest.raises(CorruptDataError, match=r'episode 3, field "depth".*truncated'):
        store.verify(3)
    with pytest.raises(CorruptDataError, match=r'episode 3, field "depth".*step 4.*truncated'):
        store.read(3, "depth")
    assert same_bytes(store.read(3, "depth", 0, 4), eps[3]["depth"][:4])
    store.verify(2)
    with pytest.raises(CorruptDataError, match='field "depth"'):
        EpisodeStore.open(path, writable=True)


def rewrite_log(path: Path, recs: list[dict[str, Any]]) -> None:
    (path / "commits.log").write_bytes(b"".join(frame(json.dumps(r).encode()) for r in recs))


def test_a_malformed_chunk_with_a_valid_checksum_is_an_error_not_a_crash(tmp_path: Path) -> None:
    """A forged chunk whose checksum matches (a writer bug) still never crashes the reader."""
    path = tmp_path / "s"
    write(path)
    at, size = chunk_span(path, episode=2, field=0, step=1)
    seg = path / "rgb.seg"
    data = bytearray(seg.read_bytes())
    junk = bytes(np.random.default_rng(1).integers(0, 256, size, dtype=np.uint8))
    data[at : at + size] = junk
    seg.write_bytes(bytes(data))
    recs = records(path)
    x = recs[2]["extents"][0]
    x["chunks"]["crc32"][1] = zlib.crc32(junk)
    x["crc32"] = zlib.crc32(bytes(data[x["offset"] : x["offset"] + x["bytes"]]))
    rewrite_log(path, recs)
    store = EpisodeStore.open(path)
    with pytest.raises(
        CorruptDataError, match=r'episode 2, field "rgb": step 1.s compressed chunk'
    ):
        store.read(2, "rgb", 1, 2)
    with pytest.raises(CorruptDataError, match=r'episode 2, field "rgb": step 1'):
        store.verify(2)
    store.read(2, "rgb", 2, 5)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda x: x["chunks"]["sizes"].__setitem__(0, 10**9), "chunk is 1000000000 bytes"),
        (lambda x: x["chunks"]["sizes"].pop(), "sizes and"),
        (lambda x: x.pop("chunks"), "does not fit the field's compression"),
        (lambda x: x.__setitem__("bytes", x["bytes"] + 1), "add up to"),
    ],
    ids=["huge-chunk", "short-table", "no-table", "bytes"],
)
def test_a_forged_chunk_table_is_refused_without_allocating(
    tmp_path: Path, edit: Any, match: str
) -> None:
    path = tmp_path / "s"
    write(path)
    recs = records(path)
    edit(recs[1]["extents"][0])
    rewrite_log(path, recs)
    with pytest.raises(CorruptDataError, match=rf'episode 1, field "rgb": .*{match}'):
        EpisodeStore.open(path)


# --- datasets --------------------------------------------------------------------------------


def test_datasets_read_compressed_fields(
    written: tuple[EpisodeStore, list[dict[str, np.ndarray]]],
) -> None:
    torch = pytest.importorskip("torch")
    from lifd.data.dataset import StepDataset, WindowDataset

    store, eps = written
    steps = StepDataset(store, fields=["rgb", "proprio"])
    assert len(steps) == sum(LENGTHS)
    for index in (0, 8, len(steps) - 1):
        item = steps[index]
        e, t = int(item["episode"]), int(item["step"])
        assert torch.equal(item["rgb"], torch.from_numpy(eps[e]["rgb"][t].copy()))
        assert torch.equal(item["proprio"], torch.from_numpy(eps[e]["proprio"][t].copy()))
    windows = WindowDataset(store, batch=4, length=3, fields=["rgb"], batches_per_epoch=1)
    (batch,) = list(windows)
    for b in range(4):
        e, s = int(batch["episode"][b]), int(batch["start"][b])
        assert torch.equal(batch["rgb"][b], torch.from_numpy(eps[e]["rgb"][s : s + 3].copy()))
