"""Every deployed episode into an episode store, committed per episode.

The store has the demo store's policy fields (`lifd.data.schema.demo_fields` with no training
views: ``rgb`` (H, W, 3) u8 LZ4, ``proprio`` (13,) f32, ``action`` (7,) f32), so a deployed
episode can be read like a demo, plus the timing of each step (all float64 seconds):

* ``capture_time``: host time the image was taken (``time.monotonic()``);
* ``controller_time``: the robot state's controller clock (RTDE ``timestamp``);
* ``send_time``: host time the step's waypoints went to the control loop;
* ``target_time``: host time the step's first waypoint is due (NaN when none was sent).

An episode becomes visible when `DeployRecorder.end` returns, so a process killed mid-run
loses at most the episode it had open. An episode cut short by an error is committed as well
(``meta["outcome"] == "error"`` with ``meta["error"]``) when it holds at least one step.
An existing store at ``path`` with the same fields is appended to.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.data.store import EpisodeStore, Field

__all__ = ["TIMING_FIELDS", "DeployRecorder", "deploy_fields"]

TIMING_FIELDS = ("capture_time", "controller_time", "send_time", "target_time")
"""The per-step timing fields, float64 seconds (see the module docstring)."""


def deploy_fields(
    resolution: tuple[int, int], proprio_dim: int = 13, action_dim: int = 7
) -> list[Field]:
    """The store's fields for images of ``resolution`` = (W, H)."""
    from lifd.data.schema import demo_fields

    fields = demo_fields("ur5e", resolution, [], proprio_dim=proprio_dim, action_dim=action_dim)
    fields += [Field(name, "f64", (), allow_nan=(name == "target_time")) for name in TIMING_FIELDS]
    return fields


class DeployRecorder:
    """Records steps of the current episode and commits them at its end.

    Args:
        path: the store's directory (created, or appended to when it holds a store).
        resolution: (W, H) of the recorded images.

    Raises:
        SchemaMismatchError: an existing store with other fields.
        StoreStateError: another process is writing it.
    """

    def __init__(self, path: str | os.PathLike[str], resolution: tuple[int, int]) -> None:
        self.path = Path(path)
        fields = deploy_fields(resolution)
        if self.path.is_dir() and any(self.path.iterdir()):
            self.store = EpisodeStore.open(self.path, writable=True, fields=fields)
        else:
            self.store = EpisodeStore.create(self.path, fields)
        self._steps: dict[str, list[Any]] = {}
        self._meta: dict[str, Any] | None = None

    @property
    def episodes(self) -> int:
        """Episodes committed in the store."""
        return len(self.store)

    @property
    def open_steps(self) -> int:
        """Steps recorded in the open episode."""
        return len(self._steps.get("action", []))

    def begin(self, meta: dict[str, Any]) -> None:
        """Open an episode with its metadata (JSON values)."""
        self._meta = dict(meta)
        self._steps = {"rgb": [], "proprio": [], "action": [], **{k: [] for k in TIMING_FIELDS}}

    def add(
        self,
        rgb: npt.NDArray[np.uint8],
        proprio: npt.ArrayLike,
        action: npt.ArrayLike,
        timing: dict[str, float],
    ) -> None:
        """Record one step (validated when the episode is committed).

        Args:
            rgb: (H, W, 3) uint8 image the policy saw.
            proprio: (13,) its proprioception.
            action: (7,) the first action of the step (what was meant for the next period).
            timing: the four `TIMING_FIELDS` [s].
        """
        if self._meta is None:
            raise RuntimeError("begin() an episode first")
        self._steps["rgb"].append(np.asarray(rgb, dtype=np.uint8))
        self._steps["proprio"].append(np.asarray(proprio, dtype=np.float32))
        self._steps["action"].append(np.asarray(action, dtype=np.float32))
        for k in TIMING_FIELDS:
            self._steps[k].append(float(timing[k]))

    def end(self, **meta: Any) -> int | None:  # noqa: ANN401 - metadata values are any JSON
        """Commit the open episode with extra metadata (``steps`` is added).

        Returns:
            The episode's index, or None when it had no step (nothing is written).
        """
        if self._meta is None:
            return None
        full = {**self._meta, **meta, "steps": self.open_steps}
        steps = self._steps
        self._meta, self._steps = None, {}
        if not steps["action"]:
            return None
        self.store.begin_episode(full)
        self.store.extend(
            {k: np.stack(v) if k == "rgb" else np.asarray(v) for k, v in steps.items()}
        )
        return self.store.end_episode()

    def close(self) -> None:
        """Close the store (an open episode is dropped: call `end` first)."""
        self._meta, self._steps = None, {}
        self.store.close()
