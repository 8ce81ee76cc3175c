"""`cellcal scanner decode FILE|- --jsonl` on byte streams built from the recorded LMS111 session
(tests/data/sick) and from a hand-built LMS4000 telegram."""

import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from api.cli import main

DATA = Path(__file__).resolve().parents[1] / "data" / "sick"
DEVICE_KEYS = {"scan_counter", "telegram_counter", "time_since_startup_us", "time_of_transmission_us", "serial"}


@pytest.fixture(scope="module")
def frames():
    entries = json.loads((DATA / "20210302_lms111.pcapng.json").read_text())
    return [bytes.fromhex(e["_source"]["layers"]["tcp"]["tcp.payload"].replace(":", "")) for e in entries]


@pytest.fixture(scope="module")
def raw_file(frames, tmp_path_factory):
    """The session as `nc HOST 2112 > FILE` would have saved it (both directions' frames)."""
    p = tmp_path_factory.mktemp("sick") / "session.bin"
    p.write_bytes(b"".join(frames))
    return p


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _expected(frame: bytes) -> dict:
    """Counters, stamps and ranges read from the frame at the offsets of docs/protocols/sick.md (no encoders, DIST1)."""
    n = struct.unpack_from(">H", frame, 83)[0]
    return {
        "telegram_counter": struct.unpack_from(">H", frame, 34)[0],
        "scan_counter": struct.unpack_from(">H", frame, 36)[0],
        "time_since_startup_us": struct.unpack_from(">I", frame, 38)[0],
        "time_of_transmission_us": struct.unpack_from(">I", frame, 42)[0],
        "serial": struct.unpack_from(">I", frame, 28)[0],
        "raw": np.frombuffer(frame, ">u2", n, 85).astype(float),
    }


def test_decode_jsonl_prints_one_object_per_scan(capsys, raw_file, frames):
    code, out, err = run(capsys, "scanner", "decode", str(raw_file), "--jsonl")
    assert code == 0 and err == ""
    lines = out.splitlines()
    scans = [f for f in frames if f[8:24] == b"sSN LMDscandata "]
    assert len(lines) == len(scans) == 175
    for line, f in zip(lines, scans):
        obj = json.loads(line)
        assert set(obj) == {"scan", "scan_stamp_s", "device"} and obj["scan_stamp_s"] is None
        assert set(obj["device"]) == DEVICE_KEYS and set(obj["scan"]) == {"start_angle_deg", "step_deg", "ranges_mm", "rssi"}
        exp = _expected(f)
        assert {k: obj["device"][k] for k in DEVICE_KEYS} == {k: exp[k] for k in DEVICE_KEYS}
        assert obj["scan"]["start_angle_deg"] == -45.0 and obj["scan"]["step_deg"] == 0.5
        assert obj["scan"]["rssi"] is None  # the LMS111 session sends DIST1 only
        assert np.array_equal(obj["scan"]["ranges_mm"], np.where(exp["raw"] >= 16, exp["raw"], 0.0))  # mm, scale 1


def test_decode_reads_standard_input(capsys, monkeypatch, raw_file):
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(raw_file.read_bytes())))
    code, out, err = run(capsys, "scanner", "decode", "-", "--jsonl")
    assert code == 0 and err == "" and len(out.splitlines()) == 175


def test_decode_skips_garbage_and_a_corrupted_frame_and_says_so(capsys, tmp_path, frames, raw_file):
    noisy = frames[:10] + [b"\x00garbage\x02\x02", frames[10][:-1] + bytes((frames[10][-1] ^ 1,))] + frames[11:]
    p = tmp_path / "noisy.bin"
    p.write_bytes(b"".join(noisy))
    code, out, err = run(capsys, "scanner", "decode", str(p), "--jsonl")
    _, clean, _ = run(capsys, "scanner", "decode", str(raw_file), "--jsonl")
    assert code == 0 and out == clean  # frame 10 is a reply, not a scan: every scan survives
    assert len(err.splitlines()) == 1 and "1 bad checksum" in err and "0 bad length" in err
    assert f"skipped {10 + len(frames[10])} bytes" in err


def test_decode_summary_lines_without_jsonl(capsys, raw_file):
    code, out, _ = run(capsys, "scanner", "decode", str(raw_file))
    lines = out.splitlines()
    assert code == 0 and len(lines) == 175
    assert lines[0].startswith("scan     4  telegram 63336") and "541 beams from -45.0000 deg step 0.500000 deg" in lines[0]


def _lms4000_frame(raw_ranges, raw_rssi) -> bytes:
    """One sSN LMDscandata frame of an LMS4000 (DIST1 scale 0.1, RSSI1, 55 deg, 833), by hand."""
    n = len(raw_ranges)
    b = b"sSN LMDscandata " + struct.pack(">HHIHHHIIHHHIIH", 1, 1, 21230017, 0, 500, 600, 10**6, 10**6 + 1500, 0, 0, 0, 60000, 8640, 0)
    b += b"\x00\x02"
    for name, scale, data in ((b"DIST1", "3DCCCCCD", raw_ranges), (b"RSSI1", "3F800000", raw_rssi)):
        b += name + bytes.fromhex(scale) + bytes(4) + bytes.fromhex("00086470 0341") + struct.pack(">H", n)
        b += np.asarray(data, ">u2").tobytes()
    b += b"\x00\x00" * 5 + b"\x00\x00"  # no 8-bit channel, position, name, comment, time, event
    x = 0
    for v in b:
        x ^= v
    return b"\x02\x02\x02\x02" + len(b).to_bytes(4, "big") + b + bytes((x,))


def test_decode_lms4000_applies_the_scale_and_the_nominal_step(capsys, tmp_path):
    rng = np.random.default_rng(5)
    ranges, rssi = rng.integers(6500, 31500, 841), rng.integers(0, 1000, 841)
    p = tmp_path / "lms4000.bin"
    p.write_bytes(_lms4000_frame(ranges, rssi))
    code, out, err = run(capsys, "scanner", "decode", str(p), "--jsonl")
    assert code == 0 and err == ""
    obj = json.loads(out)
    assert obj["scan"]["start_angle_deg"] == 55.0
    assert obj["scan"]["step_deg"] == pytest.approx(1 / 12, abs=1e-15)  # 833 stands for 1/12 deg
    assert obj["scan"]["ranges_mm"] == (ranges / 10).tolist()  # tenths of mm -> mm
    assert obj["scan"]["rssi"] == rssi.astype(float).tolist()
    assert obj["device"] == {"scan_counter": 600, "telegram_counter": 500, "time_since_startup_us": 10**6,
                             "time_of_transmission_us": 10**6 + 1500, "serial": 21230017}


@pytest.mark.parametrize(
    "content,message",
    [
        (b"", "no CoLa-B frame in 0 bytes"),
        (b"hello, this is not a scanner\n" * 10, "no CoLa-B frame in 290 bytes"),
        (b"\x02sSN LMDscandata 1 0 F4724744 0 0\x03", "looks like CoLa-A"),
    ],
)
def test_decode_bad_input_exits_2_with_one_line(capsys, tmp_path, content, message):
    p = tmp_path / "bad.bin"
    p.write_bytes(content)
    code, out, err = run(capsys, "scanner", "decode", str(p), "--jsonl")
    assert code == 2 and out == "" and len(err.splitlines()) == 1
    assert err.startswith("cellcal scanner: ") and message in err and str(p) in err


def test_decode_malformed_scan_and_missing_file_exit_2(capsys, tmp_path, frames):
    scan = next(f for f in frames if f[8:24] == b"sSN LMDscandata ")
    payload = scan[8:-20]  # a checksum-valid frame whose scan is cut short
    x = 0
    for v in payload:
        x ^= v
    p = tmp_path / "short.bin"
    p.write_bytes(frames[0] + b"\x02\x02\x02\x02" + len(payload).to_bytes(4, "big") + payload + bytes((x,)))
    code, _, err = run(capsys, "scanner", "decode", str(p), "--jsonl")
    assert code == 2 and len(err.splitlines()) == 1 and "frame 1: LMDscandata: truncated at" in err
    code, _, err = run(capsys, "scanner", "decode", str(tmp_path / "nope.bin"), "--jsonl")
    assert code == 2 and len(err.splitlines()) == 1 and "nope.bin" in err
    code, _, err = run(capsys, "scanner", "decode", str(tmp_path), "--jsonl")  # a directory
    assert code == 2 and len(err.splitlines()) == 1


def test_installed_entry_point_pipes_a_stream(raw_file):
    proc = subprocess.run(
        [sys.executable, "-m", "api.cli", "scanner", "decode", "-", "--jsonl"],
        input=raw_file.read_bytes(), capture_output=True, timeout=60, check=False, cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 0 and proc.stderr == b""
    objs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(objs) == 175 and objs[0]["device"]["telegram_counter"] == 63336
