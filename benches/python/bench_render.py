"""Side-by-side benchmark of demo rendering: lifd's generator path against MuJoCo's defaults.

A "frame" is what the demo generator renders for one recorded step with training views: the
policy view (``front``, RGB) plus the seven rig views (``front``, ``top``, ``back``, ``left``,
``right``, ``front_left``, ``front_right``) with depth, all at ``--size`` (224) pixels, of the
same UR5e tabletop scene (family ``--task``, seed 0, states along the scripted expert's path).

- ``lifd``: `lifd.envs.render.RGBDRenderer`, what `lifd.data.generate` uses: one render pass per
  camera with colour and depth read back together, no MSAA, shadows, reflections or skybox,
  primitives tessellated with 12 slices, 8 stacks and one quad per box face (8 passes per frame).
- ``mujoco defaults``: ``mujoco.Renderer`` on a separately compiled copy of the same world,
  left at MuJoCo's defaults (4x MSAA, shadows, reflections and skybox on, 28 slices, 16 stacks,
  4 quads), depth by a second render with ``enable_depth_rendering`` (1 + 7 x 2 = 15 passes).

Each is run in one process and in ``--workers`` (2) spawned processes rendering concurrently
(throughput = all frames / wall time between a common start and the last finish); the
one-process rows also give the process's CPU time per frame (llvmpipe's threads included),
which on a shared machine moves far less with the load than wall time does. The run then
measures, in CPU time, the rest of a recorded step (physics and the expert, no rendering), the
policy view and the seven views at 112 and 224 px, and the bytes per step of a demo store
written from the rendered frames (LZ4, training views every 5th step), and prints the cost of
the smoke, CI and paper-scale UR5e datasets from those numbers.

What the tessellation change bought, where the time goes and what the datasets cost, as
measured side by side on one machine, is in docs/experiments.md.

Run ``python benches/python/bench_render.py`` (``--frames 20`` per configuration, about 2-5 min
on a loaded 2-core machine); ``--help`` lists the options. The numbers printed depend on the
machine and its load: the header states both.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

VIEWS = ("front", "top", "back", "left", "right", "front_left", "front_right")
EXPERT_STEPS = {"OM": 56, "SA": 293, "HTR": 106, "LR": 63}
"""Mean expert episode lengths per family (`lifd.envs.ur5e.experts`, seeds 0-49)."""


def _states(task: str, count: int) -> tuple[Any, list[np.ndarray]]:
    """An env of ``task`` and ``count`` qpos snapshots along the expert's seed-0 episode."""
    from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv
    from lifd.envs.ur5e.experts import ScriptedExpert

    env = UR5eTabletopEnv(task, EnvConfig(rgb=False))
    expert = ScriptedExpert(env)
    obs, _ = env.reset(seed=0)
    expert.reset()
    snaps = []
    for _ in range(count):
        snaps.append(env.world.data.qpos.copy())
        for _ in range(3):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
    return env, snaps


_CPU: dict[str, float] = {}


def _pose(mujoco: Any, model: Any, data: Any, qpos: np.ndarray) -> None:
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)


def render_frames(mode: str, task: str, size: int, frames: int, start: Any = None) -> float:
    """Renders ``frames`` frames in ``mode`` (``lifd`` or ``mujoco``); returns the seconds taken.

    The process's CPU time over the same frames (all threads, llvmpipe's included) goes to
    ``_CPU[mode]``: unlike wall time it hardly moves with the machine's load.

    ``start`` (a multiprocessing barrier) lines concurrent workers up after their set-up.
    """
    import mujoco

    env, snaps = _states(task, 8)
    if mode == "lifd":
        from lifd.envs.render import RGBDRenderer

        model, data = env.world.model, env.world.data
        renderer = RGBDRenderer(model, size, size)

        def one() -> None:
            renderer.render(data, "front", width=size, height=size)
            renderer.render_views(data, list(VIEWS), width=size, height=size)

        close = renderer.close
    else:
        from lifd.envs.ur5e.world import TaskWorld

        world = TaskWorld(task)  # a fresh compile: MuJoCo's visual defaults untouched
        world.reset(np.random.default_rng(0), env.world.variation)
        model, data = world.model, world.data
        renderer = mujoco.Renderer(model, size, size)

        def one() -> None:
            renderer.update_scene(data, camera="front")
            renderer.render()
            for cam in VIEWS:
                renderer.update_scene(data, camera=cam)
                renderer.render()
                renderer.enable_depth_rendering()
                renderer.update_scene(data, camera=cam)
                renderer.render()
                renderer.disable_depth_rendering()

        close = renderer.close
    _pose(mujoco, model, data, snaps[0])
    one()  # warm-up: GL set-up and first uploads
    if start is not None:
        start.wait()
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(frames):
        _pose(mujoco, model, data, snaps[k % len(snaps)])
        one()
    seconds = time.perf_counter() - t0
    _CPU[mode] = (time.process_time() - c0) / frames
    close()
    env.close()
    return seconds


def _worker(args: tuple[str, str, int, int, Any]) -> float:
    mode, task, size, frames, barrier = args
    return render_frames(mode, task, size, frames, barrier)


def parallel_fps(mode: str, task: str, size: int, frames: int, workers: int) -> float:
    """Frames per second of ``workers`` spawned processes rendering at the same time."""
    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    barrier = manager.Barrier(workers + 1)
    with ctx.Pool(workers) as pool:
        result = pool.map_async(_worker, [(mode, task, size, frames, barrier)] * workers)
        barrier.wait()
        t0 = time.perf_counter()
        result.get()
        wall = time.perf_counter() - t0
    manager.shutdown()
    return workers * frames / wall


def sim_seconds_per_step(task: str, steps: int) -> float:
    """CPU seconds of physics + expert per control step, no rendering (after the first reset)."""
    from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv
    from lifd.envs.ur5e.experts import ScriptedExpert

    env = UR5eTabletopEnv(task, EnvConfig(rgb=False))
    expert = ScriptedExpert(env)
    obs, _ = env.reset(seed=1)
    expert.reset()
    c0 = time.process_time()
    done = 0
    while done < steps:
        obs, _, term, trunc, _ = env.step(expert.act(obs))
        done += 1
        if term or trunc:
            obs, _ = env.reset(seed=1 + done)
            expert.reset()
    return (time.process_time() - c0) / steps


def policy_and_store(task: str, size: int, view_every: int) -> tuple[float, float, float]:
    """At ``size`` px: CPU seconds per policy view, per 7 views with depth, bytes per step."""
    import mujoco

    from lifd.data.schema import SCHEMA_VERSION, DemoMeta, demo_fields, write_demo
    from lifd.data.store import EpisodeStore
    from lifd.envs.cameras import world_from_camera
    from lifd.envs.render import RGBDRenderer

    env, snaps = _states(task, 8)
    model, data = env.world.model, env.world.data
    steps = 4 * view_every
    rgb, views = [], []
    with RGBDRenderer(model, size, size) as renderer:
        _pose(mujoco, model, data, snaps[0])
        renderer.render(data, "front")
        c0 = time.process_time()
        for t in range(steps):
            _pose(mujoco, model, data, snaps[t * len(snaps) // steps])
            rgb.append(renderer.render(data, "front").rgb)
        policy = (time.process_time() - c0) / steps
        c0 = time.process_time()
        for t in range(0, steps, view_every):
            _pose(mujoco, model, data, snaps[t * len(snaps) // steps])
            views.append(renderer.render_views(data, list(VIEWS)))
        seven = (time.process_time() - c0) / len(views)
    env.close()
    meta = DemoMeta(
        suite="ur5e",
        task=task,
        instruction="bench",
        index=0,
        seed=0,
        success=True,
        attempts=1,
        steps=steps,
        cameras=VIEWS,
        resolution=(size, size),
        view_resolution=(size, size),
        view_every=view_every,
        base_seed=0,
        lifd_version="bench",
        schema_version=SCHEMA_VERSION,
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "store"
        with EpisodeStore.create(path, demo_fields("ur5e", size, VIEWS)) as store:
            write_demo(
                store,
                meta,
                {
                    "rgb": np.stack(rgb),
                    "proprio": np.zeros((steps, 13), np.float32),
                    "action": np.zeros((steps, 7), np.float32),
                },
                {
                    "step": np.arange(0, steps, view_every),
                    "views_rgb": np.stack([v.rgb for v in views]),
                    "views_depth": np.stack([v.depth for v in views]).astype(np.float16),
                    "intrinsics": np.stack([v.intrinsics for v in views]).astype(np.float32),
                    "extrinsics": np.stack([world_from_camera(v.extrinsics) for v in views]).astype(
                        np.float32
                    ),
                },
            )
        size_bytes = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return policy, seven, size_bytes / steps


def main() -> None:
    """Runs the comparison and prints the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="OM", help="UR5e family of the scene (default OM)")
    parser.add_argument("--size", type=int, default=224, help="image side in pixels")
    parser.add_argument("--frames", type=int, default=20, help="frames per configuration")
    parser.add_argument("--workers", type=int, default=2, help="processes of the parallel rows")
    parser.add_argument("--view-every", type=int, default=5, help="k of the dataset estimates")
    args = parser.parse_args()

    load = os.getloadavg()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"MUJOCO_GL={os.environ['MUJOCO_GL']}, load average {load[0]:.1f} at start "
        "(shared machine: timings move with the load)"
    )
    print(
        f"scene: UR5e {args.task}, frame = policy view + {len(VIEWS)} views with depth, "
        f"{args.size}x{args.size}, {args.frames} frames per row\n"
    )
    fps: dict[tuple[str, int], float] = {}
    for mode in ("mujoco", "lifd"):
        fps[(mode, args.workers)] = parallel_fps(
            mode, args.task, args.size, args.frames, args.workers
        )
    cpu: dict[str, float] = {}
    for mode in ("mujoco", "lifd"):
        fps[(mode, 1)] = args.frames / render_frames(mode, args.task, args.size, args.frames)
        cpu[mode] = _CPU[mode]
    print(
        f"{'renderer':<34}{'workers':>8}{'frames/s':>10}{'ms/frame':>10}{'vs default':>12}"
        f"{'CPU ms/frame':>14}"
    )
    for mode, label in (("mujoco", "mujoco defaults (MSAA, shadows...)"), ("lifd", "lifd")):
        for w in (1, args.workers):
            f = fps[(mode, w)]
            ratio = f / fps[("mujoco", w)]
            extra = f"{cpu[mode] * 1e3:>14.0f}" if w == 1 else ""
            print(f"{label:<34}{w:>8}{f:>10.2f}{1e3 / f:>10.1f}{ratio:>11.1f}x{extra}")
    print(f"CPU time per frame, mujoco defaults / lifd: {cpu['mujoco'] / cpu['lifd']:.1f}x")
    scale = fps[("lifd", args.workers)] / fps[("lifd", 1)]
    print(f"lifd scaling with {args.workers} workers: {scale:.2f}x\n")

    sim = sim_seconds_per_step(args.task, 30)
    k = args.view_every
    rows = (
        ("smoke", 2, 112, "4 families x 2 demos, 112 px, 7 views every 5th step"),
        ("CI", 10, 112, "4 families x 10 demos, 112 px, 7 views every 5th step"),
        ("paper", 50, 224, "4 families x 50 demos, 224 px, 7 views every 5th step"),
    )
    per_size: dict[int, tuple[float, float, float]] = {}
    for size in sorted({r[2] for r in rows}):
        per_size[size] = policy_and_store(args.task, size, k)
        policy, seven, nbytes = per_size[size]
        print(
            f"{size} px: policy view {policy * 1e3:.1f} CPU ms, 7 views with depth "
            f"{seven * 1e3:.1f} CPU ms, stored {nbytes / 1e3:.0f} kB/step (views every {k}th step)"
        )
    print(f"physics + expert: {sim * 1e3:.1f} CPU ms per control step (no rendering)\n")
    mean_steps = sum(EXPERT_STEPS.values()) / len(EXPERT_STEPS)
    print(
        f"{'dataset':<8}{'demos':>7}{'steps':>9}{'min (1 w)':>11}"
        f"{f'min ({args.workers} w)':>11}{'GB':>8}  what"
    )
    for name, per_family, size, what in rows:
        demos = per_family * len(EXPERT_STEPS)
        steps = demos * mean_steps
        policy, seven, nbytes = per_size[size]
        minutes = steps * (sim + policy + seven / k) / 60
        print(
            f"{name:<8}{demos:>7}{steps:>9.0f}{minutes:>11.1f}{minutes / scale:>11.1f}"
            f"{steps * nbytes / 1e9:>8.2f}  {what}"
        )
    print(
        f"\n(minutes: CPU time per step x steps, i.e. one idle core per worker, the load of this "
        f"machine taken out; {args.workers}-worker minutes divide by the measured wall-time "
        f"scaling {scale:.2f}x; steps: mean expert lengths {EXPERT_STEPS}; load average "
        f"{os.getloadavg()[0]:.1f} at the end)"
    )


if __name__ == "__main__":
    main()
