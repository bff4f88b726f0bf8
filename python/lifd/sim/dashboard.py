"""The simulated controller's dashboard server (port 29999): one text command per line.

The commands ur_rtde and operators use (`DASHBOARD_HELP`), plus ``sim ...`` commands that
drive the fault switches and read the statistics of a running simulator from another process.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from lifd.sim.controller import Controller
from lifd.sim.programs import OneTick
from lifd.sim.state import RobotMode, RuntimeState, SafetyMode

R = TypeVar("R")


class DashboardHost(Protocol):
    """What the dashboard needs of its server (`lifd.sim.server.SimServer` is one)."""

    controller: Controller
    loaded_program: str

    def call(self, fn: Callable[[Controller], R], timeout: float = 2.0) -> R | None:
        """Run ``fn`` on the tick thread and return its result (None on timeout)."""
        ...

    def silence(self, seconds: float) -> None:
        """Mute every RTDE session's output for ``seconds``."""
        ...

    def session_stats(self) -> list[dict[str, Any]]:
        """One record of counters per RTDE session."""
        ...


# --- dashboard ----------------------------------------------------------------------------------

DASHBOARD_WELCOME = "Connected: Universal Robots Dashboard Server"
MAX_LINE_BYTES = 4096
"""The longest command line the dashboard reads; a longer one is refused and the link closed."""
MAX_SILENCE_S = 600.0
"""The longest ``sim silence``: long enough for any watchdog test, short of muting for good."""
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


def dashboard_reply(server: DashboardHost, line: str) -> str | None:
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


def _sim_command(server: DashboardHost, cmd: str) -> str:
    """The ``sim ...`` extension: fault switches and statistics for tests and operators.

    A bad argument or an action that did not run is answered ``Failed to execute: sim ...``
    with the reason, as the real server answers a command it cannot carry out.
    """
    word, _, arg = cmd.partition(" ")
    arg = arg.strip()

    def failed(why: str) -> str:
        return f"Failed to execute: sim {cmd}: {why}"

    action: Callable[[Controller], object]
    if word == "protective_stop":
        action = Controller.protective_stop
    elif word == "estop":
        action = Controller.emergency_stop
    elif word == "release_estop":
        action = Controller.release_emergency_stop
    elif word == "runtime_state":
        states = ", ".join(f"{s.value} ({s.name})" for s in RuntimeState)
        try:
            state = RuntimeState(int(arg))
        except ValueError:
            return failed(f"the state must be one of {states}")
        action = lambda c: c.set_runtime_state(state)  # noqa: E731 - one line per command
    elif word == "silence":
        try:
            seconds = float(arg)
        except ValueError:
            seconds = math.nan
        if not 0.0 <= seconds <= MAX_SILENCE_S:  # NaN fails too
            return failed(f"the seconds must be a number in [0, {MAX_SILENCE_S:g}]")
        server.silence(seconds)
        return "ok"
    elif word == "reset":
        action = Controller.reset_arm
    elif word == "timing":
        return json.dumps(server.controller.timing())
    elif word == "sessions":
        return json.dumps(server.session_stats())
    elif word == "messages":
        return json.dumps(server.controller.messages[-20:])
    else:
        return f"could not understand: 'sim {cmd}'"
    if word != "runtime_state" and arg:
        return failed("this command takes no argument")
    return "ok" if _ran(server, action) else failed("the controller did not carry it out")


def _ran(server: DashboardHost, action: Callable[[Controller], object]) -> bool:
    """Run ``action`` on the tick thread; True once it returned without raising."""

    def run(c: Controller) -> bool:
        action(c)
        return True

    return server.call(run) is True
