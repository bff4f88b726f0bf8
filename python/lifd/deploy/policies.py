"""The policies ``lifd deploy`` can run, built from ``--policy``.

Every policy follows `lifd.policy.protocol.Policy`; the baselines are those of
`lifd.policy.baselines`. The observation is ``{"rgb": (H, W, 3) u8, "proprio": (13,) f32,
"instruction": str}`` plus, from the simulator only, ``"scene"``: the camera header with the
world's state. The action is the UR5e's ``(7,)`` absolute TCP target ``[x, y, z, rx, ry, rz,
gripper]`` (base frame, metres, rotation vector, opening in [0, 1]) or a ``(K, 7)`` chunk.

* a checkpoint folder: `lifd.policy.checkpoint.load_policy`, after `check_checkpoint` read its
  record (format version, preset when ``--preset`` is given, a UR5e's action and proprio
  widths), so a wrong checkpoint fails before anything connects;
* ``hold``: stay at the first observation's pose and opening (``proprio[6:13]``; a safe smoke
  test on a real arm);
* ``expert``: the scripted expert of `lifd.envs.ur5e.experts`, on a local mirror of the
  simulator's world (`MirrorExpert`): it reads privileged state, so it runs against
  ``sim://`` only;
* ``random``: uniform actions in the environment's bounds, against ``sim://`` only.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lifd.errors import CheckpointError, ConfigError
from lifd.policy.baselines import HoldPolicy, RandomPolicy
from lifd.policy.protocol import Policy

__all__ = ["SIM_ONLY", "MirrorExpert", "build_policy", "check_checkpoint", "checkpoint_settings"]

Action = npt.NDArray[np.float32]
UR5E_ACTION_DIM = 7
UR5E_PROPRIO_DIM = 13
SIM_ONLY = ("expert", "random")
"""Baselines that need the simulator (privileged state, or motions unsafe on a real arm)."""


class MirrorExpert:
    """The scripted expert on a local copy of the simulator's world.

    Each step copies the world state the simulator sent with the frame (``qpos``, ``qvel``,
    mocap poses) into an environment reset with the same seed (so the same variation: sizes,
    masses, poses), judges the task there, and lets `ScriptedExpert` plan from it, as it does
    inside ``lifd eval``.

    Args:
        task: the family (the simulator's).
        rate: the policy rate [Hz] (the expert's step length is ``1 / rate``).

    Raises:
        ConfigError: a rate whose period is not a whole number of 0.5 ms physics steps.
    """

    def __init__(self, task: str, rate: float) -> None:
        from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv
        from lifd.envs.ur5e.experts import ScriptedExpert

        self.env = UR5eTabletopEnv(task, EnvConfig(rgb=False, control_hz=rate))
        self.expert = ScriptedExpert(self.env)
        self._seed: int | None = None
        self._fresh = True

    def reset(self, instruction: str | None = None) -> None:
        """Plan afresh at the next step."""
        del instruction
        self._fresh = True

    def _sync(self, scene: dict[str, Any]) -> None:
        import mujoco  # type: ignore[import-untyped]

        seed = int(scene["seed"])
        if self._seed != seed:
            self.env.reset(seed=seed)
            self._seed = seed
        world = self.env.world
        d = world.data
        d.qpos[:] = scene["qpos"]
        d.qvel[:] = scene["qvel"]
        if d.mocap_pos.size:
            d.mocap_pos[:] = scene["mocap_pos"]
            d.mocap_quat[:] = scene["mocap_quat"]
        mujoco.mj_forward(world.model, d)
        world.evaluate()

    def act(self, observation: dict[str, Any]) -> Action:
        """(7,) the expert's next action for the simulator's current state.

        Raises:
            ConfigError: the observation has no simulator state (a real camera).
        """
        scene = observation.get("scene")
        if scene is None or "qpos" not in scene:
            raise ConfigError("the scripted expert needs the simulator's camera (sim://)")
        if self._fresh:
            self._seed = None  # a new episode: the world is reset from its seed
        self._sync(scene)
        if self._fresh:
            self.expert.reset()
            self._fresh = False
        return np.asarray(self.expert.act(None), dtype=np.float32)


def check_checkpoint(path: str | os.PathLike[str], preset: str | None = None) -> dict[str, Any]:
    """Read a checkpoint's record and refuse one ``lifd deploy`` cannot run on the UR5e.

    Args:
        path: the model folder.
        preset: the preset expected (None accepts any).

    Returns:
        The record (``lifd_checkpoint.json``).

    Raises:
        ConfigError: no such folder.
        CheckpointError: no or unreadable record; another format version; another preset
            than ``preset``; action or proprio widths that are not the UR5e's (7, 13).
    """
    from lifd.model import CHECKPOINT_FORMAT, CHECKPOINT_RECORD

    folder = Path(path)
    if not folder.is_dir():
        raise ConfigError(f"--policy {os.fspath(path)!r}: no such checkpoint folder")
    file = folder / CHECKPOINT_RECORD
    try:
        record = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CheckpointError(
            f"checkpoint {str(folder)!r} has no {CHECKPOINT_RECORD}: not a LIFD model folder"
        ) from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {str(file)!r} cannot be read: {exc}") from exc
    if not isinstance(record, dict):
        raise CheckpointError(f"checkpoint {str(file)!r} is not a JSON object")
    if record.get("format_version") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {str(folder)!r} has format version {record.get('format_version')!r}; "
            f"this lifd reads version {CHECKPOINT_FORMAT} only"
        )
    if preset is not None and record.get("preset") != preset:
        raise CheckpointError(
            f"checkpoint {str(folder)!r} holds preset {record.get('preset')!r}, not the "
            f"--preset {preset!r} asked for"
        )
    for key, want in (("action_dim", UR5E_ACTION_DIM), ("proprio_dim", UR5E_PROPRIO_DIM)):
        if record.get(key) != want:
            raise CheckpointError(
                f"checkpoint {str(folder)!r} was trained with {key} = {record.get(key)!r}; "
                f"the UR5e needs {want} (a checkpoint of another suite?)"
            )
    return record


def build_policy(
    name: str,
    *,
    simulated: bool,
    task: str | None = None,
    rate: float = 10.0,
    steps: int | None = None,
    device: str = "cpu",
    preset: str | None = None,
) -> tuple[Policy, int | None]:
    """The policy ``--policy`` names, and its image side [px] (None: any size).

    Args:
        name: ``hold``, ``expert``, ``random`` or a checkpoint folder.
        simulated: the image source is the simulator (``sim://``).
        task: the simulator's family (the expert's).
        rate: the policy rate [Hz].
        steps: J for checkpoints (None: the J the checkpoint was trained with, or the config's
            for a folder that records none; the J and w used are printed).
        device: torch device for checkpoints.
        preset: the preset a checkpoint must hold (None: any).

    Raises:
        ConfigError: a sim-only baseline without the simulator; a missing folder.
        CheckpointError: a checkpoint `check_checkpoint` or the model loader refuses.
    """
    if name in SIM_ONLY and not simulated:
        raise ConfigError(
            f"--policy {name} needs the simulator's camera (sim://): it reads the world's "
            "state or moves at random"
            if name == "expert"
            else f"--policy {name} moves at random: only against the simulator (sim://)"
        )
    if name == "hold":
        return HoldPolicy.from_proprio(), None
    if name == "random":
        from lifd.envs.ur5e.env import ACTION_HIGH, ACTION_LOW

        return RandomPolicy(ACTION_LOW, ACTION_HIGH), None
    if name == "expert":
        if task is None:
            raise ConfigError("--policy expert needs the simulator's task")
        return MirrorExpert(task, rate), None
    check_checkpoint(name, preset)
    from lifd.policy.checkpoint import checkpoint_image_size, load_policy

    size = checkpoint_image_size(name)
    return load_policy(name, steps=steps, device=device), size


def checkpoint_settings(name: str, *, steps: int | None = None, device: str = "cpu") -> str:
    """The line ``lifd deploy`` prints: the J and w a checkpoint acts with, and from where."""
    from lifd.policy.checkpoint import load_policy

    return load_policy(name, steps=steps, device=device).settings()
