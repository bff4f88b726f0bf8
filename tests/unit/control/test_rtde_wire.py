"""The Python RTDE codec: docs/rtde.md §2 golden bytes, framing under any split, recipes, fields."""

from __future__ import annotations

import random
import struct

import pytest

from lifd.control import rtde_wire as w

T = w.PackageType


def hx(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


# --- golden bytes of docs/rtde.md §2 --------------------------------------------------------


def test_protocol_version_golden():
    req = w.encode_package(T.REQUEST_PROTOCOL_VERSION, w.encode_protocol_version_request(2))
    assert req == hx("00 05 56 00 02")
    accept = w.encode_package(T.REQUEST_PROTOCOL_VERSION, w.encode_accepted(True))
    assert accept == hx("00 04 56 01")
    (pkg,) = w.PackageReader().feed(req)
    assert pkg == (T.REQUEST_PROTOCOL_VERSION, b"\x00\x02")
    assert w.decode_protocol_version_request(pkg.payload) == 2


def test_urcontrol_version_golden():
    assert w.encode_package(T.GET_URCONTROL_VERSION) == hx("00 03 76")
    reply = w.encode_package(T.GET_URCONTROL_VERSION, w.encode_urcontrol_version(5, 11, 1, 108318))
    assert reply == hx("00 13 76 00000005 0000000b 00000001 0001a71e")
    assert w.decode_urcontrol_version(reply[3:]) == (5, 11, 1, 108318)


def test_setup_outputs_golden():
    req = w.encode_package(
        T.CONTROL_PACKAGE_SETUP_OUTPUTS,
        w.encode_setup_outputs_request(["timestamp", "actual_q"], 125.0),
    )
    assert req == hx("00 1d 4f 405f400000000000") + b"timestamp,actual_q"
    assert w.encode_setup_outputs_request(["x"], 500.0)[:8] == hx("407f400000000000")
    assert w.decode_setup_outputs_request(req[3:], 2) == (125.0, ["timestamp", "actual_q"])
    reply = w.encode_package(
        T.CONTROL_PACKAGE_SETUP_OUTPUTS, w.encode_setup_reply(1, ["DOUBLE", "VECTOR6D"])
    )
    assert reply == hx("00 13 4f 01") + b"DOUBLE,VECTOR6D"
    assert w.decode_setup_reply(reply[3:], with_id=True) == (1, ["DOUBLE", "VECTOR6D"])
    # v1: names only, types only
    assert w.decode_setup_outputs_request(b"timestamp,actual_q", 1) == (
        None,
        ["timestamp", "actual_q"],
    )
    assert w.encode_setup_reply(None, ["DOUBLE"]) == b"DOUBLE"


def test_output_data_golden():
    recipe = w.Recipe(["timestamp", "actual_q"], ["DOUBLE", "VECTOR6D"], recipe_id=1)
    q = (0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5, 0.25)
    pkg = recipe.encode([100.002, q])
    assert len(pkg) == 60
    assert pkg[:4] == hx("00 3c 55 01")
    assert pkg[4:12] == struct.pack(">d", 100.002)
    assert pkg[12:] == struct.pack(">6d", *q)
    assert recipe.unpack(pkg[3:]) == [100.002, q]
    v1 = w.Recipe(["timestamp", "actual_q"], ["DOUBLE", "VECTOR6D"], recipe_id=None)
    assert v1.pack([100.002, q]) == pkg[4:]


def test_input_golden():
    reply = w.encode_package(
        T.CONTROL_PACKAGE_SETUP_INPUTS, w.encode_setup_reply(1, ["DOUBLE", "INT32"])
    )
    assert reply == hx("00 10 49 01") + b"DOUBLE,INT32"
    recipe = w.Recipe(["input_double_register_24", "input_int_register_24"], ["DOUBLE", "INT32"], 1)
    pkg = recipe.encode([1.5, 7])
    assert pkg == hx("00 10 55 01 3ff8000000000000 00000007")
    assert recipe.unpack_dict(pkg[3:]) == {
        "input_double_register_24": 1.5,
        "input_int_register_24": 7,
    }


def test_start_pause_text_golden():
    assert w.encode_package(T.CONTROL_PACKAGE_START) == hx("00 03 53")
    assert w.encode_package(T.CONTROL_PACKAGE_START, w.encode_accepted(True)) == hx("00 04 53 01")
    assert w.encode_package(T.CONTROL_PACKAGE_PAUSE) == hx("00 03 50")
    assert w.encode_package(T.CONTROL_PACKAGE_PAUSE, w.encode_accepted(True)) == hx("00 04 50 01")
    m = w.encode_package(T.TEXT_MESSAGE, w.encode_text_message("hi", "src", 3, version=2))
    assert m == hx("00 0b 4d 02 6869 03 737263 03")
    assert w.decode_text_message(m[3:], 2) == ("hi", "src", 3)
    v1 = w.encode_text_message("hi", level=1, version=1)
    assert v1 == b"\x01hi"
    assert w.decode_text_message(v1, 1) == ("hi", "", 1)
    assert not w.decode_accepted(b"\x00")


# --- every type, both directions ---------------------------------------------------------------


SAMPLES = {
    "BOOL": True,
    "UINT8": 255,
    "UINT32": 0xFFFFFFFF,
    "UINT64": 0xFFFFFFFFFFFFFFFF,
    "INT32": -(2**31),
    "DOUBLE": -1.25e-300,
    "VECTOR3D": (1.0, -2.0, 3.5),
    "VECTOR6D": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6),
    "VECTOR6INT32": (-1, 2, -3, 4, -5, 253),
    "VECTOR6UINT32": (1, 2, 3, 4, 5, 0xFFFFFFFF),
}
PACKED = {
    "BOOL": "01",
    "UINT8": "ff",
    "UINT32": "ffffffff",
    "UINT64": "ffffffffffffffff",
    "INT32": "80000000",
    "DOUBLE": struct.pack(">d", -1.25e-300).hex(),
    "VECTOR3D": "3ff0000000000000 c000000000000000 400c000000000000",
    "VECTOR6D": struct.pack(">6d", 0.1, 0.2, 0.3, 0.4, 0.5, 0.6).hex(),
    "VECTOR6INT32": "ffffffff 00000002 fffffffd 00000004 fffffffb 000000fd",
    "VECTOR6UINT32": "00000001 00000002 00000003 00000004 00000005 ffffffff",
}


@pytest.mark.parametrize("type_name", sorted(w.FIELD_TYPES))
def test_every_type_golden(type_name):
    t = w.FIELD_TYPES[type_name]
    recipe = w.Recipe(["f"], [type_name], recipe_id=7)
    payload = recipe.pack([SAMPLES[type_name]])
    assert payload == b"\x07" + hx(PACKED[type_name])
    assert len(payload) == 1 + t.size
    assert recipe.unpack(payload) == [SAMPLES[type_name]]


def test_random_recipes_round_trip():
    rng = random.Random(4)
    names = sorted(w.FIELD_TYPES)
    for _ in range(200):
        types = [rng.choice(names) for _ in range(rng.randint(1, 30))]
        values = [SAMPLES[t] for t in types]
        rid = rng.choice([None, rng.randint(0, 255)])
        recipe = w.Recipe([f"f{i}" for i in range(len(types))], types, rid)
        assert recipe.unpack(recipe.pack(values)) == values


def test_recipe_errors():
    r = w.Recipe(["a", "b"], ["INT32", "VECTOR3D"], 2)
    with pytest.raises(w.RtdeWireError):
        r.pack([1])
    with pytest.raises(w.RtdeWireError):
        r.pack([1, (1.0, 2.0)])
    with pytest.raises(w.RtdeWireError):
        r.pack([2**40, (1.0, 2.0, 3.0)])
    good = r.pack([1, (1.0, 2.0, 3.0)])
    with pytest.raises(w.RtdeWireError, match="bytes"):
        r.unpack(good[:-1])
    with pytest.raises(w.RtdeWireError, match="recipe 3"):
        r.unpack(b"\x03" + good[1:])
    with pytest.raises(w.RtdeWireError):
        w.Recipe(["a"], [w.NOT_FOUND], 1)
    with pytest.raises(w.RtdeWireError):
        w.Recipe(["a"], [], 1)
    assert isinstance(w.RtdeWireError("x"), ValueError)


# --- framing ------------------------------------------------------------------------------------


def _stream() -> tuple[bytes, list[w.Package]]:
    pkgs = [
        w.Package(T.REQUEST_PROTOCOL_VERSION, b"\x00\x02"),
        w.Package(T.GET_URCONTROL_VERSION, b""),
        w.Package(T.DATA_PACKAGE, bytes(range(200))),
        w.Package(T.TEXT_MESSAGE, w.encode_text_message("hello", "sim", 2)),
        w.Package(T.CONTROL_PACKAGE_START, b""),
    ]
    return b"".join(w.encode_package(p.type, p.payload) for p in pkgs), pkgs


def test_reader_byte_by_byte_and_merged():
    data, pkgs = _stream()
    reader = w.PackageReader()
    got = []
    for i in range(len(data)):
        got += reader.feed(data[i : i + 1])
    assert got == pkgs
    assert reader.buffered == 0
    assert w.PackageReader().feed(data) == pkgs


def test_reader_random_splits():
    data, pkgs = _stream()
    rng = random.Random(11)
    for _ in range(100):
        reader = w.PackageReader()
        got, pos = [], 0
        while pos < len(data):
            n = rng.randint(1, 64)
            got += reader.feed(data[pos : pos + n])
            pos += n
        assert got == pkgs


def test_reader_rejects_small_size_and_keeps_truncated():
    with pytest.raises(w.RtdeWireError, match="below"):
        w.PackageReader().feed(b"\x00\x02\x56")
    reader = w.PackageReader()
    assert reader.feed(hx("00 10 55 01 02")) == []
    assert reader.buffered == 5


def test_oversize_package_refused():
    with pytest.raises(w.RtdeWireError):
        w.encode_package(T.DATA_PACKAGE, bytes(w.MAX_PACKAGE_SIZE - 2))
    assert len(w.encode_package(T.DATA_PACKAGE, bytes(w.MAX_PACKAGE_SIZE - 3))) == 0xFFFF


def test_names_and_text_errors():
    assert w.split_names(b"timestamp,actual_q,") == ["timestamp", "actual_q"]
    assert w.split_names(",,a,,") == ["a"]
    with pytest.raises(w.RtdeWireError):
        w.join_names(["a,b"])
    with pytest.raises(w.RtdeWireError):
        w.decode_text_message(b"\x05ab", 2)
    with pytest.raises(w.RtdeWireError):
        w.decode_urcontrol_version(b"\x00" * 15)


# --- the variable table ---------------------------------------------------------------------------


def test_variable_types_match_real_controllers():
    out = w.OUTPUT_VARIABLES
    assert out["timestamp"] == "DOUBLE"
    assert out["actual_q"] == "VECTOR6D"
    assert out["joint_mode"] == "VECTOR6INT32"
    assert out["robot_mode"] == "INT32"
    assert out["runtime_state"] == "UINT32"
    assert out["safety_status_bits"] == "UINT32"
    assert out["actual_digital_input_bits"] == "UINT64"
    assert out["payload_cog"] == "VECTOR3D"
    assert out["output_int_register_47"] == "INT32"
    assert out["input_double_register_0"] == "DOUBLE"  # readable back
    assert out["output_bit_register_64"] == "BOOL"
    assert "output_int_register_48" not in out
    inp = w.INPUT_VARIABLES
    assert inp["standard_digital_output_mask"] == "UINT8"
    assert inp["external_force_torque"] == "VECTOR6D"
    assert "actual_q" not in inp
    assert "output_int_register_0" not in inp


def test_variable_version_gates():
    assert w.variable_type("ft_raw_wrench", "output", (5, 11, 1)) == "VECTOR6D"
    assert w.variable_type("ft_raw_wrench", "output", (3, 15, 7)) is None
    assert w.variable_type("ft_raw_wrench", "output", (5, 8, 0)) is None
    assert w.variable_type("payload_inertia", "output", (3, 15, 7)) == "VECTOR6D"
    assert w.variable_type("input_int_register_24", "input", (5, 2, 0)) is None
    assert w.variable_type("input_int_register_24", "input", (3, 9, 0)) == "INT32"
    assert w.variable_type("input_int_register_23", "input", (3, 4, 0)) == "INT32"
    assert w.variable_type("actual_q", "input") is None
    assert w.variable_type("nope", "output") is None
