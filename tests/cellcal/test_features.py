"""Tests of cellcal.features against scans ray-cast in this file (not cellcal.sim).

The generator: axis-aligned rectangles in the corner frame (fixture plates tagged 0 = floor
z=0, 1 = plate y=0 (x-z), 2 = plate x=0 (y-z); clutter tagged >= 10), a lidar pose
T_corner_lidar, beams (cos a, sin a, 0) in the lidar frame, nearest hit wins. Optional range
noise U[-lam, lam], mixed points at silhouette edges, spikes and dropouts, each recorded so
the truth labels know them.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cellcal.errors import DegenerateScanError, FeatureError
from cellcal.features import CornerFeature, FeatureParams, Line2D, extract_corner, fit_line_tls
from cellcal.features.careful import careful_extract
from cellcal.features.fast import fast_extract
from cellcal.features.returns import median
from cellcal.fixture import FixtureKind
from cellcal.scan import Scan

FAN_FINE = (841, 55.0, 1.0 / 12.0)  # beams, start deg, step deg (LMS4121R)
FAN_COARSE = (541, -45.0, 0.5)


def _fast_extract(scan, kind: str, p):
    """The fast pass alone, for the kind named as extract_corner takes it."""
    return fast_extract(scan, FixtureKind.parse(kind), p)


def _careful_extract(scan, kind: str, sid, p):
    """The careful pass alone, for the kind named as extract_corner takes it."""
    return careful_extract(scan, FixtureKind.parse(kind), sid, p)

# (tag, normal axis, offset, (u axis, lo, hi), (v axis, lo, hi)), corner frame, mm
INNER = [
    (0, 2, 0.0, (0, 0, 420), (1, 0, 420)),
    (1, 1, 0.0, (0, 0, 420), (2, 0, 420)),
    (2, 0, 0.0, (1, 0, 420), (2, 0, 420)),
]
OUTER = [
    (0, 2, 0.0, (0, -480, 0), (1, -480, 420)),
    (0, 2, 0.0, (0, 0, 420), (1, -480, 0)),
    (1, 1, 0.0, (0, 0, 420), (2, 0, 420)),
    (2, 0, 0.0, (1, 0, 420), (2, 0, 420)),
]


def post(tag, x0, y0, size=60.0, z=(-250.0, 1500.0)):
    """Four sides of a vertical square post with its corner at (x0, y0)."""
    sides = (
        (0, x0, y0, y0 + size),
        (0, x0 + size, y0, y0 + size),
        (1, y0, x0, x0 + size),
        (1, y0 + size, x0, x0 + size),
    )
    return [(tag, ax, off, (1 - ax, lo, hi), (2, *z)) for ax, off, lo, hi in sides]


# Clutter behind and beside the fixture: a back wall, the cell floor, posts.
INNER_CLUTTER = (
    [
        (10, 0, -300.0, (1, -3000, 3000), (2, -250, 3000)),
        (11, 2, -250.0, (0, -300, 4000), (1, -3000, 4000)),
    ]
    + post(12, 700, -160)
    + post(12, -200, 60)
)
OUTER_CLUTTER = [
    (10, 1, 1400.0, (0, -3000, 3000), (2, -250, 3000)),
    (11, 2, -250.0, (0, -3000, 3000), (1, -3000, 1400)),
] + post(12, 650, -760)


def pose(origin, p_a, p_b):
    """T_corner_lidar whose scan plane holds origin, p_a and p_b; the 90 deg beam looks at their midpoint."""
    o, a, b = (np.asarray(v, float) for v in (origin, p_a, p_b))
    z = np.cross(a - o, b - o)
    z /= np.linalg.norm(z)
    y = (a + b) / 2 - o
    y -= (y @ z) * z
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = o
    return T


def cast(T, patches, fan):
    """Ranges (n,) mm (0 = no hit) and tags (n,) (-1 = no hit) of a beam fan against patches."""
    n, start_deg, step_deg = fan
    a = np.radians(start_deg + step_deg * np.arange(n))
    d = np.column_stack([np.cos(a), np.sin(a), np.zeros(n)]) @ T[:3, :3].T
    o = T[:3, 3]
    best, tag = np.full(n, np.inf), np.full(n, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for t_id, ax, off, (ua, ulo, uhi), (va, vlo, vhi) in patches:
            t = (off - o[ax]) / d[:, ax]
            h = o + t[:, None] * d
            hit = (
                (t > 1e-9)
                & (h[:, ua] >= ulo)
                & (h[:, ua] <= uhi)
                & (h[:, va] >= vlo)
                & (h[:, va] <= vhi)
                & (t < best)
            )
            best[hit], tag[hit] = t[hit], t_id
    return np.where(np.isfinite(best), best, 0.0), tag


def make_scan(T, patches, fan=FAN_FINE, lam=0.0, mixed=False, spikes=0, dropout=0.0, rng=None):
    """A Scan plus its truth: face per beam (-1 = not a fixture return) and the altered beams.

    mixed: the background beam beside each silhouette edge returns a blend of both ranges;
    spikes: that many face beams (away from edges) jump by 100-400 mm; dropout: that share of
    beams returns nothing, plus a burst of 3 in the middle of the floor's cut.
    """
    r, tag = cast(T, patches, fan)
    rng = np.random.default_rng(0) if rng is None else rng
    face = np.where((tag >= 0) & (tag < 10), tag, -1)
    hit = r > 0
    r = r + np.where(hit, rng.uniform(-lam, lam, r.size), 0.0)
    mixed_idx = mixed_face = np.array([], int)
    if mixed:
        i = np.flatnonzero(
            ((face[:-1] >= 0) != (face[1:] >= 0)) & hit[:-1] & hit[1:] & (np.abs(np.diff(r)) > 50)
        )
        on_plate = face[i] >= 0
        mixed_idx, plate_idx = np.where(on_plate, i + 1, i), np.where(on_plate, i, i + 1)
        mixed_face = face[plate_idx]
        r[mixed_idx] = r[plate_idx] + rng.uniform(0.25, 0.75, i.size) * (r[mixed_idx] - r[plate_idx])
    inner = np.flatnonzero((face >= 0) & (np.convolve(face >= 0, np.ones(7), "same") == 7))
    spike_idx = rng.choice(inner, spikes, replace=False) if spikes else np.array([], int)
    r[spike_idx] += rng.choice([-1, 1], spikes) * rng.uniform(100, 400, spikes)
    if dropout:
        floor = np.flatnonzero(face == 0)
        r[floor[floor.size // 2] + np.arange(3)] = 0.0
        r[rng.random(r.size) < dropout] = 0.0
    truth = face.copy()
    truth[mixed_idx] = -1
    truth[spike_idx] = -1
    truth[r <= 0] = -1
    _, start_deg, step_deg = fan
    scan = Scan(r, np.radians(start_deg), np.radians(step_deg))
    return scan, {
        "face": face,
        "truth": truth,
        "tag": tag,
        "mixed": mixed_idx,
        "mixed_face": mixed_face,
        "spikes": spike_idx,
    }


def polyline_scan(vertices, fan=FAN_FINE):
    """Scan of a 2D polyline (k, 2) in the lidar frame, mm: nearest crossing of each beam."""
    n, start_deg, step_deg = fan
    a = np.radians(start_deg + step_deg * np.arange(n))
    u = np.column_stack([np.cos(a), np.sin(a)])
    V = np.asarray(vertices, float)
    best = np.full(n, np.inf)
    for p, q in itertools.pairwise(V):
        e = q - p
        den = u[:, 0] * e[1] - u[:, 1] * e[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (p[0] * e[1] - p[1] * e[0]) / den
            s = (p[0] * u[:, 1] - p[1] * u[:, 0]) / den
        ok = (t > 0) & (s >= 0) & (s <= 1) & (t < best)
        best[ok] = t[ok]
    return Scan(np.where(np.isfinite(best), best, 0.0), np.radians(start_deg), np.radians(step_deg))


def true_line(T, f):
    """(a, c): unit in-plane normal a (2,) and offset c (mm) of face f's cut, a . xy = c in the lidar frame."""
    ax = {0: 2, 1: 1, 2: 0}[f]
    a = T[:3, :3][ax, :2]
    s = np.linalg.norm(a)
    return a / s, -T[ax, 3] / s


def line_order(truth, kind):
    """Expected line index of each face (dict), from the truth labels' beam order."""
    faces = [f for f in (0, 1, 2) if np.any(truth == f)]
    faces.sort(key=lambda f: np.flatnonzero(truth == f)[0])
    if kind == "outer":
        faces = [0] + [f for f in faces if f != 0]
    return {f: k for k, f in enumerate(faces)}


def line_errors(feat, T, order):
    """Per face: (offset of the fitted centroid from the true line, mm; angle error, deg)."""
    out = {}
    for f, k in order.items():
        a, c = true_line(T, f)
        L = feat.lines[k]
        ang = np.degrees(np.arcsin(min(1.0, abs(L.direction @ a))))
        out[f] = (abs(a @ L.point_mm - c), ang)
    return out


def joint_beams(face):
    """Beams where the truth face changes between two fixture faces."""
    i = np.flatnonzero((face[:-1] >= 0) & (face[1:] >= 0) & (face[:-1] != face[1:]))
    return np.concatenate([i, i + 1])


# Poses. Inner A: scan plane cuts the x and y edges (floor in the middle). Inner B: x and z
# edges (plate y=0 in the middle). Outer: the two wall bases, the ridge in between.
T_INNER_A = pose((1000, 900, 1000), (250, 0, 0), (0, 200, 0))
T_INNER_B = pose((1100, 900, 600), (300, 0, 0), (0, 0, 250))
T_OUTER = pose((-1000, -900, 900), (0, 250, 0), (250, 0, 0))
T_TWO_FACES = pose((1000, 900, 200), (300, 0, 200), (0, 300, 200))  # horizontal: misses the floor

# Fixed tolerances for +-2 mm uniform range noise, from the line's length and point count
# (worst over 30 draws measured at about half of these): fine fan / coarse fan.
TOL_FINE = (0.6, 0.5)  # centroid offset from the true line, mm; direction error, deg
TOL_COARSE = (1.2, 1.2)
BAND_MM = FeatureParams().inlier_mm
SIGMA_MM = 2.0 / np.sqrt(3.0)  # of U[-2, 2] mm range noise


def mapped_truth(truth, order):
    """Truth labels translated to line indices (-1 stays)."""
    out = np.full(truth.size, -1)
    for f, k in order.items():
        out[truth == f] = k
    return out


def assert_lines(feat, T, order, tol):
    for f, (off, ang) in line_errors(feat, T, order).items():
        assert off <= tol[0], f"face {f}: centroid {off:.3g} mm off the true line (tol {tol[0]} mm)"
        assert ang <= tol[1], f"face {f}: direction {ang:.3g} deg off (tol {tol[1]} deg)"


def assert_labels_near_truth(feat, truth_lines, face):
    """Labels equal the truth except on the two beams either side of a true joint."""
    bad = np.flatnonzero(feat.labels != truth_lines)
    joints = joint_beams(face)
    far = [b for b in bad if joints.size == 0 or np.min(np.abs(joints - b)) > 1]
    assert not far, f"beams {far} mislabelled away from any joint"


# ---------------------------------------------------------------------------- line fitting


def test_fit_line_tls_recovers_a_line_exactly_and_orients_it_along_the_points():
    t = np.linspace(-200.0, 300.0, 50)
    d = np.array([np.cos(0.7), np.sin(0.7)])
    xy = np.array([400.0, 1200.0]) + t[:, None] * d
    L = fit_line_tls(xy)
    assert L.n_points == 50 and L.rms_mm < 1e-9
    assert np.allclose(L.direction, d, atol=1e-12)  # first -> last
    assert np.allclose(fit_line_tls(xy[::-1]).direction, -d, atol=1e-12)
    assert np.allclose(L.point_mm, xy.mean(axis=0), atol=1e-9)


def test_fit_line_tls_is_orthogonal_regression_not_y_on_x():
    # A steep line: ordinary least squares of y on x would be badly off, TLS is not.
    rng = np.random.default_rng(3)
    t = rng.uniform(-300, 300, 400)
    d = np.array([np.cos(np.radians(88.0)), np.sin(np.radians(88.0))])
    n = np.array([-d[1], d[0]])
    xy = t[:, None] * d + rng.normal(0, 1.0, 400)[:, None] * n + [100.0, 900.0]
    L = fit_line_tls(xy[np.argsort(t)])
    assert np.degrees(np.arccos(abs(L.direction @ d))) < 0.05  # deg; s.e. ~0.006 deg
    assert abs(L.rms_mm - 1.0) < 0.1  # mm, sigma 1 mm


def test_line2d_normal_faces_the_lidar_distances_are_signed_and_lines_intersect():
    L = fit_line_tls(np.array([[-100.0, 1000.0], [100.0, 1000.0]]))  # y = 1000
    assert np.allclose(L.normal, [0.0, -1.0])
    assert np.allclose(L.distance_mm(np.array([[0.0, 990.0], [5.0, 1003.0]])), [10.0, -3.0])
    M = fit_line_tls(np.array([[300.0, 0.0], [300.0, 2000.0]]))  # x = 300
    assert np.allclose(L.intersect(M), [300.0, 1000.0])
    assert L.angle_to_deg(M) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="parallel"):
        L.intersect(fit_line_tls(np.array([[0.0, 500.0], [10.0, 500.0]])))


@pytest.mark.parametrize("xy", [np.zeros((1, 2)), np.zeros((3, 2)), np.array([[0.0, 1.0], [np.nan, 2.0]])])
def test_fit_line_tls_rejects_too_few_coincident_or_non_finite_points(xy):
    with pytest.raises(ValueError):
        fit_line_tls(xy)


# ---------------------------------------------------------------------------- noise-free


@pytest.mark.parametrize("T", [T_INNER_A, T_INNER_B], ids=["floor-in-middle", "wall-in-middle"])
def test_noise_free_inner_corner_labels_and_lines_are_exact(T):
    scan, tr = make_scan(T, INNER)
    counts = [int(np.sum(tr["face"] == f)) for f in range(3)]
    assert min(counts) >= 40, counts  # the generator shows all three faces
    feat = extract_corner(scan, "inner", scan_id=1)
    order = line_order(tr["truth"], "inner")
    # Beams are split between lines at the beam angle of each joint, where the visible surface
    # switches, so noise-free every beam is right, even the ones beside a joint.
    assert np.array_equal(feat.labels, mapped_truth(tr["truth"], order))
    assert_lines(feat, T, order, (1e-6, 1e-6))  # mm, deg
    assert feat.kind is FixtureKind.INNER and [s[2] for s in feat.segments] == [0, 1, 2]
    for first, last, k in feat.segments:
        beams = np.flatnonzero(feat.labels == k)
        assert (first, last) == (beams[0], beams[-1])
        assert feat.lines[k].n_points == beams.size
    assert all(L.rms_mm < 1e-6 for L in feat.lines)


def test_noise_free_outer_corner_fits_the_floor_as_line_0_from_both_pieces():
    scan, tr = make_scan(T_OUTER, OUTER)
    feat = extract_corner(scan, "outer")
    order = line_order(tr["truth"], "outer")
    assert order[0] == 0
    assert np.array_equal(feat.labels, mapped_truth(tr["truth"], order))
    assert_lines(feat, T_OUTER, order, (1e-6, 1e-6))  # mm, deg
    assert [s[2] for s in feat.segments] == [0, 1, 2, 0]
    floor = np.flatnonzero(tr["face"] == 0)
    pieces = np.split(floor, np.flatnonzero(np.diff(floor) > 1) + 1)
    assert len(pieces) == 2  # the generator shows floor, wall, wall, floor
    assert feat.segments[0][:2] == (pieces[0][0], pieces[0][-1])
    assert feat.segments[3][:2] == (pieces[1][0], pieces[1][-1])
    assert feat.lines[0].n_points == floor.size


@pytest.mark.parametrize(
    "T, patches, kind",
    [(T_INNER_A, INNER, "inner"), (T_OUTER, OUTER, "outer")],
    ids=["inner", "outer"],
)
def test_coarse_beam_fan_works(T, patches, kind):
    scan, tr = make_scan(T, patches, FAN_COARSE)
    order = line_order(tr["truth"], kind)
    feat = extract_corner(scan, kind)
    assert np.array_equal(feat.labels, mapped_truth(tr["truth"], order))
    assert_lines(feat, T, order, (1e-6, 1e-6))  # mm, deg
    for seed in range(5):
        scan, tr = make_scan(T, patches, FAN_COARSE, lam=2.0, rng=np.random.default_rng(seed))
        feat = extract_corner(scan, kind)
        assert_lines(feat, T, order, TOL_COARSE)
        assert_labels_near_truth(feat, mapped_truth(tr["truth"], order), tr["face"])


def test_reversed_beam_order_reverses_the_lines():
    scan, _ = make_scan(T_INNER_A, INNER)
    rev = Scan(
        scan.ranges_mm[::-1], scan.start_angle_rad + scan.step_rad * (scan.n_beams - 1), -scan.step_rad
    )
    a, b = extract_corner(scan), extract_corner(rev)
    assert np.array_equal(b.labels[::-1], np.where(a.labels >= 0, 2 - a.labels, -1))
    for k in range(3):
        assert np.allclose(b.lines[2 - k].direction, -a.lines[k].direction, atol=1e-9)
        assert np.allclose(b.lines[2 - k].normal, a.lines[k].normal, atol=1e-9)


# ---------------------------------------------------------------------------- noise and clutter


@pytest.mark.parametrize(
    "T, patches, kind",
    [(T_INNER_A, INNER, "inner"), (T_INNER_B, INNER, "inner"), (T_OUTER, OUTER, "outer")],
    ids=["inner-A", "inner-B", "outer"],
)
def test_two_mm_noise_lines_within_tolerance_and_labels_off_only_at_joints(T, patches, kind):
    order = line_order(make_scan(T, patches)[1]["truth"], kind)
    for seed in range(8):
        scan, tr = make_scan(T, patches, lam=2.0, rng=np.random.default_rng(seed))
        feat = extract_corner(scan, kind, scan_id=seed)
        assert_lines(feat, T, order, TOL_FINE)
        assert_labels_near_truth(feat, mapped_truth(tr["truth"], order), tr["face"])
        # Range noise (sigma 1.15 mm) shows across the line times the cosine of the incidence.
        for k, L in enumerate(feat.lines):
            expected = SIGMA_MM * np.sqrt(np.mean((scan.directions()[feat.labels == k] @ L.normal) ** 2))
            assert abs(L.rms_mm / expected - 1) < 0.35, (k, L.rms_mm, expected)  # >= 40 points: ~5 s.e.


@pytest.mark.parametrize(
    "T, patches, clutter, kind",
    [
        (T_INNER_A, INNER, INNER_CLUTTER, "inner"),
        (T_INNER_B, INNER, INNER_CLUTTER, "inner"),
        (T_OUTER, OUTER, OUTER_CLUTTER, "outer"),
    ],
    ids=["inner-A", "inner-B", "outer"],
)
def test_clutter_mixed_points_spikes_and_dropouts_are_never_labelled(T, patches, clutter, kind):
    order = line_order(make_scan(T, patches)[1]["truth"], kind)
    far_mixed = 0
    for seed in range(6):
        scan, tr = make_scan(
            T, patches + clutter, lam=2.0, mixed=True, spikes=6, dropout=0.03, rng=np.random.default_rng(seed)
        )
        # The generator really made a mess: clutter of every kind, edges, spikes, dropouts.
        assert {10, 11, 12} <= set(tr["tag"].tolist()) and tr["mixed"].size >= 2
        assert np.sum(scan.ranges_mm == 0) >= 10
        feat = extract_corner(scan, kind, scan_id=seed)
        on = feat.labels >= 0
        clutter_beams = (tr["tag"] >= 10) & ~np.isin(np.arange(scan.n_beams), tr["mixed"])
        assert not np.any(on & clutter_beams), "a background return was labelled on a face"
        assert not np.any(on[tr["spikes"]]), "a spike was labelled on a face"
        assert not np.any(on & (scan.ranges_mm == 0))
        # Mixed edge points farther than the inlier band from their plate must stay out; ones
        # inside the band cannot be told from the plate.
        xy = scan.points_xy()[tr["mixed"]]
        for i, f, p in zip(tr["mixed"], tr["mixed_face"], xy):
            a, c = true_line(T, f)
            if abs(a @ p - c) > BAND_MM:
                far_mixed += 1
                assert not on[i], f"mixed edge beam {i} ({abs(a @ p - c):.0f} mm off its plate) labelled"
        assert_lines(feat, T, order, TOL_FINE)
        truth = mapped_truth(tr["truth"], order)
        near_band = np.isin(np.arange(scan.n_beams), tr["mixed"]) & on  # in-band mixed points
        truth[near_band] = feat.labels[near_band]
        assert_labels_near_truth(feat, truth, tr["face"])
    assert far_mixed >= 6  # the mixed-point check above was not vacuous


def test_seeded_random_poses_in_clutter():
    """Random inner-corner views; those with three faces of >= 15 beams whose lines are >= 20 deg
    apart in the scan plane are all extracted, labels off only beside joints, lines in tolerance."""
    rng = np.random.default_rng(11)
    edges = [lambda s: (s, 0, 0), lambda s: (0, s, 0), lambda s: (0, 0, s)]
    tried = 0
    while tried < 25:
        o = rng.uniform(0.3, 1.0, 3)
        o *= rng.uniform(900, 1800) / np.linalg.norm(o)
        e1, e2 = rng.choice(3, 2, replace=False)
        T = pose(o, edges[e1](rng.uniform(60, 380)), edges[e2](rng.uniform(60, 380)))
        _, clean = make_scan(T, INNER)
        dirs = [true_line(T, f)[0] for f in range(3)]
        min_angle = min(
            np.degrees(np.arccos(min(1.0, abs(dirs[i] @ dirs[j])))) for i, j in ((0, 1), (0, 2), (1, 2))
        )
        runs = np.count_nonzero(np.diff(clean["face"]))
        if min(np.sum(clean["face"] == f) for f in range(3)) < 15 or min_angle < 20 or runs != 4:
            continue
        tried += 1
        scan, tr = make_scan(T, INNER + INNER_CLUTTER, lam=2.0, mixed=True, spikes=3, dropout=0.02, rng=rng)
        feat = extract_corner(scan, "inner", scan_id=tried)
        order = line_order(clean["face"], "inner")
        for f, (off, ang) in line_errors(feat, T, order).items():
            L = feat.lines[order[f]]
            t = (feat.points(scan, order[f]) - L.point_mm) @ L.direction
            se_deg = np.degrees(SIGMA_MM / np.sqrt(np.sum(t**2)))  # standard error of the direction
            assert off < 1.0 and ang < 5 * se_deg + 0.05, (tried, f, off, ang, se_deg)  # mm; deg
        assert not np.any(
            (feat.labels >= 0) & (tr["tag"] >= 10) & ~np.isin(np.arange(scan.n_beams), tr["mixed"])
        )


@pytest.mark.parametrize("y_edge, n_short", [(391.0, 12), (396.0, 10), (398.5, 9)])
def test_short_face_down_to_min_points_is_found(y_edge, n_short):
    T = pose((1000, 900, 1000), (250, 0, 0), (0, y_edge, 0))
    _, clean = make_scan(T, INNER)
    order = line_order(clean["face"], "inner")
    short = min(range(3), key=lambda f: np.sum(clean["face"] == f))
    assert np.sum(clean["face"] == short) == n_short
    for seed in range(5):
        scan, tr = make_scan(T, INNER + INNER_CLUTTER, lam=2.0, rng=np.random.default_rng(seed))
        feat = extract_corner(scan, "inner")
        assert_labels_near_truth(feat, mapped_truth(tr["truth"], order), tr["face"])
        assert abs(np.sum(feat.labels == order[short]) - n_short) <= 1


# ---------------------------------------------------------------------------- failures


def test_two_faces_only_raises_naming_the_scan():
    scan, tr = make_scan(T_TWO_FACES, INNER + INNER_CLUTTER, lam=2.0)
    assert np.sum(tr["face"] == 0) == 0 and min(np.sum(tr["face"] == f) for f in (1, 2)) > 100
    with pytest.raises(FeatureError, match=r"^scan 17: only 2 of 3 corner faces found$") as e:
        extract_corner(scan, "inner", scan_id=17)
    assert e.value.scan == 17


def test_no_returns():
    with pytest.raises(FeatureError, match=r"^scan \?: no returns$"):
        extract_corner(Scan(np.zeros(841), np.radians(55), np.radians(1 / 12)))
    scan, _ = make_scan(T_INNER_A, INNER)
    with pytest.raises(FeatureError, match="no returns"):
        extract_corner(scan, params=FeatureParams(max_range_mm=500.0))


def test_wrong_kind_of_corner_is_refused():
    with pytest.raises(FeatureError, match="do not meet at a concave corner"):
        extract_corner(make_scan(T_OUTER, OUTER + OUTER_CLUTTER, lam=2.0)[0], "inner", scan_id=3)
    with pytest.raises(FeatureError, match="of 4 outer-corner segments"):
        extract_corner(make_scan(T_INNER_A, INNER + INNER_CLUTTER, lam=2.0)[0], "outer", scan_id=3)
    with pytest.raises(ValueError, match="kind"):
        extract_corner(make_scan(T_INNER_A, INNER)[0], "corner")


BOWL = [(-500, 1000), (-150, 1500), (150, 1500)]  # two concave-meeting walls seen from the origin


def test_nearly_parallel_lines_raise_degenerate_scan_error_with_the_angle():
    tan6 = np.tan(np.radians(6))
    with pytest.raises(DegenerateScanError, match=r"lines nearly parallel \(6\.0 deg\)"):
        extract_corner(polyline_scan(BOWL + [(450, 1500 - 300 * tan6)]), scan_id=5)
    # A U: first and last lines 5 deg apart, each joint fine on its own.
    with pytest.raises(DegenerateScanError, match=r"lines nearly parallel \(5\.0 deg\)"):
        extract_corner(
            polyline_scan(
                [(-300, 1000), (-300, 1500), (300, 1500), (300 - 500 * np.tan(np.radians(5)), 1000)]
            )
        )
    assert len(extract_corner(polyline_scan(BOWL + [(500, 1000)])).segments) == 3  # the control


def test_ridge_is_not_an_inner_corner():
    with pytest.raises(FeatureError, match="segments do not meet at a concave corner"):
        extract_corner(polyline_scan([(-500, 1500), (-150, 1000), (150, 1000), (500, 1500)]))


def test_too_short_face_raises_with_its_count():
    # The last piece (in beam order, on a fan sweeping clockwise) is 5 beams long.
    V = BOWL + [(159, 1486.5)]
    fan = Scan(polyline_scan(V).ranges_mm[::-1], np.radians(55 + 840 / 12), -np.radians(1 / 12))
    assert np.sum(fan.valid()) > 300
    with pytest.raises(FeatureError, match=r"^scan 9: face 3 has only 5 points \(need 8\)$"):
        extract_corner(fan, scan_id=9)
    assert extract_corner(fan, params=FeatureParams(min_points_per_face=5)).lines[2].n_points == 5


def test_feature_params_are_validated():
    with pytest.raises(ValueError, match="inlier_mm"):
        FeatureParams(inlier_mm=0.0)
    with pytest.raises(ValueError, match="max_gap_beams"):
        FeatureParams(max_gap_beams=-1)


# ---------------------------------------------------------------------------- API details


def test_points_returns_each_lines_inliers():
    scan, _ = make_scan(T_OUTER, OUTER + OUTER_CLUTTER, lam=2.0)
    feat = extract_corner(scan, "outer")
    assert isinstance(feat, CornerFeature) and isinstance(feat.lines[0], Line2D)
    for k, L in enumerate(feat.lines):
        xy = feat.points(scan, k)
        assert xy.shape == (L.n_points, 2)
        refit = fit_line_tls(xy)
        assert np.allclose(refit.point_mm, L.point_mm) and np.allclose(refit.direction, L.direction)
        assert np.all(np.abs(L.distance_mm(xy)) <= BAND_MM)
    with pytest.raises(ValueError, match="beams"):
        feat.points(Scan(np.ones(10), 0.0, 0.01), 0)


# ---------------------------------------------------------------------------- fast and careful pass
#
# extract_corner answers from a lean pass when its result passes every check the careful pass
# makes, and leaves every other scan to the careful pass. These tests hold the two together.


def assert_same_lines(a, b, tol_mm=1e-9, tol_dir=1e-12):
    """Lines of features a and b equal to rounding (mm; unit-vector components)."""
    for k, (la, lb) in enumerate(zip(a.lines, b.lines)):
        assert la.n_points == lb.n_points, k
        assert np.allclose(la.point_mm, lb.point_mm, rtol=0, atol=tol_mm), k
        assert np.allclose(la.direction, lb.direction, rtol=0, atol=tol_dir), k
        assert abs(la.rms_mm - lb.rms_mm) < tol_mm, k


@pytest.mark.parametrize("iterations", [5, 1], ids=["settled", "one-assignment"])
@pytest.mark.parametrize(
    "T, patches, kind, fan",
    [
        (T_INNER_A, INNER, "inner", FAN_FINE),
        (T_INNER_B, INNER, "inner", FAN_FINE),
        (T_OUTER, OUTER, "outer", FAN_FINE),
        (T_INNER_A, INNER, "inner", FAN_COARSE),
        (T_OUTER, OUTER, "outer", FAN_COARSE),
    ],
    ids=["inner-A", "inner-B", "outer", "inner-A-coarse", "outer-coarse"],
)
def test_fast_pass_answers_noise_free_views_exactly_as_the_careful_pass(T, patches, kind, fan, iterations):
    # One assignment (refit_iterations=1) is kept unsettled, as the careful pass keeps it.
    scan, tr = make_scan(T, patches, fan)
    p = FeatureParams(refit_iterations=iterations)
    fast = _fast_extract(scan, kind, p)
    assert fast is not None, "the fast pass gave a clean noise-free view to the careful pass"
    careful = _careful_extract(scan, kind, "c", p)
    assert np.array_equal(fast.labels, mapped_truth(tr["truth"], line_order(tr["truth"], kind)))
    assert np.array_equal(fast.labels, careful.labels) and fast.segments == careful.segments
    assert_same_lines(fast, careful)
    public = extract_corner(scan, kind, params=p)
    assert np.array_equal(public.labels, fast.labels) and public.segments == fast.segments


def _random_inner_views(rng, n):
    """n (scan, truth) inner-corner views in clutter, 2 mm noise, mixed edges, spikes, dropouts,
    each showing three faces of >= 15 beams (as test_seeded_random_poses_in_clutter draws them)."""
    edges = [lambda s: (s, 0, 0), lambda s: (0, s, 0), lambda s: (0, 0, s)]
    views = []
    while len(views) < n:
        o = rng.uniform(0.3, 1.0, 3)
        o *= rng.uniform(900, 1800) / np.linalg.norm(o)
        e1, e2 = rng.choice(3, 2, replace=False)
        T = pose(o, edges[e1](rng.uniform(60, 380)), edges[e2](rng.uniform(60, 380)))
        _, clean = make_scan(T, INNER)
        if min(np.sum(clean["face"] == f) for f in range(3)) < 15 or np.count_nonzero(np.diff(clean["face"])) != 4:
            continue
        views.append(make_scan(T, INNER + INNER_CLUTTER, lam=2.0, mixed=True, spikes=3, dropout=0.02, rng=rng))
    return [(scan, "inner") for scan, _ in views]


def test_fast_and_careful_pass_agree_on_noisy_cluttered_views_up_to_one_beam_at_a_joint():
    views = _random_inner_views(np.random.default_rng(11), 30)
    for seed in range(4):
        for T, patches, clutter, kind in (
            (T_INNER_A, INNER, INNER_CLUTTER, "inner"),
            (T_INNER_B, INNER, INNER_CLUTTER, "inner"),
            (T_OUTER, OUTER, OUTER_CLUTTER, "outer"),
        ):
            scan, _ = make_scan(
                T, patches + clutter, lam=2.0, mixed=True, spikes=6, dropout=0.03, rng=np.random.default_rng(seed)
            )
            views.append((scan, kind))
    answered = identical = 0
    for i, (scan, kind) in enumerate(views):
        fast = _fast_extract(scan, kind, FeatureParams())
        if fast is None:
            continue
        answered += 1
        careful = _careful_extract(scan, kind, i, FeatureParams())
        assert [s[2] for s in fast.segments] == [s[2] for s in careful.segments], i
        diff = np.flatnonzero(fast.labels != careful.labels)
        if diff.size == 0:
            identical += 1
            assert fast.segments == careful.segments, i
            assert_same_lines(fast, careful)
            continue
        # Noise can leave a beam beside a joint in the band of both lines; each pass then keeps
        # the side its own start led it to. Anything else would be a different answer.
        joints = np.array([b for first, last, _ in careful.segments for b in (first, last)])
        assert diff.size <= 2 and all(np.min(np.abs(joints - b)) <= 1 for b in diff), (i, diff)
        for la, lb in zip(fast.lines, careful.lines):
            turn = np.degrees(np.arcsin(min(1.0, abs(la.direction @ lb.normal))))
            # One beam more or less on a >= 15-beam face under 2 mm noise: measured <= 0.27 deg
            # and 0.05 mm over 600 such views.
            assert turn < 0.5 and abs(lb.distance_mm(la.point_mm)[0]) < 0.2, (i, turn)
    assert answered >= 0.9 * len(views), f"the fast pass answered only {answered} of {len(views)} views"
    assert identical >= 0.8 * answered


def _failing_views():
    """Scans the careful pass refuses (see the failure tests above), with the kind asked for."""
    tan6, tan5 = np.tan(np.radians(6)), np.tan(np.radians(5))
    short = polyline_scan(BOWL + [(159, 1486.5)])
    return {
        "two-faces": (make_scan(T_TWO_FACES, INNER + INNER_CLUTTER, lam=2.0)[0], "inner", FeatureParams()),
        "outer-as-inner": (make_scan(T_OUTER, OUTER + OUTER_CLUTTER, lam=2.0)[0], "inner", FeatureParams()),
        "inner-as-outer": (make_scan(T_INNER_A, INNER + INNER_CLUTTER, lam=2.0)[0], "outer", FeatureParams()),
        "parallel-6deg": (polyline_scan(BOWL + [(450, 1500 - 300 * tan6)]), "inner", FeatureParams()),
        "u-shape": (
            polyline_scan([(-300, 1000), (-300, 1500), (300, 1500), (300 - 500 * tan5, 1000)]),
            "inner",
            FeatureParams(),
        ),
        "ridge": (polyline_scan([(-500, 1500), (-150, 1000), (150, 1000), (500, 1500)]), "inner", FeatureParams()),
        "short-face": (
            Scan(short.ranges_mm[::-1], np.radians(55 + 840 / 12), -np.radians(1 / 12)),
            "inner",
            FeatureParams(),
        ),
        "no-returns": (Scan(np.zeros(841), np.radians(55), np.radians(1 / 12)), "inner", FeatureParams()),
        "out-of-range": (make_scan(T_INNER_A, INNER)[0], "inner", FeatureParams(max_range_mm=500.0)),
    }


@pytest.mark.parametrize("name", list(_failing_views()))
def test_fast_pass_leaves_every_refusal_to_the_careful_pass(name):
    scan, kind, p = _failing_views()[name]
    with pytest.raises(FeatureError):  # the careful pass refuses it ...
        _careful_extract(scan, kind, 0, p)
    assert _fast_extract(scan, kind, p) is None  # ... so the fast pass must not answer


def test_fast_pass_defers_when_a_neighbouring_segment_meets_the_chain():
    # Four sides of a polygon around the lidar: every joint concave, two windows of three
    # faces pass. The careful pass picks the one with more points; the fast pass, seeing a
    # neighbour meet its chain, leaves the choice to it.
    corner_deg = np.array([50.0, 72.0, 90.0, 106.0, 130.0])
    a = np.radians(corner_deg)
    scan = polyline_scan(np.column_stack([1400 * np.cos(a), 1400 * np.sin(a)]))
    assert _fast_extract(scan, "inner", FeatureParams()) is None
    feat = extract_corner(scan, "inner")
    careful = _careful_extract(scan, "inner", 0, FeatureParams())
    assert feat.segments == careful.segments and np.array_equal(feat.labels, careful.labels)
    # Beams per side of the fan (55 deg + i/12 deg): the last three sides hold more beams.
    vertex_beam = np.round((corner_deg[1:4] - 55.0) * 12).astype(int)  # the three inner corners
    sides = np.diff(np.r_[0, vertex_beam, 840])
    assert sides[1:].sum() > sides[:3].sum()
    assert [s[1] for s in feat.segments[1:]] == [vertex_beam[2] - 1, 840]


@pytest.mark.parametrize("n", [1, 2, 5, 6, 101, 840])
def test_median_is_numpys(n):
    a = np.random.default_rng(n).integers(0, 7, n).astype(float)  # ties on purpose
    assert median(a) == np.median(a)
