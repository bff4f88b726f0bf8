"""A writer killed with SIGKILL at random moments never costs a committed episode.

Each round starts a writer process that reopens the store (cutting whatever the last kill left)
and appends episodes step by step, printing each index once ``end_episode`` has returned. The
test kills it after a random delay, then checks from a fresh reader that every visible episode
is bit-identical to what was written, that none is partial, that every reported commit is there,
and that the checksums hold.
"""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lifd.data import EpisodeStore, Field

FIELDS = [Field("rgb", "u8", (48, 48, 3)), Field("action", "f32", (7,))]

WRITER = """
import sys
import numpy as np
from lifd.data import EpisodeStore
from test_store_crash import expected

store = EpisodeStore.open(sys.argv[1], writable=True)
e = len(store)
while True:
    rgb, action = expected(e)
    store.begin_episode({"episode": e, "steps": len(action)})
    for t in range(len(action)):
        store.append({"rgb": rgb[t], "action": action[t]})
    assert store.end_episode() == e
    print(e, flush=True)
    e += 1
"""


def expected(e: int) -> tuple[np.ndarray, np.ndarray]:
    """The content of episode ``e``: (T, 48, 48, 3) u8 and (T, 7) f32, T = 4 + e % 9."""
    steps = 4 + e % 9
    base = np.arange(48 * 48 * 3, dtype=np.int64).reshape(48, 48, 3)
    rgb = np.stack([(base + 31 * e + 7 * t) % 256 for t in range(steps)]).astype(np.uint8)
    action = (e + np.arange(steps)[:, None] / 100 + np.arange(7)[None]).astype(np.float32)
    return rgb, action


@pytest.mark.slow
def test_sigkill_never_loses_or_tears_a_committed_episode(tmp_path: Path):
    path = tmp_path / "store"
    EpisodeStore.create(path, FIELDS)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    rng = random.Random(0)
    reported = -1
    checked = 0  # episodes already compared with their content; checksums cover them after
    torn = 0  # kills that left bytes of an unfinished episode behind
    for _ in range(50):
        writer = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            text=True,
        )
        # Past the interpreter's start-up (about 0.3 s here) the writer is mid-episode most of
        # the time; earlier kills exercise reopening an untouched tail.
        time.sleep(rng.uniform(0.2, 0.7))
        writer.send_signal(signal.SIGKILL)
        out, err = writer.communicate()
        assert writer.returncode == -signal.SIGKILL, err
        for line in out.split():
            reported = max(reported, int(line))

        store = EpisodeStore.open(path)
        assert len(store) >= reported + 1, "an episode reported as committed is missing"
        assert len(store) >= checked, "a committed episode disappeared"
        for e in range(checked, len(store)):
            episode = store.episode(e)
            rgb, action = expected(e)
            assert episode.length == len(action), f"episode {e} is partial"
            assert episode.meta == {"episode": e, "steps": len(action)}
            np.testing.assert_array_equal(episode["rgb"], rgb)
            np.testing.assert_array_equal(episode["action"], action)
        committed_bytes = int(store.lengths.sum()) * 48 * 48 * 3
        torn += (path / "rgb.seg").stat().st_size > committed_bytes
        checked = len(store)
        store.verify()  # every earlier episode still has its committed bytes
    assert reported >= 10, "the writer should have committed episodes between kills"
    assert torn >= 10, f"only {torn} of 50 kills hit an unfinished episode"
