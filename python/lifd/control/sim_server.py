"""The simulated UR5e's network face: RTDE (30004), dashboard (29999), script ingest (30001-3).

`SimServer` wraps a `Controller` and listens on 127.0.0.1 only (every port overridable; 0
picks a free one, see `SimServer.ports`). What it does, per SPEC §4 and §10:

* RTDE: one independent session per connection, protocol v2 with v1 fallback, the
  controller version, text messages, output recipes (unknown names -> NOT_FOUND, frequency
  decimated from the controller tick, recipe id echoed), input recipes numbered 1..N per
  session in setup order (a field owned by another session -> IN_USE; ownership released on
  disconnect), start/pause, inputs applied at the next tick, EOF treated as pause + release.
  Where real controllers are [unverified] (SPEC §13) the simulator is permissive: input
  packages count before S, an O or I while started replaces the recipe, an output rate above
  the controller's is served at the controller's, and a malformed or unknown-id input package
  is answered with an error text message and ignored (the connection stays up).
* Dashboard: the commands ur_rtde and operators use (`DASHBOARD_HELP`), plus ``sim ...``
  commands to drive the fault switches of a running simulator from another process.
* Script ingest: a complete ``def ...: ... end`` block (or a bare one-line command) becomes a
  program; `sim_programs.program_for_script` picks the emulator.

The tick thread packs and sends every session's output package itself, without ever blocking
on a socket: a package that cannot be written at once is skipped (counted), so the newest
state is what a slow client reads next, as on a real controller.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import logging
import math
import random
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, TypeVar

from lifd.control import rtde_wire as w
from lifd.control.rtde_wire import PackageType as T
from lifd.control.sim_controller import (
    OUTPUT_GETTERS,
    Controller,
    ControllerConfig,
    Getter,
    RobotMode,
    RuntimeState,
    SafetyMode,
    Snapshot,
)
from lifd.control.sim_programs import OneTick, program_for_script
from lifd.errors import ConfigError

log = logging.getLogger("lifd.sim")

R = TypeVar("R")

HANDSHAKE_POINTS = frozenset({"connect", "V", "v", "O", "I", "S", "P"})
"""Where `FaultConfig.text_at` may put an unsolicited text message: after accepting the
connection, or before the reply to that request type."""


@dataclass(frozen=True)
class FaultConfig:
    """Fault injection switches (SPEC §10); the defaults inject nothing.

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


@dataclass(frozen=True)
class ServerConfig:
    """Where the simulator listens and what it simulates.

    Attributes:
        host: bind address (loopback by default; nothing else is reachable from outside).
        rtde_port: RTDE port (ur_rtde hard-codes 30004); 0 picks a free port.
        dashboard_port: dashboard port (ur_rtde hard-codes 29999); 0 picks a free port.
        script_ports: script ingest ports (ur_rtde uses 30003); 0 entries pick free ports.
        controller: the controller's options.
        faults: fault injection switches.
    """

    host: str = "127.0.0.1"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_ports: tuple[int, ...] = (30001, 30002, 30003)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)

    def with_free_ports(self) -> ServerConfig:
        """The same configuration on OS-chosen free ports."""
        return replace(
            self, rtde_port=0, dashboard_port=0, script_ports=(0,) * len(self.script_ports)
        )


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

    def __init__(self, server: SimServer, sock: socket.socket, sid: int) -> None:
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


class _DelayLine:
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
        with self._cv:
            self._stop = True
            self._cv.notify()


# --- dashboard ----------------------------------------------------------------------------------

DASHBOARD_WELCOME = "Connected: Universal Robots Dashboard Server"
DASHBOARD_HELP = (
    "PolyscopeVersion, get serial number, get robot model, is in remote control, robotmode, "
    "safetymode, safetystatus, programState, running, get loaded program, load <program>, "
    "play, pause, stop, power on, power off, brake release, unlock protective stop, "
    "close safety popup, close popup, popup <text>, restart safety, addToLog <text>, "
    "isProgramSaved, quit; sim protective_stop | estop | release_estop | runtime_state <n> | "
    "silence <s> | reset | timing | sessions | messages"
)


class _IdleProgram(OneTick):
    """What ``play`` runs for a program loaded by name: PLAYING until stopped, no motion."""

    def tick(self, ctl: Controller) -> bool:
        """Always alive."""
        return True


def _dashboard_reply(server: SimServer, line: str) -> str | None:
    """The dashboard's answer to one command line (None: close the connection)."""
    cmd = line.strip()
    low = cmd.lower()
    ctl = server.controller
    snap = ctl.latest
    if low == "quit":
        return None
    if low == "polyscopeversion":
        version = ctl.config.controller_version
        if version == ctl.series.version:
            return ctl.series.polyscope
        return f"URSoftware {'.'.join(map(str, version))} (lifd-sim)"
    if low == "get serial number":
        return ctl.series.serial
    if low == "get robot model":
        return "UR5"
    if low == "is in remote control":
        return "true"
    if low == "robotmode":
        return f"Robotmode: {RobotMode(snap.robot_mode).name}"
    if low == "safetymode":
        return f"Safetymode: {SafetyMode(snap.safety_mode).name}"
    if low == "safetystatus":
        return f"Safetystatus: {SafetyMode(snap.safety_mode).name}"
    if low == "programstate":
        name = {RuntimeState.PLAYING: "PLAYING", RuntimeState.PAUSED: "PAUSED"}.get(
            RuntimeState(snap.runtime_state), "STOPPED"
        )
        return f"{name} {snap.program or server.loaded_program or '<unnamed>'}"
    if low == "running":
        return (
            f"Program running: {'true' if snap.runtime_state == RuntimeState.PLAYING else 'false'}"
        )
    if low == "get loaded program":
        return (
            f"Loaded program: {server.loaded_program}"
            if server.loaded_program
            else "No program loaded"
        )
    if low == "isprogramsaved":
        return f"true {server.loaded_program or '<unnamed>'}"
    if low.startswith("load "):
        server.loaded_program = cmd[5:].strip()
        return f"Loading program: {server.loaded_program}"
    if low == "play":

        def play(c: Controller) -> bool:
            if c.play():
                return True
            if server.loaded_program and c.runtime_state == RuntimeState.STOPPED:
                return c.load_program(_IdleProgram(), server.loaded_program)
            return False

        return "Starting program" if server.call(play) else "Failed to execute: play"
    if low == "pause":
        return (
            "Pausing program"
            if server.call(Controller.pause_program)
            else "Failed to execute: pause"
        )
    if low == "stop":
        return "Stopped" if server.call(Controller.stop_program) else "Failed to execute: stop"
    if low == "power on":
        server.call(Controller.power_on)
        return "Powering on"
    if low == "power off":
        server.call(Controller.power_off)
        return "Powering off"
    if low == "brake release":
        server.call(Controller.brake_release)
        return "Brake releasing"
    if low == "unlock protective stop":
        if server.call(Controller.unlock_protective_stop):
            return "Protective stop releasing"
        return "Cannot unlock protective stop: the robot is not in a protective stop"
    if low == "close safety popup":
        return "closing safety popup"
    if low == "close popup":
        return "closing popup"
    if low.startswith("popup "):
        return "showing popup"
    if low.startswith("addtolog "):
        server.call(lambda c: c.message(cmd[9:]))
        return "Added log message"
    if low == "restart safety":
        server.call(_restart_safety)
        return "Restarting safety"
    if low == "help":
        return DASHBOARD_HELP
    if low.startswith("sim "):
        return _sim_command(server, cmd[4:].strip())
    return f"could not understand: '{cmd}'"


def _restart_safety(c: Controller) -> None:
    c.release_emergency_stop()
    c.unlock_protective_stop()
    c.power_off()


def _sim_command(server: SimServer, cmd: str) -> str:
    """The ``sim ...`` extension: fault switches and statistics for tests and operators."""
    word, _, arg = cmd.partition(" ")
    if word == "protective_stop":
        server.call(Controller.protective_stop)
    elif word == "estop":
        server.call(Controller.emergency_stop)
    elif word == "release_estop":
        server.call(Controller.release_emergency_stop)
    elif word == "runtime_state":
        server.call(lambda c: c.set_runtime_state(int(arg)))
    elif word == "silence":
        server.silence(float(arg))
    elif word == "reset":
        server.call(lambda c: c.reset_arm())
    elif word == "timing":
        return json.dumps(server.controller.timing())
    elif word == "sessions":
        return json.dumps(server.session_stats())
    elif word == "messages":
        return json.dumps(server.controller.messages[-20:])
    else:
        return f"could not understand: 'sim {cmd}'"
    return "ok"


# --- script ingest ----------------------------------------------------------------------------

SCRIPT_IDLE_S = 1.0
"""Idle time after which an unterminated program on a script port is taken as complete [s]."""
_BLOCK_OPEN = re.compile(r"^\s*(def|sec|thread)\s+\w+\s*\(.*\)\s*:\s*$|^\s*(if|while|for)\b.*:\s*$")
_BLOCK_END = re.compile(r"^\s*end\b")


def _strip_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[:i]
    return line


class ScriptAssembler:
    """Cuts a script-port byte stream into programs.

    A program is a top-level ``def``/``sec`` block through its matching ``end`` (nested
    ``if``/``while``/``for``/``thread`` blocks counted), with any comment lines before it; a
    top-level line outside any block is a one-line program of its own.
    """

    def __init__(self) -> None:
        self._buf = ""
        self._lines: list[str] = []
        self._depth = 0

    @property
    def partial(self) -> bool:
        """True while a block is open or text is buffered."""
        return self._depth > 0 or bool(self._buf.strip()) or bool(self._lines)

    def feed(self, text: str) -> list[str]:
        """Add text; return the programs it completed."""
        self._buf += text
        out: list[str] = []
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            code = _strip_comment(line).strip()
            self._lines.append(line)
            if not code:
                continue
            if _BLOCK_OPEN.match(code):
                self._depth += 1
            elif _BLOCK_END.match(code):
                self._depth = max(self._depth - 1, 0)
                if self._depth == 0:
                    out.append(self._take())
            elif self._depth == 0:
                out.append(self._take())
        return out

    def flush(self) -> str | None:
        """Whatever is buffered as a program (an unterminated block), or None."""
        if self._buf:
            self._lines.append(self._buf)
            self._buf = ""
        text = self._take()
        self._depth = 0
        return text if text.strip() else None

    def _take(self) -> str:
        text = "\n".join(self._lines) + "\n"
        self._lines = []
        return text


# --- the server -------------------------------------------------------------------------------


class SimServer:
    """The simulated UR5e: a `Controller` behind RTDE, dashboard and script-ingest ports.

    Use as a context manager, or `start` / `close`::

        with SimServer(ServerConfig().with_free_ports()) as sim:
            port = sim.ports["rtde"]

    Args:
        config: ports, controller and fault options; None: the defaults (real ports).
    """

    def __init__(self, config: ServerConfig | None = None) -> None:
        self.config = config or ServerConfig()
        self.faults = self.config.faults
        self.controller = Controller(self.config.controller)
        self.ports: dict[str, int] = {}
        self.loaded_program = ""
        self.silent_until = 0.0
        self.delay_line = _DelayLine(
            self.faults.output_delay, self.faults.output_jitter, self.faults.seed
        )
        self._sessions: list[RtdeSession] = []
        self._owners: dict[str, int] = {}
        self._lock = threading.Lock()
        self._next_sid = 1
        self._listeners: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._conns: set[socket.socket] = set()
        self._stop = threading.Event()
        self._started = False
        self._fired: set[str] = set()
        self._program_since: float | None = None

    # -- lifecycle --

    def __enter__(self) -> SimServer:
        """Start and return the server."""
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the server."""
        self.close()

    def start(self) -> None:
        """Bind every port, then start the controller and the accept threads."""
        if self._started:
            return
        cfg = self.config
        plan: list[tuple[str, int, Callable[[socket.socket], None]]] = [
            ("rtde", cfg.rtde_port, self._serve_rtde),
            ("dashboard", cfg.dashboard_port, self._serve_dashboard),
        ]
        plan += [(f"script{i}", p, self._serve_script) for i, p in enumerate(cfg.script_ports)]
        try:
            for name, port, handler in plan:
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind((cfg.host, port))
                sock.listen(8)
                sock.settimeout(0.1)
                self._listeners.append(sock)
                self.ports[name] = sock.getsockname()[1]
                self._spawn(f"lifd-sim-accept-{name}", self._accept_loop, sock, handler)
        except OSError:
            self.close()
            raise
        self._started = True
        if self.faults.output_delay > 0 or self.faults.output_jitter > 0:
            self.delay_line.thread.start()
        self.controller.add_listener(self._on_tick)
        self.controller.start()
        log.info(
            "simulated %s listening on %s: %s", self.controller.series.name, cfg.host, self.ports
        )

    def close(self) -> None:
        """Stop everything: sockets closed, threads joined (idempotent)."""
        self._stop.set()
        self.controller.close()
        self.controller.remove_listener(self._on_tick)
        for sock in self._listeners:
            with contextlib.suppress(OSError):
                sock.close()
        self._listeners = []
        for s in list(self._sessions):
            s.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        self.delay_line.close()
        current = threading.current_thread()
        for t in self._threads:
            if t is not current and t.is_alive():
                t.join(timeout=5.0)
        if self.delay_line.thread.is_alive():
            self.delay_line.thread.join(timeout=5.0)
        self._threads = []

    def _spawn(self, name: str, target: Callable[..., None], *args: object) -> threading.Thread:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()
        return t

    def _accept_loop(self, sock: socket.socket, handler: Callable[[socket.socket], None]) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            handler(conn)

    # -- helpers for other threads --

    def call(self, fn: Callable[[Controller], R], timeout: float = 2.0) -> R | None:
        """Run ``fn(controller)`` on the tick thread and return its result (None on timeout).

        Returns after the snapshot of that tick is published, so what RTDE sends next
        already shows the effect.
        """
        done = threading.Event()
        box: list[R] = []

        tick = [0]

        def action(c: Controller) -> None:
            try:
                box.append(fn(c))
            finally:
                tick[0] = c.ticks
                done.set()

        self.controller.submit(action)
        end = time.monotonic() + timeout
        done.wait(timeout)
        # return once the tick's snapshot (what RTDE sends next) shows the result
        while self.controller.latest.tick < tick[0] and time.monotonic() < end:
            time.sleep(0.0005)
        return box[0] if box else None

    def silence(self, seconds: float) -> None:
        """Stop every session's output stream for ``seconds`` (connections stay open)."""
        self.silent_until = time.monotonic() + seconds

    def session_stats(self) -> list[dict[str, Any]]:
        """Per open RTDE session: id, version, started, recipes, counters."""
        with self._lock:
            sessions = list(self._sessions)
        return [
            {
                "session": s.sid,
                "version": s.version,
                "started": s.started,
                "output": list(s.output.recipe.names) if s.output else None,
                "frequency": s.output.frequency if s.output else None,
                "inputs": {k: list(r.names) for k, r in s.inputs.items()},
                **vars(s.stats),
            }
            for s in sessions
        ]

    @property
    def session_count(self) -> int:
        """Open RTDE sessions."""
        return len(self._sessions)

    # -- RTDE bookkeeping --

    def claim_inputs(self, session: RtdeSession, names: Iterable[str]) -> set[str]:
        """Claim input fields for a session; returns those another session owns (none claimed)."""
        names = list(names)
        with self._lock:
            taken = {n for n in names if self._owners.get(n, session.sid) != session.sid}
            if not taken:
                for n in names:
                    self._owners[n] = session.sid
        return taken

    def drop_session(self, session: RtdeSession) -> None:
        """Forget a closed session and release its input fields."""
        with self._lock:
            self._sessions = [s for s in self._sessions if s is not session]
            self._owners = {n: o for n, o in self._owners.items() if o != session.sid}
            self._conns.discard(session.sock)

    def _serve_rtde(self, conn: socket.socket) -> None:
        with self._lock:
            session = RtdeSession(self, conn, self._next_sid)
            self._next_sid += 1
            self._sessions = [*self._sessions, session]
            self._conns.add(conn)
        self._threads = [x for x in self._threads if x.is_alive()] + [session.thread]
        session.thread.start()

    def _on_tick(self, snap: Snapshot) -> None:
        for s in self._sessions:
            s.on_tick(snap)
        self._timed_faults(snap)

    def _timed_faults(self, snap: Snapshot) -> None:
        f = self.faults
        up = snap.timestamp - self.controller.config.boot_offset
        if (
            f.protective_stop_at is not None
            and up >= f.protective_stop_at
            and "ps" not in self._fired
        ):
            self._fired.add("ps")
            self.controller.submit(Controller.protective_stop)
        if f.estop_at is not None and up >= f.estop_at and "estop" not in self._fired:
            self._fired.add("estop")
            self.controller.submit(Controller.emergency_stop)
        if f.program_stops_after is not None:
            if snap.runtime_state != RuntimeState.PLAYING:
                self._program_since = None
            elif self._program_since is None:
                self._program_since = snap.timestamp
            elif snap.timestamp - self._program_since >= f.program_stops_after:
                self._program_since = math.inf
                self.controller.submit(Controller.stop_program)

    # -- dashboard and script ports --

    def _track(self, conn: socket.socket) -> None:
        with self._lock:
            self._conns.add(conn)

    def _untrack(self, conn: socket.socket) -> None:
        with self._lock:
            self._conns.discard(conn)
        with contextlib.suppress(OSError):
            conn.close()

    def _serve_dashboard(self, conn: socket.socket) -> None:
        self._track(conn)
        self._spawn("lifd-sim-dashboard", self._dashboard_loop, conn)

    def _dashboard_loop(self, conn: socket.socket) -> None:
        try:
            conn.sendall((DASHBOARD_WELCOME + "\n").encode())
            buf = b""
            while not self._stop.is_set():
                data = conn.recv(4096)
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode("utf-8", "replace").strip()
                    if not line:
                        continue
                    reply = _dashboard_reply(self, line)
                    if reply is None:
                        conn.sendall(b"Disconnected\n")
                        return
                    conn.sendall((reply + "\n").encode())
        except OSError:
            pass
        finally:
            self._untrack(conn)

    def _serve_script(self, conn: socket.socket) -> None:
        self._track(conn)
        self._spawn("lifd-sim-script", self._script_loop, conn)

    def _script_loop(self, conn: socket.socket) -> None:
        assembler = ScriptAssembler()
        conn.settimeout(0.2)
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    # a sender that leaves its last block (or line) open for a second
                    if assembler.partial and time.monotonic() - last > SCRIPT_IDLE_S:
                        text = assembler.flush()
                        if text:
                            log.warning("script port: unterminated program taken as complete")
                            self._run_script(text)
                    continue
                last = time.monotonic()
                if not data:
                    break
                for text in assembler.feed(data.decode("utf-8", "replace")):
                    self._run_script(text)
        except OSError:
            pass
        finally:
            text = assembler.flush()
            if text:
                self._run_script(text)
            self._untrack(conn)

    def _run_script(self, text: str) -> None:
        program, name = program_for_script(text)
        log.info(
            "script port: program %s (%d lines, %s)", name, text.count("\n"), type(program).__name__
        )
        if self.faults.script_never_runs:
            self.controller.submit(lambda c: c.message(f"program {name} received, not run (fault)"))
            return
        self.controller.submit(lambda c: c.load_program(program, name))
