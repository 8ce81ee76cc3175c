"""The RTDE codec (drivers/ur/rtde.py) on bytes written out by hand from the protocol's layout
(docs/protocols/robots.md D.1): big-endian ``>HB`` header, then the payload."""

import pytest

from drivers.errors import ProtocolError
from drivers.ur import rtde


def test_requests_are_framed_with_size_and_type():
    # V: size 5 (3 header + uint16 2), type 0x56
    assert rtde.encode_message(rtde.REQUEST_PROTOCOL_VERSION, rtde.encode_protocol_version(2)) == b"\x00\x05V\x00\x02"
    assert rtde.encode_message(rtde.GET_URCONTROL_VERSION) == b"\x00\x03v"
    # O as ur_rtde writes it: double frequency, names with a trailing comma
    assert rtde.encode_message(rtde.SETUP_OUTPUTS, rtde.encode_output_setup(500.0, ["timestamp"], True)) == (
        b"\x00\x15O" + b"\x40\x7f\x40\x00\x00\x00\x00\x00" + b"timestamp,")


def test_decoder_reassembles_any_fragmentation_and_keeps_what_follows():
    stream = b"\x00\x04V\x01" + b"\x00\x13v" + bytes(range(16)) + b"\x00\x03S"
    dec = rtde.MessageDecoder()
    got = []
    for i in range(len(stream)):  # one byte at a time
        got.extend(dec.feed(stream[i:i + 1]))
    assert got == [("V", b"\x01"), ("v", bytes(range(16))), ("S", b"")]
    assert rtde.decode_controller_version(got[1][1]) == (0x00010203, 0x04050607, 0x08090A0B, 0x0C0D0E0F)


def test_malformed_messages_are_protocol_errors_naming_the_field():
    with pytest.raises(ProtocolError, match="size 2 < 3"):
        list(rtde.MessageDecoder().feed(b"\x00\x02V"))
    with pytest.raises(ProtocolError, match="15 bytes, expected 16"):
        rtde.decode_controller_version(bytes(15))
    with pytest.raises(ProtocolError, match="output setup frequency"):
        rtde.decode_output_setup(b"\x40\x7f")


def test_setup_payloads_both_ways():
    assert rtde.decode_output_setup(b"\x40\x5f\x40\x00\x00\x00\x00\x00timestamp,actual_q,") == (
        125.0, ["timestamp", "actual_q"])  # the empty name after ur_rtde's trailing comma is dropped
    assert rtde.decode_names(b"input_int_register_0,external_force_torque") == [
        "input_int_register_0", "external_force_torque"]
    assert rtde.encode_setup_reply(2, ["INT32", "IN_USE"]) == b"\x02INT32,IN_USE"
    assert rtde.decode_setup_reply(b"\x00NOT_FOUND") == (0, ["NOT_FOUND"])
    assert rtde.decode_success(b"\x01") and not rtde.decode_success(b"\x00")


def test_types_are_ur_rtdes_table_and_registers_have_their_ranges():
    assert [rtde.output_type(n) for n in ("timestamp", "actual_TCP_pose", "robot_mode", "runtime_state",
                                          "joint_mode", "actual_digital_input_bits", "payload_cog")] == [
        "DOUBLE", "VECTOR6D", "INT32", "UINT32", "VECTOR6INT32", "UINT64", "VECTOR3D"]
    assert rtde.output_type("output_int_register_47") == "INT32"
    assert rtde.output_type("output_int_register_48") is None  # int and double registers: 0..47
    assert rtde.output_type("output_bit_register_64") == "BOOL"
    assert rtde.output_type("output_bit_register_63") is None  # bit registers: 64..127
    assert rtde.input_type("input_double_register_5") == "DOUBLE"
    assert rtde.input_type("output_int_register_0") is None  # an output is no input
    assert rtde.input_type("standard_digital_output_mask") == "UINT8"
    assert rtde.output_type("no_such_output") is None


def test_recipe_packs_values_in_order_and_unpacks_them_back():
    rec = rtde.Recipe(3, ["timestamp", "robot_mode", "actual_tool_accelerometer"], ["DOUBLE", "INT32", "VECTOR3D"])
    payload = rec.pack([1.5, 7, [0.0, 0.0, -2.0]])
    assert payload == (b"\x03" + b"\x3f\xf8" + bytes(6) + b"\x00\x00\x00\x07"
                       + bytes(16) + b"\xc0\x00" + bytes(6))
    assert rec.size == len(payload) == 1 + 8 + 4 + 24
    assert rec.unpack(payload) == [1.5, 7, [0.0, 0.0, -2.0]]
    with pytest.raises(ProtocolError, match="36 bytes, expected 37"):
        rec.unpack(payload[:-1])
    with pytest.raises(ProtocolError, match="recipe id 4, expected 3"):
        rec.unpack(b"\x04" + payload[1:])
