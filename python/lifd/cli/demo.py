"""``lifd demo``: the main job on the built-in default.

Until the end-to-end pipeline (data, training, closed-loop evaluation) lands, the demo runs the
pieces that exist for real: it synthesises one token episode in the shapes of the chosen preset
(teacher scene tokens ``S*_t`` and two "generated" streams ``Ŝ_t`` whose agreement with the teacher
drops while a region of interest is masked at steps 12-24), scores both with the Rust SCI, and
prints the stepwise curve and the paper's summaries as tables. The tokens are synthetic; no model
is trained here, and the output says so.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lifd import sci
from lifd.cli.config_cmd import add_config_arguments, resolve
from lifd.cli.table import format_table

F32 = NDArray[np.float32]


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd demo``."""
    parser = sub.add_parser("demo", help="run the main job on the built-in default")
    add_config_arguments(parser)
    parser.add_argument("--steps", type=int, default=40, help="episode length H (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", metavar="PATH", help="also write the results as JSON here")
    parser.set_defaults(run=run)


def synth_episode(
    steps: int, m: int, d: int, mask: tuple[int, int], retention: float, seed: int
) -> tuple[F32, F32]:
    """A teacher episode and a generated episode that tracks it, ``(H, M, d)`` float32 each.

    The teacher's scene drifts slowly. The generated tokens are a per-step permutation of the
    teacher's plus noise; while the ROI is masked (steps ``mask[0]..mask[1]``) the noise grows
    by ``1 - retention`` each step (a memory that forgets), and after release it decays back.
    """
    rng = np.random.default_rng(seed)
    scene = rng.standard_normal((m, d))
    teacher = np.empty((steps, m, d), dtype=np.float32)
    generated = np.empty((steps, m, d), dtype=np.float32)
    level = 0.3
    for t in range(steps):
        scene += 0.05 * rng.standard_normal((m, d))
        teacher[t] = scene
        if mask[0] <= t <= mask[1]:
            level += (1.0 - retention) * 0.5
        else:
            level = max(0.3, level * 0.6)
        order = rng.permutation(m)
        generated[t] = scene[order] + level * rng.standard_normal((m, d))
    return generated, teacher


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd demo``."""
    cfg = resolve(args)
    m, d, w = cfg.teacher.num_queries, cfg.d, cfg.sci.warmup
    protocol = sci.MaskProtocol(
        pre=tuple(cfg.sci.pre_steps),
        mask=tuple(cfg.sci.mask_steps),
        release=cfg.sci.release_step,
        tolerance=cfg.sci.recovery_tolerance,
    )
    steps = max(args.steps, protocol.release + 2, w + 1)
    window = (min(protocol.mask), protocol.release)
    print(f"lifd demo — preset '{cfg.name}': M = {m} scene tokens of width d = {d}, H = {steps}")
    print("Synthetic token episodes (no model is trained yet); SCI computed by lifd._core.\n")

    arms = {"strong memory": 0.9, "weak memory": 0.3}
    results: dict[str, dict[str, Any]] = {}
    curves: dict[str, NDArray[np.float64]] = {}
    start = time.perf_counter()
    for name, retention in arms.items():
        generated, teacher = synth_episode(steps, m, d, window, retention, args.seed)
        ep = sci.scene_contradiction(generated, teacher, warmup=w, return_permutation=True)
        summary = sci.mask_summary(ep.stepwise, protocol)
        curves[name] = ep.stepwise
        results[name] = {
            "sci": ep.sci,
            "sci_pre": summary.sci_pre,
            "delta_sci_mask": summary.delta_mask,
            "recovery_step": summary.recovery_step,
            "t_rec": summary.t_rec,
            "solver_free_steps": ep.shortcut_steps,
        }
    elapsed = time.perf_counter() - start

    shown = sorted({*range(0, steps, 4), steps - 1})
    rows = [[t, _phase(t, protocol), *(float(curves[n][t]) for n in arms)] for t in shown]
    print("Stepwise SCI_t = 1 - c_t")
    print(format_table(["step", "phase", *arms], rows))
    print()
    summary_rows = [
        [
            n,
            r["sci"],
            r["sci_pre"],
            r["delta_sci_mask"],
            r["recovery_step"],
            r["t_rec"],
            f"{r['solver_free_steps']}/{steps}",
        ]
        for n, r in results.items()
    ]
    print("Summaries (paper eq. 19 and appendix B)")
    print(
        format_table(
            ["arm", f"SCI (W={w})", "SCI_pre", "dSCI_mask", "recovery", "T_rec", "solver-free"],
            summary_rows,
        )
    )
    print(f"\nscored {len(arms)} episodes of {steps} steps in {1e3 * elapsed:.1f} ms")
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"preset": cfg.name, "M": m, "d": d, "H": steps, "arms": results}
        path.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"wrote {path}")
    return 0


def _phase(t: int, protocol: sci.MaskProtocol) -> str:
    if t in protocol.pre:
        return "pre"
    if min(protocol.mask) <= t <= protocol.release:
        return "masked"
    return "released" if t > protocol.release else ""
