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
from cellcal.timeoffset import OffsetEstimate, estimate_time_offset


def _sim(seed: int, **kw):
    kw.setdefault("target", "nozzle")
    kw.setdefault("speed_mm_s", 250.0)
    return simulate_sweep(np.random.default_rng(seed), **kw)


@pytest.fixture(scope="module")
def nozzle_8ms():
    return _sim(11, time_offset_s=0.008)


def test_recovers_the_offset_of_a_nozzle_sweep_forward_and_back(nozzle_8ms):
    sim = nozzle_8ms
    est = estimate_time_offset(sim.sweep(), sim.truth["T_tool_lidar"])
    assert est.source == "auto"
    assert est.directions == 2
    # Measured errors over seeds are within 0.03 ms at 250 mm/s (issue 12 asks 0.5 ms).
    assert abs(est.offset_s - 0.008) < 0.1e-3
    assert est.sd_s is not None and 0 < est.sd_s < 0.1e-3
    assert est.points >= 500
    j = est.to_json()
    assert j["time_offset_source"] == "auto" and j["time_offset_ms"] == pytest.approx(est.offset_s * 1e3)
    assert j["time_offset_sd_ms"] == pytest.approx(est.sd_s * 1e3)
    assert "ms" in j["time_offset_note"]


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
