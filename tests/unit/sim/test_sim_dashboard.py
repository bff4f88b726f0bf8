"""The simulated dashboard server: bounded lines, validated ``sim`` arguments, honest answers."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

pytest.importorskip("mujoco")

from lifd.sim.dashboard import DASHBOARD_WELCOME, MAX_LINE_BYTES
from lifd.sim.server import ServerConfig, SimServer


@pytest.fixture(scope="module")
def sim() -> Iterator[SimServer]:
    with SimServer(ServerConfig().with_free_ports()) as server:
        yield server


class _Client:
    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.file = self.sock.makefile("rb")
        assert self.readline() == DASHBOARD_WELCOME

    def readline(self) -> str:
        return self.file.readline().decode().rstrip("\n")

    def ask(self, line: str) -> str:
        self.sock.sendall((line + "\n").encode())
        return self.readline()

    def close(self) -> None:
        self.file.close()
        self.sock.close()


@pytest.fixture
def dash(sim: SimServer) -> Iterator[_Client]:
    client = _Client(sim.ports["dashboard"])
    yield client
    client.close()


def test_a_line_without_newline_is_refused_and_the_connection_closed(sim: SimServer) -> None:
    client = _Client(sim.ports["dashboard"])
    client.sock.settimeout(3.0)
    try:
        client.sock.sendall(b"x" * (MAX_LINE_BYTES + 1))
        answer = client.readline()  # before the bound: no answer, the read times out
        assert answer.startswith("error:"), answer[:100]
        assert str(MAX_LINE_BYTES) in answer
        assert client.file.read() == b""  # closed
    finally:
        client.close()


def test_a_long_line_with_newline_is_refused_too(sim: SimServer) -> None:
    client = _Client(sim.ports["dashboard"])
    try:
        client.sock.sendall(b"popup " + b"y" * (2 * MAX_LINE_BYTES) + b"\n")
        answer = client.readline()
        assert answer.startswith("error:")
        assert client.file.read() == b""
    finally:
        client.close()


def test_lines_split_across_many_packets_are_answered(sim: SimServer) -> None:
    client = _Client(sim.ports["dashboard"])
    try:
        for byte in b"get robot model\nrobotmode\n":
            client.sock.sendall(bytes([byte]))
        assert client.readline() == "UR5"
        assert client.readline().startswith("Robotmode: ")
    finally:
        client.close()


@pytest.mark.parametrize(
    "command",
    [
        "sim silence abc",
        "sim silence",
        "sim silence 1e308",
        "sim silence inf",
        "sim silence nan",
        "sim silence -1",
        "sim runtime_state 99",
        "sim runtime_state -1",
        "sim runtime_state abc",
        "sim runtime_state",
        "sim runtime_state 2.5",
    ],
)
def test_bad_sim_arguments_are_answered_as_failures(dash: _Client, command: str) -> None:
    answer = dash.ask(command)
    assert answer.startswith("Failed to execute: " + command), answer
    # the connection (and its thread) lives on
    assert dash.ask("get robot model") == "UR5"


def test_good_sim_arguments_answer_ok(sim: SimServer, dash: _Client) -> None:
    assert dash.ask("sim silence 0") == "ok"
    assert sim.silent_until <= __import__("time").monotonic()
    assert dash.ask("sim silence 0.001") == "ok"
    assert dash.ask("sim runtime_state 1") == "ok"
    assert dash.ask("sim reset") == "ok"
