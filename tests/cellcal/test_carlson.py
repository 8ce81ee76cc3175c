"""Tests of cellcal.carlson: the comparator of the paper's section 5.1.3 (Carlson et al., IROS 2015).

Scenes come from cellcal.sim (the paper's cell: LMS4121R, 420 mm plates, eqs. 20-21), with the
true face labels (SimCampaign.observations()).
"""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.carlson import fit_planes_pca, refine_carlson
from cellcal.errors import RefinementError
from cellcal.geometry import (
    euler_sum_error_deg,
    exp_so3,
    make_T,
    orthonormalize,
    rotation_error_deg,
    translation_error_mm,
)
from cellcal.observations import PlaneObservations
from cellcal.refine import RefineResult, point_plane_residuals, refine_paper
from cellcal.sim import (
    PAPER_FIXTURE_ERRORS_DEG,
    paper_cell,
    sample_tool_poses,
    simulate_campaign,
)

SQUARE = (0.0, 0.0, 0.0)


def scene(seed, n_poses, plane_error_deg=SQUARE, noise_mm=0.0):
    """(PlaneObservations, cell, rng) of a simulated campaign with true face labels."""
    rng = np.random.default_rng(seed)
    cell = paper_cell("inner", plane_error_deg=plane_error_deg)
    return simulate_campaign(cell, n_poses, rng, noise_mm=noise_mm).observations(), cell, rng


def true_planes_base(cell) -> np.ndarray:
    """(3, 4) the fixture's planes (unit n, d >= 0) in the base frame, mm."""
    R, O = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n = cell.fixture.normals() @ R.T
    d = n @ O
    s = np.where(d < 0, -1.0, 1.0)
    return np.column_stack([n * s[:, None], d * s])


def perturbed(rng, X, rot_deg, trans_mm) -> np.ndarray:
    """X turned by exactly rot_deg about a random axis and moved by exactly trans_mm."""
    w = rng.normal(size=3)
    v = rng.normal(size=3)
    R = exp_so3(w * np.radians(rot_deg) / np.linalg.norm(w)) @ X[:3, :3]
    return make_T(R, X[:3, 3] + v * trans_mm / np.linalg.norm(v))


def errors(T, truth):
    return rotation_error_deg(T, truth), translation_error_mm(T, truth)


def with_points(obs, keep) -> PlaneObservations:
    return PlaneObservations(obs.T_base_tool, obs.scan[keep], obs.face[keep], obs.xy_mm[keep], obs.ray_xy[keep])


# --- convergence ----------------------------------------------------------------------------------


@pytest.mark.parametrize("plane_error_deg", [SQUARE, PAPER_FIXTURE_ERRORS_DEG], ids=["square", "paper-fixture"])
@pytest.mark.parametrize("seed", [0, 1])
def test_noise_free_converges_to_truth(plane_error_deg, seed):
    obs, cell, rng = scene(seed, 20, plane_error_deg)
    X0 = perturbed(rng, cell.T_tool_lidar, 0.5, 5.0)
    # Measured on these four scenes: 77..114 iterations to come within 1e-6 deg / 1e-6 mm of
    # the truth, 106..151 to meet the default tolerances (1e-12 rad, 1e-9 mm); the paper's
    # method needs 15..16 for the latter. 400 is a generous limit.
    res = refine_carlson(obs, X0, iterations=400)
    assert res.converged and res.iterations < 400
    rot_deg, trans_mm = errors(res.T_tool_lidar, cell.T_tool_lidar)
    assert rot_deg < 1e-6 and trans_mm < 1e-6, (rot_deg, trans_mm)  # deg, mm
    # the PCA planes are the fixture's true (non-square) planes: unit normals, d in mm
    assert np.allclose(res.planes, true_planes_base(cell), rtol=0, atol=1e-6)
    assert res.rms_mm < 1e-6
    first = next(k for k, T in enumerate(res.history) if max(errors(T, cell.T_tool_lidar)) < 1e-6)
    assert 10 < first < 200  # linear convergence: not in a handful of steps, not stuck either


def test_start_at_truth_stays_there():
    obs, cell, _ = scene(2, 15, PAPER_FIXTURE_ERRORS_DEG)
    # zero tolerances: never stops early, so all 10 iterations run
    res = refine_carlson(obs, cell.T_tool_lidar, iterations=10, tol_rot_rad=0.0, tol_trans_mm=0.0)
    assert res.iterations == 10 and not res.converged
    for T in res.history:
        rot_deg, trans_mm = errors(T, cell.T_tool_lidar)
        assert rot_deg < 1e-9 and trans_mm < 1e-8  # deg, mm
    assert np.allclose(res.planes, true_planes_base(cell), rtol=0, atol=1e-8)


def test_one_iteration_matches_dense_per_point_least_squares():
    """The grouped PCA and solves reproduce Carlson's steps written out per point."""
    obs, cell, rng = scene(3, 15, PAPER_FIXTURE_ERRORS_DEG, noise_mm=2.0)
    X0 = perturbed(rng, cell.T_tool_lidar, 0.3, 4.0)
    res = refine_carlson(obs, X0, iterations=1)

    P = obs.points_base(X0)
    normals, d = [], []
    for j in range(3):
        Pj = P[obs.face == j]
        mu = Pj.mean(axis=0)
        n = np.linalg.eigh(np.cov(Pj.T))[1][:, 0]
        n = n if n @ mu >= 0 else -n
        normals.append(n)
        d.append(n @ mu)
    normals, d = np.array(normals), np.array(d)
    n_pt = normals[obs.face]
    R_bt = obs.T_base_tool[obs.scan, :3, :3]
    t_bt = obs.T_base_tool[obs.scan, :3, 3]
    m = np.einsum("pji,pj->pi", R_bt, n_pt)  # n_j^T R_bt^k
    px, py = obs.xy_mm.T
    A = np.column_stack([m * px[:, None], m * py[:, None], m])
    b = d[obs.face] - np.einsum("pi,pi->p", n_pt, t_bt)
    w = np.linalg.lstsq(A, b, rcond=None)[0]
    R = orthonormalize(np.column_stack([w[0:3], w[3:6], np.cross(w[0:3], w[3:6])]))
    b3 = b - np.einsum("pi,pi->p", m, obs.xy_mm @ R[:, :2].T)
    t = np.linalg.lstsq(m, b3, rcond=None)[0]

    assert np.allclose(res.T_tool_lidar[:3, :3], R, rtol=0, atol=1e-10)
    assert np.allclose(res.T_tool_lidar[:3, 3], t, rtol=0, atol=1e-7)  # mm
    assert np.allclose(res.planes[:, :3], normals, rtol=0, atol=1e-10)
    assert np.allclose(res.planes[:, 3], d, rtol=0, atol=1e-7)  # mm
    dense = point_plane_residuals(obs, res.T_tool_lidar, np.column_stack([normals, d]))
    assert res.rms_mm == pytest.approx(np.sqrt(np.mean(dense**2)), rel=1e-9)


def test_noisy_accuracy_against_the_paper_method():
    """lambda = 2 mm uniform, the same 50 poses in 10 noise draws, start 0.1 deg / 1 mm off
    (what the corner + AX = XB start gives in this cell: 0.03..0.12 deg, 0.07..1.3 mm),
    1000 iterations of both methods, as in the paper's Table 2.

    Measured here (mean over the 10 draws): Carlson 0.0027 deg geodesic / 0.0040 deg Euler sum /
    0.057 mm, the paper's method 0.0028 deg / 0.0040 deg / 0.063 mm. The paper reports Carlson
    better in both (0.0071 vs 0.0088 deg, 0.180 vs 0.253 mm); in this simulation the two
    rotations agree within a few per cent and only the translation is a little better.
    Both stop on the default tolerances long before 1000 iterations (Carlson 107..145, the
    paper's method 15..17), so the result is the 1000-iteration one. Carlson reaches 0.01 deg
    (Euler sum) / 1 mm after 1..4 iterations, not the paper's 300..350.
    """
    cell = paper_cell("inner")
    truth = cell.T_tool_lidar
    rng = np.random.default_rng(2024)
    poses = sample_tool_poses(cell, 50, rng)
    carlson, paper, reach = [], [], []
    for _ in range(10):
        obs = simulate_campaign(cell, 50, rng, noise_mm=2.0, T_base_tool=poses).observations()
        X0 = perturbed(rng, truth, 0.1, 1.0)
        rc = refine_carlson(obs, X0, iterations=1000)
        rp = refine_paper(obs, X0, iterations=1000)
        assert rc.converged and rp.converged
        carlson.append((*errors(rc.T_tool_lidar, truth), euler_sum_error_deg(rc.T_tool_lidar, truth)))
        paper.append((*errors(rp.T_tool_lidar, truth), euler_sum_error_deg(rp.T_tool_lidar, truth)))
        reach.append(next(k for k, T in enumerate(rc.history)
                          if euler_sum_error_deg(T, truth) < 0.01 and translation_error_mm(T, truth) < 1.0))
    c_rot, c_trans, c_euler = np.mean(carlson, axis=0)
    p_rot, p_trans, p_euler = np.mean(paper, axis=0)
    # both well inside the paper's own figures (0.0088 deg Euler sum, 0.253 mm)
    assert c_euler < 0.0088 and c_trans < 0.253 and p_euler < 0.0088 and p_trans < 0.253
    # the measured relation: translation at or below the paper method's, rotation within 10 %
    assert c_trans <= p_trans, (c_trans, p_trans)  # mm
    assert abs(c_rot - p_rot) <= 0.10 * p_rot and abs(c_euler - p_euler) <= 0.10 * p_euler
    # from a start this close, a few iterations suffice for 0.01 deg / 1 mm (measured 1..4)
    assert max(reach) <= 6, reach


# --- bookkeeping: history, callback, stopping -------------------------------------------------------


@pytest.fixture(scope="module")
def noisy_scene():
    obs, cell, rng = scene(4, 20, PAPER_FIXTURE_ERRORS_DEG, noise_mm=1.0)
    return obs, cell, perturbed(rng, cell.T_tool_lidar, 0.3, 4.0)


def test_history_and_callback(noisy_scene):
    obs, cell, X0 = noisy_scene
    calls = []
    res = refine_carlson(obs, X0, iterations=5, callback=lambda k, T: calls.append((k, T)))
    assert isinstance(res, RefineResult)
    assert res.iterations == 5 and len(res.history) == 6 and not res.converged
    assert np.array_equal(res.history[0], X0)
    assert [k for k, _ in calls] == [1, 2, 3, 4, 5]
    for k, T in calls:
        assert np.array_equal(T, res.history[k])
    assert np.array_equal(res.history[-1], res.T_tool_lidar)
    assert all(T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12) for T in res.history)
    # the start was 0.3 deg / 4 mm off; every later estimate is nearer
    assert all(errors(T, cell.T_tool_lidar)[0] < 0.3 and errors(T, cell.T_tool_lidar)[1] < 4.0 for T in res.history[1:])


def test_callback_gets_a_copy(noisy_scene):
    obs, _, X0 = noisy_scene
    res = refine_carlson(obs, X0, iterations=2, callback=lambda k, T: T.fill(0.0))
    assert all(np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) for T in res.history)


def test_loose_tolerance_stops_early(noisy_scene):
    obs, _, X0 = noisy_scene
    tol_rot, tol_trans = 1e-5, 1e-3  # rad, mm
    res = refine_carlson(obs, X0, iterations=300, tol_rot_rad=tol_rot, tol_trans_mm=tol_trans)
    assert res.converged and 2 < res.iterations < 300
    last, before, before2 = res.history[-1], res.history[-2], res.history[-3]
    assert rotation_error_deg(last, before) < np.degrees(tol_rot) and translation_error_mm(last, before) < tol_trans
    assert rotation_error_deg(before, before2) >= np.degrees(tol_rot) or translation_error_mm(before, before2) >= tol_trans


def test_zero_iterations_returns_start_with_pca_planes(noisy_scene):
    obs, cell, X0 = noisy_scene
    res = refine_carlson(obs, X0, iterations=0)
    assert res.iterations == 0 and not res.converged
    assert np.array_equal(res.T_tool_lidar, X0) and len(res.history) == 1
    assert np.allclose(res.planes, fit_planes_pca(obs.points_base(X0), obs.face, 3), rtol=0, atol=1e-8)
    assert np.allclose(np.linalg.norm(res.planes[:, :3], axis=1), 1.0)
    # planes fitted at a start 0.3 deg / 4 mm off still lie within 2 deg of the true ones
    true = true_planes_base(cell)
    assert np.all(np.sum(res.planes[:, :3] * true[:, :3], axis=1) > np.cos(np.radians(2.0)))


# --- fit_planes_pca -------------------------------------------------------------------------------


def test_fit_planes_pca_recovers_true_planes():
    obs, cell, _ = scene(5, 10, PAPER_FIXTURE_ERRORS_DEG)
    planes = fit_planes_pca(obs.points_base(cell.T_tool_lidar), obs.face, 3)
    assert planes.shape == (3, 4) and np.all(planes[:, 3] >= 0)
    assert np.allclose(planes, true_planes_base(cell), rtol=0, atol=1e-8)  # unit n, d in mm


# --- errors ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean_scene():
    obs, cell, _ = scene(7, 10)
    return obs, cell.T_tool_lidar


def test_face_with_two_points_is_refused(clean_scene):
    obs, X = clean_scene
    on_face1 = np.flatnonzero(obs.face == 1)
    keep = np.ones(obs.face.size, bool)
    keep[on_face1[2:]] = False
    with pytest.raises(RefinementError, match=r"face 1: only 2 points"):
        refine_carlson(with_points(obs, keep), X)
    with pytest.raises(RefinementError, match=r"face 1: only 2 points"):
        fit_planes_pca(obs.points_base(X)[keep], obs.face[keep], 3)


def test_non_finite_input_is_refused(clean_scene):
    obs, X = clean_scene
    bad = PlaneObservations(obs.T_base_tool, obs.scan, obs.face, obs.xy_mm.copy(), obs.ray_xy)
    bad.xy_mm[7, 0] = np.nan
    with pytest.raises(RefinementError, match=rf"scan {obs.scan[7]}: 1 non-finite points"):
        refine_carlson(bad, X)
    T = obs.T_base_tool.copy()
    T[4, 0, 3] = np.inf
    with pytest.raises(RefinementError, match="scan 4: T_base_tool holds non-finite"):
        refine_carlson(PlaneObservations(T, obs.scan, obs.face, obs.xy_mm, obs.ray_xy), X)
    X0 = X.copy()
    X0[1, 3] = np.nan
    with pytest.raises(RefinementError, match="T_tool_lidar0 holds non-finite"):
        refine_carlson(obs, X0)
    pts = obs.points_base(X)
    pts[3, 2] = np.nan
    with pytest.raises(RefinementError, match="points_base: 1 non-finite"):
        fit_planes_pca(pts, obs.face, 3)


def test_bad_arguments_are_refused(clean_scene):
    obs, X = clean_scene
    with pytest.raises(RefinementError, match="iterations must be >= 0, got -1"):
        refine_carlson(obs, X, iterations=-1)
    with pytest.raises(RefinementError, match="iterations must be an integer"):
        refine_carlson(obs, X, iterations=2.5)
    with pytest.raises(RefinementError, match="not a rigid transform"):
        refine_carlson(obs, np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(RefinementError, match=r"must be \(4, 4\)"):
        refine_carlson(obs, np.eye(3))
    with pytest.raises(RefinementError, match="only 1 scan"):
        refine_carlson(obs.subset([3]), X)


def test_face_seen_in_one_scan_has_no_pca_plane(clean_scene):
    obs, X = clean_scene
    # face 2 keeps only the (collinear, noise-free) points of scan 0: a line fixes no plane
    keep = (obs.face != 2) | (obs.scan == 0)
    with pytest.raises(RefinementError, match=r"stage 1 \(PCA plane of face 2\): points on a line, rank-deficient "
                                              r"\(condition number"):
        refine_carlson(with_points(obs, keep), X)
    sub = with_points(obs, keep)
    with pytest.raises(RefinementError, match=r"PCA plane of face 2: points on a line"):
        fit_planes_pca(sub.points_base(X), sub.face, 3)


def test_two_faces_without_rotations_make_stage_2_rank_deficient(clean_scene):
    # Two faces seen from one orientation give only two distinct tool-frame normals, so r1, r2
    # and t along their common perpendicular do not enter the relaxed system. The rank depends
    # only on the poses' rotations and the points, so copying one rotation to every pose is enough.
    obs, X = clean_scene
    T = obs.T_base_tool.copy()
    T[:, :3, :3] = T[0, :3, :3]
    two = with_points(PlaneObservations(T, obs.scan, obs.face, obs.xy_mm, obs.ray_xy), obs.face < 2)
    with pytest.raises(RefinementError, match=r"stage 2 \(relaxed rotation and translation\): rank-deficient system"):
        refine_carlson(two, X)
