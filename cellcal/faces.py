"""Which fixture face a point lies on, from the current estimate of the faces' planes.

A moving scan rarely cuts all three faces of the corner (docs/method.md: the estimator needs
points, not corners), so points are labelled one by one by their distance to the estimated
planes instead of by the scan's line segments (cellcal.features). A point is given the face
whose plane it is near; a point near none, or near two (along an edge of the corner, where the
estimate cannot tell the faces apart), or outside the fixture's extent gets -1 and is not used.
"""

from __future__ import annotations

import numpy as np

from .errors import CalibrationError

__all__ = ["NO_FACE", "assign_faces", "plane_distances"]

#: The label of a point on no face.
NO_FACE = -1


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
) -> np.ndarray:
    """(K,) int face index 0..2 of each (K, 3) base-frame point (mm), or NO_FACE (-1).

    planes: (3, 4) rows (n_x, n_y, n_z, d) of the faces, base frame, n . p = d (mm).
    A point gets face j when |n_j . p - d_j| <= max_distance_mm (mm) for j only; NO_FACE when
    no plane is that near, when two or three are (an edge of the corner: its face is not known
    at that tolerance), or, given center_mm (3,) and radius_mm, when the point is farther than
    radius_mm from center_mm (the planes run on beyond the fixture's plates; what lies on their
    extension is background). Non-finite points get NO_FACE.
    """
    tol = float(max_distance_mm)
    if not (np.isfinite(tol) and tol > 0):
        raise CalibrationError(f"assign_faces: max_distance_mm {max_distance_mm!r} must be a finite number > 0")
    near = np.abs(plane_distances(points_base_mm, planes)) <= tol  # NaN compares False
    face = np.where(near.sum(axis=1) == 1, np.argmax(near, axis=1), NO_FACE)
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
