"""Linear probes of where the task's objects are, along the pipeline (``lifd diagnose probe``).

A policy can only act on what its input carries. This diagnostic asks, for each representation
a trained model computes on a demo store's episodes, how well a linear map recovers each task
object's start position on the table, at chosen episode steps:

- ``lst``: the policy view's LST ``T_t`` (N x d), the encoder's output;
- ``teacher``: ``S*_t`` (M x d), the frozen teacher on the stored training views (only steps
  that carry views);
- ``scene``: ``Ŝ_t`` (M x d), Imagine run from the episode's first step with its memory carried,
  ``J`` Euler steps, guidance ``w``, start noise from a fixed seed (as the policy stage caches it);
- ``focus``: ``vec(Z_t)`` (K·d), slot attention (evaluation mode) on that ``Ŝ_t``: the policy's
  own input besides proprioception and language.

Probe: ridge regression from the features, each standardised with the training folds' mean and
deviation, to the objects' xy; episode-wise k-fold cross-validation (an episode is never in
its own training fold). Score: the mean over held-out episodes and objects of the Euclidean xy
error [cm], with its standard error over episodes, and the mean absolute error along x and
along y (``axis_error_cm`` in the JSON: the UR5e policy camera looks along y, so depth errors
show there). The ``mean`` row predicts the training folds' mean position: a representation at
that level carries nothing usable.

Labels come from the simulator: each episode is reset again from its stored seed and the
family's task bodies (`lifd.envs.ur5e.world.TaskWorld.task_bodies`) are read before the first
step. UR5e stores only.

What it has shown on the demo's runs is in docs/experiments.md.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.errors import ConfigError, InvalidInputError

__all__ = [
    "REPRESENTATIONS",
    "collect_features",
    "object_starts",
    "probe_diagnostic",
    "ridge_cv_errors",
]

REPRESENTATIONS = ("lst", "teacher", "scene", "focus")
"""The representations probed, in pipeline order."""

FloatArray = npt.NDArray[np.float64]


def ridge_cv_errors(
    features: npt.ArrayLike,
    targets: npt.ArrayLike,
    *,
    folds: int = 5,
    alpha: float = 1.0,
    seed: int = 0,
) -> tuple[FloatArray, FloatArray]:
    """Held-out errors of a ridge probe and of the mean predictor, by k-fold cross-validation.

    Each row is one episode; folds split rows. Features are standardised with the training
    fold's statistics (constant columns are left at 0) and the ridge penalty ``alpha`` is per
    training row (``alpha * n`` on the normal equations), solved in the dual when F > n.

    Args:
        features: (E, F) one feature vector per episode.
        targets: (E, C) what to predict (e.g. object xy, flattened).
        folds: k, at least 2 and at most E.
        alpha: ridge penalty, > 0.
        seed: the fold assignment's shuffle.

    Returns:
        ``(probe, mean)``: (E, C) absolute errors of each held-out prediction.

    Raises:
        InvalidInputError: mismatched rows, non-finite values, fewer than two rows, a bad fold
            count or a non-positive ``alpha``.
    """
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise InvalidInputError(
            f"features must be (E, F) and targets (E, C) with the same E, got {x.shape} and "
            f"{y.shape}"
        )
    e = x.shape[0]
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise InvalidInputError("features and targets must be finite")
    count: object = folds
    if isinstance(count, bool) or not isinstance(count, int) or not 2 <= count <= e:
        raise InvalidInputError(f"folds must be an integer in [2, E = {e}], got {folds!r}")
    if not alpha > 0:
        raise InvalidInputError(f"alpha must be > 0, got {alpha!r}")
    order = np.random.default_rng(seed).permutation(e)
    fold_of = np.empty(e, dtype=np.int64)
    fold_of[order] = np.arange(e) % folds
    probe = np.empty_like(y)
    mean = np.empty_like(y)
    for k in range(folds):
        test, train = fold_of == k, fold_of != k
        xm, xs = x[train].mean(0), x[train].std(0)
        xs[xs < 1e-8] = np.inf  # constant column -> 0
        a, b = (x[train] - xm) / xs, (x[test] - xm) / xs
        ym = y[train].mean(0)
        n = a.shape[0]
        lam = alpha * n
        if a.shape[1] > n:  # dual: w = A^T (A A^T + lam I)^-1 y
            w = a.T @ np.linalg.solve(a @ a.T + lam * np.eye(n), y[train] - ym)
        else:
            w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[train] - ym))
        probe[test] = np.abs(b @ w + ym - y[test])
        mean[test] = np.abs(ym - y[test])
    return probe, mean


def object_starts(store: str | os.PathLike[str]) -> tuple[tuple[str, ...], FloatArray]:
    """Each episode's task-object start positions, from the simulator reset at its stored seed.

    Args:
        store: a UR5e demo store of one family.

    Returns:
        ``(names, xy)``: the family's task bodies and (E, K, 2) their world xy [m].

    Raises:
        ConfigError: not a UR5e store, or episodes of several families.
    """
    from lifd.data.schema import DemoReader
    from lifd.envs.suite import ur5e_scene_config
    from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv

    reader = DemoReader(store)
    metas = [reader.meta(i) for i in range(len(reader))]
    if not metas:
        raise ConfigError(f"{os.fspath(store)} holds no episodes")
    suites = sorted({m.suite for m in metas})
    tasks = sorted({m.task for m in metas})
    if suites != ["ur5e"] or len(tasks) != 1:
        raise ConfigError(
            f"probes need UR5e episodes of one task, got suites {suites} and tasks {tasks}"
        )
    scene = str(metas[0].extra.get("scene", "full"))
    env = UR5eTabletopEnv(
        tasks[0], EnvConfig(rgb=False, scene=ur5e_scene_config(scene, (64, 64), (64, 64)))
    )
    try:
        names = env.world.task_bodies
        rows = []
        for m in metas:
            env.reset(seed=m.seed)
            rows.append([env.world.pose(n)[0][:2] for n in names])
    finally:
        env.close()
    return names, np.asarray(rows, dtype=np.float64)


def collect_features(
    model: Any,  # noqa: ANN401 - a lifd.model.LifdModel
    store: str | os.PathLike[str],
    steps: Sequence[int],
    *,
    scene_steps: int = 4,
    cfg_weight: float | None = None,
    seed: int = 0,
) -> dict[str, dict[int, FloatArray]]:
    """Every representation of :data:`REPRESENTATIONS` at the given steps of every episode.

    Args:
        model: a trained `lifd.model.LifdModel` (evaluation mode is set here).
        store: its demo store (the episodes must reach the largest step).
        steps: episode steps to read at.
        scene_steps: J of the Imagine sampler.
        cfg_weight: its guidance weight (None: the config's).
        seed: start-noise seed (one generator over the whole store, as the policy stage's cache).

    Returns:
        ``{representation: {step: (E, F) features}}``; ``teacher`` only at steps that carry
        training views in every episode.

    Raises:
        InvalidInputError: no steps, a negative step or an episode shorter than the last step.
    """
    import torch

    from lifd.data.schema import DemoReader
    from lifd.look.images import images_to_tensor

    wanted = sorted({int(s) for s in steps})
    if not wanted or wanted[0] < 0:
        raise InvalidInputError(f"steps must be non-empty and >= 0, got {list(steps)}")
    reader = DemoReader(store)
    last = wanted[-1]
    size = model.config.encoder.image_size
    w = model.imagine.config.guidance_weight if cfg_weight is None else cfg_weight
    gen = torch.Generator().manual_seed(seed)
    model.eval()
    out: dict[str, dict[int, list[FloatArray]]] = {
        r: {s: [] for s in wanted} for r in REPRESENTATIONS
    }
    with torch.inference_mode():
        for i in range(len(reader)):
            length = int(reader.meta(i).steps)
            if length <= last:
                raise InvalidInputError(f"episode {i} has {length} steps; step {last} was asked")
            rgb = reader.store.read(i, "rgb", 0, last + 1)
            lst = model.lst(images_to_tensor(rgb, size))  # (T, N, d)
            memory = None
            for t in range(last + 1):
                memory, ctx = model.imagine.step(lst[t : t + 1], memory)
                scene = model.imagine.sample(ctx, scene_steps, w, generator=gen)
                if t in out["lst"]:
                    out["lst"][t].append(lst[t].flatten().double().numpy())
                    out["scene"][t].append(scene[0].flatten().double().numpy())
                    focus = model.readout(scene)
                    out["focus"][t].append(focus.features[0].double().numpy())
            have = set(reader.view_steps(i).tolist())
            for t in wanted:
                if t in have:
                    views = reader.views(i, [t])["views_rgb"][0]  # (V, h, w, 3)
                    target = model.teacher_targets(model.lst(images_to_tensor(views, size))[None])[
                        0
                    ]
                    out["teacher"][t].append(target.flatten().double().numpy())
    count = len(reader)
    return {
        r: {t: np.stack(v) for t, v in per.items() if len(v) == count and count}
        for r, per in out.items()
    }


def probe_diagnostic(
    model_dir: str | os.PathLike[str],
    store: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    steps: Sequence[int] = (0, 5, 10),
    folds: int = 5,
    alpha: float = 1.0,
    scene_steps: int = 4,
    seed: int = 0,
) -> Any:  # noqa: ANN401 - a lifd.eval.diagnostics.Diagnostic
    """Probe every representation at ``steps``; write ``probe.{json,md,png}`` into ``out_dir``.

    Args:
        model_dir: the model folder (`lifd.model.LifdModel.save`).
        store: a UR5e demo store of one task, with training views on some of ``steps`` for the
            teacher row (``view_every``).
        out_dir: where the files go.
        steps: episode steps.
        folds: k of the episode-wise cross-validation.
        alpha: ridge penalty per training episode.
        scene_steps: J of the Imagine sampler.
        seed: Imagine's start-noise seed.

    Returns:
        The :class:`lifd.eval.diagnostics.Diagnostic`: one row per representation (and the mean
        predictor), one column per step, "error ± SE" in cm.

    Raises:
        ConfigError: not a UR5e store of one task, or fewer episodes than folds.
    """
    from lifd.eval.diagnostics import Diagnostic, write_diagnostic
    from lifd.eval.plots import curve_plot
    from lifd.policy.checkpoint import load_model

    names, starts = object_starts(store)
    e = starts.shape[0]
    if e < folds:
        raise ConfigError(f"{e} episodes cannot fill {folds} folds; use fewer folds")
    labels = starts.reshape(e, -1) * 100.0  # cm
    feats = collect_features(
        load_model(os.fspath(model_dir)), store, steps, scene_steps=scene_steps, seed=seed
    )
    wanted = sorted({int(s) for s in steps})

    def score(err: FloatArray) -> tuple[float, float]:
        per_episode = np.sqrt((err.reshape(e, len(names), 2) ** 2).sum(-1)).mean(1)  # (E,)
        return float(per_episode.mean()), float(per_episode.std(ddof=1) / np.sqrt(e))

    def per_axis(err: FloatArray) -> list[float]:
        return [float(v) for v in np.abs(err.reshape(e, len(names), 2)).mean((0, 1))]

    table: dict[str, dict[int, tuple[float, float]]] = {}
    axes: dict[str, dict[int, list[float]]] = {}
    for rep in ("mean", *REPRESENTATIONS):
        source = feats["lst"] if rep == "mean" else feats[rep]
        row, row_axes = {}, {}
        for t in wanted:
            if t not in source:
                continue
            probe, mean = ridge_cv_errors(source[t], labels, folds=folds, alpha=alpha, seed=seed)
            err = mean if rep == "mean" else probe
            row[t], row_axes[t] = score(err), per_axis(err)
        table[rep], axes[rep] = row, row_axes

    def cell(rep: str, t: int) -> str:
        if t not in table[rep]:
            return "-"
        (err, se), (ax, ay) = table[rep][t], axes[rep][t]
        return f"{err:.1f} ± {se:.1f} (x {ax:.1f}, y {ay:.1f})"

    header = ["representation", *[f"step {t}" for t in wanted]]
    rows: list[list[object]] = [[rep, *[cell(rep, t) for t in wanted]] for rep in table]
    data = {
        "context": {
            "model": os.fspath(model_dir),
            "store": os.fspath(store),
            "episodes": e,
            "objects": list(names),
            "folds": folds,
            "alpha": alpha,
            "scene_steps": scene_steps,
        },
        "steps": wanted,
        "error_cm": {rep: {str(t): list(v) for t, v in r.items()} for rep, r in table.items()},
        "axis_error_cm": {rep: {str(t): v for t, v in r.items()} for rep, r in axes.items()},
    }
    notes = [
        "Held-out xy error [cm] of a ridge probe of the task objects' start positions "
        f"({', '.join(names)}), mean ± SE over episodes, and in brackets the mean absolute "
        "error along each world axis; `mean` predicts the training folds' mean. A row near "
        "`mean` carries nothing a linear readout can use.",
    ]
    diag = write_diagnostic(Diagnostic("probe", header, rows, data, notes), out_dir)
    left = {
        rep: (
            [r[t][0] if t in r else np.nan for t in wanted],
            [r[t][1] if t in r else np.nan for t in wanted],
        )
        for rep, r in table.items()
    }
    diag.paths.append(
        curve_plot(
            Path(out_dir) / "probe.png",
            wanted,
            left,
            xlabel="episode step",
            left_label="probe xy error [cm]",
            title="Where the objects' positions are carried",
        )
    )
    return diag
