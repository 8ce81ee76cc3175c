"""Tests of cellcal.joint: the joint Levenberg-Marquardt over T_tool_lidar and the three planes.

Scenes come from cellcal.sim (the paper's cell, LMS4121R, true face labels), so no extraction
is involved. Noise is the paper's: U[-lambda, lambda] along each ray, sigma = lambda / sqrt(3).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from cellcal.errors import RefinementError
from cellcal.geometry import (
    euler_sum_error_deg,
    exp_so3,
    log_so3,
    make_T,
    rotation_error_deg,
    translation_error_mm,
)
from cellcal.joint import (
    N_PARAMS,
    JointResult,
    fit_planes_tls,
    jacobian,
    range_residuals,
    solve_joint,
    tangent_basis,
)
from cellcal.observations import PlaneObservations
from cellcal.quality import (
    bound,
    expected_paper_errors,
    scalar_errors,
    sigma_from_uniform,
    uncertainty,
)
from cellcal.refine import refine_paper
from cellcal.sim import (
    PAPER_FIXTURE_ERRORS_DEG,
    paper_cell,
    sample_tool_poses,
    simulate_campaign,
)

LAMBDA_MM = 2.0
SIGMA_MM = 2.0 / np.sqrt(3.0)


@cache
def cell_and_poses(kind="inner", plane_error_deg=(0.0, 0.0, 0.0), n=50, seed=5, min_points_per_face=40):
    cell = paper_cell(kind, plane_error_deg=plane_error_deg)
    poses = sample_tool_poses(cell, n, np.random.default_rng(seed), min_points_per_face=min_points_per_face)
    return cell, poses


def observations(cell, poses, rng, noise_mm=0.0) -> PlaneObservations:
    return simulate_campaign(cell, len(poses), rng, noise_mm=noise_mm, T_base_tool=poses).observations()


def true_planes(cell) -> np.ndarray:
    """(3, 4) the fixture's planes (front normals, n . p = d) in the base frame, mm."""
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n = cell.fixture.normals() @ R.T
    return np.column_stack([n, n @ t])


def perturbed(T, rot_deg, trans_mm, rng) -> np.ndarray:
    """T with its rotation turned by rot_deg about a random axis (tool frame) and its
    translation moved by trans_mm in a random direction."""
    a = rng.normal(size=3)
    b = rng.normal(size=3)
    out = np.array(T, dtype=float)
    out[:3, :3] = exp_so3(np.radians(rot_deg) * a / np.linalg.norm(a)) @ out[:3, :3]
    out[:3, 3] += trans_mm * b / np.linalg.norm(b)
    return out


def same_plane(p, q, tol):
    """Whether two (4,) planes (unit n, d) are the same up to the sign of the row."""
    return min(np.abs(p - q).max(), np.abs(p + q).max()) < tol


# --- noise-free exactness ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "kind, pe",
    [("inner", (0.0, 0.0, 0.0)), ("inner", PAPER_FIXTURE_ERRORS_DEG), ("outer", (0.0, 0.0, 0.0))],
    ids=["inner-square", "inner-paper-fixture", "outer-square"],
)
def test_noise_free_converges_to_the_truth_in_a_few_iterations(kind, pe):
    cell, poses = cell_and_poses(kind, tuple(pe))
    rng = np.random.default_rng(1)
    obs = observations(cell, poses, rng)
    truth = np.array(cell.T_tool_lidar)
    start = perturbed(truth, 0.5, 5.0, rng)
    r = solve_joint(obs, start)  # planes from the TLS fit with the start
    assert r.converged
    assert r.iterations <= 6
    assert rotation_error_deg(r.T_tool_lidar, truth) < 1e-8  # deg
    assert translation_error_mm(r.T_tool_lidar, truth) < 1e-8  # mm
    for j in range(3):  # the fixture's actual planes, dihedral errors included
        assert same_plane(r.planes[j], true_planes(cell)[j], 1e-9)  # unit normal; d in mm
    assert np.abs(r.residuals_mm).max() < 1e-8  # mm


def test_range_residual_is_the_range_error_of_the_reading():
    cell, poses = cell_and_poses()
    rng = np.random.default_rng(2)
    clean = observations(cell, poses, rng)
    truth = np.array(cell.T_tool_lidar)
    planes = fit_planes_tls(clean, truth)
    # The TLS fit of noise-free points is the fixture's plane, its normal along the beams.
    for j in range(3):
        assert same_plane(planes[j], true_planes(cell)[j], 1e-9)
    u = np.einsum("pij,pj->pi", (clean.T_base_tool @ truth)[clean.scan, :3, :2], clean.ray_xy)
    assert np.all(np.einsum("pi,pi->p", planes[clean.face, :3], u) > 0)
    # Lengthen every reading by a known amount: the residual is exactly that amount.
    delta = rng.uniform(-5.0, 5.0, clean.scan.size)
    longer = PlaneObservations(
        clean.T_base_tool, clean.scan, clean.face, clean.xy_mm + delta[:, None] * clean.ray_xy, clean.ray_xy
    )
    np.testing.assert_allclose(range_residuals(longer, truth, planes), delta, atol=1e-8)  # mm


# --- the Jacobian -----------------------------------------------------------------------------


def _retract(X, planes, delta):
    """The parametrisation as documented in cellcal.joint, written out independently."""
    Xn = make_T(exp_so3(delta[:3]) @ X[:3, :3], X[:3, 3] + delta[3:6])
    pn = planes.copy()
    for j in range(3):
        a, b, dd = delta[6 + 3 * j : 9 + 3 * j]
        E = tangent_basis(planes[j, :3])
        n = planes[j, :3] + a * E[0] + b * E[1]
        pn[j, :3] = n / np.linalg.norm(n)
        pn[j, 3] = planes[j, 3] + dd
    return Xn, pn


def test_tangent_basis_is_orthonormal_and_perpendicular():
    rng = np.random.default_rng(3)
    for n in [np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), *rng.normal(size=(5, 3))]:
        n = n / np.linalg.norm(n)
        E = tangent_basis(n)
        np.testing.assert_allclose(E @ E.T, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(E @ n, 0.0, atol=1e-12)


def test_jacobian_matches_central_differences():
    cell, poses = cell_and_poses()
    rng = np.random.default_rng(4)
    obs = observations(cell, poses[:6], rng, noise_mm=LAMBDA_MM)
    # Away from the solution (residuals of several mm), where the incidence factor's own
    # derivative matters.
    X = perturbed(np.array(cell.T_tool_lidar), 0.3, 3.0, rng)
    planes = fit_planes_tls(obs, X)
    J = jacobian(obs, X, planes)
    assert J.shape == (obs.scan.size, N_PARAMS)
    h = np.where(np.isin(np.arange(N_PARAMS), [3, 4, 5, 8, 11, 14]), 1e-3, 1e-6)  # mm, rad
    J_fd = np.empty_like(J)
    for i in range(N_PARAMS):
        e = np.zeros(N_PARAMS)
        e[i] = h[i]
        J_fd[:, i] = (range_residuals(obs, *_retract(X, planes, e)) - range_residuals(obs, *_retract(X, planes, -e))) / (
            2 * h[i]
        )
    scale = np.abs(J).max(axis=0)
    assert np.all(np.abs(J - J_fd).max(axis=0) <= 1e-6 * scale)  # relative to each column's size


# --- result fields ----------------------------------------------------------------------------


def test_result_fields_are_consistent():
    cell, poses = cell_and_poses()
    rng = np.random.default_rng(6)
    obs = observations(cell, poses, rng, noise_mm=LAMBDA_MM)
    start = perturbed(np.array(cell.T_tool_lidar), 0.2, 2.0, rng)
    seen = []
    r = solve_joint(obs, start, sigma_mm=SIGMA_MM, callback=lambda k, T: seen.append((k, T)))
    assert isinstance(r, JointResult)
    assert len(r.history) == r.iterations + 1
    np.testing.assert_array_equal(r.history[0], start)
    np.testing.assert_array_equal(r.history[-1], r.T_tool_lidar)
    assert [k for k, _ in seen] == list(range(1, r.iterations + 1))
    np.testing.assert_allclose(np.linalg.norm(r.planes[:, :3], axis=1), 1.0, atol=1e-12)
    # residuals in obs order, as range_residuals gives them at the solution
    np.testing.assert_allclose(r.residuals_mm, range_residuals(obs, r.T_tool_lidar, r.planes), atol=1e-12)
    np.testing.assert_array_equal(r.weights, 1.0)
    assert r.cost == pytest.approx(np.sum(r.residuals_mm**2) / SIGMA_MM**2, rel=1e-12)
    m = obs.scan.size
    assert r.sigma_hat_mm == pytest.approx(np.sqrt(np.sum(r.residuals_mm**2) / (m - N_PARAMS)), rel=1e-12)
    J = jacobian(obs, r.T_tool_lidar, r.planes)
    np.testing.assert_allclose(r.information, J.T @ J, rtol=1e-9, atol=1e-9 * np.abs(J.T @ J).max())


def test_zero_iterations_returns_the_start_with_tls_planes():
    cell, poses = cell_and_poses()
    obs = observations(cell, poses, np.random.default_rng(7), noise_mm=LAMBDA_MM)
    start = np.array(cell.T_tool_lidar)
    r = solve_joint(obs, start, iterations=0)
    assert r.iterations == 0 and not r.converged and len(r.history) == 1
    np.testing.assert_array_equal(r.T_tool_lidar, start)
    np.testing.assert_allclose(r.planes, fit_planes_tls(obs, start), atol=1e-12)


# --- statistics: the target of this module ---------------------------------------------------


N_DRAWS = 40


@pytest.fixture(scope="module")
def monte_carlo():
    """40 noise draws (lambda = 2 mm uniform) on the same 50 poses; joint and paper from the same
    start (the truth turned by 0.1 deg and moved by 1 mm, random in each draw)."""
    cell, poses = cell_and_poses()
    truth = np.array(cell.T_tool_lidar)
    rng = np.random.default_rng(2024)
    b = bound(observations(cell, poses, rng), truth, true_planes(cell), sigma_from_uniform(LAMBDA_MM))
    joint, paper, err_vec, cov_pred, sigma_hat, iters = [], [], [], [], [], []
    for _ in range(N_DRAWS):
        obs = observations(cell, poses, rng, noise_mm=LAMBDA_MM)
        start = perturbed(truth, 0.1, 1.0, rng)
        r = solve_joint(obs, start)
        p = refine_paper(obs, start, iterations=10)
        for out, X in ((joint, r.T_tool_lidar), (paper, p.T_tool_lidar)):
            out.append((rotation_error_deg(X, truth), translation_error_mm(X, truth), euler_sum_error_deg(X, truth)))
        err_vec.append(np.r_[log_so3(r.T_tool_lidar[:3, :3] @ truth[:3, :3].T), r.T_tool_lidar[:3, 3] - truth[:3, 3]])
        cov_pred.append(uncertainty(r).covariance)
        sigma_hat.append(r.sigma_hat_mm)
        iters.append((r.iterations, r.converged))
    return {
        "bound": b, "truth": truth, "joint": np.array(joint), "paper": np.array(paper), "err": np.array(err_vec),
        "cov_pred": np.mean(cov_pred, axis=0), "sigma_hat": np.array(sigma_hat), "iters": iters,
    }


def _rms_with_se(x):
    """RMS of x and its standard error (delta method on the mean of squares)."""
    sq = np.asarray(x) ** 2
    rms = np.sqrt(sq.mean())
    return rms, 0.5 * sq.std(ddof=1) / np.sqrt(sq.size) / rms


def test_joint_estimate_attains_the_bound(monte_carlo):
    mc = monte_carlo
    rot_bound_deg, trans_bound_mm = scalar_errors(mc["bound"].covariance)
    rot, rot_se = _rms_with_se(mc["joint"][:, 0])
    trans, trans_se = _rms_with_se(mc["joint"][:, 1])
    # Within 10 % of the bound's RMS errors, plus two Monte Carlo standard errors.
    assert abs(rot - rot_bound_deg) <= 0.10 * rot_bound_deg + 2 * rot_se
    assert abs(trans - trans_bound_mm) <= 0.10 * trans_bound_mm + 2 * trans_se
    # The paper's own metrics, against their expected values under the bound.
    E_R, E_T = expected_paper_errors(mc["bound"].covariance, mc["truth"], np.random.default_rng(0))
    er, et = mc["joint"][:, 2], mc["joint"][:, 1]
    assert abs(er.mean() - E_R) <= 0.10 * E_R + 2 * er.std(ddof=1) / np.sqrt(N_DRAWS)  # deg
    assert abs(et.mean() - E_T) <= 0.10 * E_T + 2 * et.std(ddof=1) / np.sqrt(N_DRAWS)  # mm


def test_joint_estimate_beats_the_paper_refinement(monte_carlo):
    joint, paper = monte_carlo["joint"], monte_carlo["paper"]
    assert joint[:, 0].mean() < paper[:, 0].mean()  # geodesic rotation error, deg
    assert joint[:, 1].mean() < paper[:, 1].mean()  # translation error, mm
    assert joint[:, 2].mean() < paper[:, 2].mean()  # the paper's E_R, deg


def test_predicted_covariance_matches_the_spread(monte_carlo):
    err = monte_carlo["err"]
    assert np.abs(err.mean(axis=0)).max() < 1.0  # sanity: no gross bias (rad and mm alike)
    sd_emp = err.std(axis=0, ddof=1)
    sd_pred = np.sqrt(np.diag(monte_carlo["cov_pred"]))
    # 40 draws give each sd to ~11 %: 30 % is ~2.7 standard errors.
    np.testing.assert_allclose(sd_emp, sd_pred, rtol=0.30)


def test_sigma_hat_estimates_the_range_noise(monte_carlo):
    np.testing.assert_allclose(monte_carlo["sigma_hat"], SIGMA_MM, rtol=0.05)  # 5 %


def test_converges_in_a_handful_of_iterations(monte_carlo):
    assert all(c for _, c in monte_carlo["iters"])
    assert max(k for k, _ in monte_carlo["iters"]) <= 6


# --- robust loss ------------------------------------------------------------------------------


def test_huber_resists_wild_outliers_where_least_squares_does_not():
    cell, poses = cell_and_poses()
    truth = np.array(cell.T_tool_lidar)
    rng = np.random.default_rng(9)
    obs = observations(cell, poses, rng, noise_mm=LAMBDA_MM)
    wild = rng.random(obs.scan.size) < 0.02
    extra = np.where(wild, rng.uniform(50.0, 200.0, obs.scan.size), 0.0)  # mm added to those ranges
    bad = PlaneObservations(obs.T_base_tool, obs.scan, obs.face, obs.xy_mm + extra[:, None] * obs.ray_xy, obs.ray_xy)
    rot_b, trans_b = scalar_errors(
        bound(obs, truth, true_planes(cell), SIGMA_MM).covariance
    )  # RMS errors the clean data allow
    start = perturbed(truth, 0.1, 1.0, rng)
    lin = solve_joint(bad, start)
    for sigma in (None, SIGMA_MM):
        hub = solve_joint(bad, start, loss="huber", sigma_mm=sigma, iterations=50)
        assert hub.converged
        assert rotation_error_deg(hub.T_tool_lidar, truth) < 4 * rot_b  # deg
        assert translation_error_mm(hub.T_tool_lidar, truth) < 4 * trans_b  # mm
        assert np.all(hub.weights[wild] < 0.1)  # every wild reading is all but ignored
    # With the scale from the MAD (1.48 x 1 mm) the clean readings keep full weight.
    assert np.mean(hub.weights[~wild] == 1.0) > 0.75
    assert np.mean(solve_joint(bad, start, loss="huber").weights[~wild] == 1.0) > 0.99
    assert translation_error_mm(lin.T_tool_lidar, truth) > 10 * trans_b  # mm
    assert rotation_error_deg(lin.T_tool_lidar, truth) > 4 * rot_b  # deg


# --- errors -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    cell, poses = cell_and_poses()
    obs = observations(cell, poses[:8], np.random.default_rng(10), noise_mm=LAMBDA_MM)
    return obs, np.array(cell.T_tool_lidar)


def _with(obs, **kw):
    fields = {"T_base_tool": obs.T_base_tool, "scan": obs.scan, "face": obs.face, "xy_mm": obs.xy_mm, "ray_xy": obs.ray_xy}
    fields.update(kw)
    return PlaneObservations(**fields)


def _keep(obs, keep):
    return PlaneObservations(obs.T_base_tool, obs.scan[keep], obs.face[keep], obs.xy_mm[keep], obs.ray_xy[keep])


def test_bad_observations_raise_clear_errors(small):
    obs, X = small
    keep = (obs.face != 2) | (obs.scan == 3)  # face 2 only in scan 3
    with pytest.raises(RefinementError, match=r"face 2: seen in only 1 scan"):
        solve_joint(_keep(obs, keep), X)
    keep = (obs.face != 1) | (np.arange(obs.scan.size) < np.flatnonzero(obs.face == 1)[2])
    with pytest.raises(RefinementError, match=r"face 1: only 2 points"):
        solve_joint(_keep(obs, keep), X)
    face = obs.face.copy()
    face[0] = 3
    with pytest.raises(RefinementError, match=r"face labels must lie in 0..2"):
        solve_joint(_with(obs, face=face), X)
    T = obs.T_base_tool.copy()
    T[4, 0, 3] = np.nan
    with pytest.raises(RefinementError, match=r"scan 4: T_base_tool holds non-finite"):
        solve_joint(_with(obs, T_base_tool=T), X)
    ray = obs.ray_xy.copy()
    ray[obs.scan == 5] = 0.0
    with pytest.raises(RefinementError, match=r"scan 5: .* not unit vectors"):
        range_residuals(_with(obs, ray_xy=ray), X, fit_planes_tls(obs, X))
    with pytest.raises(RefinementError, match=r"must be PlaneObservations"):
        solve_joint("obs", X)


def test_bad_start_planes_and_options_raise_clear_errors(small):
    obs, X = small
    cases = [
        ({"T_tool_lidar0": np.eye(3)}, r"T_tool_lidar0 must be \(4, 4\)"),
        ({"T_tool_lidar0": np.full((4, 4), np.nan)}, r"T_tool_lidar0 holds non-finite"),
        ({"T_tool_lidar0": np.diag([2.0, 1.0, 1.0, 1.0])}, r"T_tool_lidar0 is not a rigid transform"),
        ({"planes0": np.zeros((2, 4))}, r"planes0 must be \(3, 4\)"),
        ({"planes0": np.full((3, 4), np.inf)}, r"planes0 holds non-finite"),
        ({"planes0": np.zeros((3, 4))}, r"planes0: face 0 has a zero normal"),
        ({"loss": "cauchy"}, r"loss 'cauchy' is not one of linear, huber"),
        ({"sigma_mm": 0.0}, r"sigma_mm must be a finite number > 0"),
        ({"sigma_mm": np.nan}, r"sigma_mm must be a finite number > 0"),
        ({"huber_k": -1.0}, r"huber_k must be a finite number > 0"),
        ({"iterations": -1}, r"iterations must be >= 0"),
        ({"iterations": 2.5}, r"iterations must be an integer"),
        ({"tol": 0.0}, r"tol must be a finite number > 0"),
    ]
    for kw, msg in cases:
        args = {"T_tool_lidar0": X}
        args.update(kw)
        X0 = args.pop("T_tool_lidar0")
        with pytest.raises(RefinementError, match=msg):
            solve_joint(obs, X0, **args)
    assert issubclass(RefinementError, ValueError)


def test_beam_parallel_to_its_plane_is_named(small):
    obs, X = small
    planes = fit_planes_tls(obs, X)
    # Tilt face 0 so that it contains the first point's beam direction (base frame).
    i = 0
    T_bl = obs.T_base_tool[obs.scan[i]] @ X
    u = T_bl[:3, :2] @ obs.ray_xy[i]
    n = np.cross(u, np.cross(planes[obs.face[i], :3], u))
    n /= np.linalg.norm(n)
    P = T_bl[:3, :2] @ obs.xy_mm[i] + T_bl[:3, 3]
    bad = planes.copy()
    bad[obs.face[i]] = (*n, n @ P)
    with pytest.raises(RefinementError, match=rf"scan {obs.scan[i]}: 1 beams run parallel to their face's plane"):
        range_residuals(obs, X, bad)


def test_poses_of_one_orientation_are_reported_singular():
    cell, poses = cell_and_poses()
    rng = np.random.default_rng(11)
    T0 = poses[0]
    shifted = np.array([make_T(T0[:3, :3], T0[:3, 3] + rng.uniform(-40.0, 40.0, 3)) for _ in range(12)])
    obs = observations(cell, shifted, rng, noise_mm=LAMBDA_MM)
    with pytest.raises(RefinementError, match=r"normal equations are singular \(condition number .*\)"):
        solve_joint(obs, np.array(cell.T_tool_lidar))


def test_robust_tail_counts_the_points_beyond_k_robust_sd():
    from cellcal.joint import robust_tail

    rng = np.random.default_rng(7)
    r = rng.normal(0.0, 2.0, 200_000)  # mm
    share, sd = robust_tail(r)
    assert abs(sd - 2.0) < 0.02  # mm: the MAD scale of N(0, 2 mm)
    assert share < 2e-4  # Gaussian: 6.3e-5 beyond 4 sd
    r[:4000] = rng.choice([-1.0, 1.0], 4000) * rng.uniform(10.0, 30.0, 4000)  # 2 % far outliers
    share, sd = robust_tail(r)
    assert abs(share - 0.02) < 0.002 and abs(sd - 2.0) < 0.1  # the outliers do not inflate sd
