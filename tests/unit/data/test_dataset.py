"""Tests of lifd.data.dataset: the torch datasets over the episode store.

StepDataset: every step once, bit-identical, through DataLoader workers (fork and spawn), new
episodes after refresh. WindowDataset: shapes, dtypes and content of the batches, per-batch seeds
(distinct across workers, reproducible, new per epoch), the same epoch for any number of
workers, forked workers after the parent used the native thread pool, a store still being
written, and bad arguments.
"""

from __future__ import annotations

import itertools
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lifd.data import EpisodeStore, Field
from lifd.data.dataset import StepDataset, WindowDataset
from lifd.errors import InvalidInputError, StoreIOError, UnknownFieldError

FIELDS = (
    Field("rgb", "u8", (8, 8, 3)),
    Field("proprio", "f32", (4,)),
    Field("action", "f32", (7,)),
    Field("lst", "f16", (2, 3)),
    Field("done", "bool", ()),
)
NAMES = [f.name for f in FIELDS]
LENGTHS = (5, 1, 9, 3, 12)
# A DataLoader that waits longer than this for a batch fails the test instead of hanging. Spawned
# workers import torch before their first batch, which took over 30 s on a loaded 2-core machine.
TIMEOUT = 180


def make_steps(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "rgb": rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
        "proprio": rng.standard_normal((n, 4)).astype(np.float32),
        "action": rng.standard_normal((n, 7)).astype(np.float32),
        "lst": rng.standard_normal((n, 2, 3)).astype(np.float16),
        "done": np.arange(n) == n - 1,
    }


def write(store: EpisodeStore, lengths: tuple[int, ...], seed0: int) -> list[dict[str, np.ndarray]]:
    out = []
    for k, n in enumerate(lengths):
        steps = make_steps(n, seed0 + k)
        store.begin_episode({"k": seed0 + k})
        store.extend(steps)
        store.end_episode()
        out.append(steps)
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list[dict[str, np.ndarray]]]:
    """A finished store, shared by the tests that only read it."""
    path = tmp_path_factory.mktemp("dataset") / "store"
    with EpisodeStore.create(path, FIELDS) as store:
        episodes = write(store, LENGTHS, 0)
    return str(path), episodes


def same_bytes(t: torch.Tensor, a: np.ndarray) -> bool:
    return t.numpy().dtype == a.dtype and t.shape == a.shape and t.numpy().tobytes() == a.tobytes()


def assert_windows_match(batch: dict[str, torch.Tensor], episodes: list[dict[str, np.ndarray]]):
    """Every window equals the stored slice at its (episode, start), zero where padded."""
    t = batch["valid"].shape[1]
    for b, (e, s) in enumerate(
        zip(batch["episode"].tolist(), batch["start"].tolist(), strict=True)
    ):
        n = len(episodes[e]["done"])
        steps = np.arange(s, s + t)
        inside = (steps >= 0) & (steps < n)
        assert batch["valid"][b].numpy().tolist() == inside.tolist()
        for name in NAMES:
            got = batch[name][b].numpy()
            want = np.zeros_like(got)
            want[inside] = episodes[e][name][steps[inside]]
            assert got.tobytes() == want.tobytes(), (name, e, s)


def pairs(batches: list[dict[str, torch.Tensor]]) -> list[tuple[int, ...]]:
    """The (episode, start) pairs of a sequence of window batches, flattened."""
    return [
        tuple(np.stack([b["episode"].numpy(), b["start"].numpy()], 1).reshape(-1).tolist())
        for b in batches
    ]


# --- StepDataset ---------------------------------------------------------------------------


def test_step_dataset_items_are_the_stored_steps(written) -> None:
    path, episodes = written
    ds = StepDataset(path)
    assert len(ds) == sum(LENGTHS)
    assert ds.num_episodes == len(LENGTHS)
    assert ds.offsets.tolist() == [0, *np.cumsum(LENGTHS).tolist()]
    i = 0
    for e, steps in enumerate(episodes):
        for t in range(LENGTHS[e]):
            item = ds[i]
            assert set(item) == {*NAMES, "episode", "step"}
            assert ds.locate(i) == (e, t)
            assert item["episode"].dtype == torch.int64
            assert item["episode"].shape == ()
            assert (int(item["episode"]), int(item["step"])) == (e, t)
            for name in NAMES:
                assert same_bytes(item[name], steps[name][t]), (name, e, t)
            i += 1
    assert same_bytes(ds[-1]["rgb"], episodes[-1]["rgb"][-1])
    assert ds[np.int64(6)]["episode"].item() == 2  # numpy indices work
    for bad in (len(ds), -len(ds) - 1):
        with pytest.raises(IndexError, match="out of range"):
            ds[bad]


def test_step_items_own_their_memory(written) -> None:
    path, episodes = written
    ds = StepDataset(path)
    item = ds[0]  # a read-only memmap handed to torch would have warned (warnings are errors)
    item["rgb"].fill_(0)
    item["proprio"] += 1
    assert same_bytes(ds[0]["rgb"], episodes[0]["rgb"][0])
    assert same_bytes(ds[0]["proprio"], episodes[0]["proprio"][0])


def test_step_dataset_fields_subset_and_transform(written) -> None:
    path, episodes = written

    def scale(item: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {**item, "rgb": item["rgb"].float() / 255}

    ds = StepDataset(EpisodeStore.open(path), fields=["rgb", "action"], transform=scale)
    item = ds[7]
    assert set(item) == {"rgb", "action", "episode", "step"}
    assert item["rgb"].dtype == torch.float32
    e, t = ds.locate(7)
    assert torch.equal(item["rgb"], torch.from_numpy(episodes[e]["rgb"][t]).float() / 255)
    assert same_bytes(item["action"], episodes[e]["action"][t])


@pytest.mark.parametrize("workers", [0, 2])
def test_step_loader_yields_every_step_once(written, workers: int) -> None:
    path, episodes = written
    ds = StepDataset(path, fields=["rgb", "proprio"])
    loader = DataLoader(
        ds, batch_size=4, shuffle=False, num_workers=workers, timeout=TIMEOUT if workers else 0
    )
    got = list(loader)
    assert [b["rgb"].shape[0] for b in got] == [4] * (len(ds) // 4) + [len(ds) % 4]
    seen = [(int(e), int(t)) for b in got for e, t in zip(b["episode"], b["step"], strict=True)]
    assert seen == [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]
    rgb = torch.cat([b["rgb"] for b in got]).numpy()
    assert rgb.tobytes() == np.concatenate([ep["rgb"] for ep in episodes]).tobytes()
    assert got[0]["proprio"].shape == (4, 4)
    assert got[0]["proprio"].dtype == torch.float32


def test_step_loader_shuffles_reproducibly(written) -> None:
    path, _ = written
    ds = StepDataset(path, fields=["done"])

    def order(seed: int) -> list[tuple[int, int]]:
        g = torch.Generator().manual_seed(seed)
        loader = DataLoader(ds, batch_size=5, shuffle=True, generator=g)
        return [
            (int(e), int(t)) for b in loader for e, t in zip(b["episode"], b["step"], strict=True)
        ]

    a, b, c = order(1), order(1), order(2)
    assert a == b != c
    assert sorted(a) == [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]


def test_datasets_pickle_without_the_store_handle(written) -> None:
    path, episodes = written
    with pytest.raises(TypeError):
        pickle.dumps(EpisodeStore.open(path))  # the native handle itself does not pickle
    steps = StepDataset(path)
    steps[3]  # opens the handle and maps an episode in this process
    copy = pickle.loads(pickle.dumps(steps))
    assert len(copy) == len(steps)
    assert same_bytes(copy[3]["rgb"], episodes[0]["rgb"][3])
    windows = WindowDataset(path, 4, 2, seed=3, batches_per_epoch=2)
    wcopy = pickle.loads(pickle.dumps(windows))
    assert pairs(list(wcopy)) == pairs(list(windows))


def test_spawned_workers_use_the_native_sampler(written) -> None:
    path, episodes = written
    # Use the native thread pool here first: spawned workers are fresh processes anyway.
    EpisodeStore.open(path).sample_windows(16, 2, seed=0)
    windows = WindowDataset(path, 8, 4, seed=5, pad=True, batches_per_epoch=4)
    loader = DataLoader(
        windows, batch_size=None, num_workers=2, multiprocessing_context="spawn", timeout=TIMEOUT
    )
    got = list(loader)
    assert pairs(got) == pairs(list(windows))
    for batch in got:
        assert_windows_match(batch, episodes)


@pytest.mark.slow
def test_spawned_workers_read_every_step_once(written) -> None:
    path, _ = written
    steps = StepDataset(path, fields=["proprio"])
    loader = DataLoader(
        steps, batch_size=16, num_workers=2, multiprocessing_context="spawn", timeout=TIMEOUT
    )
    seen = [(int(e), int(t)) for b in loader for e, t in zip(b["episode"], b["step"], strict=True)]
    assert seen == [(e, t) for e, n in enumerate(LENGTHS) for t in range(n)]


def test_step_dataset_refresh_sees_new_episodes(tmp_path: Path) -> None:
    path = tmp_path / "live"
    with EpisodeStore.create(path, FIELDS) as writer:
        first = write(writer, (4, 2), 0)
        ds = StepDataset(path, fields=["action"])
        assert len(ds) == 6
        it = iter(DataLoader(ds, batch_size=2, num_workers=1, timeout=TIMEOUT))
        seen = [next(it)]
        later = write(writer, (3,), 10)  # committed while the loader iterates
        seen += list(it)
        assert sum(len(b["step"]) for b in seen) == 6  # this epoch keeps its view
        assert len(ds) == 6
        assert ds.refresh() == 3
        assert len(ds) == 9
        assert ds.num_episodes == 3
        seen = [
            (int(e), int(t))
            for b in DataLoader(ds, batch_size=4, num_workers=1, timeout=TIMEOUT)
            for e, t in zip(b["episode"], b["step"], strict=True)
        ]
        assert seen == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)]
        for t in range(3):
            assert same_bytes(ds[6 + t]["action"], later[0]["action"][t])
        assert same_bytes(ds[5]["action"], first[1]["action"][1])


# --- WindowDataset -------------------------------------------------------------------------


@pytest.mark.parametrize(("pad", "per_episode"), [(False, False), (True, False), (True, True)])
def test_window_batches_have_shapes_dtypes_and_the_stored_content(
    written, pad: bool, per_episode: bool
) -> None:
    path, episodes = written
    ds = WindowDataset(
        path, batch=32, length=3, seed=9, pad=pad, per_episode=per_episode, batches_per_epoch=3
    )
    got = list(ds)
    assert len(got) == len(ds) == 3
    for batch in got:
        assert set(batch) == {*NAMES, "valid", "episode", "start"}
        assert batch["rgb"].shape == (32, 3, 8, 8, 3)
        assert batch["rgb"].dtype == torch.uint8
        assert batch["proprio"].shape == (32, 3, 4)
        assert batch["proprio"].dtype == torch.float32
        assert batch["action"].shape == (32, 3, 7)
        assert batch["lst"].shape == (32, 3, 2, 3)
        assert batch["lst"].dtype == torch.float16
        assert batch["done"].shape == (32, 3)
        assert batch["done"].dtype == torch.bool
        assert batch["valid"].shape == (32, 3)
        assert batch["valid"].dtype == torch.bool
        assert batch["episode"].shape == batch["start"].shape == (32,)
        assert batch["episode"].dtype == batch["start"].dtype == torch.int64
        assert_windows_match(batch, episodes)
        if not pad:
            assert bool(batch["valid"].all())
            assert 1 not in batch["episode"].tolist()  # episode 1 (one step) holds no window
    if pad:
        assert not all(bool(b["valid"].all()) for b in got)


def test_window_batches_match_the_store_sampler(written) -> None:
    path, _ = written
    ds = WindowDataset(path, 16, 2, ["proprio"], seed=4, batches_per_epoch=2)
    store = EpisodeStore.open(path)
    for j, batch in enumerate(ds):
        w = store.sample_windows(16, 2, ["proprio"], seed=ds.seed_of(j))
        assert set(batch) == {"proprio", "valid", "episode", "start"}
        assert np.array_equal(batch["episode"].numpy(), w.episode)
        assert np.array_equal(batch["start"].numpy(), w.start)
        assert batch["proprio"].numpy().tobytes() == w.data["proprio"].tobytes()


def test_window_batches_are_reproducible_and_new_per_epoch(written) -> None:
    path, _ = written

    def epoch(seed: int, n: int) -> list[tuple[int, ...]]:
        ds = WindowDataset(path, 8, 2, ["done"], seed=seed, batches_per_epoch=4)
        ds.set_epoch(n)
        return pairs(list(ds))

    a = epoch(0, 0)
    assert a == epoch(0, 0)
    assert len(set(a)) == 4  # the batches of an epoch differ
    assert set(a).isdisjoint(epoch(0, 1))
    assert set(a).isdisjoint(epoch(1, 0))
    ds = WindowDataset(path, 8, 2, ["done"], seed=0, batches_per_epoch=4)
    ds.set_epoch(1)
    assert pairs([ds.get_batch(2, epoch=0)]) == [a[2]]  # any batch on demand
    assert ds.seed_of(2, 0) != ds.seed_of(2, 1) != ds.seed_of(3, 1)


def test_forked_workers_yield_distinct_batches_same_epoch_as_one_process(written) -> None:
    path, episodes = written
    # The parent has used the native thread pool: forked workers must not (it would hang).
    EpisodeStore.open(path).sample_windows(64, 2, seed=0)
    ds = WindowDataset(path, batch=16, length=4, seed=2, pad=True, batches_per_epoch=6)
    ds.set_epoch(3)
    alone = pairs(list(ds))
    loader = DataLoader(ds, batch_size=None, num_workers=2, timeout=TIMEOUT)
    assert len(loader) == 6
    got = list(loader)
    assert pairs(got) == alone  # worker w made batches w, w + 2, ...; the loader interleaves
    assert len(set(alone)) == 6
    for batch in got:
        assert_windows_match(batch, episodes)
        assert batch["rgb"].shape == (16, 4, 8, 8, 3)


def test_worker_streams_are_disjoint_when_endless(written) -> None:
    path, _ = written
    ds = WindowDataset(path, 4, 2, ["proprio"], seed=1)
    with pytest.raises(TypeError, match="endless"):
        len(ds)
    first = pairs(list(itertools.islice(ds, 6)))
    loader = DataLoader(ds, batch_size=None, num_workers=2, timeout=TIMEOUT)
    got = pairs(list(itertools.islice(loader, 6)))
    assert got == first
    assert len(set(got)) == 6


def test_window_dataset_sees_episodes_committed_while_loading(tmp_path: Path) -> None:
    path = tmp_path / "live"
    with EpisodeStore.create(path, FIELDS) as writer:
        write(writer, (4,), 0)
        ds = WindowDataset(path, 32, 2, ["action"], seed=0, per_episode=True, batches_per_epoch=4)
        loader = DataLoader(ds, batch_size=None, num_workers=1, timeout=TIMEOUT)
        it = iter(loader)
        seen = set(next(it)["episode"].tolist())
        later = write(writer, (6, 5), 1)  # committed while epoch 0 is loading
        for batch in it:
            seen |= set(batch["episode"].tolist())
        assert seen == {0}
        ds.set_epoch(1)
        got = list(loader)
        seen = {e for b in got for e in b["episode"].tolist()}
        assert seen == {0, 1, 2}  # 128 windows, episodes drawn uniformly: all three appear
        for batch in got:
            for b, (e, s) in enumerate(
                zip(batch["episode"].tolist(), batch["start"].tolist(), strict=True)
            ):
                if e > 0:
                    want = later[e - 1]["action"][s : s + 2]
                    assert batch["action"][b].numpy().tobytes() == want.tobytes()
        # In-process iteration refreshes too.
        write(writer, (7,), 3)
        ds.set_epoch(2)
        assert 3 in {e for b in ds for e in b["episode"].tolist()}


# --- bad arguments -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"batch": 0}, InvalidInputError, "batch must be positive"),
        ({"batch": -3}, InvalidInputError, "batch must be positive"),
        ({"batch": True}, InvalidInputError, "batch must be a positive int"),
        ({"batch": 2.0}, InvalidInputError, "batch must be a positive int"),
        ({"length": 0}, InvalidInputError, "window length must be positive"),
        ({"seed": -1}, InvalidInputError, "seed must be non-negative"),
        ({"batches_per_epoch": 0}, InvalidInputError, "batches_per_epoch must be positive"),
        ({"fields": ["rgb", "nope"]}, UnknownFieldError, "no field 'nope'"),
        ({"fields": "rgb"}, InvalidInputError, "not the string"),
        ({"fields": []}, InvalidInputError, "at least one field"),
        ({"fields": ["rgb", "rgb"]}, InvalidInputError, "duplicates"),
    ],
)
def test_window_dataset_rejects_bad_arguments(written, kwargs, error, match) -> None:
    path, _ = written
    args = {"batch": 4, "length": 2, **kwargs}
    with pytest.raises(error, match=match):
        WindowDataset(path, **args)


def test_bad_arguments_and_stores(written, tmp_path: Path) -> None:
    path, _ = written
    with pytest.raises(UnknownFieldError, match="no field 'nope'"):
        StepDataset(path, fields=["nope"])
    with pytest.raises(InvalidInputError, match="at least one field"):
        StepDataset(path, fields=[])
    with pytest.raises(StoreIOError):
        StepDataset(tmp_path / "missing")
    with pytest.raises(InvalidInputError, match="must be an EpisodeStore or a path"):
        StepDataset(3)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="in-memory"):
        WindowDataset(EpisodeStore.in_memory(FIELDS, capacity=2), 4, 2)
    ds = WindowDataset(path, 4, 2)
    with pytest.raises(InvalidInputError, match="epoch must be non-negative"):
        ds.set_epoch(-1)
    # Field names that clash with the keys the datasets add.
    clash = tmp_path / "clash"
    with EpisodeStore.create(clash, [Field("step", "i32"), Field("valid", "bool")]) as store:
        store.begin_episode()
        store.extend({"step": np.arange(3, dtype=np.int32), "valid": np.ones(3, bool)})
        store.end_episode()
    with pytest.raises(InvalidInputError, match="clash"):
        StepDataset(clash)
    with pytest.raises(InvalidInputError, match="clash"):
        WindowDataset(clash, 2, 2)
    assert len(StepDataset(clash, fields=["valid"])) == 3
    (batch,) = WindowDataset(clash, 2, 2, ["step"], batches_per_epoch=1)
    assert batch["step"].shape == (2, 2)
    # A window no episode holds: raised when iterating (a writer may still add one).
    long = WindowDataset(path, 4, 50, batches_per_epoch=1)
    with pytest.raises(InvalidInputError, match="no episode holds a window"):
        next(iter(long))
