"""The fake LMS4121R at the byte level: a raw client built from the codec speaks to it."""

import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from cellcal.scanner_model import LMS4121R, BeamModel
from cellcal.sim import SimCell, paper_cell, simulate_scan
from cellcal.simsweep import beam_dt_s
from drivers.errors import SopasError
from drivers.sick.codec import (
    FrameDecoder,
    OutputRange,
    ScanData,
    ScanDataConfig,
    Telegram,
    access_mode_args,
    check_reply,
    decode_scandata,
    decode_stream,
    decode_telegram,
    encode_command,
    encode_output_range,
    unwrap_array,
)
from drivers.sim.scanner import FakeLMS4121R, _split_requests

STARTUP = Path(__file__).resolve().parents[1] / "data" / "sick" / "sick_scan_xd_lms4xxx_startup.jsonl"


class RawClient:
    """A bare CoLa-B client: frames out, telegrams (and scans) back."""

    def __init__(self, address):
        self.sock = socket.create_connection(address, timeout=2.0)
        self.dec = FrameDecoder()
        self.scans: list[ScanData] = []
        self.frames: list[bytes] = []

    def close(self):
        self.sock.close()

    def send_raw(self, data: bytes):
        self.sock.sendall(data)

    def pump(self, timeout_s: float) -> list[Telegram]:
        """Telegrams (not scans) received within ``timeout_s``; scans go to self.scans."""
        self.sock.settimeout(timeout_s)
        try:
            data = self.sock.recv(1 << 18)
        except TimeoutError:
            return []
        if not data:
            raise ConnectionError("closed by the fake")
        out = []
        for payload in self.dec.feed(data):
            self.frames.append(payload)
            t = decode_telegram(payload)
            if t.kind == "sSN" and t.name == "LMDscandata":
                self.scans.append(decode_scandata(t.args))
            else:
                out.append(t)
        return out

    def reply(self, timeout_s: float = 2.0) -> Telegram:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = self.pump(max(0.01, end - time.monotonic()))
            if got:
                assert len(got) == 1, got
                return got[0]
        raise TimeoutError("no reply")

    def ask(self, kind: str, name: str, args: bytes = b"") -> Telegram:
        self.send_raw(encode_command(kind, name, args))
        return self.reply()

    def scans_for(self, seconds: float) -> list[ScanData]:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump(0.05)
        return self.scans


@pytest.fixture
def fake():
    with FakeLMS4121R(port=0, control_port=0) as f:
        yield f


@pytest.fixture
def client(fake):
    c = RawClient(fake.address)
    yield c
    c.close()


def login(c: RawClient):
    check_reply(Telegram("sMN", "SetAccessMode", access_mode_args(3)), c.ask("sMN", "SetAccessMode", access_mode_args(3)))


def test_answers_the_sick_scan_xd_startup_sequence(client):
    lines = [json.loads(line) for line in STARTUP.read_text().splitlines() if line.strip()]
    assert len(lines) == 16
    replies = []
    for rec in lines:
        frame = bytes.fromhex(rec["hex"])
        req = decode_telegram(frame[8:-1])
        client.send_raw(frame)
        r = client.reply()
        check_reply(req, r)  # right kind and name, success status (SetAccessMode 1, LMCstartmeas 0, Run 1)
        replies.append((req, r))
    by_name = {req.name: r for req, r in replies}
    assert by_name["SCdevicestate"].args == b"\x01"  # ready
    sent_cfg = next(req for req, _ in replies if req.kind == "sWN" and req.name == "LMDscandatacfg")
    assert by_name["LMDscandatacfg"].args == sent_cfg.args  # read back what was written
    sent_range = next(req for req, _ in replies if req.kind == "sWN" and req.name == "LMPoutputRange")
    assert by_name["LMPoutputRange"].args == sent_range.args
    assert replies[-1][1] == Telegram("sEA", "LMDscandata", b"\x01")
    scans = client.scans_for(0.3)
    assert len(scans) > 100  # 0.3 s at 600 Hz = 180


def test_scan_telegram_layout(client):
    client.ask("sEN", "LMDscandata", b"\x01")
    client.scans_for(0.1)
    payload = next(p for p in client.frames if p.startswith(b"sSN LMDscandata "))
    assert len(payload) == 0x0D9D  # 3485 bytes: DIST1 + RSSI1, 841 points, time block (docs/protocols/sick.md 6)
    sd = client.scans[0]
    dist = sd.dist()
    assert (dist.name, dist.start_angle, dist.step, dist.data.size) == ("DIST1", 550000, 833, 841)
    assert payload[16 + 38 + 2 + 5 : 16 + 38 + 2 + 9] == bytes.fromhex("3DCCCCCD")  # scale 0.1 as float32
    assert sd.channel("RSSI1") is not None and sd.channel("RSSI1").data.size == 841
    assert sd.scan_frequency == 60000 and sd.time is not None
    # ranges are the ray-cast cell, in tenths of a millimetre
    fake_pose_scan = simulate_scan(paper_cell(), _default_pose(), None).scan.ranges_mm
    assert np.max(np.abs(sd.ranges_mm() - fake_pose_scan)) <= 0.05 + 1e-9
    # and each beam at the angle the simulated cell cast it at: one fan (cellcal.scanner_model)
    np.testing.assert_array_equal(sd.to_scan().angles_rad(), LMS4121R.angles_rad())


def test_a_cell_with_another_beam_fan_is_refused():
    # The telegrams label every beam with the LMS4121R's angles: a cell scanned with another fan
    # would go out mislabelled, so the fake refuses it.
    other = SimCell(beam=BeamModel(math.radians(-45.0), math.radians(0.5), 541))
    with pytest.raises(ValueError, match="is not the LMS4121R's"):
        FakeLMS4121R(port=0, cell=other)


def _default_pose():
    from cellcal.sim import sample_tool_poses

    return sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]


def test_counters_and_clock_advance_and_wrap():
    with FakeLMS4121R(port=0, clock_start_us=(1 << 32) - 200_000, counter_start=65536 - 100) as fake:
        c = RawClient(fake.address)
        c.ask("sEN", "LMDscandata", b"\x01")
        scans = c.scans_for(0.6)
        c.close()
    raw_counter = np.array([s.scan_counter for s in scans])
    raw_t = np.array([s.time_since_startup_us for s in scans])
    assert np.any(np.diff(raw_counter) < 0) and np.any(np.diff(raw_t) < 0)  # both wrapped
    assert np.all(np.diff(unwrap_array(raw_counter, 16)) == 1)
    assert np.all(np.array([s.telegram_counter for s in scans]) == raw_counter)
    dt = np.diff(unwrap_array(raw_t, 32))
    assert set(dt.tolist()) <= {1666, 1667}  # us: the 600 Hz period
    tx = unwrap_array([s.time_of_transmission_us for s in scans], 32) - unwrap_array(raw_t, 32)
    # transmission 1.5 ms after the first shot, or later when the fake sent late (then stamped
    # when it really went out: never decreasing)
    assert np.all(tx >= 1500)
    assert np.all(np.diff(unwrap_array([s.time_of_transmission_us for s in scans], 32)) >= 0)


def test_login_and_access_levels(client):
    assert client.ask("sWN", "LMPoutputRange", encode_output_range([OutputRange(833, 550000, 1250000)])).error_code == 1
    assert client.ask("sMN", "LMCstartmeas").error_code == 1
    wrong = client.ask("sMN", "SetAccessMode", access_mode_args(3, 0xDEADBEEF))
    assert wrong == Telegram("sAN", "SetAccessMode", b"\x00")
    login(client)
    assert client.ask("sWN", "LMPoutputRange", encode_output_range([OutputRange(833, 550000, 1250000)])).kind == "sWA"
    assert client.ask("sMN", "Run") == Telegram("sAN", "Run", b"\x01")
    # Run logged off: writes are refused again
    assert client.ask("sWN", "LMDscandatacfg", ScanDataConfig().encode()).error_code == 1


def test_unknown_commands_get_sfa(client):
    assert client.ask("sRN", "NoSuchVariable").error_code == 3
    assert client.ask("sWN", "NoSuchVariable", b"\x01").error_code == 3
    assert client.ask("sMN", "NoSuchMethod").error_code == 2
    assert client.ask("sEN", "NoSuchEvent", b"\x01").error_code == 15
    with pytest.raises(SopasError):
        check_reply("NoSuchMethod", client.ask("sMN", "NoSuchMethod"))


def test_identity_and_poll(fake, client):
    from drivers.sick.codec import decode_flexstring

    assert decode_flexstring(client.ask("sRN", "SerialNumber").args)[0] == "23450001"
    name, _ = decode_flexstring(client.ask("sRN", "DeviceIdent").args)
    assert name == "LMS4121R-13000"
    assert decode_flexstring(client.ask("sRN", "FirmwareVersion").args)[0] == fake.firmware
    k_before = fake.sendable_index()
    r = client.ask("sRN", "LMDscandata")
    assert r.kind == "sRA"
    sd = decode_scandata(r.args)
    k_after = fake.sendable_index()
    # the polled scan is the latest one complete (its sweep done) when the poll was answered
    assert any(sd.scan_counter == (fake.counter_start + k) % 65536 for k in range(k_before, k_after + 1))


def test_output_range_and_scandatacfg_shape_the_telegram(client):
    login(client)
    assert client.ask("sWN", "LMPoutputRange", encode_output_range([OutputRange(833, 600000, 1200000)])).kind == "sWA"
    cfg = ScanDataConfig(remission=0, time=0)
    assert client.ask("sWN", "LMDscandatacfg", cfg.encode()).kind == "sWA"
    assert client.ask("sWN", "LMPoutputRange", encode_output_range([OutputRange(833, 500000, 1200000)])).error_code == 4
    sd = decode_scandata(client.ask("sRN", "LMDscandata").args)
    d = sd.dist()
    # beams 60..780 of 841 lie in [60, 120] deg: 55 + 60/12 = 60, 55 + 780/12 = 120
    assert (d.start_angle, d.data.size) == (600000, 721)
    assert sd.channel("RSSI1") is None and sd.time is None


def test_faults_garbage_corrupt_fragment(fake, client):
    client.ask("sEN", "LMDscandata", b"\x01")
    deadline = time.monotonic() + 30.0  # s: generous; a loaded host delays the stream, never shortens it
    while time.monotonic() < deadline and not client.scans:
        client.pump(0.05)
    fake.send_garbage(300)
    fake.corrupt_checksum(2)
    fake.set_fragment(True)
    n0 = len(client.scans) - 1  # from the last scan before the faults
    while time.monotonic() < deadline and (client.dec.bad_checksum < 2 or len(client.scans) - n0 < 150):
        client.pump(0.05)
    scans = client.scans[n0:]
    assert client.dec.bad_checksum == 2
    assert client.dec.garbage_bytes >= 300
    c = unwrap_array([s.scan_counter for s in scans], 16)
    assert len(scans) >= 150  # the stream goes on, in fragments
    assert int(c[-1] - c[0] + 1 - len(c)) == 2  # only the two corrupted telegrams are missing


def test_fault_stall_and_drop(fake, client):
    fake.stall(60.0)  # ended by command below, not by waiting
    client.send_raw(encode_command("sRN", "SerialNumber"))
    assert client.pump(0.4) == []  # a stalled device answers nothing
    fake.stall(0.0)
    assert client.ask("sRN", "SerialNumber").kind == "sRA"  # alive again after the stall
    fake.drop()
    with pytest.raises((ConnectionError, OSError)):
        for _ in range(100):
            client.pump(0.2)


def test_control_channel(fake):
    with socket.create_connection(fake.control_address, timeout=2.0) as s:
        f = s.makefile("rw")
        for cmd, ok in (({"cmd": "status"}, True), ({"cmd": "fragment", "on": False}, True),
                        ({"cmd": "pose", "T_base_tool": np.eye(4).tolist()}, True), ({"cmd": "explode"}, False)):
            f.write(json.dumps(cmd) + "\n")
            f.flush()
            assert json.loads(f.readline())["ok"] is ok
    assert np.array_equal(fake._pose, np.eye(4))


def test_cola_a_dialect_switch():
    with FakeLMS4121R(port=0, dialect="A") as fake:
        c = RawClient(fake.address)
        c.send_raw(encode_command("sRN", "SCdevicestate"))
        c.sock.settimeout(0.3)
        with pytest.raises(socket.timeout):
            c.sock.recv(100)  # binary is ignored in CoLa-A mode
        c.send_raw(b"\x02sRN SCdevicestate\x03")
        assert c.sock.recv(100) == b"\x02sRA SCdevicestate 1\x03"
        c.send_raw(b"\x02sWN EIHstCola 1\x03")
        assert c.sock.recv(100) == b"\x02sFA 1\x03"  # needs a login
        c.send_raw(b"\x02sMN SetAccessMode 3 F4724744\x03")
        assert c.sock.recv(100) == b"\x02sAN SetAccessMode 1\x03"
        c.send_raw(b"\x02sWN EIHstCola 1\x03")
        assert c.sock.recv(100) == b"\x02sWA EIHstCola\x03"
        assert c.ask("sRN", "SCdevicestate").args == b"\x01"  # now CoLa-B
        c.close()


def test_request_splitter_handles_fragments_and_junk():
    frame = encode_command("sRN", "SCdevicestate")
    stream = b"junk" + frame + b"\x02sRN X\x03" + frame[:5]
    buf = bytearray()
    got = []
    for i in range(len(stream)):  # one byte at a time
        buf += stream[i : i + 1]
        got += list(_split_requests(buf))
    assert got == [("B", frame[8:-1]), ("A", b"sRN X")]
    assert bytes(buf) == frame[:5]  # the incomplete frame waits for its rest


def test_send_log_records_when_each_scan_was_measured_and_sent(tmp_path):
    path = tmp_path / "send.jsonl"
    with FakeLMS4121R(port=0, send_log=str(path)) as f:
        c = RawClient(f.address)
        try:
            c.ask("sEN", "LMDscandata", b"\x01")
            deadline = time.monotonic() + 30.0
            while len(c.scans) < 120 and time.monotonic() < deadline:
                c.pump(0.05)
            c.ask("sEN", "LMDscandata", b"\x00")
        finally:
            c.close()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    by_stamp = {r["time_since_startup_us"]: r for r in rows}
    got = c.scans[:120]
    assert len(got) == 120
    for sd in got:
        r = by_stamp[sd.time_since_startup_us]  # every telegram received was logged
        assert r["scan_counter"] == sd.scan_counter
        assert r["sent_s"] >= r["measured_s"]  # never sent before it was measured
    # measured on the device's schedule: consecutive scans 1/600 s apart on the device clock,
    # and the logged host times follow the same schedule (computed, not read, so exact to 1 us)
    first = by_stamp[got[0].time_since_startup_us]
    for sd in got[1:]:
        r = by_stamp[sd.time_since_startup_us]
        d_us = (sd.time_since_startup_us - got[0].time_since_startup_us) % (1 << 32)
        assert abs((r["measured_s"] - first["measured_s"]) - d_us * 1e-6) < 2e-6


# ---------------------------------------------------------------------- views that follow the arm's trajectory


def _measured_mono(fake, sd) -> float:
    """The host monotonic time (s) at which the fake measured scan ``sd`` (from its device stamp)."""
    d_us = (sd.time_since_startup_us - fake.clock_start_us) % (1 << 32)
    k = round(d_us * fake.rate_hz / 1e6)
    return fake.t0 + k / fake.rate_hz


def test_a_scan_sent_while_the_arm_moves_shows_the_pose_at_its_measuring_time(tmp_path):
    from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion

    T0 = _default_pose()
    T1 = T0.copy()
    T1[:3, 3] += [0.0, 0.0, 120.0]  # 120 mm along base z: the corner's ranges change along the way
    send_log, motion_log = tmp_path / "send.jsonl", tmp_path / "motion.jsonl"
    # a generous budget: on a loaded host the assertion is about which pose a view shows, not speed
    with FakeLMS4121R(port=0, control_port=0, rate_hz=200.0, send_log=str(send_log), view_budget_s=2.0,
                      hold_limit_s=5.0) as fake:
        link = ScannerLink(*fake.control_address)
        arm = SimMotion(T0, MotionSettings(max_speed_mm_s=150, accel_mm_s2=600), link=link, motion_log=str(motion_log))
        c = RawClient(fake.address)
        try:
            arm.heartbeat()
            assert link.wait_idle(10.0)
            c.ask("sEN", "LMDscandata", b"\x01")
            arm.start_move(T1, 150)
            t_end = arm._seg.end_time()
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and (time.monotonic() < t_end + 0.3 or not c.scans
                                                     or _measured_mono(fake, c.scans[-1]) < t_end + 0.1):
                arm.heartbeat()
                c.pump(0.005)
            c.ask("sEN", "LMDscandata", b"\x00")
        finally:
            c.close()
            arm.close()
            link.close()
        status = fake.status()
    seg = arm._seg
    cell = paper_cell()
    moving = [sd for sd in c.scans if seg.moving_at(_measured_mono(fake, sd))]
    assert len(moving) >= 20, (len(moving), status)  # ~0.95 s of motion at 200 Hz, some may be refused
    rest_view = simulate_scan(cell, T0, None).scan.ranges_mm
    differs = 0
    beam_times = np.arange(cell.beam.n_beams) * beam_dt_s(cell.beam, 200.0)  # s after the first shot
    hits = offs = 0
    for sd in c.scans:
        t = _measured_mono(fake, sd)
        # each beam from the flange pose at its own measuring time, as the device measures it
        T_true = np.stack([seg.pose_at(t + tb)[0] for tb in beam_times])
        want = simulate_scan(cell, T_true, None).scan.ranges_mm
        # mm: the DIST1 quantum plus the fake's linear interpolation between the first and the last
        # beam's pose (second order in 1 ms of motion: well under 1e-3 mm); a beam that crosses a
        # silhouette or a fold within the scan reads one of its two casts (at most one beam per
        # edge: a hit against none, or within the 0.15 mm the arm moves in a scan).
        got = sd.ranges_mm()
        off = np.abs(got - want) > 0.05 + 1e-3
        assert off.sum() <= 4, (np.flatnonzero(off), got[off], want[off])
        assert np.all((got[off] == 0) | (want[off] == 0) | (np.abs(got - want)[off] <= 0.2)), (got[off], want[off])
        hits += int(np.count_nonzero(want > 0))
        offs += int(off.sum())
        differs += np.max(np.abs(sd.ranges_mm() - rest_view)) > 5.0
    assert differs >= 20  # the views really changed with the pose (the test could fail)
    # edge beams are rare: one scan cast whole from its first shot's pose misses by more on ~1 %
    assert offs <= 0.002 * hits, (offs, hits)
    # the send log and the motion log agree with what the client saw
    rows = {r["time_since_startup_us"]: r for r in map(json.loads, send_log.read_text().splitlines())}
    seg_row = [r for r in map(json.loads, motion_log.read_text().splitlines()) if r["id"] == seg.id][-1]
    for sd in c.scans:
        r = rows[sd.time_since_startup_us]
        t = _measured_mono(fake, sd)
        assert np.allclose(r["view_xyz_mm"], seg.pose_at(t)[0][:3, 3], atol=1e-3)
        assert r["moving"] == seg.moving_at(t)
        # on the wall clock, moving exactly between the logged start and end (1 us rounding)
        inside = seg_row["start_s"] + 1e-6 < r["measured_s"] < seg_row["end_s"] - 1e-6
        outside = r["measured_s"] < seg_row["start_s"] - 1e-6 or r["measured_s"] > seg_row["end_s"] + 1e-6
        assert (inside and r["moving"]) or (outside and not r["moving"]) or not (inside or outside)
    assert np.allclose(seg_row["T_end"], T1, atol=1e-6)


def test_a_view_that_cannot_be_made_is_refused_and_counted():
    from drivers.sim.motion import Profile, Segment

    T0 = _default_pose()
    T1 = T0.copy()
    T1[:3, 3] += [0.0, 0.0, 100.0]
    with FakeLMS4121R(port=0, rate_hz=200.0, view_budget_s=0.0, hold_limit_s=0.2) as fake:
        now = time.monotonic()
        rest = Segment(0, T0, T0, None, t_start=now - 1.0)
        assert fake.control({"cmd": "trajectory", "segment": rest.to_dict(), "until": now + 0.3})["ok"]
        move = Segment(1, T0, T1, Profile(now + 0.3, 0.5, 2.0))  # moving from 0.3 s on
        assert fake.control({"cmd": "segment", "segment": move.to_dict()})["ok"]
        assert fake.control({"cmd": "until", "t": now + 1.0})["ok"]  # then no word for ever
        c = RawClient(fake.address)
        try:
            c.ask("sEN", "LMDscandata", b"\x01")
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and (fake.views_refused["no_trajectory"] < 10
                                                     or time.monotonic() < now + 1.5):
                c.pump(0.05)
        finally:
            c.close()
        st = fake.status()
    got = [_measured_mono(fake, sd) for sd in c.scans]
    assert got and max(got) <= now + 0.3 + 1e-6  # only rest views, none moving, none past the horizon
    assert st["views_refused_by_reason"]["late"] >= 50  # 0.7 s of motion at 200 Hz, no budget
    assert st["views_refused_by_reason"]["no_trajectory"] >= 10  # past the horizon, held too long
    assert st["views_refused"] == sum(st["views_refused_by_reason"].values())
    assert st["trajectory"]["segments"] == 2


# ---------------------------------------------------------------------- the truth checker (drivers/sim/truth.py)


def _truth_fixture(tmp_path):
    """A campaign and the two logs of a cell whose arm rests at A until 1 s, moves to B (1-2 s),
    rests at B (2-3 s), moves back to A (3-4 s); wall clock = 1000 s + motion clock."""
    from cellcal.dataset import CampaignWriter, Sample
    from cellcal.scan import Scan
    from drivers.sim.motion import MotionSettings, SimMotion

    T_A = _default_pose()
    T_B = T_A.copy()
    T_B[:3, 3] += [0.0, 40.0, 80.0]
    clock = [0.0]
    mlog = tmp_path / "motion.jsonl"
    arm = SimMotion(T_A, MotionSettings(), clock=lambda: clock[0], motion_log=str(mlog))
    arm._log._wall_minus_mono = 1000.0
    clock[0] = 1.0
    d = arm.start_move(T_B, 100.0)
    clock[0] = 1.0 + d
    arm.poll()
    t_b = 1.0 + d  # at rest at B from here
    clock[0] = t_b + 1.0
    d2 = arm.start_move(T_A, 100.0)
    clock[0] = t_b + 1.0 + d2
    arm.poll()
    arm.close()
    sends = []

    def scan(us, t_mono, T, moving=False, counter=None):
        sends.append({"scan_counter": us % 65536 if counter is None else counter, "time_since_startup_us": us,
                      "measured_s": 1000.0 + t_mono, "sent_s": 1000.0 + t_mono + 0.002,
                      "view_xyz_mm": T[:3, 3].tolist(), "moving": moving})
        return us

    slog = tmp_path / "send.jsonl"
    camp = tmp_path / "campaign"
    w = CampaignWriter.create(camp, {"fixture": {"kind": "inner-corner"}})
    sc = Scan(np.full(10, 1000.0), -0.6, 0.01)

    def sample(T, us_list, stamp, **extra):
        w.append(Sample(w.next_index, T, sc, scan_stamp_s=stamp,
                        extra={"target_index": w.next_index, "scan_counters": [u % 65536 for u in us_list], **extra}))

    sample(T_B, [scan(100, t_b + 0.1, T_B), scan(101, t_b + 0.2, T_B)], 1000 + t_b + 0.15,
           scan_device_us=[100, 101], settle_device_us=90)                                  # 0 fresh
    sample(T_B, [scan(102, 1.0 + d / 2, arm._seg.pose_at(1.0)[0], moving=True)], 1000 + 1.5, scan_device_us=[102])  # 1 moving
    sample(T_A, [scan(103, t_b + 0.5, T_B)], 1000 + t_b + 0.5, scan_device_us=[103])       # 2 rest at another pose
    sample(T_B, [scan(104, t_b + 1.0 + d2 / 2, T_B)], 1000 + t_b + 1.5, scan_device_us=[104])  # 3 during the next move
    sample(T_B, [scan(105, t_b + 0.3, T_B)], 1000 + t_b + 0.3)                              # 4 counters only
    sample(T_B, [999_999], 1000 + t_b + 0.3, scan_device_us=[999_999])                       # 5 not in the log
    sample(T_B, [scan(106, t_b + 0.4, T_A)], 1000 + t_b + 0.4, scan_device_us=[106])       # 6 cast from A
    w.close()
    slog.write_text("".join(json.dumps(r) + "\n" for r in sends))
    return camp, slog, mlog, t_b


def test_truth_checker_tells_fresh_samples_from_stale_ones(tmp_path):
    from drivers.sim.truth import check_campaign

    camp, slog, mlog, t_b = _truth_fixture(tmp_path)
    rep = check_campaign(camp, slog, mlog)
    by = {s.index: s for s in rep.samples}
    assert [by[i].stale for i in range(7)] == [False, True, True, True, False, False, True]
    assert by[0].verified and by[4].verified and not by[5].verified
    assert "moved" in by[1].reasons[0] and "moving arm" in by[1].reasons[0]
    assert "another pose" in by[2].reasons[0]
    assert "moved" in by[3].reasons[0]
    assert "cast from another pose" in by[6].reasons[0]
    assert [x.lag_after_settle_s for x in by[0].scans] == pytest.approx([0.1, 0.2], abs=2e-6)  # s after the settle
    assert by[0].pose_offset_mm == pytest.approx(0.0, abs=1e-5)
    # settle_device_us 90 is 10 us of device time before scan 100 (measured 0.1 s after the
    # true settle); the logged pairs map it onto the wall clock
    assert by[0].settle_error_s == pytest.approx(0.1 - 10e-6, abs=2e-6)
    assert rep.stale == 4 and rep.unverified == 1


def test_truth_cli_exit_status_and_json(tmp_path, capsys):
    from drivers.sim.truth import main

    camp, slog, mlog, _ = _truth_fixture(tmp_path)
    assert main([str(camp), "--send-log", str(slog), "--motion-log", str(mlog), "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["stale"] == 4 and doc["unverified"] == 1 and doc["samples_checked"] == 7
    (tmp_path / "bad.jsonl").write_text('{"start_s": 1}\n{"start_s": 2}\n')
    assert main([str(camp), "--send-log", str(slog), "--motion-log", str(tmp_path / "bad.jsonl")]) == 2
    assert "missing 'end_s'" in capsys.readouterr().err


def test_a_client_slow_to_read_falls_behind_but_keeps_its_connection():
    """A busy host that reads nothing for a while fills the socket: the device falls behind and
    drops what is too old, it does not close the connection (not even once a send has blocked
    for far longer than 0.2 s)."""
    with FakeLMS4121R(port=0) as fake:
        c = RawClient(fake.address)
        try:
            # a small receive window: 3 s of scans (6 MB) overflow it and the fake's send buffer
            # (4 MB at most here), so the fake's sends block for about a second
            c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 65536)
            c.ask("sEN", "LMDscandata", b"\x01")
            c.scans_for(0.1)
            before = c.scans[-1].scan_counter
            t_paused = time.monotonic()
            while time.monotonic() - t_paused < 3.0:  # the scenario: 3 s without a read
                time.sleep(0.05)
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and (len(c.scans) < 2 or
                                                     (c.scans[-1].scan_counter - before) % 65536 < 600):
                c.pump(0.05)  # raises ConnectionError if the fake closed the connection
        finally:
            c.close()
        assert fake.connections == 1
    assert (c.scans[-1].scan_counter - before) % 65536 >= 600  # streaming again, 1 s of scans later


def test_what_the_robot_did_not_tell_is_never_served():
    """A reconnecting robot fake tells its current segment: the span between the last horizon
    and that segment's start is unknown (it may hold a missed move) and is never rendered; a
    change that arrives for a time already promised is a conflict, counted, its span unknown."""
    from drivers.sim.motion import Profile, Segment

    T0 = _default_pose()
    T1 = T0.copy()
    T1[:3, 3] += [50.0, 0.0, 0.0]
    with FakeLMS4121R(port=0) as fake:
        now = time.monotonic()
        fake.control({"cmd": "trajectory", "segment": Segment(0, T0, T0, None, t_start=now - 1.0).to_dict(),
                      "until": now + 0.1})
        assert np.array_equal(fake.pose_at(now), T0)
        assert fake.pose_at(now + 0.2) is None  # past the horizon: not yet known
        # the link broke and came back: the current segment is a move from now + 0.5 s on
        move = Segment(7, T0, T1, Profile(now + 0.5, 0.5, 2.0))
        fake.control({"cmd": "trajectory", "segment": move.to_dict(), "until": now + 3.0})
        assert np.array_equal(fake.pose_at(now + 0.05), T0)  # told before the break
        assert fake.pose_at(now + 0.3) is None  # the gap: unknown, never guessed
        assert np.array_equal(fake.pose_at(now + 2.8), move.pose_at(now + 2.8)[0])
        assert fake.view(math.ceil((now + 0.3 - fake.t0) * fake.rate_hz)) == "refused"
        assert fake.views_refused["unknown"] == 1
        # a stop for a time already promised (2.0 < 3.0): counted, and that span is unknown
        move.profile.stop(now + 2.0)
        fake.control({"cmd": "segment", "segment": move.to_dict()})
        st = fake.status()["trajectory"]
        assert st["conflicts"] == 1
        assert fake.pose_at(now + 2.5) is None


def test_scans_standing_still_carry_noise_of_their_own():
    # A device's range noise is new in every scan: averaging N scans of one pose shrinks it by
    # sqrt(N). Scans that repeated a few cached noise draws would not average out, and a solver
    # that counts them as independent would claim an accuracy the data do not hold.
    fake = FakeLMS4121R(port=0, noise_mm=2.0, seed=5)
    tel = fake.telegrams()
    n = 64
    scans = list(decode_stream(b"".join(tel.frame(k, fake.scan_fields(k)) for k in range(n))))
    got = np.array([np.asarray(sd.channels16[0].data, dtype=float) * 0.1 for sd in scans])  # (n, m) mm
    clean = simulate_scan(fake.cell, fake._pose, None).scan.ranges_mm
    hit = clean > 0
    assert hit.sum() >= 100 and np.all(got[:, hit] > 0)
    err = got[:, hit] - clean[hit]
    # U[-2, 2] mm (sd 1.155 mm) plus the 0.05 mm quantum, in every scan
    assert np.all(np.abs(err) <= 2.0 + 0.05 + 1e-9)
    assert 1.0 < err.std() < 1.3, err.std()
    # the mean of 64 scans per beam: sd 1.155 / 8 = 0.144 mm if independent (4 repeated draws: 0.58)
    assert 0.10 < err.mean(axis=0).std() < 0.20, err.mean(axis=0).std()
    # the same scan sent twice reads the same (its noise is drawn from the seed and the scan)
    again = next(decode_stream(tel.frame(3, fake.scan_fields(3))))
    assert np.array_equal(np.asarray(again.channels16[0].data), np.asarray(scans[3].channels16[0].data))


def test_a_still_view_without_returns_streams_empty_scans():
    # Looking away from everything, DIST1 and RSSI1 are blocks of the same zeros: the noise patch
    # must find DIST1 by its channel header, not by its bytes.
    fake = FakeLMS4121R(port=0, noise_mm=2.0, seed=5)
    away = np.array(fake._pose, dtype=float)
    away[:3, :3] = away[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # the scanner turned to face the other way
    away[:3, 3] += 50_000.0 * away[:3, 2]
    fake.set_pose(away)
    tel = fake.telegrams()
    scans = list(decode_stream(b"".join(tel.frame(k, fake.scan_fields(k)) for k in range(3))))
    assert len(scans) == 3
    for sd in scans:
        assert not np.any(np.asarray(sd.channels16[0].data)), "a view of nothing has no returns"
