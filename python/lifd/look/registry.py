"""Shipped encoder weights, loadable by name: ``encoder.weights = "lifd-tiny-geo"``.

A *registry folder* holds one pair of files per shipped set of weights:

- ``<name>.safetensors``: a :class:`lifd.look.vggt.GeoVGGT` state dict (the same keys as an
  official VGGT checkpoint, so :meth:`lifd.look.encoder.LookEncoder.load_backbone` reads both);
- ``<name>.json``: its record: ``sha256`` and ``bytes`` of the weights file, ``preset`` (the
  encoder architecture it fits), ``recipe`` (what made it, e.g. ``lifd train look --recipe
  pretrain --scale cpu`` with its parameters), ``data_seeds`` and ``commit`` (the git commit of
  the code that made it).

The package's own folder is ``lifd/weights/`` (package data: maturin's ``python-source``
layout packs every file under ``python/lifd`` into the wheel, as it does ``py.typed``). More
folders are searched after it: those in the ``LIFD_WEIGHTS_PATH`` environment variable
(``os.pathsep``-separated) and those a caller passes as ``extra``; the first folder holding a
name wins.

How ``encoder.weights`` is read (:func:`resolve_weights`): ``""`` is random init; a bare name
(no path separator, no checkpoint suffix) that a registry folder holds is that shipped file,
checked against its recorded SHA-256 before use; anything else is a file path (VGGT-1B's
``model.safetensors`` included). A bare name that no folder holds and no file answers to is a
:class:`~lifd.errors.ConfigError` listing the shipped names.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lifd.errors import CheckpointError, ConfigError

__all__ = [
    "ENV_VAR",
    "PACKAGE_DIR",
    "ResolvedWeights",
    "ShippedWeights",
    "is_weights_name",
    "register_weights",
    "registry_folders",
    "resolve_weights",
    "sha256_file",
    "shipped_weights",
]

ENV_VAR = "LIFD_WEIGHTS_PATH"
"""Environment variable naming extra registry folders (``os.pathsep``-separated)."""

PACKAGE_DIR = Path(__file__).resolve().parent.parent / "weights"
"""The package's own registry folder, ``lifd/weights/``."""

_CHUNK = 1 << 20
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")

Folders = Sequence[str | os.PathLike[str]]


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class ShippedWeights:
    """One registered set of weights.

    Attributes:
        name: the registry name.
        path: the ``<name>.safetensors`` file.
        sha256: its recorded hex SHA-256.
        bytes: its recorded size.
        record: the whole ``<name>.json`` (recipe, data seeds, commit, ...).
    """

    name: str
    path: Path
    sha256: str
    bytes: int
    record: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ResolvedWeights:
    """What ``encoder.weights`` names.

    Attributes:
        path: the file to load.
        shipped: the registry entry when the setting was a shipped name, else None.
    """

    path: Path
    shipped: ShippedWeights | None = None


def registry_folders(extra: Folders = ()) -> list[Path]:
    """The folders searched for names, in order: the package's, ``LIFD_WEIGHTS_PATH``'s, extra."""
    env = [p for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    return [PACKAGE_DIR, *(Path(p) for p in env), *(Path(p) for p in extra)]


def _entry(record_file: Path) -> ShippedWeights:
    name = record_file.stem
    try:
        record = json.loads(record_file.read_text())
        sha, size = str(record["sha256"]), int(record["bytes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(
            f"shipped weights {name!r}: unreadable record {str(record_file)!r} ({exc})"
        ) from exc
    return ShippedWeights(name, record_file.with_suffix(".safetensors"), sha, size, record)


def shipped_weights(extra: Folders = ()) -> dict[str, ShippedWeights]:
    """Every registered name (first folder wins), sorted by name.

    Args:
        extra: registry folders searched after the package's and ``LIFD_WEIGHTS_PATH``'s.

    Raises:
        CheckpointError: a ``<name>.json`` that cannot be read or lacks ``sha256``/``bytes``.
    """
    found: dict[str, ShippedWeights] = {}
    for folder in registry_folders(extra):
        if not folder.is_dir():
            continue
        for record_file in sorted(folder.glob("*.json")):
            if record_file.with_suffix(".safetensors").is_file():
                found.setdefault(record_file.stem, _entry(record_file))
    return dict(sorted(found.items()))


def is_weights_name(weights: str) -> bool:
    """True when ``weights`` reads as a registry name, not a path (no separator, no suffix)."""
    if not _NAME.match(weights) or weights.lower().endswith(_SUFFIXES):
        return False
    return os.sep not in weights and "/" not in weights


def _verified(entry: ShippedWeights) -> ShippedWeights:
    size = entry.path.stat().st_size
    digest = sha256_file(entry.path)
    if digest != entry.sha256 or size != entry.bytes:
        raise CheckpointError(
            f"shipped weights {entry.name!r} ({str(entry.path)!r}) do not match their record: "
            f"sha256 {digest} ({size} bytes), recorded {entry.sha256} ({entry.bytes} bytes); "
            "the file was changed or damaged: reinstall lifd or re-register the weights"
        )
    return entry


def resolve_weights(weights: str, extra: Folders = ()) -> ResolvedWeights | None:
    """What ``encoder.weights`` names: None (random init), a shipped name, or a file.

    Args:
        weights: ``encoder.weights``.
        extra: registry folders searched after the package's and ``LIFD_WEIGHTS_PATH``'s.

    Returns:
        None for ``""``; else the file to load, with the registry entry for a shipped name.

    Raises:
        ConfigError: a bare name no registry folder holds and no file answers to (the message
            lists the shipped names and the folders searched).
        CheckpointError: a shipped file whose SHA-256 or size differs from its record.
    """
    if not weights:
        return None
    if is_weights_name(weights):
        shipped = shipped_weights(extra)
        if weights in shipped:
            return ResolvedWeights(shipped[weights].path, _verified(shipped[weights]))
        if not Path(weights).is_file():
            names = ", ".join(shipped) or "none"
            folders = ", ".join(str(f) for f in registry_folders(extra))
            raise ConfigError(
                f"encoder.weights {weights!r} is neither a shipped name nor a file; shipped: "
                f"{names} (searched {folders}; add folders with {ENV_VAR}); '' is random init"
            )
    return ResolvedWeights(Path(weights))


def register_weights(
    weights_file: str | os.PathLike[str],
    name: str,
    record: dict[str, Any],
    folder: str | os.PathLike[str] = PACKAGE_DIR,
) -> ShippedWeights:
    """Copy a weights file into a registry folder as ``<name>`` and write its record.

    Args:
        weights_file: a GeoVGGT state dict (``.safetensors``).
        name: the registry name (letters, digits, ``.``, ``_``, ``-``; no suffix).
        record: what made it (recipe, data seeds, commit, preset, ...); ``sha256`` and
            ``bytes`` are computed here and override any given.
        folder: the registry folder (default the package's, ``lifd/weights/``).

    Returns:
        The new entry.

    Raises:
        ConfigError: a name that does not read as one (:func:`is_weights_name`).
    """
    if not is_weights_name(name):
        raise ConfigError(f"weights name {name!r}: use letters, digits, '.', '_', '-' only")
    target = Path(folder)
    target.mkdir(parents=True, exist_ok=True)
    dest = target / f"{name}.safetensors"
    shutil.copyfile(weights_file, dest)
    full = {**record, "sha256": sha256_file(dest), "bytes": dest.stat().st_size}
    (target / f"{name}.json").write_text(json.dumps(full, indent=1) + "\n")
    return _entry(target / f"{name}.json")
