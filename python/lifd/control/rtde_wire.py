"""The RTDE wire format in pure Python: framing, payloads, field types, recipes, variables.

This is the second, independent implementation of the codec (the first is the Rust one in
``lifd._core``): the simulator speaks through this one, so a bug that is symmetric in one
codec (encoded and decoded the same wrong way) shows up against the other.

Framing
-------
Every package is ``u16 size`` (the whole package, header included) + ``u8 type`` + payload,
big-endian throughout; doubles are IEEE-754 binary64. `PackageReader` buffers a byte stream
and cuts it into packages whatever the TCP segmentation (split and merged reads).

Payloads (request -> reply; "v1"/"v2" is the negotiated protocol version)::

    V  u16 version                        -> u8 accepted
    v  (empty)                            -> u32 major, minor, bugfix, build
    O  v1: names | v2: f64 hz + names     -> v1: types | v2: u8 recipe id + types
    I  names                              -> u8 recipe id + types
    S / P  (empty)                        -> u8 accepted
    U  out: v1 values | v2 u8 id + values;   in: u8 id + values
    M  v1: u8 level + text | v2: u8 n + n bytes + u8 m + m bytes (source) + u8 level

Names and types are ASCII, comma separated; empty names (ur_rtde's trailing comma) are
ignored. A type is one of `FIELD_TYPES`, or ``NOT_FOUND`` / ``IN_USE``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from lifd.errors import RtdeWireError

__all__ = [
    "FIELD_TYPES",
    "HEADER_SIZE",
    "INPUT_VARIABLES",
    "IN_USE",
    "MAX_PACKAGE_SIZE",
    "NOT_FOUND",
    "OUTPUT_VARIABLES",
    "FieldType",
    "Package",
    "PackageReader",
    "PackageType",
    "Recipe",
    "RtdeWireError",
    "TextMessage",
    "Value",
    "decode_accepted",
    "decode_protocol_version_request",
    "decode_setup_inputs_request",
    "decode_setup_outputs_request",
    "decode_setup_reply",
    "decode_text_message",
    "decode_urcontrol_version",
    "default_value",
    "encode_accepted",
    "encode_package",
    "encode_protocol_version_request",
    "encode_setup_inputs_request",
    "encode_setup_outputs_request",
    "encode_setup_reply",
    "encode_text_message",
    "encode_urcontrol_version",
    "is_finite",
    "join_names",
    "split_names",
    "variable_type",
]

HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size
MAX_PACKAGE_SIZE = 0xFFFF
"""The largest package the 16-bit size field can describe [bytes]."""

NOT_FOUND = "NOT_FOUND"
"""Reply type of a name the controller does not know (or not in this direction/version)."""
IN_USE = "IN_USE"
"""Reply type of an input field another session or a fieldbus adapter already owns."""

Value = bool | int | float | tuple[float, ...] | tuple[int, ...]
"""One field's value: a scalar, or a tuple for the VECTOR types."""


class PackageType(IntEnum):
    """RTDE package type codes; requests and replies share the code."""

    REQUEST_PROTOCOL_VERSION = 86  # 'V'
    GET_URCONTROL_VERSION = 118  # 'v'
    TEXT_MESSAGE = 77  # 'M'
    DATA_PACKAGE = 85  # 'U'
    CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # 'O'
    CONTROL_PACKAGE_SETUP_INPUTS = 73  # 'I'
    CONTROL_PACKAGE_START = 83  # 'S'
    CONTROL_PACKAGE_PAUSE = 80  # 'P'


class Package(NamedTuple):
    """One framed package: its type code and its payload (header stripped)."""

    type: int
    payload: bytes


# --- framing --------------------------------------------------------------------------------


def encode_package(ptype: int, payload: bytes = b"") -> bytes:
    """Frame a payload: ``u16 size`` + ``u8 type`` + payload.

    Args:
        ptype: package type code (a `PackageType` or any byte).
        payload: the payload bytes.

    Returns:
        The package bytes.

    Raises:
        RtdeWireError: the package would exceed 65535 bytes.
    """
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKAGE_SIZE:
        raise RtdeWireError(f"an RTDE package holds at most {MAX_PACKAGE_SIZE} bytes, not {size}")
    if not 0 <= int(ptype) <= 0xFF:
        raise RtdeWireError(f"package type {ptype} does not fit a byte")
    return HEADER.pack(size, int(ptype)) + payload


class PackageReader:
    """Cuts a TCP byte stream into packages, buffering partial ones across reads.

    Example::

        reader = PackageReader()
        for pkg in reader.feed(sock.recv(65536)):
            ...
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def buffered(self) -> int:
        """Bytes held back: the start of a package not yet complete."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Package]:
        """Add bytes from the stream and return every package now complete, in order.

        Args:
            data: the next bytes of the stream (any length, any split).

        Returns:
            The complete packages; an incomplete tail stays buffered.

        Raises:
            RtdeWireError: a size field below 3 (the stream cannot be re-synchronised).
        """
        self._buf += data
        out: list[Package] = []
        pos = 0
        buf = self._buf
        while len(buf) - pos >= HEADER_SIZE:
            size, ptype = HEADER.unpack_from(buf, pos)
            if size < HEADER_SIZE:
                raise RtdeWireError(f"package size field {size} is below the 3-byte header")
            if len(buf) - pos < size:
                break
            out.append(Package(ptype, bytes(buf[pos + HEADER_SIZE : pos + size])))
            pos += size
        if pos:
            del buf[:pos]
        return out


# --- field types ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FieldType:
    """One RTDE field type.

    Attributes:
        name: the type's name on the wire, e.g. ``"VECTOR6D"``.
        code: `struct` format letters of one value (big-endian is added by `Recipe`).
        size: bytes of one value.
        count: scalars in one value (1, 3 or 6); values with count > 1 are tuples.
        kind: ``"bool"``, ``"int"`` or ``"float"``: the Python type of each scalar.
    """

    name: str
    code: str
    size: int
    count: int
    kind: str


FIELD_TYPES: dict[str, FieldType] = {
    t.name: t
    for t in (
        FieldType("BOOL", "?", 1, 1, "bool"),
        FieldType("UINT8", "B", 1, 1, "int"),
        FieldType("UINT32", "I", 4, 1, "int"),
        FieldType("UINT64", "Q", 8, 1, "int"),
        FieldType("INT32", "i", 4, 1, "int"),
        FieldType("DOUBLE", "d", 8, 1, "float"),
        FieldType("VECTOR3D", "3d", 24, 3, "float"),
        FieldType("VECTOR6D", "6d", 48, 6, "float"),
        FieldType("VECTOR6INT32", "6i", 24, 6, "int"),
        FieldType("VECTOR6UINT32", "6I", 24, 6, "int"),
    )
}
"""Every field type by wire name."""


# --- names and simple payloads --------------------------------------------------------------


def split_names(text: bytes | str) -> list[str]:
    """A comma-separated ASCII list to names, dropping empty entries (trailing commas).

    Bytes that are not ASCII are kept (as latin-1) so that a garbled name reaches the
    caller, who answers NOT_FOUND, instead of failing to decode.
    """
    s = text.decode("latin-1") if isinstance(text, bytes) else text
    return [n.strip() for n in s.split(",") if n.strip()]


def join_names(names: Iterable[str]) -> bytes:
    """Names to the comma-separated ASCII list (no trailing comma).

    Raises:
        RtdeWireError: a name is empty, not ASCII, or holds a comma.
    """
    out = []
    for n in names:
        if not n or "," in n or not n.isascii():
            raise RtdeWireError(f"not a valid RTDE name: {n!r}")
        out.append(n)
    return ",".join(out).encode("ascii")


def encode_protocol_version_request(version: int) -> bytes:
    """V request payload: ``u16 version``."""
    return struct.pack(">H", version)


def decode_protocol_version_request(payload: bytes) -> int:
    """V request payload to the requested version."""
    _need(payload, 2, "V request")
    return int(struct.unpack_from(">H", payload)[0])


def encode_accepted(accepted: bool) -> bytes:
    """V / S / P reply payload: ``u8`` 1 or 0."""
    return b"\x01" if accepted else b"\x00"


def decode_accepted(payload: bytes) -> bool:
    """V / S / P reply payload to a bool."""
    _need(payload, 1, "accepted reply")
    return payload[0] != 0


def encode_urcontrol_version(major: int, minor: int, bugfix: int, build: int) -> bytes:
    """GET_URCONTROL_VERSION reply payload: four ``u32``."""
    return struct.pack(">IIII", major, minor, bugfix, build)


def decode_urcontrol_version(payload: bytes) -> tuple[int, int, int, int]:
    """GET_URCONTROL_VERSION reply payload to (major, minor, bugfix, build)."""
    _need(payload, 16, "URControl version reply")
    major, minor, bugfix, build = struct.unpack_from(">IIII", payload)
    return int(major), int(minor), int(bugfix), int(build)


class TextMessage(NamedTuple):
    """A decoded M package: text, source (empty in v1) and level (0 exception .. 3 info)."""

    message: str
    source: str
    level: int


def encode_text_message(message: str, source: str = "", level: int = 3, version: int = 2) -> bytes:
    """M payload in the layout of a protocol version.

    Args:
        message: the text; UTF-8 encoded, at most 255 bytes in v2 (longer text is cut).
        source: v2 only: the source name, at most 255 bytes.
        level: 0 exception, 1 error, 2 warning, 3 info.
        version: negotiated protocol version (1 or 2).

    Returns:
        The payload.
    """
    text = message.encode("utf-8")
    if version < 2:
        return bytes([level & 0xFF]) + text
    src = source.encode("utf-8")[:255]
    text = text[:255]
    return bytes([len(text)]) + text + bytes([len(src)]) + src + bytes([level & 0xFF])


def decode_text_message(payload: bytes, version: int = 2) -> TextMessage:
    """M payload of a protocol version to a `TextMessage`.

    Raises:
        RtdeWireError: the lengths do not fit the payload.
    """
    if version < 2:
        _need(payload, 1, "text message")
        return TextMessage(payload[1:].decode("utf-8", "replace"), "", payload[0])
    _need(payload, 1, "text message")
    n = payload[0]
    _need(payload, n + 2, "text message")
    m = payload[1 + n]
    if len(payload) != n + m + 3:
        raise RtdeWireError(f"text message lengths {n} + {m} do not fit {len(payload)} bytes")
    text = payload[1 : 1 + n].decode("utf-8", "replace")
    src = payload[2 + n : 2 + n + m].decode("utf-8", "replace")
    return TextMessage(text, src, payload[-1])


def encode_setup_outputs_request(names: Sequence[str], frequency: float | None) -> bytes:
    """O request payload: v2 (``f64`` frequency first) or v1 (frequency None)."""
    head = b"" if frequency is None else struct.pack(">d", frequency)
    return head + join_names(names)


def decode_setup_outputs_request(payload: bytes, version: int) -> tuple[float | None, list[str]]:
    """O request payload to (frequency or None in v1, names)."""
    if version < 2:
        return None, split_names(payload)
    _need(payload, 8, "output setup request")
    return float(struct.unpack_from(">d", payload)[0]), split_names(payload[8:])


def encode_setup_inputs_request(names: Sequence[str]) -> bytes:
    """I request payload: the names."""
    return join_names(names)


def decode_setup_inputs_request(payload: bytes) -> list[str]:
    """I request payload to names."""
    return split_names(payload)


def encode_setup_reply(recipe_id: int | None, types: Sequence[str]) -> bytes:
    """O / I reply payload: optional ``u8`` recipe id (None for a v1 O reply) + types."""
    head = b"" if recipe_id is None else bytes([recipe_id & 0xFF])
    return head + ",".join(types).encode("ascii")


def decode_setup_reply(payload: bytes, with_id: bool) -> tuple[int | None, list[str]]:
    """O / I reply payload to (recipe id or None, types)."""
    if not with_id:
        return None, split_names(payload)
    _need(payload, 1, "setup reply")
    return payload[0], split_names(payload[1:])


def _need(payload: bytes, n: int, what: str) -> None:
    if len(payload) < n:
        raise RtdeWireError(f"{what} needs {n} payload bytes, got {len(payload)}")


# --- recipes ----------------------------------------------------------------------------------


class Recipe:
    """A field list with its types: packs and unpacks DATA_PACKAGE payloads.

    Args:
        names: field names, in order.
        types: their wire type names (`FIELD_TYPES` keys), one per name.
        recipe_id: the id byte that leads each payload; None for v1 outputs (no id).

    Raises:
        RtdeWireError: lengths differ, or a type is unknown (NOT_FOUND / IN_USE included:
            such a recipe is unusable).
    """

    def __init__(self, names: Sequence[str], types: Sequence[str], recipe_id: int | None) -> None:
        if len(names) != len(types):
            raise RtdeWireError(f"{len(names)} names but {len(types)} types")
        bad = [(n, t) for n, t in zip(names, types, strict=True) if t not in FIELD_TYPES]
        if bad:
            raise RtdeWireError(f"recipe fields without a usable type: {bad}")
        if recipe_id is not None and not 0 <= recipe_id <= 0xFF:
            raise RtdeWireError(f"recipe id {recipe_id} does not fit a byte")
        self.names: tuple[str, ...] = tuple(names)
        self.types: tuple[FieldType, ...] = tuple(FIELD_TYPES[t] for t in types)
        self.recipe_id = recipe_id
        prefix = "B" if recipe_id is not None else ""
        self._struct = struct.Struct(">" + prefix + "".join(t.code for t in self.types))
        self._counts = tuple(t.count for t in self.types)

    @property
    def size(self) -> int:
        """Payload bytes of one data package (id byte included)."""
        return self._struct.size

    def pack(self, values: Sequence[Value]) -> bytes:
        """Field values (in recipe order) to a DATA_PACKAGE payload.

        Args:
            values: one value per field; tuples of 3 or 6 for the VECTOR types.

        Returns:
            The payload (the package's header is not included; see `encode`).

        Raises:
            RtdeWireError: wrong number of values, a vector of the wrong length, or a value
                that does not fit its type.
        """
        if len(values) != len(self._counts):
            raise RtdeWireError(f"recipe has {len(self._counts)} fields, got {len(values)} values")
        flat: list[Value] = [] if self.recipe_id is None else [self.recipe_id]
        for v, c in zip(values, self._counts, strict=True):
            if c == 1:
                flat.append(v)
            else:
                if not isinstance(v, tuple | list) or len(v) != c:
                    raise RtdeWireError(f"a vector field needs {c} numbers, got {v!r}")
                flat.extend(v)
        try:
            return self._struct.pack(*flat)
        except struct.error as e:
            raise RtdeWireError(f"value does not fit the recipe: {e}") from e

    def encode(self, values: Sequence[Value]) -> bytes:
        """Field values to a whole DATA_PACKAGE (header included)."""
        return encode_package(PackageType.DATA_PACKAGE, self.pack(values))

    def unpack(self, payload: bytes) -> list[Value]:
        """A DATA_PACKAGE payload to field values, in recipe order.

        Raises:
            RtdeWireError: the payload size or id byte does not match the recipe.
        """
        if len(payload) != self._struct.size:
            raise RtdeWireError(
                f"data package of {len(payload)} bytes for a recipe of {self._struct.size}"
            )
        flat = self._struct.unpack(payload)
        pos = 0
        if self.recipe_id is not None:
            if flat[0] != self.recipe_id:
                raise RtdeWireError(f"data package for recipe {flat[0]}, not {self.recipe_id}")
            pos = 1
        out: list[Value] = []
        for c in self._counts:
            if c == 1:
                out.append(flat[pos])
            else:
                out.append(tuple(flat[pos : pos + c]))
            pos += c
        return out

    def unpack_dict(self, payload: bytes) -> dict[str, Value]:
        """Like `unpack`, keyed by field name."""
        return dict(zip(self.names, self.unpack(payload), strict=True))


# --- the controller's variables -------------------------------------------------------------

_V6D = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
    "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
    "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage ft_raw_wrench "
    "payload_inertia tcp_offset actual_current_as_torque"
)
_V3D = "actual_tool_accelerometer payload_cog elbow_position elbow_velocity"
_DOUBLE = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 payload io_current "
    "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature "
    "tcp_force_scalar euromap67_24V_voltage euromap67_24V_current"
)
_INT32 = "robot_mode safety_mode safety_status tool_output_voltage"
_UINT32 = (
    "runtime_state robot_status_bits safety_status_bits analog_io_types tool_mode "
    "tool_analog_input_types euromap67_input_bits euromap67_output_bits "
    "output_bit_registers0_to_31 output_bit_registers32_to_63 input_bit_registers0_to_31 "
    "input_bit_registers32_to_63 script_control_line"
)
_UINT64 = "actual_digital_input_bits actual_digital_output_bits"
_UINT8 = "tool_output_mode tool_digital_output0_mode tool_digital_output1_mode"


def _table(groups: Iterable[tuple[str, str]]) -> dict[str, str]:
    out: dict[str, str] = {}
    for names, t in groups:
        for n in names.split():
            out[n] = t
    return out


def _registers(direction: str) -> dict[str, str]:
    out = {f"{direction}_int_register_{i}": "INT32" for i in range(48)}
    out.update({f"{direction}_double_register_{i}": "DOUBLE" for i in range(48)})
    out.update({f"{direction}_bit_register_{i}": "BOOL" for i in range(64, 128)})
    return out


OUTPUT_VARIABLES: dict[str, str] = {
    **_table(
        [
            (_V6D, "VECTOR6D"),
            (_V3D, "VECTOR3D"),
            (_DOUBLE, "DOUBLE"),
            (_INT32, "INT32"),
            ("joint_mode", "VECTOR6INT32"),
            (_UINT32, "UINT32"),
            (_UINT64, "UINT64"),
            (_UINT8, "UINT8"),
        ]
    ),
    **_registers("output"),
    **_registers("input"),  # input registers can be read back in an output recipe
}
"""Every variable an output recipe may hold, with the type real controllers report."""

INPUT_VARIABLES: dict[str, str] = {
    **_table(
        [
            ("speed_slider_mask input_bit_registers0_to_31 input_bit_registers32_to_63", "UINT32"),
            ("speed_slider_fraction standard_analog_output_0 standard_analog_output_1", "DOUBLE"),
            (
                "standard_digital_output_mask standard_digital_output "
                "configurable_digital_output_mask configurable_digital_output "
                "tool_digital_output_mask tool_digital_output standard_analog_output_mask "
                "standard_analog_output_type",
                "UINT8",
            ),
            ("external_force_torque", "VECTOR6D"),
        ]
    ),
    **_registers("input"),
}
"""Every variable an input recipe may hold, with its type."""

Version = tuple[int, int, int]
# name -> (first CB3 version, first e-Series version); None: absent from that series.
_INTRODUCED: dict[str, tuple[Version | None, Version | None]] = {
    "ft_raw_wrench": (None, (5, 9, 0)),
    "actual_current_as_torque": (None, (5, 23, 0)),
    "payload": ((3, 11, 0), (5, 5, 1)),
    "payload_cog": ((3, 11, 0), (5, 5, 1)),
    "payload_inertia": ((3, 15, 0), (5, 11, 0)),
}
_UPPER_REGISTERS: tuple[Version, Version] = ((3, 9, 0), (5, 3, 0))


def variable_type(name: str, direction: str, version: Sequence[int] = (5, 11, 1)) -> str | None:
    """The wire type of a variable on a controller version, or None where it has none.

    Args:
        name: the variable name.
        direction: ``"output"`` (an O recipe) or ``"input"`` (an I recipe).
        version: the controller's (major, minor, bugfix[, build]); major <= 3 is CB3.

    Returns:
        The type name, or None: unknown, not valid in that direction, or newer than the
        controller (the caller then answers NOT_FOUND).
    """
    table = OUTPUT_VARIABLES if direction == "output" else INPUT_VARIABLES
    t = table.get(name)
    if t is None:
        return None
    v = tuple(version[:3])
    e_series = v[0] > 3
    gate = _INTRODUCED.get(name)
    if gate is not None:
        first = gate[1] if e_series else gate[0]
        if first is None or v < first:
            return None
    if "_register_" in name and "bit" not in name:
        index = int(name.rsplit("_", 1)[1])
        if index >= 24 and v < _UPPER_REGISTERS[1 if e_series else 0]:
            return None
    return t


def default_value(type_name: str) -> Value:
    """The zero value of a wire type (0, 0.0, False or a tuple of zeros)."""
    t = FIELD_TYPES[type_name]
    zero: float | int | bool = 0.0 if t.kind == "float" else (False if t.kind == "bool" else 0)
    if t.count == 1:
        return zero
    if t.kind == "float":
        return (0.0,) * t.count
    return (0,) * t.count


def is_finite(value: Value) -> bool:
    """True when every number of a value is finite (bools and ints always are)."""
    if isinstance(value, tuple):
        return all(math.isfinite(x) for x in value)
    return math.isfinite(value)
