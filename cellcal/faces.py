"""Which fixture face a point lies on, from the current estimate of the faces' planes.

A moving scan rarely cuts all three faces of the corner (docs/method.md: the estimator needs
points, not corners), so points are labelled one by one by their distance to the estimated
planes instead of by the scan's line segments (cellcal.features). A point is given the face
whose plane it is near; a point near none, or near two (along an edge of the corner, where the
estimate cannot tell the faces apart), or outside the fixture's extent gets -1 and is not used.

Given the beams' directions, distances are measured along the beam (the range error that would
put the point on the plane, cellcal.joint's residual), and whether a beam is near an edge is
decided by where it meets the two planes, which the range noise does not move: a point's own
noise then never decides whether it is used, so the points kept carry no selected noise (a
rule on the noisy distances keeps, next to every edge, mostly the points whose noise moved them
away from it, and biases the planes by a fraction of the noise).
"""

from __future__ import annotations

import numpy as np

from .errors import CalibrationError

__all__ = ["NO_FACE", "assign_faces", "face_tolerance_mm", "fixture_extent", "plane_distances"]

#: The label of a point on no face.
NO_FACE = -1
#: Face assignment after a fit: points within this many robust sd of the fit's residuals (and
#: at least MIN_TOL_MM) of a plane, along the beam, are on it.
TOL_SIGMAS = 5.0
MIN_TOL_MM = 1.0
# The fixture's extent: the farthest face point of a fit from the vertex, times this, plus EXTENT_MM.
EXTENT_FACTOR = 1.1
EXTENT_MM = 20.0


def face_tolerance_mm(robust_sd_mm: float) -> float:
    """The assignment tolerance (mm) after a fit whose range residuals have this robust sd (mm,
    cellcal.joint.robust_tail's, which outliers do not inflate): TOL_SIGMAS of it, at least
    MIN_TOL_MM."""
    return max(TOL_SIGMAS * float(robust_sd_mm), MIN_TOL_MM)


def fixture_extent(points_base_mm, planes) -> tuple[np.ndarray, float]:
    """(vertex (3,), radius mm): the planes' (3, 4) common point and the radius about it within
    which points may be the fixture's, from the (K, 3) base-frame points (mm) of a fit's faces:
    EXTENT_FACTOR times the farthest of them, plus EXTENT_MM (assign_faces' center_mm, radius_mm)."""
    pl = _planes(planes)
    try:
        vertex = np.linalg.solve(pl[:, :3], pl[:, 3])
    except np.linalg.LinAlgError:
        raise CalibrationError("fixture_extent: the three planes do not meet in one point (two are parallel)") from None
    reach = float(np.linalg.norm(np.asarray(points_base_mm, dtype=float) - vertex, axis=1).max())
    return vertex, EXTENT_FACTOR * reach + EXTENT_MM


def _planes(planes) -> np.ndarray:
    p = np.asarray(planes, dtype=float)
    if p.shape != (3, 4) or not np.all(np.isfinite(p)):
        raise CalibrationError(f"assign_faces: planes must be (3, 4) finite rows (n_x, n_y, n_z, d), got shape {p.shape}")
    norm = np.linalg.norm(p[:, :3], axis=1)
    if np.any(norm < 1e-12):
        raise CalibrationError(f"assign_faces: plane {int(np.argmin(norm))} has a zero normal")
    return p / norm[:, None]


def plane_distances(points_base_mm, planes) -> np.ndarray:
    """(K, 3) signed distances n_j . p - d_j (mm) of (K, 3) base-frame points to the three planes
    (3, 4) rows (n, d), base frame, mm (a non-unit normal is taken as that plane)."""
    P = np.asarray(points_base_mm, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationError(f"assign_faces: points must be (K, 3), got shape {P.shape}")
    pl = _planes(planes)
    return P @ pl[:, :3].T - pl[:, 3]


def assign_faces(
    points_base_mm,
    planes,
    max_distance_mm: float,
    *,
    center_mm=None,
    radius_mm: float | None = None,
    rays=None,
) -> np.ndarray:
    """(K,) int face index 0..2 of each (K, 3) base-frame point (mm), or NO_FACE (-1).

    planes: (3, 4) rows (n_x, n_y, n_z, d) of the faces, base frame, n . p = d (mm).
    A point gets face j when |n_j . p - d_j| <= max_distance_mm (mm) for j only; NO_FACE when
    no plane is that near, when two or three are (an edge of the corner: its face is not known
    at that tolerance), or, given center_mm (3,) and radius_mm, when the point is farther than
    radius_mm from center_mm (the planes run on beyond the fixture's plates; what lies on their
    extension is background). Non-finite points get NO_FACE.

    rays: (K, 3) beam directions (base frame), optional: then the distance to plane j is taken
    along the beam, r_j = (n_j . p - d_j) / (n_j . u) (mm), and a point is at an edge of faces
    j and k when |r_j - r_k| <= 2 max_distance_mm (where its beam meets the two planes, free of
    its range noise); a point is given face j when |r_j| <= max_distance_mm and it is at no
    edge of j.
    """
    tol = float(max_distance_mm)
    if not (np.isfinite(tol) and tol > 0):
        raise CalibrationError(f"assign_faces: max_distance_mm {max_distance_mm!r} must be a finite number > 0")
    dist = plane_distances(points_base_mm, planes)
    if rays is None:
        near = np.abs(dist) <= tol  # NaN compares False
        face = np.where(near.sum(axis=1) == 1, np.argmax(near, axis=1), NO_FACE)
    else:
        u = np.asarray(rays, dtype=float)
        if u.shape != dist.shape:
            raise CalibrationError(f"assign_faces: rays must be (K, 3) like the points, got shape {u.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            along = dist / (u @ _planes(planes)[:, :3].T)  # (K, 3), NaN/inf for a beam along a plane
        j = np.argmin(np.where(np.isfinite(along), np.abs(along), np.inf), axis=1)
        rj = np.take_along_axis(along, j[:, None], axis=1)[:, 0]
        apart = np.abs(along - rj[:, None])
        apart[np.arange(j.size), j] = np.inf
        edge = np.any(~(apart > 2.0 * tol), axis=1)
        face = np.where((np.abs(rj) <= tol) & ~edge, j, NO_FACE)
    if center_mm is not None or radius_mm is not None:
        if center_mm is None or radius_mm is None:
            raise CalibrationError("assign_faces: center_mm and radius_mm go together")
        c = np.asarray(center_mm, dtype=float).reshape(-1)
        rad = float(radius_mm)
        if c.shape != (3,) or not np.all(np.isfinite(c)) or not (np.isfinite(rad) and rad > 0):
            raise CalibrationError(f"assign_faces: center_mm must be 3 finite numbers and radius_mm > 0, got "
                                   f"{c.tolist()} and {radius_mm!r}")
        P = np.asarray(points_base_mm, dtype=float)
        far = np.einsum("ki,ki->k", P - c, P - c) > rad * rad
        face[far] = NO_FACE
    return face.astype(np.int64)
