"""UR RTDE codec: bytes in, values out (no sockets, no clocks), shared by the UR driver
(drivers/ur/robot.py), the UR fake (drivers/sim/ur_sessions.py) and their tests.

Facts and sources: docs/protocols/robots.md D.1 (the protocol) and D.2-D.3 (what ur_rtde 1.6.5
sends and expects).

* Framing: ``>HB`` header (message size including the 3-byte header, message type), then the
  payload. :func:`encode_message`, :class:`MessageDecoder` (any fragmentation).
* Message types: :data:`REQUEST_PROTOCOL_VERSION` ``V`` ... :data:`DATA_PACKAGE` ``U``, and the
  payload of each one the driver and the fake exchange (``encode_*`` / ``decode_*``).
* Recipe types: the type of every output and input name as ur_rtde decodes it
  (:func:`output_type`, :func:`input_type`) and :class:`Recipe`, the struct of one recipe's
  ``U`` package (pack / unpack).
* The controller's fixed ports and the numbers of the ``robot_mode``, ``safety_mode`` and
  ``runtime_state`` outputs and of the status bit fields.

Every malformed input raises :class:`drivers.errors.ProtocolError` naming what is wrong.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from drivers.errors import ProtocolError

__all__ = [
    "RTDE_PORT",
    "DASHBOARD_PORT",
    "SCRIPT_PORT",
    "HEADER",
    "REQUEST_PROTOCOL_VERSION",
    "GET_URCONTROL_VERSION",
    "TEXT_MESSAGE",
    "SETUP_OUTPUTS",
    "SETUP_INPUTS",
    "START",
    "PAUSE",
    "DATA_PACKAGE",
    "encode_message",
    "MessageDecoder",
    "encode_protocol_version",
    "decode_protocol_version",
    "encode_success",
    "decode_success",
    "encode_controller_version",
    "decode_controller_version",
    "encode_output_setup",
    "decode_output_setup",
    "encode_input_setup",
    "decode_names",
    "encode_setup_reply",
    "decode_setup_reply",
    "TYPE_FORMATS",
    "TYPE_WIDTHS",
    "register",
    "output_type",
    "input_type",
    "Recipe",
    "ROBOT_MODE_POWER_OFF",
    "ROBOT_MODE_IDLE",
    "ROBOT_MODE_RUNNING",
    "ROBOT_MODE_NAMES",
    "SAFETY_NORMAL",
    "SAFETY_PROTECTIVE_STOP",
    "SAFETY_MODE_NAMES",
    "RUNTIME_STOPPED",
    "RUNTIME_PLAYING",
    "RUNTIME_NAMES",
    "SAFETY_BIT_NORMAL",
    "SAFETY_BIT_PROTECTIVE",
    "STATUS_BIT_POWER_ON",
    "STATUS_BIT_PROGRAM_RUNNING",
]

# The controller's fixed ports: RTDE, and beside it the dashboard server and the script port
# (docs/protocols/robots.md D.2-D.3; they cannot be configured, so parallel fakes need distinct
# host addresses).
RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

# --------------------------------------------------------------------------------------------
# Framing

#: Message header: uint16 size (header included), uint8 type; big-endian.
HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = "V"
GET_URCONTROL_VERSION = "v"
TEXT_MESSAGE = "M"
SETUP_OUTPUTS = "O"
SETUP_INPUTS = "I"
START = "S"
PAUSE = "P"
DATA_PACKAGE = "U"


def encode_message(typ: str, payload: bytes = b"") -> bytes:
    """One RTDE message: the ``>HB`` header (size = 3 + len(payload), type ``typ``, one ASCII
    character) and the payload."""
    size = HEADER.size + len(payload)
    if size > 0xFFFF:
        raise ProtocolError(f"RTDE {typ!r} message of {size} bytes exceeds the 65535 a uint16 size holds")
    return HEADER.pack(size, ord(typ)) + payload


class MessageDecoder:
    """Splits a byte stream into RTDE messages, however it is fragmented: :meth:`feed` bytes as
    they arrive and get the complete ``(type, payload)`` pairs. A size below the header's own 3
    bytes cannot be framed past: ProtocolError (the connection is beyond repair)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> Iterator[tuple[str, bytes]]:
        """The messages completed by ``data``, in order: (type character, payload bytes)."""
        self._buf += data
        while len(self._buf) >= HEADER.size:
            size, typ = HEADER.unpack_from(self._buf)
            if size < HEADER.size:
                raise ProtocolError(f"RTDE message size {size} < 3 (the header alone is 3 bytes)")
            if len(self._buf) < size:
                return
            payload = bytes(self._buf[HEADER.size:size])
            del self._buf[:size]
            yield chr(typ), payload


# --------------------------------------------------------------------------------------------
# Payloads of the setup dialogue

_U8 = struct.Struct(">B")
_U16 = struct.Struct(">H")
_F64 = struct.Struct(">d")
_VERSION = struct.Struct(">IIII")


def _unpack(st: struct.Struct, payload: bytes, what: str) -> tuple:
    if len(payload) < st.size:
        raise ProtocolError(f"RTDE {what}: {len(payload)} bytes, expected {st.size}")
    return st.unpack_from(payload)


def encode_protocol_version(version: int = 2) -> bytes:
    """``V`` request payload: the protocol version asked for (ur_rtde asks for 2)."""
    return _U16.pack(version)


def decode_protocol_version(payload: bytes) -> int:
    """The protocol version a ``V`` request asks for."""
    return _unpack(_U16, payload, "protocol version request")[0]


def encode_success(ok: bool) -> bytes:
    """``V``, ``S`` and ``P`` reply payload: one byte, 1 accepted / 0 refused."""
    return _U8.pack(1 if ok else 0)


def decode_success(payload: bytes) -> bool:
    """A ``V``, ``S`` or ``P`` reply: True if the controller accepted."""
    return bool(_unpack(_U8, payload, "success byte")[0])


def encode_controller_version(version: Sequence[int]) -> bytes:
    """``v`` reply payload: (major, minor, bugfix, build), four uint32."""
    return _VERSION.pack(*version)


def decode_controller_version(payload: bytes) -> tuple[int, int, int, int]:
    """(major, minor, bugfix, build) of a ``v`` reply; ProtocolError unless it is 16 bytes."""
    if len(payload) != _VERSION.size:
        raise ProtocolError(f"RTDE version reply has {len(payload)} bytes, expected 16")
    return _VERSION.unpack(payload)


def _join(names: Sequence[str], trailing_comma: bool) -> bytes:
    return (",".join(names) + ("," if trailing_comma else "")).encode("ascii")


def decode_names(payload: bytes) -> list[str]:
    """Comma-separated names (an ``I`` request, or an ``O`` request after its frequency).
    ur_rtde ends its lists with a comma: the empty last name is not a variable."""
    return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]


def encode_output_setup(frequency_hz: float, names: Sequence[str], trailing_comma: bool = False) -> bytes:
    """``O`` request payload: output frequency (Hz, double) and the names, comma-separated
    (``trailing_comma`` as ur_rtde writes them)."""
    return _F64.pack(float(frequency_hz)) + _join(names, trailing_comma)


def decode_output_setup(payload: bytes) -> tuple[float, list[str]]:
    """(frequency Hz, names) of an ``O`` request; ProtocolError if shorter than its frequency."""
    freq = _unpack(_F64, payload, "output setup frequency")[0]
    return freq, decode_names(payload[_F64.size:])


def encode_input_setup(names: Sequence[str], trailing_comma: bool = False) -> bytes:
    """``I`` request payload: the input names, comma-separated."""
    return _join(names, trailing_comma)


def encode_setup_reply(recipe_id: int, types: Sequence[str]) -> bytes:
    """``O`` / ``I`` reply payload: the recipe id (0: refused) and one type per name, where
    ``NOT_FOUND`` / ``IN_USE`` say why a name was refused."""
    return _U8.pack(recipe_id) + ",".join(types).encode("ascii")


def decode_setup_reply(payload: bytes) -> tuple[int, list[str]]:
    """(recipe id, types) of an ``O`` / ``I`` reply; id 0 means refused."""
    rid = _unpack(_U8, payload, "setup reply recipe id")[0]
    text = payload[_U8.size:].decode("ascii", "replace")
    return rid, text.split(",") if text else []


# --------------------------------------------------------------------------------------------
# Recipe types

#: struct format of each RTDE type (big-endian is the recipe's).
TYPE_FORMATS = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
                "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}
#: number of values of the vector types (every other type is one value).
TYPE_WIDTHS = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}

# Output types as ur_rtde 1.6.5 decodes them (src/robot_state.cpp, rtde.cpp L582-627): it decodes
# ``U`` with this table, not with the types the controller replied, so these are the types to
# pack. Names it has no entry for carry the controller's documented types.
_OUTPUT_TYPES = {
    **{n: "DOUBLE" for n in (
        "timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
        "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
        "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "payload",
        "io_current", "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature")},
    **{n: "VECTOR6D" for n in (
        "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
        "actual_qdd", "actual_current", "actual_current_as_torque", "actual_moment", "joint_control_output",
        "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
        "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench", "payload_inertia",
        "actual_current_window", "tcp_force_scalar")},
    **{n: "VECTOR3D" for n in ("actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity")},
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "robot_mode": "INT32", "safety_mode": "INT32", "tool_output_voltage": "INT32",
    "joint_mode": "VECTOR6INT32",
    **{n: "UINT32" for n in (
        "runtime_state", "robot_status_bits", "safety_status_bits", "output_bit_registers0_to_31",
        "output_bit_registers32_to_63", "input_bit_registers0_to_31", "input_bit_registers32_to_63",
        "tool_mode", "analog_io_types", "tool_analog_input_types", "script_control_line")},
}
_INPUT_TYPES = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}
_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
_REGISTER_TYPE = {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}


def register(name: str) -> tuple[str, str, int] | None:
    """(direction "input"/"output", kind "int"/"double"/"bit", index) of a general purpose
    register name, or None: int and double registers are 0..47, bit registers 64..127."""
    m = _REGISTER.match(name)
    if not m:
        return None
    idx = int(m.group(3))
    lo, top = (64, 127) if m.group(2) == "bit" else (0, 47)
    if not lo <= idx <= top:
        return None
    return m.group(1), m.group(2), idx


def output_type(name: str) -> str | None:
    """The RTDE type of output ``name`` as ur_rtde decodes it, or None if the controller has no
    such output."""
    if name in _OUTPUT_TYPES:
        return _OUTPUT_TYPES[name]
    reg = register(name)
    return None if reg is None else _REGISTER_TYPE[reg[1]]


def input_type(name: str) -> str | None:
    """The RTDE type of input ``name``, or None if the controller has no such input."""
    if name in _INPUT_TYPES:
        return _INPUT_TYPES[name]
    reg = register(name)
    return None if reg is None or reg[0] != "input" else _REGISTER_TYPE[reg[1]]


@dataclass(frozen=True)
class Recipe:
    """One output or input recipe: its id (1, 2, ... per connection and direction), names and
    RTDE types. A ``U`` payload is the id byte and the values packed big-endian in order, the
    vector types as their 3 or 6 values."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    layout: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types):
            raise ValueError(f"recipe {self.recipe_id}: {len(self.names)} names but {len(self.types)} types")
        unknown = [t for t in self.types if t not in TYPE_FORMATS]
        if unknown:
            raise ProtocolError(f"recipe {self.recipe_id}: unknown RTDE types {unknown}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "types", tuple(self.types))
        object.__setattr__(self, "layout", struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in self.types)))

    @property
    def size(self) -> int:
        """Bytes of this recipe's ``U`` payload (the id byte included)."""
        return self.layout.size

    def pack(self, values: Sequence) -> bytes:
        """``U`` payload: this recipe's id and ``values`` (one per name; a vector type's value is
        a sequence of its 3 or 6 numbers)."""
        flat: list = []
        for t, v in zip(self.types, values):
            if t in TYPE_WIDTHS:
                flat.extend(v)
            else:
                flat.append(v)
        return self.layout.pack(self.recipe_id, *flat)

    def unpack(self, payload: bytes) -> list:
        """The values of a ``U`` payload of this recipe, one per name (vector types as lists);
        ProtocolError if its size or recipe id does not match."""
        if len(payload) != self.layout.size:
            raise ProtocolError(f"RTDE data package of recipe {self.recipe_id}: {len(payload)} bytes, "
                                f"expected {self.layout.size}")
        rid, *flat = self.layout.unpack(payload)
        if rid != self.recipe_id:
            raise ProtocolError(f"RTDE data package has recipe id {rid}, expected {self.recipe_id}")
        out, i = [], 0
        for t in self.types:
            n = TYPE_WIDTHS.get(t, 1)
            out.append(list(flat[i:i + n]) if t in TYPE_WIDTHS else flat[i])
            i += n
        return out


# --------------------------------------------------------------------------------------------
# Values of the state outputs (UR RTDE guide; ur_rtde robot_state.h)

ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
ROBOT_MODE_NAMES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
                    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP = 1, 3
SAFETY_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                     6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
# safety_status_bits: bit 0 normal mode, bit 2 protective stopped; robot_status_bits: bit 0
# power on, bit 1 program running.
SAFETY_BIT_NORMAL, SAFETY_BIT_PROTECTIVE = 1 << 0, 1 << 2
STATUS_BIT_POWER_ON, STATUS_BIT_PROGRAM_RUNNING = 1 << 0, 1 << 1
