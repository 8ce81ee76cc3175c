"""A planned MoveL's start measured from bracketed position reads (cellcal/motionfit.py), and the
planned track's refusals that go with it (cellcal/trajectory.py PlannedTrack: ramp_mm, after_gap).

The reads are made here as RWS makes them: the position of the trapezoid (cellcal.trajectory's,
the ABB fake's time law) at an instant between a send and an arrival with random, asymmetric
delays, so nothing rests on the delay being symmetric."""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.motionfit import cruise_guard_mm, fit_segment_start
from cellcal.trajectory import PlannedSegment, PlannedTrack, trapezoid, trapezoid_distance

P0 = np.array([1350.0, 0.0, 600.0])
P1 = np.array([1650.0, 0.0, 600.0])
V, A = 80.0, 2000.0  # mm/s, mm/s^2


def _reads(rng, start_s: float, *, speed=V, accel=A, period_s=0.01, to=P1, position_sd_mm=0.0):
    """Reads every period_s from 0.1 s before the start to 0.1 s after the end: (xyz (K, 3) mm,
    sent (K,) s, received (K,) s), each read's instant a uniform 0.2-2 ms after its send and
    its reply 0.1-3 ms after that."""
    L = float(np.linalg.norm(to - P0))
    peak, dur = trapezoid(L, speed, accel)
    sent = np.arange(start_s - 0.1, start_s + float(dur) + 0.1, period_s)
    at = sent + rng.uniform(0.2e-3, 2e-3, sent.size)
    received = at + rng.uniform(0.1e-3, 3e-3, sent.size)
    s = trapezoid_distance(at - start_s, L, peak, accel, dur)
    xyz = P0 + np.outer(s, (to - P0) / L) + rng.normal(0.0, position_sd_mm, (sent.size, 3))
    return xyz, sent, received


def test_the_start_is_within_its_bounds_and_three_sd_of_the_truth_over_many_passes():
    rng = np.random.default_rng(1)
    errors, sds = [], []
    for _ in range(200):
        start = 100.0 + rng.uniform(0, 1)
        fit = fit_segment_start(P0, P1, V, A, *_reads(rng, start))
        assert fit.ok, fit
        assert fit.lo_s <= start <= fit.hi_s, fit
        errors.append(fit.start_s - start)
        sds.append(fit.sd_s)
    z = np.abs(errors) / np.array(sds)
    # the claim: within 3 sd (measured 0.38 sd at most: the middle of the bounds is better than
    # the uniform the sd assumes, whose edge is at 1.73 sd)
    assert np.max(z) < 3.0, np.max(z)
    assert np.median(sds) < 0.5e-3, np.median(sds)  # s; measured 0.16 ms: the tightest reads set it
    assert np.max(np.abs(errors)) < 0.2e-3, np.max(np.abs(errors))  # s; measured 0.064 ms


def test_position_noise_within_the_stated_tolerance_keeps_the_truth_inside():
    rng = np.random.default_rng(2)
    for _ in range(50):
        fit = fit_segment_start(P0, P1, V, A, *_reads(rng, 5.0, position_sd_mm=0.003), position_tol_mm=0.015)
        assert fit.ok and fit.lo_s <= 5.0 <= fit.hi_s, fit


@pytest.mark.parametrize("reads, kwargs, reason", [
    # the arm ran at half the planned speed (a speed override): the reads' bounds do not meet
    (dict(speed=40.0), {}, "inconsistent"),
    # too few reads in cruise
    (dict(period_s=1.5), {}, "few_cruise_polls"),
    # a MoveL too short to leave its guard
    (dict(to=P0 + [8.0, 0.0, 0.0]), {}, "no_cruise"),
])
def test_reads_that_cannot_tell_the_start_are_refused_with_the_reason(reads, kwargs, reason):
    rng = np.random.default_rng(3)
    to = reads.get("to", P1)
    fit = fit_segment_start(P0, to, V, A, *_reads(rng, 7.0, **reads), **kwargs)
    assert fit.reason == reason and not fit.ok and np.isnan(fit.start_s), fit
    assert fit.to_json()["start_s"] is None and fit.to_json()["reason"] == reason


def test_reads_off_the_planned_line_are_refused():
    rng = np.random.default_rng(4)
    xyz, sent, received = _reads(rng, 3.0)
    xyz = xyz + [0.0, 5.0, 0.0]  # 5 mm beside the line: the arm is not on this segment
    assert fit_segment_start(P0, P1, V, A, xyz, sent, received).reason == "off_line"
    with pytest.raises(ValueError, match="before its request"):
        fit_segment_start(P0, P1, V, A, xyz, received, sent)


def _segment(T0, T1, start, **kw):
    return PlannedSegment(T0, T1, start, V, A, **kw)


def _T(p):
    T = np.eye(4)
    T[:3, 3] = p
    return T


def test_a_planned_track_refuses_its_ramps_and_the_gap_before_a_segment_after_one():
    guard = cruise_guard_mm(V, A)
    L = float(np.linalg.norm(P1 - P0))
    _, dur = trapezoid(L, V, A)
    dur = float(dur)
    seg0 = _segment(_T(P0), _T(P1), 10.0, ramp_mm=guard)
    # a third pass after an unmeasured second: it starts back at P1 going to P0... after a gap
    seg2 = _segment(_T(P0), _T(P1), 10.0 + 3 * dur, ramp_mm=guard, after_gap=True)
    track = PlannedTrack([seg0, seg2])
    t = np.array([10.0 + 0.01, 10.0 + 0.5 * dur, 10.0 + dur - 0.01, 10.0 + 1.5 * dur, 10.0 + 3.5 * dur])
    poses = track.at(t)
    assert poses.reason.tolist() == ["ramp", "", "ramp", "gap", ""]
    x = poses.T_base_tool[1, :3, 3]
    assert np.allclose(x, P0 + [0.5 * L, 0, 0], atol=1e-9)
    # without ramp_mm and the gap flag the same plan is one that stands still between segments
    with pytest.raises(Exception, match="continuous"):
        PlannedTrack([_segment(_T(P0), _T(P1), 10.0), _segment(_T(P0), _T(P1), 10.0 + 3 * dur)])
    plain = PlannedTrack([_segment(_T(P0), _T(P1), 10.0), _segment(_T(P1), _T(P0), 10.0 + 3 * dur)])
    assert plain.at(t[[0, 3]]).reason.tolist() == ["", ""]


def test_a_planned_track_fans_refuse_the_scans_in_a_refused_ramp_or_gap():
    guard = cruise_guard_mm(V, A)
    L = float(np.linalg.norm(P1 - P0))
    dur = float(trapezoid(L, V, A)[1])
    track = PlannedTrack([_segment(_T(P0), _T(P1), 0.0, ramp_mm=guard),
                          _segment(_T(P0), _T(P1), 3 * dur, ramp_mm=guard, after_gap=True)])
    n = 11
    directions = np.stack([np.cos(np.linspace(0, 1, n)), np.sin(np.linspace(0, 1, n)), np.zeros(n)])
    t0 = np.array([0.005, 0.5 * dur, 1.5 * dur, 3.5 * dur, dur - 0.02])
    fans = track.apply_fans(t0, np.full(t0.size, 1e-4), np.full((t0.size, n), 1000.0), directions, np.zeros(3))
    assert fans.reason.tolist() == ["ramp", "", "gap", "", "ramp"]
    assert np.all(np.isnan(fans.points_mm[~fans.ok])) and np.all(np.isfinite(fans.points_mm[fans.ok]))
