"""ClockMap against synthetic clocks: drift, positive random delays, bursts, counter wraps."""

import math

import numpy as np
import pytest

from cellcal.errors import CalibrationError
from cellcal.timesync import ClockMap, unwrap_counter

WRAP = 1 << 32


def synthetic(rng, *, seconds=20.0, rate_hz=600.0, drift_ppm=50.0, start_us=0, offset_s=1000.0,
              delay_s=0.5e-3, burst_every=0):
    """(device_us raw u32 (n,), host receive s (n,), true host s at each stamp (n,)).

    The device counts ``1 + drift`` slower than the host: host = offset + device_s * (1 + drift).
    Delays: 50 us floor + exponential(delay_s); every ``burst_every``-th sample a 30 ms stall.
    """
    n = int(seconds * rate_hz)
    dev_true_us = start_us + np.arange(n) * (1e6 / rate_hz) + rng.normal(0, 200, n)  # +-200 us tick jitter
    dev_us = np.rint(dev_true_us).astype(np.int64)
    host_true = offset_s + (dev_us - start_us) * 1e-6 * (1 + drift_ppm * 1e-6)
    delay = 50e-6 + rng.exponential(delay_s, n)
    if burst_every:
        delay[::burst_every] += 30e-3
    return dev_us % WRAP, host_true + delay, host_true


def feed(cm, dev, host):
    for d, h in zip(dev.tolist(), host.tolist()):
        cm.update(d, h)


def test_unwrap_counter_forward_back_and_wrap():
    assert unwrap_counter(WRAP - 10, 5) == WRAP + 5  # forward across the wrap
    assert unwrap_counter(100, 90) == 90  # small step back stays back
    assert unwrap_counter(WRAP + 5, WRAP - 10) == WRAP - 10  # back across the wrap
    assert unwrap_counter(65530, 4, bits=16) == 65540


@pytest.mark.parametrize("drift_ppm", [50.0, -50.0])
def test_drift_and_mapping_with_random_delays(drift_ppm):
    rng = np.random.default_rng(1)
    dev, host, truth = synthetic(rng, drift_ppm=drift_ppm, burst_every=97)
    cm = ClockMap()
    feed(cm, dev, host)
    assert cm.ready
    # drift within 3 ppm of the truth (window 20 s, envelope noise ~ tens of us)
    assert abs(cm.drift_ppm - drift_ppm) < 3.0, cm.drift_ppm
    err = np.array([cm.to_host(d) for d in dev[-600:].tolist()]) - truth[-600:]
    # mapped stamps within 0.2 ms of the true host time (mean delay is 0.55 ms, bursts 30 ms)
    assert np.max(np.abs(err)) < 0.2e-3, np.max(np.abs(err))
    # the mapping is far better than the raw receive stamps
    assert np.mean(np.abs(err)) < 0.5 * np.mean(host[-600:] - truth[-600:])


def test_whole_bins_of_late_samples_do_not_move_the_map():
    """A host busy for whole bins (every sample in them late by >= 4 ms) must not tilt or lift the
    envelope: those bin minima lie above the lower hull. A least-squares line through the bin
    minima would be pulled up by ~0.7 ms and tilted by ~100 ppm here."""
    rng = np.random.default_rng(7)
    dev, host, truth = synthetic(rng, seconds=12.0, drift_ppm=20.0, delay_s=0.1e-3)
    dev_s = (dev.astype(np.int64) - int(dev[0])) * 1e-6
    busy = (dev_s >= 9.0) & (dev_s < 11.0)  # device seconds 9..11: 4 bins of 0.5 s
    host = host + np.where(busy, 4e-3 + rng.exponential(1e-3, host.size), 0.0)
    cm = ClockMap()
    stamps = []
    for d, h in zip(dev.tolist(), host.tolist()):
        cm.update(d, h)
        stamps.append(cm.to_host(d))
    stamps = np.array(stamps)
    assert abs(cm.drift_ppm - 20.0) < 5.0, cm.drift_ppm  # ppm
    late = dev_s > 3.0
    err = stamps[late] - truth[late]
    # every mapped stamp after the first 3 s within 0.2 ms of the truth, busy bins included
    assert np.max(np.abs(err)) < 0.2e-3, np.max(np.abs(err))
    # and the stamps step by the sample period: no jump of the map when busy bins come and go
    step_err = np.abs(np.diff(stamps[late]) - np.diff(truth[late]))
    assert np.max(step_err) < 0.2e-3, np.max(step_err)


def test_offset_is_host_minus_device_at_latest_sample():
    rng = np.random.default_rng(2)
    dev, host, truth = synthetic(rng, seconds=6.0, start_us=123_456_789)
    cm = ClockMap()
    feed(cm, dev, host)
    expected = truth[-1] - dev[-1] * 1e-6
    assert abs(cm.offset_s - expected) < 0.2e-3  # s


def test_counter_wrap_inside_the_stream():
    rng = np.random.default_rng(3)
    start = WRAP - 5_000_000  # the u32 counter wraps 5 s into the 20 s stream
    dev, host, truth = synthetic(rng, start_us=start, drift_ppm=50.0)
    assert np.any(np.diff(dev) < 0), "the synthetic stream must contain a wrap"
    cm = ClockMap()
    feed(cm, dev, host)
    assert cm.resets == 0
    assert abs(cm.drift_ppm - 50.0) < 3.0  # ppm
    i = np.arange(len(dev) - 600, len(dev))
    err = np.array([cm.to_host(d) for d in dev[i].tolist()]) - truth[i]
    assert np.max(np.abs(err)) < 0.2e-3  # s, after the wrap


def test_before_ready_uses_the_smallest_residual():
    cm = ClockMap(min_span_s=2.0)
    cm.update(1_000_000, 50.010)  # 10 ms delay
    cm.update(1_001_000, 50.002)  # 1 ms delay: the envelope
    assert not cm.ready
    assert cm.drift_ppm == 0.0
    # host = device + 49.001 at the best sample, so device 1 002 000 us maps to 50.003 s
    assert cm.to_host(1_002_000) == pytest.approx(50.003, abs=1e-9)


def test_device_clock_jump_restarts_the_estimate():
    rng = np.random.default_rng(4)
    dev, host, _ = synthetic(rng, seconds=4.0)
    cm = ClockMap()
    feed(cm, dev, host)
    # device rebooted: its clock restarts near 0 while host time goes on (a 'negative delay')
    cm.update(1000, host[-1] + 0.01)
    cm.update(2667, host[-1] + 0.01 + 1667e-6)
    assert cm.resets == 1
    assert cm.samples == 2
    assert cm.to_host(2667) == pytest.approx(host[-1] + 0.01 + 1667e-6, abs=1e-6)


def test_bad_input_raises_naming_the_sample():
    cm = ClockMap()
    with pytest.raises(CalibrationError, match="sample 0: host_s nan"):
        cm.update(0, math.nan)
    with pytest.raises(CalibrationError, match="32-bit"):
        cm.update(WRAP, 1.0)
    with pytest.raises(CalibrationError, match="no samples"):
        cm.to_host(0)
    with pytest.raises(CalibrationError, match="window_bins"):
        ClockMap(window_bins=1)


def test_forward_clock_jump_restarts_the_estimate():
    rng = np.random.default_rng(5)
    dev, host, _ = synthetic(rng, seconds=4.0)
    cm = ClockMap(reset_s=1.0)
    feed(cm, dev, host)
    # the device clock leaps 10 s ahead while host time moves 2 ms: a delay of -10 s is impossible
    jumped = (int(dev[-1]) + 10_000_000) % WRAP
    cm.update(jumped, host[-1] + 0.002)
    assert cm.resets == 1 and cm.samples == 1
    assert cm.to_host(jumped) == pytest.approx(host[-1] + 0.002, abs=1e-9)
    # a large but possible delay (a 0.9 s stall) does not reset
    cm2 = ClockMap(reset_s=1.0)
    feed(cm2, dev, host)
    cm2.update(int(dev[-1]) + 1667, host[-1] + 0.9)
    assert cm2.resets == 0


# ---------------------------------------------------------------------- a busy host cannot move the map

D = 100e-6  # ClockMap's default drift bound, 100 ppm


def _stamps(cm, dev, host):
    out = []
    for d, h in zip(dev.tolist(), host.tolist()):
        cm.update(d, h)
        out.append(cm.to_host(d))
    return np.array(out)


def test_sustained_delay_cannot_become_offset():
    """10 s of normal delays, then 50 s (longer than the 30 s window) in which every sample is
    0.5 s late, as from a reader that has fallen behind for good. A map that let the window's
    good bins expire would take the 0.5 s as offset; this one may rise only at the drift bound."""
    rng = np.random.default_rng(11)
    dev, host, truth = synthetic(rng, seconds=60.0, drift_ppm=20.0)
    dev_s = np.arange(dev.size) / 600.0
    late = dev_s >= 10.0
    host = host + np.where(late, 0.5 + rng.exponential(2e-3, dev.size), 0.0)
    cm = ClockMap()
    err = _stamps(cm, dev, host) - truth
    assert cm.resets == 0
    assert np.max(np.abs(err[~late][dev_s[~late] > 3.0])) < 0.2e-3  # s: right while delays are normal
    # while late: never more than the drift bound lets it rise since the last good sample (+0.2 ms)
    assert np.all(err[late] < D * (dev_s[late] - 10.0) + 0.2e-3), np.max(err[late] - D * (dev_s[late] - 10.0))
    assert np.max(err) < 5.2e-3  # s, after 50 s (taken as offset, the delay would give 0.5 s)
    # and the map knows its evidence is old: no sample has touched the line for ~50 s
    assert cm.support_age_s(int(dev[-1])) > 49.0
    assert abs(cm.drift_ppm) <= 100.0


def test_growing_backlog_cannot_become_drift():
    """A reader falling further behind (delay growing 50 ms per s for 20 s) looks like a 5 % drift
    to the hull; the slope is clamped to the 100 ppm bound."""
    rng = np.random.default_rng(12)
    dev, host, truth = synthetic(rng, seconds=30.0, drift_ppm=-30.0)
    dev_s = np.arange(dev.size) / 600.0
    host = host + np.clip(dev_s - 10.0, 0.0, None) * 0.05
    cm = ClockMap()
    err = _stamps(cm, dev, host) - truth
    assert -100.0 <= cm.drift_ppm <= 100.0
    grow = dev_s >= 10.0
    assert np.all(err[grow] < 2 * D * (dev_s[grow] - 10.0) + 0.2e-3)  # s: never more than the bound allows
    assert np.max(err) < 4.2e-3  # s; an unbounded map followed the backlog (1 s at the end)


def test_a_smaller_delay_brings_the_map_down_at_once():
    """Connected during a backlog (every sample 50 ms late for 5 s), then the reader catches up:
    the first sample with a small delay lowers the map to it (a smaller delay is evidence)."""
    rng = np.random.default_rng(13)
    dev, host, truth = synthetic(rng, seconds=8.0)
    dev_s = np.arange(dev.size) / 600.0
    backlog = dev_s < 5.0
    host = host + np.where(backlog, 0.05, 0.0)
    cm = ClockMap()
    err = _stamps(cm, dev, host) - truth
    assert np.min(err[backlog]) > 0.045  # s: nothing could tell the backlog from offset
    i = int(np.argmax(~backlog))
    delay_i = host[i] - truth[i]
    assert err[i] <= delay_i + 1e-6  # at once: its own delay at most
    assert np.max(np.abs(err[i + 300:])) < 1e-3  # s: half a second later, within the normal delays
    assert cm.resets == 0


def test_to_device_inverts_to_host_across_the_wrap():
    rng = np.random.default_rng(14)
    dev, host, _ = synthetic(rng, seconds=10.0, start_us=WRAP - 5_000_000, drift_ppm=40.0)
    cm = ClockMap()
    feed(cm, dev, host)
    for d in (int(dev[-1]), int(dev[-3000]), (int(dev[-1]) + 200_000) % WRAP):
        back = cm.to_device(cm.to_host(d))
        assert min((back - d) % WRAP, (d - back) % WRAP) <= 1  # us
    assert cm.support_age_s(int(dev[-1])) < 0.1  # s: normal delays keep touching the line
    with pytest.raises(CalibrationError, match="no samples"):
        ClockMap().to_device(1.0)


def test_drift_bound_is_checked():
    with pytest.raises(CalibrationError, match="max_drift_ppm"):
        ClockMap(max_drift_ppm=0.0)
    assert math.isinf(ClockMap().support_age_s(0))
