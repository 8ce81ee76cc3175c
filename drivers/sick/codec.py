"""SICK CoLa-B codec: bytes in, dataclasses out (no sockets, no clocks).

Facts and sources: docs/protocols/sick.md (section numbers below refer to it).

* Framing (section 1): ``02 02 02 02``, payload length as big-endian u32, payload, one checksum
  byte = XOR of the payload. :func:`encode_frame`, :class:`FrameDecoder` (any fragmentation,
  resynchronises after garbage, counts and skips bad frames).
* Telegrams (section 2): ``<kind> <name>[ <binary args>]`` with kind sRN/sRA, sWN/sWA, sMN/sAN,
  sEN/sEA, sSN and the error reply ``sFA`` + u16 code (with or without a space).
  :class:`Telegram`, :func:`decode_telegram`, :func:`encode_command`, :func:`check_reply`.
* The binary LMDscandata telegram, every field (section 6): :func:`decode_scandata` ->
  :class:`ScanData`, and :func:`encode_scandata` (exact inverse, for the fake scanner).
* Wrapping device counters (section 7): :func:`unwrap_array` (a series; one reading at a time
  is cellcal.timesync.unwrap_counter, by the same rule).
* The parameter layouts of the startup dialogue (section 5.1): flex strings, SetAccessMode,
  LMPoutputRange, LMDscandatacfg.

Every malformed input raises :class:`drivers.errors.ProtocolError` naming the field and offset.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime

import numpy as np

from cellcal.scan import Scan
from drivers.base import scan_record
from drivers.errors import DeviceFault, ProtocolError, SopasError

__all__ = [
    "STX",
    "channel_data_offset",
    "FRAME_OVERHEAD",
    "MAX_PAYLOAD",
    "checksum",
    "encode_frame",
    "FrameDecoder",
    "COMMAND_KINDS",
    "REPLY_KINDS",
    "SUCCESS_STATUS",
    "Telegram",
    "decode_telegram",
    "encode_telegram",
    "encode_command",
    "encode_sfa",
    "is_reply_to",
    "check_reply",
    "Channel",
    "Encoder",
    "Position",
    "DeviceTime",
    "Event",
    "ScanData",
    "decode_scandata",
    "encode_scandata",
    "nominal_step_deg",
    "unwrap_array",
    "decode_stream",
    "decode_records",
    "encode_flexstring",
    "decode_flexstring",
    "PASSWORD_HASH",
    "access_mode_args",
    "OutputRange",
    "encode_output_range",
    "decode_output_range",
    "ScanDataConfig",
]

# --------------------------------------------------------------------------------------------
# Framing

STX = b"\x02\x02\x02\x02"
FRAME_OVERHEAD = 9  # STX (4) + length (4) + checksum (1)
# An LMS4000 frame with every channel on is about 6 kB (docs/protocols/sick.md section 6); 64 KiB leaves a wide
# margin and bounds how long a false frame start found in garbage can hold back the stream.
MAX_PAYLOAD = 64 * 1024
MAX_PAYLOAD_LIMIT = 0xFFFFFF  # keeps a length's first byte 0, which the resync relies on


def checksum(payload: bytes) -> int:
    """The CoLa-B checksum of ``payload``: XOR of all its bytes (0 for no bytes)."""
    if not payload:
        return 0
    return int(np.bitwise_xor.reduce(np.frombuffer(payload, dtype=np.uint8)))


def encode_frame(payload: bytes) -> bytes:
    """One CoLa-B frame around ``payload``: STX, big-endian u32 length, payload, XOR."""
    payload = bytes(payload)
    if not 1 <= len(payload) <= 0xFFFFFFFF:
        raise ProtocolError(f"frame: payload of {len(payload)} bytes cannot be framed")
    return STX + len(payload).to_bytes(4, "big") + payload + bytes((checksum(payload),))


class FrameDecoder:
    """Streaming CoLa-B deframer: :meth:`feed` bytes as they arrive, get whole payloads back.

    Bytes may come in any fragmentation. A frame start is an STX whose length is in
    ``[1, max_payload]`` (``max_payload`` at most 16 MiB) and whose checksum matches; anything
    else is skipped one byte at a time
    and the search for STX resumes right behind it, so a good frame is never lost, whether it
    follows garbage, a frame with a bad checksum, or a false STX whose length claims bytes that
    belong to the next frames. Counters (cumulative):

    * ``frames``: good frames returned;
    * ``bad_checksum``: frame starts rejected for their checksum;
    * ``bad_length``: frame starts rejected for a length of 0 or above ``max_payload``;
    * ``truncated``: frame starts still incomplete when :meth:`finish` was called;
    * ``garbage_bytes``: every byte discarded, i.e. not part of a returned frame (this includes
      the bytes of rejected and truncated frames).

    So ``bytes fed == sum(len(payload) + 9) + garbage_bytes + pending``.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD):
        if not 1 <= int(max_payload) <= MAX_PAYLOAD_LIMIT:
            raise ValueError(f"max_payload {max_payload} must be in [1, {MAX_PAYLOAD_LIMIT}]")
        self.max_payload = int(max_payload)
        self._buf = bytearray()
        self.frames = 0
        self.bad_checksum = 0
        self.bad_length = 0
        self.truncated = 0
        self.garbage_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held back: the start of a frame not yet complete (or up to 3 possible STX bytes)."""
        return len(self._buf)

    @property
    def skipped(self) -> int:
        """Rejected frame starts (bad checksum, bad length, truncated)."""
        return self.bad_checksum + self.bad_length + self.truncated

    def feed(self, data: bytes) -> list[bytes]:
        """Add ``data`` and return the payloads of every frame it completes, in order."""
        self._buf += data
        return self._extract(at_eof=False)

    def finish(self) -> list[bytes]:
        """End of input: resolve what is held back and return any frame found inside it.

        An incomplete frame start is dropped (counted in ``truncated``) and the search goes on
        behind it, since a false STX may have claimed bytes that hold complete frames.
        """
        return self._extract(at_eof=True)

    def _extract(self, at_eof: bool) -> list[bytes]:
        buf = self._buf
        out = []
        pos = 0
        n_buf = len(buf)
        while True:
            i = buf.find(STX, pos)
            if i < 0:
                # Keep a tail of 02 bytes: it may be the first part of the next STX.
                keep = 0 if at_eof else _trailing_stx_prefix(buf, pos)
                self.garbage_bytes += n_buf - keep - pos
                pos = n_buf - keep
                break
            # A length's first byte is 0 (max_payload < 2**24), so in a run of more than four
            # 02 bytes only the last four can start a frame.
            while i + 4 < n_buf and buf[i + 4] == 0x02:
                i += 1
            self.garbage_bytes += i - pos
            pos = i
            if n_buf - pos < 8:
                if not at_eof:
                    break
                self.truncated += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            n = int.from_bytes(buf[pos + 4 : pos + 8], "big")
            if n == 0 or n > self.max_payload:
                self.bad_length += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            end = pos + 8 + n + 1
            if end > n_buf:
                if not at_eof:
                    break
                self.truncated += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            payload = bytes(buf[pos + 8 : end - 1])
            if checksum(payload) != buf[end - 1]:
                self.bad_checksum += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            out.append(payload)
            self.frames += 1
            pos = end
        del buf[:pos]
        return out


def _trailing_stx_prefix(buf: bytearray, start: int) -> int:
    """How many of the last (at most 3) bytes of ``buf[start:]`` are 0x02."""
    k = 0
    while k < 3 and len(buf) - k - 1 >= start and buf[len(buf) - k - 1] == 0x02:
        k += 1
    return k


# --------------------------------------------------------------------------------------------
# Telegrams

COMMAND_KINDS = {"sRN": "sRA", "sWN": "sWA", "sMN": "sAN", "sEN": "sEA"}
"""Request kind -> the kind of its reply (read, write, method, event subscription)."""
REPLY_KINDS = frozenset({"sRA", "sWA", "sAN", "sEA", "sSN", "sFA"})
_KINDS = frozenset(COMMAND_KINDS) | REPLY_KINDS

# Methods whose sAN carries a status byte with a command-specific success value (docs/protocols/sick.md 5.2):
# (success value, what another value means).
SUCCESS_STATUS: dict[str, tuple[int, str]] = {
    "SetAccessMode": (1, "login refused: wrong user level or password"),
    "Run": (1, "the device did not leave configuration mode"),
    "mEEwriteall": (1, "parameters not written to EEPROM"),
    "LMCstartmeas": (0, "start of measurement not allowed"),
    "LMCstopmeas": (0, "stop of measurement not allowed"),
    "LMCstandby": (0, "standby not allowed"),
}


@dataclass(frozen=True)
class Telegram:
    """One CoLa-B telegram: ``kind`` (3 ASCII letters, e.g. "sRN"), ``name`` (the variable,
    method or event, e.g. "LMDscandata"; "" for sFA) and ``args`` (the binary parameters after
    the single space that follows the name; for sFA the u16 error code)."""

    kind: str
    name: str
    args: bytes = b""

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ProtocolError(f"telegram: unknown command type {self.kind!r}")
        if not isinstance(self.args, bytes):
            object.__setattr__(self, "args", bytes(self.args))
        if self.kind == "sFA":
            if self.name != "" or len(self.args) != 2:
                raise ProtocolError("telegram sFA: carries no name and exactly a u16 error code")
        elif not _valid_name(self.name):
            raise ProtocolError(f"telegram {self.kind}: name {self.name!r} is not printable ASCII without spaces")

    @classmethod
    def sfa(cls, code: int) -> Telegram:
        """The error reply for SOPAS error ``code`` (u16)."""
        return cls("sFA", "", _pack_checked(">H", code, "sFA error code"))

    @property
    def error_code(self) -> int | None:
        """The SOPAS error code of an sFA reply, else None."""
        return int.from_bytes(self.args, "big") if self.kind == "sFA" else None

    @property
    def is_request(self) -> bool:
        return self.kind in COMMAND_KINDS

    def payload(self) -> bytes:
        """The frame payload. sFA goes out without a space before the code, as real devices
        send it; an sWA without arguments keeps the trailing space real LMS1xx/5xx send."""
        if self.kind == "sFA":
            return b"sFA" + self.args
        head = self.kind.encode("ascii") + b" " + self.name.encode("ascii")
        if self.args or self.kind == "sWA":
            return head + b" " + self.args
        return head

    def __str__(self) -> str:
        if self.kind == "sFA":
            return f"sFA {self.error_code}"
        return f"{self.kind} {self.name}" + (f" <{self.args.hex(' ')}>" if self.args else "")


def _valid_name(name) -> bool:
    return isinstance(name, str) and name != "" and all("!" <= c <= "~" for c in name)


def decode_telegram(payload: bytes) -> Telegram:
    """Parse one frame payload. The name ends at the first space; the arguments are everything
    after that space (so "sWA X" and "sWA X " both have no arguments). sFA is accepted with or
    without a space before its u16 code."""
    payload = bytes(payload)
    try:
        kind = payload[:3].decode("ascii")
    except UnicodeDecodeError:
        kind = None
    if kind not in _KINDS:
        raise ProtocolError(f"telegram: unknown command type {payload[:3]!r} (payload {len(payload)} bytes)")
    if kind == "sFA":
        rest = payload[3:]
        if len(rest) == 3 and rest[0] == 0x20:
            rest = rest[1:]
        if len(rest) != 2:
            raise ProtocolError(f"telegram sFA: expected a u16 error code, got {payload[3:].hex(' ')!r}")
        return Telegram("sFA", "", rest)
    if len(payload) < 5 or payload[3] != 0x20:
        raise ProtocolError(f"telegram {kind}: expected a space and a name after the command type")
    rest = payload[4:]
    j = rest.find(b" ")
    raw_name, args = (rest, b"") if j < 0 else (rest[:j], rest[j + 1 :])
    try:
        name = raw_name.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"telegram {kind}: name {raw_name[:40]!r} is not ASCII") from None
    return Telegram(kind, name, args)


def encode_telegram(t: Telegram) -> bytes:
    """The whole frame of telegram ``t``."""
    return encode_frame(t.payload())


def encode_command(kind: str, name: str, args: bytes = b"") -> bytes:
    """The whole frame of ``<kind> <name>[ <args>]``, e.g. ``encode_command("sEN", "LMDscandata", b"\\x01")``."""
    return encode_telegram(Telegram(kind, name, bytes(args)))


def encode_sfa(code: int, *, space: bool = False) -> bytes:
    """The whole frame of an sFA reply; ``space=True`` gives the "sFA <code>" variant that the
    2024 operating instructions print (docs/protocols/sick.md section 2)."""
    t = Telegram.sfa(code)
    return encode_frame(b"sFA" + (b" " if space else b"") + t.args)


def is_reply_to(request: Telegram, reply: Telegram) -> bool:
    """True if ``reply`` answers ``request``: the matching reply kind with the same name, or sFA
    (which names nothing, so it answers the one outstanding request). Scans (sSN) and other
    interleaved telegrams give False: skip them while waiting."""
    if reply.kind == "sFA":
        return True
    return reply.kind == COMMAND_KINDS.get(request.kind) and reply.name == request.name


def check_reply(request: Telegram | str, reply: Telegram) -> Telegram:
    """Return ``reply`` if it is a successful answer to ``request``, else raise.

    ``request`` is the request telegram (kind and name checked) or just its name. Raises
    SopasError for sFA (with the SOPAS code), ProtocolError for a reply to another command (or
    an sEA that does not echo the sEN argument), and DeviceFault when a method's status byte is
    not its success value (SetAccessMode and Run answer 1, LMCstartmeas 0: SUCCESS_STATUS).
    """
    if isinstance(request, Telegram):
        name, label, expected = request.name, f"{request.kind} {request.name}", COMMAND_KINDS.get(request.kind)
        if expected is None:
            raise ProtocolError(f"{label}: is not a request")
    else:
        name, label, expected = str(request), str(request), None
    if reply.kind == "sFA":
        raise SopasError(reply.error_code, request=label)
    ok_kind = reply.kind == expected if expected else reply.kind in ("sRA", "sWA", "sAN", "sEA")
    if not ok_kind or reply.name != name:
        raise ProtocolError(f"{label}: unexpected reply {reply.kind} {reply.name}")
    if reply.kind == "sAN" and name in SUCCESS_STATUS:
        success, meaning = SUCCESS_STATUS[name]
        if len(reply.args) < 1:
            raise ProtocolError(f"{label}: reply sAN {name} carries no status byte")
        if reply.args[0] != success:
            raise DeviceFault(
                f"{label}: device answered status {reply.args[0]}, expected {success} ({meaning})", code=reply.args[0]
            )
    if reply.kind == "sEA" and isinstance(request, Telegram) and request.args and reply.args != request.args:
        raise ProtocolError(f"{label}: sEA echoes {reply.args.hex(' ')!r}, expected {request.args.hex(' ')!r}")
    return reply


def _pack_checked(fmt: str, value, what: str) -> bytes:
    try:
        return struct.pack(fmt, value)
    except struct.error as e:
        raise ProtocolError(f"{what}: cannot encode {value!r}: {e}") from e


# --------------------------------------------------------------------------------------------
# LMDscandata


@functools.lru_cache(maxsize=1024)
def _f32_decimal(raw: bytes) -> float:
    """The big-endian float32 ``raw`` as the shortest decimal that reads back as it (0.1, not
    0.100000001490116), so scaled values print as the device meant them; packing it as float32
    restores ``raw``. Keyed by the bytes, so -0.0 and NaN keep their bits."""
    (x,) = struct.unpack(">f", raw)
    d = float(str(np.float32(x)))
    return d if struct.pack(">f", d) == raw else x


@dataclass(frozen=True, eq=False)
class Channel:
    """One output channel of a scan.

    ``name``: 5 ASCII characters (DIST1, RSSI1, REFL1, ANGL1, QLTY1, ...). ``scale`` and
    ``offset``: float32 in the telegram; value = raw * scale + offset. ``start_angle``: int32
    and ``step``: uint16, both in 1/10000 deg. ``data``: (n,) raw values, uint16 for a 16-bit
    channel, uint8 for an 8-bit one (read-only views into the telegram when decoded).
    """

    name: str
    scale: float
    offset: float
    start_angle: int
    step: int
    data: np.ndarray

    def __post_init__(self):
        d = self.data
        if not (isinstance(d, np.ndarray) and d.ndim == 1 and d.dtype.kind == "u" and d.dtype.itemsize in (1, 2)):
            raise ProtocolError(f"channel {self.name!r}: data must be a 1-D uint8 or uint16 array")
        if not (isinstance(self.name, str) and len(self.name) == 5 and self.name.isascii()):
            raise ProtocolError(f"channel {self.name!r}: name must be 5 ASCII characters")

    @classmethod
    def from_values(cls, name: str, values, *, start_angle: int, step: int, scale: float = 1.0,
                    offset: float = 0.0, bits: int = 16) -> Channel:
        """Build a channel from physical ``values`` (n,): raw = round((value - offset) / scale).
        Raises ProtocolError if a raw value does not fit in ``bits`` (16 or 8)."""
        if bits not in (8, 16):
            raise ProtocolError(f"channel {name!r}: bits must be 8 or 16, not {bits}")
        v = np.asarray(values, dtype=float).reshape(-1)
        raw = np.rint((v - offset) / scale)
        top = (1 << bits) - 1
        bad = ~np.isfinite(raw) | (raw < 0) | (raw > top)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ProtocolError(f"channel {name!r}: value {float(v[i])!r} at index {i} does not fit in {bits} bits")
        return cls(name, float(scale), float(offset), int(start_angle), int(step), raw.astype(np.uint16 if bits == 16 else np.uint8))

    @property
    def bits(self) -> int:
        return 8 * self.data.dtype.itemsize

    @property
    def start_angle_deg(self) -> float:
        return self.start_angle / 10000.0

    @property
    def step_deg(self) -> float:
        return self.step / 10000.0

    def values(self) -> np.ndarray:
        """(n,) float64 raw * scale + offset (for a 1/10-mm DIST channel: mm)."""
        inv = 1.0 / self.scale if self.scale else 0.0
        # Dividing by an integral reciprocal (10 for scale 0.1) rounds each value correctly.
        if inv and inv == round(inv):
            v = self.data / inv
        else:
            v = self.data * self.scale
        return v + self.offset if self.offset else v


@dataclass(frozen=True)
class Encoder:
    """One encoder block: ``position`` u32 (ticks), ``speed`` u16 (ticks/mm per the manual)."""

    position: int
    speed: int


@dataclass(frozen=True)
class Position:
    """The optional position block: six float32 (x, y, z, rot_x, rot_y, rot_z), the rotation
    type u8 (0 none, 1 pitch, 2 roll, 3 free) and the transmit-device-name flag u8."""

    x: float
    y: float
    z: float
    rot_x: float
    rot_y: float
    rot_z: float
    rotation_type: int = 0
    transmit_name: int = 0


@dataclass(frozen=True)
class DeviceTime:
    """The optional time block: the device's calendar clock (absolute only with NTP)."""

    year: int
    month: int
    day: int
    hour: int
    minute: int
    second: int
    microsecond: int

    def to_datetime(self) -> datetime:
        """A naive datetime (the device clock has no time zone). ProtocolError if invalid."""
        try:
            return datetime(self.year, self.month, self.day, self.hour, self.minute, self.second, self.microsecond)
        except ValueError as e:
            raise ProtocolError(f"LMDscandata time block {self}: not a valid date: {e}") from e


@dataclass(frozen=True)
class Event:
    """The optional event block: ``kind`` (4 ASCII, "FDIN"), encoder position u32, event time
    u32 (us since start-up) and angle int32 (1/10000 deg)."""

    kind: str
    encoder_position: int
    time_us: int
    angle: int


# First raw distance that is a measurement; 0 = no return, 1-15 reserved (dazzled, ...), per
# the LMS4400 OI (docs/protocols/sick.md section 6). Below every SICK scanner's minimum range in any unit.
FIRST_VALID_RAW = 16


@dataclass(frozen=True, eq=False)
class ScanData:
    """Every field of one binary LMDscandata telegram (docs/protocols/sick.md section 6), raw as sent.

    Counters are u16 (``telegram_counter``, ``scan_counter``: they wrap, see :func:`unwrap_array`),
    device times u32 microseconds since power-on (``time_since_startup_us`` at the first shot,
    ``time_of_transmission_us``; they wrap every 71.6 min). ``device_status``, ``inputs`` and
    ``outputs`` are the two status bytes each, read as a big-endian u16 (0 = OK; real LMS1xx
    send 0x0100 in normal use). ``layer_angle`` is reserved (0) on the LMS4000.
    ``scan_frequency`` is in 1/100 Hz (60000 = 600 Hz), ``measurement_frequency`` in 100 Hz.
    ``channels16`` / ``channels8``: the 16- and 8-bit output channels, in telegram order.
    """

    version: int = 1
    device_number: int = 0
    serial_number: int = 0
    device_status: int = 0
    telegram_counter: int = 0
    scan_counter: int = 0
    time_since_startup_us: int = 0
    time_of_transmission_us: int = 0
    inputs: int = 0
    outputs: int = 0
    layer_angle: int = 0
    scan_frequency: int = 60000
    measurement_frequency: int = 8640
    encoders: tuple[Encoder, ...] = ()
    channels16: tuple[Channel, ...] = ()
    channels8: tuple[Channel, ...] = ()
    position: Position | None = None
    name: str | None = None
    comment: str | None = None
    time: DeviceTime | None = None
    event: Event | None = None

    def __post_init__(self):
        for group, bits in ((self.channels16, 16), (self.channels8, 8)):
            for ch in group:
                if ch.bits != bits:
                    raise ProtocolError(f"LMDscandata: channel {ch.name} has {ch.bits}-bit data in the {bits}-bit list")

    @property
    def scan_frequency_hz(self) -> float:
        return self.scan_frequency / 100.0

    @property
    def measurement_frequency_hz(self) -> float:
        return self.measurement_frequency * 100.0

    def channel(self, name: str) -> Channel | None:
        """The first 16- or 8-bit channel called ``name``, or None."""
        for ch in self.channels16 + self.channels8:
            if ch.name == name:
                return ch
        return None

    def dist(self) -> Channel:
        """The first-echo distance channel DIST1 (ProtocolError if absent)."""
        ch = self.channel("DIST1")
        if ch is None:
            names = [c.name for c in self.channels16 + self.channels8]
            raise ProtocolError(f"LMDscandata scan {self.scan_counter}: no DIST1 channel (channels {names})")
        return ch

    def ranges_mm(self) -> np.ndarray:
        """(n,) float64 DIST1 ranges, mm: raw * scale + offset with the telegram's own scale
        (0.1 on the LMS4000, 1.0 on the LMS1xx); reserved raw values (< 16) give 0 = no return."""
        ch = self.dist()
        r = ch.values()
        r[ch.data < FIRST_VALID_RAW] = 0.0
        return r

    def rssi(self) -> np.ndarray | None:
        """(n,) float64 RSSI1 (or REFL1) values scaled by the telegram, or None if not sent."""
        ch = self.channel("RSSI1") or self.channel("REFL1")
        return None if ch is None else ch.values()

    @property
    def start_angle_deg(self) -> float:
        """Angle of beam 0 of DIST1 in the device's angle convention, deg (55 on the LMS4000)."""
        return self.dist().start_angle_deg

    @property
    def step_deg(self) -> float:
        """DIST1's beam step exactly as the telegram gives it, deg (0.0833 on the LMS4000)."""
        return self.dist().step_deg

    def to_scan(self, exact_step: bool = True) -> Scan:
        """A cellcal Scan (radians) of DIST1, with RSSI1/REFL1 as ``rssi`` when present.

        The telegram's step is the true step rounded to 1/10000 deg; the LMS4000's 833 stands for
        1/12 deg, and using 0.0833 would misplace the last of 841 beams by 0.028 deg (1.5 mm
        at 3 m). ``exact_step`` (default) uses :func:`nominal_step_deg`; False the raw value.
        Angles are the device's own (no shift): beam i at start + i * step.
        """
        ch = self.dist()
        step_deg = nominal_step_deg(ch.step) if exact_step else ch.step_deg
        meta = {
            "scan_counter": self.scan_counter,
            "telegram_counter": self.telegram_counter,
            "time_since_startup_us": self.time_since_startup_us,
            "time_of_transmission_us": self.time_of_transmission_us,
            "serial": self.serial_number,
            "device_status": self.device_status,
        }
        return Scan(self.ranges_mm(), math.radians(ch.start_angle_deg), math.radians(step_deg), self.rssi(), meta)

    def to_record(self, scan_stamp_s: float | None = None, exact_step: bool = True) -> dict:
        """The scan's drivers.base.scan_record, as `cellcal scanner decode --jsonl` prints it, with
        its ``scan_stamp_s`` (host wall clock, s; None: a raw stream has no host time). Angles
        are the telegram's degrees, ``step_deg`` as :meth:`to_scan` takes it (``exact_step``)."""
        ch = self.dist()
        return scan_record(
            ch.start_angle_deg, nominal_step_deg(ch.step) if exact_step else ch.step_deg, self.ranges_mm(), self.rssi(),
            {"scan_counter": self.scan_counter, "telegram_counter": self.telegram_counter,
             "time_since_startup_us": self.time_since_startup_us,
             "time_of_transmission_us": self.time_of_transmission_us, "serial": self.serial_number},
            scan_stamp_s=scan_stamp_s)


def nominal_step_deg(step: int) -> float:
    """The beam step meant by a telegram step of ``step`` (1/10000 deg), deg.

    SICK resolutions are 1/n deg; the telegram rounds them to 1/10000 deg (1/12 -> 833,
    1/6 -> 1667, 1/3 -> 3333). When ``step`` is such a rounding of 1/n, return 1/n, else step / 10000.
    """
    if step <= 0:
        return step / 10000.0
    n = round(10000.0 / step)
    if n >= 1 and abs(1.0 / n - step / 10000.0) <= 0.5e-4:
        return 1.0 / n
    return step / 10000.0


_HEADER = struct.Struct(">HHIHHHIIHHhIIH")  # 38 bytes, frame offsets 24..62, ending with the encoder count
_HEADER_FIELDS = (
    "version", "device_number", "serial_number", "device_status", "telegram_counter", "scan_counter",
    "time_since_startup_us", "time_of_transmission_us", "inputs", "outputs", "layer_angle",
    "scan_frequency", "measurement_frequency",
)
_HEADER_FORMATS = "HHIHHHIIHHhII"
_U16 = struct.Struct(">H")
_ENCODER = struct.Struct(">IH")
_CHANNEL = struct.Struct(">5s4s4siHH")  # name, scale, offset (float32), start angle, step, count: 21 bytes
_POSITION = struct.Struct(">6fBB")
_TIME = struct.Struct(">HBBBBBI")
_EVENT = struct.Struct(">4sIIi")
_DT16 = np.dtype(">u2")
_DT8 = np.dtype(np.uint8)


class _Reader:
    """A cursor over the telegram arguments that names the field when bytes run out."""

    __slots__ = ("buf", "off")

    def __init__(self, buf: bytes):
        self.buf = buf
        self.off = 0

    def need(self, n: int, what: str) -> int:
        off = self.off
        if off + n > len(self.buf):
            raise ProtocolError(
                f"LMDscandata: truncated at {what} (needs {n} bytes at offset {off}, {len(self.buf) - off} left)"
            )
        self.off = off + n
        return off

    def unpack(self, st: struct.Struct, what: str):
        return st.unpack_from(self.buf, self.need(st.size, what))

    def u16(self, what: str) -> int:
        return _U16.unpack_from(self.buf, self.need(2, what))[0]

    def flag(self, what: str) -> bool:
        v = self.u16(what)
        if v > 1:
            raise ProtocolError(f"LMDscandata: {what} is {v} at offset {self.off - 2} (expected 0 or 1)")
        return v == 1

    def string(self, what: str) -> str:
        n = self.u16(f"{what} length")
        off = self.need(n, what)
        return self.buf[off : off + n].decode("latin-1")


def _read_channels(r: _Reader, bits: int) -> tuple[Channel, ...]:
    n = r.u16(f"number of {bits}-bit channels")
    dt = _DT16 if bits == 16 else _DT8
    out = []
    for k in range(n):
        raw_name, scale, offset, start, step, count = r.unpack(_CHANNEL, f"{bits}-bit channel {k + 1} header")
        try:
            name = raw_name.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError(f"LMDscandata: {bits}-bit channel {k + 1} name {raw_name!r} is not ASCII") from None
        off = r.need(count * dt.itemsize, f"{bits}-bit channel {name} data ({count} values)")
        data = np.frombuffer(r.buf, dtype=dt, count=count, offset=off)
        out.append(Channel(name, _f32_decimal(scale), _f32_decimal(offset), start, step, data))
    return tuple(out)


def decode_scandata(args: bytes) -> ScanData:
    """Decode the arguments of an ``sSN LMDscandata`` (or ``sRA LMDscandata``) telegram, i.e.
    the bytes after "sSN LMDscandata ", into every field. ProtocolError names the field at which
    the bytes run out, a flag that is not 0/1, and any bytes left over."""
    args = bytes(args)
    r = _Reader(args)
    *head, n_enc = r.unpack(_HEADER, "header")
    encoders = tuple(Encoder(*r.unpack(_ENCODER, f"encoder {k + 1}")) for k in range(n_enc))
    channels16 = _read_channels(r, 16)
    channels8 = _read_channels(r, 8)
    position = Position(*r.unpack(_POSITION, "position block")) if r.flag("position flag") else None
    name = r.string("device name") if r.flag("name flag") else None
    comment = r.string("comment") if r.flag("comment flag") else None
    time = DeviceTime(*r.unpack(_TIME, "time block")) if r.flag("time flag") else None
    event = None
    if r.flag("event flag"):
        kind, pos, t_us, angle = r.unpack(_EVENT, "event block")
        event = Event(kind.decode("latin-1"), pos, t_us, angle)
    if r.off != len(args):
        raise ProtocolError(f"LMDscandata: {len(args) - r.off} bytes left over after the event flag (offset {r.off})")
    return ScanData(*head, encoders, channels16, channels8, position, name, comment, time, event)


def _pack_header(sd: ScanData) -> bytes:
    values = [getattr(sd, f) for f in _HEADER_FIELDS]
    try:
        return _HEADER.pack(*values, len(sd.encoders))
    except struct.error:
        for f, fmt, v in zip(_HEADER_FIELDS, _HEADER_FORMATS, values):
            _pack_checked(">" + fmt, v, f"LMDscandata field {f}")
        raise


def channel_data_offset(frame: bytes, name: str) -> int:
    """Byte offset, in an encoded LMDscandata frame, of the first raw value of channel ``name``
    (5 ASCII characters): just after its 21-byte header. The header is found by the channel's
    name; the first occurrence is the header, since every channel's header precedes its data and
    the fields before the channels hold no such text. ProtocolError if the frame has none."""
    i = frame.find(name.encode("ascii"))
    if i < 0:
        raise ProtocolError(f"LMDscandata frame: no channel {name!r}")
    return i + _CHANNEL.size


def _pack_channels(channels: Sequence[Channel], bits: int) -> list[bytes]:
    parts = [_pack_checked(">H", len(channels), f"number of {bits}-bit channels")]
    dt = _DT16 if bits == 16 else _DT8
    for ch in channels:
        try:
            parts.append(_CHANNEL.pack(ch.name.encode("ascii"), struct.pack(">f", ch.scale), struct.pack(">f", ch.offset),
                                       ch.start_angle, ch.step, ch.data.size))
        except (struct.error, OverflowError) as e:
            raise ProtocolError(f"LMDscandata channel {ch.name}: cannot encode its header: {e}") from e
        parts.append(ch.data.astype(dt, copy=False).tobytes())
    return parts


def _pack_string(s: str, what: str) -> bytes:
    b = s.encode("latin-1")
    return _pack_checked(">H", len(b), f"LMDscandata {what} length") + b


def encode_scandata(sd: ScanData) -> bytes:
    """The telegram arguments for ``sd`` (the exact inverse of :func:`decode_scandata`):
    prefix with ``b"sSN LMDscandata "`` and frame it to send it."""
    parts = [_pack_header(sd)]
    parts += [_pack_encoder(e) for e in sd.encoders]
    parts += _pack_channels(sd.channels16, 16)
    parts += _pack_channels(sd.channels8, 8)
    if sd.position is None:
        parts.append(b"\x00\x00")
    else:
        p = sd.position
        try:
            parts.append(b"\x00\x01" + _POSITION.pack(p.x, p.y, p.z, p.rot_x, p.rot_y, p.rot_z, p.rotation_type, p.transmit_name))
        except struct.error as e:
            raise ProtocolError(f"LMDscandata position block {p}: {e}") from e
    parts.append(b"\x00\x00" if sd.name is None else b"\x00\x01" + _pack_string(sd.name, "device name"))
    parts.append(b"\x00\x00" if sd.comment is None else b"\x00\x01" + _pack_string(sd.comment, "comment"))
    if sd.time is None:
        parts.append(b"\x00\x00")
    else:
        t = sd.time
        try:
            parts.append(b"\x00\x01" + _TIME.pack(t.year, t.month, t.day, t.hour, t.minute, t.second, t.microsecond))
        except struct.error as e:
            raise ProtocolError(f"LMDscandata time block {t}: {e}") from e
    if sd.event is None:
        parts.append(b"\x00\x00")
    else:
        ev = sd.event
        try:
            parts.append(b"\x00\x01" + _EVENT.pack(ev.kind.encode("latin-1"), ev.encoder_position, ev.time_us, ev.angle))
        except struct.error as e:
            raise ProtocolError(f"LMDscandata event block {ev}: {e}") from e
    return b"".join(parts)


def _pack_encoder(e: Encoder) -> bytes:
    try:
        return _ENCODER.pack(e.position, e.speed)
    except struct.error as err:
        raise ProtocolError(f"LMDscandata encoder {e}: {err}") from err


# --------------------------------------------------------------------------------------------
# Wrapping counters


def unwrap_array(raw, bits: int) -> np.ndarray:
    """(n,) int64 unwrapped counter values from (n,) raw ``bits``-wide readings (first kept as
    is), with cellcal.timesync.unwrap_counter's rule between neighbours: a modular step of less
    than half the range forward counts as forward, a larger one as a small step back (so jitter
    never adds a whole wrap). bits = 32 for the us clocks (wrap every 71.6 min), 16 for the
    telegram and scan counters (~109 s at 600 Hz)."""
    v = np.asarray(raw, dtype=np.int64).reshape(-1)
    if v.size == 0:
        return v.copy()
    m = np.int64(1) << bits
    d = np.diff(v) % m
    d = np.where(d >= m >> 1, d - m, d)
    return np.concatenate([v[:1], v[0] + np.cumsum(d)])


# --------------------------------------------------------------------------------------------
# Streams (for `cellcal scanner decode`)


def _is_scandata(t: Telegram) -> bool:
    return t.name == "LMDscandata" and t.kind in ("sSN", "sRA") and len(t.args) > 1


def decode_stream(data: bytes | Iterable[bytes], decoder: FrameDecoder | None = None) -> Iterator[Telegram | ScanData]:
    """Decode a raw CoLa-B byte stream (bytes, or an iterable of chunks in any split): yields a
    ScanData for each LMDscandata telegram (sSN stream or sRA poll answer) and a Telegram for
    every other frame, in order. Pass ``decoder`` to read its counters afterwards (garbage and
    bad frames are skipped and counted there). A frame that passes its checksum but does not
    parse raises ProtocolError naming its index."""
    dec = decoder if decoder is not None else FrameDecoder()
    chunks = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
    index = 0
    for chunk in chunks:
        for payload in dec.feed(chunk):
            yield _decode_item(payload, index)
            index += 1
    for payload in dec.finish():
        yield _decode_item(payload, index)
        index += 1


def _decode_item(payload: bytes, index: int) -> Telegram | ScanData:
    try:
        t = decode_telegram(payload)
        return decode_scandata(t.args) if _is_scandata(t) else t
    except ProtocolError as e:
        raise ProtocolError(f"frame {index}: {e}") from e


def decode_records(chunks: Iterable[bytes], decoder: FrameDecoder | None = None) -> Iterator[dict]:
    """:meth:`ScanData.to_record` for every LMDscandata telegram in a raw CoLa-B byte stream (what
    ``nc host 2112 > FILE`` saves). Other telegrams are skipped (they are replies and events,
    not scans). Raises ProtocolError if the stream holds no CoLa-B frame at all, saying so when
    it looks like CoLa-A (ASCII, port 2111)."""
    dec = decoder if decoder is not None else FrameDecoder()
    seen = bytearray()
    total = 0

    def counted():
        nonlocal total
        for c in chunks:
            if len(seen) < 2:
                seen.extend(c[: 2 - len(seen)])
            total += len(c)
            yield c

    for item in decode_stream(counted(), dec):
        if isinstance(item, ScanData):
            yield item.to_record()
    if dec.frames == 0:
        hint = ""
        if bytes(seen[:2]) == b"\x02s":
            hint = ": it looks like CoLa-A (ASCII, 02 's' ... 03); only CoLa-B (binary, port 2112) is decoded"
        raise ProtocolError(f"no CoLa-B frame in {total} bytes{hint}")


# --------------------------------------------------------------------------------------------
# Parameters of the startup dialogue (docs/protocols/sick.md sections 2 and 5.1)


def encode_flexstring(s: str) -> bytes:
    """A SOPAS flex string: u16 length + the bytes (latin-1)."""
    b = s.encode("latin-1")
    return _pack_checked(">H", len(b), "flex string length") + b


def decode_flexstring(args: bytes, offset: int = 0) -> tuple[str, int]:
    """Read a flex string at ``offset``: (string, offset after it)."""
    if offset + 2 > len(args):
        raise ProtocolError(f"flex string: no length at offset {offset} ({len(args)} bytes)")
    n = int.from_bytes(args[offset : offset + 2], "big")
    end = offset + 2 + n
    if end > len(args):
        raise ProtocolError(f"flex string: length {n} at offset {offset} runs past the {len(args)} bytes")
    return bytes(args[offset + 2 : end]).decode("latin-1"), end


# User level -> password hash, as sick_scan_xd sends them (launch/sick_lms_4xxx.launch).
PASSWORD_HASH = {3: 0xF4724744, 4: 0x81BE23AA}


def access_mode_args(level: int = 3, password_hash: int | None = None) -> bytes:
    """Arguments of ``sMN SetAccessMode``: u8 user level + u32 password hash (default: the
    known hash of that level; 3 = authorised client)."""
    if password_hash is None:
        if level not in PASSWORD_HASH:
            raise ProtocolError(f"SetAccessMode: no known password hash for user level {level}")
        password_hash = PASSWORD_HASH[level]
    return _pack_checked(">B", level, "SetAccessMode level") + _pack_checked(">I", password_hash, "SetAccessMode password hash")


@dataclass(frozen=True)
class OutputRange:
    """One LMPoutputRange sector, all in 1/10000 deg: ``resolution`` u32 (833 on the LMS4000),
    ``start_angle`` and ``stop_angle`` int32 (SOPAS angles: 550000..1250000 = 55..125 deg)."""

    resolution: int
    start_angle: int
    stop_angle: int


_SECTOR = struct.Struct(">Iii")


def encode_output_range(sectors: Sequence[OutputRange]) -> bytes:
    """Arguments of ``sWN LMPoutputRange`` / ``sRA LMPoutputRange``: u16 count + the sectors."""
    parts = [_pack_checked(">H", len(sectors), "LMPoutputRange sector count")]
    for s in sectors:
        try:
            parts.append(_SECTOR.pack(s.resolution, s.start_angle, s.stop_angle))
        except struct.error as e:
            raise ProtocolError(f"LMPoutputRange sector {s}: {e}") from e
    return b"".join(parts)


def decode_output_range(args: bytes) -> tuple[OutputRange, ...]:
    """The sectors of an LMPoutputRange value (ProtocolError unless the size is exact)."""
    if len(args) < 2:
        raise ProtocolError(f"LMPoutputRange: {len(args)} bytes, no sector count")
    n = int.from_bytes(args[:2], "big")
    if len(args) != 2 + n * _SECTOR.size:
        raise ProtocolError(f"LMPoutputRange: {n} sectors need {2 + n * _SECTOR.size} bytes, got {len(args)}")
    return tuple(OutputRange(*_SECTOR.unpack_from(args, 2 + k * _SECTOR.size)) for k in range(n))


@dataclass(frozen=True)
class ScanDataConfig:
    """The 13 bytes of LMDscandatacfg (sick_scan_xd's packing, docs/protocols/sick.md section 5.1).

    ``output_channel`` (bytes 0-1, little-endian per sick_scan_xd: 1 = first echo);
    ``remission`` (byte 2: 1 = RSSI/REFL on; amiga reads it as a mask, 2 ANGL, 4 QLTY);
    ``resolution_16bit`` (byte 3: remission as 16-bit); ``unit`` (byte 4: 0 RSSI digits,
    1 REFL %); ``encoder`` (bytes 5-6, little-endian); ``position``, ``name``, ``comment``,
    ``time`` (bytes 7-10, 0/1 blocks in the telegram); ``output_interval`` (bytes 11-12,
    big-endian: every n-th scan).
    """

    output_channel: int = 1
    remission: int = 1
    resolution_16bit: int = 1
    unit: int = 0
    encoder: int = 0
    position: int = 0
    name: int = 0
    comment: int = 0
    time: int = 1
    output_interval: int = 1

    _ST = struct.Struct("<HBBBHBBBB")

    def encode(self) -> bytes:
        try:
            head = self._ST.pack(self.output_channel, self.remission, self.resolution_16bit, self.unit, self.encoder,
                                 self.position, self.name, self.comment, self.time)
            return head + struct.pack(">H", self.output_interval)
        except struct.error as e:
            raise ProtocolError(f"LMDscandatacfg {self}: {e}") from e

    @classmethod
    def decode(cls, args: bytes) -> ScanDataConfig:
        if len(args) != 13:
            raise ProtocolError(f"LMDscandatacfg: expected 13 bytes, got {len(args)}")
        return cls(*cls._ST.unpack_from(args, 0), int.from_bytes(args[11:13], "big"))
