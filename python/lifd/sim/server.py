"""The simulated UR5e's network face: RTDE (30004), dashboard (29999), script ingest (30001-3).

`SimServer` wraps a `Controller` and listens on 127.0.0.1 only (every port overridable; 0
picks a free one, see `SimServer.ports`). What it does, per docs/rtde.md §4 and §10:

* RTDE: one independent session per connection, protocol v2 with v1 fallback, the
  controller version, text messages, output recipes (unknown names -> NOT_FOUND, frequency
  decimated from the controller tick, recipe id echoed), input recipes numbered 1..N per
  session in setup order (a field owned by another session -> IN_USE; ownership released on
  disconnect), start/pause, inputs applied at the next tick, EOF treated as pause + release.
  Where real controllers are [unverified] (docs/rtde.md §13) the simulator is permissive: input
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
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

from lifd.sim.controller import Controller, ControllerConfig
from lifd.sim.dashboard import DASHBOARD_WELCOME, MAX_LINE_BYTES, dashboard_reply
from lifd.sim.faults import FaultConfig
from lifd.sim.programs import SCRIPT_IDLE_S, ScriptAssembler, program_for_script
from lifd.sim.rtde import DelayLine, RtdeSession
from lifd.sim.state import RuntimeState, Snapshot

log = logging.getLogger("lifd.sim")

R = TypeVar("R")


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


# --- the server -------------------------------------------------------------------------------


class SimServer:
    """The simulated UR5e: a `Controller` behind RTDE, dashboard and script-ingest ports.

    Use as a context manager, or `start` / `close`::

        with SimServer(ServerConfig().with_free_ports()) as sim:
            port = sim.ports["rtde"]

    Args:
        config: ports, controller and fault options; None: the defaults (real ports).
        controller: the controller to serve; None builds one from ``config.controller`` (a
            task scene, `lifd.sim.task`, passes one driving its world's arm).
    """

    def __init__(
        self, config: ServerConfig | None = None, controller: Controller | None = None
    ) -> None:
        self.config = config or ServerConfig()
        self.faults = self.config.faults
        self.controller = controller or Controller(self.config.controller)
        self.ports: dict[str, int] = {}
        self.loaded_program = ""
        self.silent_until = 0.0
        self.delay_line = DelayLine(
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
        """Answer one command per line; a line over `MAX_LINE_BYTES` is refused and closes.

        Each received block is searched for newlines once (from where the previous search
        stopped), so a client trickling a long line costs linear time, and the buffer never
        holds more than one line's bound.
        """
        try:
            conn.sendall((DASHBOARD_WELCOME + "\n").encode())
            buf = bytearray()
            while not self._stop.is_set():
                data = conn.recv(4096)
                if not data:
                    break
                scanned = len(buf)
                buf += data
                start = 0
                while (end := buf.find(b"\n", max(start, scanned))) >= 0:
                    raw, start = bytes(buf[start:end]), end + 1
                    if len(raw) > MAX_LINE_BYTES:
                        self._refuse_line(conn)
                        return
                    line = raw.decode("utf-8", "replace").strip()
                    if not line:
                        continue
                    try:
                        reply = dashboard_reply(self, line)
                    except Exception:  # one bad command must not end the connection
                        log.exception("dashboard: command %r failed", line[:80])
                        reply = f"Failed to execute: {line}"
                    if reply is None:
                        conn.sendall(b"Disconnected\n")
                        return
                    conn.sendall((reply + "\n").encode())
                del buf[:start]
                if len(buf) > MAX_LINE_BYTES:
                    self._refuse_line(conn)
                    return
        except OSError:
            pass
        finally:
            self._untrack(conn)

    @staticmethod
    def _refuse_line(conn: socket.socket) -> None:
        """Answer an over-long line with an error, then close without a reset.

        What the client still sends is read and dropped for a moment (a lingering close), so
        the error line reaches it rather than being lost to a TCP reset.
        """
        conn.sendall(f"error: line longer than {MAX_LINE_BYTES} bytes; closing\n".encode())
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(0.2)
        deadline = time.monotonic() + 1.0
        with contextlib.suppress(OSError):
            while time.monotonic() < deadline and conn.recv(65536):
                pass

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
