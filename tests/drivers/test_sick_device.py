"""SickLMS4000 against the fake LMS4121R (drivers/sim/scanner.py).

The acceptance tests (10 s of 600 Hz streaming, a link drop) run the fake as its own process,
as the cell would; the fault tests that need a private fake (stall, CoLa-A, wrong password)
run one in a thread of this process.
"""

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellcal.sim import paper_cell, simulate_scan
from drivers.base import ScannerState
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverTimeout,
    ProtocolError,
    SopasError,
)
from drivers.sick.codec import unwrap_array
from drivers.sick.device import SickLMS4000
from drivers.sick.transport import Transport
from drivers.sim.scanner import FakeLMS4121R

from waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]


class FakeProcess:
    """`python -m drivers.sim.scanner` on a free loopback port, with its control channel."""

    def __init__(self, clock_wrap_s: float = 8.0, counter_wrap_s: float = 2000 / 600, extra=()):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.sim.scanner", "--host", "127.0.0.1", "--port", "0", "--control-port", "0",
             # by default the u32 microsecond clock wraps 8 s and the u16 counters 3.3 s after start
             "--clock-start-us", str((1 << 32) - round(clock_wrap_s * 1e6)),
             "--counter-start", str(65536 - round(counter_wrap_s * 600)), *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        first = self.proc.stdout.readline().split()  # scanner H:P control H:P
        assert self.proc.stdout.readline().strip() == "ready"
        self.port = int(first[1].rsplit(":", 1)[1])
        self.control_port = int(first[3].rsplit(":", 1)[1])

    def control(self, **cmd) -> dict:
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=2.0) as s:
            s.sendall((json.dumps(cmd) + "\n").encode())
            return json.loads(s.makefile().readline())

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=5.0)


@pytest.fixture(scope="module")
def fake_proc():
    fp = FakeProcess()
    yield fp
    if fp.proc.poll() is None:
        fp.stop()


@pytest.fixture
def fake():
    with FakeLMS4121R(port=0, control_port=None) as f:
        yield f


def counters(scans) -> np.ndarray:
    return unwrap_array([s.scan_counter for s in scans], 16)


def collect(dev, seconds, poll_s=0.05, downs=None):
    """Everything streamed for ``seconds``, taken every ``poll_s``; (scans, dropped). With a list
    ``downs``, a DriverConnectionError from latest (the link being recovered) is appended to it."""
    scans, dropped = [], 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(poll_s)
        try:
            b = dev.latest()
        except DriverConnectionError as e:
            if downs is None:
                raise
            downs.append((e, dev.state))
            continue
        scans += b.scans
        dropped += b.dropped
    return scans, dropped


def first_scan(dev):
    """The first delivered scan: the clock map needs 2 s of stream before it stamps (generous deadline)."""
    return dev.next_scan(15.0)


def segments(c: np.ndarray) -> list[np.ndarray]:
    """Split unwrapped counters at every step that is not +1."""
    cut = np.flatnonzero(np.diff(c) != 1) + 1
    return np.split(c, cut)


def test_process_prints_ready_and_stops_on_sigterm(fake_proc):
    assert fake_proc.control(cmd="status")["ok"] is True
    # the module fixture stops it at the end; here a second, short-lived one
    fp = FakeProcess()
    assert fp.stop() == 0


def test_login_info_and_poll(fake_proc):
    with SickLMS4000("127.0.0.1", fake_proc.port, timeout_s=2.0) as dev:
        assert dev.state is ScannerState.CONNECTED
        info = dev.info()
        assert info.identity.startswith("LMS4121R")
        assert info.serial == "23450001"
        assert info.firmware
        s = dev.poll(timeout_s=2.0)
        assert s.scan.n_beams == 841
        assert np.degrees(s.scan.start_angle_rad) == pytest.approx(55.0, abs=1e-9)
        assert np.degrees(s.scan.step_rad) == pytest.approx(1 / 12, abs=1e-12)
        # ranges are the ray-cast cell seen from the fake's default pose, in tenths of mm
        assert 100 < int((s.scan.ranges_mm > 0).sum()) < 841
        assert s.scan.rssi is not None and np.all(s.scan.rssi[s.scan.ranges_mm == 0] == 0)
        assert abs(s.scan_stamp_s - time.time()) < 0.5  # s: mapped to host wall time
    assert dev.state is ScannerState.DISCONNECTED
    dev.close()  # a second close is harmless


def test_unknown_command_is_a_sopas_error(fake_proc):
    with SickLMS4000("127.0.0.1", fake_proc.port, timeout_s=2.0) as dev:
        with pytest.raises(SopasError) as e:
            dev.request("sRN", "NoSuchVariable")
        assert e.value.code == 3 and "NoSuchVariable" in str(e.value)
        with pytest.raises(SopasError) as e:
            dev.request("sMN", "NoSuchMethod")
        assert e.value.code == 2
        # the session survives an sFA
        assert dev.request("sRN", "LocationName").kind == "sRA"


def test_stream_10s_at_600hz_no_scan_lost_or_duplicated():
    # its own fake: the u16 counters wrap 7 s and the u32 clock 11 s after its start, inside the
    # 10 s collected after the clock map is ready (2 s of stream after connecting)
    fp = FakeProcess(clock_wrap_s=11.0, counter_wrap_s=7.0)
    dev = SickLMS4000("127.0.0.1", fp.port, timeout_s=2.0)
    try:
        with dev:
            dev.start()
            assert dev.state is ScannerState.STREAMING
            first = dev.next_scan(10.0)  # s: generous; the first stamp needs 2 s of clock evidence
            t0 = time.monotonic()
            scans, dropped = collect(dev, 10.0)
            elapsed = time.monotonic() - t0
            scans.insert(0, first)
            dev.stop()
    finally:
        fp.stop()
    c = counters(scans)
    print(f"\nstream: {len(scans)} scans in {elapsed:.2f} s, dropped {dropped}, "
          f"bad frames {dev.bad_frames}, link drops {dev.link_drops}, drift {dev.clock.drift_ppm:.2f} ppm, "
          f"unstamped {dev.scans_unstamped} {dev.unstamped_reasons}")
    # only the first 2 s, before the clock map has its span, go undelivered (1200 scans at 600 Hz)
    assert set(dev.unstamped_reasons) <= {"clock_not_ready"} and dev.scans_unstamped < 2400
    assert all(s.stamp_source == "kernel" for s in scans)  # Linux: the socket's receive stamps
    assert dropped == 0 and dev.dropped_total == 0
    assert dev.link_drops == 0 and dev.bad_frames == 0
    assert np.all(np.diff(c) == 1), "scan counters must be contiguous (no loss, no duplicate)"
    assert np.any(np.diff([s.scan_counter for s in scans]) < 0), "the u16 counters wrap inside the stream"
    assert np.any(np.diff([s.time_since_startup_us for s in scans]) < 0), "the u32 clock wraps inside the stream"
    # the device's 600 Hz schedule, on its own clock: every step one period (1666.7 us, rounded)
    steps_us = np.diff(np.array([s.time_since_startup_us for s in scans], dtype=np.int64)) % (1 << 32)
    assert np.all(np.abs(steps_us - 1e6 / 600) <= 1)
    stamps = np.array([s.scan_stamp_s for s in scans])
    recv = np.array([s.receive_stamp_s for s in scans])
    # once the clock map has a few seconds of envelope (the second half of the stream), the
    # scan stamps advance by the scan period (1/600 s): 99 % of steps to within 0.2 ms; every step
    # to within 1 ms (on a loaded machine the clock fit can step when a new lowest delay is seen)
    half = len(stamps) // 2
    step_err = np.abs(np.diff(stamps[half:]) - 1 / 600)
    assert np.percentile(step_err, 99) < 0.2e-3 and np.max(step_err) < 1e-3
    # a scan is received after it was taken, by its 1.5 ms transmission delay plus transport
    lag = recv - stamps
    assert np.all(lag > 0) and np.median(lag) < 20e-3


def test_link_drop_in_the_middle_is_recovered(fake_proc):
    dev = SickLMS4000("127.0.0.1", fake_proc.port, timeout_s=2.0)
    with dev:
        dev.start()
        head = first_scan(dev)
        before, d1 = collect(dev, 2.0)
        before.insert(0, head)
        assert fake_proc.control(cmd="drop")["ok"]
        downs = []
        after, d2 = collect(dev, 2.0, downs=downs)
        assert dev.state is ScannerState.STREAMING
    # while the link was being recovered, the consumer was told so (not a timeout); the state said it
    assert all("being recovered" in str(e) for e, _ in downs)
    assert all(st in (ScannerState.RECOVERING, ScannerState.STREAMING) for _, st in downs)
    assert d1 == d2 == 0
    assert dev.link_drops == 1 and dev.reconnects == 1
    c = counters(before + after)
    segs = segments(c)
    assert 1 <= len(segs) <= 2  # contiguous before the drop and after it
    assert np.all(np.diff(c) >= 1)  # never a duplicate or a step back
    # the stream resumed: most of the 2 s after the drop arrived (>= 1.5 s at 600 Hz)
    assert len(after) > 900
    # at most 0.5 s of scans lost while reconnecting
    assert c[-1] - c[0] + 1 - len(c) < 300


def test_slow_consumer_gets_latest_scans_and_a_drop_count(fake):
    dev = SickLMS4000(*fake.address, timeout_s=2.0, buffer_size=50)
    with dev:
        dev.start()
        first_scan(dev)
        dev.latest()
        put0 = dev._buffer.put_total
        wait_until(lambda: dev._buffer.put_total >= put0 + 360, 15.0, "360 scans buffered")  # 0.6 s at 600 Hz, nobody taking
        b = dev.latest()
        newest_index = fake.scan_index()
    assert len(b.scans) == 50
    assert b.dropped >= 300  # >= 360 scans arrived, 50 kept
    assert np.all(np.diff(counters(b.scans)) == 1)
    # the kept ones are the newest: the last is within 50 scans (83 ms) of the fake's latest
    newest = (fake.counter_start + newest_index) % 65536
    assert (newest - b.scans[-1].scan_counter) % 65536 < 50


def test_stalled_device_times_out_within_the_timeout(fake):
    with SickLMS4000(*fake.address, timeout_s=2.0) as dev:
        fake.stall(60.0)
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match="LMDscandata"):
            dev.poll(timeout_s=0.5)
        took = time.monotonic() - t0
        fake.stall(0.0)
    assert 0.5 <= took < 30.0  # s: the timeout is honoured, not waited out to the 60 s stall


def test_corrupt_and_garbage_frames_are_skipped(fake):
    with SickLMS4000(*fake.address, timeout_s=2.0) as dev:
        dev.start()
        head = first_scan(dev)
        first, d1 = collect(dev, 0.3)
        first.insert(0, head)
        fake.corrupt_checksum(3)
        fake.send_garbage(500)
        fake.set_fragment(True)
        later, d2 = collect(dev, 1.0)
        fake.set_fragment(False)
    scans, dropped = first + later, d1 + d2
    c = counters(scans)
    assert dev.bad_frames >= 3
    missing = int(c[-1] - c[0] + 1 - len(c))
    assert missing == 3, "exactly the three corrupted telegrams are lost"
    assert dev.link_drops == 0 and dropped == 0


def test_cola_a_device_is_switched_to_cola_b():
    with FakeLMS4121R(port=0, dialect="A") as fake:
        with pytest.raises(ProtocolError, match="CoLa-A"):
            SickLMS4000(*fake.address, timeout_s=1.0, probe_timeout_s=0.3, switch_dialect=False).connect()
        with SickLMS4000(*fake.address, timeout_s=1.0, probe_timeout_s=0.3) as dev:
            assert dev.info().serial == "23450001"
            assert dev.poll(timeout_s=1.0).scan.n_beams == 841
        assert fake.binary_enabled


def test_wrong_password_is_refused(fake):
    dev = SickLMS4000(*fake.address, timeout_s=1.0, password_hash=0x12345678)
    with pytest.raises(DeviceFault, match="SetAccessMode"):
        dev.connect()
    assert dev.state is ScannerState.DISCONNECTED


def test_connect_errors():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens here now
    with pytest.raises(DriverConnectionError, match=str(port)) as e:
        SickLMS4000("127.0.0.1", port, connect_timeout_s=1.0).connect()
    assert isinstance(e.value.__cause__, OSError)
    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(1)  # accepts, never answers
    try:
        t0 = time.monotonic()
        with pytest.raises(DriverTimeout, match="dialect probe"):
            SickLMS4000("127.0.0.1", mute.getsockname()[1], probe_timeout_s=0.2).connect()
        assert time.monotonic() - t0 < 30.0  # s: two probes of 0.2 s end it; the mute peer never would
    finally:
        mute.close()
    dev = SickLMS4000("127.0.0.1", port)
    with pytest.raises(DeviceStateError, match="not connected"):
        dev.poll()


def test_scans_follow_the_pose(fake):
    cell = paper_cell()
    T = fake._pose.copy()
    T[:3, 3] += [0.0, 0.0, 40.0]  # 40 mm up
    with SickLMS4000(*fake.address, timeout_s=2.0) as dev:
        fake.set_pose(T)
        s = dev.poll(timeout_s=2.0)
    expected = simulate_scan(cell, T, None).scan.ranges_mm
    # DIST1 is sent in tenths of a millimetre: equal to within the 0.05 mm rounding
    assert np.max(np.abs(s.scan.ranges_mm - expected)) <= 0.05 + 1e-9


# ---------------------------------------------------------------------- CLI


def test_cli_scanner_info(fake_proc, capsys):
    from api.cli import main

    assert main(["scanner", "info", "--host", "127.0.0.1", "--port", str(fake_proc.port), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["serial"] == "23450001" and info["identity"].startswith("LMS4121R")


def test_cli_scanner_info_unreachable_exits_4(capsys):
    from api.cli import EXIT_DEVICE, main

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    assert main(["scanner", "info", "--host", "127.0.0.1", "--port", str(port)]) == EXIT_DEVICE
    err = capsys.readouterr().err
    assert "cellcal scanner info:" in err and str(port) in err and len(err.strip().splitlines()) == 1


def test_cli_scanner_capture(fake_proc, tmp_path, capsys):
    from api.cli import main

    out = tmp_path / "scans.jsonl"
    rc = main(["scanner", "capture", "--host", "127.0.0.1", "--port", str(fake_proc.port), "--count", "300",
               "--jsonl", str(out)])
    assert rc == 0
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == 300
    r = recs[0]
    assert set(r) == {"scan", "scan_stamp_s", "receive_stamp_s", "stamp", "device"}
    assert r["stamp"]["source"] == "kernel" and 0 <= r["stamp"]["support_age_s"] < 10.0
    assert all(x["scan_stamp_s"] < x["receive_stamp_s"] for x in recs)
    assert set(r["scan"]) == {"start_angle_deg", "step_deg", "ranges_mm", "rssi"}
    assert set(r["device"]) == {"scan_counter", "telegram_counter", "time_since_startup_us",
                                "time_of_transmission_us", "serial"}
    assert r["scan"]["start_angle_deg"] == pytest.approx(55.0) and len(r["scan"]["ranges_mm"]) == 841
    assert np.all(np.diff(unwrap_array([x["device"]["scan_counter"] for x in recs], 16)) == 1)
    err = capsys.readouterr().err
    assert "300 scans, 0 dropped by a full buffer" in err
    # the first 2 s of the stream are not stamped yet: about 1200 scans at 600 Hz, all for that reason
    n = int(err.split(" dropped as unstamped")[0].rsplit(" ", 1)[1])
    assert 600 < n < 3000 and "clock_not_ready" in err


def test_cli_sim_scanner_process():
    p = subprocess.Popen([sys.executable, "-m", "api.cli", "sim", "scanner", "--port", "0", "--control-port", "-1"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        head = p.stdout.readline().split()
        assert p.stdout.readline().strip() == "ready"
        port = int(head[1].rsplit(":", 1)[1])
        with SickLMS4000("127.0.0.1", port, timeout_s=2.0) as dev:
            assert dev.info().serial == "23450001"
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=5.0) == 0
    finally:
        if p.poll() is None:
            p.kill()


# ---------------------------------------------------------------------- stamps and a lost link


def _bench():
    """benchmarks/bench_scan_stamps.py: the capture-under-load scenario (one definition for both)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_scan_stamps", ROOT / "benchmarks" / "bench_scan_stamps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_capture_stamps_stay_true_with_busy_cores_and_the_reader_stopped(tmp_path):
    """Issue 10: 20 s of `cellcal scanner capture` beside 4 busy loops on 2 cores, the capture
    SIGSTOPped for 2 s and later 1 s: every delivered stamp within 5 ms of when the fake measured
    that scan (its send log), none lost, the stopped reader seen behind the stream."""
    bench = _bench()
    r = bench.run_scenario("hogs+stop", tmp_path, seconds=20.0, hogs=4, stops=bench.STOPS)
    err = r["errors"]
    print(f"\nstamp - measured over {err.size} scans: p50 {np.percentile(np.abs(err), 50) * 1e3:.3f} ms, "
          f"p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms, mean {err.mean() * 1e3:+.3f} ms; "
          f"unstamped {r['unstamped']} ({r['reasons']}), link drops {r['link_drops']}, reads behind {r['behind']}, "
          f"load {r['load1']:.1f}")
    assert r["rc"] == 0, r["stderr"]
    assert len(r["stopped"]) == 2  # both stops happened while the capture ran
    assert r["delivered"] == 12000 and r["missing"] == 0  # every delivered scan is one the fake sent
    assert r["source"] == "kernel"
    assert r["behind"] > 0  # the stopped reader found seconds of telegrams waiting
    # Measured here: p99 0.013 ms, max 0.015 ms at load 5.7; at load 28-45 the spread stayed under
    # 0.04 ms. The max bound is the 5 ms; the p99 bound allows a far busier host 10x that.
    assert r["max_ms"] < 5.0
    assert r["p99_ms"] < 0.5
    # Undelivered: the stream's first 2 s (the clock map not yet spanning min_span_s: ~1200 scans)
    # and, on a machine this loaded, a few whose map had no support for 10 s (the fake writing
    # late all that while); never the bulk. A stop may also cost the link (the fake resets a
    # client whose socket stays full for 0.2 s); the driver restores it with the same device clock.
    assert r["unstamped"] is not None and r["unstamped"] < 3000
    assert r["link_drops"] <= 2


def test_device_time_at_inverts_the_stamps(fake):
    with SickLMS4000(*fake.address, timeout_s=2.0) as dev:
        with pytest.raises(DeviceStateError, match="not ready"):
            dev.device_time_at(time.time())
        dev.start()
        s = first_scan(dev)
        # through the same map: the device reading at a scan's stamp is its own stamp (to 2 us)
        d = (dev.device_time_at(s.scan_stamp_s) - s.time_since_startup_us) % (1 << 32)
        assert min(d, (1 << 32) - d) <= 2
        now = time.time()
        got = dev.device_time_at(now)
    # against the fake's own clock: within 3 ms (the fake writes telegrams 1.5 ms before their
    # transmission stamps, which a true map carries as 1.5 ms)
    expect = (fake.clock_start_us + round((now - fake.measured_s(0)) * 1e6)) % (1 << 32)
    d = (got - expect) % (1 << 32)
    assert min(d, (1 << 32) - d) < 3000
    assert dev.scans_unstamped > 0 and set(dev.unstamped_reasons) == {"clock_not_ready"}
    assert s.stamp_source == "kernel" and s.support_age_s < dev.max_support_age_s


def test_stalled_stream_is_a_lost_link_then_recovered(fake, monkeypatch):
    dev = SickLMS4000(*fake.address, timeout_s=0.5, stream_timeout_s=0.5, reconnect_timeout_s=120.0)
    # The state each scan is buffered in: a scan a consumer can take must never be one buffered
    # while the driver still says it is recovering. While recovering, each read comes 50 ms late
    # (a loaded host), so the subscription's reply and the first scans arrive in one read.
    buffered_in = []
    put = dev._buffer.put
    dev._buffer.put = lambda item: (buffered_in.append(dev.state), put(item))[1]
    recv = Transport.recv_stamped

    def late_recv(self, timeout_s, *args):
        if dev.state is ScannerState.RECOVERING:
            time.sleep(0.05)
        return recv(self, timeout_s, *args)

    monkeypatch.setattr(Transport, "recv_stamped", late_recv)
    with dev:
        dev.start()
        first_scan(dev)
        fake.stall(120.0)  # ended by command below, once the lost link has been seen
        t0 = time.monotonic()
        with pytest.raises(DriverConnectionError, match="being recovered|no scan for"):
            while True:  # drain what was buffered before the stall; then the wait must end in the error
                dev.next_scan(120.0)
        # told at the stream timeout (plus a loaded host's margin), not after the 120 s the call would wait
        assert time.monotonic() - t0 < 60.0
        assert dev.state is ScannerState.RECOVERING
        with pytest.raises(DriverConnectionError):
            dev.latest()
        with pytest.raises(DriverConnectionError, match="being recovered"):
            dev.poll(timeout_s=0.5)
        fake.stall(0.0)
        wait_until(lambda: dev.state is ScannerState.STREAMING, 30.0, "streaming again")
        s = dev.next_scan(10.0)
    assert dev.link_drops >= 1 and dev.reconnects >= 1
    assert s.scan.n_beams == 841
    assert ScannerState.RECOVERING not in buffered_in and len(buffered_in) > 0


def test_dead_scanner_is_a_lost_link_then_disconnected():
    f = FakeLMS4121R(port=0, control_port=None).start()
    dev = SickLMS4000(*f.address, timeout_s=0.5, connect_timeout_s=0.5, stream_timeout_s=0.5, reconnect_timeout_s=1.0)
    try:
        dev.connect()
        dev.start()
        first_scan(dev)
        dev.latest()
        f.stop()  # the device is gone: connection closed, nothing listens
        with pytest.raises(DriverConnectionError):
            while True:
                dev.next_scan(10.0)
        assert dev.state in (ScannerState.RECOVERING, ScannerState.DISCONNECTED)  # never "streaming" now
        wait_until(lambda: dev.state is ScannerState.DISCONNECTED, 30.0, "disconnected")
        with pytest.raises(DriverConnectionError, match="link is down"):
            dev.next_scan(0.1)
        with pytest.raises(DriverConnectionError, match="link is down"):
            dev.latest()
    finally:
        dev.close()
        f.stop()


def test_read_timed_arrivals_stamp_true_and_a_backlog_does_not_feed_the_map(fake):
    """The portable path (no kernel stamps): arrivals timed by reads, a read that leaves bytes
    waiting does not feed the map. The reader is held up by holding the clock lock it needs for
    every scan, so seconds of telegrams queue; the stamps stay within 3 ms of the fake's truth."""
    dev = SickLMS4000(*fake.address, timeout_s=2.0, kernel_stamps=False, buffer_size=4096)
    with dev:
        dev.start()
        scans = [first_scan(dev)]
        with dev._clock_lock:  # the reader blocks at its next scan; the socket fills behind it
            put0 = dev._buffer.put_total
            time.sleep(1.0)  # the stall itself, not a synchronisation
            assert dev._buffer.put_total == put0
        wait_until(lambda: dev.backlog_reads > 0 and dev._buffer.put_total > put0 + 1200, 30.0, "the backlog read")
        scans += dev.latest().scans
        fed, received = dev.clock.samples, dev.scans_received
    assert all(s.stamp_source == "read" for s in scans)
    # the ~600 scans read from a backlog did not feed the map (reads of ~75 scans each, bytes left)
    assert fed < received - 300, (fed, received)
    k = np.array([((s.time_since_startup_us - fake.clock_start_us) % (1 << 32)) / (1e6 / fake.rate_hz) for s in scans])
    assert np.all(np.abs(k - np.rint(k)) < 0.01)  # the fake's scan indices, exactly
    err = np.array([s.scan_stamp_s - fake.measured_s(int(round(i))) for s, i in zip(scans, k)])
    print(f"\nread-timed stamps - measured: p50 {np.median(np.abs(err)) * 1e3:.3f} ms, max {np.max(np.abs(err)) * 1e3:.3f} ms "
          f"over {err.size} scans, {dev.backlog_reads} reads behind")
    assert np.max(np.abs(err)) < 3e-3  # s; measured ~1.5 ms: the fake writes 1.5 ms before its transmission stamp
