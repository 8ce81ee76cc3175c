"""The simulated cell: beam fan, fixture geometry, ray casting, noise, pose sampling, clutter."""

from __future__ import annotations

from math import radians

import numpy as np
import pytest

from cellcal.errors import CalibrationError
from cellcal.fixture import FixtureKind
from cellcal.geometry import inv_T, log_so3
from cellcal.scanner_model import LMS4121R, BeamModel
from cellcal.sim import (
    PAPER_FIXTURE_ERRORS_DEG,
    PAPER_T_BASE_CORNER,
    PAPER_T_TOOL_LIDAR,
    Fixture,
    SimCell,
    lidar_corner_pose,
    paper_cell,
    sample_tool_poses,
    simulate_campaign,
    simulate_scan,
)

L = 420.0  # plate edge, mm
D = 900.0 - 420.0  # how far the outer corner's base plate reaches past the vertex, mm


def corner_points(cell: SimCell, T_base_tool: np.ndarray, scan) -> np.ndarray:
    """(n, 3) scan points in the corner frame (NaN rows for no return), mm, via the truth chain."""
    T_corner_lidar = inv_T(cell.T_base_corner) @ T_base_tool @ cell.T_tool_lidar
    xy = scan.points_xy()
    return xy @ T_corner_lidar[:3, :2].T + T_corner_lidar[:3, 3]


def runs(face: np.ndarray) -> list[tuple[int, int]]:
    """(label, count) of consecutive equal face labels, skipping -1 beams."""
    out: list[list[int]] = []
    for f in face[face >= 0]:
        if out and out[-1][0] == f:
            out[-1][1] += 1
        else:
            out.append([int(f), 1])
    return [tuple(r) for r in out]


def inside_square_plate(kind: str, face: int, p: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether corner-frame points (m, 3) lie on the square fixture's plate of that face."""
    x, y, z = p.T

    def within(v, lo, hi):
        return (v >= lo - tol) & (v <= hi + tol)

    if face == 1:
        return within(x, 0, L) & within(z, 0, L) & (np.abs(y) < tol)
    if face == 2:
        return within(y, 0, L) & within(z, 0, L) & (np.abs(x) < tol)
    if kind == "inner":
        return within(x, 0, L) & within(y, 0, L) & (np.abs(z) < tol)
    under_block = (x > tol) & (y > tol)
    return within(x, -D, L) & within(y, -D, L) & ~under_block & (np.abs(z) < tol)


@pytest.fixture(scope="module")
def inner_poses():
    return sample_tool_poses(paper_cell("inner"), 50, np.random.default_rng(20240601))


@pytest.fixture(scope="module")
def outer_poses():
    return sample_tool_poses(paper_cell("outer"), 20, np.random.default_rng(7))


# ----------------------------------------------------------------------------- beam model


def test_lms4121r_fan_is_841_beams_from_55_to_125_deg_centred_on_plus_y():
    a_deg = np.degrees(LMS4121R.angles_rad())
    assert a_deg.size == 841
    assert abs(a_deg[0] - 55.0) < 1e-9  # deg
    assert abs(a_deg[-1] - 125.0) < 1e-9  # deg
    centre = LMS4121R.directions()[420]
    np.testing.assert_allclose(centre, [0.0, 1.0, 0.0], atol=1e-12)


def test_simulated_scan_carries_the_beam_models_fan(inner_poses):
    cell = paper_cell("inner")
    s = simulate_scan(cell, inner_poses[0], None).scan
    assert s.n_beams == 841
    np.testing.assert_array_equal(s.angles_rad(), LMS4121R.angles_rad())


# ----------------------------------------------------------------------------- fixture


@pytest.mark.parametrize("kind", ["inner", "outer"])
@pytest.mark.parametrize("errors", [(0.0, 0.0, 0.0), PAPER_FIXTURE_ERRORS_DEG, (1.7, -0.8, 2.5)])
def test_dihedral_angles_are_90_plus_errors(kind, errors):
    planes = Fixture(kind=kind, plane_error_deg=errors).planes()
    n = planes[:, :3]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(planes[:, 3], 0.0)  # every plane passes through the vertex
    for (i, j), e in zip([(0, 1), (0, 2), (1, 2)], errors):
        angle_deg = np.degrees(np.arccos(-n[i] @ n[j]))
        assert abs(angle_deg - (90.0 + e)) < 1e-9, (i, j, angle_deg)
    # Front normals face the viewing octant.
    view = np.array([1.0, 1.0, 1.0]) if kind == "inner" else np.array([-1.0, -1.0, 1.0])
    assert np.all(n @ view > 0)


def test_positive_error_opens_the_inner_corner():
    # e01 = +2 deg: the x-z wall leans back, away from the lidar (towards -y) as it rises.
    n1 = Fixture(plane_error_deg=(2.0, 0.0, 0.0)).planes()[1, :3]
    z = 300.0
    y_on_wall = -n1[2] * z / n1[1]  # the wall's point above the floor edge at height z (x = 0)
    assert y_on_wall < -1.0  # mm
    assert abs(y_on_wall + z * np.tan(radians(2.0))) < 1e-9  # mm


# ----------------------------------------------------------------------------- ray casting


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_noise_free_points_lie_on_their_square_plates(kind, inner_poses, outer_poses):
    cell = paper_cell(kind)
    poses = inner_poses[:10] if kind == "inner" else outer_poses[:10]
    n = cell.fixture.planes()[:, :3]
    for T in poses:
        sim = simulate_scan(cell, T, None)
        p = corner_points(cell, T, sim.scan)
        on = sim.face >= 0
        assert on.sum() > 120
        dist = np.abs(p[on] @ n.T)  # (m, 3) distance to each plane, mm
        assert np.max(dist[np.arange(on.sum()), sim.face[on]]) < 1e-9  # mm
        np.testing.assert_array_equal(np.argmin(dist, axis=1), sim.face[on])
        for f in range(3):
            assert np.all(inside_square_plate(kind, f, p[sim.face == f]))
        # The corner solver's sign rule: pi2 points have x, z > 0, pi3 points y, z > 0.
        assert np.all(p[sim.face == 1][:, [0, 2]] > -1e-9)
        assert np.all(p[sim.face == 2][:, [1, 2]] > -1e-9)
        np.testing.assert_array_equal(sim.scan.ranges_mm, sim.true_ranges_mm)


def test_noise_free_points_lie_on_the_planes_of_a_non_square_fixture():
    cell = paper_cell("inner", plane_error_deg=PAPER_FIXTURE_ERRORS_DEG)
    poses = sample_tool_poses(cell, 8, np.random.default_rng(3))
    n = cell.fixture.planes()[:, :3]
    for T in poses:
        sim = simulate_scan(cell, T, None)
        p = corner_points(cell, T, sim.scan)
        on = sim.face >= 0
        dist = np.abs(p[on] @ n.T)
        assert np.max(dist[np.arange(on.sum()), sim.face[on]]) < 1e-9  # mm
        # Within the plates' reach: 420 mm edges tilted by ~1 deg stay inside a 430 mm box.
        assert np.all((p[on] > -10.0) & (p[on] < L + 10.0))  # mm


def test_cos_incidence_is_the_normal_dot_ray(inner_poses):
    cell = paper_cell("inner")
    n = cell.fixture.planes()[:, :3]
    T = inner_poses[1]
    sim = simulate_scan(cell, T, None)
    R = lidar_corner_pose(cell, T)[:3, :3].T  # corner <- lidar rotation
    rays = LMS4121R.directions() @ R.T
    on = sim.face >= 0
    expected = np.abs(np.sum(rays[on] * n[sim.face[on]], axis=1))
    np.testing.assert_allclose(sim.cos_incidence[on], expected, atol=1e-12)
    assert np.all(np.isnan(sim.cos_incidence[sim.hit_face < 0]))


def _behind_pi3_pose(cell: SimCell) -> np.ndarray:
    """T_base_tool putting the lidar at corner (-1000, 200, 200) mm, scan plane horizontal,
    centre beam along corner +x: it looks at the back of pi3 with pi2 behind it."""
    R_corner_lidar = np.column_stack([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_corner_lidar = np.eye(4)
    T_corner_lidar[:3, :3] = R_corner_lidar
    T_corner_lidar[:3, 3] = [-1000.0, 200.0, 200.0]
    return cell.T_base_corner @ T_corner_lidar @ inv_T(cell.T_tool_lidar)


def test_the_nearest_plate_hides_the_one_behind():
    cell = paper_cell("inner")
    sim = simulate_scan(cell, _behind_pi3_pose(cell), None)
    a = LMS4121R.angles_rad()
    y_at_pi3 = 200.0 - 1000.0 / np.tan(a)  # where each beam crosses x = 0, mm
    through = (y_at_pi3 > 1.0) & (y_at_pi3 < L - 1.0)
    assert through.sum() > 100
    # Many of these beams would go on to meet pi2 (y = 0, 0 <= x <= 420) behind pi3.
    x_at_pi2 = -1000.0 + 200.0 * np.tan(a)
    assert np.sum(through & (np.cos(a) > 0) & (x_at_pi2 > 0) & (x_at_pi2 < L)) > 20
    np.testing.assert_array_equal(sim.face[through], 2)
    np.testing.assert_allclose(sim.true_ranges_mm[through], 1000.0 / np.sin(a[through]), atol=1e-9)


def test_clutter_in_front_of_a_plate_hides_it(monkeypatch):
    import cellcal.sim as sim_module

    post = sim_module.Background(
        normal=np.zeros((0, 3)), d=np.zeros(0), centre_xy=np.array([[-200.0, 200.0]]), radius=50.0, z_range=(0.0, 900.0)
    )
    monkeypatch.setattr(sim_module, "_background", lambda fixture: post)
    cell = paper_cell("inner", clutter=True)
    sim = simulate_scan(cell, _behind_pi3_pose(cell), np.random.default_rng(0), mixed_edges=False)
    a = LMS4121R.angles_rad()
    y_at_post = 200.0 - 800.0 / np.tan(a)  # where each beam crosses the post's x = -200 mm
    y_at_pi3 = 200.0 - 1000.0 / np.tan(a)
    on_post = (np.abs(y_at_post - 200.0) < 40.0) & ~sim.spike  # well inside the 50 mm radius
    assert on_post.sum() > 20
    assert np.all(sim.face[on_post] == -1) and np.all(sim.hit_face[on_post] == -1)
    # Near root of |t d - c| = 50 mm, d = (sin a, -cos a) the beam, c = (800, 0) the post from the lidar.
    dc = 800.0 * np.sin(a[on_post])
    expected = dc - np.sqrt(dc**2 - 800.0**2 + 50.0**2)
    np.testing.assert_allclose(sim.true_ranges_mm[on_post], expected, atol=1e-9)
    clear = (np.abs(y_at_post - 200.0) > 60.0) & (y_at_pi3 > 1.0) & (y_at_pi3 < L - 1.0) & ~sim.spike
    assert clear.sum() > 50
    np.testing.assert_array_equal(sim.face[clear], 2)


def test_lidar_corner_pose_is_the_truth_chain(inner_poses):
    cell = paper_cell("inner")
    T = inner_poses[2]
    expected = inv_T(T @ PAPER_T_TOOL_LIDAR) @ PAPER_T_BASE_CORNER
    np.testing.assert_allclose(lidar_corner_pose(cell, T), expected, atol=1e-9)


# ----------------------------------------------------------------------------- noise


def _residuals(cell, poses, seed, **kw) -> np.ndarray:
    rng = np.random.default_rng(seed)
    res = []
    for T in poses:
        sim = simulate_scan(cell, T, rng, **kw)
        on = sim.face >= 0
        res.append(sim.scan.ranges_mm[on] - sim.true_ranges_mm[on])
    return np.concatenate(res)


def test_uniform_noise_is_bounded_by_lambda_with_variance_lambda2_over_3(inner_poses):
    lam = 2.0
    r = _residuals(paper_cell("inner"), inner_poses[:25], 11, noise_mm=lam)
    assert r.size > 8000
    assert np.all(np.abs(r) <= lam + 1e-9)  # mm
    assert np.max(np.abs(r)) > 0.99 * lam  # the whole interval is used
    # Variance lam^2/3; its standard error here is < 1 %, so 5 % is far outside chance.
    assert abs(np.var(r) / (lam**2 / 3.0) - 1.0) < 0.05
    assert abs(np.mean(r)) < 0.05  # mm (standard error ~0.012 mm)


def test_gauss_noise_has_the_given_sd(inner_poses):
    sd = 1.5
    r = _residuals(paper_cell("inner"), inner_poses[:25], 12, noise_mm=sd, noise="gauss")
    # Relative standard error of the sd estimate is 1/sqrt(2 N) < 1 %: 3 % tolerance.
    assert abs(np.std(r) / sd - 1.0) < 0.03
    assert np.max(np.abs(r)) > 3.0 * sd  # tails, which a uniform draw would not have


def test_dropout_and_spikes(inner_poses):
    cell = paper_cell("inner")
    rng = np.random.default_rng(13)
    hit, dropped, spikes, on_face = 0, 0, 0, 0
    for T in inner_poses[:20]:
        sim = simulate_scan(cell, T, rng, dropout=0.3, spikes=0.02)
        plate = (sim.hit_face >= 0) & ~sim.spike
        hit += plate.sum()
        dropped += np.sum(sim.scan.ranges_mm[plate] == 0)
        spikes += sim.spike.sum()
        r = sim.scan.ranges_mm[sim.spike & sim.scan.valid()]
        assert np.all((r >= 700.0) & (r <= 3000.0))  # mm, spikes fall in the working range
        assert np.all(sim.face[sim.spike] == -1)
        assert np.all(sim.face[sim.scan.ranges_mm == 0] == -1)
        on_face += np.sum(sim.face >= 0)
    assert abs(dropped / hit - 0.3) < 0.03  # binomial sd ~0.005
    assert abs(spikes / (20 * 841) - 0.02) < 0.006  # binomial sd ~0.001
    assert on_face > 0


# ----------------------------------------------------------------------------- poses


def test_sampled_inner_poses_see_all_faces_well(inner_poses):
    cell = paper_cell("inner")
    assert inner_poses.shape == (50, 4, 4)
    for k, T in enumerate(inner_poses):
        sim = simulate_scan(cell, T, None)
        counts = np.bincount(sim.face[sim.face >= 0], minlength=3)
        assert np.all(counts >= 40), (k, counts)
        assert sorted(f for f, _ in runs(sim.face)) == [0, 1, 2], k
        r = sim.scan.ranges_mm[sim.scan.valid()]
        assert np.all((r >= 700.0) & (r <= 3000.0)), k  # mm
        # every beam that meets a plate returns (nothing out of range)
        assert np.all(sim.scan.ranges_mm[sim.hit_face >= 0] > 0), k
        assert np.nanmin(sim.cos_incidence) > 0.25, k
        standoff = np.linalg.norm(inv_T(lidar_corner_pose(cell, T))[:3, 3])
        assert 900.0 <= standoff <= 2000.0, k  # mm


def test_sampled_inner_poses_cut_the_corner_every_way(inner_poses):
    cell = paper_cell("inner")
    crossed = []
    for T in inner_poses:
        T_cl = inv_T(PAPER_T_BASE_CORNER) @ T @ PAPER_T_TOOL_LIDAR
        m, o = T_cl[:3, 2], T_cl[:3, 3]  # scan-plane normal and a point on it, corner frame
        intercepts = (m @ o) / m  # where the plane meets the x, y, z axis lines, mm
        negative = np.flatnonzero(intercepts < 0)
        assert negative.size == 1  # one axis line crossed behind the corner, two in front
        crossed.append("xyz"[negative[0]])
    counts = {a: crossed.count(a) for a in "xyz"}
    assert all(c >= 5 for c in counts.values()), counts
    assert cell.fixture.kind is FixtureKind.INNER


def test_sampled_poses_turn_about_several_axes(inner_poses):
    rotvecs = np.array([log_so3(T[:3, :3] @ inner_poses[0][:3, :3].T) for T in inner_poses])
    spread_deg = np.degrees(np.linalg.svd(rotvecs - rotvecs.mean(0), compute_uv=False)) / np.sqrt(len(rotvecs))
    assert spread_deg[2] > 5.0, spread_deg  # rms spread about the least-varied axis, deg


def test_outer_corner_scans_show_floor_wall_wall_floor_with_collinear_floor(outer_poses):
    cell = paper_cell("outer")
    for k, T in enumerate(outer_poses):
        sim = simulate_scan(cell, T, None)
        segs = runs(sim.face)
        labels = [f for f, _ in segs]
        assert len(labels) == 4 and labels[0] == labels[3] == 0 and sorted(labels[1:3]) == [1, 2], (k, segs)
        assert min(c for _, c in segs) >= 40, (k, segs)
        floor = sim.scan.points_xy()[sim.face == 0]
        centred = floor - floor.mean(0)
        _, _, Vt = np.linalg.svd(centred, full_matrices=False)
        off_line = np.abs(centred @ Vt[1])
        assert off_line.max() < 1e-6, k  # mm: both floor pieces on one line
        # The two pieces lie on either side of the block.
        p = corner_points(cell, T, sim.scan)[sim.face == 0]
        assert np.any(p[:, 1] < -1.0) and np.any(p[:, 0] < -1.0), k


def test_other_scanner_also_gets_valid_poses():
    beam = BeamModel(radians(-45.0), radians(0.5), 541)
    a_deg = np.degrees(beam.angles_rad())
    assert a_deg.size == 541 and abs(a_deg[0] + 45.0) < 1e-9 and abs(a_deg[-1] - 225.0) < 1e-9
    cell = SimCell(beam=beam)
    poses = sample_tool_poses(cell, 10, np.random.default_rng(5), min_points_per_face=10)
    for T in poses:
        sim = simulate_scan(cell, T, None)
        assert sim.scan.n_beams == 541
        assert sim.scan.start_angle_rad == beam.start_angle_rad and sim.scan.step_rad == beam.step_rad
        assert np.all(np.bincount(sim.face[sim.face >= 0], minlength=3) >= 10)
        r = sim.scan.ranges_mm[sim.scan.valid()]
        assert np.all((r >= 700.0) & (r <= 3000.0))


def test_sampling_that_cannot_succeed_says_why():
    with pytest.raises(ValueError, match=r"found only 0 of 3 poses in 20 tries"):
        sample_tool_poses(paper_cell(), 3, np.random.default_rng(0), min_points_per_face=5000, max_tries=20)


# ----------------------------------------------------------------------------- clutter


def test_clutter_returns_are_background_never_faces():
    cell = paper_cell("inner", clutter=True)
    poses = sample_tool_poses(cell, 10, np.random.default_rng(21))
    rng = np.random.default_rng(22)
    n = cell.fixture.planes()[:, :3]
    n_background, n_mixed_at_plate_edge = 0, 0
    for T in poses:
        sim = simulate_scan(cell, T, rng)
        valid = sim.scan.valid()
        background = valid & (sim.hit_face < 0) & ~sim.mixed & ~sim.spike
        n_background += background.sum()
        assert np.all(sim.face[background | sim.mixed | sim.spike] == -1)
        # Labelled readings are exact plate points (no noise asked for); clutter is off the plates.
        p = corner_points(cell, T, sim.scan)
        on = sim.face >= 0
        assert np.max(np.abs(np.sum(p[on] * n[sim.face[on]], axis=1))) < 1e-9  # mm
        for f in range(3):
            assert not np.any(inside_square_plate("inner", f, p[background], tol=1.0))
        # Mixed readings sit where the true range jumps, between the near and far surface
        # (a true range of 0 is a surface beyond the working range, or none).
        r = np.where(sim.true_ranges_mm > 0, sim.true_ranges_mm, np.inf)
        for i in np.flatnonzero(sim.mixed):
            pair = r[max(i - 1, 0) : i + 2]
            lo, hi = pair.min(), pair.max()
            assert hi - lo > 50.0, i  # mm: a silhouette edge at this beam
            if valid[i]:
                assert lo < sim.scan.ranges_mm[i] < hi, i
            nb = sim.hit_face[max(i - 1, 0) : i + 2]
            if np.any(nb >= 0) and np.any(nb < 0):
                n_mixed_at_plate_edge += 1
    assert n_background > 500
    assert n_mixed_at_plate_edge >= 10


def test_clutter_hides_no_face_from_sampled_poses():
    clutter = paper_cell("outer", clutter=True)
    clean = paper_cell("outer")
    poses = sample_tool_poses(clutter, 10, np.random.default_rng(31))
    for T in poses:
        a = simulate_scan(clutter, T, np.random.default_rng(0), mixed_edges=False)
        b = simulate_scan(clean, T, None)
        plate = (b.hit_face >= 0) & ~a.spike
        np.testing.assert_array_equal(a.hit_face[plate], b.hit_face[plate])
        assert np.sum((a.hit_face < 0) & a.scan.valid() & ~a.spike) > 0  # the clutter is seen


def test_mixed_edges_can_be_switched_on_without_clutter(inner_poses):
    cell = paper_cell("inner")
    sims = [simulate_scan(cell, T, np.random.default_rng(k), mixed_edges=True) for k, T in enumerate(inner_poses[:5])]
    assert sum(s.mixed.sum() for s in sims) >= 5
    assert sum(s.spike.sum() for s in sims) == 0  # spikes come with clutter, not with mixed edges


# ----------------------------------------------------------------------------- campaigns


def test_same_seed_same_campaign_other_seed_other_noise(inner_poses):
    cell = paper_cell("inner", clutter=True)
    a = simulate_campaign(cell, 5, np.random.default_rng(99), noise_mm=2.0)
    b = simulate_campaign(cell, 5, np.random.default_rng(99), noise_mm=2.0)
    np.testing.assert_array_equal(a.T_base_tool, b.T_base_tool)
    for sa, sb, fa, fb in zip(a.scans, b.scans, a.faces, b.faces):
        np.testing.assert_array_equal(sa.ranges_mm, sb.ranges_mm)
        np.testing.assert_array_equal(fa, fb)
    c = simulate_campaign(cell, 5, np.random.default_rng(100), noise_mm=2.0, T_base_tool=a.T_base_tool)
    np.testing.assert_array_equal(c.T_base_tool, a.T_base_tool)  # the given poses are reused
    assert not np.array_equal(c.scans[0].ranges_mm, a.scans[0].ranges_mm)


def test_campaign_observations_lie_on_the_true_planes_in_base(inner_poses):
    cell = paper_cell("inner")
    camp = simulate_campaign(cell, 0, np.random.default_rng(1), T_base_tool=inner_poses[:6])
    obs = camp.observations()
    assert obs.n_scans == 6 and np.all(np.bincount(obs.face, minlength=3) >= 6 * 40)
    p_base = obs.points_base(cell.T_tool_lidar)
    p_corner = p_base @ inv_T(cell.T_base_corner)[:3, :3].T + inv_T(cell.T_base_corner)[:3, 3]
    n = cell.fixture.planes()[:, :3]
    assert np.max(np.abs(np.sum(p_corner * n[obs.face], axis=1))) < 1e-9  # mm


# ----------------------------------------------------------------------------- errors and speed


def test_bad_arguments_are_refused(inner_poses):
    cell = paper_cell()
    with pytest.raises(CalibrationError, match="noise 'laplace'"):
        simulate_scan(cell, inner_poses[0], np.random.default_rng(0), noise_mm=1.0, noise="laplace")
    with pytest.raises(CalibrationError, match="need a numpy.random.Generator"):
        simulate_scan(cell, inner_poses[0], None, noise_mm=1.0)
    with pytest.raises(CalibrationError, match="dropout 1.5"):
        simulate_scan(cell, inner_poses[0], np.random.default_rng(0), dropout=1.5)
    with pytest.raises(CalibrationError, match="kind 'convex'"):
        Fixture(kind="convex")
    with pytest.raises(CalibrationError, match="T_tool_lidar is not"):
        SimCell(T_tool_lidar=np.eye(4) * 2.0)


def test_truth_constants_cannot_be_changed_in_place():
    with pytest.raises(ValueError):
        PAPER_T_TOOL_LIDAR[0, 3] = 0.0
    with pytest.raises(ValueError):
        paper_cell().T_base_corner[0, 3] = 0.0
