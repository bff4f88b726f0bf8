import numpy as np
import pytest

from lifd.data import EpisodeStore, Field
from lifd.errors import InvalidInputError, StoreStateError

FIELDS = [Field("rgb", "u8", (4, 4, 3)), Field("action", "f32", (2,))]


def episode(e: int, steps: int) -> dict[str, np.ndarray]:
    rgb = np.full((steps, 4, 4, 3), e, dtype=np.uint8)
    action = np.stack([np.arange(steps, dtype=np.float32) + e, np.full(steps, -e, np.float32)], 1)
    return {"rgb": rgb, "action": action}


def fill(store: EpisodeStore, count: int, steps: int = 6) -> None:
    for e in range(count):
        store.begin_episode({"e": e})
        store.extend(episode(e, steps + e % 3))
        store.end_episode()


def test_the_ring_keeps_the_most_recent_episodes():
    store = EpisodeStore.in_memory(FIELDS, capacity=3)
    fill(store, 7)
    assert len(store) == 3
    assert store.evicted == 4
    assert store.in_memory_store
    assert store.path is None
    assert [store.meta(i)["e"] for i in range(3)] == [4, 5, 6]
    for i, e in enumerate([4, 5, 6]):
        ep = store.episode(i)
        want = episode(e, 6 + e % 3)
        np.testing.assert_array_equal(ep["rgb"], want["rgb"])
        np.testing.assert_array_equal(ep["action"], want["action"])
        assert not ep["rgb"].flags.writeable


def test_windows_come_from_the_kept_episodes():
    store = EpisodeStore.in_memory(FIELDS, capacity=4)
    fill(store, 6)
    w = store.sample_windows(32, 5, seed=3)
    assert w.data["rgb"].shape == (32, 5, 4, 4, 3)
    for b in range(32):
        ep, start = int(w.episode[b]), int(w.start[b])
        np.testing.assert_array_equal(
            w.data["action"][b], store.episode(ep)["action"][start : start + 5]
        )
    again = store.sample_windows(32, 5, seed=3)
    np.testing.assert_array_equal(again.data["rgb"], w.data["rgb"])


def test_in_memory_misuse_is_refused():
    with pytest.raises(InvalidInputError, match="capacity"):
        EpisodeStore.in_memory(FIELDS, capacity=0)
    store = EpisodeStore.in_memory(FIELDS, capacity=2)
    with pytest.raises(StoreStateError, match="outside an episode"):
        store.append({"rgb": np.zeros((4, 4, 3), np.uint8), "action": np.zeros(2, np.float32)})
    store.begin_episode()
    with pytest.raises(StoreStateError, match="no steps"):
        store.end_episode()
    store.close()  # drops the open episode
    assert len(store) == 0
    store.verify()  # nothing to check, nothing raised
