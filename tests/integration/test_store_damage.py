"""A damaged store never loses committed episodes and never hands out unchecked bytes.

A zero-filled, emptied, halved or altered ``commits.log`` used to make a read-only open
show fewer episodes and the next writable open cut every segment down to the surviving records.
Now both opens refuse (nothing on disk changes) and ``EpisodeStore.repair`` / ``lifd data
repair`` rebuilds the log from the footers the segments carry. Damaged field bytes (a zero-filled
or bit-flipped uncompressed segment) are refused by every read path instead of read back as
plausible numbers.
"""

from __future__ import annotations

import gc
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from lifd.data import EpisodeStore, Field
from lifd.errors import CorruptDataError

FIELDS = [
    Field("rgb", "u8", (8, 8, 3), compression="lz4"),
    Field("depth", "f32", (8, 8)),
    Field("proprio", "f32", (8,)),
    Field("action", "f32", (7,)),
]
LENGTHS = (5, 9, 7)


def episode(e: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(e)
    n = LENGTHS[e]
    return {
        "rgb": np.repeat(np.arange(n, dtype=np.uint8)[:, None, None, None] + e, 8, 1)
        .repeat(8, 2)
        .repeat(3, 3),
        "depth": rng.random((n, 8, 8), dtype=np.float32),
        "proprio": (2.5 + rng.random((n, 8))).astype(np.float32),
        "action": rng.standard_normal((n, 7)).astype(np.float32),
    }


def make_store(path: Path) -> list[dict[str, np.ndarray]]:
    eps = [episode(e) for e in range(len(LENGTHS))]
    with EpisodeStore.create(path, FIELDS) as store:
        for e, data in enumerate(eps):
            store.begin_episode({"task": "OM", "index": e})
            store.extend(data)
            store.end_episode()
    del store
    gc.collect()
    return eps


def frames(log: bytes) -> list[tuple[int, int]]:
    """(start, length) of each commit frame."""
    out, at = [], 0
    while at + 8 <= len(log) and log[at : at + 4] == b"LFDR":
        n = 8 + int.from_bytes(log[at + 4 : at + 8], "little") + 4
        out.append((at, n))
        at += n
    return out


def zeros(b: bytes) -> bytes:
    return bytes(len(b))


def empty(b: bytes) -> bytes:
    return b""


def half(b: bytes) -> bytes:
    return b[: len(b) // 2]


def flipped_length(b: bytes) -> bytes:
    at, _ = frames(b)[-1]
    out = bytearray(b)
    out[at + 4] ^= 0x01
    return bytes(out)


def flipped_crc(b: bytes) -> bytes:
    out = bytearray(b)
    out[-2] ^= 0x40
    return bytes(out)


def junk(b: bytes) -> bytes:
    return b + b"\x17 this is not a commit record \xfe"


DAMAGES: list[Callable[[bytes], bytes]] = [zeros, empty, half, flipped_length, flipped_crc, junk]


def sizes(path: Path) -> dict[str, int]:
    return {p.name: p.stat().st_size for p in sorted(path.iterdir()) if p.is_file()}


@pytest.mark.parametrize("damage", DAMAGES, ids=lambda d: d.__name__)
def test_a_damaged_log_is_refused_by_every_open_and_repair_recovers_all(
    tmp_path: Path, damage: Callable[[bytes], bytes]
) -> None:
    path = tmp_path / "s"
    eps = make_store(path)
    log = path / "commits.log"
    damaged = damage(log.read_bytes())
    log.write_bytes(damaged)
    before = sizes(path)
    for writable in (False, True):
        with pytest.raises(CorruptDataError) as info:
            EpisodeStore.open(path, writable=writable)
        msg = str(info.value)
        for part in ("commits.log", "lifd data repair", "rgb.seg", "intact records"):
            assert part in msg, msg
        assert sizes(path) == before, "a refused open changed the store"

    report = EpisodeStore.repair(path)
    assert report.changed
    assert report.episodes == len(LENGTHS), report
    assert report.excluded == ()
    assert report.damaged_log is not None
    assert Path(report.damaged_log).read_bytes() == damaged, "the damaged log was not kept"
    assert report.report is not None
    assert Path(report.report).exists()
    for name, n in before.items():
        if name.endswith(".seg"):
            assert (path / name).stat().st_size == n, "repair changed a segment"

    with EpisodeStore.open(path, writable=True) as store:
        np.testing.assert_array_equal(store.lengths, LENGTHS)
        store.verify()
        for e, data in enumerate(eps):
            assert store.meta(e) == {"task": "OM", "index": e}
            for name, want in data.items():
                np.testing.assert_array_equal(store.episode(e)[name], want)
        store.begin_episode({"task": "OM", "index": 3})
        store.extend(episode(0))
        store.end_episode()
    assert len(EpisodeStore.open(path)) == 4


@pytest.mark.parametrize("how", ["zeros", "flip"])
def test_damaged_uncompressed_bytes_are_never_read_back(tmp_path: Path, how: str) -> None:
    path = tmp_path / "s"
    eps = make_store(path)
    store = EpisodeStore.open(path)
    seg, offset, nbytes = store._core.extent(1, 2)  # proprio of episode 1
    data = bytearray(Path(seg).read_bytes())
    if how == "zeros":
        data[offset : offset + nbytes] = bytes(nbytes)
    else:
        data[offset + 4 * 8 * 3 + 2] ^= 0x01  # step 3
    Path(seg).write_bytes(bytes(data))
    store = EpisodeStore.open(path)
    pattern = r'episode 1, field "proprio".*step'
    with pytest.raises(CorruptDataError, match=pattern):
        store.read(1, "proprio")
    with pytest.raises(CorruptDataError, match=pattern):
        store.episode(1)["proprio"]
    with pytest.raises(CorruptDataError, match=pattern):
        store.gather_windows([1], [0], LENGTHS[1])
    with pytest.raises(CorruptDataError, match=pattern):
        store.sample_windows(256, 4, ["proprio"], seed=1)
    # The other episodes and fields still read, checked.
    np.testing.assert_array_equal(store.read(0, "proprio"), eps[0]["proprio"])
    np.testing.assert_array_equal(store.episode(1)["depth"], eps[1]["depth"])


@pytest.mark.slow
def test_the_issue_repro_generate_zeroed_log_resume_is_refused_and_repaired(
    tmp_path: Path,
) -> None:
    """``lifd data generate --demos 2``, zero the log, rerun with ``--demos 1``: it used to say
    "0 already there" and halve the store; now it refuses and ``lifd data repair`` restores it."""
    out = tmp_path / "S"
    gen = ["data", "generate", "--tasks", "OM", "--resolution", "32", "--views", "none"]
    gen += ["--quiet", "--out", str(out)]

    def lifd(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "lifd.cli.main", *args],
            capture_output=True,
            text=True,
            env={**os.environ},
            timeout=300,
            check=False,
        )

    first = lifd(*gen, "--demos", "2")
    assert first.returncode == 0, first.stderr
    assert len(EpisodeStore.open(out)) == 2
    seg_sizes = {p.name: p.stat().st_size for p in out.glob("*.seg")}
    log = out / "commits.log"
    log.write_bytes(bytes(log.stat().st_size))

    again = lifd(*gen, "--demos", "1")
    assert again.returncode == 2, (again.stdout, again.stderr)
    assert "already there" not in again.stdout
    assert "lifd data repair" in again.stderr, again.stderr
    assert {p.name: p.stat().st_size for p in out.glob("*.seg")} == seg_sizes

    repaired = lifd("data", "repair", str(out))
    assert repaired.returncode == 0, repaired.stderr
    assert "2 episodes" in repaired.stdout, repaired.stdout
    store = EpisodeStore.open(out)
    assert len(store) == 2
    store.verify()
    resumed = lifd(*gen, "--demos", "2")
    assert resumed.returncode == 0, resumed.stderr
    assert "2 already there" in resumed.stdout, resumed.stdout
