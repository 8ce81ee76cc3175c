"""Closed-form corner pose from one scan: every configuration, signs, degeneracies, readings."""

import numpy as np
import pytest

from cellcal.corner import (
    FLOOR,
    WALL_XZ,
    WALL_YZ,
    CornerLines,
    corner_candidates,
    corner_pose,
    labellings,
    orthocentre,
)
from cellcal.errors import DegenerateScanError
from cellcal.geometry import inv_T, make_T, rotation_error_deg

PLATE = 420.0
# face -> (index of the normal axis, the two in-plane axes) in the corner frame
FACES = {FLOOR: (2, (0, 1)), WALL_XZ: (1, (0, 2)), WALL_YZ: (0, (1, 2))}


def exact_lines(T_lidar_corner, outer=False):
    """Exact scan lines of the three faces and the points of them that lie on the plates."""
    R, t = T_lidar_corner[:3, :3], T_lidar_corner[:3, 3]
    T_corner_lidar = inv_T(T_lidar_corner)
    out = {}
    for face, (normal_axis, axes) in FACES.items():
        n = R[:, normal_axis]
        d = np.cross(n, [0, 0, 1])[:2]
        d /= np.linalg.norm(d)
        p0 = n[:2] * (n @ t) / (n[:2] @ n[:2])
        s = np.linspace(-4000, 4000, 40001)
        pts = p0 + s[:, None] * d
        pc = (T_corner_lidar[:3, :2] @ pts.T).T + T_corner_lidar[:3, 3]
        if outer and face == FLOOR:
            inside = (pc[:, 0] > -480) & (pc[:, 1] > -480) & (pc[:, 0] < PLATE) & (pc[:, 1] < PLATE)
            inside &= ~((pc[:, 0] > 0) & (pc[:, 1] > 0))
        else:
            inside = np.all((pc[:, axes] >= 0) & (pc[:, axes] <= PLATE), axis=1)
        out[face] = (p0, d, pts[inside])
    return out


def look_at(eye, target, roll_hint):
    """T_corner_lidar with the lidar at eye, its +y (centre beam) toward target."""
    y = target - eye
    y /= np.linalg.norm(y)
    x = np.cross(y, roll_hint)
    x /= np.linalg.norm(x)
    return make_T(np.column_stack([x, y, np.cross(x, y)]), eye)


def random_views(seed, outer=False, n=400):
    rng = np.random.default_rng(seed)
    sign = np.array([-1.0, -1.0, 1.0]) if outer else np.ones(3)
    for _ in range(n):
        d = (np.abs(rng.normal(size=3)) + 0.3) * sign
        eye = d / np.linalg.norm(d) * rng.uniform(900, 1800)
        target = rng.uniform(0, 250, 3) * (np.array([0.3, 0.3, 1.0]) if outer else 1.0)
        T_lc = inv_T(look_at(eye, target, rng.normal(size=3)))
        lines = exact_lines(T_lc, outer)
        dirs = [lines[f][1] for f in FACES]
        min_angle = min(abs(np.degrees(np.arcsin(a[0] * b[1] - a[1] * b[0]))) for a, b in
                        ((dirs[0], dirs[1]), (dirs[0], dirs[2]), (dirs[1], dirs[2])))
        if all(len(lines[f][2]) >= 10 for f in FACES) and min_angle > 10.0:
            yield T_lc, lines


def crossing_config(T_lc):
    """Which axis line the scan plane crosses on its negative half (-1 if none)."""
    # scan plane in corner frame: normal = lidar z; intercept along axis k: (n . o) / n_k
    T_cl = inv_T(T_lc)
    n, o = T_cl[:3, 2], T_cl[:3, 3]
    inter = (n @ o) / n
    neg = np.flatnonzero(inter < 0)
    return int(neg[0]) if neg.size == 1 else -1


def test_every_inner_configuration_exact():
    seen = set()
    count = 0
    for T_lc, lines in random_views(0):
        T = corner_pose(lines[FLOOR], lines[WALL_XZ], lines[WALL_YZ])
        assert rotation_error_deg(T, T_lc) < 1e-6  # deg
        assert np.linalg.norm(T[:3, 3] - T_lc[:3, 3]) < 1e-6  # mm
        seen.add(crossing_config(T_lc))
        count += 1
    assert count > 50
    # The paper's case (z line crossed below the floor) and the others both occur and all solve.
    assert 2 in seen and (0 in seen or 1 in seen)


def test_outer_corner_exact():
    count = 0
    for T_lc, lines in random_views(1, outer=True):
        T = corner_pose(lines[FLOOR], lines[WALL_XZ], lines[WALL_YZ])
        assert rotation_error_deg(T, T_lc) < 1e-6
        assert np.linalg.norm(T[:3, 3] - T_lc[:3, 3]) < 1e-6
        count += 1
    assert count > 20


def test_paper_orthocentre_formula_matches():
    rng = np.random.default_rng(3)
    for _ in range(20):
        P1, P2, P3 = rng.uniform(-1000, 1000, (3, 2))
        (x1, y1), (x2, y2), (x3, y3) = P1, P2, P3
        xw = ((x1 * (x3 - x2) + y1 * (y3 - y2)) * (y3 - y1) - (x2 * (x3 - x1) + y2 * (y3 - y1)) * (y3 - y2)) / (
            (x3 - x2) * (y3 - y1) - (x3 - x1) * (y3 - y2)
        )
        yw = y1 - (xw - x1) * (x3 - x2) / (y3 - y2)
        np.testing.assert_allclose(orthocentre(P1, P2, P3), [xw, yw], rtol=1e-9, atol=1e-6)


def test_mirror_root_is_rejected_by_handedness():
    T_lc, lines = next(random_views(4))
    T = corner_pose(lines[FLOOR], lines[WALL_XZ], lines[WALL_YZ])
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    # Swapping the two walls is the mirror reading: also right-handed, but its vertex is the
    # reflection through the scan plane.
    M = corner_pose(lines[FLOOR], lines[WALL_YZ], lines[WALL_XZ])
    np.testing.assert_allclose(M[:3, 3], T[:3, 3] * [1, 1, -1], atol=1e-6)
    assert np.linalg.det(M[:3, :3]) == pytest.approx(1.0, abs=1e-9)


def test_candidates_inner_are_relabellings():
    T_lc, lines = next(random_views(5))
    cl = CornerLines(
        points=np.array([lines[f][0] for f in (FLOOR, WALL_XZ, WALL_YZ)]),
        directions=np.array([lines[f][1] for f in (FLOOR, WALL_XZ, WALL_YZ)]),
        face_points=tuple(lines[f][2] for f in (FLOOR, WALL_XZ, WALL_YZ)),
    )
    cands = corner_candidates(cl, "inner", scan=5)
    assert len(cands) == 6 and len(labellings("outer")) == 2
    ident = [c for c in cands if c.faces == (0, 1, 2)][0]
    assert rotation_error_deg(ident.T_lidar_corner, T_lc) < 1e-6
    # Even readings: same vertex, axes permuted cyclically (120 deg about the diagonal).
    for c in cands:
        if c.parity == 1:
            np.testing.assert_allclose(c.T_lidar_corner[:3, 3], T_lc[:3, 3], atol=1e-6)
            D = T_lc[:3, :3].T @ c.T_lidar_corner[:3, :3]
            assert np.allclose(np.abs(D), np.round(np.abs(D)), atol=1e-9)  # a permutation matrix
        else:
            np.testing.assert_allclose(c.T_lidar_corner[:3, 3], T_lc[:3, 3] * [1, 1, -1], atol=1e-6)


def test_noise_gives_small_error():
    rng = np.random.default_rng(8)
    T_lc, lines = next(random_views(6))
    noisy = {}
    for f, (_p, _d, pts) in lines.items():
        pts = pts[:: max(1, len(pts) // 200)]
        pts = pts + rng.normal(0, 0.3, pts.shape)
        c = pts.mean(axis=0)
        u = np.linalg.svd(pts - c)[2][0]
        noisy[f] = (c, u, pts)
    T = corner_pose(noisy[FLOOR], noisy[WALL_XZ], noisy[WALL_YZ])
    assert rotation_error_deg(T, T_lc) < 1.0  # deg, single scan at 0.3 mm point noise
    assert np.linalg.norm(T[:3, 3] - T_lc[:3, 3]) < 20.0  # mm


def test_parallel_lines_rejected():
    pts = np.zeros((5, 2))
    a = (np.array([0.0, 1000.0]), np.array([1.0, 0.0]), pts)
    b = (np.array([0.0, 1100.0]), np.array([1.0, 0.01]), pts)
    c = (np.array([0.0, 0.0]), np.array([0.0, 1.0]), pts)
    with pytest.raises(DegenerateScanError, match="scan 7: lines .* nearly parallel"):
        corner_pose(a, b, c, scan=7)


def test_non_acute_triangle_rejected():
    # Three lines forming a right/obtuse triangle cannot come from an orthogonal corner.
    P1, P2, P3 = np.array([0.0, 1000.0]), np.array([400.0, 1000.0]), np.array([0.0, 1400.0])

    def line(a, b):
        d = (b - a) / np.linalg.norm(b - a)
        return (a, d, np.array([a + 0.5 * (b - a)]))

    with pytest.raises(DegenerateScanError, match="not acute"):
        corner_pose(line(P1, P2), line(P1, P3), line(P2, P3), scan=3)


def test_corner_pose_planes_is_exact_for_a_non_square_fixture():
    from cellcal.corner import corner_pose_planes
    from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, lidar_corner_pose, paper_cell, simulate_campaign

    cell = paper_cell("inner", plane_error_deg=PAPER_FIXTURE_ERRORS_DEG)
    sim = simulate_campaign(cell, 8, np.random.default_rng(2))
    worst_closed, worst_planes = 0.0, 0.0
    for k in range(8):
        xy, f = sim.scans[k].points_xy(), sim.faces[k]
        fits = []
        for face in (FLOOR, WALL_XZ, WALL_YZ):
            pts = xy[f == face]
            c = pts.mean(axis=0)
            fits.append((c, np.linalg.svd(pts - c)[2][0], pts))
        truth = lidar_corner_pose(cell, sim.T_base_tool[k])
        T0 = corner_pose(*fits)
        T1 = corner_pose_planes(np.array([[p, d] for p, d, _ in fits]), cell.fixture.normals(), T0, scan=k)
        worst_closed = max(worst_closed, rotation_error_deg(T0, truth))
        worst_planes = max(worst_planes, rotation_error_deg(T1, truth))
        assert np.linalg.norm(T1[:3, 3] - truth[:3, 3]) < 1e-6  # mm
    assert worst_planes < 1e-6  # deg: exact with the fixture's true normals
    assert worst_closed > 0.3  # deg: the orthogonal closed form is biased by the 0.4-1.3 deg errors
