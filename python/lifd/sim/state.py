"""The simulated controller's facts and reported state: series, modes, snapshot, inputs.

`Snapshot` is everything one controller tick reports; `OUTPUT_GETTERS` maps every RTDE output
variable to a function of it (so a session packs a recipe with one call per field), and
`InputState` holds what input packages wrote (registers, masked digital outputs, slider).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

from lifd.control import rtde_wire
from lifd.control.rtde_wire import Value
from lifd.errors import ConfigError

# --- controller facts ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Series:
    """A controller generation.

    Attributes:
        name: ``"e-Series"`` or ``"CB3"``.
        tick: controller period [s].
        version: (major, minor, bugfix, build) the ``v`` request answers.
        polyscope: the dashboard's ``PolyscopeVersion`` reply.
        serial: the dashboard's ``get serial number`` reply.
    """

    name: str
    tick: float
    version: tuple[int, int, int, int]
    polyscope: str
    serial: str

    @property
    def frequency(self) -> float:
        """Controller rate [Hz], also the highest output rate."""
        return 1.0 / self.tick


E_SERIES = Series(
    "e-Series", 0.002, (5, 11, 1, 108318), "URSoftware 5.11.1.108318 (Nov 23 2021)", "20185500000"
)
CB3 = Series(
    "CB3", 0.008, (3, 15, 7, 106331), "URSoftware 3.15.7.106331 (Mar 31 2021)", "2017300000"
)


def series_for_frequency(hz: float) -> Series:
    """`CB3` for 125 Hz, `E_SERIES` for 500 Hz."""
    if math.isclose(hz, 125.0):
        return CB3
    if math.isclose(hz, 500.0):
        return E_SERIES
    raise ConfigError(f"controller frequency is 125 (CB3) or 500 (e-Series) Hz, not {hz}")


class RobotMode(IntEnum):
    """``robot_mode`` values."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """``safety_mode`` values (the ones the simulator enters)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9


class RuntimeState(IntEnum):
    """``runtime_state`` values."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


SAFETY_BITS = {
    SafetyMode.NORMAL: 1 << 0,
    SafetyMode.REDUCED: 1 << 1,
    SafetyMode.PROTECTIVE_STOP: (1 << 2) | (1 << 10),
    SafetyMode.RECOVERY: 1 << 3,
    SafetyMode.SAFEGUARD_STOP: (1 << 4) | (1 << 10),
    SafetyMode.SYSTEM_EMERGENCY_STOP: (1 << 5) | (1 << 7) | (1 << 10),
    SafetyMode.ROBOT_EMERGENCY_STOP: (1 << 6) | (1 << 7) | (1 << 10),
    SafetyMode.VIOLATION: (1 << 8) | (1 << 10),
    SafetyMode.FAULT: (1 << 9) | (1 << 10),
}
"""``safety_status_bits`` per safety mode (bit 10: stopped due to safety)."""

JOINT_MODE_RUNNING = 253
STOP_DECEL = 10.0
"""Deceleration of a program stop or a protective stop [rad/s²] (a controlled stop)."""
ESTOP_DECEL = 40.0
"""Deceleration of an emergency stop [rad/s²]."""


# --- the snapshot -----------------------------------------------------------------------------


@dataclass
class Snapshot:
    """Everything the controller reports after one tick; plain Python values, read-only.

    Vectors are (6,) or (3,) tuples of floats; registers are tuples of 48 values.
    """

    tick: int
    timestamp: float
    robot_mode: int
    safety_mode: int
    safety_status_bits: int
    robot_status_bits: int
    runtime_state: int
    target_q: tuple[float, ...]
    target_qd: tuple[float, ...]
    target_qdd: tuple[float, ...]
    actual_q: tuple[float, ...]
    actual_qd: tuple[float, ...]
    target_moment: tuple[float, ...]
    target_current: tuple[float, ...]
    actual_current: tuple[float, ...]
    tcp_pose: tuple[float, ...]
    tcp_speed: tuple[float, ...]
    target_tcp_pose: tuple[float, ...]
    target_tcp_speed: tuple[float, ...]
    elbow_position: tuple[float, ...]
    elbow_velocity: tuple[float, ...]
    accelerometer: tuple[float, ...]
    speed_fraction: float
    speed_scaling: float
    execution_time: float
    digital_in: int
    digital_out: int
    analog_out: tuple[float, float]
    in_int: tuple[int, ...]
    in_double: tuple[float, ...]
    in_bits: int
    out_int: tuple[int, ...]
    out_double: tuple[float, ...]
    out_bits: int
    tcp_offset: tuple[float, ...]
    payload: float
    payload_cog: tuple[float, ...]
    external_force_torque: tuple[float, ...]
    gripper_width: float
    program: str


Getter = Callable[[Snapshot], Value]


def _item(attr: str, i: int) -> Getter:
    def get(s: Snapshot) -> Value:
        v: Value = getattr(s, attr)[i]
        return v

    return get


def _bit(attr: str, i: int) -> Getter:
    return lambda s: bool((getattr(s, attr) >> i) & 1)


def _const(value: Value) -> Getter:
    return lambda s: value


def _output_getters() -> dict[str, Getter]:
    """Map every name of `rtde_wire.OUTPUT_VARIABLES` to a function of a `Snapshot`."""
    zeros6 = (0.0,) * 6
    g: dict[str, Getter] = {
        "timestamp": lambda s: s.timestamp,
        "target_q": lambda s: s.target_q,
        "target_qd": lambda s: s.target_qd,
        "target_qdd": lambda s: s.target_qdd,
        "target_current": lambda s: s.target_current,
        "target_moment": lambda s: s.target_moment,
        "actual_q": lambda s: s.actual_q,
        "actual_qd": lambda s: s.actual_qd,
        "actual_current": lambda s: s.actual_current,
        "actual_current_as_torque": lambda s: s.target_moment,
        "joint_control_output": lambda s: s.target_current,
        "actual_TCP_pose": lambda s: s.tcp_pose,
        "actual_TCP_speed": lambda s: s.tcp_speed,
        "actual_TCP_force": lambda s: zeros6,
        "target_TCP_pose": lambda s: s.target_tcp_pose,
        "target_TCP_speed": lambda s: s.target_tcp_speed,
        "joint_temperatures": lambda s: (32.0,) * 6,
        "actual_joint_voltage": lambda s: (47.8,) * 6,
        "ft_raw_wrench": lambda s: zeros6,
        "payload_inertia": lambda s: zeros6,
        "tcp_offset": lambda s: s.tcp_offset,
        "actual_tool_accelerometer": lambda s: s.accelerometer,
        "payload_cog": lambda s: s.payload_cog,
        "elbow_position": lambda s: s.elbow_position,
        "elbow_velocity": lambda s: s.elbow_velocity,
        "actual_execution_time": lambda s: s.execution_time,
        "speed_scaling": lambda s: s.speed_scaling,
        "target_speed_fraction": lambda s: s.speed_fraction,
        "actual_main_voltage": lambda s: 48.0,
        "actual_robot_voltage": lambda s: 47.9,
        "actual_robot_current": lambda s: 0.4 + sum(abs(c) for c in s.actual_current) / 6,
        "standard_analog_output0": lambda s: s.analog_out[0],
        "standard_analog_output1": lambda s: s.analog_out[1],
        "payload": lambda s: s.payload,
        "io_current": lambda s: 0.05,
        "tool_temperature": lambda s: 33.0,
        "robot_mode": lambda s: s.robot_mode,
        "safety_mode": lambda s: s.safety_mode,
        "safety_status": lambda s: s.safety_mode,
        "joint_mode": lambda s: (JOINT_MODE_RUNNING,) * 6,
        "runtime_state": lambda s: s.runtime_state,
        "robot_status_bits": lambda s: s.robot_status_bits,
        "safety_status_bits": lambda s: s.safety_status_bits,
        "actual_digital_input_bits": lambda s: s.digital_in,
        "actual_digital_output_bits": lambda s: s.digital_out,
        "output_bit_registers0_to_31": lambda s: s.out_bits & 0xFFFFFFFF,
        "output_bit_registers32_to_63": lambda s: (s.out_bits >> 32) & 0xFFFFFFFF,
        "input_bit_registers0_to_31": lambda s: s.in_bits & 0xFFFFFFFF,
        "input_bit_registers32_to_63": lambda s: (s.in_bits >> 32) & 0xFFFFFFFF,
    }
    for i in range(48):
        g[f"output_int_register_{i}"] = _item("out_int", i)
        g[f"output_double_register_{i}"] = _item("out_double", i)
        g[f"input_int_register_{i}"] = _item("in_int", i)
        g[f"input_double_register_{i}"] = _item("in_double", i)
    for i in range(64, 128):
        g[f"output_bit_register_{i}"] = _bit("out_bits", i)
        g[f"input_bit_register_{i}"] = _bit("in_bits", i)
    for name, type_name in rtde_wire.OUTPUT_VARIABLES.items():
        if name not in g:
            g[name] = _const(rtde_wire.default_value(type_name))
    return g


OUTPUT_GETTERS: dict[str, Getter] = _output_getters()
"""Every output variable's value as a function of a `Snapshot`."""


# --- inputs -------------------------------------------------------------------------------------


@dataclass
class InputState:
    """The controller's input fields (what input packages write), with their last values."""

    in_int: list[int] = field(default_factory=lambda: [0] * 48)
    in_double: list[float] = field(default_factory=lambda: [0.0] * 48)
    in_bits: int = 0
    raw: dict[str, Value] = field(default_factory=dict)
    written_at: dict[str, float] = field(default_factory=dict)
    digital_out: int = 0
    analog_out: list[float] = field(default_factory=lambda: [0.0, 0.0])
    speed_fraction: float = 1.0
    external_force_torque: tuple[float, ...] = (0.0,) * 6

    def apply(self, items: Sequence[tuple[str, Value]], now: float) -> None:
        """Write one input package's fields (already type-checked by the session)."""
        masked = False
        for name, value in items:
            self.raw[name] = value
            self.written_at[name] = now
            kind, _, index = name.rpartition("_")
            if kind == "input_int_register":
                self.in_int[int(index)] = int(value)  # type: ignore[arg-type]
            elif kind == "input_double_register":
                self.in_double[int(index)] = float(value)  # type: ignore[arg-type]
            elif kind == "input_bit_register":
                bit = 1 << int(index)
                self.in_bits = (self.in_bits | bit) if value else (self.in_bits & ~bit)
            elif name == "input_bit_registers0_to_31":
                self.in_bits = (self.in_bits & ~0xFFFFFFFF) | int(value)  # type: ignore[arg-type]
            elif name == "input_bit_registers32_to_63":
                mask = 0xFFFFFFFF << 32
                self.in_bits = (self.in_bits & ~mask) | (int(value) << 32)  # type: ignore[arg-type]
            elif name == "external_force_torque":
                self.external_force_torque = tuple(value)  # type: ignore[arg-type]
            else:
                masked = True
        if masked:
            self._apply_masked()

    def _apply_masked(self) -> None:
        raw = self.raw

        def num(name: str) -> int:
            v = raw.get(name, 0)
            return int(v)  # type: ignore[arg-type]

        for prefix, shift, width in (("standard", 0, 8), ("configurable", 8, 8), ("tool", 16, 2)):
            mask = num(f"{prefix}_digital_output_mask") & ((1 << width) - 1)
            value = num(f"{prefix}_digital_output")
            self.digital_out = (self.digital_out & ~(mask << shift)) | ((value & mask) << shift)
        amask = num("standard_analog_output_mask")
        for i in range(2):
            if amask & (1 << i) and f"standard_analog_output_{i}" in raw:
                self.analog_out[i] = float(raw[f"standard_analog_output_{i}"])  # type: ignore[arg-type]
        if num("speed_slider_mask") & 1 and "speed_slider_fraction" in raw:
            f = float(raw["speed_slider_fraction"])  # type: ignore[arg-type]
            self.speed_fraction = min(max(f, 0.0), 1.0)
