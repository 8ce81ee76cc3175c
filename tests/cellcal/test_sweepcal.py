"""cellcal.sweepcal: T_tool_lidar, the corner's planes and the clock offset from a sweep.

Most tests share one cheap sweep: the figure's path (eight 120 mm segments with 10 deg turns,
cellcal.sweepplan.corner_segments, 120 mm/s, one pass, 9.2 s of robot time) and noise (uniform,
lambda = 2 mm, a 5 ms clock offset with 50 us jitter), scanned at 150 Hz instead of 600 (a
quarter of the scans; the sd grow by about 2x). The figure's own settings run in
benchmarks/bench_sweep_solve.py; the bounds here are about 3x the errors measured on these seeds.
"""

import dataclasses

import numpy as np
import pytest

import cellcal
from cellcal.calibrate import TrustLimits
from cellcal.errors import CalibrationError, UntrustedResultError
from cellcal.geometry import log_so3, rotation_error_deg, translation_error_mm
from cellcal.sim import paper_cell
from cellcal.simsweep import CornerScene, simulate_sweep, write_sim_sweep
from cellcal.sweep import Sweep
from cellcal.sweepcal import SweepCalibrationResult, solve_sweep
from cellcal.sweepplan import corner_segments

OFFSET_S = 0.005
RATE_HZ = 150.0
MAX_POINTS = 100_000


def _sim(seed: int, *, rate_hz: float = RATE_HZ, noise_mm: float = 2.0, passes: int = 1, cell=None):
    cell = cell or paper_cell("inner-corner")
    rng = np.random.default_rng(seed)
    W = corner_segments(cell, rng)
    return simulate_sweep(rng, target="inner-corner", scene=CornerScene(cell), waypoints=W, speed_mm_s=120.0,
                          passes=passes, time_offset_s=OFFSET_S, noise_mm=noise_mm, rate_hz=rate_hz)


def _errors(result, sim) -> np.ndarray:
    """(7,) rotation (rad, tool axes), translation (mm) and offset (s) errors."""
    X = sim.truth["T_tool_lidar"]
    dw = log_so3(result.T_tool_lidar[:3, :3] @ X[:3, :3].T)
    return np.r_[dw, result.T_tool_lidar[:3, 3] - X[:3, 3], result.time_offset_s - OFFSET_S]


def _sd(result) -> np.ndarray:
    return np.r_[np.sqrt(np.diag(result.uncertainty.covariance)), result.time_offset_sd_s]


@pytest.fixture(scope="module")
def sim():
    return _sim(11)


@pytest.fixture(scope="module")
def result(sim):
    return solve_sweep(sim.sweep(), max_points=MAX_POINTS)


def test_recovers_the_calibration_and_the_clock_offset(sim, result):
    assert isinstance(result, SweepCalibrationResult) and result.converged
    err = _errors(result, sim)
    # Measured on this seed: 0.0058 deg, 0.060 mm, 0.082 ms (sd up to 0.0056 deg, 0.12 mm, 0.046 ms).
    assert np.degrees(np.linalg.norm(err[:3])) < 0.018
    assert np.linalg.norm(err[3:6]) < 0.18
    assert abs(err[6]) < 0.25e-3
    assert result.time_offset_source == "auto"
    assert 1.1 < result.sigma_hat_mm < 1.2  # uniform +-2 mm: 2 / sqrt(3) = 1.155 mm
    assert result.loss == "linear (auto: 0 % of points beyond 4 sd)"  # uniform noise has no tail


def test_json_is_a_campaigns_plus_the_offset(result):
    out = result.to_json()
    for key in ("T_tool_lidar", "uncertainty", "rms_mm", "plane_angles_deg", "scans_used", "scans_rejected",
                "sigma_hat_mm", "method", "converged"):
        assert key in out
    assert out["time_offset_ms"] == pytest.approx(1e3 * result.time_offset_s)
    assert out["time_offset_sd_ms"] == pytest.approx(1e3 * result.time_offset_sd_s) and out["time_offset_sd_ms"] > 0
    assert out["points_used"] == MAX_POINTS and out["pose_source"] == "stream"
    assert sum(out["points_per_face"]) == MAX_POINTS and min(out["points_per_face"]) > 10_000


def _sd_trans_lidar(result, sim) -> np.ndarray:
    """(3,) translation sd (mm) along the lidar's axes x, y (in the scan plane) and z (its normal)."""
    R = sim.truth["T_tool_lidar"][:3, :3]
    return np.sqrt(np.diag(R.T @ result.uncertainty.covariance[3:6, 3:6] @ R))


def test_the_scan_normal_translation_is_the_weakest_and_noise_limited(sim, result):
    # Along the scan normal the translation shows only through the faces' tilt to the scan plane
    # as the turns change it: its sd is the largest (measured 0.120 mm against 0.059 and 0.039 in
    # the plane at 100,000 points) and falls as 1 / sqrt(points) (25,000: 0.241 mm, 2.01x), which
    # is why cellcal.sweepcal.MAX_POINTS uses most of a 600 Hz sweep's points.
    sd = _sd_trans_lidar(result, sim)
    assert sd[2] > 1.5 * sd[:2].max()
    fewer = _sd_trans_lidar(solve_sweep(sim.sweep(), max_points=MAX_POINTS // 4), sim)
    assert 1.8 < fewer[2] / sd[2] < 2.25


def test_partial_scans_count(sim):
    # Blank the second half of the fan in every other scan: those scans cut one or two faces
    # only and still carry their points; the result stays as accurate.
    scans = []
    for s in sim.scans:
        if s.index % 2:
            r = s.scan.ranges_mm.copy()
            r[r.size // 2:] = 0.0
            s = dataclasses.replace(s, scan=dataclasses.replace(s.scan, ranges_mm=r))
        scans.append(s)
    sweep = dataclasses.replace(sim.sweep(), scans=tuple(scans))
    res = solve_sweep(sweep, max_points=MAX_POINTS)
    seen = res.extras["scans_by_faces_seen"]
    assert seen["1"] + seen["2"] > 150  # measured 252 (186 on one face, 66 on two) of 877 used
    err = _errors(res, sim)
    # Measured 0.0105 deg, 0.158 mm, 0.029 ms.
    assert np.degrees(np.linalg.norm(err[:3])) < 0.03 and np.linalg.norm(err[3:6]) < 0.45 and abs(err[6]) < 0.1e-3


def test_a_given_offset_is_held_and_a_wrong_one_costs_accuracy(sim, result):
    held = solve_sweep(sim.sweep(), time_offset=OFFSET_S, max_points=MAX_POINTS)
    assert held.time_offset_s == OFFSET_S and held.time_offset_sd_s is None and held.time_offset_source == "given"
    assert held.to_json()["time_offset_sd_ms"] is None
    # Without the offset every point moves by 120 mm/s x 5 ms = 0.6 mm along the motion: measured
    # 2.28 mm off in translation (0.060 mm estimating it) and 0.070 mm more RMS residual.
    wrong = solve_sweep(sim.sweep(), time_offset=0.0, max_points=MAX_POINTS, trust=None)
    assert wrong.rms_mm > result.rms_mm + 0.025
    assert np.linalg.norm(_errors(wrong, sim)[3:6]) > 0.8


def test_the_uncertainty_covers_the_error_over_seeds():
    # Three more sweeps with fresh paths and noise: every one of the 21 axis errors within 3.5 sd
    # (a 1-in-2000 event each for an honest sd) and 80 % within 2 (measured: largest 1.54 sd,
    # all 21 within 2).
    z = []
    for seed in (21, 22, 23):
        s = _sim(seed)
        z.append(np.abs(_errors(r := solve_sweep(s.sweep(), max_points=MAX_POINTS, trust=None), s)) / _sd(r))
    z = np.array(z)
    assert z.max() < 3.5, z.round(2)
    assert np.mean(z <= 2.0) >= 0.8, z.round(2)


def test_outliers_switch_the_loss_to_huber(sim):
    # 3 % of the beams read 3-6 mm long (a mixed return, a dirty window): the residuals' tail
    # shows it (cellcal.calibrate's rule) and loss "auto" takes Huber; least squares is pulled.
    rng = np.random.default_rng(5)
    scans = []
    for s in sim.scans:
        r = s.scan.ranges_mm.copy()
        hit = (r > 0) & (rng.random(r.size) < 0.03)
        r[hit] += rng.uniform(3.0, 6.0, int(hit.sum()))
        scans.append(dataclasses.replace(s, scan=dataclasses.replace(s.scan, ranges_mm=r)))
    sweep = dataclasses.replace(sim.sweep(), scans=tuple(scans))
    auto = solve_sweep(sweep, max_points=MAX_POINTS, trust=None)
    assert auto.loss.startswith("huber (auto: ") and auto.to_json()["loss"] == auto.loss
    linear = solve_sweep(sweep, loss="linear", max_points=MAX_POINTS, trust=None)
    assert linear.loss == "linear"
    # Measured: 0.0069 deg and 0.112 mm with Huber, 0.0099 deg and 0.149 mm with least squares.
    e_auto, e_lin = _errors(auto, sim), _errors(linear, sim)
    assert np.linalg.norm(e_auto[:3]) < np.linalg.norm(e_lin[:3]) and np.linalg.norm(e_auto[3:6]) < np.linalg.norm(e_lin[3:6])


def test_scans_outside_the_pose_stream_are_dropped_and_counted(sim):
    sweep = sim.sweep()
    keep = sweep.pose_stamps_s < sweep.pose_stamps_s[0] + 0.8 * (sweep.pose_stamps_s[-1] - sweep.pose_stamps_s[0])
    cut = dataclasses.replace(sweep, pose_stamps_s=sweep.pose_stamps_s[keep], T_base_tool=sweep.T_base_tool[keep])
    res = solve_sweep(cut, max_points=MAX_POINTS, trust=None)
    dropped = res.extras["scans_dropped"]
    # The last 20 % have no pose; nor, at some offset within OFFSET_RANGE_S, has a scan that
    # lies that near either end of the stream (the first scan comes 50-57 ms after the first pose).
    assert set(dropped) <= {"before_stream", "after_stream"}
    assert 0.15 * len(sweep.scans) < dropped["after_stream"] < 0.25 * len(sweep.scans)
    assert dropped.get("before_stream", 0) <= 1
    assert len(res.scans_rejected) == sum(dropped.values())
    late = [r.index for r in res.scans_rejected if r.reason == "after_stream"]
    assert max(res.scans_used) < min(late)
    # The scans at the stream's end do not hold the offset back (measured 0.03 ms off).
    assert abs(res.time_offset_s - OFFSET_S) < 0.15e-3


def test_untrusted_and_bad_input_are_refused(sim):
    sweep = sim.sweep()
    with pytest.raises(UntrustedResultError, match="translation sd") as e:
        solve_sweep(sweep, max_points=MAX_POINTS, trust=TrustLimits(max_sd_trans_mm=0.001))
    assert isinstance(e.value.result, SweepCalibrationResult)
    nozzle = dataclasses.replace(sweep, meta={**sweep.meta, "target": {"kind": "nozzle", "diameter_mm": 120}})
    with pytest.raises(CalibrationError, match="target 'nozzle' is not a corner fixture"):
        solve_sweep(nozzle)
    blank = dataclasses.replace(sweep, scans=tuple(
        dataclasses.replace(s, scan=dataclasses.replace(s.scan, ranges_mm=np.zeros(s.scan.n_beams))) for s in sweep.scans))
    with pytest.raises(CalibrationError, match="too few scans cut all three faces"):
        solve_sweep(blank)
    for kw, words in (({"time_offset": "soon"}, "'auto' or a number"), ({"time_offset": float("nan")}, "not finite"),
                      ({"loss": "cauchy"}, "loss 'cauchy'"), ({"max_points": 10}, "at least 100")):
        with pytest.raises(CalibrationError, match=words):
            solve_sweep(sweep, **kw)


def test_a_calibration_on_planned_poses_is_never_trusted(tmp_path, sim):
    """Planned poses (no pose stream, sweep.json's motion): an error in a pass's start moves its
    points along the motion, which the uncertainty does not include, so the result is refused
    with the reason (and still there for inspection); a plan that is the true motion estimates as
    well as the stream."""
    from cellcal.sweep import read_sweep

    planned = read_sweep(write_sim_sweep(tmp_path / "planned", sim, poses="planned"))
    with pytest.raises(UntrustedResultError, match="planned poses: .*uncertainty does not include") as e:
        solve_sweep(planned, max_points=MAX_POINTS)
    got = e.value.result
    assert got.to_json()["pose_source"] == "planned"
    X = sim.truth["T_tool_lidar"]
    # near the truth as the streamed solve is (measured 0.0074 deg / 0.085 mm against 0.0058 / 0.060)
    assert rotation_error_deg(got.T_tool_lidar, X) < 0.025 and translation_error_mm(got.T_tool_lidar, X) < 0.25
    assert solve_sweep(planned, max_points=MAX_POINTS, trust=None).T_tool_lidar.shape == (4, 4)  # asked for: returned


def test_cellcal_solve_dispatches_on_sweep_json(tmp_path, sim, result):
    path = write_sim_sweep(tmp_path / "sweep", sim)
    res = cellcal.solve(path, max_points=MAX_POINTS)
    assert isinstance(res, SweepCalibrationResult)
    np.testing.assert_allclose(res.T_tool_lidar, result.T_tool_lidar, atol=1e-9)
    # A Sweep in memory goes to solve_sweep too, with its keywords (a given offset and few points
    # keep this second solve cheap; the one above is the accurate one).
    in_memory = cellcal.solve(sim.sweep(), max_points=1000, time_offset=OFFSET_S, trust=None)
    assert isinstance(in_memory, SweepCalibrationResult) and in_memory.time_offset_source == "given"
    assert in_memory.to_json()["points_used"] == 1000
    with pytest.raises(ValueError, match="joint estimator only"):
        cellcal.solve(path, method="paper")
    assert isinstance(sim.sweep(), Sweep)
