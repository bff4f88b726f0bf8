"""Crash-safe training checkpoints: safetensors weights, optimiser state, JSON progress.

A checkpoint is a folder ``<run>/ckpt-<step>/`` holding ``model.safetensors`` (the trainable
module's state dict), ``optim.pt`` (optimiser, scheduler and RNG states: plain tensors and
containers, so it loads with ``weights_only=True``) and ``state.json`` (step and free-form
progress). It is written under a temporary name and renamed into place, and ``<run>/latest``
(the name of the newest complete checkpoint) is replaced atomically afterwards, so a process
killed at any moment leaves the previous checkpoint intact and resumable.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from lifd.errors import CheckpointError
from lifd.files import fsync_dir

__all__ = [
    "Checkpoint",
    "latest_checkpoint",
    "load_checkpoint",
    "restore_training",
    "save_checkpoint",
    "save_training",
]

_LATEST = "latest"


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint.

    Attributes:
        path: its folder.
        step: optimiser steps taken when it was written.
        model: name -> tensor state dict of the trained module.
        optim: optimiser / scheduler / RNG states as saved.
        state: the JSON progress record.
    """

    path: Path
    step: int
    model: dict[str, Tensor]
    optim: dict[str, Any]
    state: dict[str, Any]


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(
    run_dir: str | os.PathLike[str],
    step: int,
    model: dict[str, Tensor],
    optim: dict[str, Any],
    state: dict[str, Any],
    *,
    keep: int = 2,
) -> Path:
    """Write a checkpoint atomically and point ``latest`` at it.

    Args:
        run_dir: the run folder (created if missing).
        step: optimiser steps taken.
        model: state dict to store as safetensors (tensors are copied to the CPU).
        optim: optimiser and scheduler state dicts and RNG states (torch.save-able containers).
        state: JSON-serialisable progress (losses, config, ...).
        keep: complete checkpoints to keep; older ones are deleted after the new one is live.

    Returns:
        The checkpoint folder.
    """
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    final = run / f"ckpt-{step:08d}"
    tmp = run / f".ckpt-{step:08d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.items()}
    save_file(tensors, tmp / "model.safetensors")
    torch.save(optim, tmp / "optim.pt")
    _write_synced(tmp / "state.json", json.dumps({"step": step, **state}, indent=1).encode())
    for name in ("model.safetensors", "optim.pt"):
        with open(tmp / name, "rb+") as f:
            os.fsync(f.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    fsync_dir(run)
    pointer = run / f".{_LATEST}.tmp"
    _write_synced(pointer, final.name.encode())
    os.replace(pointer, run / _LATEST)
    fsync_dir(run)
    old = sorted(p for p in run.glob("ckpt-*") if p.is_dir() and p != final)
    for stale in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(stale, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: str | os.PathLike[str]) -> Path | None:
    """The newest complete checkpoint folder of a run, or None if there is none.

    Raises:
        CheckpointError: ``latest`` names something other than a folder of the run itself
            (a path with a separator, ``..``, an absolute path, nothing).
    """
    run = Path(run_dir)
    pointer = run / _LATEST
    if not pointer.is_file():
        return None
    try:
        name = pointer.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"cannot read {str(pointer)!r}: {exc}") from exc
    if not name or name in (".", "..") or "/" in name or os.sep in name or "\0" in name:
        raise CheckpointError(
            f"{str(pointer)!r} must name a checkpoint folder of the run (like 'ckpt-00000010'), "
            f"not {name[:100]!r}; refused"
        )
    path = run / name
    return path if (path / "state.json").is_file() else None


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read a checkpoint folder written by :func:`save_checkpoint`.

    ``optim.pt`` is read with ``weights_only=True``: a file holding anything but tensors and
    plain containers is refused as unsafe, never unpickled.

    Raises:
        CheckpointError: a missing, unreadable, malformed or unsafe part (the file named).
    """
    path = Path(path)
    part = path / "state.json"
    try:
        state = json.loads(part.read_text(encoding="utf-8"))
        if not isinstance(state, dict) or not isinstance(state.get("step"), int):
            raise ValueError("not a JSON object with an integer 'step'")
        part = path / "model.safetensors"
        model = load_file(part)
        part = path / "optim.pt"
        optim = torch.load(part, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only load failed" in str(exc).lower():
            raise CheckpointError(
                f"checkpoint file {str(part)!r} was refused as unsafe: it holds objects other "
                "than tensors and plain containers, and lifd never unpickles those"
            ) from None
        raise CheckpointError(f"checkpoint file {str(part)!r} is not a torch file") from None
    except (OSError, ValueError, RuntimeError, KeyError, SafetensorError) as exc:
        raise CheckpointError(f"cannot read checkpoint file {str(part)!r}: {exc}") from exc
    if not isinstance(optim, dict):
        raise CheckpointError(f"checkpoint file {str(path / 'optim.pt')!r} holds no mapping")
    return Checkpoint(path=path, step=int(state["step"]), model=model, optim=optim, state=state)


def save_training(
    run_dir: str | os.PathLike[str],
    step: int,
    module: torch.nn.Module,
    optim: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
    rng: Tensor,
    state: dict[str, Any],
) -> Path:
    """Checkpoint a training loop: module weights, optimiser, scheduler and RNG state.

    Args:
        run_dir: the run folder.
        step: optimiser steps taken.
        module: the trained module (its whole state dict is stored).
        optim: its optimiser.
        sched: its learning-rate scheduler.
        rng: the RNG state the loop draws from (``torch.get_rng_state()`` or a generator's).
        state: JSON-serialisable progress.

    Returns:
        The checkpoint folder.
    """
    extra = {"optimizer": optim.state_dict(), "scheduler": sched.state_dict(), "rng": rng}
    return save_checkpoint(run_dir, step, module.state_dict(), extra, state)


def restore_training(
    run_dir: str | os.PathLike[str],
    module: torch.nn.Module,
    optim: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
) -> tuple[int, Tensor, dict[str, Any]] | None:
    """Load the newest checkpoint of a run written by :func:`save_training`, if there is one.

    Returns:
        None without a checkpoint, else ``(step, rng state, progress record)``; the module,
        optimiser and scheduler hold the checkpoint's state.

    Raises:
        CheckpointError: the checkpoint cannot be read, is unsafe, or does not fit the module,
            optimiser or scheduler.
    """
    path = latest_checkpoint(run_dir)
    if path is None:
        return None
    ckpt = load_checkpoint(path)
    try:
        module.load_state_dict(ckpt.model, strict=True)
        optim.load_state_dict(ckpt.optim["optimizer"])
        sched.load_state_dict(ckpt.optim["scheduler"])
        rng = ckpt.optim["rng"]
    except (KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {str(path)!r} does not fit this run (another config or stage?): "
            f"{str(exc)[:300]}; start over with --fresh or another --out"
        ) from exc
    if not isinstance(rng, Tensor):
        raise CheckpointError(f"checkpoint {str(path)!r}: its RNG state is not a tensor")
    return ckpt.step, rng, ckpt.state
