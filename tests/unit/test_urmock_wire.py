"""RTDE framing, variable types and recipes of the mock (no sockets)."""

from __future__ import annotations

import struct

import pytest

from nmpc_testbed.robot.urmock.variables import input_type, output_type, register_of
from nmpc_testbed.robot.urmock.wire import (
    NOT_FOUND,
    FrameError,
    FrameReader,
    InputRecipe,
    OutputRecipe,
    PackageType,
    encode,
    resolve_inputs,
    resolve_outputs,
    split_names,
)


def test_frame_reader_reassembles_packages_fed_byte_by_byte():
    stream = encode(PackageType.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) + encode(
        PackageType.START) + encode(PackageType.SETUP_INPUTS, b"input_int_register_0,")
    reader = FrameReader()
    got = []
    for b in stream:
        reader.feed(bytes([b]))
        while (frame := reader.next()) is not None:
            got.append(frame)
    assert got == [(ord("V"), b"\x00\x02"), (ord("S"), b""), (ord("I"), b"input_int_register_0,")]
    assert reader.buffered == 0


@pytest.mark.parametrize("size", [0, 1, 2])
def test_frame_reader_refuses_a_size_below_the_header(size):
    reader = FrameReader()
    reader.feed(struct.pack(">HB", size, ord("V")) + b"rest")
    with pytest.raises(FrameError, match=f"size {size}"):
        reader.next()


def test_frame_reader_waits_for_a_whole_package():
    reader = FrameReader()
    reader.feed(struct.pack(">HB", 10, ord("U")) + b"abc")
    assert reader.next() is None
    reader.feed(b"defg")
    assert reader.next() == (ord("U"), b"abcdefg")


@pytest.mark.parametrize("name, rtde_type", [
    ("timestamp", "DOUBLE"),
    ("actual_q", "VECTOR6D"),
    ("actual_qd", "VECTOR6D"),
    ("target_TCP_pose", "VECTOR6D"),
    ("actual_tool_accelerometer", "VECTOR3D"),
    ("payload_cog", "VECTOR3D"),
    ("elbow_position", "VECTOR3D"),
    ("joint_mode", "VECTOR6INT32"),
    ("actual_digital_input_bits", "UINT64"),
    ("actual_digital_output_bits", "UINT64"),
    ("runtime_state", "UINT32"),
    ("robot_status_bits", "UINT32"),
    ("safety_status_bits", "UINT32"),
    ("robot_mode", "INT32"),
    ("safety_mode", "INT32"),
    ("output_int_register_0", "INT32"),
    ("output_int_register_47", "INT32"),
    ("output_double_register_24", "DOUBLE"),
    ("speed_scaling", "DOUBLE"),
    ("payload", "DOUBLE"),
    ("ft_raw_wrench", "VECTOR6D"),
    ("actual_current_as_torque", "VECTOR6D"),
])
def test_output_types_are_what_ur_rtde_expects(name, rtde_type):
    assert output_type(name) == rtde_type


@pytest.mark.parametrize("name", ["no_such_variable", "actual_Q", "output_int_register_48",
                                  "output_int_register_03", "output_bit_register_12", ""])
def test_unknown_output_names_are_not_found(name):
    assert output_type(name) is None
    setup = resolve_outputs(["timestamp", name])
    assert setup.types[1] == NOT_FOUND
    assert not setup.ok


def test_inputs_accept_input_registers_only():
    assert input_type("input_int_register_0") == "INT32"
    assert input_type("input_double_register_47") == "DOUBLE"
    assert input_type("input_bit_register_64") == "BOOL"
    assert input_type("external_force_torque") == "VECTOR6D"
    for name in ("output_int_register_0", "actual_q", "input_int_register_48", "timestamp"):
        assert input_type(name) is None, name
    assert resolve_inputs(["input_int_register_0", "actual_q"]).types == ("INT32", NOT_FOUND)


def test_register_names_parse_strictly():
    assert register_of("input_int_register_24") == ("input", "int", 24)
    assert register_of("output_double_register_5") == ("output", "double", 5)
    assert register_of("input_bit_register_127") == ("input", "bit", 127)
    assert register_of("input_bit_register_63") is None  # 0..63 travel as UINT32 words
    assert register_of("input_int_register_-1") is None


def test_split_names_allows_the_trailing_comma():
    assert split_names(b"timestamp,actual_q,") == ["timestamp", "actual_q"]
    assert split_names(b"") == []


def test_input_recipe_round_trip():
    setup = resolve_inputs(["input_int_register_0", "input_double_register_0",
                            "external_force_torque"])
    recipe = InputRecipe.build(7, setup)
    package = recipe.encode([9, 0.25, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    size, ptype = struct.unpack(">HB", package[:3])
    assert (size, ptype, package[3]) == (len(package), ord("U"), 7)
    assert recipe.decode(package[4:]) == [("input_int_register_0", 9),
                                          ("input_double_register_0", 0.25),
                                          ("external_force_torque", (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))]
    with pytest.raises(struct.error):
        recipe.decode(package[4:-1])


def test_output_recipe_layout_matches_the_types():
    setup = resolve_outputs(["timestamp", "actual_q", "joint_mode", "runtime_state"])
    recipe = OutputRecipe.build(1, setup, 1)
    assert recipe.layout.size == 8 + 48 + 24 + 4
    body = recipe.layout.pack(1.5, *range(6), *range(6), 2)
    decoded = recipe.decode(body)
    assert decoded["timestamp"] == 1.5
    assert decoded["actual_q"] == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
    assert decoded["runtime_state"] == 2


def test_encode_refuses_an_oversized_package():
    with pytest.raises(ValueError, match="exceeds"):
        encode(PackageType.DATA_PACKAGE, bytes(70000))
