"""Many rollouts: matched episodes for every method, in parallel processes, recorded.

:func:`evaluate` runs every (method, perturbation, episode) triple. Episodes come from
`lifd.eval.seeds.episode_plan`, so every method and every perturbation meets the same episodes
(the matched control arm). With ``workers > 1`` the rollouts run in that many spawned worker
processes (MuJoCo, EGL and torch are not fork-safe); each worker builds an environment per task
and a policy per (method, task) once and reuses them. Results come back in the order of the
jobs whatever order they finish in. Recording writes each finished rollout into an episode
store (the demo store's fields, `lifd.data.schema.demo_fields`, without training views) as it
arrives, so an error later in the run loses nothing already recorded. Videos are written by
the worker that ran the episode.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import multiprocessing
import os
import sys
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from lifd import __version__, sci
from lifd.errors import ConfigError
from lifd.eval.envs import EvalEnv
from lifd.eval.policies import PolicyFactory
from lifd.eval.rollout import Perturbation, RolloutResult, TeacherFn, run_rollout
from lifd.eval.seeds import EpisodeKey, episode_plan
from lifd.eval.video import write_video
from lifd.policy.protocol import Policy

__all__ = ["EnvFactory", "Job", "RecordOptions", "evaluate", "run_job"]


class EnvFactory(Protocol):
    """Builds an environment per task (`lifd.eval.envs.EnvSpec` is one; picklable for workers)."""

    def make(self, task: str) -> EvalEnv:
        """A fresh environment for ``task``."""
        ...


@dataclass(frozen=True)
class RecordOptions:
    """What to record.

    Attributes:
        store: episode-store folder for every rollout (None: no store).
        video_dir: folder for MP4 videos (None: no videos).
        videos: per (method, perturbation, task), videos of rollouts ``0 .. videos-1`` of seed 0.
        fps: video frame rate.
        suite: the suite name written into the store's metadata.
    """

    store: str | None = None
    video_dir: str | None = None
    videos: int = 0
    fps: float = 10.0
    suite: str = "ur5e"


@dataclass(frozen=True)
class Job:
    """One rollout to run (picklable).

    Attributes:
        env: the environment factory.
        policy: the policy factory.
        method: the method's label.
        key: the episode.
        perturbation: interventions.
        teacher: the frozen teacher (None: no SCI).
        keep: keep the arrays in the returned result (for the store).
        video: write the episode's video to this path.
        fps: the video's frame rate.
        warmup: the SCI warm-up W.
    """

    env: EnvFactory
    policy: PolicyFactory
    method: str
    key: EpisodeKey
    perturbation: Perturbation
    teacher: TeacherFn | None = None
    keep: bool = False
    video: str | None = None
    fps: float = 10.0
    warmup: int = sci.DEFAULT_WARMUP


class _Cache:
    """Environments per (factory, task) and policies per (env, policy factory, task)."""

    def __init__(self) -> None:
        self.envs: dict[Hashable, EvalEnv] = {}
        self.policies: dict[Hashable, Policy] = {}

    @staticmethod
    def _key(*parts: object) -> tuple[object, ...]:
        try:
            hash(parts)
        except TypeError:
            raise ConfigError(
                "environment and policy factories must be hashable (a class, a function or a "
                f"frozen dataclass) so that workers can reuse them; got {parts[:-1]!r}"
            ) from None
        return parts

    def get(self, job: Job) -> tuple[EvalEnv, Policy]:
        task = job.key.task
        ekey = self._key(job.env, task)
        if ekey not in self.envs:
            self.envs[ekey] = job.env.make(task)
        env = self.envs[ekey]
        pkey = self._key(job.env, job.policy, task)
        if pkey not in self.policies:
            self.policies[pkey] = job.policy(env)
        return env, self.policies[pkey]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.policies.clear()


_WORKER_CACHE = _Cache()


def run_job(job: Job, cache: _Cache | None = None) -> RolloutResult:
    """Run one job in this process.

    Args:
        job: the rollout.
        cache: environments and policies to reuse (default: this worker process's own).
    """
    env, policy = (cache or _WORKER_CACHE).get(job)
    result = run_rollout(
        env,
        policy,
        job.key,
        method=job.method,
        perturbation=job.perturbation,
        teacher=job.teacher,
        keep=job.keep or job.video is not None,
        warmup=job.warmup,
    )
    if job.video is not None and result.frames is not None:
        write_video(job.video, result.frames, job.fps)
        result.extra["video"] = job.video
    if not job.keep:
        result.frames = result.proprio = result.actions = None
    return result


def _init_worker(threads: int) -> None:
    atexit.register(_WORKER_CACHE.close)  # free renderers before interpreter teardown
    os.environ.setdefault("MUJOCO_GL", "egl")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    torch = sys.modules.get("torch")  # imported while preparing the worker: set it directly
    if torch is not None:
        torch.set_num_threads(threads)


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in text).strip("-") or "none"


def _jobs(
    env: EnvFactory,
    methods: Mapping[str, PolicyFactory],
    episodes: Sequence[EpisodeKey],
    perturbations: Sequence[Perturbation],
    teacher: TeacherFn | None,
    record: RecordOptions,
    warmup: int,
) -> list[Job]:
    jobs = []
    for method, factory in methods.items():
        for pert in perturbations:
            for key in episodes:
                video = None
                if (
                    record.video_dir is not None
                    and key.seed_index == 0
                    and key.rollout < record.videos
                ):
                    name = f"{_slug(method)}_{_slug(pert.label)}_{key.name}.mp4"
                    video = str(Path(record.video_dir) / name)
                jobs.append(
                    Job(
                        env=env,
                        policy=factory,
                        method=method,
                        key=key,
                        perturbation=pert,
                        teacher=teacher,
                        keep=record.store is not None,
                        video=video,
                        fps=record.fps,
                        warmup=warmup,
                    )
                )
    return jobs


class _StoreWriter:
    """Writes finished rollouts into an episode store, opened at the first one."""

    def __init__(self, path: str, suite: str) -> None:
        self.path = path
        self.suite = suite
        self.store: Any = None

    def write(self, r: RolloutResult) -> None:
        from lifd.data.schema import SCHEMA_VERSION, demo_fields
        from lifd.data.store import EpisodeStore

        if r.frames is None or r.proprio is None or r.actions is None:
            return
        h, w = int(r.frames.shape[1]), int(r.frames.shape[2])
        if self.store is None:
            fields = demo_fields(
                self.suite,
                (w, h),
                [],
                proprio_dim=int(r.proprio.shape[1]),
                action_dim=int(r.actions.shape[1]),
            )
            self.store = EpisodeStore.create(self.path, fields)
        meta = {
            "suite": self.suite,
            "task": r.key.task,
            "instruction": r.instruction,
            "index": r.key.rollout,
            "seed": r.key.seed,
            "success": r.success,
            "attempts": 1,
            "steps": r.steps,
            "cameras": [],
            "resolution": [w, h],
            "view_resolution": [w, h],
            "view_every": 0,
            "base_seed": r.key.seed_index,
            "lifd_version": __version__,
            "schema_version": SCHEMA_VERSION,
            "kind": "rollout",
            "method": r.method,
            "perturbation": r.perturbation.to_json(),
            "first_success": r.first_success,
            "sci": r.sci,
        }
        self.store.begin_episode(meta)
        self.store.extend({"rgb": r.frames, "proprio": r.proprio, "action": r.actions})
        self.store.end_episode()

    def close(self) -> None:
        if self.store is not None:
            self.store.close()


def evaluate(
    methods: Mapping[str, PolicyFactory],
    tasks: Sequence[str],
    *,
    env: EnvFactory,
    seeds: int = 3,
    rollouts: int = 5,
    perturbations: Sequence[Perturbation] = (Perturbation(),),
    teacher: TeacherFn | None = None,
    workers: int = 1,
    record: RecordOptions | None = None,
    warmup: int = sci.DEFAULT_WARMUP,
    progress: bool = True,
) -> list[RolloutResult]:
    """Run every method under every perturbation on the same episodes.

    Args:
        methods: ``{label: policy factory}`` (picklable when ``workers > 1``).
        tasks: task names.
        env: the environment factory.
        seeds: base seeds S.
        rollouts: rollouts N per task and seed.
        perturbations: the interventions to run each method under.
        teacher: the frozen teacher for the SCI (None: no SCI).
        workers: processes (1: run here, in this process).
        record: store / video options (None: record nothing).
        warmup: the SCI warm-up W.
        progress: show a tqdm bar on stderr.

    Returns:
        One :class:`RolloutResult` per job, ordered by method, perturbation, task, seed,
        rollout (arrays dropped unless a store was asked for).

    Raises:
        ConfigError: no method, no perturbation or fewer than one worker.
    """
    if not methods:
        raise ConfigError("evaluate needs at least one method")
    if not perturbations:
        raise ConfigError("evaluate needs at least one perturbation (Perturbation() for none)")
    count: object = workers
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    rec = record or RecordOptions()
    episodes = episode_plan(list(tasks), seeds, rollouts)
    jobs = _jobs(env, methods, episodes, perturbations, teacher, rec, warmup)
    writer = _StoreWriter(rec.store, rec.suite) if rec.store is not None else None
    results: list[RolloutResult | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="rollouts", unit="ep", disable=not progress)
    local = _Cache()
    try:
        if workers == 1:
            for i, job in enumerate(jobs):
                results[i] = _finish(run_job(job, local), writer, bar)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            ctx = multiprocessing.get_context("spawn")
            with cf.ProcessPoolExecutor(
                max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(threads,)
            ) as pool:
                futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
                try:
                    for fut in cf.as_completed(futures):
                        results[futures[fut]] = _finish(fut.result(), writer, bar)
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        local.close()
        bar.close()
        if writer is not None:
            writer.close()
    return [r for r in results if r is not None]


def _finish(r: RolloutResult, writer: _StoreWriter | None, bar: Any) -> RolloutResult:  # noqa: ANN401
    if writer is not None:
        writer.write(r)
        r.frames = r.proprio = r.actions = None
    bar.update(1)
    bar.set_postfix_str(f"{r.method} {r.key.name} {'ok' if r.success else 'fail'}")
    return r
