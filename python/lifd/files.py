"""Crash-safe file writes: a reader sees the old file or the new one, whole, never a part.

Every writer of lifd that replaces a file (configs, model records, weights, caches, run
records) goes through here: the bytes go to a temporary file in the destination's folder,
are flushed to disk, and replace the destination with :func:`os.replace`; the folder is then
synced so the rename itself survives a power cut. A failure leaves the old file in place and
no temporary file behind.

Permissions follow one policy, the one :func:`open` has: a new file gets ``0o666`` less the
user's umask, a replaced file keeps its permission bits.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported when tensors are saved, not by every config reader
    import torch

__all__ = ["fsync_dir", "save_tensors_atomic", "write_bytes_atomic", "write_text_atomic"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (a rename or a new file in it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _open_temp(target: Path) -> tuple[int, Path]:
    """Create ``.<name>.<random>.tmp`` beside ``target``: (write descriptor, path).

    The kernel applies the umask to ``0o666``, as for a file :func:`open` creates.
    """
    while True:
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue


def _existing_mode(target: Path) -> int | None:
    """The permission bits of the file ``target`` replaces, or None for a new file."""
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        return None


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, mode: int | None = None) -> None:
    """Replace ``path`` with ``data`` atomically.

    Args:
        path: the destination; its folder must exist.
        data: the new contents.
        mode: permission bits of the file (None: as :func:`open` gives them: a replaced file
            keeps its bits, a new one gets ``0o666`` less the umask).

    Raises:
        OSError: the file cannot be written (its folder is missing, the disk is full).
    """
    target = Path(path)
    if mode is None:
        mode = _existing_mode(target)
    fd, tmp = _open_temp(target)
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

    Permissions as :func:`write_bytes_atomic` gives them with ``mode=None``.

    Args:
        tensors: name -> tensor (any device; written from contiguous CPU copies).
        path: the destination ``.safetensors`` file; its folder must exist.
        metadata: the file's string metadata.
    """
    from safetensors.torch import save_file

    target = Path(path)
    fd, tmp = _open_temp(target)
    # safetensors recreates the file 0o600; restore what open() would have given.
    mode = _existing_mode(target)
    if mode is None:
        mode = stat.S_IMODE(os.fstat(fd).st_mode)
    os.close(fd)
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(target.parent)
