"""The gripper channel: a second, tiny RTDE session beside the control loop's.

The Rust control loop drives the arm and writes no gripper command (it can *read* the
opening: ``UR5eController(gripper_register=40)``), so deployment opens its own RTDE session
(protocol v2, our `lifd.control.rtde_wire` codec) that owns one input field and reads one
output field (`lifd.sim.task`): ``input_double_register_40`` takes the
wanted opening in [0, 1] (the action's last element), ``output_double_register_40`` reports
the measured opening in the same unit. The simulated UR5e's task scene serves both; a real
UR5e needs a URScript thread that forwards them to its gripper (not part of lifd).
`NoGripper` stands in when there is no gripper: it reads back the last command.
"""

from __future__ import annotations

import contextlib
import math
import socket
from typing import Protocol

from lifd.control import rtde_wire as w
from lifd.control.registers import GRIPPER_INPUT, GRIPPER_OUTPUT
from lifd.errors import GripperError, InvalidInputError, NonFiniteError

__all__ = ["Gripper", "GripperError", "NoGripper", "RtdeGripper"]

T = w.PackageType


class Gripper(Protocol):
    """Commands and reads a gripper opening in [0, 1] (0 shut, 1 fully open)."""

    def command(self, opening: float) -> None:
        """Ask for an opening in [0, 1]."""
        ...

    def opening(self) -> float:
        """The measured (or last commanded) opening in [0, 1]."""
        ...

    def close(self) -> None:
        """End the session."""
        ...


class NoGripper:
    """No gripper channel: `opening` is the last command (initially ``opening``)."""

    def __init__(self, opening: float = 1.0) -> None:
        self._last = float(opening)

    def command(self, opening: float) -> None:
        """Remember the command."""
        self._last = min(max(float(opening), 0.0), 1.0)

    def opening(self) -> float:
        """The last command."""
        return self._last

    def close(self) -> None:
        """Nothing to close."""


class RtdeGripper:
    """The gripper over RTDE registers 40 (see the module docstring).

    Args:
        host: the controller.
        port: its RTDE port.
        timeout: connect and handshake timeout [s].
        frequency: output rate asked for [Hz].

    Raises:
        GripperError: no RTDE server, protocol 2 refused, or a field NOT_FOUND / IN_USE.
    """

    def __init__(
        self, host: str, port: int = 30004, timeout: float = 3.0, frequency: float = 25.0
    ) -> None:
        self.where = f"{host}:{port}"
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as exc:
            raise GripperError(
                f"gripper RTDE session: cannot connect to {self.where}: {exc}"
            ) from exc
        self._reader = w.PackageReader()
        self._pending: list[w.Package] = []
        self._last = math.nan
        try:
            ok = w.decode_accepted(
                self._request(T.REQUEST_PROTOCOL_VERSION, w.encode_protocol_version_request(2))
            )
            if not ok:
                raise GripperError(f"gripper RTDE session at {self.where}: protocol 2 refused")
            rid, types = w.decode_setup_reply(
                self._request(
                    T.CONTROL_PACKAGE_SETUP_OUTPUTS,
                    w.encode_setup_outputs_request([GRIPPER_OUTPUT], frequency),
                ),
                True,
            )
            self._output = self._recipe(GRIPPER_OUTPUT, types, rid)
            rid, types = w.decode_setup_reply(
                self._request(
                    T.CONTROL_PACKAGE_SETUP_INPUTS, w.encode_setup_inputs_request([GRIPPER_INPUT])
                ),
                True,
            )
            self._input = self._recipe(GRIPPER_INPUT, types, rid)
            if not w.decode_accepted(self._request(T.CONTROL_PACKAGE_START)):
                raise GripperError(f"gripper RTDE session at {self.where}: start refused")
        except GripperError:  # before OSError: it is a ConnectionError
            self.close()
            raise
        except (OSError, w.RtdeWireError) as exc:
            self.close()
            raise GripperError(f"gripper RTDE session at {self.where}: {exc}") from exc
        self._sock.settimeout(timeout)

    def _recipe(self, name: str, types: list[str], rid: int | None) -> w.Recipe:
        if types != ["DOUBLE"]:
            raise GripperError(
                f"gripper RTDE session at {self.where}: {name} answered {types} (a field "
                "another session owns is IN_USE; a controller without it says NOT_FOUND)"
            )
        return w.Recipe([name], types, rid)

    def _recv(self) -> w.Package:
        while not self._pending:
            data = self._sock.recv(65536)
            if not data:
                raise GripperError(f"gripper RTDE session at {self.where}: connection closed")
            self._pending.extend(self._reader.feed(data))
        return self._pending.pop(0)

    def _request(self, ptype: int, payload: bytes = b"") -> bytes:
        self._sock.sendall(w.encode_package(ptype, payload))
        while True:
            pkg = self._recv()
            if pkg.type == ptype:
                return pkg.payload
            if pkg.type == T.DATA_PACKAGE:
                self._take(pkg.payload)
            # text messages are informational here

    def _take(self, payload: bytes) -> None:
        if payload[:1] == bytes([self._output.recipe_id or 0]):
            value = self._output.unpack(payload)[0]
            self._last = float(value)  # type: ignore[arg-type]

    def _drain(self) -> None:
        """Take every data package already received, without waiting."""
        self._sock.setblocking(False)
        try:
            while True:
                try:
                    data = self._sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                if not data:
                    raise GripperError(f"gripper RTDE session at {self.where}: connection closed")
                self._pending.extend(self._reader.feed(data))
        finally:
            self._sock.setblocking(True)
        for pkg in self._pending:
            if pkg.type == T.DATA_PACKAGE:
                self._take(pkg.payload)
        self._pending.clear()

    def command(self, opening: float) -> None:
        """Write the wanted opening (clipped to [0, 1]) to ``input_double_register_40``.

        Raises:
            NonFiniteError: NaN or inf.
            GripperError: the session broke.
        """
        if not math.isfinite(opening):
            raise NonFiniteError(f"gripper opening must be finite, got {opening}")
        try:
            self._sock.sendall(self._input.encode([min(max(float(opening), 0.0), 1.0)]))
        except OSError as exc:
            raise GripperError(f"gripper RTDE session at {self.where}: {exc}") from exc

    def opening(self) -> float:
        """The newest measured opening in [0, 1] (waits for the first package).

        Raises:
            GripperError: the session broke, or no package came within the timeout.
        """
        try:
            self._drain()
            while math.isnan(self._last):
                pkg = self._recv()
                if pkg.type == T.DATA_PACKAGE:
                    self._take(pkg.payload)
        except OSError as exc:
            raise GripperError(f"gripper RTDE session at {self.where}: {exc}") from exc
        return self._last

    def close(self) -> None:
        """Pause and disconnect (the input field is released)."""
        with contextlib.suppress(OSError, InvalidInputError):
            self._sock.sendall(w.encode_package(T.CONTROL_PACKAGE_PAUSE))
        with contextlib.suppress(OSError):
            self._sock.close()
