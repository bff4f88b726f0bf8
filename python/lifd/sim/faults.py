"""Fault injection switches of the simulated UR5e; the defaults inject nothing.

`SimServer` reads them, the RTDE sessions (`lifd.sim.rtde`) act on them, and ``lifd sim-robot``
and the dashboard's ``sim ...`` commands set them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lifd.errors import ConfigError

__all__ = ["HANDSHAKE_POINTS", "FaultConfig"]

HANDSHAKE_POINTS = frozenset({"connect", "V", "v", "O", "I", "S", "P"})
"""Where `FaultConfig.text_at` may put an unsolicited text message: after accepting the
connection, or before the reply to that request type."""


@dataclass(frozen=True)
class FaultConfig:
    """Fault injection switches (docs/rtde.md §10); the defaults inject nothing.

    Attributes:
        reject_v2: answer V(2) with "not accepted" (clients must fall back to v1).
        not_found: names always answered NOT_FOUND.
        in_use: input names always answered IN_USE (as if a fieldbus adapter owned them).
        text_at: handshake points (`HANDSHAKE_POINTS`) that get an unsolicited text message.
        data_before_start_ack: send one data package before the S acknowledgement.
        data_before_pause_ack: send one more data package before the P acknowledgement.
        output_skip_every: drop every n-th output package of a session (0: none).
        output_burst: hold output packages back and write n at once (merged TCP reads).
        output_delay: extra latency of every output package [s].
        output_jitter: plus a uniform random latency in [0, jitter] [s] (order is kept).
        silence_after: stop a session's output this long after its S [s] (None: never)...
        silence_for: ...for this long [s] (inf: for good); the connection stays open.
        drop_input_every: ignore every n-th input package of a session (0: none; 1: all).
        input_id_offset: number input recipes from 1 + offset (wrong ids).
        protective_stop_at: enter a protective stop this long after the server started [s].
        estop_at: press the robot e-stop this long after the server started [s].
        script_never_runs: accept uploaded programs but never run them.
        program_stops_after: a program stops by itself this long after it started [s].
        seed: seed of the jitter's random numbers.
    """

    reject_v2: bool = False
    not_found: frozenset[str] = frozenset()
    in_use: frozenset[str] = frozenset()
    text_at: frozenset[str] = frozenset()
    data_before_start_ack: bool = False
    data_before_pause_ack: bool = False
    output_skip_every: int = 0
    output_burst: int = 1
    output_delay: float = 0.0
    output_jitter: float = 0.0
    silence_after: float | None = None
    silence_for: float = math.inf
    drop_input_every: int = 0
    input_id_offset: int = 0
    protective_stop_at: float | None = None
    estop_at: float | None = None
    script_never_runs: bool = False
    program_stops_after: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        """Checks the switches."""
        bad = set(self.text_at) - HANDSHAKE_POINTS
        if bad:
            raise ConfigError(
                f"unknown handshake points {sorted(bad)}; use {sorted(HANDSHAKE_POINTS)}"
            )
        if self.output_burst < 1 or self.output_skip_every < 0 or self.drop_input_every < 0:
            raise ConfigError("output_burst >= 1, output_skip_every >= 0, drop_input_every >= 0")
        if self.output_delay < 0 or self.output_jitter < 0:
            raise ConfigError("output delay and jitter must be >= 0")
