"""Policy-update latency of ``LifdPolicy.act`` (image in, action out), fast against naive sampler.

One call is the whole deployed update: resize, the Look encoder, the memory step, J Euler steps
of the guided flow, Focus and the policy head. Ours: ``sampler="fast"`` (``Imagine.sample``:
stream projections and every u-dependent table once per observation, one stacked AGCA
key/value product per step, the null condition's keys/values once, conditional and
unconditional fields in one batch). Baseline: ``sampler="naive"`` (``Imagine.sample_naive``:
eq. 4 and every block's keys/values recomputed at each step, the two fields in separate
passes). Both policies share one model, see the same observations in the same order and are
timed interleaved (naive, fast, naive, fast, ...); their actions are compared. Rows with w = 0
(no guidance, the ``no_cfg`` setting) run no unconditional pass in either sampler, so they show
the precomputation's share alone.

The instruction embedding comes from the hashed stand-in encoder and is cached after the first
call, as it is for the real one; the encoder (E) cost is the same in both columns.

Run: ``python benches/python/bench_act.py [--preset tiny] [--steps 50 35 20] [--repeat 21]
[--threads 1]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch
from machine import describe

from lifd.config import preset
from lifd.do.language import LanguageEncoder
from lifd.model import LifdModel
from lifd.policy.agent import LifdPolicy


def load() -> str:
    if not hasattr(os, "getloadavg"):
        return "load average unavailable"
    return "load avg {:.1f}/{:.1f}/{:.1f} (1/5/15 min)".format(*os.getloadavg())


def observations(count: int, size: int, proprio: int) -> list[dict[str, object]]:
    rng = np.random.default_rng(0)
    return [
        {
            "rgb": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "proprio": rng.standard_normal(proprio).astype(np.float32),
        }
        for _ in range(count)
    ]


def timed(policy: LifdPolicy, obs: dict[str, object], cuda: bool) -> tuple[float, np.ndarray]:
    if cuda:
        torch.cuda.synchronize()
    t = time.perf_counter()
    action = policy.act(obs)
    if cuda:
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1e3, action


def quantiles(times: list[float]) -> tuple[float, float]:
    """p50 and p90 (inclusive method: both are observed-range interpolations)."""
    q = statistics.quantiles(times, n=10, method="inclusive")
    return statistics.median(times), q[8]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--steps", type=int, nargs="+", default=[50, 35, 20])
    parser.add_argument("--repeat", type=int, default=21, help="timed calls per sampler and row")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per sampler and row")
    # One intra-op thread by default: at these sizes extra threads add synchronisation, and on
    # a shared CPU they make timings swing.
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch default)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")

    cfg = preset(args.preset)
    torch.manual_seed(0)
    model = LifdModel(cfg).eval()
    language = LanguageEncoder(cfg.policy, backend="hashed")
    instruction = "pick up the red block and place it in the bowl"
    fast = LifdPolicy(model, instruction, device=args.device, language=language, sampler="fast")
    naive = LifdPolicy(model, instruction, device=args.device, language=language, sampler="naive")
    obs = observations(8, cfg.encoder.image_size, cfg.policy.proprio_dim)

    print(f"machine: {describe()}")
    print(f"before: {load()} (shared machine: other jobs run beside this one)")
    print(
        f"preset {cfg.name}: {cfg.encoder.image_size} px, N={cfg.num_tokens} "
        f"M={cfg.teacher.num_queries} d={cfg.d}, DiT {cfg.imagine.dit_depth} blocks x "
        f"{cfg.imagine.dit_heads} heads, device {args.device}; LifdPolicy.act end to end, "
        f"{args.repeat} interleaved calls per column, p50 / p90 in ms"
    )
    print(
        f"{'J':>3} {'w':>4} | {'naive p50':>9} {'p90':>7} | {'fast p50':>8} {'p90':>7} | "
        f"{'speedup p50':>11} | max |action diff|"
    )
    weights = [cfg.guidance_weight, 0.0] if cfg.guidance_weight else [0.0]
    for w in weights:
        for steps in args.steps:
            for policy in (fast, naive):
                policy.steps, policy.cfg_weight = steps, w
                policy.reset()
            diff = 0.0
            t_fast: list[float] = []
            t_naive: list[float] = []
            for i in range(args.warmup + args.repeat):
                o = obs[i % len(obs)]
                tn, an = timed(naive, o, cuda)
                tf, af = timed(fast, o, cuda)
                diff = max(diff, float(np.abs(an - af).max()))
                if i >= args.warmup:
                    t_naive.append(tn)
                    t_fast.append(tf)
            (n50, n90), (f50, f90) = quantiles(t_naive), quantiles(t_fast)
            print(
                f"{steps:>3} {w:>4.1f} | {n50:9.2f} {n90:7.2f} | {f50:8.2f} {f90:7.2f} | "
                f"{n50 / f50:10.2f}x | {diff:.1e}"
            )
    print(f"after: {load()}")


if __name__ == "__main__":
    main()
