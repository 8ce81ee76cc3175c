"""cellcal.timeoffset: the clock offset told from a sweep's own points.

Simulated sweeps (cellcal.simsweep) with a hidden scanner clock offset and 50 us of stamp
jitter; tolerances are about 3x the errors measured over seeds (benchmarks/bench_time_offset.py
prints them), stated in ms."""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.errors import CalibrationError
from cellcal.simsweep import simulate_sweep
from cellcal.sweep import Sweep
from cellcal.timeoffset import OffsetEstimate, _rival_basin, estimate_time_offset


def _sim(seed: int, **kw):
    kw.setdefault("target", "nozzle")
    kw.setdefault("speed_mm_s", 250.0)
    return simulate_sweep(np.random.default_rng(seed), **kw)


@pytest.fixture(scope="module")
def nozzle_8ms():
    return _sim(11, time_offset_s=0.008)


@pytest.fixture(scope="module")
def nozzle_estimate(nozzle_8ms):
    return estimate_time_offset(nozzle_8ms.sweep(), nozzle_8ms.truth["T_tool_lidar"])


def test_recovers_the_offset_of_a_nozzle_sweep_forward_and_back(nozzle_estimate):
    est = nozzle_estimate
    assert est.source == "auto"
    assert est.directions == 2
    # Measured |errors| over 20 seeds are within 0.084 ms at 250 mm/s (issue 12 asks 0.5 ms).
    assert abs(est.offset_s - 0.008) < 0.2e-3
    # The sd: the jackknife's (about 0.02 ms) with the 0.05 ms floor in quadrature.
    assert est.sd_s is not None and 0.05e-3 <= est.sd_s < 0.1e-3
    assert est.points >= 500
    j = est.to_json()
    assert j["time_offset_source"] == "auto" and j["time_offset_ms"] == pytest.approx(est.offset_s * 1e3, abs=1e-6)
    assert j["time_offset_sd_ms"] == pytest.approx(est.sd_s * 1e3, abs=1e-6)
    assert "ms" in j["time_offset_note"]


@pytest.fixture(scope="module")
def corner_estimates():
    """(true offset s, estimate) of corner sweeps forward and back at 250 mm/s, seeds 1 and 2."""
    out = []
    for seed, offset in ((1, -0.005), (2, 0.006)):
        sim = _sim(seed, target="inner-corner", time_offset_s=offset)
        out.append((offset, estimate_time_offset(sim.sweep(), sim.truth["T_tool_lidar"])))
    return out


def test_recovers_a_negative_offset_on_the_corner(corner_estimates):
    # The corner's slanted faces; seed 1 has the scanner's clock 5 ms ahead of the poses'.
    offset, est = corner_estimates[0]
    assert offset < 0
    assert est.source == "auto" and est.directions == 2
    assert abs(est.offset_s - offset) < 0.15e-3  # ms: measured |error| <= 0.055 ms over 8 seeds


def test_the_sd_covers_the_error_over_seeds(corner_estimates, nozzle_estimate):
    # |error| <= 2 sd held for 8 of 8 corner seeds at 250 mm/s and for every nozzle seed with the
    # floor (benchmarks/bench_time_offset.py has the larger runs); here three sweeps, each must
    # hold, and the sd must stay useful (below 0.1 ms).
    for offset, est in [*corner_estimates, (0.008, nozzle_estimate)]:
        assert est.source == "auto"
        assert abs(est.offset_s - offset) <= 2.0 * est.sd_s, est
        assert est.sd_s < 0.1e-3


def test_one_direction_only_is_unresolved_and_uses_the_fallback():
    sim = _sim(3, passes=1, time_offset_s=0.006)
    est = estimate_time_offset(sim.sweep(), sim.truth["T_tool_lidar"], fallback_s=0.002)
    assert est.source == "auto-unresolved"
    assert est.offset_s == 0.002 and est.sd_s is None
    assert est.directions == 1
    assert "one direction only" in est.message and "using 2 ms" in est.message
    assert est.to_json()["time_offset_sd_ms"] is None


def test_bad_input_is_refused_naming_what(nozzle_8ms):
    sim = nozzle_8ms
    sweep = sim.sweep()
    X = np.array(sim.truth["T_tool_lidar"])
    bent = X.copy()
    bent[0, 0] = 1.1
    with pytest.raises(CalibrationError, match="T_tool_lidar"):
        estimate_time_offset(sweep, bent)
    with pytest.raises(CalibrationError, match="T_tool_lidar"):
        estimate_time_offset(sweep, np.eye(3))
    empty = Sweep(sweep.meta, (), sweep.pose_stamps_s, sweep.T_base_tool)
    with pytest.raises(CalibrationError, match="no scans"):
        estimate_time_offset(empty, X)
    with pytest.raises(CalibrationError, match="search_s"):
        estimate_time_offset(sweep, X, search_s=0.0)
    with pytest.raises(CalibrationError, match="fallback_s"):
        estimate_time_offset(sweep, X, fallback_s=float("nan"))


def test_a_given_offset_says_so():
    est = OffsetEstimate.given(-0.0035)
    assert est.to_json() == {"time_offset_ms": -3.5, "time_offset_sd_ms": None, "time_offset_source": "given",
                             "time_offset_note": "time offset -3.5 ms as given"}
    with pytest.raises(CalibrationError, match="not finite"):
        OffsetEstimate.given(float("inf"))


def _bursty(sweep: Sweep, rng: np.random.Generator) -> Sweep:
    """``sweep`` with its scans kept in bursts, as a loaded recorder delivers them: runs of 20-60
    scans kept, 30-90 dropped (about 40 % kept)."""
    n = len(sweep.scans)
    keep = np.zeros(n, dtype=bool)
    i = 0
    while i < n:
        k = int(rng.integers(20, 60))
        keep[i:i + k] = True
        i += k + int(rng.integers(30, 90))
    return Sweep(sweep.meta, tuple(s for s, k in zip(sweep.scans, keep, strict=True) if k), sweep.pose_stamps_s,
                 sweep.T_base_tool)


def test_a_sweep_thinned_in_bursts_is_right_or_unresolved_never_confidently_wrong():
    # The paper's 80 mm/s, two passes, 6 ms, scans kept in bursts: nearest neighbours across a
    # gap gave 1.9 ms (sd 0.4 ms) here, 11 sd off. Over 4 simulated seeds x burst patterns the
    # errors measured are within 0.16 ms but one (1.35 ms, 2.3 sd) with the 80 mm jackknife cubes.
    sim = _sim(1, speed_mm_s=80.0, time_offset_s=0.006)
    est = estimate_time_offset(_bursty(sim.sweep(), np.random.default_rng(2)), sim.truth["T_tool_lidar"])
    assert est.source == "auto", est.message
    err = abs(est.offset_s - 0.006)
    assert err < 0.2e-3, est.message  # ms: measured 0.02 ms
    assert err <= 3.0 * est.sd_s, est.message


@pytest.mark.parametrize("rate_hz", [200.0, 100.0])
def test_a_low_rate_sweep_is_right_or_says_it_cannot_tell(rate_hz):
    # 250 mm/s at 200 Hz: the scans 1.25 mm apart (the estimate was -0.06 ms, sd 0.1 ms, for a
    # true 6 ms). At 100 Hz (2.5 mm apart) too few points have the other pass's points on both
    # sides along the motion: unresolved, saying so.
    sim = _sim(4, time_offset_s=0.006, rate_hz=rate_hz, sweep_mm=200.0)
    est = estimate_time_offset(sim.sweep(), sim.truth["T_tool_lidar"])
    if rate_hz == 200.0:
        assert est.source == "auto", est.message
        assert abs(est.offset_s - 0.006) < 0.2e-3, est.message  # ms: measured 0.001-0.06 ms over seeds 1-4
        assert abs(est.offset_s - 0.006) <= 3.0 * est.sd_s, est.message
    else:
        assert est.source == "auto-unresolved" or abs(est.offset_s - 0.006) <= 3.0 * est.sd_s, est.message
        if est.source == "auto-unresolved":
            assert "too few overlapping surface points" in est.message and est.sd_s is None


def test_two_equally_good_basins_of_the_grid_leave_the_offset_unresolved():
    x = np.linspace(-1.0, 1.0, 41)
    one = 100.0 - 90.0 * np.exp(-((x - 0.3) / 0.1) ** 2)
    assert _rival_basin(one, int(np.argmin(one))) is None
    two = one - 85.0 * np.exp(-((x + 0.5) / 0.1) ** 2)
    best = int(np.argmin(two))
    assert x[best] == pytest.approx(0.3)
    assert x[_rival_basin(two, best)] == pytest.approx(-0.5)
    # A shoulder of the same basin (no ridge between) is no rival.
    shoulder = one - 80.0 * np.exp(-((x - 0.4) / 0.1) ** 2)
    assert _rival_basin(shoulder, int(np.argmin(shoulder))) is None
