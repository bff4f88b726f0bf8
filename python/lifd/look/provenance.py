"""Where the Look encoder's weights came from: starting weights and how stage 1 adapted them.

Every stage-1 run folder (``report.json``), model folder (``checkpoint.json``) and demo report
carries one *encoder record*, a JSON object of two parts::

    {"start": {"kind": "random init"},                       # or a file and its SHA-256
     "adaptation": {"stage": "look", "steps": 40, "trains": "lora + heads",
                    "data": [{"source": "procedural", "weight": 0.5},
                             {"source": "store", "path": "runs/demos", "weight": 0.5}]},
     "file": "runs/look-tiny/encoder.safetensors", "sha256": "..."}   # when read from a file

``start`` says what the encoder held before stage 1: ``random init`` (seeded by
``train.seed``), or ``file`` with the path and the SHA-256 of its bytes (VGGT-1B's official
checkpoint is such a file). ``adaptation`` is None for an encoder no stage 1 touched, or what
stage 1 did: steps, trained parameters, and the data sources with their mixing weights. ``file``
and ``sha256`` name the stage-1 weights a later stage loaded; the record beside them (the run
folder's ``report.json``) supplies the rest, and ``unknown`` stands where it is missing.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

__all__ = ["encoder_record", "sha256_file", "stage1_record", "starting_weights"]

_CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def starting_weights(weights: str) -> dict[str, Any]:
    """The ``start`` part of an encoder record for ``encoder.weights``.

    Args:
        weights: ``encoder.weights``: ``""`` (random init) or a backbone checkpoint's path.

    Returns:
        ``{"kind": "random init"}`` or ``{"kind": "file", "path": ..., "sha256": ...}``
        (``sha256`` None when the file cannot be read).
    """
    if not weights:
        return {"kind": "random init"}
    try:
        digest: str | None = sha256_file(weights)
    except OSError:
        digest = None
    return {"kind": "file", "path": str(weights), "sha256": digest}


def encoder_record(weights: str, adaptation: dict[str, Any] | None = None) -> dict[str, Any]:
    """An encoder record: ``start`` from ``encoder.weights`` and the given ``adaptation``.

    Args:
        weights: ``encoder.weights`` of the config the encoder was built from.
        adaptation: what stage 1 did (None: nothing).
    """
    return {"start": starting_weights(weights), "adaptation": adaptation}


def stage1_record(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The encoder record of a stage-1 ``encoder.safetensors``, for a later stage that loads it.

    The file's SHA-256 is computed; ``start`` and ``adaptation`` come from the ``report.json``
    of the run folder the file lies in, or are ``"unknown"`` when that report is missing or has
    no encoder record (a run of an older lifd, or a file copied elsewhere).

    Args:
        path: the encoder weights file.

    Returns:
        ``{"start", "adaptation", "file", "sha256"}``.
    """
    file = Path(path)
    record: dict[str, Any] = {"start": "unknown", "adaptation": "unknown"}
    report = file.parent / "report.json"
    try:
        found = json.loads(report.read_text()).get("encoder")
    except (OSError, ValueError, AttributeError):
        found = None
    if isinstance(found, dict):
        record["start"] = found.get("start", "unknown")
        record["adaptation"] = found.get("adaptation", "unknown")
    try:
        digest: str | None = sha256_file(file)
    except OSError:
        digest = None
    return {**record, "file": str(file), "sha256": digest}
