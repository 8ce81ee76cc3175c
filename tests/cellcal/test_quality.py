"""Tests of cellcal.quality: covariance, the best-achievable bound, expected errors in the paper's
metrics, and the observability warnings, on the simulated paper cell (cellcal.sim)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from cellcal import quality
from cellcal.errors import CalibrationError
from cellcal.geometry import euler_sum_error_deg, exp_so3, make_T, rotation_error_deg
from cellcal.joint import jacobian, solve_joint
from cellcal.observations import PlaneObservations
from cellcal.quality import (
    CONDITION_LIMIT,
    Uncertainty,
    bound,
    expected_paper_errors,
    fixed_point_uncertainty,
    marginal_information,
    observability_warnings,
    reference_point_mm,
    scalar_errors,
    sigma_from_uniform,
    uncertainty,
)
from cellcal.sim import paper_cell, sample_tool_poses, simulate_campaign

SIGMA_MM = 2.0 / np.sqrt(3.0)


@cache
def cell_and_poses(n=50, seed=3):
    cell = paper_cell()
    return cell, sample_tool_poses(cell, n, np.random.default_rng(seed))


def true_planes(cell) -> np.ndarray:
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n = cell.fixture.normals() @ R.T
    return np.column_stack([n, n @ t])


def observations(cell, poses, seed, noise_mm=0.0) -> PlaneObservations:
    rng = np.random.default_rng(seed)
    return simulate_campaign(cell, len(poses), rng, noise_mm=noise_mm, T_base_tool=poses).observations()


def information(cell, poses, seed=0) -> np.ndarray:
    """(15, 15) J^T J of the range residuals at the truth, per unit range variance."""
    J = jacobian(observations(cell, poses, seed), np.array(cell.T_tool_lidar), true_planes(cell))
    return J.T @ J


def pivoted(T0, rotvecs_rad, pivot_tool_mm):
    """Flange poses T0 @ (turn by each rotation vector about the tool-frame point pivot)."""
    out = []
    for w in rotvecs_rad:
        R = exp_so3(w)
        out.append(T0 @ make_T(R, pivot_tool_mm - R @ pivot_tool_mm))
    return np.array(out)


# --- small pieces -----------------------------------------------------------------------------


def test_sigma_from_uniform_is_the_sd_of_uniform_noise():
    draws = np.random.default_rng(0).uniform(-2.0, 2.0, 1_000_000)
    assert sigma_from_uniform(2.0) == pytest.approx(draws.std(), rel=5e-3)  # sample sd to ~0.1 %
    assert sigma_from_uniform(0.0) == 0.0
    with pytest.raises(CalibrationError, match="lam_mm must be a finite number >= 0"):
        sigma_from_uniform(-1.0)


def test_marginal_information_is_the_inverse_of_the_covariance_block():
    cell, poses = cell_and_poses()
    info = information(cell, poses)
    cov_block = np.linalg.inv(info)[:6, :6]
    np.testing.assert_allclose(marginal_information(info), np.linalg.inv(cov_block), rtol=1e-6)
    six = marginal_information(info)
    np.testing.assert_array_equal(marginal_information(six), six)  # already marginal


def test_scalar_errors_are_rms_errors():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    D = np.diag([3e-5] * 3 + [0.1] * 3)  # rad, mm
    cov = D @ (A @ A.T / 6.0) @ D
    rot_deg, trans_mm = scalar_errors(cov)
    # Monte Carlo: RMS geodesic angle of exp(dw) and RMS |dt|
    e = rng.multivariate_normal(np.zeros(6), cov, size=20000)
    R0 = np.eye(3)
    geo = np.array([rotation_error_deg(exp_so3(w) @ R0, R0) for w in e[:2000, :3]])
    assert rot_deg == pytest.approx(np.sqrt(np.mean(geo**2)), rel=0.05)  # 2000 draws: ~2 % se
    assert trans_mm == pytest.approx(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, axis=1))), rel=0.02)  # ~0.6 % se


@pytest.mark.parametrize("R_true", [np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), None],
                         ids=["paper-rotation", "random-rotation"])
def test_expected_paper_errors_match_a_monte_carlo_of_the_metrics(R_true):
    rng = np.random.default_rng(2)
    random_rotation = R_true is None
    if random_rotation:
        R_true = exp_so3(rng.normal(size=3))
    # Anisotropic and correlated, so that the frame of dw matters.
    L = np.array([[3e-5, 0, 0], [2e-5, 1e-5, 0], [-1e-5, 0.5e-5, 0.5e-5]])
    cov = np.zeros((6, 6))
    cov[:3, :3] = L @ L.T
    cov[3:, 3:] = np.diag([0.04, 0.01, 0.0025])
    E_R, E_T = expected_paper_errors(cov, R_true, np.random.default_rng(3))
    e = rng.multivariate_normal(np.zeros(6), cov, size=4000)
    er = np.array([euler_sum_error_deg(exp_so3(w) @ R_true, R_true) for w in e[:, :3]])
    et = np.linalg.norm(e[:, 3:], axis=1)
    assert E_R == pytest.approx(er.mean(), abs=3 * er.std() / np.sqrt(er.size))  # deg, 3 s.e.
    assert E_T == pytest.approx(et.mean(), abs=3 * et.std() / np.sqrt(et.size))  # mm, 3 s.e.
    if random_rotation:
        # The frame matters: dw taken in the lidar frame (right perturbation) gives another E_R.
        # (For the paper's R, a permutation with zero pitch, both frames happen to agree.)
        er_wrong = np.array([euler_sum_error_deg(R_true @ exp_so3(w), R_true) for w in e[:, :3]])
        assert abs(E_R - er_wrong.mean()) > 5 * er.std() / np.sqrt(er.size)


# --- the delta method of an iterated estimator ------------------------------------------------


def linear_iteration(T_star, rho, B):
    """A toy estimator's iteration with a known answer: in quality's parameters about T_star,
    F(X, dr) = T_star + rho (X - T_star) + B dr (exactly linear), so its fixed point moves by
    (I - rho)^-1 B dr and an estimate X lies -(X - T_star) from it."""

    def step(X, dr=None):
        d = np.r_[quality._difference(X, T_star)]
        v = rho @ d + (0.0 if dr is None else B @ dr)
        return quality._moved(T_star, v)

    return step


def test_fixed_point_covariance_and_remainder_of_a_known_linear_iteration():
    rng = np.random.default_rng(7)
    T_star = make_T(exp_so3(np.array([0.3, -0.2, 1.0])), np.array([110.0, -160.0, 130.0]))
    # Mixed within the rotations and within the translations (a rotation fed by millimetres
    # would not stay small enough for the test's tolerances); contraction 0.9.
    Q = np.zeros((6, 6))
    Q[:3, :3], Q[3:, 3:] = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
    rho = Q @ np.diag([0.9, 0.5, 0.2, 0.8, 0.3, 0.1]) @ Q.T
    B = rng.normal(size=(6, 400)) * np.r_[np.full(3, 1e-5), np.full(3, 1e-2)][:, None]  # rad, mm per mm
    step = linear_iteration(T_star, rho, B)
    X = quality._moved(T_star, np.r_[2e-4, -1e-4, 3e-4, 0.5, -0.2, 0.1])
    info = information(*cell_and_poses())
    u = fixed_point_uncertainty(step, 400, X, info, 1.5, probes=4000)
    A = np.linalg.inv(np.eye(6) - rho)
    want = 1.5**2 * A @ B @ B.T @ A.T
    # 4000 random-sign probes: each variance to ~2.2 % (sqrt(2 / 4000)); 10 % is 4.5 of those.
    np.testing.assert_allclose(np.diag(u.covariance), np.diag(want), rtol=0.10)
    # The toy is linear in the parameters about T_star, the delta method in those about X: 3e-4
    # rad apart, rotations compose differently by ~1e-4 of a step (hence 1e-4 and 1e-3 here).
    assert u.basis == "fixed point" and u.contraction == pytest.approx(0.9, abs=1e-4)
    np.testing.assert_allclose(u.remainder, -quality._difference(X, T_star), rtol=1e-3, atol=1e-9)
    # Same data, same seed: the same covariance (no hidden random state).
    again = fixed_point_uncertainty(step, 400, X, info, 1.5, probes=4000)
    np.testing.assert_array_equal(again.covariance, u.covariance)


def test_an_iteration_that_does_not_contract_has_no_covariance():
    T_star = make_T(np.eye(3), np.array([1.0, 2.0, 3.0]))
    rho = np.diag([1.2, 0.5, 0.5, 0.5, 0.5, 0.5])
    step = linear_iteration(T_star, rho, np.ones((6, 50)) * 1e-3)
    u = fixed_point_uncertainty(step, 50, T_star, information(*cell_and_poses()), 1.0, probes=16)
    assert u.contraction == pytest.approx(1.2, abs=1e-6)
    assert np.all(np.isinf(u.sd_rot_deg)) and np.all(np.isinf(u.sd_trans_mm))
    with pytest.raises(CalibrationError, match="probes must be a whole number >= 12"):
        fixed_point_uncertainty(step, 50, T_star, information(*cell_and_poses()), 1.0, probes=3)


# --- uncertainty and bound --------------------------------------------------------------------


def test_bound_is_sigma_squared_times_the_inverse_information():
    cell, poses = cell_and_poses()
    info = information(cell, poses)
    b = bound(observations(cell, poses, 0), np.array(cell.T_tool_lidar), true_planes(cell), SIGMA_MM)
    assert isinstance(b, Uncertainty)
    cov = SIGMA_MM**2 * np.linalg.inv(info)[:6, :6]
    np.testing.assert_allclose(b.covariance, cov, rtol=1e-6)
    np.testing.assert_allclose(b.sd_rot_deg, np.degrees(np.sqrt(np.diag(cov)[:3])), rtol=1e-6)
    np.testing.assert_allclose(b.sd_trans_mm, np.sqrt(np.diag(cov)[3:]), rtol=1e-6)
    np.testing.assert_allclose(np.diag(b.correlation), 1.0)
    np.testing.assert_allclose(b.correlation, cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov))), atol=1e-9)
    # Linear in sigma.
    b2 = uncertainty(info, 2 * SIGMA_MM)
    np.testing.assert_allclose(b2.sd_trans_mm, 2 * b.sd_trans_mm, rtol=1e-9)


def test_bound_from_noisy_readings_equals_the_noise_free_one():
    """The Jacobian is taken at each reading moved along its beam onto its plane, so at the true
    parameters a noisy campaign gives the bound of its noise-free geometry."""
    cell, poses = cell_and_poses()
    truth, planes = np.array(cell.T_tool_lidar), true_planes(cell)
    clean = observations(cell, poses, 5)
    noisy = observations(cell, poses, 5, noise_mm=2.0)
    if clean.scan.size != noisy.scan.size:
        pytest.skip("a reading left the working range with noise")  # not with this seed
    b0 = bound(clean, truth, planes, SIGMA_MM)
    b1 = bound(noisy, truth, planes, SIGMA_MM)
    np.testing.assert_allclose(b1.covariance, b0.covariance, rtol=1e-6, atol=1e-12)


def test_uncertainty_of_a_solve_uses_its_sigma_hat():
    cell, poses = cell_and_poses()
    obs = observations(cell, poses, 6, noise_mm=2.0)
    r = solve_joint(obs, np.array(cell.T_tool_lidar))
    u = uncertainty(r)
    assert u.sigma_mm == r.sigma_hat_mm
    np.testing.assert_allclose(u.covariance, uncertainty(r.information, r.sigma_hat_mm).covariance)
    np.testing.assert_allclose(uncertainty(r, 1.0).covariance, u.covariance / r.sigma_hat_mm**2, rtol=1e-9)
    # ... and is close to the bound at the truth (same poses and noise level)
    b = bound(obs, np.array(cell.T_tool_lidar), true_planes(cell), r.sigma_hat_mm)
    np.testing.assert_allclose(u.sd_trans_mm, b.sd_trans_mm, rtol=0.02)
    np.testing.assert_allclose(u.sd_rot_deg, b.sd_rot_deg, rtol=0.02)


# --- observability ----------------------------------------------------------------------------


def test_a_varied_pose_set_gives_no_warnings():
    cell, poses = cell_and_poses()
    info = information(cell, poses)
    u = uncertainty(info, SIGMA_MM, R_tool_lidar=cell.T_tool_lidar)
    assert u.warnings == ()
    assert u.condition_number < CONDITION_LIMIT
    assert observability_warnings(info) == []
    assert observability_warnings(covariance=u.covariance) == []


def test_reference_point_is_the_best_fixed_point_near_the_scanned_region():
    cell, poses = cell_and_poses()
    obs = observations(cell, poses, 0)
    X = np.array(cell.T_tool_lidar)
    info = information(cell, poses)
    c = reference_point_mm(info)
    cov = np.linalg.inv(marginal_information(info))

    def trace_var(p):  # tr Var of the shift dt - p x dw of tool point p
        K = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        A = np.hstack([-K, np.eye(3)])
        return np.trace(A @ cov @ A.T)

    for step in np.vstack([np.eye(3), -np.eye(3)]) * 20.0:  # mm
        assert trace_var(c + step) > trace_var(c)
    centroid = (np.column_stack([obs.xy_mm, np.zeros(obs.scan.size)]) @ X[:3, :3].T + X[:3, 3]).mean(axis=0)
    assert np.linalg.norm(c - centroid) < 0.3 * np.linalg.norm(centroid - X[:3, 3])


def test_poses_of_one_orientation_leave_the_translation_undetermined():
    cell, poses = cell_and_poses()
    rng = np.random.default_rng(7)
    T0 = poses[0]
    shifted = np.array([make_T(T0[:3, :3], T0[:3, 3] + rng.uniform(-40.0, 40.0, 3)) for _ in range(12)])
    u = uncertainty(information(cell, shifted), SIGMA_MM, R_tool_lidar=cell.T_tool_lidar)
    assert np.all(np.isinf(u.sd_trans_mm))
    assert np.all(np.isfinite(u.sd_rot_deg))
    assert u.condition_number == np.inf
    text = "\n".join(u.warnings)
    assert "3 combinations of the six parameters undetermined" in text
    for axis in "xyz":
        assert f"translation along tool {axis}" in text
    assert "rotation about" not in text
    assert "turn the tool about" in text


@pytest.mark.parametrize("axis", [0, 2])
def test_turning_about_one_tool_axis_names_that_axis(axis):
    cell, poses = cell_and_poses()
    X = np.array(cell.T_tool_lidar)
    rotvecs = np.outer(np.radians(np.linspace(-10.0, 10.0, 12)), np.eye(3)[axis])
    turned = pivoted(poses[0], rotvecs, X[:3, 3])  # about the lidar's origin
    u = uncertainty(information(cell, turned), SIGMA_MM, R_tool_lidar=X)
    name = "xyz"[axis]
    assert np.isinf(u.sd_trans_mm[axis])
    text = "\n".join(u.warnings)
    assert f"translation along tool {name}" in text and "is not determined" in text
    others = " and ".join(f"tool {o}" for o in "xyz" if o != name)
    assert f"turn the tool about {others}" in text
    # The axes the poses do turn the tool's other axes about stay determined.
    assert all(f"translation along tool {o} " not in text for o in "xyz" if o != name)


def test_nearly_one_axis_poses_give_a_poor_condition_warning_naming_the_weak_direction():
    cell, poses = cell_and_poses()
    X = np.array(cell.T_tool_lidar)
    rng = np.random.default_rng(8)
    rotvecs = np.outer(np.radians(np.linspace(-12.0, 12.0, 20)), [1.0, 0.0, 0.0]) + np.radians(0.3) * rng.normal(
        size=(20, 3)
    )
    info = information(cell, pivoted(poses[0], rotvecs, X[:3, 3]))
    u = uncertainty(info, SIGMA_MM, R_tool_lidar=X)
    assert np.isfinite(u.condition_number) and u.condition_number > CONDITION_LIMIT
    poor = [w for w in u.warnings if "determine the parameters poorly" in w]
    assert len(poor) == 1
    assert "weakest direction is mostly translation along tool x (the scan plane's normal)" in poor[0]
    assert "turn the tool about tool y and tool z" in poor[0]
    # Scale-free: the covariance (any sigma) gives the same warnings as the information.
    assert observability_warnings(covariance=u.covariance, R_tool_lidar=X) == list(u.warnings)
    # Without the rotation the warnings name tool axes only.
    assert "scan plane" not in " ".join(observability_warnings(info))


def test_few_poses_warn_about_a_correlated_pair():
    cell, poses = cell_and_poses()
    u = uncertainty(information(cell, poses[:5]), SIGMA_MM)
    pairs = [w for w in u.warnings if "correlated" in w]
    assert pairs, u.warnings
    # the pair named is one the covariance (referred to the reference point) really correlates
    assert all("hardly tell them apart" in w for w in pairs)


# --- errors -----------------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    cell, poses = cell_and_poses()
    info = information(cell, poses)
    with pytest.raises(CalibrationError, match="sigma_mm is required"):
        uncertainty(info)
    with pytest.raises(CalibrationError, match="sigma_mm must be a finite number > 0"):
        uncertainty(info, -1.0)
    with pytest.raises(CalibrationError, match=r"information must be a square \(n, n\) matrix"):
        uncertainty(np.eye(4), 1.0)
    with pytest.raises(CalibrationError, match="information holds non-finite"):
        uncertainty(np.full((15, 15), np.nan), 1.0)
    asym = info.copy()
    asym[0, 1] += 1.0 + abs(asym[0, 1])
    with pytest.raises(CalibrationError, match="information is not symmetric"):
        uncertainty(asym, 1.0)
    with pytest.raises(CalibrationError, match="length_mm must be a finite number > 0"):
        uncertainty(info, 1.0, length_mm=0.0)
    with pytest.raises(CalibrationError, match="exactly one of information and covariance"):
        observability_warnings()
    with pytest.raises(CalibrationError, match="exactly one of information and covariance"):
        observability_warnings(info, covariance=np.eye(6))
    with pytest.raises(CalibrationError, match=r"cov6 must be \(6, 6\)"):
        scalar_errors(np.eye(5))
    with pytest.raises(CalibrationError, match="cov6 holds non-finite values"):
        expected_paper_errors(np.full((6, 6), np.inf), np.eye(3), np.random.default_rng(0))
    with pytest.raises(CalibrationError, match="rng must be a numpy.random.Generator"):
        expected_paper_errors(np.eye(6), np.eye(3), 0)
    assert issubclass(CalibrationError, ValueError)
