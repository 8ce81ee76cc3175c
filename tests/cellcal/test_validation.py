"""Validation: held-out scans against the fitted planes (Table 3), per-scan RMS, outliers."""

import numpy as np
import pytest

from cellcal.calibrate import solve
from cellcal.dataset import Campaign
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign
from cellcal.validation import face_stats, flag_outlier_scans, holdout_indices, scan_rms


def test_holdout_indices_spread_and_checked():
    idx = holdout_indices(50, 10)
    assert len(idx) == 10 and idx.min() >= 0 and idx.max() <= 49
    assert np.all(np.diff(idx) >= 4)  # spread over the campaign, not bunched
    assert holdout_indices(50, 0).size == 0
    with pytest.raises(ValueError, match="leaves 2: at least 3"):
        holdout_indices(12, 10)
    with pytest.raises(ValueError, match="holdout must be"):
        holdout_indices(12, -1)


def test_face_stats_on_true_planes_match_the_noise():
    cell = paper_cell()
    sim = simulate_campaign(cell, 10, np.random.default_rng(1), noise_mm=2.0)
    obs = sim.observations()
    # True planes in the base frame from the fixture (corner frame, d = 0) and T_base_corner.
    pl = cell.fixture.planes()
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n = pl[:, :3] @ R.T
    planes = np.column_stack([n, n @ t])
    st = face_stats(obs, cell.T_tool_lidar, planes)
    for f in st:
        assert f.points == int(np.sum(obs.face == f.face))
        assert abs(f.E_d) < 0.1  # mm: unbiased
        # Uniform U[-2, 2] along the ray projects onto the normal by |cos| <= 1: sd below 2/sqrt3.
        assert 0.3 < f.sd_d < 2 / np.sqrt(3) + 0.05
        assert f.E_abs_d < f.sd_d * 1.0 and f.E_abs_d > 0.5 * f.sd_d


def test_outlier_scan_flagged():
    rms = np.array([1.0, 1.1, 0.9, 1.05, 0.95, 1.0, 4.0, 1.02])
    assert list(np.flatnonzero(flag_outlier_scans(rms))) == [6]
    assert not flag_outlier_scans(np.array([1.0, 1.01, 0.99, 1.0])).any()


def test_solve_with_holdout_reports_table3():
    sim = simulate_campaign(paper_cell(), 50, np.random.default_rng(4), noise_mm=2.0)
    c = sim_to_campaign(sim)
    r = solve(c, "paper", 10, holdout=10)
    v = r.validation
    assert len(v.held_out) == 10 and len(r.scans_used) == 40
    assert not set(v.held_out) & set(r.scans_used)
    assert [f.face for f in v.faces] == [0, 1, 2] and sum(f.points for f in v.faces) > 1000
    for f in v.faces:
        assert abs(f.E_d) < 0.2 and f.sd_d < 1.3  # mm: held-out points sit on the fitted planes
    assert set(v.scan_rms_mm) == set(range(50)) and v.outliers == ()
    js = r.to_json()["validation"]
    assert len(js["table3"]) == 3 and js["held_out"] == list(v.held_out)


def test_a_bad_scan_is_flagged_as_outlier():
    sim = simulate_campaign(paper_cell(), 30, np.random.default_rng(5), noise_mm=2.0)
    c = sim_to_campaign(sim)
    s = c.samples[7]
    T = s.T_base_tool.copy()
    T[:3, 3] += [0.0, 0.0, 12.0]  # a pose reading 12 mm off: consistent enough to keep, visibly wrong
    samples = list(c.samples)
    samples[7] = type(s)(index=7, T_base_tool=T, scan=s.scan)
    r = solve(Campaign(None, c.meta, tuple(samples), None), "paper", 10)
    assert 7 in r.validation.outliers
    assert r.validation.scan_rms_mm[7] > 2 * np.median(list(r.validation.scan_rms_mm.values()))


def test_scan_rms_shape():
    sim = simulate_campaign(paper_cell(), 5, np.random.default_rng(6))
    obs = sim.observations()
    cell = sim.cell
    pl = cell.fixture.planes()
    n = pl[:, :3] @ cell.T_base_corner[:3, :3].T
    planes = np.column_stack([n, n @ cell.T_base_corner[:3, 3]])
    r = scan_rms(obs, cell.T_tool_lidar, planes)
    assert r.shape == (5,) and np.all(r < 1e-9)  # mm, noise-free
