"""The whole method on simulated campaigns: exactness, the paper's headline accuracy, robustness."""

import numpy as np
import pytest

import cellcal
from cellcal.calibrate import HANDEYE_METHODS, solve
from cellcal.dataset import Campaign
from cellcal.errors import CalibrationError, UntrustedResultError
from cellcal.geometry import euler_sum_error_deg, rotation_error_deg, translation_error_mm
from cellcal.scan import Scan
from cellcal.scanner_model import BeamModel
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, Fixture, SimCell, paper_cell, sample_tool_poses, simulate_campaign
from cellcal.simdata import sim_to_campaign, write_sim_campaign


def campaign(kind="inner", plane_error_deg=(0, 0, 0), clutter=False, n=50, noise_mm=2.0, seed=0, cell=None,
             min_points_per_face=40):
    cell = cell or paper_cell(kind, plane_error_deg=plane_error_deg, clutter=clutter)
    rng = np.random.default_rng(seed)
    poses = sample_tool_poses(cell, n, rng, min_points_per_face=min_points_per_face)
    sim = simulate_campaign(cell, n, rng, noise_mm=noise_mm, T_base_tool=poses)
    return sim_to_campaign(sim)


def errors(T, truth):
    return euler_sum_error_deg(T, truth), translation_error_mm(T, truth)


@pytest.mark.parametrize("kind, pe", [("inner", (0, 0, 0)), ("inner", PAPER_FIXTURE_ERRORS_DEG), ("outer", (0, 0, 0))])
def test_noise_free_recovers_truth_exactly(kind, pe):
    c = campaign(kind, pe, noise_mm=0.0, n=20, seed=3)
    truth = c.truth_T_tool_lidar
    start = solve(c, method="handeye", trust=None)  # never trusted: it has no honest uncertainty
    final = solve(c, method="paper", iterations=200)
    if pe == (0, 0, 0):
        # Square fixture: corner poses and AX = XB are exact on their own.
        assert rotation_error_deg(start.T_tool_lidar, truth) < 1e-6  # deg
        assert translation_error_mm(start.T_tool_lidar, truth) < 1e-6  # mm
    assert rotation_error_deg(final.T_tool_lidar, truth) < 1e-6  # deg
    assert translation_error_mm(final.T_tool_lidar, truth) < 1e-6  # mm
    assert final.scans_rejected == ()
    if pe != (0, 0, 0):
        # The refinement finds the fixture's true dihedral angles (up to a relabelling).
        found = sorted(final.plane_angles_deg())
        assert np.allclose(found, sorted(90 + np.array(pe)), atol=1e-6)  # deg


@pytest.mark.parametrize("pe", [(0, 0, 0), PAPER_FIXTURE_ERRORS_DEG], ids=["square", "paper-fixture"])
def test_paper_headline_accuracy_over_20_seeds(pe):
    """lambda = 2 mm uniform, 50 poses, paper method, 10 iterations: mean Euler-sum rotation
    error below 0.01 deg and translation error below 1.0 mm (the paper's abstract)."""
    E = np.array([errors(solve(campaign("inner", pe, seed=s), "paper", 10).T_tool_lidar, paper_cell().T_tool_lidar)
                  for s in range(20)])
    assert E[:, 0].mean() < 0.01  # deg
    assert E[:, 1].mean() < 1.0  # mm
    assert E[:, 0].max() < 0.05 and E[:, 1].max() < 2.0  # no wild result in any seed


@pytest.mark.parametrize(
    "kind, clutter, pe",
    [("outer", False, (0, 0, 0)), ("outer", False, PAPER_FIXTURE_ERRORS_DEG), ("inner", True, PAPER_FIXTURE_ERRORS_DEG),
     ("outer", True, (0, 0, 0))],
    ids=["outer", "outer-paper-fixture", "inner-clutter", "outer-clutter"],
)
def test_exterior_and_cluttered_reach_the_same_accuracy(kind, clutter, pe):
    E = []
    for s in range(12):
        c = campaign(kind, pe, clutter, seed=100 + s)
        r = solve(c, "paper", 10)
        E.append(errors(r.T_tool_lidar, c.truth_T_tool_lidar))
        assert len(r.scans_rejected) <= 3
    E = np.array(E)
    assert E[:, 0].mean() < 0.01 and E[:, 1].mean() < 1.0  # deg, mm


def test_refinement_improves_on_the_start_and_exposes_history():
    c = campaign(seed=7)
    r = solve(c, "paper", iterations=10)
    truth = c.truth_T_tool_lidar
    assert len(r.history) == r.iterations + 1 == 11
    np.testing.assert_allclose(r.history[0], r.T_tool_lidar_initial)
    np.testing.assert_allclose(r.history[-1], r.T_tool_lidar)
    e0, e10 = rotation_error_deg(r.history[0], truth), rotation_error_deg(r.history[-1], truth)
    assert e10 < 0.5 * e0  # the refinement removes at least half of the start's rotation error
    assert 0.5 < r.rms_mm < 2.0  # mm: ~ the point noise (lambda / sqrt 3 = 1.15 mm along the ray)


def test_bad_scans_are_skipped_and_reported():
    c = campaign(seed=11, n=30)
    samples = list(c.samples)
    s3, s8 = samples[3], samples[8]
    blank = Scan(np.zeros(s3.scan.n_beams), s3.scan.start_angle_rad, s3.scan.step_rad)
    # Scan 8: only the beams on one half of the fan: fewer than three faces remain.
    half = s8.scan.ranges_mm.copy()
    half[: half.size * 2 // 3] = 0.0
    samples[3] = type(s3)(index=3, T_base_tool=s3.T_base_tool, scan=blank)
    samples[8] = type(s8)(index=8, T_base_tool=s8.T_base_tool, scan=Scan(half, s8.scan.start_angle_rad, s8.scan.step_rad))
    bad = Campaign(path=None, meta=c.meta, samples=tuple(samples), truth_T_tool_lidar=c.truth_T_tool_lidar)
    r = solve(bad, "paper", 10)
    reasons = {x.index: x.reason for x in r.scans_rejected}
    assert set(reasons) == {3, 8}
    assert "no returns" in reasons[3]
    assert 3 not in r.scans_used and len(r.scans_used) == 28
    e = errors(r.T_tool_lidar, c.truth_T_tool_lidar)
    assert e[0] < 0.05 and e[1] < 1.0  # deg, mm: the rest still calibrates
    js = r.to_json()
    assert js["scans_used"] == 28 and {d["index"] for d in js["scans_rejected"]} == {3, 8}


def test_a_bumped_fixture_scan_is_rejected_as_inconsistent():
    c = campaign(seed=12, n=30)
    samples = list(c.samples)
    # The robot reported a pose 60 mm off for sample 5: its corner pose disagrees with the rest.
    s = samples[5]
    T = s.T_base_tool.copy()
    T[:3, 3] += [60.0, -80.0, 40.0]
    samples[5] = type(s)(index=5, T_base_tool=T, scan=s.scan)
    r = solve(Campaign(None, c.meta, tuple(samples), c.truth_T_tool_lidar), "paper", 10)
    assert [x.index for x in r.scans_rejected] == [5]
    assert "disagrees" in r.scans_rejected[0].reason


def test_other_scanner_solves_the_same_way():
    # A 270 deg scanner at 0.5 deg (LMS1xx-like fan), from -45 deg.
    beam = BeamModel(np.radians(-45.0), np.radians(0.5), 541, min_range_mm=500.0, max_range_mm=4000.0)
    cell = SimCell(fixture=Fixture("inner"), beam=beam)
    c = campaign(cell=cell, seed=4, n=40, noise_mm=0.0, min_points_per_face=12)
    r = solve(c, "paper", 50)
    assert rotation_error_deg(r.T_tool_lidar, c.truth_T_tool_lidar) < 1e-6
    assert translation_error_mm(r.T_tool_lidar, c.truth_T_tool_lidar) < 1e-6
    noisy = campaign(cell=cell, seed=5, n=40, noise_mm=2.0, min_points_per_face=12)
    e = errors(solve(noisy, "paper", 10).T_tool_lidar, noisy.truth_T_tool_lidar)
    assert e[0] < 0.1 and e[1] < 1.0  # deg, mm: far fewer points per face than the LMS4121R


@pytest.mark.parametrize("he", HANDEYE_METHODS)
def test_every_handeye_start_works(he):
    c = campaign(seed=13, n=30)
    r = solve(c, "paper", 10, handeye_method=he)
    e = errors(r.T_tool_lidar, c.truth_T_tool_lidar)
    assert e[0] < 0.03 and e[1] < 1.0  # deg, mm


def test_solve_from_a_directory_matches_memory(tmp_path):
    sim = simulate_campaign(paper_cell(), 20, np.random.default_rng(21), noise_mm=2.0)
    path = write_sim_campaign(tmp_path / "c", sim)
    a = cellcal.solve(path, method="paper", iterations=10)
    b = solve(sim_to_campaign(sim), "paper", 10)
    np.testing.assert_allclose(a.T_tool_lidar, b.T_tool_lidar, atol=1e-9)


def test_too_few_usable_scans_is_a_clear_error():
    c = campaign(n=5, seed=2)
    blanked = tuple(
        type(s)(index=s.index, T_base_tool=s.T_base_tool, scan=Scan(np.zeros(s.scan.n_beams), 0.0, 0.01)) if k >= 2 else s
        for k, s in enumerate(c.samples)
    )
    with pytest.raises(CalibrationError, match=r"only 2 of 5 scans show the corner \(need 3\).*scan 2: no returns"):
        solve(Campaign(None, c.meta, blanked, None))


def test_bad_arguments():
    c = campaign(n=5)
    with pytest.raises(ValueError, match="unknown method 'magic'"):
        solve(c, method="magic")
    with pytest.raises(ValueError, match="iterations must be"):
        solve(c, iterations=-1)
    with pytest.raises(ValueError, match="unknown hand-eye method 'x'"):
        solve(c, handeye_method="x")


def test_joint_is_the_default_and_beats_the_paper_method():
    Ej, Ep = [], []
    for s in range(8):
        c = campaign(seed=300 + s)
        j = solve(c)
        assert j.method == "joint" and j.converged and j.iterations <= 8
        p = solve(c, "paper", 10)
        Ej.append(errors(j.T_tool_lidar, c.truth_T_tool_lidar))
        Ep.append(errors(p.T_tool_lidar, c.truth_T_tool_lidar))
    Ej, Ep = np.array(Ej), np.array(Ep)
    assert Ej[:, 0].mean() < Ep[:, 0].mean() and Ej[:, 1].mean() < Ep[:, 1].mean()


def test_every_refined_result_carries_its_uncertainty_and_handeye_says_why_not():
    c = campaign(seed=31)
    for method in ("joint", "paper", "carlson"):
        r = solve(c, method, 200, trust=None)
        u = r.uncertainty
        assert u.sd_rot_deg.shape == (3,) and u.sd_trans_mm.shape == (3,)
        assert np.all(u.sd_rot_deg < 0.01) and np.all(u.sd_trans_mm < 0.2)  # deg, mm at 50 poses
        assert 1.0 < r.sigma_hat_mm < 1.35  # 2 / sqrt 3 = 1.155 mm
        js = r.to_json()["uncertainty"]
        assert len(js["covariance"]) == 6 and js["warnings"] == []
        assert js["basis"] == ("information" if method == "joint" else "fixed point")
    r = solve(c, "handeye", trust=None)
    assert r.uncertainty is None and "no honest uncertainty" in r.uncertainty_note
    js = r.to_json()
    assert js["uncertainty"] is None and js["uncertainty_note"] == r.uncertainty_note


def test_an_untrusted_result_is_refused_not_returned():
    from cellcal.errors import UntrustedResultError

    c = campaign(seed=32, n=6)
    with pytest.raises(UntrustedResultError, match="not trusted from 6 scans: .*sd") as e:
        solve(c, trust=cellcal.calibrate.TrustLimits(max_sd_rot_deg=1e-4, max_sd_trans_mm=1e-3))
    assert e.value.result is not None
    r = solve(c, trust=None)  # asked for explicitly, the result is still there
    assert r.uncertainty.sd_rot_deg.max() > 1e-4


def with_multipath(c: Campaign, rng: np.random.Generator) -> Campaign:
    """c with 5 % of each scan's returns read 5-8 mm long (e.g. multipath): inside the
    extractor's band, so they reach the estimator, and one-sided, so they bias least squares."""
    samples = []
    for s in c.samples:
        r = s.scan.ranges_mm.copy()
        hit = np.flatnonzero(r > 0)
        wild = rng.choice(hit, size=hit.size // 20, replace=False)
        r[wild] += rng.uniform(5, 8, wild.size)
        samples.append(type(s)(index=s.index, T_base_tool=s.T_base_tool, scan=Scan(r, s.scan.start_angle_rad, s.scan.step_rad)))
    return Campaign(None, c.meta, tuple(samples), c.truth_T_tool_lidar)


def test_huber_loss_resists_outlier_points():
    c = campaign(seed=33)
    bad = with_multipath(c, np.random.default_rng(1))
    e_l = errors(solve(bad, loss="linear").T_tool_lidar, c.truth_T_tool_lidar)
    e_h = errors(solve(bad, loss="huber").T_tool_lidar, c.truth_T_tool_lidar)
    assert e_h[1] < 0.6 * e_l[1] and e_h[0] < e_l[0]  # measured 0.09 vs 0.22 mm, 0.003 vs 0.006 deg
    with pytest.raises(ValueError, match="unknown loss"):
        solve(c, loss="cauchy")


@pytest.mark.parametrize("seed", [40, 41, 42])
def test_auto_loss_picks_huber_when_the_residuals_show_outliers(seed):
    c = campaign(seed=seed, n=30)
    bad = with_multipath(c, np.random.default_rng(seed))
    auto = solve(bad, trust=None)  # loss="auto" is the default
    assert auto.loss.startswith("huber (auto: ") and auto.loss.endswith("% of points beyond 4 sd)")
    share = float(auto.loss.split(": ")[1].split(" %")[0])
    assert 1.0 < share < 5.0  # % beyond 4 robust sd; measured 2.1-2.5 % (5 % of returns 5-8 mm long)
    assert auto.to_json()["loss"] == auto.loss
    huber = solve(bad, loss="huber", trust=None)
    # The same optimum as a Huber solve from the hand-eye start (measured 3e-8 deg, 5e-7 mm apart).
    assert rotation_error_deg(auto.T_tool_lidar, huber.T_tool_lidar) < 1e-7  # deg
    assert translation_error_mm(auto.T_tool_lidar, huber.T_tool_lidar) < 2e-6  # mm
    linear = solve(bad, loss="linear", trust=None)
    assert errors(auto.T_tool_lidar, c.truth_T_tool_lidar)[1] < errors(linear.T_tool_lidar, c.truth_T_tool_lidar)[1]


@pytest.mark.parametrize("clutter, noise, seed", [(False, "uniform", 43), (False, "gauss", 44), (True, "uniform", 45)])
def test_auto_loss_stays_linear_on_clean_residuals(clutter, noise, seed):
    """Uniform noise leaves no residual beyond 4 sd, Gaussian noise 6e-5 of them, and the
    simulated clutter's returns do not reach the estimator (measured <= 0.01 %): linear."""
    cell = paper_cell(clutter=clutter)
    c = sim_to_campaign(simulate_campaign(cell, 30, np.random.default_rng(seed), noise_mm=2.0, noise=noise))
    auto = solve(c, trust=None)
    assert auto.loss.startswith("linear (auto: ")
    np.testing.assert_array_equal(auto.T_tool_lidar, solve(c, loss="linear", trust=None).T_tool_lidar)
    assert solve(c, loss="linear", trust=None).loss == "linear"


def test_auto_loss_is_linear_for_the_methods_without_a_robust_loss():
    c = campaign(seed=46, n=20)
    assert solve(c, method="paper").loss == "linear"
    with pytest.raises(ValueError, match="loss 'huber' is the joint estimator's"):
        solve(c, method="paper", loss="huber")


def test_each_method_gets_its_own_iteration_limit_by_default():
    # Carlson's alternation contracts slowly: at the paper's 10 iterations it is refused as short
    # of its fixed point; by default it gets enough to converge and is trusted.
    from cellcal.calibrate import DEFAULT_ITERATIONS
    from cellcal.sim import paper_cell, simulate_campaign
    from cellcal.simdata import sim_to_campaign

    campaign = sim_to_campaign(simulate_campaign(paper_cell(), 30, np.random.default_rng(3), noise_mm=2.0))
    with pytest.raises(UntrustedResultError, match="short of its fixed point"):
        solve(campaign, method="carlson", iterations=10)
    r = solve(campaign, method="carlson")
    assert r.converged and 10 < r.iterations <= DEFAULT_ITERATIONS["carlson"]
    assert solve(campaign, method="joint").iterations <= DEFAULT_ITERATIONS["joint"]


@pytest.mark.parametrize("mixed", [False, True], ids=["one-beam-table", "mixed-beam-tables"])
def test_extraction_points_are_the_scans_own_points(mixed):
    """The labelled beams' points and rays, built from one shared beam table (or per scan when
    the scans' beam geometry differs), are exactly what Scan.points_xy and Scan.directions give."""
    from cellcal.calibrate import _Beams
    from cellcal.features import extract_corner

    c = campaign(seed=47, n=12, clutter=True)
    scans = [s.scan for s in c.samples]
    if mixed:
        scans[3] = Scan(scans[3].ranges_mm, scans[3].start_angle_rad + 1e-4, scans[3].step_rad)
    feats = [extract_corner(s) for s in scans]
    b = _Beams.of(feats, scans)
    on = [np.flatnonzero(f.labels >= 0) for f in feats]
    np.testing.assert_array_equal(b.xy, np.concatenate([s.points_xy()[o] for s, o in zip(scans, on)]))
    np.testing.assert_array_equal(b.ray, np.concatenate([s.directions()[o] for s, o in zip(scans, on)]))
    np.testing.assert_array_equal(b.line, np.concatenate([f.labels[o] for f, o in zip(feats, on)]))
    np.testing.assert_array_equal(b.scan, np.repeat(np.arange(len(feats)), [o.size for o in on]))
