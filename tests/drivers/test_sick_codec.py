"""SICK CoLa-B codec against a real LMS111 session, sick_scan_xd's LMS4xxx startup dialogue and
the reference telegrams of docs/protocols/sick.md (sections 2, 3, 5.1, 6)."""

import itertools
import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellcal.timesync import unwrap_counter
from drivers.errors import DeviceFault, DriverError, ProtocolError, SopasError
from drivers.sick.codec import (
    MAX_PAYLOAD,
    STX,
    Channel,
    DeviceTime,
    Encoder,
    Event,
    FrameDecoder,
    OutputRange,
    Position,
    ScanData,
    ScanDataConfig,
    Telegram,
    access_mode_args,
    check_reply,
    decode_flexstring,
    decode_output_range,
    decode_scandata,
    decode_stream,
    decode_telegram,
    encode_command,
    encode_flexstring,
    encode_frame,
    encode_output_range,
    encode_scandata,
    encode_sfa,
    encode_telegram,
    is_reply_to,
    nominal_step_deg,
    unwrap_array,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "sick"
SCAN_PREFIX = b"sSN LMDscandata "


def _xor(b: bytes) -> int:
    x = 0
    for v in b:
        x ^= v
    return x


@pytest.fixture(scope="module")
def recording():
    """(time_relative_s, whole frame bytes) for each of the 277 recorded CoLa-B frames."""
    entries = json.loads((DATA / "20210302_lms111.pcapng.json").read_text())
    out = []
    for e in entries:
        tcp = e["_source"]["layers"]["tcp"]
        out.append((float(tcp["Timestamps"]["tcp.time_relative"]), bytes.fromhex(tcp["tcp.payload"].replace(":", ""))))
    return out


@pytest.fixture(scope="module")
def frames(recording):
    return [f for _, f in recording]


@pytest.fixture(scope="module")
def scan_frames(frames):
    return [f for f in frames if f[8:24] == SCAN_PREFIX]


@pytest.fixture(scope="module")
def stream(frames):
    return b"".join(frames)


# ---------------------------------------------------------------------------------------------
# The recording


def test_recording_deframes_into_every_frame_and_reencodes_byte_exact(frames, stream):
    assert len(frames) == 277
    dec = FrameDecoder()
    payloads = dec.feed(stream) + dec.finish()
    assert payloads == [f[8:-1] for f in frames]
    assert (dec.frames, dec.bad_checksum, dec.bad_length, dec.truncated, dec.garbage_bytes, dec.pending) == (277, 0, 0, 0, 0, 0)
    for f in frames:
        t = decode_telegram(f[8:-1])
        assert encode_telegram(t) == f, t  # includes the sWA trailing spaces


def test_recording_frame_checksums_and_lengths_are_what_the_framing_says(frames):
    for f in frames:
        assert f[:4] == STX and int.from_bytes(f[4:8], "big") == len(f) - 9 and _xor(f[8:-1]) == f[-1]
        assert encode_frame(f[8:-1]) == f


def test_every_recorded_scan_decodes_and_round_trips_byte_exact(scan_frames):
    assert len(scan_frames) == 175
    for f in scan_frames:
        args = f[24:-1]
        assert encode_scandata(decode_scandata(args)) == args


def _fields_by_offset(f: bytes) -> dict:
    """Fields read straight from the frame at the offsets of docs/protocols/sick.md section 6 (0 encoders)."""

    def u16(o):
        return struct.unpack_from(">H", f, o)[0]

    def u32(o):
        return struct.unpack_from(">I", f, o)[0]

    n = u16(83)
    return {
        "version": u16(24), "device_number": u16(26), "serial_number": u32(28), "device_status": f[32:34],
        "telegram_counter": u16(34), "scan_counter": u16(36), "tss": u32(38), "ttx": u32(42),
        "scan_frequency": u32(52), "measurement_frequency": u32(56), "encoders": u16(60), "n16": u16(62),
        "name": f[64:69], "scale": f[69:73], "offset": f[73:77], "start": struct.unpack_from(">i", f, 77)[0],
        "step": u16(81), "count": n, "data": np.frombuffer(f, ">u2", n, 85), "tail": f[85 + 2 * n : -1],
    }


def test_recorded_scan_fields_match_the_bytes_at_the_documented_offsets(scan_frames):
    for f in scan_frames:
        ref = _fields_by_offset(f)
        sd = decode_scandata(f[24:-1])
        assert (sd.version, sd.device_number, sd.serial_number) == (ref["version"], ref["device_number"], ref["serial_number"])
        assert sd.device_status == int.from_bytes(ref["device_status"], "big")
        assert (sd.telegram_counter, sd.scan_counter) == (ref["telegram_counter"], ref["scan_counter"])
        assert (sd.time_since_startup_us, sd.time_of_transmission_us) == (ref["tss"], ref["ttx"])
        assert (sd.scan_frequency, sd.measurement_frequency) == (ref["scan_frequency"], ref["measurement_frequency"])
        assert ref["encoders"] == 0 and sd.encoders == () and ref["n16"] == 1 and sd.channels8 == ()
        (ch,) = sd.channels16
        assert ch.name.encode() == ref["name"] == b"DIST1"
        assert ref["scale"] == bytes.fromhex("3f800000") and ch.scale == 1.0  # float32 1.0
        assert ref["offset"] == bytes(4) and ch.offset == 0.0
        assert (ch.start_angle, ch.step) == (ref["start"], ref["step"])
        assert ch.data.size == ref["count"] and np.array_equal(ch.data, ref["data"])
        # 8-bit channels 0, position 0, name 0, comment 0, time 1 + 11 bytes, event 0 (docs/protocols/sick.md table)
        assert ref["tail"][:10] == bytes.fromhex("0000 0000 0000 0000 0001") and ref["tail"][-2:] == b"\x00\x00"
        assert len(ref["tail"]) == 10 + 11 + 2
        t = ref["tail"][10:21]
        assert sd.time == DeviceTime(*struct.unpack(">HBBBBBI", t))
        assert not any(x is not None for x in (sd.position, sd.name, sd.comment, sd.event))


def test_recorded_scans_match_the_values_sick_md_lists(scan_frames):
    sds = [decode_scandata(f[24:-1]) for f in scan_frames]
    s0 = sds[0]
    # docs/protocols/sick.md section 10: DIST1 only, 541 points from -45 deg (FFF92230) in 0.5 deg (1388), 50 Hz,
    # measurement frequency 00000168, version 1, time block on, telegram counter from 63336.
    assert all(s.version == 1 and s.dist().data.size == 541 for s in sds)
    assert all(s.dist().start_angle == -450000 and s.dist().step == 5000 for s in sds)
    assert all(s.scan_frequency == 5000 and s.scan_frequency_hz == 50.0 and s.measurement_frequency == 0x168 for s in sds)
    assert s0.start_angle_deg == -45.0 and s0.step_deg == 0.5
    assert s0.telegram_counter == 63336
    statuses = [s.device_status for s in sds]
    assert statuses.count(0x0000) == 168 and statuses.count(0x0100) == 7  # "00 00 x168, 01 00 x7"
    # "Without NTP ... it counts from 1970-01-01 at power-up (LMS111: 1970-01-01 02:55:34.889000)"
    assert str(s0.time.to_datetime()) == "1970-01-01 02:55:34.889000"


def test_recorded_counters_are_contiguous_and_stamps_increase(scan_frames, recording):
    sds = [decode_scandata(f[24:-1]) for f in scan_frames]
    sc = unwrap_array([s.scan_counter for s in sds], 16)
    tc = unwrap_array([s.telegram_counter for s in sds], 16)
    tick = unwrap_array([s.time_since_startup_us for s in sds], 32)
    tx = unwrap_array([s.time_of_transmission_us for s in sds], 32)
    # docs/protocols/sick.md: 3 back-to-back duplicates (same counters, tick delta 0); dedupe by (counter, tick)
    dup = np.flatnonzero(np.diff(sc) == 0) + 1
    assert dup.size == 3
    for i in dup:
        assert scan_frames[i] == scan_frames[i - 1]
    keep = np.setdiff1d(np.arange(len(sds)), dup)
    assert np.array_equal(np.diff(sc[keep]), np.ones(keep.size - 1)) and np.array_equal(np.diff(tc[keep]), np.ones(keep.size - 1))
    dt = np.diff(tick[keep])
    assert dt.min() >= 19832 and dt.max() <= 20177  # us, docs/protocols/sick.md: period 19832-20177 (nominal 20000)
    lag = tx - tick
    assert lag.min() > 0 and lag.max() < 4000  # us, transmission ~3.1 ms after the first shot
    # the host receive times increase too
    t_rec = [t for t, f in recording if f[8:24] == SCAN_PREFIX]
    assert all(b >= a for a, b in itertools.pairwise(t_rec))


def test_recorded_scan_to_cellcal_scan(scan_frames):
    sd = decode_scandata(scan_frames[10][24:-1])
    raw = _fields_by_offset(scan_frames[10])["data"].astype(float)
    scan = sd.to_scan()
    assert scan.n_beams == 541 and scan.rssi is None
    assert scan.start_angle_rad == pytest.approx(np.radians(-45.0), abs=1e-15)
    assert scan.step_rad == pytest.approx(np.radians(0.5), abs=1e-15)
    expected = np.where(raw >= 16, raw, 0.0)  # scale 1.0 mm; raw < 16 reserved -> no return
    assert np.array_equal(scan.ranges_mm, expected)
    assert scan.meta["scan_counter"] == sd.scan_counter and scan.meta["serial"] == sd.serial_number


# ---------------------------------------------------------------------------------------------
# Fragmentation, garbage, bad frames


@pytest.fixture(scope="module")
def short_stream(frames, scan_frames):
    """The login and parameter dialogue (the first 24 frames) plus two scans: 2,9 kB."""
    return b"".join(frames[:24] + scan_frames[:2])


def test_every_two_piece_split_gives_the_same_frames(short_stream):
    dec = FrameDecoder()
    expected = dec.feed(short_stream)
    assert len(expected) == 26
    for k in range(len(short_stream) + 1):
        dec = FrameDecoder()
        got = dec.feed(short_stream[:k]) + dec.feed(short_stream[k:])
        assert got == expected, k
        assert dec.pending == 0 and dec.garbage_bytes == 0


def _scans(items):
    return [(s.scan_counter, s.time_since_startup_us, s.dist().data.tobytes()) for s in items if isinstance(s, ScanData)]


def test_random_fragmentation_and_byte_by_byte_give_the_same_scans(stream):
    want = _scans(decode_stream(stream))
    assert len(want) == 175
    rng = np.random.default_rng(7)
    cuts = np.sort(rng.choice(np.arange(1, len(stream)), size=3000, replace=False))
    pieces = np.split(np.frombuffer(stream, np.uint8), cuts)
    assert _scans(decode_stream(p.tobytes() for p in pieces)) == want
    dec = FrameDecoder()
    out = []
    for i in range(len(stream)):
        out += dec.feed(stream[i : i + 1])
    assert out == FrameDecoder().feed(stream)


def _corrupt_checksum(frame: bytes) -> bytes:
    return frame[:-1] + bytes((frame[-1] ^ 0x5A,))


def test_garbage_and_bad_frames_are_counted_and_every_good_frame_survives(frames, scan_frames):
    good = frames[:6] + scan_frames[:3]
    bad_sum = _corrupt_checksum(frames[6])  # sRN FirmwareVersion with a wrong XOR
    bad_len = STX + (MAX_PAYLOAD + 1).to_bytes(4, "big") + b"sRN X"
    false_stx = STX + (300).to_bytes(4, "big") + b"junk"  # claims 300 bytes that belong to the next frames
    pieces = [
        b"garbage\x00\xff", good[0], b"\x02\x02", good[1], bad_sum, good[2], bad_len, good[3], b"\x02" * 7, good[4],
        false_stx, good[5], good[6], b"\x02\x02\x02\x02\x02", good[7], good[8], b"tail\x02\x02",
    ]
    noisy = b"".join(pieces)
    dec = FrameDecoder()
    items = list(decode_stream(noisy, dec))
    assert _scans(items) == _scans(decode_stream(b"".join(scan_frames[:3])))
    assert [encode_telegram(i) for i in items if isinstance(i, Telegram)] == good[:6]
    assert dec.frames == 9
    assert dec.bad_checksum == 2  # the corrupted frame, and the false STX once its 300 bytes are in
    assert dec.bad_length == 1
    assert dec.truncated == 0 and dec.pending == 0
    good_bytes = sum(len(g) for g in good)
    assert dec.garbage_bytes == len(noisy) - good_bytes  # every other byte is accounted as skipped


def test_a_false_frame_start_at_the_end_is_resolved_by_finish(frames):
    tail = STX + (5000).to_bytes(4, "big") + b"x"
    data = tail + frames[0] + frames[1] + frames[2][:10]  # two good frames inside a false claim, one truncated
    dec = FrameDecoder()
    assert dec.feed(data) == []  # still waiting for the 5000 claimed bytes
    assert dec.finish() == [frames[0][8:-1], frames[1][8:-1]]
    assert dec.truncated == 2 and dec.frames == 2 and dec.pending == 0
    assert dec.garbage_bytes == len(data) - len(frames[0]) - len(frames[1])


def test_zero_length_is_a_bad_length_and_max_payload_is_configurable():
    dec = FrameDecoder(max_payload=4)
    out = dec.feed(STX + bytes(4) + b"\x00" + encode_frame(b"sRN") + encode_frame(b"sRN X"))
    assert out == [b"sRN"] and dec.bad_length == 2  # length 0, and 5 > max_payload 4
    with pytest.raises(ValueError):
        FrameDecoder(max_payload=0)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payloads=st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=6), data=st.data())
def test_hypothesis_random_payloads_round_trip_through_framing_in_any_split(payloads, data):
    blob = b"".join(encode_frame(p) for p in payloads)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(blob)), max_size=8)))
    dec = FrameDecoder()
    out, prev = [], 0
    for c in cuts + [len(blob)]:
        out += dec.feed(blob[prev:c])
        prev = c
    assert out + dec.finish() == payloads
    assert dec.garbage_bytes == 0 and dec.skipped == 0


@settings(max_examples=300, deadline=None)
@given(garbage=st.binary(max_size=400), chunk=st.integers(1, 64))
def test_hypothesis_random_garbage_never_crashes_and_every_byte_is_accounted(garbage, chunk):
    dec = FrameDecoder()
    out = []
    for i in range(0, len(garbage), chunk):
        out += dec.feed(garbage[i : i + chunk])
    fed_pending = dec.pending
    out += dec.finish()
    assert sum(len(p) + 9 for p in out) + dec.garbage_bytes == len(garbage)
    assert fed_pending >= 0 and dec.pending == 0
    for p in out:  # anything the garbage happened to frame must parse or raise ProtocolError
        try:
            decode_telegram(p)
        except ProtocolError:
            pass


@settings(max_examples=150, deadline=None)
@given(g1=st.binary(max_size=200), g2=st.binary(max_size=200), payload=st.binary(min_size=1, max_size=200))
def test_hypothesis_a_good_frame_after_garbage_is_never_lost(g1, g2, payload):
    # Garbage with no STX in it (a garbage run that frames itself by chance is a real frame).
    g1, g2 = g1.replace(STX, b""), g2.replace(STX, b"")
    dec = FrameDecoder()
    out = dec.feed(g1 + encode_frame(payload) + g2) + dec.finish()
    assert out == [payload]


# ---------------------------------------------------------------------------------------------
# Commands: golden bytes (docs/protocols/sick.md section 3), the startup dialogue, sFA, check_reply

# (kind, name, params hex, payload length hex, XOR hex): the rows of docs/protocols/sick.md section 3.
REFERENCE_TELEGRAMS = [
    ("sRN", "SCdevicestate", "", "11", "30"),
    ("sRA", "SCdevicestate", "01", "13", "1E"),
    ("sMN", "SetAccessMode", "03 F4 72 47 44", "17", "B3"),
    ("sAN", "SetAccessMode", "01", "13", "38"),
    ("sWN", "EIHstCola", "01", "0F", "09"),
    ("sWA", "EIHstCola", "", "0E", "07"),
    ("sRN", "FirmwareVersion", "", "13", "24"),
    ("sRN", "LocationName", "", "10", "55"),
    ("sRN", "ODoprh", "", "0A", "41"),
    ("sRN", "ODpwrc", "", "0A", "52"),
    ("sRN", "LMPoutputRange", "", "12", "5E"),
    ("sWN", "LMPoutputRange", "00 01 00 00 03 41 00 08 64 70 00 13 12 D0", "21", "F5"),
    ("sRA", "LMPoutputRange", "00 01 00 00 03 41 00 08 64 70 00 13 12 D0", "21", "FF"),
    ("sWA", "LMPoutputRange", "", "13", "74"),
    ("sWA", "LMDscandatacfg", "", "13", "4D"),
    ("sWN", "LMDscandatacfg", "01 00 01 01 00 00 00 00 00 00 01 00 01", "20", "43"),
    ("sRA", "LMDscandatacfg", "01 00 01 01 00 00 00 00 00 00 01 00 01", "20", "49"),
    ("sRN", "LMDscandatacfg", "", "12", "67"),
    ("sMN", "LMCstartmeas", "", "10", "68"),
    ("sMN", "Run", "", "07", "19"),
    ("sAN", "LMCstartmeas", "00", "12", "44"),
    ("sAN", "Run", "01", "09", "34"),
    ("sMN", "LMCstopmeas", "", "0F", "10"),
    ("sMN", "LMCstandby", "", "0E", "65"),
    ("sEN", "LMDscandata", "01", "11", "33"),
    ("sEN", "LMDscandata", "00", "11", "32"),
    ("sEA", "LMDscandata", "01", "11", "3C"),
    ("sRN", "DeviceIdent", "", "0F", "25"),
    ("sRN", "SerialNumber", "", "10", "4C"),
    ("sRN", "LMPscancfg", "", "0E", "63"),
    ("sWN", "LMPoutputRange", "00 01 00 00 03 41 00 0A AE 60 00 10 C8 E0", "21", "C4"),
    ("sWN", "LMDscandatacfg", "01 00 01 01 01 01 00 00 00 00 00 00 0A", "20", "49"),
    ("sWN", "LFPmedianfilter", "01 00 03", "17", "38"),
    ("sWN", "TSCRole", "01", "0D", "1B"),
    ("sWN", "TSCTCtimezone", "24", "13", "16"),
    ("sWN", "TSCTCSrvAddr", "C0 A8 00 0B", "15", "3E"),
    ("sWN", "TSCTCupdatetime", "00 00 02 58", "18", "67"),
    ("sMN", "mSCloadappdef", "", "11", "2D"),
]


def _golden(kind, name, params, length, xor) -> bytes:
    body = f"{kind} {name}".encode()
    if params or kind == "sWA":
        body += b" " + bytes.fromhex(params)
    return STX + bytes.fromhex("000000" + length) + body + bytes.fromhex(xor)


@pytest.mark.parametrize("kind,name,params,length,xor", REFERENCE_TELEGRAMS, ids=lambda v: str(v)[:20])
def test_golden_bytes_of_the_reference_telegrams(kind, name, params, length, xor):
    frame = _golden(kind, name, params, length, xor)
    assert encode_command(kind, name, bytes.fromhex(params)) == frame
    assert encode_frame(frame[8:-1]) == frame
    (payload,) = FrameDecoder().feed(frame)
    assert decode_telegram(payload) == Telegram(kind, name, bytes.fromhex(params))


def test_golden_sfa_frames_with_and_without_a_space():
    # docs/protocols/sick.md section 2: real devices send "sFA" + u16 with no space.
    for code, xor in ((3, 0x77), (4, 0x70), (15, 0x7B)):
        frame = STX + b"\x00\x00\x00\x05sFA\x00" + bytes((code, xor))
        assert encode_sfa(code) == frame
        (p,) = FrameDecoder().feed(frame)
        t = decode_telegram(p)
        assert (t.kind, t.name, t.error_code) == ("sFA", "", code)
    spaced = STX + b"\x00\x00\x00\x06sFA \x00\x01\x55"  # 73^46^41^20^00^01 = 55
    assert spaced[-1] == _xor(b"sFA \x00\x01")
    assert encode_sfa(1, space=True) == spaced
    assert decode_telegram(b"sFA \x00\x01").error_code == 1
    # a code whose high byte is 0x20 is not mistaken for the space
    assert decode_telegram(b"sFA\x20\x05").error_code == 0x2005
    for bad in (b"sFA", b"sFA\x00", b"sFA\x00\x01\x02", b"sFA\x00\x01\x02\x03"):
        with pytest.raises(ProtocolError, match="sFA"):
            decode_telegram(bad)


# docs/protocols/sick.md section 5.1: what sick_scan_xd 3.9.0 sends to an LMS4xxx, in order.
STARTUP = [
    ("sRN", "SCdevicestate", ""),
    ("sMN", "SetAccessMode", "03 F4724744"),
    ("sWN", "EIHstCola", "01"),
    ("sRN", "FirmwareVersion", ""),
    ("sRN", "SCdevicestate", ""),
    ("sRN", "ODoprh", ""),
    ("sRN", "ODpwrc", ""),
    ("sRN", "LocationName", ""),
    ("sRN", "LMPoutputRange", ""),
    ("sWN", "LMPoutputRange", "0001 00000341 00086470 001312D0"),
    ("sRN", "LMPoutputRange", ""),
    ("sWN", "LMDscandatacfg", "01 00 01 01 00 00 00 00 00 00 01 00 01"),
    ("sRN", "LMDscandatacfg", ""),
    ("sMN", "LMCstartmeas", ""),
    ("sMN", "Run", ""),
    ("sEN", "LMDscandata", "01"),
]


def test_startup_dialogue_of_sick_scan_xd_decodes_into_the_expected_commands():
    lines = [json.loads(line) for line in (DATA / "sick_scan_xd_lms4xxx_startup.jsonl").read_text().splitlines()]
    blob = b"".join(bytes.fromhex(o["hex"]) for o in lines)
    got = [(t.kind, t.name, t.args) for t in decode_stream(blob)]
    assert got == [(k, n, bytes.fromhex(a)) for k, n, a in STARTUP]
    for o in lines:
        t = decode_telegram(bytes.fromhex(o["hex"])[8:-1])
        assert t.is_request and encode_telegram(t).hex() == o["hex"]
    # the parameter helpers build the same arguments
    assert access_mode_args(3) == bytes.fromhex("03F4724744")
    assert encode_output_range([OutputRange(833, 550000, 1250000)]) == bytes.fromhex("0001 00000341 00086470 001312D0")
    assert ScanDataConfig().encode() == bytes.fromhex("01 00 01 01 00 00 00 00 00 00 01 00 01")


def _pairs(frames):
    """(request, reply) for each recorded request and the first later answer to it."""
    ts = [decode_telegram(f[8:-1]) for f in frames]
    out = []
    for i, t in enumerate(ts):
        if t.is_request:
            out.append((t, next(r for r in ts[i + 1 :] if is_reply_to(t, r))))
    return out


def test_check_reply_accepts_every_recorded_answer(frames):
    pairs = _pairs(frames)
    assert len(pairs) == 3 + 3 + 39 + 4  # sMN, sWN, sRN (9 parameters + field000-029), sEN
    kinds = {(q.kind, r.kind) for q, r in pairs}
    assert kinds == {("sMN", "sAN"), ("sWN", "sWA"), ("sRN", "sRA"), ("sEN", "sEA")}
    for q, r in pairs:
        assert check_reply(q, r) is r
        assert check_reply(q.name, r) is r
    names = {q.name: r.args for q, r in pairs if q.kind == "sMN"}
    assert names == {"SetAccessMode": b"\x01", "LMCstartmeas": b"\x00", "Run": b"\x01"}


def test_check_reply_success_codes_differ_by_command():
    for name, ok, bad in (("SetAccessMode", 1, 0), ("Run", 1, 0), ("LMCstartmeas", 0, 1), ("LMCstopmeas", 0, 1)):
        req = Telegram("sMN", name)
        assert check_reply(req, Telegram("sAN", name, bytes((ok,)))).args == bytes((ok,))
        with pytest.raises(DeviceFault, match=f"sMN {name}: device answered status {bad}, expected {ok}") as e:
            check_reply(req, Telegram("sAN", name, bytes((bad,))))
        assert e.value.code == bad and not isinstance(e.value, SopasError)
    # a method without a known status byte passes with any (or no) arguments
    assert check_reply(Telegram("sMN", "mSCloadappdef"), Telegram("sAN", "mSCloadappdef")).args == b""


def test_check_reply_errors():
    req = Telegram("sWN", "LMPoutputRange", bytes.fromhex("0001 00000341 00086470 001312D0"))
    for wire in (b"sFA\x00\x01", b"sFA \x00\x01"):
        with pytest.raises(SopasError) as e:
            check_reply(req, decode_telegram(wire))
        assert e.value.code == 1 and "wrong user level" in e.value.name and "sWN LMPoutputRange" in str(e.value)
        assert "SOPAS error 1" in str(e.value) and isinstance(e.value, DeviceFault) and isinstance(e.value, DriverError)
    with pytest.raises(SopasError, match=r"SOPAS error 999 \(unknown SOPAS error\)"):
        check_reply("LMPoutputRange", Telegram.sfa(999))
    assert check_reply(req, decode_telegram(b"sWA LMPoutputRange ")).args == b""  # trailing space
    assert check_reply(req, decode_telegram(b"sWA LMPoutputRange")).args == b""  # and without it
    with pytest.raises(ProtocolError, match="unexpected reply sWA LMDscandatacfg"):
        check_reply(req, Telegram("sWA", "LMDscandatacfg"))
    with pytest.raises(ProtocolError, match="unexpected reply sRA LMPoutputRange"):
        check_reply(req, Telegram("sRA", "LMPoutputRange"))  # the reply to a read, not to the write
    with pytest.raises(ProtocolError, match="unexpected reply sSN LMDscandata"):
        check_reply(Telegram("sRN", "LMDscandata"), Telegram("sSN", "LMDscandata", b"\x00\x01"))
    with pytest.raises(ProtocolError, match="echoes"):
        check_reply(Telegram("sEN", "LMDscandata", b"\x01"), Telegram("sEA", "LMDscandata", b"\x00"))
    with pytest.raises(ProtocolError, match="no status byte"):
        check_reply(Telegram("sMN", "Run"), Telegram("sAN", "Run"))
    with pytest.raises(ProtocolError, match="is not a request"):
        check_reply(Telegram("sRA", "X"), Telegram("sRA", "X"))
    assert not is_reply_to(Telegram("sRN", "LMDscandata"), Telegram("sSN", "LMDscandata", b"\x00\x01"))
    assert is_reply_to(Telegram("sRN", "LMDscandata"), Telegram.sfa(3))


def test_malformed_telegrams_raise_protocol_errors():
    for bad, what in ((b"", "unknown command type"), (b"xyz abc", "unknown command type"), (b"\xff\xfe\xfd", "unknown"),
                      (b"sRNabc", "expected a space"), (b"sRN ", "expected a space"), (b"sRN  x", "name ''"),
                      (b"sRN \xffname", "not ASCII")):
        with pytest.raises(ProtocolError, match=what):
            decode_telegram(bad)
    with pytest.raises(ProtocolError, match="unknown command type"):
        Telegram("sXX", "Y")
    with pytest.raises(ProtocolError, match="name"):
        Telegram("sRN", "two words")


def test_parameter_helpers():
    # LMS111 LocationName (docs/protocols/sick.md section 2)
    assert encode_flexstring("not defined") == b"\x00\x0bnot defined"
    assert decode_flexstring(b"\x00\x09V1.80.2  ") == ("V1.80.2  ", 11)
    with pytest.raises(ProtocolError, match="runs past"):
        decode_flexstring(b"\x00\x09V1.8")
    # LMS111 answer "0001 00001388 FFF92233 0022550D" (docs/protocols/sick.md 5.2): 0.5 deg, -44.9997 .. 224.9997 deg
    assert decode_output_range(bytes.fromhex("0001 00001388 FFF92233 0022550D")) == (OutputRange(5000, -449997, 2249997),)
    with pytest.raises(ProtocolError, match="1 sectors need 14 bytes"):
        decode_output_range(bytes.fromhex("0001 00001388"))
    lms111 = ScanDataConfig.decode(bytes.fromhex("01 00 00 00 00 00 00 00 00 00 01 00 01"))
    assert (lms111.output_channel, lms111.remission, lms111.resolution_16bit, lms111.time, lms111.output_interval) == (1, 0, 0, 1, 1)
    amiga = ScanDataConfig.decode(bytes.fromhex("01 00 01 01 01 01 00 00 00 00 00 00 0A"))
    assert (amiga.unit, amiga.encoder, amiga.time, amiga.output_interval) == (1, 1, 0, 10)
    assert amiga.encode() == bytes.fromhex("01 00 01 01 01 01 00 00 00 00 00 00 0A")
    assert access_mode_args(4) == bytes.fromhex("04 81BE23AA")
    with pytest.raises(ProtocolError, match="no known password hash"):
        access_mode_args(2)


# ---------------------------------------------------------------------------------------------
# The LMS4000 telegram (docs/protocols/sick.md section 6), built by hand


def _lms4000_args(ranges_raw, rssi_raw, scan_counter=7, t_us=123_456_789) -> bytes:
    """An LMS4000 sSN LMDscandata argument block assembled field by field from docs/protocols/sick.md's table."""
    n = len(ranges_raw)
    b = struct.pack(">HHI", 1, 1, 21230017) + b"\x00\x00" + struct.pack(">HHII", 9, scan_counter, t_us, t_us + 1500)
    b += b"\x00\x00" + b"\x00\x00" + b"\x00\x00" + bytes.fromhex("0000EA60") + bytes.fromhex("000021C0") + b"\x00\x00"
    b += b"\x00\x02"
    b += b"DIST1" + bytes.fromhex("3DCCCCCD") + bytes(4) + bytes.fromhex("00086470") + bytes.fromhex("0341")
    b += struct.pack(">H", n) + np.asarray(ranges_raw, ">u2").tobytes()
    b += b"RSSI1" + bytes.fromhex("3F800000") + bytes(4) + bytes.fromhex("00086470") + bytes.fromhex("0341")
    b += struct.pack(">H", n) + np.asarray(rssi_raw, ">u2").tobytes()
    b += b"\x00\x00" + b"\x00\x00" * 3 + b"\x00\x01" + struct.pack(">HBBBBBI", 1970, 1, 1, 0, 0, 5, 250) + b"\x00\x00"
    return b


def test_lms4000_telegram_decodes_every_field_and_its_size_matches_sick_md():
    rng = np.random.default_rng(3)
    ranges = rng.integers(6500, 31500, 841)
    ranges[[0, 5, 840]] = [0, 1, 15]  # no return, dazzled, reserved
    rssi = rng.integers(0, 1000, 841)
    args = _lms4000_args(ranges, rssi)
    assert len(SCAN_PREFIX + args) == 0x0D9D  # 3485: DIST1 + RSSI1, 841 points, time on
    sd = decode_scandata(args)
    assert (sd.serial_number, sd.telegram_counter, sd.scan_counter) == (21230017, 9, 7)
    assert (sd.time_since_startup_us, sd.time_of_transmission_us) == (123_456_789, 123_458_289)
    assert sd.scan_frequency_hz == 600.0 and sd.measurement_frequency_hz == 864000.0
    dist, rs = sd.channels16
    assert dist.scale == 0.1 and rs.scale == 1.0 and dist.start_angle == 550000 and dist.step == 833
    r = sd.ranges_mm()
    expected = ranges / 10.0  # tenths of a millimetre
    expected[[0, 5, 840]] = 0.0
    assert np.array_equal(r, expected)
    assert np.array_equal(sd.rssi(), rssi.astype(float))
    assert sd.time == DeviceTime(1970, 1, 1, 0, 0, 5, 250)
    assert encode_scandata(sd) == args
    scan = sd.to_scan()
    assert scan.n_beams == 841 and np.array_equal(scan.rssi, rssi.astype(float))
    assert np.degrees(scan.start_angle_rad) == pytest.approx(55.0, abs=1e-12)
    assert np.degrees(scan.angles_rad()[-1]) == pytest.approx(125.0, abs=1e-9)  # 840 x 1/12 deg = 70 deg
    raw = sd.to_scan(exact_step=False)
    assert np.degrees(raw.angles_rad()[-1]) == pytest.approx(124.972, abs=1e-9)  # 840 x 0.0833 deg
    assert sd.start_angle_deg == 55.0 and sd.step_deg == 0.0833


def test_nominal_step():
    assert nominal_step_deg(833) == 1 / 12 and nominal_step_deg(1667) == 1 / 6 and nominal_step_deg(3333) == 1 / 3
    assert nominal_step_deg(5000) == 0.5 and nominal_step_deg(2500) == 0.25 and nominal_step_deg(1000) == 0.1
    assert nominal_step_deg(7500) == 0.75 and nominal_step_deg(4167) == 0.4167  # not 1/n: kept as sent


def test_scandata_with_every_optional_block_round_trips():
    sd = ScanData(
        version=0, device_number=3, serial_number=2**32 - 1, device_status=0x0100, telegram_counter=65535,
        scan_counter=65535, time_since_startup_us=2**32 - 1, time_of_transmission_us=0, inputs=0x0300, outputs=0x0800,
        layer_angle=-250, scan_frequency=60000, measurement_frequency=8640,
        encoders=(Encoder(2**32 - 1, 7), Encoder(0, 0)),
        channels16=(Channel("DIST1", 0.1, 0.0, 550000, 833, np.arange(841, dtype=np.uint16)),
                    Channel("ANGL1", 1.0, -32768.0, 550000, 833, np.full(841, 32768, np.uint16))),
        channels8=(Channel("QLTY1", 1.0, 0.0, 550000, 833, np.full(841, 16, np.uint8)),),
        position=Position(1.5, -2.0, 3.25, 0.0, 0.5, -0.25, 3, 1), name="LMS4121R", comment="cell 7 - flange",
        time=DeviceTime(2026, 2, 12, 23, 59, 59, 999999), event=Event("FDIN", 12345, 678, -900000),
    )
    args = encode_scandata(sd)
    back = decode_scandata(args)
    assert encode_scandata(back) == args
    for f in ("version", "serial_number", "device_status", "layer_angle", "encoders", "position", "name", "comment", "time", "event"):
        assert getattr(back, f) == getattr(sd, f), f
    assert [c.name for c in back.channels16] == ["DIST1", "ANGL1"] and back.channels8[0].data.dtype.itemsize == 1
    assert back.channel("ANGL1").offset == -32768.0 and np.all(back.channel("ANGL1").values() == 0.0)
    assert back.rssi() is None
    # size: 38 header (with the encoder count) + 2x6 encoders + 2 + 2x(21 + 1682) + 2 + (21 + 841)
    # + position 2+26 + name 2+2+8 + comment 2+2+15 + time 2+11 + event 2+16
    assert len(args) == 38 + 12 + 2 + 2 * 1703 + 2 + 862 + 28 + 12 + 19 + 13 + 18


@settings(max_examples=60, deadline=None)
@given(
    counters=st.tuples(st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
    n=st.integers(0, 40),
    scale=st.floats(width=32, allow_nan=False, allow_infinity=False),
    offset=st.floats(width=32, allow_nan=False, allow_infinity=False),
    start=st.integers(-(2**31), 2**31 - 1),
    step=st.integers(0, 65535),
    name=st.none() | st.text(st.characters(min_codepoint=32, max_codepoint=255), max_size=16),
    with_time=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_hypothesis_scandata_round_trip(counters, n, scale, offset, start, step, name, with_time, seed):
    rng = np.random.default_rng(seed)
    sd = ScanData(
        telegram_counter=counters[0], scan_counter=counters[1], time_since_startup_us=counters[2],
        time_of_transmission_us=counters[3],
        channels16=(Channel("DIST1", scale, offset, start, step, rng.integers(0, 65536, n).astype(np.uint16)),),
        channels8=(Channel("RSSI1", 1.0, 0.0, start, step, rng.integers(0, 256, n).astype(np.uint8)),),
        name=name, time=DeviceTime(1970, 1, 1, 0, 0, 0, 1) if with_time else None,
    )
    args = encode_scandata(sd)
    back = decode_scandata(args)
    assert encode_scandata(back) == args
    assert np.float32(back.dist().scale) == np.float32(scale) and back.dist().start_angle == start
    assert np.array_equal(back.dist().data, sd.dist().data) and back.name == name


def test_truncated_or_padded_scandata_raises_protocol_errors(scan_frames):
    args = scan_frames[0][24:-1]
    messages = set()
    for k in range(len(args)):
        with pytest.raises(ProtocolError, match="LMDscandata: truncated at") as e:
            decode_scandata(args[:k])
        messages.add(str(e.value).split(" (needs")[0])
    assert {"LMDscandata: truncated at header", "LMDscandata: truncated at time block",
            "LMDscandata: truncated at 16-bit channel DIST1 data (541 values)",
            "LMDscandata: truncated at event flag"} <= messages
    with pytest.raises(ProtocolError, match="1 bytes left over"):
        decode_scandata(args + b"\x00")
    tail = len(args) - 2  # the event flag
    with pytest.raises(ProtocolError, match="event flag is 2"):
        decode_scandata(args[:tail] + b"\x00\x02")


def test_a_scan_frame_that_does_not_parse_names_its_frame_index(frames, scan_frames):
    bad = encode_frame(scan_frames[0][8:-10])
    with pytest.raises(ProtocolError, match=r"^frame 2: LMDscandata: truncated"):
        list(decode_stream(frames[0] + frames[1] + bad))


def test_channel_from_values_and_encode_errors():
    ch = Channel.from_values("DIST1", [650.0, 3150.0, 0.0], start_angle=550000, step=833, scale=0.1)
    assert ch.data.tolist() == [6500, 31500, 0] and ch.data.dtype == np.uint16
    assert np.array_equal(ch.values(), [650.0, 3150.0, 0.0])
    with pytest.raises(ProtocolError, match="value 7000.0 at index 1 does not fit in 16 bits"):
        Channel.from_values("DIST1", [1.0, 7000.0], start_angle=0, step=833, scale=0.1)
    with pytest.raises(ProtocolError, match="1-D uint8 or uint16"):
        Channel("DIST1", 1.0, 0.0, 0, 1, np.zeros(3))
    with pytest.raises(ProtocolError, match="16-bit data in the 8-bit list"):
        ScanData(channels8=(ch,))
    with pytest.raises(ProtocolError, match="field scan_counter"):
        encode_scandata(ScanData(scan_counter=70000, channels16=(ch,)))
    with pytest.raises(ProtocolError, match="no DIST1 channel"):
        ScanData().ranges_mm()


# ---------------------------------------------------------------------------------------------
# Wrapping counters (docs/protocols/sick.md section 7)


def test_device_counters_unwrap_one_way_for_a_reading_and_a_series():
    # u16 telegram/scan counters and u32 us clocks: cellcal.timesync.unwrap_counter per reading,
    # unwrap_array for a series, one rule.
    assert unwrap_counter(65535, 0, 16) == 65536 and unwrap_counter(65536 * 3 + 65530, 4, 16) == 65536 * 4 + 4
    assert unwrap_counter(100, 99, 16) == 99  # a small step back stays a step back
    assert unwrap_counter(2**32 - 10, 5, 32) == 2**32 + 5
    assert unwrap_counter(4294666537, 19_000, 32) == 2**32 + 19_000  # the tick of sick_scan_xd #524 after the wrap
    rng = np.random.default_rng(11)
    truth = np.cumsum(rng.integers(-3, 1700, 5000)) + 2**32 - 100_000  # us, crosses a 32-bit wrap
    raw = truth % 2**32
    got = unwrap_array(raw, 32)
    assert np.array_equal(got - got[0], truth - truth[0])
    seq = [int(raw[0])]
    for v in raw[1:]:
        seq.append(unwrap_counter(seq[-1], int(v), 32))
    assert np.array_equal(np.array(seq), got)
    assert unwrap_array([], 16).size == 0
