"""Robot controller clocks mapped onto the host clock (drivers/clock.py on cellcal.timesync):
the mapped stamp is when the controller measured the pose, free of the network's delay."""

from __future__ import annotations

import socket
import time

import numpy as np

from drivers.abb import egm_pb2
from drivers.abb.egm import EgmReceiver
from drivers.clock import ControllerClock


def test_float_clock_with_drift_and_one_sided_delays_is_mapped_to_the_envelope():
    rng = np.random.default_rng(4)
    clock = ControllerClock()
    offset_s, drift = 1234.5, 40e-6  # host = controller * (1 + drift) + offset
    errors = []
    for k in range(2500):  # 10 s at 250 Hz
        ctrl = 100.0 + k * 0.004
        true_host = ctrl * (1 + drift) + offset_s
        delay = 0.0002 + rng.exponential(0.002)  # one-sided: a message is never early
        mapped = clock.update(ctrl, true_host + delay)
        if k > 1000:
            errors.append(mapped - (true_host + clock._wall_minus_mono))
    assert clock.ready
    # Within 0.5 ms of the measurement time, though the mean delay is 2.2 ms (receive time).
    assert np.max(np.abs(errors)) < 0.5e-3


def test_stamps_received_in_a_late_chunk_are_mapped_again_once_a_prompt_one_lowers_the_envelope():
    """A reader that starts late gets its first messages in one chunk: at that arrival they all
    look late. to_host maps them again with the envelope that later, prompt messages give (what
    the UR stream's warm-up relies on, drivers/ur/robot.py)."""
    clock = ControllerClock()
    first = [clock.update(10.0 + 0.002 * k, 500.0 + 0.020) for k in range(5)]  # all read at once
    assert np.allclose(np.diff(first), 0.0)  # s: each the chunk's arrival (the envelope so far)
    for k in range(5, 50):  # then read as they come, 0.3 ms after they were sent
        clock.update(10.0 + 0.002 * k, 500.0 + 0.002 * k + 0.0003)
    again = np.array([clock.to_host(10.0 + 0.002 * k) for k in range(5)]) - clock._wall_minus_mono
    assert np.allclose(again, 500.0 + 0.002 * np.arange(5) + 0.0003, atol=1e-9)  # s: the prompt envelope


def test_wrapping_millisecond_clock_is_unwrapped():
    clock = ControllerClock(wrap_ms_bits=32)
    host = 50.0
    stamps = []
    for k in range(2000):
        tm = (2**32 - 1000 + 4 * k) % 2**32  # wraps after 250 messages
        stamps.append(clock.update(tm, host + 0.004 * k + 0.0003))
    steps = np.diff(stamps)
    assert np.allclose(steps, 0.004, atol=1e-6)  # s: no jump of 49.7 days at the wrap


def test_egm_receiver_stamps_poses_with_the_mapped_controller_time():
    with EgmReceiver(0, "127.0.0.1") as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.time()
        start = time.monotonic()
        for k in range(300):
            m = egm_pb2.EgmRobot()
            m.header.seqno = k + 1
            # the controller's ms clock runs true, however late a loaded host sends (the 4 ms
            # sleep below only paces; it may take longer)
            m.header.tm = 7_000_000 + int((time.monotonic() - start) * 1000.0)
            m.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
            c = m.feedBack.cartesian
            c.pos.x, c.pos.y, c.pos.z = 1000.0 + k, 0.0, 500.0
            c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = 1.0, 0.0, 0.0, 0.0
            tx.sendto(m.SerializeToString(), ("127.0.0.1", rx.port))
            time.sleep(0.004)
        tx.close()
        deadline = time.monotonic() + 30  # s: a bound, not a wait
        while rx.received < 300 and time.monotonic() < deadline:
            time.sleep(0.01)
        poses = rx.buffer.take().scans
    assert len(poses) >= 250
    measured = np.array([p.measured_stamp_s for p in poses])
    host = np.array([p.host_stamp_s for p in poses])
    assert np.all(np.isfinite(measured)) and np.all(np.diff(measured) > 0)
    # Mapped onto the host clock: never after receipt (beyond 1 ms of rounding: ms stamps), and
    # within the sending time span.
    assert np.all(measured <= host + 1e-3)
    assert measured[0] >= t0 - 0.05 and measured[-1] <= host[-1] + 1e-3
