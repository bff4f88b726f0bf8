"""The native thread pool works in processes forked after it was used (DataLoader workers)."""

import multiprocessing as mp

import numpy as np

from lifd import sci
from lifd.data import EpisodeStore, Field


def _child_windows(path: str, queue: "mp.Queue[object]") -> None:
    w = EpisodeStore.open(path).sample_windows(16, 4, seed=7)
    queue.put((w.data["x"], w.episode, w.start))


def _child_sci(queue: "mp.Queue[object]") -> None:
    g = np.random.default_rng(1).standard_normal((30, 8, 64)).astype(np.float32)
    queue.put(sci.scene_contradiction(g, g[:, ::-1].copy()).sci)


def _run_in_fork(target, *args) -> object:
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=target, args=(*args, queue))
    child.start()
    try:
        return queue.get(timeout=60)
    finally:
        child.join(timeout=10)
        if child.is_alive():
            child.kill()


def test_window_gather_in_a_forked_child(tmp_path):
    path = tmp_path / "s"
    with EpisodeStore.create(path, [Field("x", "i64", (3,))]) as store:
        for e in range(4):
            store.begin_episode()
            store.extend({"x": np.arange(30 * 3, dtype=np.int64).reshape(30, 3) + 1000 * e})
            store.end_episode()
    reader = EpisodeStore.open(path)
    parent = reader.sample_windows(16, 4, seed=7)  # the parent's pool is now in use
    data, episodes, starts = _run_in_fork(_child_windows, str(path))
    np.testing.assert_array_equal(data, parent.data["x"])
    np.testing.assert_array_equal(episodes, parent.episode)
    np.testing.assert_array_equal(starts, parent.start)


def test_sci_in_a_forked_child():
    g = np.random.default_rng(1).standard_normal((30, 8, 64)).astype(np.float32)
    here = sci.scene_contradiction(g, g[:, ::-1].copy()).sci
    assert _run_in_fork(_child_sci) == here
