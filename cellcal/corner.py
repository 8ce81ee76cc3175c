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

from .errors import DegenerateScanError
from .geometry import exp_so3, make_T, orthonormalize

__all__ = [
    "FLOOR",
    "WALL_XZ",
    "WALL_YZ",
    "CornerLines",
    "CornerCandidate",
    "corner_pose",
    "corner_pose_planes",
    "corner_candidates",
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
        f = self.faces
        inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if f[i] > f[j])
        return 1 if inversions % 2 == 0 else -1


def _intersect(p1, d1, p2, d2, scan, names) -> np.ndarray:
    """Intersection (2,) of two lines p + s d in the plane; rejects nearly parallel lines."""
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    angle = np.degrees(np.arcsin(min(1.0, abs(cross))))
    if angle < MIN_LINE_ANGLE_DEG:
        raise DegenerateScanError(
            scan, f"lines {names[0]} and {names[1]} nearly parallel ({angle:.1f} deg, need {MIN_LINE_ANGLE_DEG:g})"
        )
    w = p2 - p1
    s = (w[0] * d2[1] - w[1] * d2[0]) / cross
    return p1 + s * d1


def orthocentre(P1: np.ndarray, P2: np.ndarray, P3: np.ndarray) -> np.ndarray:
    """Orthocentre (2,) of the triangle P1 P2 P3 (each (2,), mm).

    Solves (H - P1) . (P3 - P2) = 0 and (H - P2) . (P3 - P1) = 0 (the altitudes from P1 and P2),
    which is the paper's eqs. (3)-(4) written as a 2 x 2 linear system.
    """
    A = np.array([P3 - P2, P3 - P1])
    b = np.array([P1 @ (P3 - P2), P2 @ (P3 - P1)])
    return np.linalg.solve(A, b)


def _triangle_angles_deg(P1, P2, P3) -> np.ndarray:
    def ang(a, b, c):
        u, v = b - a, c - a
        return np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1)))

    return np.array([ang(P1, P2, P3), ang(P2, P1, P3), ang(P3, P1, P2)])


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
    points do not fix an axis sign.
    """
    (p1, d1, _), (p2, d2, q2), (p3, d3, q3) = floor, wall_xz, wall_yz
    p1, d1, p2, d2, p3, d3 = (np.asarray(v, dtype=float) for v in (p1, d1, p2, d2, p3, d3))
    P1 = _intersect(p1, d1, p2, d2, scan, ("L1 (floor)", "L2 (x-z face)"))
    P2 = _intersect(p1, d1, p3, d3, scan, ("L1 (floor)", "L3 (y-z face)"))
    P3 = _intersect(p2, d2, p3, d3, scan, ("L2 (x-z face)", "L3 (y-z face)"))

    angles = _triangle_angles_deg(P1, P2, P3)
    if np.any(angles >= 90.0) or np.any(angles < MIN_TRIANGLE_ANGLE_DEG):
        k = int(np.argmax(angles)) if np.any(angles >= 90.0) else int(np.argmin(angles))
        raise DegenerateScanError(
            scan,
            f"triangle P1 P2 P3 is not acute (angle at P{k + 1} is {angles[k]:.2f} deg): "
            "the three lines are not the cuts of an orthogonal corner",
        )
    H = orthocentre(P1, P2, P3)
    h2 = (H - P1) @ (P2 - H)
    if not h2 > 0.0:
        raise DegenerateScanError(scan, f"apex height^2 {h2:.3g} mm^2 <= 0: no vertex above the scan plane")
    h = np.sqrt(h2)

    q2 = np.asarray(q2, dtype=float).reshape(-1, 2)
    q3 = np.asarray(q3, dtype=float).reshape(-1, 2)
    Pk = [np.append(P, 0.0) for P in (P1, P2, P3)]
    best = None
    for sigma in (1.0, -1.0):
        O = np.array([H[0], H[1], sigma * h])
        u = [P - O for P in Pk]  # along the x, y, z axis lines, unsigned yet
        signs = []
        # Axis sign: the face points on a face spanned by this axis lie on its positive side.
        for axis, pts in ((0, q2), (1, q3), (2, np.vstack([q2, q3]))):
            rel = np.column_stack([pts, np.zeros(len(pts))]) - O
            s = float(np.sum(rel @ u[axis]))
            if s == 0.0 or not np.isfinite(s):
                raise DegenerateScanError(scan, f"face points do not fix the sign of the {'xyz'[axis]} axis")
            signs.append(np.sign(s))
        R = np.column_stack([signs[k] * u[k] / np.linalg.norm(u[k]) for k in range(3)])
        if np.linalg.det(R) > 0:
            best = (R, O)
            break
    if best is None:
        raise DegenerateScanError(scan, "neither root gives a right-handed corner frame")
    R, O = best
    return make_T(orthonormalize(R), O)


def labellings(kind: str) -> list[tuple[int, int, int]]:
    """Admissible face assignments of the extractor's lines 0, 1, 2.

    inner: all 6 permutations (lines come in beam order; any face can be any line);
    outer: line 0 is the floor (its two pieces are collinear), the walls are lines 1 and 2 in
    either order.
    """
    if kind in ("inner", "inner-corner"):
        return list(permutations(range(3)))
    if kind in ("outer", "outer-corner"):
        return [(FLOOR, WALL_XZ, WALL_YZ), (FLOOR, WALL_YZ, WALL_XZ)]
    raise ValueError(f"unknown fixture kind {kind!r} (expected inner or outer)")


def corner_candidates(lines: CornerLines, kind: str, scan="?") -> list[CornerCandidate]:
    """All admissible readings of one scan, each with its corner pose.

    Raises DegenerateScanError if no labelling gives a pose (the geometry is degenerate under
    every reading); readings that fail individually are left out.
    """
    out: list[CornerCandidate] = []
    first_error: DegenerateScanError | None = None
    for faces in labellings(kind):
        by_face = [None, None, None]
        for line, face in enumerate(faces):
            by_face[face] = (lines.points[line], lines.directions[line], lines.face_points[line])
        try:
            T = corner_pose(by_face[FLOOR], by_face[WALL_XZ], by_face[WALL_YZ], scan=scan)
        except DegenerateScanError as e:
            first_error = first_error or e
            continue
        out.append(CornerCandidate(tuple(int(f) for f in faces), T))
    if not out:
        raise first_error or DegenerateScanError(scan, "no corner pose under any face labelling")
    return out


def corner_pose_planes(
    lines_by_face: np.ndarray,
    normals_corner: np.ndarray,
    T_lidar_corner0: np.ndarray,
    scan="?",
    max_iterations: int = 20,
    tol: float = 1e-12,
) -> np.ndarray:
    """T_lidar_corner (4, 4, mm) for a corner whose faces are not exactly perpendicular.

    lines_by_face: (3, 2, 2) per face (FLOOR, WALL_XZ, WALL_YZ): [point (2,), unit direction
    (2,)] of its scan line in the lidar frame, mm. normals_corner: (3, 3) unit normals of the
    three faces in the corner frame; all three planes pass through the vertex (the origin).
    T_lidar_corner0: a nearby pose (the orthogonal closed form) to start Gauss-Newton from.

    Each line lying in its plane gives two equations (its point and its direction), six in all
    for the six pose parameters: with the fixture's true angles the pose is exact again, where
    the orthogonal closed form is off by about the angle errors.
    """
    L = np.asarray(lines_by_face, dtype=float)
    m = np.asarray(normals_corner, dtype=float)
    p3 = np.column_stack([L[:, 0], np.zeros(3)])
    d3 = np.column_stack([L[:, 1], np.zeros(3)])
    T = np.linalg.inv(np.asarray(T_lidar_corner0, dtype=float))  # T_corner_lidar
    for _ in range(max_iterations):
        R, t = T[:3, :3], T[:3, 3]
        q = p3 @ R.T + t  # line points in the corner frame
        v = d3 @ R.T
        r = np.concatenate([np.sum(m * q, axis=1), np.sum(m * v, axis=1)])
        # Perturbation T <- [exp(w) | e] T: dq = w x q + e, dv = w x v.
        J = np.zeros((6, 6))
        J[:3, :3] = np.cross(q, m)
        J[:3, 3:] = m
        J[3:, :3] = np.cross(v, m)
        try:
            step = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError:
            raise DegenerateScanError(scan, "the scan lines do not fix the corner pose (singular system)") from None
        dR = exp_so3(step[:3])
        T = make_T(dR @ R, dR @ t + step[3:])
        if np.linalg.norm(step) < tol:
            break
    if not np.all(np.isfinite(T)):
        raise DegenerateScanError(scan, "corner pose did not converge")
    return np.linalg.inv(T)

