"""What a model was trained with, as its folder records it, and the defaults it gives.

A trainer that exports a model folder (`lifd.train.parts.export_model`, `lifd demo`) writes a
``trained_with`` object into its record (``lifd_checkpoint.json``): the J Euler steps and the
CFG weight w of the scenes its policy trained on, and the demo store's suite, scene variation,
DART noise and image sizes. Whatever acts with the model (`lifd.policy.agent.LifdPolicy`,
``lifd eval``, ``lifd diagnose``, ``lifd deploy``) takes these as its defaults, so that a policy
acts with what it was trained with unless told otherwise. A folder written before the record
had the object gives None here, and the callers keep their earlier defaults (the config's
``imagine.euler_steps`` and w, the scene ``full``, the encoder's input size) and say so.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

__all__ = ["TRAINED_WITH_KEY", "TrainedWith", "read_trained_with"]

TRAINED_WITH_KEY = "trained_with"
"""The record's key of the :class:`TrainedWith` object."""


@dataclass(frozen=True)
class TrainedWith:
    """The settings a model's policy was trained with.

    Attributes:
        scene_steps: J, Euler steps of the scenes the policy trained on.
        cfg_weight: w, the guidance weight those scenes were sampled with.
        schedule: ``staged`` or ``joint`` (how the parts were trained; informational).
        suite: the demo store's suite (None: not recorded in the store).
        scene: the demos' nuisance variation (``plain`` / ``full``; None: not recorded).
        resolution: (W, H) of the demos' policy images (None: not recorded).
        view_resolution: (W, H) of the demos' training views (None: not recorded).
        action_noise: sigma [m] of the DART noise the demos were recorded with (None: not
            recorded).
    """

    scene_steps: int
    cfg_weight: float
    schedule: str = "staged"
    suite: str | None = None
    scene: str | None = None
    resolution: tuple[int, int] | None = None
    view_resolution: tuple[int, int] | None = None
    action_noise: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON object stored in the record."""
        out = asdict(self)
        for key in ("resolution", "view_resolution"):
            if out[key] is not None:
                out[key] = list(out[key])
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainedWith:
        """Parse a record's object (unknown keys are ignored, missing optional ones are None).

        Raises:
            KeyError: ``scene_steps`` or ``cfg_weight`` is missing.
        """

        def size(value: object) -> tuple[int, int] | None:
            if not isinstance(value, (list, tuple)) or len(value) != 2:
                return None
            return int(value[0]), int(value[1])

        noise = data.get("action_noise")
        return cls(
            scene_steps=int(data["scene_steps"]),
            cfg_weight=float(data["cfg_weight"]),
            schedule=str(data.get("schedule", "staged")),
            suite=None if data.get("suite") is None else str(data["suite"]),
            scene=None if data.get("scene") is None else str(data["scene"]),
            resolution=size(data.get("resolution")),
            view_resolution=size(data.get("view_resolution")),
            action_noise=None if noise is None else float(noise),
        )


def read_trained_with(path: str | os.PathLike[str]) -> TrainedWith | None:
    """The :class:`TrainedWith` of a model folder's record; None for a folder without one.

    Args:
        path: the model folder (or its ``lifd_checkpoint.json``).

    Returns:
        The settings, or None when the record has no (readable) ``trained_with`` object, as
        in folders written before it existed, or when there is no record at all.
    """
    from lifd.model import CHECKPOINT_RECORD

    file = Path(path)
    if file.is_dir():
        file = file / CHECKPOINT_RECORD
    try:
        record = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    data = record.get(TRAINED_WITH_KEY) if isinstance(record, dict) else None
    if not isinstance(data, dict):
        return None
    try:
        return TrainedWith.from_dict(data)
    except (KeyError, TypeError, ValueError):
        return None
