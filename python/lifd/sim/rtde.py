"""RTDE sessions of the simulated controller: one `RtdeSession` per connection.

A session keeps its own protocol version, output recipe (rate, id), input recipes (ids 1..N
in setup order) and start state; input fields are owned per session through the server. The
tick thread calls `RtdeSession.on_tick` and never blocks on the socket: a package that cannot
be written at once is skipped and counted, so a slow client reads the newest state next.
"""

from __future__ import annotations

import contextlib
import heapq
import logging
import math
import random
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import ClassVar, Protocol

from lifd.control import rtde_wire as w
from lifd.control.rtde_wire import PackageType as T
from lifd.sim import timing as sim_timing
from lifd.sim.controller import Controller, realtime_thread
from lifd.sim.faults import FaultConfig
from lifd.sim.state import OUTPUT_GETTERS, Getter, Snapshot

log = logging.getLogger("lifd.sim")


class SessionHost(Protocol):
    """What a session needs of its server (`lifd.sim.server.SimServer` is one)."""

    controller: Controller
    faults: FaultConfig
    silent_until: float
    delay_line: DelayLine

    def claim_inputs(self, session: RtdeSession, names: Iterable[str]) -> set[str]:
        """Take the input fields ``names`` for ``session``; returns those owned by another."""
        ...

    def drop_session(self, session: RtdeSession) -> None:
        """Forget ``session`` and release its input fields."""
        ...


# --- RTDE sessions -----------------------------------------------------------------------------


@dataclass
class SessionStats:
    """Counters of one RTDE session."""

    outputs_sent: int = 0
    outputs_skipped: int = 0
    inputs_applied: int = 0
    inputs_dropped: int = 0
    protocol_errors: int = 0


class _Output:
    """A session's output recipe with its getters and rate."""

    def __init__(self, recipe: w.Recipe, frequency: float, rate: float) -> None:
        self.recipe = recipe
        self.getters: list[Getter] = [OUTPUT_GETTERS[n] for n in recipe.names]
        self.frequency = min(frequency, rate)
        self.rate = rate
        self.acc = 0.0
        self.restart()

    def restart(self) -> None:
        """The first tick after this sends, then one every rate / frequency ticks."""
        self.acc = self.rate - self.frequency

    def due(self) -> bool:
        self.acc += self.frequency
        if self.acc >= self.rate - 1e-9:
            self.acc -= self.rate
            return True
        return False

    def encode(self, snap: Snapshot) -> bytes:
        return self.recipe.encode([g(snap) for g in self.getters])


class RtdeSession:
    """One RTDE connection: its protocol version, recipes, start state and input fields."""

    def __init__(self, server: SessionHost, sock: socket.socket, sid: int) -> None:
        self.server = server
        self.sock = sock
        self.sid = sid
        self.version = 1
        self.output: _Output | None = None
        self.output_invalid = False
        self.inputs: dict[int, w.Recipe] = {}
        self.started = False
        self.stats = SessionStats()
        self._next_output_id = 1
        self._next_input_id = 1 + server.faults.input_id_offset
        self._lock = threading.Lock()
        self._pending = b""
        self._closed = False
        self._start_tick = 0
        self._outputs_due = 0
        self._held: list[bytes] = []
        self._inputs_seen = 0
        self.timing = sim_timing.recorder(sid)  # None unless timing is enabled
        self.thread = threading.Thread(target=self._serve, name=f"lifd-sim-rtde-{sid}", daemon=True)

    # -- sending --

    def _send(self, data: bytes) -> None:
        """A reply: blocking, after anything a tick left half-written."""
        with self._lock:
            if self._closed:
                return
            if self._pending:
                self.sock.sendall(self._pending)
                self._pending = b""
            self.sock.sendall(data)

    def _reply(self, point: str, ptype: int, payload: bytes = b"") -> None:
        if point in self.server.faults.text_at:
            self.text(f"simulated text message before the {point} reply", level=3)
        self._send(w.encode_package(ptype, payload))

    def text(self, message: str, level: int = 3) -> None:
        """Send a text message in this session's protocol version."""
        payload = w.encode_text_message(message, "lifd-sim", level, self.version)
        self._send(w.encode_package(T.TEXT_MESSAGE, payload))

    def send_nowait(self, data: bytes) -> bool:
        """Write output without blocking (tick thread); False when the package was skipped."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            if self._closed or not self.started:
                return False
            if self._pending:
                n = self.sock.send(self._pending, socket.MSG_DONTWAIT)
                self._pending = self._pending[n:]
                if self._pending:
                    return False
            try:
                n = self.sock.send(data, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return False
            if n < len(data):
                self._pending = data[n:]
            if self.timing is not None:
                self.timing.output_sent(time.monotonic())
            return True
        except OSError:
            return False
        finally:
            self._lock.release()

    # -- the tick side --

    def on_tick(self, snap: Snapshot) -> None:
        """Send this tick's output package if one is due (tick thread)."""
        out = self.output
        if not self.started or out is None or not out.due():
            return
        f = self.server.faults
        self._outputs_due += 1
        if f.silence_after is not None:  # counted in whole ticks, so it is exact
            dt = self.server.controller.tick_dt
            quiet = snap.tick - self._start_tick - round(f.silence_after / dt)
            if quiet >= 0 and (math.isinf(f.silence_for) or quiet < round(f.silence_for / dt)):
                return
        if self.server.silent_until > time.monotonic():
            return
        if f.output_skip_every and self._outputs_due % f.output_skip_every == 0:
            self.stats.outputs_skipped += 1
            return
        data = out.encode(snap)
        if f.output_burst > 1:
            self._held.append(data)
            if len(self._held) < f.output_burst:
                return
            data, self._held = b"".join(self._held), []
        if f.output_delay > 0 or f.output_jitter > 0:
            self.server.delay_line.push(self, data)
        elif self.send_nowait(data):
            self.stats.outputs_sent += 1
        else:
            self.stats.outputs_skipped += 1

    # -- the reader thread --

    def _serve(self) -> None:
        priority = self.server.controller.config.rt_priority
        realtime_thread(priority, f"RTDE session {self.sid} reader")
        reader = w.PackageReader()
        try:
            if "connect" in self.server.faults.text_at:
                self.text("simulated text message after connect", level=3)
            while not self._closed:
                data = self.sock.recv(65536)
                if not data:
                    break
                for pkg in reader.feed(data):
                    self._handle(pkg)
        except w.RtdeWireError as e:
            log.warning("RTDE session %d: %s; closing", self.sid, e)
        except OSError:
            pass
        finally:
            self.close()

    def _handle(self, pkg: w.Package) -> None:
        handler = self._handlers.get(pkg.type)
        if handler is None:
            self.stats.protocol_errors += 1
            self.text(f"unknown package type {pkg.type}", level=2)
            return
        try:
            handler(self, pkg.payload)
        except w.RtdeWireError as e:
            self.stats.protocol_errors += 1
            self.text(f"malformed {chr(pkg.type)} package: {e}", level=1)

    def _on_version(self, payload: bytes) -> None:
        requested = w.decode_protocol_version_request(payload)
        ok = requested in (1, 2) and not (requested == 2 and self.server.faults.reject_v2)
        # anything sent before the acceptance still follows the old version's layout
        self._reply("V", T.REQUEST_PROTOCOL_VERSION, w.encode_accepted(ok))
        if ok:
            self.version = requested

    def _on_urcontrol(self, payload: bytes) -> None:
        v = self.server.controller.config.controller_version
        self._reply("v", T.GET_URCONTROL_VERSION, w.encode_urcontrol_version(*v))

    def _on_text(self, payload: bytes) -> None:
        msg = w.decode_text_message(payload, self.version)
        log.info(
            "RTDE session %d says (%s, level %d): %s", self.sid, msg.source, msg.level, msg.message
        )

    def _on_setup_outputs(self, payload: bytes) -> None:
        frequency, names = w.decode_setup_outputs_request(payload, self.version)
        ctl = self.server.controller
        version = ctl.config.controller_version
        types = [self._output_type(n, version) for n in names]
        rate = ctl.series.frequency
        hz = rate if frequency is None else frequency
        valid = bool(names) and w.NOT_FOUND not in types and math.isfinite(hz) and hz > 0
        rid: int | None = None
        if valid:
            rid = self._next_output_id if self.version >= 2 else None
            self.output = _Output(w.Recipe(names, types, rid), hz, rate)
            self.output_invalid = False
            self._next_output_id += 1
        else:
            self.output = None
            self.output_invalid = True
        head = (rid if rid is not None else 0) if self.version >= 2 else None
        self._reply("O", T.CONTROL_PACKAGE_SETUP_OUTPUTS, w.encode_setup_reply(head, types))

    def _output_type(self, name: str, version: tuple[int, ...]) -> str:
        if name in self.server.faults.not_found:
            return w.NOT_FOUND
        return w.variable_type(name, "output", version) or w.NOT_FOUND

    def _on_setup_inputs(self, payload: bytes) -> None:
        names = w.decode_setup_inputs_request(payload)
        version = self.server.controller.config.controller_version
        f = self.server.faults
        types: list[str] = []
        for n in names:
            t = w.variable_type(n, "input", version)
            if n in f.not_found or t is None:
                types.append(w.NOT_FOUND)
            elif n in f.in_use:
                types.append(w.IN_USE)
            else:
                types.append(t)
        rid = 0
        if names and all(t in w.FIELD_TYPES for t in types):
            taken = self.server.claim_inputs(self, names)
            if taken:
                types = [w.IN_USE if n in taken else t for n, t in zip(names, types, strict=True)]
            else:
                rid = self._next_input_id & 0xFF
                self.inputs[rid] = w.Recipe(names, types, rid)
                self._next_input_id += 1
        self._reply("I", T.CONTROL_PACKAGE_SETUP_INPUTS, w.encode_setup_reply(rid, types))

    def _on_start(self, payload: bytes) -> None:
        ok = not self.output_invalid
        if ok:
            if self.output is not None:
                self.output.restart()
            self._start_tick = self.server.controller.latest.tick
            if self.server.faults.data_before_start_ack and self.output is not None:
                self._send(self.output.encode(self.server.controller.latest))
            self.started = True
        self._reply("S", T.CONTROL_PACKAGE_START, w.encode_accepted(ok))

    def _on_pause(self, payload: bytes) -> None:
        with self._lock:  # no output package may follow the acknowledgement
            was = self.started
            self.started = False
        if was and self.server.faults.data_before_pause_ack and self.output is not None:
            self._send(self.output.encode(self.server.controller.latest))
        self._reply("P", T.CONTROL_PACKAGE_PAUSE, w.encode_accepted(True))

    def _on_data(self, payload: bytes) -> None:
        if not payload:
            raise w.RtdeWireError("empty data package")
        recipe = self.inputs.get(payload[0])
        if recipe is None:
            raise w.RtdeWireError(f"no input recipe {payload[0]} in this session")
        values = recipe.unpack(payload)
        if self.timing is not None:
            self.timing.input_arrived(time.monotonic(), recipe.names, values)
        self._inputs_seen += 1
        every = self.server.faults.drop_input_every
        if every and self._inputs_seen % every == 0:
            self.stats.inputs_dropped += 1
            return
        self.server.controller.write_inputs(list(zip(recipe.names, values, strict=True)))
        self.stats.inputs_applied += 1

    _handlers: ClassVar[dict[int, Callable[[RtdeSession, bytes], None]]] = {
        T.REQUEST_PROTOCOL_VERSION: _on_version,
        T.GET_URCONTROL_VERSION: _on_urcontrol,
        T.TEXT_MESSAGE: _on_text,
        T.CONTROL_PACKAGE_SETUP_OUTPUTS: _on_setup_outputs,
        T.CONTROL_PACKAGE_SETUP_INPUTS: _on_setup_inputs,
        T.CONTROL_PACKAGE_START: _on_start,
        T.CONTROL_PACKAGE_PAUSE: _on_pause,
        T.DATA_PACKAGE: _on_data,
    }

    def close(self) -> None:
        """Close the connection: an implicit pause, and its input fields are released."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.started = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.sock.close()
        self.server.drop_session(self)


class DelayLine:
    """Sends delayed output packages at their due time, in order (one thread per server)."""

    def __init__(self, delay: float, jitter: float, seed: int) -> None:
        self.delay, self.jitter = delay, jitter
        self._rng = random.Random(seed)
        self._heap: list[tuple[float, int, RtdeSession, bytes]] = []
        self._last_due: dict[int, float] = {}
        self._seq = 0
        self._cv = threading.Condition()
        self._stop = False
        self.thread = threading.Thread(target=self._run, name="lifd-sim-delay", daemon=True)

    def push(self, session: RtdeSession, data: bytes) -> None:
        """Queue a session's package for its due time."""
        due = time.monotonic() + self.delay + self._rng.uniform(0.0, self.jitter)
        due = max(due, self._last_due.get(session.sid, 0.0))  # TCP keeps order
        self._last_due[session.sid] = due
        with self._cv:
            self._seq += 1
            heapq.heappush(self._heap, (due, self._seq, session, data))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cv.wait(timeout)
                if self._stop:
                    return
                _, _, session, data = heapq.heappop(self._heap)
            if session.send_nowait(data):
                session.stats.outputs_sent += 1
            else:
                session.stats.outputs_skipped += 1

    def close(self) -> None:
        """Stop the thread (queued packages are dropped)."""
        with self._cv:
            self._stop = True
            self._cv.notify()
