"""Module fixtures shared by the stage-trainer tests (one thread, the small config, a store).

Also :func:`run_kwargs`, the keyword arguments of a short, quiet stage run.

A test module takes them with ``one_thread, cfg, store, cache = stage_fixtures("imagine")``:
pytest finds fixtures by their module-level names.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest
import torch

from lifd.config import LifdConfig, apply_overrides, preset
from lifd.train.fixture import SMALL_OVERRIDES, synthetic_demo_store
from lifd.train.options import RunOptions, StoreOptions


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """One intra-op thread: on the shared 2-core machine more threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def cfg() -> LifdConfig:
    """The tiny preset with the small-test overrides."""
    return apply_overrides(preset("tiny"), list(SMALL_OVERRIDES))


def stage_fixtures(name: str) -> tuple[Callable[..., Any], ...]:
    """``(one_thread, cfg, store, cache)``: a 4-episode, 6-step demo store and a cache folder
    under temporary folders named after ``name``."""

    @pytest.fixture(scope="module")
    def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
        return synthetic_demo_store(tmp_path_factory.mktemp(name) / "demos", episodes=4, steps=6)

    @pytest.fixture(scope="module")
    def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
        return tmp_path_factory.mktemp(f"{name}-cache")

    return one_thread, cfg, store, cache


def split_options(**flat: Any) -> dict[str, Any]:
    """Trainer keywords from one flat set: `RunOptions` and `StoreOptions` fields grouped into
    ``options`` / ``demos``, the rest (paths, pools, ``views``, ...) passed on as they are."""
    run = {f.name for f in fields(RunOptions)}
    store = {f.name for f in fields(StoreOptions)}
    out = {k: v for k, v in flat.items() if k not in run | store}
    out["options"] = RunOptions(**{k: v for k, v in flat.items() if k in run})
    if store & flat.keys():
        out["demos"] = StoreOptions(**{k: v for k, v in flat.items() if k in store})
    return out


def run_kwargs(cache: Path, **changes: Any) -> dict[str, Any]:
    """Keywords of a short, quiet stage run on the hashed language encoder, with ``changes``."""
    kw: dict[str, Any] = {
        "cache_dir": cache,
        "steps": 4,
        "batch_size": 2,
        "window": 3,
        "language": "hashed",
        "progress": False,
    }
    return split_options(**(kw | changes))
