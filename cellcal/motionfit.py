"""When a planned MoveL started, measured from positions polled while it ran.

Where the controller streams no poses (an ABB without the EGM option) a sweep's poses come from
the planned motion (cellcal.trajectory.PlannedTrack), whose start times must be measured on the
host clock, never taken from when the command was sent (the controller starts a move when its
program gets to it). A position read over RWS is the arm's position at some instant between the
request's send and the reply's arrival, both read on the host clock: a poll k gives the distance
s_k along the segment's line and the bracket [a_k, b_k] that holds its instant.

In the cruise phase of the planned trapezoid (cellcal.trajectory.trapezoid, acceleration a,
speed v) the distance is s = v (t - start) - v^2 / (2 a), so each cruise poll bounds the start:
start in [a_k - d_k, b_k - d_k] with d_k = (s_k + v^2 / (2 a)) / v, each side widened by
position_tol_mm / v for the position's own error. The start lies in all of them, so in their
intersection [lo, hi]; the estimate is its middle, its sd (hi - lo) / sqrt(12) (the start equally
likely anywhere in it). The tightest brackets set the bounds, so the sd does not rest on the
reply's delay being symmetric. An empty intersection means the polls contradict the plan (a
speed other than v, a stop on the way): refused, as are too few polls in cruise.

Cruise is where the planned distance is at least ``guard_mm`` from either end (default
RAMP_GUARD ramps' length v^2 / (2 a) plus 1 mm): the acceleration is the plan's guess, and a
slower real ramp must not be read as cruise. With a start measured this way, PlannedTrack's
cruise poses do not depend on the acceleration; its ramps do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RAMP_GUARD", "StartFit", "cruise_guard_mm", "fit_segment_start"]

#: The cruise window starts this many planned ramp lengths (plus 1 mm) from either end.
RAMP_GUARD = 3.0


@dataclass(frozen=True)
class StartFit:
    """The measured start of one planned MoveL.

    start_s:      host time the move started, s (NaN where refused).
    sd_s:         its sd, s (NaN where refused).
    lo_s, hi_s:   the bounds every cruise poll allows, s (NaN where there were none).
    polls:        polls given; cruise_polls: those in the cruise window.
    reason:       "" where measured, else why not: "no_cruise" (the segment never cruises
                  outside its guard), "few_cruise_polls", "inconsistent" (the polls' bounds
                  do not meet), "off_line" (a cruise poll off the segment's line).
    """

    start_s: float
    sd_s: float
    lo_s: float
    hi_s: float
    polls: int
    cruise_polls: int
    reason: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason

    def to_json(self) -> dict:
        def num(v):
            return None if not math.isfinite(v) else float(v)

        return {"start_s": num(self.start_s), "start_sd_s": num(self.sd_s), "lo_s": num(self.lo_s),
                "hi_s": num(self.hi_s), "polls": self.polls, "cruise_polls": self.cruise_polls,
                "reason": self.reason}


def cruise_guard_mm(speed_mm_s: float, accel_mm_s2: float) -> float:
    """Distance from either end of a MoveL (mm) inside which it may still be accelerating or
    decelerating: RAMP_GUARD planned ramps (v^2 / (2 a), mm) plus 1 mm."""
    return RAMP_GUARD * speed_mm_s**2 / (2.0 * accel_mm_s2) + 1.0


def fit_segment_start(p_from_mm, p_to_mm, speed_mm_s: float, accel_mm_s2: float, xyz_mm, sent_s, received_s, *,
                      position_tol_mm: float = 0.01, off_line_mm: float = 1.0, min_cruise_polls: int = 5,
                      guard_mm: float | None = None) -> StartFit:
    """The start of the MoveL from p_from_mm to p_to_mm ((3,) base frame, mm) at speed_mm_s
    (mm/s) with the planned accel_mm_s2 (mm/s^2), from K polls: xyz_mm (K, 3) positions, mm,
    each read between sent_s[k] and received_s[k] (host s). See the module docstring;
    position_tol_mm: a position's own error (mm); off_line_mm: how far off the line a cruise
    poll may be (mm); guard_mm: the cruise window's distance from either end (mm; default
    cruise_guard_mm)."""
    p0 = np.asarray(p_from_mm, dtype=float).reshape(3)
    p1 = np.asarray(p_to_mm, dtype=float).reshape(3)
    x = np.asarray(xyz_mm, dtype=float).reshape(-1, 3)
    a = np.asarray(sent_s, dtype=float).reshape(-1)
    b = np.asarray(received_s, dtype=float).reshape(-1)
    if not (a.size == b.size == len(x)):
        raise ValueError(f"fit_segment_start: {len(x)} positions, {a.size} send and {b.size} arrival times")
    if np.any(b < a):
        raise ValueError("fit_segment_start: a reply arrived before its request was sent")
    v, acc = float(speed_mm_s), float(accel_mm_s2)
    length = float(np.linalg.norm(p1 - p0))
    nan = math.nan
    if guard_mm is None:
        guard_mm = cruise_guard_mm(v, acc)
    ramp_mm = v * v / (2.0 * acc)
    if length - 2.0 * max(guard_mm, ramp_mm) <= 0.0:
        return StartFit(nan, nan, nan, nan, len(x), 0, "no_cruise")
    u = (p1 - p0) / length
    s = (x - p0) @ u
    off = np.linalg.norm((x - p0) - s[:, None] * u, axis=1)
    cruise = (s >= guard_mm) & (s <= length - guard_mm)
    n = int(np.count_nonzero(cruise))
    if n and float(np.max(off[cruise])) > off_line_mm:
        return StartFit(nan, nan, nan, nan, len(x), n, "off_line")
    if n < min_cruise_polls:
        return StartFit(nan, nan, nan, nan, len(x), n, "few_cruise_polls")
    d = (s[cruise] + ramp_mm) / v
    slack = position_tol_mm / v
    lo = float(np.max(a[cruise] - d)) - slack
    hi = float(np.min(b[cruise] - d)) + slack
    if hi < lo:
        return StartFit(nan, nan, lo, hi, len(x), n, "inconsistent")
    return StartFit(0.5 * (lo + hi), (hi - lo) / math.sqrt(12.0), lo, hi, len(x), n)
