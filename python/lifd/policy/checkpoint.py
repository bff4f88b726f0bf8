"""Trained checkpoints as evaluation policies and as the frozen SCI teacher.

A checkpoint is a model folder written by `lifd.model.LifdModel.save` (weights, config,
record). :func:`load_policy` wraps it in `lifd.policy.agent.LifdPolicy`; :class:`CheckpointTeacher`
turns unmasked training views into ``S*_t`` with the same model's frozen encoder and EMA
teacher (``S*_t = A_phi(E(view_1), ..., E(view_V))``, each view encoded on its own, docs/design.md
§2). Models are loaded once per process and path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from lifd.errors import CheckpointError, ConfigError, ShapeError

if TYPE_CHECKING:
    from lifd.do.language import LanguageEncoder
    from lifd.model import LifdModel
    from lifd.policy.agent import LifdPolicy

__all__ = ["CheckpointTeacher", "checkpoint_image_size", "load_model", "load_policy"]


def _folder(path: str | os.PathLike[str]) -> Path:
    from lifd.model import CHECKPOINT_RECORD

    folder = Path(path)
    if not folder.is_dir():
        raise ConfigError(f"no checkpoint folder at {os.fspath(path)!r}")
    if not (folder / CHECKPOINT_RECORD).is_file():
        raise CheckpointError(
            f"{os.fspath(path)!r} is not a LIFD model folder (no {CHECKPOINT_RECORD}); give "
            "the folder LifdModel.save wrote"
        )
    return folder.resolve()


@lru_cache(maxsize=8)
def _cached_model(folder: str, device: str) -> LifdModel:
    from lifd.model import LifdModel

    return LifdModel.load(folder, map_location=device)


def load_model(path: str | os.PathLike[str], device: str = "cpu") -> LifdModel:
    """The model of a checkpoint folder, loaded once per process (eval mode).

    Raises:
        ConfigError: no such folder.
        CheckpointError: not a model folder, another format or preset, bad weights.
    """
    return _cached_model(str(_folder(path)), device)


def checkpoint_image_size(path: str | os.PathLike[str]) -> int:
    """The encoder's input side [px] of a checkpoint (its config), without loading weights."""
    from lifd.config import load as load_config
    from lifd.model import CONFIG_FILE

    try:
        return int(load_config(_folder(path) / CONFIG_FILE).encoder.image_size)
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {os.fspath(path)!r}: bad {CONFIG_FILE}: {exc}") from exc


def load_policy(
    path: str | os.PathLike[str],
    *,
    steps: int | None = None,
    cfg_weight: float | None = None,
    device: str = "cpu",
    language: LanguageEncoder | None = None,
) -> LifdPolicy:
    """A `lifd.policy.agent.LifdPolicy` over a checkpoint (its noise seeded, re-seeded per reset).

    Args:
        path: the model folder.
        steps: J (None: the J it was trained with, or the config's for an older folder).
        cfg_weight: w (None: the w it was trained with, or the config's for an older folder;
            0 acts without guidance, the paper's "without CFG" on the full model's weights).
        device: the torch device.
        language: the instruction encoder (None: the configured one, built on first use).

    Raises:
        ConfigError: no such folder.
        CheckpointError: not a usable model folder.
    """
    from lifd.policy.agent import LifdPolicy

    model = load_model(path, device)
    return LifdPolicy(
        model, steps=steps, cfg_weight=cfg_weight, device=device, seed=0, language=language
    )


@dataclass(frozen=True)
class CheckpointTeacher:
    """The frozen teacher of a checkpoint as a `lifd.eval.rollout.TeacherFn` (picklable).

    Attributes:
        path: the model folder.
        device: the torch device.
    """

    path: str
    device: str = "cpu"

    def __call__(self, views: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        """``S*_t`` of one step.

        Args:
            views: (V, h, w, 3) uint8 unmasked training views, the anchor first; resized to the
                encoder's input.

        Returns:
            (M, d) float32.

        Raises:
            ShapeError: views that are not (V, h, w, 3).
        """
        import torch

        from lifd.look.images import images_to_tensor

        arr = np.asarray(views)
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise ShapeError(
                f"teacher views must be (V, h, w, 3) uint8, got {arr.shape} {arr.dtype}"
            )
        model = load_model(self.path, self.device)
        size = model.config.encoder.image_size
        with torch.inference_mode():
            x = images_to_tensor(arr, size, device=self.device, name="teacher views")
            lst = model.lst(x)  # (V, N, d)
            targets = model.teacher_targets(lst[None])[0]  # (M, d)
        out: npt.NDArray[np.float32] = targets.float().cpu().numpy()
        return out
