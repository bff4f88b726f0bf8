"""What every trainer takes besides the config: how it runs, and how it reads a demo store.

The config (`lifd.config.LifdConfig`) says what is learned; these say how one call runs it, so
the six trainers (`train_look`, `train_teacher`, `train_imagine`, `train_policy`,
`train_staged`, `train_joint`) share one vocabulary instead of repeating it keyword by keyword.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields

from lifd.errors import ConfigError
from lifd.train.distributed import Dist
from lifd.train.parts import LanguageChoice

__all__ = ["RunOptions", "StoreOptions"]


@dataclass(frozen=True)
class RunOptions:
    """How one trainer call runs.

    Attributes:
        steps: optimiser steps (None: the config's ``train`` setting for the stage).
        batch_size: samples per step and rank (None: the config's ``train.batch_size``).
        resume: continue from the newest checkpoint in the output folder.
        checkpoint_every: steps between checkpoints.
        progress: progress bars.
        where: the process group of a distributed run (None: `init_from_env`).
        stop_after: stop after this many steps, resumably (tests of resume; None: run on).
        evaluate: score the held-out episodes at the end (trainers with a held-out score).
    """

    steps: int | None = None
    batch_size: int | None = None
    resume: bool = True
    checkpoint_every: int = 50
    progress: bool = True
    where: Dist | None = None
    stop_after: int | None = None
    evaluate: bool = True

    def refuse(self, trainer: str, *names: str) -> None:
        """Raise when a field the trainer does not use is set, instead of ignoring it.

        Raises:
            ConfigError: one of ``names`` differs from its default.
        """
        default = RunOptions()
        set_ = [f.name for f in fields(self) if f.name in names]
        bad = [n for n in set_ if getattr(self, n) != getattr(default, n)]
        if bad:
            raise ConfigError(f"{trainer} does not use RunOptions.{', '.join(bad)}; leave unset")


@dataclass(frozen=True)
class StoreOptions:
    """How a trainer on a demo store reads it.

    Attributes:
        window: T, steps per training window (None: the config's ``train.window``).
        held_out: fraction of episodes held out for scoring.
        language: the sentence encoder of ``e_L``.
        cache_dir: where the frozen-feature caches live (None: ``<out_dir>/cache``).
    """

    window: int | None = None
    held_out: float = 0.2
    language: LanguageChoice = "minilm"
    cache_dir: str | os.PathLike[str] | None = None
