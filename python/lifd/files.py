"""Crash-safe file writes: a reader sees the old file or the new one, whole, never a part.

Every writer of lifd that replaces a file (configs, model records, weights, caches, run
records) goes through here: the bytes go to a temporary file in the destination's folder,
are flushed to disk, and replace the destination with :func:`os.replace`; the folder is then
synced so the rename itself survives a power cut. A failure leaves the old file in place and
no temporary file behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import torch
from safetensors.torch import save_file

__all__ = ["fsync_dir", "save_tensors_atomic", "write_bytes_atomic", "write_text_atomic"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (a rename or a new file in it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``data`` atomically.

    Args:
        path: the destination; its folder must exist.
        data: the new contents.
        mode: permission bits of the new file (None: ``0o600``, the temporary file's).

    Raises:
        OSError: the file cannot be written (its folder is missing, the disk is full).
    """
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(target.parent)


def write_text_atomic(path: str | os.PathLike[str], text: str, mode: int | None = None) -> None:
    """`write_bytes_atomic` of ``text`` encoded as UTF-8."""
    write_bytes_atomic(path, text.encode("utf-8"), mode)


def save_tensors_atomic(
    tensors: dict[str, torch.Tensor],
    path: str | os.PathLike[str],
    metadata: dict[str, str] | None = None,
) -> None:
    """Write a safetensors file so that ``path`` holds either the old or the new file, whole.

    Args:
        tensors: name -> tensor (any device; written from contiguous CPU copies).
        path: the destination ``.safetensors`` file; its folder must exist.
        metadata: the file's string metadata.
    """
    target = Path(path)
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(target.parent)
