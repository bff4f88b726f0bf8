"""The simulator's command-timing instrumentation: its arithmetic on synthetic timestamps, and
the RTDE session hook (off: no recorder at all; on: records what the session sends and reads)."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from lifd.control import rtde_wire as w
from lifd.errors import ConfigError
from lifd.sim import timing as sim_timing
from lifd.sim.faults import FaultConfig
from lifd.sim.rtde import RtdeSession

PERIOD = 0.008


def _outputs(n: int, t0: float = 100.0) -> list[float]:
    return [t0 + i * PERIOD for i in range(n)]


def test_latency_is_the_first_answer_to_each_output() -> None:
    outs = _outputs(5)
    delays = [0.0005, 0.001, 0.002, 0.0015, 0.0007]
    ins = [o + d for o, d in zip(outs, delays, strict=True)]
    s = sim_timing.summarize(outs, ins, [None] * 5)
    assert s["periods"] == 5
    assert s["inputs"] == 5
    assert s["no_command_periods"] == 0
    assert s["superseded"] == 0
    assert s["latency_ms"]["max"] == pytest.approx(2.0)
    assert s["latency_ms"]["p50"] == pytest.approx(1.0)
    # numpy's linear p99 of [0.5, 0.7, 1.0, 1.5, 2.0] ms
    assert s["latency_ms"]["p99"] == pytest.approx(1.5 + 0.96 * 0.5)
    assert s["output_period_ms"]["max"] == pytest.approx(8.0)
    # without sequence numbers there is nothing to say about loss
    assert s["seq_lost"] is None
    assert s["seq_repeats"] is None


def test_missing_and_extra_commands_are_counted() -> None:
    outs = _outputs(6)
    # period 0: answered; 1: nothing; 2: two inputs (one superseded); 3: nothing; 4: answered
    ins = [outs[0] + 0.001, outs[2] + 0.001, outs[2] + 0.005, outs[4] + 0.003]
    seqs: list[int | None] = [1, 2, 3, 4]
    s = sim_timing.summarize(outs, ins, seqs)
    assert s["periods"] == 5  # outputs 0..4: the last input answers output 4
    assert s["no_command_periods"] == 2
    assert s["superseded"] == 1
    # consumed: 1, 3, 4 -> number 2 was overwritten before the controller read it
    assert s["seq_lost"] == 1
    assert s["seq_repeats"] == 0
    assert s["latency_ms"]["max"] == pytest.approx(3.0)


def test_sequence_gaps_and_repeats() -> None:
    outs = _outputs(4)
    ins = [o + 0.001 for o in outs]
    s = sim_timing.summarize(outs, ins, [10, 11, 11, 14])
    assert s["seq_lost"] == 2  # 12 and 13 never reached the controller
    assert s["seq_repeats"] == 1
    assert s["no_command_periods"] == 0


def test_the_window_excludes_start_up_and_shutdown() -> None:
    outs = _outputs(20)
    # sparse set-up traffic before 100.04, one command a period in the window, then silence
    ins = [outs[1] + 0.001] + [outs[i] + 0.001 for i in range(5, 15)]
    whole = sim_timing.summarize(outs, ins, [None] * len(ins))
    assert whole["no_command_periods"] == 3  # outputs 2, 3, 4
    assert whole["periods"] == 14  # outputs 1..14; after the last input nothing counts
    window = sim_timing.summarize(outs, ins, [None] * len(ins), start=outs[5], end=outs[15])
    assert window["no_command_periods"] == 0
    assert window["periods"] == 10
    assert window["inputs"] == 10


def test_an_input_before_any_output_in_the_window_counts_for_the_first_output() -> None:
    outs = _outputs(3)
    ins = [outs[0] - 0.001, outs[1] + 0.002, outs[2] + 0.001]
    s = sim_timing.summarize(outs, ins, [None] * 3)
    assert s["periods"] == 3
    assert s["no_command_periods"] == 1  # output 0: its window [o0, o1) holds no input


def test_empty_and_bad_input() -> None:
    s = sim_timing.summarize(_outputs(3), [], [])
    assert s["periods"] == 0
    assert s["latency_ms"]["p99"] is None
    assert sim_timing.summarize([], [1.0], [None])["periods"] == 0
    with pytest.raises(ConfigError, match="sequence numbers"):
        sim_timing.summarize(_outputs(2), [1.0], [])
    with pytest.raises(ConfigError, match="input timestamps"):
        sim_timing.summarize(_outputs(2), [2.0, 1.0], [None, None])


# --- the hook in the RTDE session ------------------------------------------------------------


@pytest.fixture
def session_factory() -> Iterator[Any]:
    """RTDE sessions on a socket pair with a stand-in server (no controller, no threads)."""
    made: list[tuple[RtdeSession, socket.socket]] = []
    written: list[Any] = []
    server = SimpleNamespace(
        faults=FaultConfig(),
        controller=SimpleNamespace(write_inputs=written.append),
        drop_session=lambda s: None,
    )

    def make(sid: int) -> RtdeSession:
        ours, theirs = socket.socketpair()
        session = RtdeSession(server, ours, sid)  # type: ignore[arg-type]
        made.append((session, theirs))
        return session

    yield make
    sim_timing.disable()
    for session, theirs in made:
        session.close()
        theirs.close()


def _drive(session: RtdeSession) -> None:
    """One output package sent and one input package read, with a sequence number."""
    recipe = w.Recipe(["input_int_register_24", "input_double_register_24"], ["INT32", "DOUBLE"], 1)
    session.inputs[1] = recipe
    session.started = True
    assert session.send_nowait(b"\x00\x03U")
    session._on_data(recipe.encode([7, 0.5])[w.HEADER_SIZE :])  # the payload


def test_the_hook_is_off_by_default(session_factory: Any) -> None:
    sim_timing.disable()
    session = session_factory(1)
    assert session.timing is None
    _drive(session)  # the session works exactly as before
    assert session.stats.inputs_applied == 1
    assert sim_timing.report() == {"clock": "monotonic", "sessions": []}
    assert sim_timing.write() is None


def test_the_hook_records_and_writes(session_factory: Any, tmp_path: Path) -> None:
    path = tmp_path / "timing.json"
    sim_timing.enable(path)
    session = session_factory(3)
    assert session.timing is not None
    _drive(session)
    assert len(session.timing.outputs) == 1
    assert session.timing.seqs == [7]
    assert session.timing.inputs[0] >= session.timing.outputs[0]
    assert sim_timing.write() == path
    data = json.loads(path.read_text())
    (rec,) = data["sessions"]
    assert rec["sid"] == 3
    assert rec["seqs"] == [7]
    assert rec["summary"]["periods"] == 1
    assert rec["summary"]["seq_lost"] == 0
    with pytest.raises(ConfigError, match="does not exist"):
        sim_timing.enable(tmp_path / "missing" / "t.json")
