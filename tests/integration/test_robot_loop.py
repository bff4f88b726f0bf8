"""Our Rust control loop against the simulated UR5e (subprocess on the fixed ports).

Covers docs/rtde.md §11.5-6: the commanded stream never exceeds the velocity, acceleration and jerk
limits (finite differences over the recorded ticks), waypoints arrive within one period of
their time, and every fault behaves as specified (protective stop, program stopped, stream
silence, the program's watchdog when the client dies, refused recipe fields, bad targets).
The simulator runs as a subprocess (its own process, as a real controller would be) on ports
the OS picks, so these tests do not collide with another simulator on the fixed ports.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lifd.control.robot import ControlLimits, UR5eController
from lifd.errors import InvalidInputError, NonFiniteError, RobotFaultError

pytestmark = pytest.mark.robot

HOST = "127.0.0.1"
PORTS: dict[str, int] = {}
"""The running simulator's ports: rtde, dashboard, script."""
LIMITS = ControlLimits()
TOLERANT = {"silence_fault": 50.0}
"""The simulator is a Python process on a shared 2-core machine: its tick thread can stall for
tens of milliseconds, which the default 3-period silence fault would (rightly) report. Tests
that are not about silence give it 50 periods; the silence test keeps the default."""


def ports() -> dict[str, int]:
    """Keyword arguments of `UR5eController` for the running simulator."""
    return {
        "rtde_port": PORTS["rtde"],
        "dashboard_port": PORTS["dashboard"],
        "script_port": PORTS["script"],
    }


def dashboard(command: str) -> str:
    """One dashboard command, its reply line."""
    with socket.create_connection((HOST, PORTS["dashboard"]), timeout=5.0) as s:
        f = s.makefile("rw", newline="\n")
        f.readline()
        f.write(command + "\n")
        f.flush()
        return f.readline().strip()


def wait_for(pred, timeout: float = 5.0, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


class Sim:
    """One simulator subprocess, restarted when other options are asked for."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen[str] | None = None
        self.args: tuple[str, ...] = ()

    def ensure(self, *args: str) -> None:
        if self.proc is not None and self.args == args and self.proc.poll() is None:
            # whatever the previous test left: a protective stop, a paused program
            dashboard("unlock protective stop")
            dashboard("stop")
            dashboard("sim reset")
            return
        self.stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lifd.cli.sim_robot_cmd", "--free-ports", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.args = args
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        m = re.search(r"rtde (\d+) dashboard (\d+) script ([\d ]+)", line)
        if "listening" not in line or m is None:
            self.stop()
            pytest.fail(f"the simulator did not start: {line!r}")
        PORTS.update(rtde=int(m[1]), dashboard=int(m[2]), script=int(m[3].split()[-1]))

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


@pytest.fixture(scope="module")
def sim() -> Iterator[Sim]:
    s = Sim()
    yield s
    s.stop()


@contextlib.contextmanager
def robot(frequency: float = 125.0, **kwargs) -> Iterator[UR5eController]:
    with UR5eController(HOST, frequency=frequency, **ports(), **{**TOLERANT, **kwargs}) as r:
        yield r


def check_limits(h: dict[str, np.ndarray], dt: float, lim: ControlLimits = LIMITS) -> None:
    """Finite differences of the commanded stream stay within the limits."""
    q = h["commanded_q"]
    t = h["controller_time"]
    # only consecutive ticks (a skipped package would double the interval)
    ok = np.isclose(np.diff(t), dt, atol=1e-6)
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    vmax, amax, jmax = (np.asarray(getattr(lim, n)) for n in ("velocity", "acceleration", "jerk"))
    assert np.all(np.abs(h["commanded_qd"]) <= vmax + 1e-9)
    assert np.all(np.abs(h["commanded_qdd"]) <= amax + 1e-9)
    assert np.all(np.abs(v[ok]) <= vmax * (1 + 1e-6) + 1e-9)
    ok2 = ok[1:] & ok[:-1]
    assert np.all(np.abs(a[ok2]) <= amax * (1 + 1e-3) + 1e-6)
    ok3 = ok2[1:] & ok2[:-1]
    assert np.all(np.abs(j[ok3]) <= jmax * (1 + 1e-3) + 1e-3)


def test_waypoints_on_time_within_limits(sim):
    sim.ensure("--frequency", "500")
    # the plan reaches 3.6 s ahead: the default 1 s command watchdog would brake it
    with robot(limits=ControlLimits(command_timeout=5.0)) as r:
        q0 = r.state().q
        dt = r.period
        targets = []
        now = time.monotonic()
        # feasible on time: at most 0.2 rad per 0.8 s segment (pi rad/s^2, 10 pi rad/s^3)
        for k in range(1, 5):
            q = q0.copy()
            q[0] += 0.1 * (-1) ** k
            q[2] += 0.05 * k
            targets.append((q, now + 0.4 + 0.8 * k))
            r.schedule_waypoint(q, now + 0.4 + 0.8 * k, frame="joint")
        # a waypoint in the past is ignored
        r.schedule_waypoint(q0, now - 1.0, frame="joint")
        sent = time.monotonic()
        off = r.state().clock_offset
        # Wait on the controller's clock: a loaded simulator's clock can fall behind the host's.
        last_due = targets[-1][1] - off
        assert wait_for(lambda: r.state().controller_time > last_due + 0.5, timeout=30)
        h = r.history()
        st = r.stats()
        assert r.fault is None, r.fault
    check_limits(h, dt)
    # the loop's own host-to-controller offset when it took the waypoints
    offset = h["clock_offset"][np.argmax(h["host_time"] >= sent)]
    t_cmd = h["controller_time"] + dt  # each command is the servoj target one period later
    for i, (q, t_host) in enumerate(targets):
        t_due = t_host - offset
        # the commanded path at the waypoint's time, interpolated between ticks
        at_due = np.array([np.interp(t_due, t_cmd, h["commanded_q"][:, j]) for j in range(6)])
        # one period of motion at the speed of the two ticks around the due time (a loaded
        # host can miss packages, so they may be more than one period apart)
        k = int(np.clip(np.searchsorted(t_cmd, t_due), 1, len(t_cmd) - 1))
        travel = np.max(np.abs(h["commanded_qd"][k - 1 : k + 1])) * dt
        assert np.max(np.abs(at_due - q)) <= travel + 1e-5, (i, at_due - q, travel, st)
    # the last waypoint is at rest: held exactly from one period after its time on
    after = t_cmd >= targets[-1][1] - offset + dt
    assert after.any()
    np.testing.assert_allclose(
        h["commanded_q"][after], np.tile(targets[-1][0], (after.sum(), 1)), atol=1e-9
    )
    assert st.ignored_waypoints >= 1
    assert st.ticks > 100
    assert st.command_latency_p50 > 0
    np.testing.assert_allclose(h["q"][-1], targets[-1][0], atol=1e-3)


def test_tcp_servo_reaches_the_pose_and_bad_targets_do_not_move(sim):
    sim.ensure("--frequency", "500")
    with robot() as r:
        s0 = r.state()
        goal = s0.tcp_pose.copy()
        goal[0] += 0.05
        goal[2] -= 0.03
        r.servo(goal, 0.8, frame="tcp")
        assert wait_for(lambda: np.allclose(r.state().tcp_pose, goal, atol=2e-4), timeout=6)
        q_before = r.state().commanded_q
        with pytest.raises(NonFiniteError):
            r.servo([np.nan, 0, 0, 0, 0, 0], 0.5, frame="tcp")
        with pytest.raises(InvalidInputError, match="unreachable"):
            r.servo([0.85, 0.0, 0.9, 0.0, 3.1, 0.0], 0.5, frame="tcp")
        with pytest.raises(InvalidInputError, match="workspace"):
            r.schedule_waypoint([0.3, 0.0, -0.5, 0.0, 3.1, 0.0], time.monotonic() + 1)
        time.sleep(0.1)
        np.testing.assert_array_equal(r.state().commanded_q, q_before)
        check_limits(r.history(), r.period)


def test_protective_stop_holds_until_cleared_and_rearmed(sim):
    sim.ensure("--frequency", "500")
    with robot() as r:
        q0 = r.state().q
        goal = q0.copy()
        goal[0] += 0.8
        r.servo(goal, 2.0, frame="joint")
        time.sleep(0.3)
        assert dashboard("sim protective_stop") == "ok"
        assert wait_for(lambda: r.fault is not None)
        assert "protective stop" in (r.fault or "")
        assert r.state().mode == "fault"
        with pytest.raises(RobotFaultError, match="protective stop"):
            r.servo(goal, 1.0, frame="joint")
        with pytest.raises(RobotFaultError, match="protective stop"):
            r.rearm()
        time.sleep(0.3)  # the controller brakes the arm
        held = r.state().q
        time.sleep(0.3)
        np.testing.assert_allclose(r.state().q, held, atol=1e-6)  # and it stays put
        assert dashboard("unlock protective stop").startswith("Protective stop releasing")
        r.rearm()
        assert r.fault is None
        r.servo(goal, 1.0, frame="joint")
        assert wait_for(lambda: np.allclose(r.state().q, goal, atol=1e-3), timeout=6)


def test_program_stop_is_reported_and_rearm_restarts_it(sim):
    sim.ensure("--frequency", "500")
    with robot() as r:
        assert dashboard("stop") == "Stopped"
        assert wait_for(lambda: r.fault is not None)
        assert "not playing" in (r.fault or "")
        with pytest.raises(RobotFaultError):
            r.schedule_waypoint(r.state().q, time.monotonic() + 1.0, frame="joint")
        r.rearm()
        assert r.fault is None
        assert dashboard("running") == "Program running: true"


def test_stream_silence_holds_then_faults(sim):
    sim.ensure("--frequency", "500")
    with robot(silence_fault=3.0) as r:
        dt = r.period
        assert dashboard("sim silence 0.3") == "ok"
        assert wait_for(lambda: r.fault is not None, timeout=3)
        assert "silent" in (r.fault or "")
        st = r.stats()
        assert st.stream_holds >= 1
        # declared no earlier than 1.5 and 3 periods after the last package
        assert st.last_hold_gap >= 1.5 * dt
        assert st.last_fault_gap >= 3 * dt
        assert st.last_fault_gap > st.last_hold_gap
        assert wait_for(lambda: r.stats().ticks > st.ticks + 10, timeout=3), "stream is back"
        assert r.fault is not None, "a silence fault needs an explicit rearm"
        r.rearm()
        assert r.fault is None


def test_program_watchdog_stops_the_arm_when_the_client_dies(sim):
    sim.ensure("--frequency", "500")
    code = textwrap.dedent(
        f"""
        import time
        from lifd.control.robot import UR5eController
        r = UR5eController("127.0.0.1", silence_fault=50.0, **{ports()!r})
        print("ready", flush=True)
        time.sleep(60)
        """
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        assert dashboard("running") == "Program running: true"
        child.kill()  # no cleanup: the sequence register freezes
        child.wait()
        assert wait_for(lambda: dashboard("running") == "Program running: false", timeout=3)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        if child.stdout is not None:
            child.stdout.close()


def test_closing_stops_the_program(sim):
    sim.ensure("--frequency", "500")
    r = UR5eController(HOST, **ports(), **TOLERANT)
    assert dashboard("running") == "Program running: true"
    r.close()
    r.close()  # idempotent
    assert wait_for(lambda: dashboard("running") == "Program running: false", timeout=3)
    with pytest.raises(RobotFaultError, match="closed"):
        r.servo(np.zeros(6), 1.0, frame="joint")


def test_exception_in_the_block_still_stops_the_program(sim):
    sim.ensure("--frequency", "500")
    with pytest.raises(KeyError), robot():
        raise KeyError("boom")
    assert wait_for(lambda: dashboard("running") == "Program running: false", timeout=3)


def test_refused_field_is_named(sim):
    sim.ensure("--frequency", "500", "--in-use", "input_int_register_25")
    with pytest.raises(InvalidInputError, match="input_int_register_25"):
        UR5eController(HOST, **ports())


def test_protocol_1_fallback_at_the_controller_rate(sim):
    sim.ensure("--frequency", "125", "--reject-v2")
    with robot(125.0) as r:
        q = r.state().q.copy()
        q[5] += 0.2
        r.servo(q, 0.5, frame="joint")
        assert wait_for(lambda: np.allclose(r.state().q, q, atol=1e-3), timeout=5)
    with pytest.raises(InvalidInputError, match="protocol 1"):
        UR5eController(HOST, frequency=100.0, **ports())
