"""The camera endpoint's wire protocol: what `lifd.sim.camera` serves and `lifd deploy` reads.

A line protocol (UTF-8, newline-terminated requests), one reply per request:

* ``FRAME``: a frame captured at the first controller tick after the request. The reply is a
  JSON header line ``{"ok": true, "width", "height", "nbytes", "time", "success", "failed",
  "instruction", "task", "seed", "episode", "qpos", "qvel", "mocap_pos", "mocap_quat"}``
  followed by ``nbytes`` = H * W * 3 bytes of RGB (row-major, uint8). ``time`` is the
  controller clock of the state shown [s] (RTDE's ``timestamp``: a client turns it into host
  time with the control loop's clock offset); ``success`` / ``failed`` are the task's tests at
  that state, judged as one ``lifd eval`` environment step judges them.
* ``RESET <seed>``: stop the running program and start the episode of reset seed ``seed``
  (the same episode ``lifd eval`` runs for that seed). Reply: ``{"ok": true, "instruction",
  "task", "seed", "episode"}``.
* ``INFO``: ``{"ok": true, "task", "seed", "episode", "instruction", "width", "height"}``.

A bad request is answered ``{"ok": false, "error": "..."}`` and the connection stays open.
"""

from __future__ import annotations

import json
from typing import Any, BinaryIO

__all__ = ["MAX_HEADER", "encode_header", "read_reply"]

MAX_HEADER = 1 << 20
"""Longest header line a reader accepts [bytes]."""


def encode_header(header: dict[str, Any]) -> bytes:
    """One JSON header line."""
    return (json.dumps(header, separators=(",", ":")) + "\n").encode()


def read_reply(stream: BinaryIO) -> tuple[dict[str, Any], bytes]:
    """Read one reply: its JSON header and the payload it announces (``nbytes``, else none).

    Raises:
        ConnectionError: the peer closed the connection or sent a malformed reply.
    """
    line = stream.readline(MAX_HEADER)
    if not line.endswith(b"\n"):
        raise ConnectionError("the camera endpoint closed the connection (no reply)")
    try:
        header = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ConnectionError(f"the camera endpoint sent a malformed header: {exc}") from exc
    if not isinstance(header, dict):
        raise ConnectionError("the camera endpoint sent a header that is not an object")
    n = int(header.get("nbytes", 0))
    payload = stream.read(n) if n > 0 else b""
    if len(payload) != n:
        raise ConnectionError(f"the camera endpoint sent {len(payload)} of {n} image bytes")
    return header, payload
