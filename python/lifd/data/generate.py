"""Demo generation: scripted-expert episodes of a suite's tasks into one demo store.

:func:`generate` runs ``demos`` expert episodes per task and writes each successful one into the
store at ``out`` in the layout of `lifd.data.schema` (policy view every step, training views
with depth and cameras every ``view_every``-th step). Behaviour:

- **Seeds.** Demo ``i`` of ``task`` starts from ``demo_seed(seed, task, i)`` (a hash, so demos
  differ across tasks and generator seeds); a failed expert episode is retried with the next
  seed (``+1``), up to ``max_attempts`` tries, and the tries are counted in ``meta["attempts"]``.
  A demo depends only on its own seeds, so the store's content is the same for any number of
  workers (episodes are written in the same order too, unless a worker dies).
- **Workers.** ``workers > 1`` runs episodes in spawned processes; each sends its finished
  episodes back to the parent, the only writer of the store. ``workers == 1`` runs in-process.
- **Resume.** Episodes already in the store (matched by ``suite``, ``task`` and ``index``) are
  skipped, after checking that the store was written with the same settings; rerunning an
  interrupted command completes it.
- **Faults.** A killed worker, a full disk or an interrupt raise :class:`GenerationError` (or
  ``KeyboardInterrupt``) after the store has been closed cleanly: every episode committed before
  stays intact, an episode being written is dropped.

Example::

    cfg = GenerateConfig(tasks=("OM", "SA"), demos=20, resolution=(96, 96), workers=2)
    summary = generate(cfg, "runs/demos")
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lifd.data.schema import SCHEMA_VERSION, DemoMeta, demo_fields, parse_resolution, write_demo
from lifd.data.store import EpisodeStore, Field
from lifd.envs.suite import (
    Expert,
    Suite,
    SuiteEntry,
    SuiteEnv,
    check_scene,
    load_suite,
    suite_entry,
)
from lifd.errors import ConfigError, GenerationError, SchemaMismatchError, StoreIOError

__all__ = [
    "EpisodeData",
    "GenerateConfig",
    "GenerateSummary",
    "GenerationError",
    "demo_seed",
    "generate",
    "record_episode",
]


def demo_seed(base_seed: int, task: str, index: int) -> int:
    """The first reset seed of demo ``index`` of ``task``, in [0, 2**31).

    A hash of ``(base_seed, task, index)``: independent of the worker count and of the order in
    which demos run. Retries use the following seeds.
    """
    digest = hashlib.blake2b(f"lifd-demo/{base_seed}/{task}/{index}".encode(), digest_size=4)
    return int.from_bytes(digest.digest(), "little") & 0x7FFF_FFFF


@dataclass(frozen=True)
class GenerateConfig:
    """What :func:`generate` produces.

    Attributes:
        suite: registry name (`lifd.envs.suite.get_suite`).
        tasks: task names (any spelling the suite resolves); empty: every task of the suite.
        demos: successful demos per task.
        resolution: (W, H) of the policy view.
        views: training-view camera names; None: all of the suite's cameras; empty: none.
        view_resolution: (W, H) of the training views (None: ``resolution``).
        view_every: k, training views on steps ``t % k == 0``.
        workers: processes rendering episodes.
        seed: the generator's seed.
        max_attempts: expert episodes tried per demo before giving up on it.
        scene: the suite's scene setting (`lifd.envs.suite.Suite.scenes`; UR5e ``"full"`` or
            ``"plain"``), stored in each episode's metadata as ``scene``.
        action_noise: sigma [m] of Gaussian noise on the x and y of the positions sent to the
            robot while the expert travels (DART, Laskey et al. 2017; see
            :func:`record_episode`); 0 records the expert's own path. Stored in the metadata
            as ``action_noise``. Needs an expert with ``nudge`` (the UR5e experts).
    """

    suite: str = "ur5e"
    tasks: tuple[str, ...] = ()
    demos: int = 10
    resolution: tuple[int, int] = (112, 112)
    views: tuple[str, ...] | None = None
    view_resolution: tuple[int, int] | None = None
    view_every: int = 5
    workers: int = 1
    seed: int = 0
    max_attempts: int = 10
    scene: str = "full"
    action_noise: float = 0.0

    def __post_init__(self) -> None:
        """Checks the numbers and sizes (names are checked against the suite by `generate`)."""
        for name, low in (
            ("demos", 1),
            ("view_every", 1),
            ("workers", 1),
            ("max_attempts", 1),
            ("seed", 0),
        ):
            value: object = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"{name} must be an integer >= {low}, got {value!r}")
        noise: object = self.action_noise
        if isinstance(noise, bool) or not isinstance(noise, int | float) or not 0 <= noise < 0.1:
            raise ConfigError(f"action_noise must be a number of metres in [0, 0.1), got {noise!r}")
        object.__setattr__(self, "resolution", parse_resolution(self.resolution))
        if self.view_resolution is not None:
            object.__setattr__(self, "view_resolution", parse_resolution(self.view_resolution))

    @property
    def views_size(self) -> tuple[int, int]:
        """(W, H) of the training views."""
        return self.view_resolution or self.resolution


@dataclass
class EpisodeData:
    """One recorded expert episode, views kept only on the steps that have them.

    Attributes:
        task: canonical task name.
        index: demo number within the task.
        seed: the reset seed of the recorded episode.
        attempts: episodes tried, this one included.
        success: whether the expert succeeded (the last attempt when none did).
        instruction: the episode's instruction.
        extras: suite metadata (`lifd.envs.suite.Suite.episode_extras`).
        steps: ``rgb`` (T, H, W, 3) u8, ``proprio`` (T, P) f32, ``action`` (T, A) f32.
        views: ``step`` (S,), ``views_rgb`` (S, V, h, w, 3) u8, ``views_depth`` (S, V, h, w)
            f16 [m], ``intrinsics`` (S, V, 3, 3) f32, ``extrinsics`` (S, V, 4, 4) f32
            world-from-camera; None without training views.
    """

    task: str
    index: int
    seed: int
    attempts: int
    success: bool
    instruction: str
    extras: dict[str, Any]
    steps: dict[str, NDArray[Any]]
    views: dict[str, NDArray[Any]] | None


@dataclass
class GenerateSummary:
    """What a :func:`generate` call did.

    Attributes:
        path: the store.
        written: episodes written now.
        skipped: demos already in the store.
        attempts: expert episodes run now (failures included).
        failed: ``(task, index)`` of demos whose expert failed ``max_attempts`` times.
        steps: steps written now.
        seconds: wall time.
    """

    path: str
    written: int = 0
    skipped: int = 0
    attempts: int = 0
    failed: list[tuple[str, int]] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0


def record_episode(
    suite: Suite,
    env: SuiteEnv,
    expert: Expert,
    task: str,
    seed: int,
    views: Sequence[str],
    view_every: int,
    view_size: tuple[int, int],
    action_noise: float = 0.0,
) -> tuple[bool, str, dict[str, Any], dict[str, NDArray[Any]], dict[str, NDArray[Any]] | None]:
    """Runs one expert episode of ``task`` from reset seed ``seed`` and records it.

    Step ``t`` holds the observation at ``t`` (training views rendered from that same state)
    and the action the expert took after seeing it.

    With ``action_noise`` = sigma > 0, on each step where the expert travels
    (``expert.transporting``) the robot is sent the expert's action with N(0, sigma^2) added
    to its x and y, the expert is told (``expert.nudge``) and plans on from there, and the
    expert's own action is what is recorded: the demos then show the way back from states off
    the expert's path, which a cloned policy reaches by drifting. The noise comes from a
    generator seeded by ``seed``, so a demo is reproducible.

    Returns:
        (success, instruction, extras, steps, views) as in :class:`EpisodeData`.

    Raises:
        ConfigError: ``action_noise`` > 0 with an expert that cannot be nudged.
    """
    from lifd.envs.cameras import world_from_camera

    nudge = getattr(expert, "nudge", None)
    if action_noise > 0 and nudge is None:
        raise ConfigError(
            f"action_noise needs an expert that can be nudged; {type(expert).__name__} cannot"
        )
    noise_rng = np.random.default_rng([seed, 0xDA27])

    obs, info = suite.reset(env, seed)
    expert.reset()
    instruction = suite.instruction(task, info)
    extras = suite.episode_extras(env)
    rgb: list[NDArray[np.uint8]] = []
    proprio: list[NDArray[np.float32]] = []
    action: list[NDArray[np.float32]] = []
    vsteps: list[int] = []
    vrgb: list[NDArray[np.uint8]] = []
    vdepth: list[NDArray[np.float16]] = []
    vk: list[NDArray[np.float32]] = []
    ve: list[NDArray[np.float32]] = []
    t = 0
    while True:
        image, prop = suite.observe(env, obs)
        if views and t % view_every == 0:
            frames = env.render_views(list(views), width=view_size[0], height=view_size[1])
            vsteps.append(t)
            vrgb.append(frames.rgb)
            vdepth.append(frames.depth.astype(np.float16))
            vk.append(frames.intrinsics.astype(np.float32))
            ve.append(world_from_camera(frames.extrinsics).astype(np.float32))
        act = np.asarray(expert.act(obs), dtype=np.float32)
        rgb.append(image)
        proprio.append(prop)
        action.append(act)
        sent = act
        if action_noise > 0 and getattr(expert, "transporting", False):
            offset = np.zeros(3)
            offset[:2] = noise_rng.normal(0.0, action_noise, 2)
            assert nudge is not None
            nudge(offset)
            sent = act.copy()
            sent[:3] += offset.astype(np.float32)
        obs, _, terminated, truncated, info = env.step(sent)
        t += 1
        if terminated or truncated:
            break
    steps: dict[str, NDArray[Any]] = {
        "rgb": np.stack(rgb),
        "proprio": np.stack(proprio),
        "action": np.stack(action),
    }
    view_data: dict[str, NDArray[Any]] | None = None
    if views:
        view_data = {
            "step": np.asarray(vsteps, dtype=np.int64),
            "views_rgb": np.stack(vrgb),
            "views_depth": np.stack(vdepth),
            "intrinsics": np.stack(vk),
            "extrinsics": np.stack(ve),
        }
    return suite.success(info), instruction, extras, steps, view_data


# --------------------------------------------------------------------------------------------
# Workers (the parent itself when workers == 1).
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    task: str
    index: int


class _Worker:
    """A suite and one environment per task, living in one process."""

    def __init__(self, entry: SuiteEntry, config: GenerateConfig, views: tuple[str, ...]) -> None:
        self.suite = load_suite(entry)
        self.config = config
        self.views = views
        self.envs: dict[str, tuple[SuiteEnv, Expert]] = {}

    def run(self, job: _Job) -> EpisodeData:
        cfg = self.config
        if job.task not in self.envs:
            env = self.suite.make_env(
                job.task, cfg.resolution, self.views, cfg.views_size, scene=cfg.scene
            )
            self.envs[job.task] = (env, self.suite.make_expert(env))
        env, expert = self.envs[job.task]
        first = demo_seed(cfg.seed, job.task, job.index)
        for attempt in range(cfg.max_attempts):
            seed = (first + attempt) % 2**31
            ok, instruction, extras, steps, views = record_episode(
                self.suite,
                env,
                expert,
                job.task,
                seed,
                self.views,
                cfg.view_every,
                cfg.views_size,
                cfg.action_noise,
            )
            if ok or attempt == cfg.max_attempts - 1:
                return EpisodeData(
                    job.task, job.index, seed, attempt + 1, ok, instruction, extras, steps, views
                )
        raise AssertionError("unreachable")  # pragma: no cover

    def close(self) -> None:
        for env, _ in self.envs.values():
            env.close()
        self.envs.clear()


_WORKER: _Worker | None = None


def _init_worker(entry: SuiteEntry, config: GenerateConfig, views: tuple[str, ...]) -> None:
    global _WORKER
    _WORKER = _Worker(entry, config, views)


def _run_job(job: _Job) -> EpisodeData:
    if _WORKER is None:  # pragma: no cover (the initializer always runs first)
        raise GenerationError("worker used before its initializer ran")
    return _WORKER.run(job)


# --------------------------------------------------------------------------------------------
# The parent: validation, resume, the single writer.
# --------------------------------------------------------------------------------------------


def _resolve(config: GenerateConfig) -> tuple[SuiteEntry, Suite, tuple[str, ...], tuple[str, ...]]:
    entry = suite_entry(config.suite)
    suite = load_suite(entry)
    check_scene(suite, config.scene)
    names = config.tasks or suite.tasks()
    tasks = tuple(suite.resolve_task(t) for t in names)
    if len(set(tasks)) != len(tasks):
        raise ConfigError(f"tasks repeat: {list(names)} resolve to {list(tasks)}")
    views = suite.cameras if config.views is None else tuple(config.views)
    unknown = [v for v in views if v not in suite.cameras]
    if unknown:
        raise ConfigError(
            f"unknown views {unknown} for suite {suite.name!r}; it has {list(suite.cameras)}"
        )
    if len(set(views)) != len(views):
        raise ConfigError(f"views repeat: {list(views)}")
    return entry, suite, tasks, views


def _open_store(out: Path, fields: list[Field]) -> EpisodeStore:
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        for parent in out.parents:  # the nearest existing ancestor must be a folder
            if parent.exists():
                if not parent.is_dir():
                    raise ConfigError(f"--out {str(out)!r}: {str(parent)!r} is not a folder")
                break
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {str(out)!r} cannot be created: {exc}") from exc
        return EpisodeStore.create(out, fields)
    try:
        return EpisodeStore.open(out, writable=True, fields=fields)
    except SchemaMismatchError as exc:
        raise ConfigError(
            f"{out} holds demos with other fields (resolution, views or suite differ); "
            f"choose another --out or the same settings: {exc}"
        ) from exc


def _done_jobs(
    store: EpisodeStore, config: GenerateConfig, suite: Suite, views: tuple[str, ...]
) -> set[tuple[str, int]]:
    """(task, index) already stored; raises if the store was made with other settings."""
    done: set[tuple[str, int]] = set()
    for i in range(len(store)):
        meta = DemoMeta.from_dict(store.meta(i))
        if meta.suite != suite.name:
            continue
        scene = str(meta.extra.get("scene", "full"))
        noise = float(meta.extra.get("action_noise", 0.0))
        stored = (meta.base_seed, meta.view_every, meta.cameras, scene, noise)
        wanted = (config.seed, config.view_every, views, config.scene, config.action_noise)
        if stored != wanted:
            raise ConfigError(
                f"{store.path} was generated with --seed {meta.base_seed} --view-every "
                f"{meta.view_every} --views {','.join(meta.cameras)} --scene {scene} "
                f"--action-noise {noise}, not --seed {config.seed} --view-every "
                f"{config.view_every} --views {','.join(views)} --scene {config.scene} "
                f"--action-noise {config.action_noise}; resume with the same settings or "
                "choose another --out"
            )
        done.add((meta.task, meta.index))
    return done


def _write(
    store: EpisodeStore,
    data: EpisodeData,
    config: GenerateConfig,
    suite: Suite,
    views: Sequence[str],
) -> int:
    from lifd import __version__

    meta = DemoMeta(
        suite=suite.name,
        task=data.task,
        instruction=data.instruction,
        index=data.index,
        seed=data.seed,
        success=data.success,
        attempts=data.attempts,
        steps=int(data.steps["rgb"].shape[0]),
        cameras=tuple(views),
        resolution=config.resolution,
        view_resolution=config.views_size,
        view_every=config.view_every,
        base_seed=config.seed,
        lifd_version=__version__,
        schema_version=SCHEMA_VERSION,
        extra={**data.extras, "scene": config.scene, "action_noise": float(config.action_noise)},
    )
    try:
        return write_demo(store, meta, data.steps, data.views)
    except (StoreIOError, OSError) as exc:
        raise GenerationError(
            f"cannot write {data.task} demo {data.index} to {store.path} ({exc}; is the disk "
            f"full?); the {len(store)} episodes committed before are intact: free space and "
            "run the same command again to resume"
        ) from exc


def generate(
    config: GenerateConfig, out: str | os.PathLike[str], *, progress: bool = True
) -> GenerateSummary:
    """Generates the demos of ``config`` into the store at ``out`` (created or resumed).

    Args:
        config: what to generate.
        out: the store's directory (absent, empty, or a demo store made with the same settings).
        progress: show a tqdm progress bar on stderr.

    Returns:
        What was done. Demos whose expert failed ``max_attempts`` times are not stored; they are
        listed in ``failed``.

    Raises:
        ConfigError: an unknown suite, task or view, or a store made with other settings.
        GenerationError: a worker died or the store could not be written; the episodes
            committed before are intact and rerunning resumes.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    entry, suite, tasks, views = _resolve(config)
    fields = demo_fields(
        suite.name,
        config.resolution,
        views,
        view_resolution=config.views_size,
        proprio_dim=suite.proprio_dim,
        action_dim=suite.action_dim,
    )
    path = Path(out)
    summary = GenerateSummary(path=os.fspath(path))
    with _open_store(path, fields) as store:
        done = _done_jobs(store, config, suite, views)
        jobs = [_Job(t, i) for i in range(config.demos) for t in tasks if (t, i) not in done]
        summary.skipped = config.demos * len(tasks) - len(jobs)
        bar = tqdm(total=len(jobs), unit="demo", disable=not progress, desc="demos")

        def record(data: EpisodeData) -> None:
            summary.attempts += data.attempts
            if data.success:
                _write(store, data, config, suite, views)
                summary.written += 1
                summary.steps += int(data.steps["rgb"].shape[0])
            else:
                summary.failed.append((data.task, data.index))
            bar.set_postfix(attempts=summary.attempts, failed=len(summary.failed), refresh=False)
            bar.update(1)

        try:
            if config.workers == 1 or len(jobs) <= 1:
                _run_here(entry, config, views, jobs, record)
            else:
                _run_pool(entry, config, views, jobs, record, store)
        finally:
            bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


def _run_here(
    entry: SuiteEntry,
    config: GenerateConfig,
    views: tuple[str, ...],
    jobs: list[_Job],
    record: Callable[[EpisodeData], None],
) -> None:
    worker = _Worker(entry, config, views)
    try:
        for job in jobs:
            record(worker.run(job))
    finally:
        worker.close()


def _run_pool(
    entry: SuiteEntry,
    config: GenerateConfig,
    views: tuple[str, ...],
    jobs: list[_Job],
    record: Callable[[EpisodeData], None],
    store: EpisodeStore,
) -> None:
    """Runs jobs in spawned workers, writing results in job order (a window of 2 per worker)."""
    todo = deque(jobs)
    pending: deque[tuple[_Job, Future[EpisodeData]]] = deque()
    pool = ProcessPoolExecutor(
        max_workers=config.workers,
        mp_context=get_context("spawn"),
        initializer=_init_worker,
        initargs=(entry, config, views),
    )
    try:
        while todo or pending:
            while todo and len(pending) < 2 * config.workers:
                pending.append((todo[0], pool.submit(_run_job, todo[0])))
                todo.popleft()
            record(pending[0][1].result())
            pending.popleft()
    except BrokenProcessPool as exc:
        # Keep what the workers finished before the pool broke (the pool refuses new jobs and
        # fails the unfinished ones), then stop.
        lost = [job for job, fut in pending if not fut.done() or fut.exception() is not None]
        for _, fut in pending:
            if fut.done() and fut.exception() is None:
                record(fut.result())
        where = f" while generating {lost[0].task} demo {lost[0].index}" if lost else ""
        raise GenerationError(
            f"a worker process died (killed or out of memory){where}; the {len(store)} episodes "
            "committed are intact: run the same command again to resume"
        ) from exc
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
