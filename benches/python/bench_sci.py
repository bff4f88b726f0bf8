"""Side-by-side benchmark of the Rust SCI against numpy + scipy, in one run.

Baseline: per step, numpy row normalisation and cosine matrix, then
``scipy.optimize.linear_sum_assignment`` — the way a Python user writes eq. 19. Ours:
``lifd._core.matched_cosine`` on the whole episode (threads over steps, GIL released).

Each case reports ms per step for both, the throughput ratio and the largest difference of
``c_t`` from an f64 numpy + scipy reference. Run with ``make bench`` or
``python benches/python/bench_sci.py [--steps 300] [--repeat 3] [--stream 0]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np
from machine import describe
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from lifd import _core
from lifd.sci import stream_scene_contradiction

F32 = NDArray[np.float32]


def make_episode(
    steps: int, m: int, d: int, regime: str, rng: np.random.Generator
) -> tuple[F32, F32]:
    """Generated and teacher tokens, ``(H, M, d)`` float32 each."""
    g = rng.standard_normal((steps, m, d), dtype=np.float32)
    if regime == "random":
        return g, rng.standard_normal((steps, m, d), dtype=np.float32)
    # A per-step permutation of the generated tokens plus noise of 0.3 x their scale.
    order = np.argsort(rng.random((steps, m)), axis=1)
    t = np.take_along_axis(g, order[:, :, None], axis=1)
    t += 0.3 * rng.standard_normal((steps, m, d), dtype=np.float32)
    return g, t


def baseline(g: NDArray[np.floating], t: NDArray[np.floating]) -> NDArray[np.float64]:
    """numpy cosine + scipy assignment, step by step; ``c: (H,)``."""
    c = np.empty(g.shape[0])
    for k in range(g.shape[0]):
        gn = g[k] / np.linalg.norm(g[k], axis=1, keepdims=True)
        tn = t[k] / np.linalg.norm(t[k], axis=1, keepdims=True)
        sim = tn @ gn.T  # (M_teacher, M_gen)
        rows, cols = linear_sum_assignment(sim, maximize=True)
        c[k] = sim[rows, cols].mean()
    return c


def best_of(repeat: int, fn: object, *args: object) -> tuple[float, object]:
    # OpenBLAS worker threads spin for a while after numpy's last matrix product and would
    # steal a core from whatever runs next; let them go to sleep first.
    time.sleep(0.5)
    best, out = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn(*args)  # type: ignore[operator]
        best = min(best, time.perf_counter() - start)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="H, steps per episode")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    parser.add_argument(
        "--stream", type=int, default=0, help="also stream this many M=256 episodes (0: skip)"
    )
    args = parser.parse_args()
    print(f"machine: {describe()}")
    print(f"numpy {np.__version__}, scipy via {linear_sum_assignment.__module__}\n")
    header = (
        f"{'case':<28}{'baseline ms/step':>17}{'lifd ms/step':>14}{'ratio':>8}"
        f"{'shortcut':>10}{'max |dc| vs f64':>17}"
    )
    print(header)
    print("-" * len(header))
    rng = np.random.default_rng(0)
    for m, d in [(64, 256), (256, 1024)]:
        for regime in ["noisy_permutation", "random"]:
            g, t = make_episode(args.steps, m, d, regime, rng)
            t_base, _ = best_of(args.repeat, baseline, g, t)
            t_ours, out = best_of(args.repeat, _core.matched_cosine, g, t)
            c, _, shortcut = out  # type: ignore[misc]
            ref = baseline(g.astype(np.float64), t.astype(np.float64))
            err = float(np.max(np.abs(c - ref)))
            h = args.steps
            print(
                f"{f'M={m} d={d} {regime}':<28}{1e3 * t_base / h:>17.3f}{1e3 * t_ours / h:>14.3f}"
                f"{t_base / t_ours:>7.1f}x{f'{int(shortcut.sum())}/{h}':>10}{err:>17.2e}"
            )
    if args.stream:
        run_stream(args.stream, args.steps)


def run_stream(episodes: int, steps: int) -> None:
    """Streams episodes one by one, so a batch far larger than memory is fine."""

    def source() -> Iterator[tuple[F32, F32]]:
        rng = np.random.default_rng(1)
        for _ in range(episodes):
            yield make_episode(steps, 256, 1024, "noisy_permutation", rng)

    start = time.perf_counter()
    scis = [r.sci for r in stream_scene_contradiction(source(), progress=True)]
    elapsed = time.perf_counter() - start
    gib = episodes * steps * 256 * 1024 * 4 * 2 / 2**30
    print(
        f"\nstreamed {episodes} episodes x {steps} steps (M=256, d=1024; {gib:.1f} GiB of tokens) "
        f"in {elapsed:.1f} s incl. generation; mean SCI {np.mean(scis):.4f}"
    )


if __name__ == "__main__":
    main()
