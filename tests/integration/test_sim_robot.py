"""The simulated UR5e against clients: ur_rtde (written by others) and our own wire client.

ur_rtde hard-codes ports 30004 / 30003 / 29999 and its constructors hold the GIL while they
wait for the controller, so those tests run the simulator as a subprocess on the fixed ports
(serially). The wire-level tests run it in-process on free ports. Every server is closed by
its fixture, and the in-process fixture checks that no simulator thread outlives it.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lifd.control import rtde_wire as w
from lifd.control.rtde_wire import PackageType as T
from lifd.envs.ur5e import model as ur5e
from lifd.sim.controller import ControllerConfig
from lifd.sim.faults import FaultConfig
from lifd.sim.server import ServerConfig, SimServer
from lifd.sim.state import CB3, RuntimeState

pytestmark = pytest.mark.robot

HOST = "127.0.0.1"
HOME = np.asarray(ur5e.HOME_Q)


# --- our wire-level client --------------------------------------------------------------------


class WireClient:
    """A minimal RTDE client on `rtde_wire`, strict about what arrives."""

    def __init__(self, port: int, timeout: float = 3.0) -> None:
        self.sock = socket.create_connection((HOST, port), timeout=timeout)
        self.reader = w.PackageReader()
        self.queue: deque[w.Package] = deque()
        self.texts: list[w.TextMessage] = []
        self.early: list[bytes] = []  # data packages that came while waiting for a reply
        self.version = 1
        self.output: w.Recipe | None = None
        self.inputs: dict[int, w.Recipe] = {}
        self.reads: list[int] = []  # packages per recv() call
        self.stale: list[bytes] = []

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()

    def send(self, ptype: int, payload: bytes = b"") -> None:
        self.sock.sendall(w.encode_package(ptype, payload))

    def recv(self) -> w.Package:
        while not self.queue:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("server closed the connection")
            pkgs = self.reader.feed(data)
            self.reads.append(len(pkgs))
            self.queue.extend(pkgs)
        return self.queue.popleft()

    def expect(self, ptype: int) -> bytes:
        while True:
            pkg = self.recv()
            if pkg.type == ptype:
                return pkg.payload
            if pkg.type == T.TEXT_MESSAGE:
                self.texts.append(w.decode_text_message(pkg.payload, self.version))
            elif pkg.type == T.DATA_PACKAGE:
                self.early.append(pkg.payload)
            else:
                raise AssertionError(f"expected {chr(ptype)}, got {chr(pkg.type)}")

    def request(self, ptype: int, payload: bytes = b"") -> bytes:
        self.send(ptype, payload)
        return self.expect(ptype)

    def negotiate(self, version: int = 2) -> bool:
        ok = w.decode_accepted(
            self.request(T.REQUEST_PROTOCOL_VERSION, w.encode_protocol_version_request(version))
        )
        if ok:
            self.version = version
        return ok

    def controller_version(self) -> tuple[int, int, int, int]:
        return w.decode_urcontrol_version(self.request(T.GET_URCONTROL_VERSION))

    def setup_outputs(self, names: list[str], frequency: float = 500.0):
        freq = frequency if self.version >= 2 else None
        payload = self.request(
            T.CONTROL_PACKAGE_SETUP_OUTPUTS, w.encode_setup_outputs_request(names, freq)
        )
        rid, types = w.decode_setup_reply(payload, with_id=self.version >= 2)
        if all(t in w.FIELD_TYPES for t in types):
            self.output = w.Recipe(names, types, rid)
        return rid, types

    def setup_inputs(self, names: list[str]):
        payload = self.request(T.CONTROL_PACKAGE_SETUP_INPUTS, w.encode_setup_inputs_request(names))
        rid, types = w.decode_setup_reply(payload, with_id=True)
        if all(t in w.FIELD_TYPES for t in types):
            assert rid is not None
            self.inputs[rid] = w.Recipe(names, types, rid)
        return rid, types

    def start(self) -> bool:
        return w.decode_accepted(self.request(T.CONTROL_PACKAGE_START))

    def pause(self) -> bool:
        ok = w.decode_accepted(self.request(T.CONTROL_PACKAGE_PAUSE))
        self.stale = self.early  # in flight before the acknowledgement: dropped, as URCL does
        self.early = []
        return ok

    def data(self) -> dict:
        assert self.output is not None
        if self.early:
            return self.output.unpack_dict(self.early.pop(0))
        return self.output.unpack_dict(self.expect(T.DATA_PACKAGE))

    def newest(self) -> dict:
        """Drop every package already here (as clients must), then return the next one."""
        self.early.clear()
        self.sock.setblocking(False)
        try:
            while data := self.sock.recv(65536):
                self.queue.extend(self.reader.feed(data))
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(3.0)
        for pkg in self.queue:
            if pkg.type == T.TEXT_MESSAGE:
                self.texts.append(w.decode_text_message(pkg.payload, self.version))
        self.queue.clear()
        return self.data()

    def write(self, rid: int, values: list) -> None:
        self.sock.sendall(self.inputs[rid].encode(values))


@pytest.fixture
def make_sim() -> Iterator:
    """In-process simulators on free ports; all closed (and their threads gone) afterwards."""
    servers: list[SimServer] = []
    clients: list[WireClient] = []

    def make(faults: FaultConfig | None = None, **controller) -> SimServer:
        cfg = ServerConfig(
            controller=ControllerConfig(**controller), faults=faults or FaultConfig()
        ).with_free_ports()
        sim = SimServer(cfg)
        sim.start()
        servers.append(sim)
        return sim

    def client(sim: SimServer, version: int | None = 2) -> WireClient:
        c = WireClient(sim.ports["rtde"])
        clients.append(c)
        if version is not None:
            assert c.negotiate(version)
        return c

    make.client = client  # type: ignore[attr-defined]
    yield make
    for c in clients:
        c.close()
    for s in servers:
        s.close()
    left = [t.name for t in threading.enumerate() if t.name.startswith("lifd-sim")]
    assert not left, f"threads outlived the simulator: {left}"


def wait_for(cond, timeout: float = 3.0, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def dashboard(port: int, *commands: str) -> list[str]:
    with socket.create_connection((HOST, port), timeout=3.0) as s:
        f = s.makefile("rw", newline="\n")
        assert f.readline().startswith("Connected: Universal Robots Dashboard Server")
        out = []
        for cmd in commands:
            f.write(cmd + "\n")
            f.flush()
            out.append(f.readline().rstrip("\n"))
        return out


# --- wire-level conformance (in-process, free ports) ------------------------------------------


def test_handshake_v2_decimated_stream_and_ids(make_sim):
    sim = make_sim()
    c = make_sim.client(sim)
    assert c.controller_version() == (5, 11, 1, 108318)
    rid, types = c.setup_outputs(
        ["timestamp", "actual_q", "robot_mode", "runtime_state", "joint_mode", "payload_cog"],
        125.0,
    )
    assert rid == 1
    assert types == ["DOUBLE", "VECTOR6D", "INT32", "UINT32", "VECTOR6INT32", "VECTOR3D"]
    assert c.start()
    rows = [c.data() for _ in range(12)]
    ts = np.array([r["timestamp"] for r in rows])
    assert ts[0] >= 40.0
    np.testing.assert_allclose(np.diff(ts), 0.008, atol=1e-9)  # 125 Hz out of 500 Hz ticks
    ticks = (ts - 100.0) / 0.002
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)  # boot + ticks x tick
    np.testing.assert_allclose(rows[-1]["actual_q"], HOME)
    assert rows[-1]["robot_mode"] == 7
    assert rows[-1]["joint_mode"] == (253,) * 6
    assert c.pause()
    # a second output setup gets the next id, which the stream then echoes
    rid2, _ = c.setup_outputs(["timestamp"], 500.0)
    assert rid2 == 2
    assert c.start()
    assert c.output is not None
    assert c.data()["timestamp"] > ts[-1]


def test_not_found_names_the_field_and_blocks_start(make_sim):
    sim = make_sim(faults=FaultConfig(not_found=frozenset({"actual_TCP_force"})))
    c = make_sim.client(sim)
    rid, types = c.setup_outputs(["timestamp", "no_such_variable", "actual_TCP_force"])
    assert rid == 0
    assert types == ["DOUBLE", "NOT_FOUND", "NOT_FOUND"]
    assert not c.start()
    rid, types = c.setup_inputs(["input_int_register_1", "actual_q"])  # output-only name
    assert (rid, types) == (0, ["INT32", "NOT_FOUND"])
    cb3 = make_sim(series=CB3)
    c3 = make_sim.client(cb3)
    assert c3.controller_version()[0] == 3
    _, types = c3.setup_outputs(["ft_raw_wrench", "payload_inertia"], 125.0)
    assert types == ["NOT_FOUND", "VECTOR6D"]  # ft_raw_wrench is e-Series 5.9+ only


def test_input_ids_ownership_in_use_and_release(make_sim):
    sim = make_sim(faults=FaultConfig(in_use=frozenset({"input_int_register_3"})))
    a, b = make_sim.client(sim), make_sim.client(sim)
    assert a.setup_inputs(["input_int_register_24", "input_double_register_24"]) == (
        1,
        ["INT32", "DOUBLE"],
    )
    assert a.setup_inputs(["input_int_register_24"]) == (2, ["INT32"])  # same session: fine
    assert b.setup_inputs(["input_double_register_30", "input_int_register_24"]) == (
        0,
        ["DOUBLE", "IN_USE"],
    )
    assert b.setup_inputs(["input_int_register_25"]) == (1, ["INT32"])  # failures take no id
    assert b.setup_inputs(["input_int_register_3"]) == (0, ["IN_USE"])  # "fieldbus" owned
    a.close()
    assert wait_for(lambda: sim.session_count == 1)
    assert b.setup_inputs(["input_int_register_24"]) == (2, ["INT32"])  # released on EOF


def test_inputs_reach_the_controller(make_sim):
    sim = make_sim()
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp", "input_int_register_30", "input_double_register_30"], 500.0)
    rid, _ = c.setup_inputs(["input_int_register_30", "input_double_register_30"])
    assert c.start()
    before = c.data()
    c.write(rid, [42, 1.5])
    for _ in range(200):
        row = c.data()
        if row["input_int_register_30"] == 42:
            break
    assert row["input_double_register_30"] == 1.5
    assert row["timestamp"] > before["timestamp"]
    # a package for a recipe the session does not have is refused with a text message
    c.sock.sendall(w.encode_package(T.DATA_PACKAGE, b"\x09\x00\x00\x00\x01"))
    assert wait_for(lambda: sim.session_stats()[0]["protocol_errors"] == 1)


def test_v1_fallback_when_v2_is_rejected(make_sim):
    sim = make_sim(faults=FaultConfig(reject_v2=True, text_at=frozenset({"S"})))
    c = make_sim.client(sim, version=None)
    assert not c.negotiate(2)
    assert c.negotiate(1)
    rid, types = c.setup_outputs(["timestamp", "actual_q"])
    assert rid is None  # v1: no id byte
    assert types == ["DOUBLE", "VECTOR6D"]
    assert c.start()
    assert c.texts
    assert c.texts[0].source == ""  # the v1 text layout
    assert c.output is not None
    assert c.output.size == 56  # v1 data: no id byte
    ts = [c.data()["timestamp"] for _ in range(6)]
    np.testing.assert_allclose(np.diff(ts), 0.002, atol=1e-9)  # v1 streams at the tick rate


def test_text_message_at_every_handshake_point(make_sim):
    points = frozenset({"connect", "V", "v", "O", "I", "S", "P"})
    sim = make_sim(faults=FaultConfig(text_at=points))
    c = make_sim.client(sim)
    assert c.controller_version() == (5, 11, 1, 108318)
    assert c.setup_outputs(["timestamp"], 100.0)[0] == 1
    assert c.setup_inputs(["input_int_register_40"])[0] == 1
    assert c.start()
    c.data()
    assert c.pause()
    assert len(c.texts) == 7
    # before V is accepted the v1 layout rules (no source); after it, v2
    assert [t.source for t in c.texts[:2]] == ["", ""]
    assert all(t.source == "lifd-sim" for t in c.texts[2:])


def test_data_before_start_and_pause_acks(make_sim):
    sim = make_sim(faults=FaultConfig(data_before_start_ack=True, data_before_pause_ack=True))
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp"], 10.0)
    assert c.start()
    assert len(c.early) == 1  # a U arrived before the S acknowledgement
    c.early.clear()
    assert c.pause()
    assert len(c.stale) >= 1


def test_output_skips_and_bursts(make_sim):
    sim = make_sim(faults=FaultConfig(output_skip_every=2, output_burst=3))
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp"], 500.0)
    assert c.start()
    ts = [c.data()["timestamp"] for _ in range(12)]
    np.testing.assert_allclose(np.diff(ts), 0.004, atol=1e-9)  # every second package dropped
    assert max(c.reads) >= 3  # three packages merged into one write
    assert wait_for(lambda: sim.session_stats()[0]["outputs_skipped"] >= 6)


def test_output_delay_keeps_order(make_sim):
    sim = make_sim(faults=FaultConfig(output_delay=0.05, output_jitter=0.01))
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp"], 250.0)
    t0 = time.monotonic()
    assert c.start()
    ts = [c.data()["timestamp"] for _ in range(20)]
    assert time.monotonic() - t0 >= 0.05
    assert all(b > a for a, b in itertools.pairwise(ts))


def _drain(c: WireClient) -> None:
    while True:
        c.data()


def test_stream_silence_and_runtime_silence(make_sim):
    sim = make_sim(faults=FaultConfig(silence_after=0.04, silence_for=0.2))
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp"], 500.0)
    assert c.start()
    ts = [c.data()["timestamp"] for _ in range(40)]
    gaps = np.diff(ts)
    assert gaps.max() == pytest.approx(0.2 + 0.002, abs=1e-9)  # 0.2 s of controller time
    sim.silence(0.3)
    t0 = time.monotonic()
    c.sock.settimeout(0.15)
    with pytest.raises(TimeoutError):
        _drain(c)
    c.sock.settimeout(3.0)
    c.data()
    assert time.monotonic() - t0 >= 0.25
    assert sim.session_count == 1  # the connection stayed open


def test_drop_inputs_and_wrong_input_ids(make_sim):
    sim = make_sim(faults=FaultConfig(drop_input_every=1, input_id_offset=1))
    c = make_sim.client(sim)
    c.setup_outputs(["input_int_register_31"], 500.0)
    rid, _ = c.setup_inputs(["input_int_register_31"])
    assert rid == 2  # a controller that numbers from 2
    assert c.start()
    for _ in range(5):
        c.write(rid, [7])
    time.sleep(0.05)
    assert c.data()["input_int_register_31"] == 0
    assert wait_for(lambda: sim.session_stats()[0]["inputs_dropped"] == 5)


def test_dashboard_safety_and_power(make_sim):
    sim = make_sim()
    port = sim.ports["dashboard"]
    c = make_sim.client(sim)
    c.setup_outputs(["safety_mode", "safety_status_bits", "robot_mode", "speed_scaling"], 500.0)
    assert c.start()
    replies = dashboard(
        port,
        "PolyscopeVersion",
        "get serial number",
        "is in remote control",
        "robotmode",
        "sim protective_stop",
        "safetystatus",
    )
    assert replies == [
        "URSoftware 5.11.1.108318 (Nov 23 2021)",
        "20185500000",
        "true",
        "Robotmode: RUNNING",
        "ok",
        "Safetystatus: PROTECTIVE_STOP",
    ]
    row = c.newest()
    assert row["safety_mode"] == 3
    assert row["safety_status_bits"] & (1 << 2)
    assert row["speed_scaling"] == 0.0
    assert dashboard(port, "unlock protective stop", "safetymode") == [
        "Protective stop releasing",
        "Safetymode: NORMAL",
    ]
    assert dashboard(port, "sim estop", "robotmode", "safetystatus") == [
        "ok",
        "Robotmode: POWER_OFF",
        "Safetystatus: ROBOT_EMERGENCY_STOP",
    ]
    assert c.newest()["safety_status_bits"] & (1 << 7)
    assert dashboard(port, "sim release_estop", "power on", "robotmode", "brake release") == [
        "ok",
        "Powering on",
        "Robotmode: IDLE",
        "Brake releasing",
    ]
    assert c.newest()["robot_mode"] == 7
    assert dashboard(port, "stop", "nonsense")[1] == "could not understand: 'nonsense'"
    assert json.loads(dashboard(port, "sim timing")[0])["ticks"] > 0


def upload(port: int, text: str) -> None:
    with socket.create_connection((HOST, port), timeout=3.0) as s:
        s.sendall(text.encode())


LIFD = (
    "# lifd_servo v1 base=24\n"
    "def lifd_servo():\n"
    '  rtde_set_watchdog("input_int_register_24", 10, "stop")\n'
    "  while True:\n"
    "    sync()\n"
    "  end\n"
    "end\n"
)


def test_lifd_servo_program_over_the_wire(make_sim):
    sim = make_sim(series=CB3, physics="dynamic")
    c = make_sim.client(sim)
    c.setup_outputs(
        [
            "timestamp",
            "runtime_state",
            "actual_q",
            "target_q",
            "output_int_register_24",
            "output_int_register_25",
            "output_double_register_24",
        ],
        125.0,
    )
    names = ["input_int_register_24", "input_int_register_25"]
    names += [f"input_double_register_{i}" for i in range(24, 34)]
    rid, _ = c.setup_inputs(names)
    assert c.start()
    upload(sim.ports["script2"], LIFD)
    assert wait_for(lambda: c.data()["runtime_state"] == RuntimeState.PLAYING)
    echo_lag = []
    q = HOME.copy()
    for seq in range(1, 126):  # 1 s at 125 Hz, clocked by the controller's packages
        row = c.data()
        if row["output_int_register_25"] > 0:
            echo_lag.append(seq - 1 - row["output_int_register_25"])
        q[0] = HOME[0] + 0.2 * math.sin(math.pi * seq / 125)
        c.write(rid, [seq, 1, *q, 0.008, 0.1, 300.0, 4.0])
    assert row["output_int_register_24"] == 2  # servoing
    # consumed at the next tick: the echo trails what was sent by about one package (more
    # only while this test process itself falls behind the stream)
    assert np.median(echo_lag) <= 2
    assert min(echo_lag) >= 0
    assert abs(row["actual_q"][0] - row["target_q"][0]) < 1e-3  # dynamic tracking
    assert row["output_double_register_24"] <= row["timestamp"]
    # the client stops: the 10 Hz watchdog stops the program
    t_last = row["timestamp"]
    while row["runtime_state"] == RuntimeState.PLAYING:
        row = c.data()
    assert 0.1 <= row["timestamp"] - t_last <= 0.13
    assert row["output_int_register_24"] == 0


def test_other_programs_and_program_faults(make_sim):
    sim = make_sim(faults=FaultConfig(program_stops_after=0.1))
    c = make_sim.client(sim)
    c.setup_outputs(["timestamp", "runtime_state"], 500.0)
    assert c.start()
    upload(sim.ports["script0"], 'def hello():\n  textmsg("hi")\nend\n')
    states = [c.data()["runtime_state"] for _ in range(100)]
    assert states.count(RuntimeState.PLAYING) == 1  # one tick, then stopped
    upload(sim.ports["script1"], LIFD)
    assert wait_for(lambda: c.data()["runtime_state"] == RuntimeState.PLAYING)
    t0 = c.data()["timestamp"]
    row = c.data()
    while row["runtime_state"] == RuntimeState.PLAYING:
        row = c.data()
    assert row["timestamp"] - t0 < 0.15  # program_stops_after (the watchdog needs 0.1 s too)
    never = make_sim(faults=FaultConfig(script_never_runs=True))
    upload(never.ports["script2"], LIFD)
    assert wait_for(lambda: any("not run" in m for m in never.controller.messages))
    assert never.controller.latest.runtime_state == RuntimeState.STOPPED


def test_timed_protective_stop(make_sim):
    sim = make_sim(faults=FaultConfig(protective_stop_at=0.05))
    c = make_sim.client(sim)
    c.setup_outputs(["safety_mode"], 500.0)
    assert c.start()
    assert wait_for(lambda: c.data()["safety_mode"] == 3)


# --- ur_rtde (subprocess on the fixed ports) ---------------------------------------------------

try:
    import rtde_control
    import rtde_receive
except ImportError:  # the wire-level tests above still run
    rtde_control = rtde_receive = None

needs_ur_rtde = pytest.mark.skipif(rtde_receive is None, reason="ur-rtde is not installed")

UR_PORTS = (30004, 29999, 30001, 30002, 30003)


class UrSim:
    """One simulator subprocess on ur_rtde's ports, restarted when another mode is asked for."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen[str] | None = None
        self.args: tuple[str, ...] = ()

    def ensure(self, *args: str) -> None:
        if self.proc is not None and self.args == args and self.proc.poll() is None:
            return
        self.stop()
        busy = [p for p in UR_PORTS if not _port_free(p)]
        if busy:
            pytest.fail(f"ur_rtde's fixed ports are taken by another process: {busy}")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lifd.cli.sim_robot_cmd", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        self.args = args
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if "listening" not in line:
            self.stop()
            pytest.fail(f"the simulator did not start: {line!r}")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.proc = None

    def sessions(self) -> list[dict]:
        return json.loads(dashboard(29999, "sim sessions")[0])


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


@pytest.fixture(scope="module")
def ur_sim() -> Iterator[UrSim]:
    sim = UrSim()
    yield sim
    sim.stop()


@contextlib.contextmanager
def receive(*args) -> Iterator:
    r = rtde_receive.RTDEReceiveInterface(HOST, *args)
    try:
        assert r.isConnected()
        yield r
    finally:
        r.disconnect()


@contextlib.contextmanager
def control() -> Iterator:
    c = rtde_control.RTDEControlInterface(HOST)
    try:
        assert c.isConnected()
        assert c.isProgramRunning()
        yield c
    finally:
        with contextlib.suppress(RuntimeError):
            c.stopScript()
        c.disconnect()


def _near(q, goal, atol: float = 1e-9) -> bool:
    return bool(np.allclose(q, goal, rtol=0.0, atol=atol))


def _check_clock(r, tick: float) -> None:
    ts = []
    for _ in range(5):
        ts.append(r.getTimestamp())
        time.sleep(0.03)
    assert ts[0] >= 40.0
    assert ts[-1] > ts[0]
    ticks = (np.array(ts) - 100.0) / tick
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)


def _check_state(r) -> None:
    q = np.array(r.getActualQ())
    pose = ur5e.matrix_to_ur_pose(ur5e.dh_forward(q, (0, 0, ur5e.GRIPPER_PINCH_Z, 0, 0, 0)))
    np.testing.assert_allclose(r.getActualTCPPose(), pose, atol=1e-9)
    assert r.getRobotMode() == 7
    assert r.getSafetyMode() == 1
    assert r.getSafetyStatusBits() & 1


@needs_ur_rtde
def test_ur_rtde_receive_default_recipe_eseries(ur_sim):
    ur_sim.ensure("--frequency", "500")
    with receive() as r:
        _check_clock(r, 0.002)
        _check_state(r)
        (s,) = ur_sim.sessions()
        assert len(s["output"]) == 58
        assert "ft_raw_wrench" in s["output"]
        assert s["frequency"] == 500.0
    assert wait_for(lambda: ur_sim.sessions() == [])


@needs_ur_rtde
def test_ur_rtde_receive_custom_recipe(ur_sim):
    ur_sim.ensure("--frequency", "500")
    with receive(125.0, ["timestamp", "actual_q", "actual_TCP_pose"]) as r:
        _check_clock(r, 0.002)
        np.testing.assert_allclose(r.getActualQ(), HOME, atol=1e-9)
        (s,) = ur_sim.sessions()
        assert s["output"] == ["timestamp", "actual_q", "actual_TCP_pose"]
        assert s["frequency"] == 125.0


@needs_ur_rtde
def test_ur_rtde_control_servoj_servol_servostop_movej_stopscript(ur_sim):
    ur_sim.ensure("--frequency", "500")
    with control() as c, receive() as r:
        q0 = np.array(r.getActualQ())
        # servoJ for 2 s: joint 0 along a sine, paced by ur_rtde's own 500 Hz period
        t0 = time.monotonic()
        calls, worst = 0, 0.0
        while (t := time.monotonic() - t0) < 2.0:
            start = c.initPeriod()
            q = q0.copy()
            q[0] += 0.2 * math.sin(math.pi * t)
            assert c.servoJ(q.tolist(), 0.5, 0.5, 0.002, 0.1, 300)
            if t > 0.5:
                worst = max(worst, abs(r.getActualQ()[0] - q[0]))
            calls += 1
            c.waitPeriod(start)
        assert calls > 100  # ur_rtde's own pacing (500 Hz on an idle machine)
        assert 0.005 < worst < 0.2  # it follows, with the lag of lookahead 0.1 s
        assert c.servoStop(4.0)
        assert wait_for(lambda: max(map(abs, r.getActualQd())) == 0.0)
        # servoL: the TCP rises 2 cm over 0.5 s
        pose0 = np.array(r.getActualTCPPose())
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < 0.5:
            start = c.initPeriod()
            p = pose0.copy()
            p[2] += 0.04 * t
            assert c.servoL(p.tolist(), 0.5, 0.5, 0.002, 0.1, 300)
            c.waitPeriod(start)
        time.sleep(0.5)  # no new target: servoj settles on the last one (0.1 s lookahead lag)
        assert c.servoStop(4.0)
        pose1 = np.array(r.getActualTCPPose())
        assert pose1[2] - pose0[2] == pytest.approx(0.02, abs=0.002)
        np.testing.assert_allclose(pose1[:2], pose0[:2], atol=1e-3)
        # moveJ back home: blocking, returns when done
        assert c.moveJ(HOME.tolist(), 1.05, 1.4)
        assert wait_for(lambda: _near(r.getActualQ(), HOME))
        c.stopScript()
        assert not c.isProgramRunning()
        assert wait_for(lambda: r.getRuntimeState() == RuntimeState.STOPPED)


@needs_ur_rtde
def test_ur_rtde_three_concurrent_sessions(ur_sim):
    ur_sim.ensure("--frequency", "500")
    goal = HOME + np.array([0.3, -0.2, 0.2, 0.1, -0.1, 0.4])
    with receive() as r1, control() as c, receive() as r2:
        assert len(ur_sim.sessions()) == 3
        # a second control interface finds the command registers owned by the first
        with pytest.raises(RuntimeError, match="already in use"):
            rtde_control.RTDEControlInterface(HOST)
        assert wait_for(lambda: len(ur_sim.sessions()) == 3)
        assert c.moveJ(goal.tolist(), 1.5, 2.0)
        assert wait_for(lambda: _near(r1.getActualQ(), goal))  # receivers lag a package or two
        assert wait_for(lambda: _near(r2.getActualQ(), goal))
        assert c.moveJ(HOME.tolist(), 1.5, 2.0)
        assert abs(r1.getTimestamp() - r2.getTimestamp()) < 0.1
    assert wait_for(lambda: ur_sim.sessions() == [])


@needs_ur_rtde
def test_ur_rtde_cb3(ur_sim):
    ur_sim.ensure("--frequency", "125", "--servoj", "dynamic")
    with receive() as r:
        _check_clock(r, 0.008)
        _check_state(r)
        (s,) = ur_sim.sessions()
        assert len(s["output"]) == 57
        assert "ft_raw_wrench" not in s["output"]
        assert s["frequency"] == 125.0
        with control() as c:
            q = HOME.copy()
            q[5] += 0.3
            assert c.moveJ(q.tolist(), 1.05, 1.4)
            assert wait_for(lambda: _near(r.getActualQ(), q, 2e-3))  # computed-torque tracking
