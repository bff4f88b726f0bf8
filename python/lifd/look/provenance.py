"""Where the Look encoder's weights came from: starting weights and how stage 1 adapted them.

Every stage-1 run folder (``report.json``), model folder (``checkpoint.json``) and demo report
carries one *encoder record*, a JSON object of two parts::

    {"start": {"kind": "random init"},                       # or a file and its SHA-256
     "adaptation": {"stage": "look", "steps": 40, "trains": "lora + heads",
                    "data": [{"source": "procedural", "weight": 0.5},
                             {"source": "store", "path": "runs/demos", "weight": 0.5}]},
     "file": "runs/look-tiny/encoder.safetensors", "sha256": "..."}   # when read from a file

``start`` says what the encoder held before stage 1: ``random init`` (seeded by
``train.seed``), ``shipped`` weights by name (:mod:`lifd.look.registry`: the name, the
SHA-256, the commit and recipe that made them), or ``file`` with the path and the SHA-256 of
its bytes (VGGT-1B's official checkpoint is such a file). :func:`describe_start` says it in one
phrase, e.g. ``shipped lifd-tiny-geo sha256 <hex>``. ``adaptation`` is None for an encoder
no stage 1 touched, or what stage 1 did: steps, trained parameters, and the data sources with
their mixing weights. ``file`` and ``sha256`` name the stage-1 weights a later stage loaded;
the record beside them (the run folder's ``report.json``) supplies the rest, and ``unknown``
stands where it is missing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lifd.errors import CheckpointError, ConfigError
from lifd.look.registry import resolve_weights, sha256_file

__all__ = [
    "describe_start",
    "encoder_record",
    "sha256_file",
    "stage1_record",
    "starting_weights",
]


def starting_weights(weights: str) -> dict[str, Any]:
    """The ``start`` part of an encoder record for ``encoder.weights``.

    Args:
        weights: ``encoder.weights``: ``""`` (random init), a shipped name
            (:mod:`lifd.look.registry`) or a backbone checkpoint's path.

    Returns:
        ``{"kind": "random init"}``, ``{"kind": "shipped", "name", "sha256", "path",
        "commit", "recipe"}`` (from the registry's record) or ``{"kind": "file", "path": ...,
        "sha256": ...}`` (``sha256`` None when the file cannot be read).
    """
    if not weights:
        return {"kind": "random init"}
    try:
        resolved = resolve_weights(weights)
    except (ConfigError, CheckpointError):
        resolved = None
    if resolved is not None and resolved.shipped is not None:
        entry = resolved.shipped
        return {
            "kind": "shipped",
            "name": entry.name,
            "sha256": entry.sha256,
            "path": str(entry.path),
            "commit": entry.record.get("commit"),
            "recipe": entry.record.get("recipe"),
        }
    try:
        digest: str | None = sha256_file(weights)
    except OSError:
        digest = None
    return {"kind": "file", "path": str(weights), "sha256": digest}


def describe_start(start: Mapping[str, Any] | str) -> str:
    """One phrase for a record's ``start``.

    ``random init``, ``shipped <name> sha256 <hex>``, ``file <path> sha256 <hex>``, or the
    value itself when it is none of them (``unknown``).
    """
    if not isinstance(start, Mapping):
        return str(start)
    kind = start.get("kind")
    if kind == "random init":
        return "random init"
    if kind == "shipped":
        return f"shipped {start.get('name')} sha256 {start.get('sha256')}"
    if kind == "file":
        return f"file {start.get('path')} sha256 {start.get('sha256')}"
    return str(dict(start))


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
