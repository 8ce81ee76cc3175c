"""Map a device clock to host time (docs/DESIGN.md, "Conventions", Time).

A device such as the SICK LMS4000 stamps each scan with its own clock: microseconds since
power-on in a uint32 that wraps every 2**32 us = 71.6 min. The host sees each stamp only when
the telegram arrives, so every pair is

    host_s = device_s * (1 + drift) + offset + delay,      delay >= 0, random,

with a delay that is never negative but sometimes large (TCP bunching, a busy host). A least
squares fit through all pairs would carry the mean delay and its jitter; the *lower envelope*
of ``host_s - device_s`` carries only the smallest delay, which on a LAN is tens of
microseconds. :class:`ClockMap` keeps the minimum of ``host_s - device_s`` in consecutive bins
of device time (O(1) per update, so it keeps up with a 600 Hz stream), fits the straight line
that lies below the bin minima of the last ``window_bins`` bins and is highest at their mean
device time (the lower convex hull; the drift is its slope) and maps any device stamp through
that line.

A busy host must not be able to move the map. A delay that lasts (a reader that has fallen
behind and reads seconds-old bytes) would, once the bins of small delay have left the window,
be taken for offset, and a growing backlog for drift. Two bounds make that impossible. The drift
is bounded, ``|drift| <= max_drift_ppm`` (default 100 ppm: a quartz is good to tens of ppm over
temperature and age, and both the device's and the host's count; a slewing NTP may add tens
more on the host's clock): the hull's slope is clamped to it. And the offset may come down
freely (a smaller delay is evidence) but may rise no faster than the drift bound allows: every
sample ever taken since the last reset (``x_i``, ``y_i = host_i - device_i``) proves that the
true line lies at or below ``y_i + max_drift * |x - x_i|``, so the map's line is never above the
lowest of these cones (kept in O(1) as the sample with the smallest ``y_i - max_drift * x_i``).
How long ago a sample last touched the line (within ``support_s``), :meth:`ClockMap.support_age_s`,
says how old the evidence is: a map stamp extrapolated over a device time ``a`` from its last
support can be off by at most ``2 * max_drift * a`` more than the delay of that support.

Pure: no clocks are read here; the host stamps come in as arguments (use a monotonic clock,
since a wall clock stepped by NTP would look like a device clock jump).
"""

from __future__ import annotations

import math
from collections import deque

from cellcal.errors import CalibrationError

__all__ = ["ClockMap", "unwrap_counter"]


def _envelope_line(xs: list[float], ys: list[float]) -> tuple[float, float, float]:
    """The line below every point (xs ascending) that is highest at the mean of xs, as
    (x_ref, y at x_ref, slope).

    This is the linear programme "minimise the summed gaps y_i - line(x_i) subject to every gap
    >= 0" of the clock-skew literature (Moon, Skelly, Towsley 1999). Its solution is the edge of
    the lower convex hull that spans the mean x, so bins whose smallest delay was still large
    (a busy host for a whole bin) lie above the hull and do not pull the line, as they would a
    least-squares fit.
    """
    hull: list[tuple[float, float]] = []
    for p in zip(xs, ys):
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            # drop the middle point unless it makes a strict left (convex-from-below) turn
            if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) <= 0:
                hull.pop()
            else:
                break
        hull.append(p)
    mx = sum(xs) / len(xs)
    for (x1, y1), (x2, y2) in zip(hull, hull[1:]):
        if x2 >= mx:
            slope = (y2 - y1) / (x2 - x1)
            return x1, y1, slope
    x1, y1 = hull[-1]
    return x1, y1, 0.0


def unwrap_counter(prev_unwrapped: int, raw: int, bits: int = 32) -> int:
    """The unwrapped value of ``raw`` (a ``bits``-wide counter reading) nearest ``prev_unwrapped``.

    A modular step of less than half the range forward counts as forward, a larger one as a
    small step back, so jitter or a reordered sample never adds a whole wrap.
    """
    m = 1 << bits
    d = (int(raw) - int(prev_unwrapped)) % m
    if d >= m >> 1:
        d -= m
    return int(prev_unwrapped) + d


class ClockMap:
    """Online estimate of offset and drift between a wrapping device clock and host time.

    ``bin_s``: width of a bin of device time, s (one envelope point per bin; a bin needs at least
    one sample with a small delay, so make it several sample periods long). ``window_bins``: how
    many of the latest bins the line is fitted through (the estimate follows drift that changes
    slower than ``bin_s * window_bins``). ``bits``: width of the device counter (32 for the
    SICK microsecond clocks). ``min_span_s``: device time the bins must span before a drift is
    fitted; until then the drift is taken as 0 and the offset is the smallest residual seen.
    ``reset_s``: a device stamp more than this far behind the latest one (reboot), or a sample
    more than this far *below* the fitted line (a negative delay: the device clock jumped ahead)
    means the device clock was reset: the estimator starts again from that sample.
    ``max_drift_ppm``: the largest drift believed possible, ppm (module docstring): the slope of
    the line is clamped to it and the line never rises above the cones of the samples.
    ``support_s``: a sample within this much of the line (s) supports it (:meth:`support_age_s`).

    Device stamps are unwrapped relative to the first sample's raw value: ``device_s`` below means
    (that raw value + the counted wraps and steps) * 1e-6.
    """

    def __init__(self, bin_s: float = 0.5, window_bins: int = 60, bits: int = 32,
                 min_span_s: float = 2.0, reset_s: float = 1.0, max_drift_ppm: float = 100.0,
                 support_s: float = 1e-3):
        if not (math.isfinite(bin_s) and bin_s > 0):
            raise CalibrationError(f"ClockMap: bin_s {bin_s} must be a positive number of seconds")
        if int(window_bins) != window_bins or window_bins < 2:
            raise CalibrationError(f"ClockMap: window_bins {window_bins} must be an integer >= 2")
        if int(bits) != bits or not 8 <= bits <= 64:
            raise CalibrationError(f"ClockMap: bits {bits} must be an integer in [8, 64]")
        if not (math.isfinite(min_span_s) and min_span_s >= 0):
            raise CalibrationError(f"ClockMap: min_span_s {min_span_s} must be >= 0")
        if not (reset_s > 0):
            raise CalibrationError(f"ClockMap: reset_s {reset_s} must be > 0")
        if not (math.isfinite(max_drift_ppm) and 0 < max_drift_ppm < 1e5):
            raise CalibrationError(f"ClockMap: max_drift_ppm {max_drift_ppm} must be in (0, 1e5)")
        if not (math.isfinite(support_s) and support_s > 0):
            raise CalibrationError(f"ClockMap: support_s {support_s} must be a positive number of seconds")
        self.bin_s = float(bin_s)
        self.window_bins = int(window_bins)
        self.bits = int(bits)
        self.min_span_s = float(min_span_s)
        self.reset_s = float(reset_s)
        self.max_drift_ppm = float(max_drift_ppm)
        self._d = self.max_drift_ppm * 1e-6
        self.support_s = float(support_s)
        self.resets = 0
        self._clear()

    def _clear(self) -> None:
        self._origin_us: int | None = None  # raw value of the first sample (device time 0 of the fit)
        self._last_us = 0  # unwrapped device stamp of the latest sample
        self._n = 0
        # Each bin: [bin index, min residual host_s - device_s, device_s at that minimum].
        self._bins: deque[list] = deque(maxlen=self.window_bins)
        self._fit: tuple[float, float, float] | None = None  # (x_ref_s, y at x_ref, slope)
        self._cone: tuple[float, float] | None = None  # (x, y) of the sample with the least y - max_drift * x
        self._support_x: float | None = None  # device time of the latest sample within support_s of the line

    # ------------------------------------------------------------------ updates

    def update(self, device_us: int, host_s: float) -> None:
        """Add one pair: the device stamp ``device_us`` (raw counter reading, us) of a message the
        host received at ``host_s`` (host seconds, monotonic)."""
        host_s = float(host_s)
        if not math.isfinite(host_s):
            raise CalibrationError(f"clock sample {self._n}: host_s {host_s} is not finite")
        raw = int(device_us)
        if not 0 <= raw < (1 << self.bits):
            raise CalibrationError(f"clock sample {self._n}: device_us {raw} is not a {self.bits}-bit counter value")
        if self._origin_us is None:
            self._origin_us = raw
            self._last_us = raw
        else:
            u = unwrap_counter(self._last_us, raw, self.bits)
            x = (u - self._origin_us) * 1e-6
            jumped_back = u < self._last_us - self.reset_s * 1e6
            if jumped_back or host_s - x < self._line(x) - self.reset_s:
                self.resets += 1
                self._clear()
                self._origin_us = raw
                self._last_us = raw
            else:
                self._last_us = max(self._last_us, u)
                self._add(x, host_s - x)
                return
        self._add(0.0, host_s)

    def _add(self, x: float, y: float) -> None:
        self._n += 1
        cone = self._cone
        if cone is None or y - self._d * x < cone[1] - self._d * cone[0]:
            self._cone = (x, y)
        self._add_to_bin(x, y)
        if y - self._line(x) <= self.support_s:
            self._support_x = x if self._support_x is None else max(self._support_x, x)

    def _add_to_bin(self, x: float, y: float) -> None:
        k = math.floor(x / self.bin_s)
        bins = self._bins
        for b in reversed(bins):
            if b[0] == k:
                if y < b[1]:
                    b[1], b[2] = y, x
                    self._fit = None
                return
            if b[0] < k:
                break
        if bins and k < bins[0][0]:
            return  # older than the window: no longer part of the estimate
        bins.append([k, y, x])
        if len(bins) > 1 and bins[-2][0] > k:
            # A reordered sample opened an older bin: keep the bins sorted by index.
            ordered = sorted(bins, key=lambda b: b[0])
            bins.clear()
            bins.extend(ordered)
        self._fit = None

    # ------------------------------------------------------------------ the fit

    def _line(self, x: float) -> float:
        """Lower envelope of host_s - device_s at device time x (s since the origin), never above
        the drift-bounded cone of the best sample."""
        x_ref, y_ref, slope = self._get_fit()
        xc, yc = self._cone
        return min(y_ref + slope * (x - x_ref), yc + self._d * abs(x - xc))

    def _get_fit(self) -> tuple[float, float, float]:
        if self._fit is None:
            self._fit = self._compute_fit()
        return self._fit

    def _compute_fit(self) -> tuple[float, float, float]:
        if not self._bins:
            raise CalibrationError("ClockMap: no samples yet, cannot map device time to host time")
        xs = [b[2] for b in self._bins]
        ys = [b[1] for b in self._bins]
        if len(xs) < 2 or xs[-1] - xs[0] < self.min_span_s:
            i = min(range(len(ys)), key=ys.__getitem__)
            return xs[i], ys[i], 0.0
        x_ref, y_ref, slope = _envelope_line(xs, ys)
        if abs(slope) <= self._d:
            return x_ref, y_ref, slope
        # The hull is steeper than any clock drifts (a backlog growing or draining): the highest
        # line below every bin minimum with the bounded slope solves the same programme.
        slope = math.copysign(self._d, slope)
        return 0.0, min(y - slope * x for x, y in zip(xs, ys)), slope

    # ------------------------------------------------------------------ queries

    @property
    def samples(self) -> int:
        """Pairs taken since the start (or the last reset)."""
        return self._n

    @property
    def ready(self) -> bool:
        """True once the drift is fitted (the bins span ``min_span_s`` of device time)."""
        return len(self._bins) >= 2 and self._bins[-1][2] - self._bins[0][2] >= self.min_span_s

    def to_host(self, device_us: int) -> float:
        """Host time (s, the clock of the ``host_s`` arguments) at device stamp ``device_us`` (raw
        counter reading, us; unwrapped to the value nearest the latest sample)."""
        if self._origin_us is None:
            raise CalibrationError("ClockMap: no samples yet, cannot map device time to host time")
        u = unwrap_counter(self._last_us, int(device_us), self.bits)
        x = (u - self._origin_us) * 1e-6
        return x + self._line(x)

    def to_device(self, host_s: float) -> int:
        """The raw device counter reading (us, ``bits`` wide) at host time ``host_s`` (the clock of
        the ``host_s`` arguments): the inverse of :meth:`to_host`."""
        if self._origin_us is None:
            raise CalibrationError("ClockMap: no samples yet, cannot map host time to device time")
        host_s = float(host_s)
        if not math.isfinite(host_s):
            raise CalibrationError(f"ClockMap.to_device: host_s {host_s} is not finite")
        x = (self._last_us - self._origin_us) * 1e-6
        for _ in range(4):  # x + line(x) = host_s; the line's slope is <= max_drift, so this contracts at once
            x = host_s - self._line(x)
        return (self._origin_us + round(x * 1e6)) % (1 << self.bits)

    def support_age_s(self, device_us: int) -> float:
        """Device time (s) between stamp ``device_us`` (raw, unwrapped nearest the latest sample)
        and the latest sample that lay within ``support_s`` of the line; inf if none did."""
        if self._origin_us is None or self._support_x is None:
            return math.inf
        u = unwrap_counter(self._last_us, int(device_us), self.bits)
        return abs((u - self._origin_us) * 1e-6 - self._support_x)

    @property
    def offset_s(self) -> float:
        """host_s - device_s at the latest sample, s (device_s unwrapped from the first raw value)."""
        if self._origin_us is None:
            raise CalibrationError("ClockMap: no samples yet, no offset")
        x = (self._last_us - self._origin_us) * 1e-6
        return self._line(x) - self._origin_us * 1e-6

    @property
    def drift_ppm(self) -> float:
        """How much faster host time runs than device time, ppm: d host_s / d device_s = 1 + drift_ppm * 1e-6
        (0 until :attr:`ready`)."""
        if self._origin_us is None:
            return 0.0
        return self._get_fit()[2] * 1e6
