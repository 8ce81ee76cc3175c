"""The Scanner contract (drivers/base.py), one suite run against every implementation: the
in-process SimScanner and the SICK driver against the scanner fake (conftest.py).

What every scanner promises: its states go disconnected -> connected -> streaming -> connected
-> disconnected, and close is idempotent; streamed scans come in counter order, their gaps are
whole scans on the device clock, their stamps are in order and map back onto the device clock;
every scan the driver received is delivered or counted (dropped by the full buffer, or
unstamped); a stream that goes silent for longer than the driver's stream timeout is a lost
link (DriverConnectionError, not a timeout), and scans flow again when the device is back.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import ScannerState
from drivers.errors import DriverConnectionError, DriverError, DriverTimeout

from backends import WAIT_S, attempt
from waiting import wait_until

U16 = 1 << 16
U32 = 1 << 32
# s: the stream timeout the drivers get here, and a silence well beyond it
STREAM_TIMEOUT_S = 1.0
STALL_S = 3.0


@pytest.fixture
def scanner(scanner_backend):
    s = scanner_backend.open(stream_timeout_s=STREAM_TIMEOUT_S)
    s.connect()
    yield s
    s.close()


def _take(scanner, n: int) -> list:
    """``n`` streamed scans, oldest first."""
    return [scanner.next_scan(WAIT_S) for _ in range(n)]


def test_states_follow_connect_start_stop_close_and_close_is_idempotent(scanner_backend):
    s = scanner_backend.open()
    assert s.state == ScannerState.DISCONNECTED
    s.connect()
    try:
        assert s.state == ScannerState.CONNECTED
        info = s.info()
        assert info.firmware and info.identity and info.serial
        one = s.poll(WAIT_S)  # asked for, not streamed
        assert one.scan.ranges_mm.size > 0 and (one.scan.ranges_mm > 0).any()
        s.start()
        assert s.state == ScannerState.STREAMING
        assert s.next_scan(WAIT_S).scan.ranges_mm.size == one.scan.ranges_mm.size
        s.stop()
        assert s.state == ScannerState.CONNECTED
    finally:
        s.close()
    s.close()
    assert s.state == ScannerState.DISCONNECTED
    with pytest.raises(DriverError):
        s.start()


def test_streamed_scans_are_in_counter_order_with_whole_scan_gaps_and_true_stamps(scanner):
    scanner.start()
    scans = _take(scanner, 120)
    counters = np.array([s.scan_counter for s in scans])
    dc = (np.diff(counters) % U16)
    assert np.all(dc >= 1), dc  # no repeat, no reorder (u16, wrap-aware)
    dus = np.diff(np.array([s.time_since_startup_us for s in scans], dtype=np.int64)) % U32
    period_us = np.median(dus / dc)
    # a gap of k counters is k scans on the device clock: a missing scan, never a bad stamp (1 us rounding)
    assert np.all(np.abs(dus - dc * period_us) <= dc * 1.0 + 1.0), (dus, dc, period_us)
    stamps = np.array([s.scan_stamp_s for s in scans])
    assert np.all(np.diff(stamps) > 0)
    assert np.allclose(np.diff(stamps), dc * period_us * 1e-6, atol=3e-3)  # s: host stamps follow the device clock
    assert all(s.scan_stamp_s <= s.receive_stamp_s for s in scans)  # measured before it arrived
    # the driver's clock map takes a scan's stamp back to its device time (within its 3 ms error bound)
    back = np.array([scanner.device_time_at(s.scan_stamp_s) for s in scans[-10:]], dtype=np.int64)
    raw = np.array([s.time_since_startup_us for s in scans[-10:]], dtype=np.int64)
    assert np.all(np.abs((back - raw + U32 // 2) % U32 - U32 // 2) <= 3000), back - raw  # us


def test_every_scan_received_is_delivered_or_counted_as_dropped(scanner_backend):
    s = scanner_backend.open(buffer_size=8)
    s.connect()
    try:
        r0, u0 = s.scans_received, s.scans_unstamped
        s.start()
        # 8 times the buffer, stamped (a clock map is not ready for the first ones: counted unstamped)
        wait_until(lambda: (s.scans_received - r0) - (s.scans_unstamped - u0) >= 64, WAIT_S, "64 stamped scans")
        s.stop()
        delivered = dropped = 0
        while True:  # until no scan arrived during a take (one may follow the unsubscribe)
            r, u = s.scans_received, s.scans_unstamped
            batch = s.latest()
            delivered += len(batch.scans)
            dropped += batch.dropped
            if s.scans_received == r:
                break
        assert dropped > 0 and delivered <= 8  # the full buffer kept the newest
        assert r - r0 == delivered + dropped + (u - u0)
    finally:
        s.close()


def test_a_silent_stream_is_a_lost_link_and_scans_flow_again_when_the_device_is_back(scanner_backend, scanner):
    scanner.start()
    _take(scanner, 5)
    drops0 = scanner.link_drops
    scanner_backend.stall(STALL_S)

    def lost():
        try:
            scanner.next_scan(0.5)
        except DriverConnectionError:
            return True
        except DriverTimeout:  # "the link is fine, no scan yet": until the stream timeout
            return False
        return False  # a scan sent before the stall

    wait_until(lost, WAIT_S, "the silent stream reported as a lost link", poll_s=0.0)
    assert scanner.link_drops == drops0 + 1
    scan = wait_until(lambda: attempt(lambda: scanner.next_scan(0.5)), WAIT_S * 2, "scans again after the stall")
    assert scanner.state == ScannerState.STREAMING and scanner.reconnects >= 1
    later = _take(scanner, 5)
    assert all((b.scan_counter - a.scan_counter) % U16 >= 1 for a, b in zip([scan, *later], later))
