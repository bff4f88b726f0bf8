"""A writer killed with SIGKILL at random moments never costs a committed episode.

Each round starts a writer process that reopens the store (cutting whatever the last kill left)
and appends episodes (step by step, or in one batch for odd episodes), printing each index once
``end_episode`` has returned. The test kills it after a random delay, then checks from a fresh
reader that every visible episode is bit-identical to what was written, that none is partial,
that every reported commit is there, and that the checksums hold. One field is LZ4-compressed,
so its per-step chunks and chunk tables go through the same kills.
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

# The compressed field goes first: segments are flushed in field order at commit, so a kill
# between flush and commit most often leaves its chunks behind.
FIELDS = [
    Field("view", "u8", (48, 48, 3), compression="lz4"),
    Field("rgb", "u8", (48, 48, 3)),
    Field("action", "f32", (7,)),
]

WRITER = """
import sys
import numpy as np
from lifd.data import EpisodeStore
from test_store_crash import expected

store = EpisodeStore.open(sys.argv[1], writable=True)
e = len(store)
print("ready", flush=True)
while True:
    rgb, action, view = expected(e)
    store.begin_episode({"episode": e, "steps": len(action)})
    if e % 2:
        store.extend({"rgb": rgb, "action": action, "view": view})
    else:
        for t in range(len(action)):
            store.append({"rgb": rgb[t], "action": action[t], "view": view[t]})
    assert store.end_episode() == e
    print(e, flush=True)
    e += 1
"""


def expected(e: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The content of episode ``e``: (T, 48, 48, 3) u8, (T, 7) f32 and a (T, 48, 48, 3) u8
    view of flat blocks (it compresses), T = 4 + e % 9."""
    steps = 4 + e % 9
    base = np.arange(48 * 48 * 3, dtype=np.int64).reshape(48, 48, 3)
    rgb = np.stack([(base + 31 * e + 7 * t) % 256 for t in range(steps)]).astype(np.uint8)
    action = (e + np.arange(steps)[:, None] / 100 + np.arange(7)[None]).astype(np.float32)
    yy, xx = np.mgrid[0:48, 0:48]
    blocks = ((xx // 6 + 2 * (yy // 8))[..., None] * 11 + np.arange(3) * 40) % 256
    view = np.stack([(blocks + 13 * e + t) % 256 for t in range(steps)]).astype(np.uint8)
    return rgb, action, view


@pytest.mark.slow
def test_sigkill_never_loses_or_tears_a_committed_episode(tmp_path: Path):
    path = tmp_path / "store"
    EpisodeStore.create(path, FIELDS)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    rng = random.Random(0)
    reported = -1
    checked = 0  # episodes already compared with their content; checksums cover them after
    torn = 0  # kills that left bytes of an unfinished episode behind
    torn_chunks = 0  # of those, kills that left compressed chunks behind
    for _ in range(50):
        writer = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            text=True,
        )
        # Most kills land while the writer writes: timed from its "ready" line, not from its
        # start, whose length (interpreter and imports) depends on the machine's load. The
        # others land during start-up or reopening, and exercise an untouched tail.
        assert writer.stdout is not None
        if rng.random() < 0.8:
            assert writer.stdout.readline() in ("ready\n", ""), "unexpected writer output"
            time.sleep(rng.uniform(0.0, 0.25))
        else:
            time.sleep(rng.uniform(0.0, 0.4))
        writer.send_signal(signal.SIGKILL)
        out, err = writer.communicate()
        assert writer.returncode == -signal.SIGKILL, err
        for line in out.split():
            if line != "ready":
                reported = max(reported, int(line))

        store = EpisodeStore.open(path)
        assert len(store) >= reported + 1, "an episode reported as committed is missing"
        assert len(store) >= checked, "a committed episode disappeared"
        for e in range(checked, len(store)):
            episode = store.episode(e)
            rgb, action, view = expected(e)
            assert episode.length == len(action), f"episode {e} is partial"
            assert episode.meta == {"episode": e, "steps": len(action)}
            np.testing.assert_array_equal(episode["rgb"], rgb)
            np.testing.assert_array_equal(episode["action"], action)
            np.testing.assert_array_equal(episode["view"], view)
        committed_bytes = int(store.lengths.sum()) * 48 * 48 * 3
        torn += (path / "rgb.seg").stat().st_size > committed_bytes
        if len(store):
            _, offset, nbytes = store._core.extent(len(store) - 1, 0)
            torn_chunks += (path / "view.seg").stat().st_size > offset + nbytes
        checked = len(store)
        store.verify()  # every earlier episode still has its committed bytes
    assert reported >= 10, "the writer should have committed episodes between kills"
    # How many kills land between a flush and its commit is a matter of timing: 9 to 36 of 50
    # were seen (fewer on a quiet machine). A handful proves the torn paths ran; demanding ten
    # failed about one run in six.
    assert torn >= 3, f"only {torn} of 50 kills hit an unfinished episode"
    assert torn_chunks >= 3, f"only {torn_chunks} of 50 kills left compressed chunks behind"
    # The compressed field was stored compressed (the check above would pass on raw bytes too).
    assert (path / "view.seg").stat().st_size < committed_bytes / 2
