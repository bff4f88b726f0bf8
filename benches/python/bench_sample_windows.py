"""Window sampling from a disk episode store, warm (page cache) and cold (cache dropped).

The checked reads of the store (one CRC-32 per block, docs/store.md) are measured against the
build before them by running this script with each build on a store it wrote itself, in
alternation, in one sitting::

    PYTHONPATH=<old build>/python python benches/python/bench_sample_windows.py OLD --write
    python benches/python/bench_sample_windows.py NEW --write
    for i in 1 2 3 4 5 6; do
        PYTHONPATH=<old build>/python python benches/python/bench_sample_windows.py OLD
        python benches/python/bench_sample_windows.py NEW
    done

The store holds 30 episodes x 150 steps of ``rgb`` (224, 224, 3) uint8, ``proprio`` (8,) and
``action`` (7,) float32 of random content; a run draws 10 batches of (64, 16) windows, best of
5 runs warm; ``--cold`` drops the page cache first (needs root) and draws once.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import time

import numpy as np
from machine import describe

import lifd
from lifd.data import EpisodeStore, Field

EPISODES, STEPS, BATCH, LENGTH, BATCHES = 30, 150, 64, 16, 10
FIELDS = [
    Field("rgb", "u8", (224, 224, 3)),
    Field("proprio", "f32", (8,)),
    Field("action", "f32", (7,)),
]


def write(path: str) -> None:
    """A fresh store at ``path`` with the benchmark's content (seed 0)."""
    shutil.rmtree(path, ignore_errors=True)
    rng = np.random.default_rng(0)
    with EpisodeStore.create(path, FIELDS) as store:
        for e in range(EPISODES):
            store.begin_episode({"episode": e})
            store.extend(
                {
                    "rgb": rng.integers(0, 256, (STEPS, 224, 224, 3), dtype=np.uint8),
                    "proprio": rng.random((STEPS, 8), dtype=np.float32),
                    "action": rng.random((STEPS, 7), dtype=np.float32),
                }
            )
            store.end_episode()


def windows_per_s(path: str, cold: bool) -> float:
    """The best windows/s of 5 warm runs, or of one run after dropping the page cache."""
    best = 0.0
    for r in range(1 if cold else 5):
        if cold:
            subprocess.run(["sync"], check=True)
            with open("/proc/sys/vm/drop_caches", "w") as f:
                f.write("3")
        store = EpisodeStore.open(path)
        t0 = time.perf_counter()
        for b in range(BATCHES):
            store.sample_windows(BATCH, LENGTH, seed=1000 * r + b)
        best = max(best, BATCHES * BATCH / (time.perf_counter() - t0))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", help="the store's folder")
    parser.add_argument("--write", action="store_true", help="(re)write the store first")
    parser.add_argument("--cold", action="store_true", help="drop the page cache first")
    args = parser.parse_args()
    if args.write:
        write(args.store)
        return
    rate = windows_per_s(args.store, args.cold)
    print(f"machine: {describe()}")
    print(f"lifd at {lifd.__file__}: {'cold' if args.cold else 'warm'} {rate:.0f} windows/s")


if __name__ == "__main__":
    main()
