"""Imagine sampling latency: the precomputing, batched sampler against the naive one, one run.

Ours (``Imagine.sample``): stream projections once per observation, every u-dependent table for
the J steps at once, one stacked AGCA key/value product per step, the null condition's keys and
values once, conditional and unconditional fields in one batch. Baseline
(``Imagine.sample_naive``): eq. 4 and every block's keys/values recomputed at every step, the two
fields in separate passes. Both run on the same weights, observation and start noise,
interleaved; the outputs are compared. Rows with w = 0 (no guidance, as the ``no_cfg`` ablation)
run no unconditional pass in either sampler, so they isolate the precomputation's share.

Run: ``python benches/python/bench_imagine.py [--preset tiny] [--steps 50 35 20] [--repeat 15]
[--threads 1]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from machine import describe

from lifd.config import preset
from lifd.imagine.model import Imagine, ImagineContext


def timed(fn: Callable[[], torch.Tensor], cuda: bool) -> float:
    if cuda:
        torch.cuda.synchronize()
    t = time.perf_counter()
    fn()
    if cuda:
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--steps", type=int, nargs="+", default=[50, 35, 20])
    parser.add_argument("--batch", type=int, default=1, help="observations per call (policy: 1)")
    parser.add_argument("--repeat", type=int, default=15, help="timed calls per sampler and row")
    # One intra-op thread by default: at these sizes extra threads only add synchronisation, and
    # on a shared CPU they make the timings swing by orders of magnitude.
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch default)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")

    cfg = preset(args.preset)
    torch.manual_seed(0)
    model = Imagine(cfg).to(args.device).eval()
    g = torch.Generator(args.device).manual_seed(0)
    with torch.no_grad():
        lst = torch.randn(args.batch, cfg.num_tokens, cfg.d, generator=g, device=args.device)
        _, ctx = model.step(lst)
    ctx = ImagineContext(ctx.lst, ctx.readout)
    shape = (args.batch, cfg.teacher.num_queries, cfg.d)
    noise = torch.randn(shape, generator=g, device=args.device)

    print(f"machine: {describe()}")
    print(
        f"preset {cfg.name}: B={args.batch} N={cfg.num_tokens} M={cfg.teacher.num_queries} "
        f"d={cfg.d} DiT {cfg.imagine.dit_depth}x{cfg.imagine.dit_heads} heads, "
        f"device {args.device}; median of {args.repeat} calls each, interleaved (IQR in brackets)"
    )
    print(f"{'J':>3} {'w':>4} | {'naive ms':>25} | {'ours ms':>25} | {'speedup':>7} | max |diff|")
    weights = [cfg.guidance_weight, 0.0] if cfg.guidance_weight else [0.0]
    for w in weights:
        for steps in args.steps:
            fast = lambda s=steps, w=w: model.sample(ctx, s, w, noise=noise)  # noqa: E731
            naive = lambda s=steps, w=w: model.sample_naive(ctx, s, w, noise=noise)  # noqa: E731
            diff = float((fast() - naive()).abs().max())  # also the warm-up
            fast()
            naive()
            t_fast, t_naive = [], []
            for _ in range(args.repeat):
                t_naive.append(timed(naive, cuda))
                t_fast.append(timed(fast, cuda))
            rows = []
            for ts in (t_naive, t_fast):
                q = statistics.quantiles(ts, n=4)
                rows.append(f"{statistics.median(ts):8.2f} [{q[0]:6.2f}-{q[2]:6.2f}]")
            speedup = statistics.median(t_naive) / statistics.median(t_fast)
            cells = f"{rows[0]:>25} | {rows[1]:>25}"
            print(f"{steps:>3} {w:>4.1f} | {cells} | {speedup:6.2f}x | {diff:.1e}")


if __name__ == "__main__":
    main()
