"""Tests of cellcal.refine: the paper's three-stage plane refinement (section 4).

The scenes come from a small generator in this file: three planes through a common vertex in
the base frame (orthogonal or not), a lidar inside the corner at 0.4..1.1 m from each plane with
its scan plane tilted at random, beams every 0.6 deg over the full circle, each beam ending on
the first plane it meets; ranges 0.4..3 m, about 600 points per scan.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.errors import RefinementError
from cellcal.geometry import exp_so3, inv_T, make_T, rotation_error_deg, translation_error_mm
from cellcal.observations import PlaneObservations
from cellcal.refine import RefineResult, fit_planes_paper, point_plane_residuals, refine_paper

X_TRUE = make_T(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), [110.0, -160.0, 130.0])
R_BASE_CORNER = np.diag([-1.0, -1.0, 1.0])
O_BASE = np.array([2540.0, 1590.0, -930.0])  # fixture vertex in the base frame, mm
ORTHOGONAL = (90.0, 90.0, 90.0)
PAPER_FIXTURE = (89.51, 88.70, 89.59)  # angles between the normals of faces (1,2), (1,3), (2,3), deg


def corner_normals(angles_deg) -> np.ndarray:
    """(3, 3) unit normals (rows) in the corner frame with the given pairwise angles (deg)."""
    a12, a13, a23 = np.radians(angles_deg)
    n1 = np.array([0.0, 0.0, 1.0])
    n2 = np.array([0.0, np.sin(a12), np.cos(a12)])
    z = np.cos(a13)
    y = (np.cos(a23) - z * np.cos(a12)) / np.sin(a12)
    return np.stack([n1, n2, np.array([np.sqrt(1.0 - y * y - z * z), y, z])])


def make_scene(rng, n_poses, angles_deg=ORTHOGONAL, noise_mm=0.0, fixed_orientation=False):
    """(PlaneObservations, (3, 4) true planes (n, d) in the base frame with d > 0) of a scene.

    noise_mm: half-width lambda of the uniform range noise U[-lambda, lambda] along each ray.
    fixed_orientation: every pose has the same orientation (pure translations between poses).
    """
    n_loc = corner_normals(angles_deg)
    n_base = n_loc @ R_BASE_CORNER.T
    d_base = n_base @ O_BASE
    planes = np.column_stack([n_base, d_base]) * np.sign(d_base)[:, None]
    theta = np.radians(np.arange(0.0, 360.0, 0.6))
    u = np.column_stack([np.cos(theta), np.sin(theta)])
    R_fixed = _scan_frame(rng)
    T_base_tool, scan, face, xy, ray = [], [], [], [], []
    while len(T_base_tool) < n_poses:
        c = rng.uniform(400.0, 1100.0, 3)  # lidar centre in the corner frame, mm
        R_loc = R_fixed if fixed_orientation else _scan_frame(rng)
        # range along each beam to each plane n . p = 0 (corner frame); the beam ends on the nearest
        with np.errstate(divide="ignore"):
            r = -(n_loc @ c)[:, None] / ((n_loc @ R_loc[:, :2]) @ u.T)
        r[~(r > 0)] = np.inf
        hit = np.argmin(r, axis=0)
        rng_mm = r[hit, np.arange(u.shape[0])]
        keep = rng_mm < 3000.0
        if np.bincount(hit[keep], minlength=3).min() < 20:
            continue
        ranges = rng_mm[keep] + rng.uniform(-noise_mm, noise_mm, keep.sum())
        T_base_lidar = make_T(R_BASE_CORNER @ R_loc, R_BASE_CORNER @ c + O_BASE)
        scan.append(np.full(keep.sum(), len(T_base_tool)))
        T_base_tool.append(T_base_lidar @ inv_T(X_TRUE))
        face.append(hit[keep])
        xy.append(ranges[:, None] * u[keep])
        ray.append(u[keep])
    obs = PlaneObservations(
        np.stack(T_base_tool), np.concatenate(scan), np.concatenate(face), np.concatenate(xy), np.concatenate(ray)
    )
    return obs, planes


def _scan_frame(rng) -> np.ndarray:
    """(3, 3) lidar axes in the corner frame: scan-plane normal near (1, 1, 1), random heading."""
    m = np.array([1.0, 1.0, 1.0]) + rng.normal(0.0, 0.5, 3)
    m /= np.linalg.norm(m)
    x = np.cross(m, rng.normal(size=3))
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(m, x), m])


def perturbed(rng, X, rot_deg, trans_mm) -> np.ndarray:
    """X turned by exactly rot_deg about a random axis and moved by exactly trans_mm."""
    w = rng.normal(size=3)
    v = rng.normal(size=3)
    return make_T(exp_so3(w * np.radians(rot_deg) / np.linalg.norm(w)) @ X[:3, :3], X[:3, 3] + v * trans_mm / np.linalg.norm(v))


def errors(T):
    return rotation_error_deg(T, X_TRUE), translation_error_mm(T, X_TRUE)


def with_points(obs, keep) -> PlaneObservations:
    return PlaneObservations(obs.T_base_tool, obs.scan[keep], obs.face[keep], obs.xy_mm[keep], obs.ray_xy[keep])


# --- the generator itself ----------------------------------------------------------------------


def test_generator_points_lie_on_their_planes():
    obs, planes = make_scene(np.random.default_rng(0), 20, PAPER_FIXTURE)
    n = planes[:, :3]
    angles = np.degrees(np.arccos([n[0] @ n[1], n[0] @ n[2], n[1] @ n[2]]))
    # sign flips to d > 0 may turn an angle a into 180 - a
    assert np.allclose(np.minimum(angles, 180 - angles), [89.51, 88.70, 89.59], atol=1e-9)
    res = point_plane_residuals(obs, X_TRUE, planes)
    assert np.max(np.abs(res)) < 1e-9  # mm
    assert np.bincount(obs.face).min() >= 20 * 20


# --- convergence --------------------------------------------------------------------------------


@pytest.mark.parametrize("angles", [ORTHOGONAL, PAPER_FIXTURE])
@pytest.mark.parametrize("seed", [0, 1])
def test_noise_free_converges_to_truth(angles, seed):
    rng = np.random.default_rng(seed)
    obs, planes = make_scene(rng, 30, angles)
    X0 = perturbed(rng, X_TRUE, 0.5, 5.0)
    # The alternation converges linearly; these scenes need 60..170 iterations to meet the
    # default tolerances (1e-12 rad, 1e-9 mm), so 400 is a generous limit.
    res = refine_paper(obs, X0, iterations=400)
    assert res.converged and res.iterations < 400
    rot_deg, trans_mm = errors(res.T_tool_lidar)
    assert rot_deg < 1e-6 and trans_mm < 1e-6, (rot_deg, trans_mm)
    assert np.allclose(res.planes, planes, rtol=0, atol=1e-6)  # unit normals and d in mm
    assert res.rms_mm < 1e-6
    # points it was refined on agree with the returned planes as well as with the true ones
    assert np.max(np.abs(point_plane_residuals(obs, res.T_tool_lidar, res.planes))) < 1e-5  # mm


def test_start_at_truth_stays_there():
    obs, planes = make_scene(np.random.default_rng(2), 25, PAPER_FIXTURE)
    # zero tolerances: never stops early, so all 20 iterations run
    res = refine_paper(obs, X_TRUE, iterations=20, tol_rot_rad=0.0, tol_trans_mm=0.0)
    assert res.iterations == 20 and not res.converged
    for T in res.history:
        rot_deg, trans_mm = errors(T)
        assert rot_deg < 1e-9 and trans_mm < 1e-9  # deg, mm
    assert np.allclose(res.planes, planes, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_refinement_reduces_error(seed):
    rng = np.random.default_rng(seed)
    obs, _ = make_scene(rng, 50, PAPER_FIXTURE, noise_mm=2.0)
    X0 = perturbed(rng, X_TRUE, 0.2, 3.0)
    res = refine_paper(obs, X0, iterations=10)
    rot_deg, trans_mm = errors(res.T_tool_lidar)
    # start 0.2 deg / 3 mm; after 10 iterations below 0.05 deg and 1 mm
    assert rot_deg < 0.05 and trans_mm < 1.0, (rot_deg, trans_mm)
    # U[-2, 2] mm along the ray moves a point at most 2 mm off its plane; uniform noise has
    # RMS 2/sqrt(3) = 1.15 mm along the ray, less across the plane at oblique incidence
    assert 0.3 < res.rms_mm < 2.0 / np.sqrt(3.0)


def test_one_iteration_matches_dense_per_point_least_squares():
    """The grouped solves reproduce the paper's equations (13), (17), (19) written per point."""
    rng = np.random.default_rng(3)
    obs, _ = make_scene(rng, 20, PAPER_FIXTURE, noise_mm=2.0)
    X0 = perturbed(rng, X_TRUE, 0.3, 4.0)
    res = refine_paper(obs, X0, iterations=1)

    P = obs.points_base(X0)
    normals = []
    for j in range(3):
        n = np.linalg.lstsq(P[obs.face == j], np.ones(np.sum(obs.face == j)), rcond=None)[0]
        normals.append(n / np.linalg.norm(n))
    n_pt = np.array(normals)[obs.face]
    R_bt = obs.T_base_tool[obs.scan, :3, :3]
    t_bt = obs.T_base_tool[obs.scan, :3, 3]
    m = np.einsum("pji,pj->pi", R_bt, n_pt)  # n_j^T R_bt^k
    px, py = obs.xy_mm.T
    A2 = np.column_stack([m[:, 0] * px, m[:, 0] * py, m[:, 1] * px, m[:, 1] * py, m[:, 2] * px, m[:, 2] * py, m,
                          -np.eye(3)[obs.face]])
    b2 = -np.einsum("pi,pi->p", n_pt, t_bt)
    g = np.linalg.lstsq(A2, b2, rcond=None)[0]
    tau1 = g[[0, 2, 4]] / np.linalg.norm(g[[0, 2, 4]])
    tau2 = g[[1, 3, 5]] / np.linalg.norm(g[[1, 3, 5]])
    U, _, Vt = np.linalg.svd(np.column_stack([tau1, tau2, np.cross(tau1, tau2)]))
    R = U @ Vt
    d = g[9:]
    b3 = d[obs.face] - np.einsum("pi,pi->p", n_pt, np.einsum("pij,pj->pi", R_bt, obs.xy_mm @ R[:, :2].T) + t_bt)
    t = np.linalg.lstsq(m, b3, rcond=None)[0]

    assert np.allclose(res.T_tool_lidar[:3, :3], R, rtol=0, atol=1e-10)
    assert np.allclose(res.T_tool_lidar[:3, 3], t, rtol=0, atol=1e-7)  # mm
    assert np.allclose(res.planes[:, :3], normals, rtol=0, atol=1e-10)
    assert np.allclose(res.planes[:, 3], d, rtol=0, atol=1e-6)  # mm
    dense_rms = np.sqrt(np.mean((np.einsum("pi,pi->p", n_pt, obs.points_base(res.T_tool_lidar)) - d[obs.face]) ** 2))
    assert res.rms_mm == pytest.approx(dense_rms, rel=1e-9)


# --- bookkeeping: history, callback, stopping ---------------------------------------------------


@pytest.fixture(scope="module")
def noisy_scene():
    rng = np.random.default_rng(4)
    obs, planes = make_scene(rng, 30, PAPER_FIXTURE, noise_mm=1.0)
    return obs, planes, perturbed(rng, X_TRUE, 0.3, 4.0)


def test_history_and_callback(noisy_scene):
    obs, _, X0 = noisy_scene
    calls = []
    res = refine_paper(obs, X0, iterations=5, callback=lambda k, T: calls.append((k, T)))
    assert isinstance(res, RefineResult)
    assert res.iterations == 5 and len(res.history) == 6
    assert np.array_equal(res.history[0], X0)
    assert [k for k, _ in calls] == [1, 2, 3, 4, 5]
    for k, T in calls:
        assert np.array_equal(T, res.history[k])
    assert np.array_equal(res.history[-1], res.T_tool_lidar)
    assert all(T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12) for T in res.history)
    # the start was 0.3 deg / 4 mm off; every later estimate is nearer
    assert all(errors(T)[1] < 4.0 and errors(T)[0] < 0.3 for T in res.history[1:])


def test_loose_tolerance_stops_early(noisy_scene):
    obs, _, X0 = noisy_scene
    tol_rot, tol_trans = 1e-4, 1e-2  # rad, mm
    res = refine_paper(obs, X0, iterations=200, tol_rot_rad=tol_rot, tol_trans_mm=tol_trans)
    assert res.converged and 1 < res.iterations < 200
    last, before = res.history[-1], res.history[-2]
    assert rotation_error_deg(last, before) < np.degrees(tol_rot) and translation_error_mm(last, before) < tol_trans
    prev, prev2 = res.history[-2], res.history[-3]
    assert rotation_error_deg(prev, prev2) >= np.degrees(tol_rot) or translation_error_mm(prev, prev2) >= tol_trans


def test_iteration_limit_without_convergence(noisy_scene):
    obs, _, X0 = noisy_scene
    res = refine_paper(obs, X0, iterations=3)
    assert res.iterations == 3 and not res.converged and len(res.history) == 4


def test_zero_iterations_returns_start(noisy_scene):
    obs, planes, X0 = noisy_scene
    res = refine_paper(obs, X0, iterations=0)
    assert res.iterations == 0 and not res.converged
    assert np.array_equal(res.T_tool_lidar, X0) and len(res.history) == 1
    assert res.planes.shape == (3, 4)
    assert np.allclose(np.linalg.norm(res.planes[:, :3], axis=1), 1.0)
    # planes fitted at a start 0.3 deg / 4 mm off still lie within 2 deg of the true ones
    assert np.all(np.sum(res.planes[:, :3] * planes[:, :3], axis=1) > np.cos(np.radians(2.0)))


# --- the public helpers -------------------------------------------------------------------------


def test_fit_planes_paper_recovers_normals():
    obs, planes = make_scene(np.random.default_rng(5), 20, PAPER_FIXTURE)
    normals = fit_planes_paper(obs.points_base(X_TRUE), obs.face, 3)
    assert normals.shape == (3, 3)
    assert np.allclose(normals, planes[:, :3], rtol=0, atol=1e-12)


def test_point_plane_residuals_bounded_by_range_noise():
    obs, planes = make_scene(np.random.default_rng(6), 20, ORTHOGONAL, noise_mm=2.0)
    res = point_plane_residuals(obs, X_TRUE, planes)
    assert res.shape == (obs.face.size,)
    # a point moved by at most 2 mm along its ray moves at most 2 mm off its plane
    assert np.max(np.abs(res)) <= 2.0 + 1e-9 and np.std(res) > 0.3


# --- errors -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean_scene():
    return make_scene(np.random.default_rng(7), 20, ORTHOGONAL)[0]


def test_face_with_two_points_is_refused(clean_scene):
    obs = clean_scene
    on_face1 = np.flatnonzero(obs.face == 1)
    keep = np.ones(obs.face.size, bool)
    keep[on_face1[2:]] = False
    with pytest.raises(RefinementError, match=r"face 1: only 2 points"):
        refine_paper(with_points(obs, keep), X_TRUE)
    with pytest.raises(RefinementError, match=r"face 1: only 2 points"):
        fit_planes_paper(obs.points_base(X_TRUE)[keep], obs.face[keep], 3)


def test_non_finite_input_is_refused(clean_scene):
    obs = clean_scene
    xy = obs.xy_mm.copy()
    xy[7, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        PlaneObservations(obs.T_base_tool, obs.scan, obs.face, xy, obs.ray_xy)
    # arrays of a built PlaneObservations stay writable: refine checks for itself
    bad = PlaneObservations(obs.T_base_tool, obs.scan, obs.face, obs.xy_mm.copy(), obs.ray_xy)
    bad.xy_mm[7, 0] = np.nan
    with pytest.raises(RefinementError, match=rf"scan {obs.scan[7]}: 1 non-finite points"):
        refine_paper(bad, X_TRUE)
    T = obs.T_base_tool.copy()
    T[4, 0, 3] = np.inf
    with pytest.raises(RefinementError, match="scan 4: T_base_tool holds non-finite"):
        refine_paper(PlaneObservations(T, obs.scan, obs.face, obs.xy_mm, obs.ray_xy), X_TRUE)
    X0 = X_TRUE.copy()
    X0[1, 3] = np.nan
    with pytest.raises(RefinementError, match="T_tool_lidar0 holds non-finite"):
        refine_paper(obs, X0)
    pts = obs.points_base(X_TRUE)
    pts[3, 2] = np.nan
    with pytest.raises(RefinementError, match="points_base: 1 non-finite"):
        fit_planes_paper(pts, obs.face, 3)


def test_bad_arguments_are_refused(clean_scene):
    obs = clean_scene
    with pytest.raises(RefinementError, match="iterations must be >= 0, got -1"):
        refine_paper(obs, X_TRUE, iterations=-1)
    with pytest.raises(RefinementError, match="iterations must be an integer"):
        refine_paper(obs, X_TRUE, iterations=2.5)
    with pytest.raises(RefinementError, match="not a rigid transform"):
        refine_paper(obs, np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(RefinementError, match=r"must be \(4, 4\)"):
        refine_paper(obs, np.eye(3))
    with pytest.raises(RefinementError, match="only 1 scan"):
        refine_paper(obs.subset([3]), X_TRUE)


def test_pure_translations_make_stage_2_rank_deficient():
    # the same orientation in every pose leaves t and d_j confounded (hand-eye needs rotations)
    obs, _ = make_scene(np.random.default_rng(8), 20, ORTHOGONAL, fixed_orientation=True)
    with pytest.raises(RefinementError, match=r"stage 2 \(rotation\): rank-deficient system \(condition number"):
        refine_paper(obs, perturbed(np.random.default_rng(9), X_TRUE, 0.2, 2.0))


def test_face_seen_in_one_scan_makes_stage_1_rank_deficient(clean_scene):
    obs = clean_scene
    # face 2 keeps only the points of scan 0: one line cannot fix a plane
    keep = (obs.face != 2) | (obs.scan == 0)
    with pytest.raises(RefinementError, match=r"stage 1 \(plane of face 2\): rank-deficient system"):
        refine_paper(with_points(obs, keep), X_TRUE)
