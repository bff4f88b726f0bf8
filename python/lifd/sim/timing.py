"""Command timing seen by the simulated controller, per RTDE session (opt-in instrumentation).

What a client's control loop looks like from the robot's side: for every output (state)
package the simulator sends, when the next input-register package arrives (command latency),
the output periods in which no command arrived at all, and, for clients that number their
commands (our ``lifd_servo`` protocol: a sequence number in ``input_int_register_24``), how many
sequence numbers the controller never consumed. The controller consumes the newest input at
its next tick, so an input overwritten by another one within the same output period is lost
(superseded), and so is a number the client skipped.

Off by default, and then free: `recorder` returns None and the RTDE session's hook is a single
``is not None`` test per package. ``lifd sim-robot --timing-json PATH`` (or `enable`) turns it
on; `write` dumps every session's raw timestamps and summary as JSON (on shutdown).

Times are ``time.monotonic()`` seconds (CLOCK_MONOTONIC: comparable with a client process on
the same machine, which `summarize`'s ``start`` / ``end`` window relies on). An output is
stamped when the simulator's non-blocking send returned, an input when the session's reader
thread has decoded it, so both include the simulator's own scheduling delays.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lifd.errors import ConfigError

SEQ_FIELD = "input_int_register_24"
"""The input field holding our protocol's sequence number (docs/rtde.md §8, register base 24)."""


@dataclass
class SessionTiming:
    """Raw timestamps of one RTDE session (appends only; safe from two threads under the GIL).

    Attributes:
        sid: the session's id in the simulator.
        outputs: send times of output packages, (n_out,) seconds, increasing.
        inputs: arrival times of input packages, (n_in,) seconds, increasing.
        seqs: the sequence number of each input, (n_in,), None where the recipe has no
            `SEQ_FIELD`.
    """

    sid: int
    outputs: list[float] = field(default_factory=list)
    inputs: list[float] = field(default_factory=list)
    seqs: list[int | None] = field(default_factory=list)

    def output_sent(self, t: float) -> None:
        """Record an output package sent at monotonic time ``t`` [s] (tick thread)."""
        self.outputs.append(t)

    def input_arrived(self, t: float, names: Sequence[str], values: Sequence[Any]) -> None:
        """Record an input package (field names and values) read at time ``t`` [s]."""
        seq = None
        if SEQ_FIELD in names:
            seq = int(values[names.index(SEQ_FIELD)])
        # seqs first: a reader of both lists never sees an input without its seq
        self.seqs.append(seq)
        self.inputs.append(t)

    def summary(self, start: float = -math.inf, end: float = math.inf) -> dict[str, Any]:
        """`summarize` of this session's timestamps (a consistent copy of them)."""
        n = len(self.inputs)
        return summarize(list(self.outputs), self.inputs[:n], self.seqs[:n], start, end)


def _quantile(sorted_values: list[float], q: float) -> float:
    """Linear interpolation between closest ranks (numpy's default)."""
    pos = q * (len(sorted_values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def _stats_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    s = sorted(values)
    return {"p50": 1e3 * _quantile(s, 0.5), "p99": 1e3 * _quantile(s, 0.99), "max": 1e3 * s[-1]}


def summarize(
    outputs: list[float],
    inputs: list[float],
    seqs: list[int | None],
    start: float = -math.inf,
    end: float = math.inf,
) -> dict[str, Any]:
    """Command timing of one session over the output packages sent in ``[start, end]``.

    Only output periods once commands flow count: from the last output at or before the first
    input in the window to the last output before the window's last input. For each such
    output ``o_i`` the inputs in ``[o_i, o_{i+1})`` answer it: the first one's delay is the
    latency, none is a period without a command, each one after the first is superseded.

    Args:
        outputs: send times of output packages, (n_out,) seconds, increasing.
        inputs: arrival times of input packages, (n_in,) seconds, increasing.
        seqs: sequence number of each input, (n_in,), or None entries (no sequence numbers).
        start: beginning of the window [s], on the same clock.
        end: end of the window [s].

    Returns:
        ``periods`` (output periods counted), ``inputs``, ``latency_ms`` and
        ``output_period_ms`` (p50/p99/max, None when empty), ``no_command_periods``,
        ``superseded``, ``seq_lost`` (sequence numbers between the first and the last
        consumed one that were never consumed; None without sequence numbers),
        ``seq_repeats`` (consecutive inputs with the same number).

    Raises:
        ConfigError: lists of different lengths or timestamps that go backwards.
    """
    if len(seqs) != len(inputs):
        raise ConfigError(f"{len(inputs)} input times but {len(seqs)} sequence numbers")
    for name, ts in (("output", outputs), ("input", inputs)):
        if any(b < a for a, b in itertools.pairwise(ts)):
            raise ConfigError(f"{name} timestamps must not decrease")
    outs = [t for t in outputs if start <= t <= end]
    ins = [(t, s) for t, s in zip(inputs, seqs, strict=True) if start <= t <= end]
    result: dict[str, Any] = {
        "periods": 0,
        "inputs": len(ins),
        "latency_ms": _stats_ms([]),
        "output_period_ms": _stats_ms([b - a for a, b in itertools.pairwise(outs)]),
        "no_command_periods": 0,
        "superseded": 0,
        "seq_lost": None,
        "seq_repeats": None,
    }
    if not ins or not outs or outs[0] > ins[-1][0]:
        return result
    first_in, last_in = ins[0][0], ins[-1][0]
    # the output the first command answers: the last one sent at or before it
    lo = max((i for i, t in enumerate(outs) if t <= first_in), default=0)
    hi = max(i for i, t in enumerate(outs) if t <= last_in)
    latencies: list[float] = []
    consumed: list[int | None] = []
    no_command = superseded = 0
    j = 0
    for i in range(lo, hi + 1):
        begin = outs[i]
        stop = outs[i + 1] if i + 1 < len(outs) else math.inf
        while j < len(ins) and ins[j][0] < begin:
            j += 1
        answers = []
        while j < len(ins) and ins[j][0] < stop:
            answers.append(ins[j])
            j += 1
        if not answers:
            no_command += 1
            continue
        latencies.append(answers[0][0] - begin)
        superseded += len(answers) - 1
        consumed.append(answers[-1][1])
    result.update(
        periods=hi - lo + 1,
        latency_ms=_stats_ms(latencies),
        no_command_periods=no_command,
        superseded=superseded,
    )
    numbers = [s for _, s in ins]
    if all(s is not None for s in numbers) and all(s is not None for s in consumed):
        got = sorted({s for s in consumed if s is not None})
        result["seq_lost"] = (got[-1] - got[0] + 1 - len(got)) if got else 0
        result["seq_repeats"] = sum(1 for a, b in itertools.pairwise(numbers) if a == b)
    return result


class _Registry:
    """Every session's recorder, and where to write them."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sessions: list[SessionTiming] = []
        self.lock = threading.Lock()

    def new(self, sid: int) -> SessionTiming:
        rec = SessionTiming(sid)
        with self.lock:
            self.sessions.append(rec)
        return rec


_active: _Registry | None = None


def enable(path: str | Path) -> None:
    """Record every RTDE session created from now on, for `write` to put at ``path``.

    Raises:
        ConfigError: ``path``'s directory does not exist.
    """
    global _active
    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"timing output {p}: directory {p.parent} does not exist")
    _active = _Registry(p)


def disable() -> None:
    """Stop recording new sessions and forget the recorded ones."""
    global _active
    _active = None


def recorder(sid: int) -> SessionTiming | None:
    """A recorder for a new session ``sid``, or None when the instrumentation is off."""
    return None if _active is None else _active.new(sid)


def report() -> dict[str, Any]:
    """Every recorded session, as ``{"clock": "monotonic", "sessions": [...]}``.

    Each session holds its raw ``outputs``, ``inputs``, ``seqs`` and whole-session ``summary``.
    """
    registry = _active
    sessions = [] if registry is None else list(registry.sessions)
    out = []
    for rec in sessions:
        n = len(rec.inputs)
        out.append(
            {
                "sid": rec.sid,
                "outputs": list(rec.outputs),
                "inputs": rec.inputs[:n],
                "seqs": rec.seqs[:n],
                "summary": rec.summary(),
            }
        )
    return {"clock": "monotonic", "sessions": out}


def write() -> Path | None:
    """Write `report` as JSON to the enabled path; returns it (None when off)."""
    registry = _active
    if registry is None:
        return None
    registry.path.write_text(json.dumps(report()))
    return registry.path
