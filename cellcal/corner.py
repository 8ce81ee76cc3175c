"""Closed-form pose of the orthogonal corner from one scan (paper section 2.2).

The scan plane (lidar z = 0) cuts the three faces in three lines: L1 on the floor pi1 (x-y),
L2 on pi2 (x-z), L3 on pi3 (y-z). Their pairwise intersections lie on the corner's axis lines:
P1 = L1 ^ L2 on x, P2 = L1 ^ L3 on y, P3 = L2 ^ L3 on z. The foot of the vertex O on the scan
plane is the orthocentre H of P1 P2 P3 (the paper's property 2) and |OH| follows from
OP1 perpendicular to OP2. The two roots O = H +- |OH| e_z mirror each other through the scan plane.

Unlike the paper's rule, which holds for its own configuration only, the sign of each axis is
fixed by which side of the axis lines the measured face points lie (on pi2 the points have
x > 0 and z > 0, on pi3 y > 0 and z > 0, for the inner and the exterior corner alike), and the
root by handedness: with the axis signs fixed that way, exactly one root gives a right-handed
triad. This works in every configuration where the scan cuts all three faces.

Which line is which face cannot be told from one scan alone: an inner corner looks the same
after a cyclic relabelling of its faces (a 120 deg turn about its diagonal) and after a
reflection through the scan plane combined with swapping two faces. ``corner_candidates`` lists
the admissible labellings; ``cellcal.labelling`` picks one consistent set over a campaign.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import DegenerateScanError
from .fixture import FixtureKind
from .geometry import inv_T

__all__ = [
    "FLOOR",
    "WALL_XZ",
    "WALL_YZ",
    "CornerLines",
    "CornerCandidate",
    "corner_pose",
    "corner_pose_planes",
    "corner_poses_planes",
    "corner_candidates",
    "corner_candidates_many",
    "corner_candidates_arrays",
    "corner_readings",
    "reading_parity",
    "labellings",
    "orthocentre",
]

FLOOR, WALL_XZ, WALL_YZ = 0, 1, 2

MIN_LINE_ANGLE_DEG = 5.0
MIN_TRIANGLE_ANGLE_DEG = 1.0


@dataclass(frozen=True, eq=False)
class CornerLines:
    """The three scan lines of one scan, in the lidar's scan plane (mm).

    points: (3, 2) a point on each line; directions: (3, 2) unit direction of each line;
    face_points: three (m_k, 2) arrays of the measured points on each line. Row k is "line k"
    of the feature extractor, not yet a face.
    """

    points: np.ndarray
    directions: np.ndarray
    face_points: tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True, eq=False)
class CornerCandidate:
    """One admissible reading of a scan: ``faces[k]`` is the face (FLOOR, WALL_XZ, WALL_YZ) of
    line k and ``T_lidar_corner`` (4, 4, mm) the corner pose under that reading."""

    faces: tuple[int, int, int]
    T_lidar_corner: np.ndarray

    @property
    def parity(self) -> int:
        """+1 for an even permutation of (0, 1, 2) (a cyclic relabelling), -1 for an odd one."""
        return reading_parity(self.faces)


def reading_parity(faces) -> int:
    """+1 for an even permutation ``faces`` of (0, 1, 2) (a cyclic relabelling), -1 for an odd one."""
    p = _PARITY.get(faces) if isinstance(faces, tuple) else None
    return _parity(faces) if p is None else p


def _parity(f) -> int:
    inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if f[i] > f[j])
    return 1 if inversions % 2 == 0 else -1


_PARITY = {f: _parity(f) for f in permutations(range(3))}


def orthocentre(P1: np.ndarray, P2: np.ndarray, P3: np.ndarray) -> np.ndarray:
    """Orthocentre (..., 2) of the triangle P1 P2 P3 (each (..., 2), mm).

    Solves (H - P1) . (P3 - P2) = 0 and (H - P2) . (P3 - P1) = 0 (the altitudes from P1 and P2),
    which is the paper's eqs. (3)-(4) written as a 2 x 2 linear system (Cramer's rule).
    """
    a, b = P3 - P2, P3 - P1
    r1 = np.sum(P1 * a, axis=-1)
    r2 = np.sum(P2 * b, axis=-1)
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return np.stack([(r1 * b[..., 1] - a[..., 1] * r2) / det, (a[..., 0] * r2 - r1 * b[..., 0]) / det], axis=-1)


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


_PAIRS = ((0, 1, "L1 (floor)", "L2 (x-z face)"), (0, 2, "L1 (floor)", "L3 (y-z face)"), (1, 2, "L2 (x-z face)", "L3 (y-z face)"))


def corner_poses(points: np.ndarray, directions: np.ndarray, wall_sums: np.ndarray, wall_counts: np.ndarray):
    """Closed-form T_lidar_corner of N scans at once.

    points, directions: (N, 3, 2) a point and the unit direction of each scan's line per face
    (FLOOR, WALL_XZ, WALL_YZ), lidar frame, mm. wall_sums: (N, 2, 2) sum of the measured points
    on the x-z and the y-z face; wall_counts: (N, 2) their numbers (the axis signs only need
    these sums). Returns (T (N, 4, 4), reasons): reasons[k] is None for a good scan, else why
    the scan gives no pose (T[k] is then NaN).
    """
    p = np.asarray(points, dtype=float)
    d = np.asarray(directions, dtype=float)
    N = p.shape[0]
    reasons: list[str | None] = [None] * N
    P = np.empty((N, 3, 2))
    for n, (a, b, na, nb) in enumerate(_PAIRS):
        cross = _cross2(d[:, a], d[:, b])
        angle = np.degrees(np.arcsin(np.minimum(1.0, np.abs(cross))))
        for k in np.flatnonzero(angle < MIN_LINE_ANGLE_DEG):
            reasons[k] = reasons[k] or f"lines {na} and {nb} nearly parallel ({angle[k]:.1f} deg, need {MIN_LINE_ANGLE_DEG:g})"
        with np.errstate(divide="ignore", invalid="ignore"):
            s = _cross2(p[:, b] - p[:, a], d[:, b]) / cross
        P[:, n] = p[:, a] + s[:, None] * d[:, a]
    P1, P2, P3 = P[:, 0], P[:, 1], P[:, 2]

    def ang(A, B, Cc):
        u, v = B - A, Cc - A
        c = np.sum(u * v, axis=-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
        return np.degrees(np.arccos(np.clip(c, -1, 1)))

    with np.errstate(divide="ignore", invalid="ignore"):
        angles = np.stack([ang(P1, P2, P3), ang(P2, P1, P3), ang(P3, P1, P2)], axis=1)
        H = orthocentre(P1, P2, P3)
    h2 = np.sum((H - P1) * (P2 - H), axis=-1)
    with np.errstate(invalid="ignore"):
        suspect = np.any(angles >= 90.0, axis=1) | np.any(angles < MIN_TRIANGLE_ANGLE_DEG, axis=1)
    suspect |= ~np.all(np.isfinite(angles), axis=1) | ~(h2 > 0.0)
    for k in np.flatnonzero(suspect).tolist():
        if reasons[k]:
            continue
        a = angles[k]
        if np.any(a >= 90.0) or np.any(a < MIN_TRIANGLE_ANGLE_DEG) or not np.all(np.isfinite(a)):
            i = int(np.argmax(a)) if np.any(a >= 90.0) else int(np.argmin(a))
            reasons[k] = (
                f"triangle P1 P2 P3 is not acute (angle at P{i + 1} is {a[i]:.2f} deg): "
                "the three lines are not the cuts of an orthogonal corner"
            )
        elif not h2[k] > 0.0:
            reasons[k] = f"apex height^2 {h2[k]:.3g} mm^2 <= 0: no vertex above the scan plane"
    h = np.sqrt(np.maximum(h2, 0.0))

    P3d = np.concatenate([P, np.zeros((N, 3, 1))], axis=2)  # (N, 3 axes, 3)
    S = np.concatenate([np.asarray(wall_sums, dtype=float), np.zeros((N, 2, 1))], axis=2)  # (N, 2, 3)
    m = np.asarray(wall_counts, dtype=float)
    # Which wall(s) fix each axis' sign: x from the x-z face, y from the y-z face, z from both.
    use = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    T = np.full((N, 4, 4), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        for sigma in (1.0, -1.0):
            O = np.concatenate([H, (sigma * h)[:, None]], axis=1)  # (N, 3)
            u = P3d - O[:, None, :]  # (N, axis, 3): along the axis lines, unsigned yet
            # sum over a face's points of (p - O) . u = (S - m O) . u
            rel = S - m[:, :, None] * O[:, None, :]  # (N, wall, 3)
            s = np.einsum("aw,nwc,nac->na", use, rel, u)
            signs = np.sign(s)
            R = signs[:, None, :] * np.swapaxes(u, 1, 2) / np.linalg.norm(u, axis=2)[:, None, :]
            pick = (np.linalg.det(R) > 0) & np.isnan(T[:, 0, 0])
            T[pick, :3, :3] = R[pick]
            T[pick, :3, 3] = O[pick]
            T[pick, 3] = (0.0, 0.0, 0.0, 1.0)
    for k in np.flatnonzero(np.isnan(T[:, 0, 0])).tolist():
        if reasons[k] is None:
            reasons[k] = "the face points do not fix the axis signs (no right-handed corner frame)"
    good = np.array([r is None for r in reasons], dtype=bool)
    if np.any(good):
        U, _, Vt = np.linalg.svd(T[good, :3, :3])
        D = np.ones((U.shape[0], 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        T[good, :3, :3] = (U * D[:, None, :]) @ Vt
    T[~good] = np.nan
    return T, reasons


def corner_pose(
    floor: tuple[np.ndarray, np.ndarray, np.ndarray],
    wall_xz: tuple[np.ndarray, np.ndarray, np.ndarray],
    wall_yz: tuple[np.ndarray, np.ndarray, np.ndarray],
    scan="?",
) -> np.ndarray:
    """T_lidar_corner (4, 4, mm) from the three labelled scan lines of one scan.

    Each argument is (point (2,), unit direction (2,), face points (m, 2)) in the lidar's scan
    plane, mm. Raises DegenerateScanError (naming ``scan``) when lines are nearly parallel,
    the triangle P1 P2 P3 is not acute (impossible for an orthogonal corner: a sign of wrong
    segments or a badly non-orthogonal fixture), the apex height is not positive, or the face
    points do not fix an axis sign. See corner_poses for many scans at once.
    """
    lines = (floor, wall_xz, wall_yz)
    pts = np.array([np.asarray(l[0], dtype=float) for l in lines])[None]
    dirs = np.array([np.asarray(l[1], dtype=float) for l in lines])[None]
    walls = [np.asarray(l[2], dtype=float).reshape(-1, 2) for l in (wall_xz, wall_yz)]
    sums = np.array([w.sum(axis=0) for w in walls])[None]
    counts = np.array([len(w) for w in walls], dtype=float)[None]
    T, reasons = corner_poses(pts, dirs, sums, counts)
    if reasons[0]:
        raise DegenerateScanError(scan, reasons[0])
    return T[0]


def labellings(kind: FixtureKind | str) -> list[tuple[int, int, int]]:
    """Admissible face assignments of the extractor's lines 0, 1, 2.

    kind (FixtureKind.parse reads it): INNER, all 6 permutations (lines come in beam order;
    any face can be any line); OUTER, line 0 is the floor (its two pieces are collinear), the
    walls are lines 1 and 2 in either order (the two base readings).
    """
    if FixtureKind.parse(kind) is FixtureKind.INNER:
        return list(permutations(range(3)))
    return list(_BASE_READINGS)


def corner_candidates(lines: CornerLines, kind: FixtureKind | str, scan="?") -> list[CornerCandidate]:
    """All admissible readings of one scan, each with its corner pose.

    Raises DegenerateScanError when the geometry gives no pose (it does not depend on the
    reading: the three intersection points are the same). See corner_candidates_many.
    """
    out = corner_candidates_many([lines], kind, [scan])[0]
    if isinstance(out, DegenerateScanError):
        raise out
    return out


def corner_candidates_many(lines: list[CornerLines], kind: FixtureKind | str, scans=None) -> list:
    """corner_candidates for many scans in one batched closed-form solve.

    Only two closed-form solves per scan are needed: an even relabelling (a 120 deg turn about
    the diagonal) keeps the vertex and permutes the axes, so each reading's pose follows from the
    identity reading (even permutations) or one wall swap (odd ones) by permuting columns.
    Returns, per scan, its list of CornerCandidate or the DegenerateScanError that rejects it.
    """
    n = len(lines)
    sums = np.empty((n, 3, 2))
    counts = np.empty((n, 3))
    for k, L in enumerate(lines):
        for line, fp in enumerate(L.face_points):
            fp = np.asarray(fp, dtype=float).reshape(-1, 2)
            sums[k, line] = fp.sum(axis=0)
            counts[k, line] = len(fp)
    points = np.array([L.points for L in lines], dtype=float).reshape(n, 3, 2)
    directions = np.array([L.directions for L in lines], dtype=float).reshape(n, 3, 2)
    return corner_candidates_arrays(points, directions, sums, counts, kind, scans)


# The two closed-form readings (parity +1, -1): face of each line, and the line of each face
# (the wall swap is its own inverse).
_BASE_READINGS = ((FLOOR, WALL_XZ, WALL_YZ), (FLOOR, WALL_YZ, WALL_XZ))


def _reading_columns(faces: tuple[int, int, int]) -> tuple[int, np.ndarray]:
    """(base reading b, column order (4,)) such that the pose under reading ``faces`` is the
    base reading's pose with its columns taken in that order: face base[b][line] of the base
    reading is face faces[line] here, so its normal axis (column 2 - face) moves."""
    b = 0 if _PARITY[faces] == 1 else 1
    src = np.arange(4)
    for line in range(3):
        src[2 - faces[line]] = 2 - _BASE_READINGS[b][line]
    return b, src


def corner_readings(
    points: np.ndarray, directions: np.ndarray, line_sums: np.ndarray, line_counts: np.ndarray, kind: FixtureKind | str
) -> tuple[list[tuple[int, int, int]], np.ndarray, list[str | None]]:
    """Every admissible reading of n scans as arrays: corner_candidates_arrays without the
    CornerCandidate objects.

    Inputs as corner_candidates_arrays. Returns (readings, T, reasons): readings, the C face
    assignments (line k is face readings[c][k]), the same for every scan; T (n, C, 4, 4) the
    corner pose of each scan under each reading, lidar frame, mm (NaN for a rejected scan);
    reasons[k] None for a good scan, else why scan k gives no pose.
    """
    n = points.shape[0]
    line_of = np.array(_BASE_READINGS)  # (2, 3): the wall swap is its own inverse
    pts = points[:, line_of]  # (n, 2, 3 faces, 2)
    dirs = directions[:, line_of]
    sums = line_sums[:, line_of[:, 1:]]  # (n, 2, 2 walls, 2)
    counts = line_counts[:, line_of[:, 1:]]
    T, why = corner_poses(pts.reshape(-1, 3, 2), dirs.reshape(-1, 3, 2), sums.reshape(-1, 2, 2), counts.reshape(-1, 2))
    T = T.reshape(n, 2, 4, 4)
    reasons = [why[2 * k] or why[2 * k + 1] for k in range(n)]
    if FixtureKind.parse(kind) is FixtureKind.OUTER:
        return list(_BASE_READINGS), T, reasons
    readings = [tuple(int(f) for f in faces) for faces in labellings(kind)]
    out = np.empty((n, len(readings), 4, 4))
    for c, faces in enumerate(readings):
        b, src = _reading_columns(faces)
        out[:, c] = T[:, b][:, :, src]
    return readings, out, reasons


def corner_candidates_arrays(
    points: np.ndarray, directions: np.ndarray, line_sums: np.ndarray, line_counts: np.ndarray, kind: FixtureKind | str, scans=None
) -> list:
    """corner_candidates_many from arrays: per scan and extractor line (not yet a face),
    points (n, 3, 2) a point on the line and directions (n, 3, 2) its unit direction, lidar
    frame, mm; line_sums (n, 3, 2) the sum (mm) and line_counts (n, 3) the number of the
    measured points on the line. Returns, per scan, its list of CornerCandidate or the
    DegenerateScanError that rejects it.
    """
    readings, T, reasons = corner_readings(points, directions, line_sums, line_counts, kind)
    names = list(range(points.shape[0])) if scans is None else list(scans)
    return [
        DegenerateScanError(names[k], why) if why else [CornerCandidate(f, T[k, c]) for c, f in enumerate(readings)]
        for k, why in enumerate(reasons)
    ]


def corner_pose_planes(
    lines_by_face: np.ndarray,
    normals_corner: np.ndarray,
    T_lidar_corner0: np.ndarray,
    scan="?",
    iterations: int = 20,
    tol: float = 1e-12,
) -> np.ndarray:
    """T_lidar_corner (4, 4, mm) for a corner whose faces are not exactly perpendicular.

    lines_by_face: (3, 2, 2) per face (FLOOR, WALL_XZ, WALL_YZ): [point (2,), unit direction
    (2,)] of its scan line in the lidar frame, mm. normals_corner: (3, 3) unit normals of the
    three faces in the corner frame; all three planes pass through the vertex (the origin).
    T_lidar_corner0: a nearby pose (the orthogonal closed form) to start Gauss-Newton from.
    iterations, tol: at most ``iterations`` Gauss-Newton steps, fewer once every scan's step
    (rad and mm together) is shorter than tol.

    Each line lying in its plane gives two equations (its point and its direction), six in all
    for the six pose parameters: with the fixture's true angles the pose is exact again, where
    the orthogonal closed form is off by about the angle errors. See corner_poses_planes for many
    scans at once.
    """
    return corner_poses_planes(
        np.asarray(lines_by_face, dtype=float)[None], normals_corner, np.asarray(T_lidar_corner0)[None],
        scans=[scan], iterations=iterations, tol=tol,
    )[0]


def corner_poses_planes(
    lines_by_face: np.ndarray,
    normals_corner: np.ndarray,
    T_lidar_corner0: np.ndarray,
    scans=None,
    iterations: int = 20,
    tol: float = 1e-12,
) -> np.ndarray:
    """(N, 4, 4) T_lidar_corner of N scans at once: corner_pose_planes, batched.

    lines_by_face: (N, 3, 2, 2); normals_corner: (3, 3); T_lidar_corner0: (N, 4, 4); scans: N names
    for error messages.
    """
    L = np.asarray(lines_by_face, dtype=float)
    m = np.asarray(normals_corner, dtype=float)
    N = L.shape[0]
    zeros = np.zeros((N, 3, 1))
    p3 = np.concatenate([L[:, :, 0], zeros], axis=2)  # (N, 3, 3): line point per face
    d3 = np.concatenate([L[:, :, 1], zeros], axis=2)
    T = inv_T(np.asarray(T_lidar_corner0, dtype=float))  # T_corner_lidar
    mm = np.broadcast_to(m, (N, 3, 3))
    for it in range(iterations):
        R, t = T[:, :3, :3], T[:, :3, 3]
        q = np.einsum("nab,nfb->nfa", R, p3) + t[:, None, :]  # line points in the corner frame
        v = np.einsum("nab,nfb->nfa", R, d3)
        r = np.concatenate([np.sum(m * q, axis=2), np.sum(m * v, axis=2)], axis=1)  # (N, 6)
        # Perturbation T <- [exp(w) | e] T: dq = w x q + e, dv = w x v.
        J = np.zeros((N, 6, 6))
        J[:, :3, :3] = np.cross(q, mm)
        J[:, :3, 3:] = mm
        J[:, 3:, :3] = np.cross(v, mm)
        # Conditioning is a property of the geometry: checking the first step is enough.
        ok = np.linalg.cond(J) < 1e12 if it == 0 else np.ones(N, dtype=bool)
        if not np.all(ok):
            bad = int(np.flatnonzero(~ok)[0])
            name = scans[bad] if scans is not None else bad
            raise DegenerateScanError(name, "the scan lines do not fix the corner pose (singular system)")
        step = np.linalg.solve(J, -r[..., None])[..., 0]
        dR = Rotation.from_rotvec(step[:, :3]).as_matrix()
        T = T.copy()
        T[:, :3, :3] = dR @ R
        T[:, :3, 3] = np.einsum("nab,nb->na", dR, t) + step[:, 3:]
        if np.max(np.linalg.norm(step, axis=1)) < tol:
            break
    if not np.all(np.isfinite(T)):
        raise DegenerateScanError("?", "corner pose did not converge")
    return inv_T(T)
