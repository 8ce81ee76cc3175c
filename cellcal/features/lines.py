"""Lines in the scan plane: the total-least-squares fit both passes of cellcal.features share.

Points and lines are in the lidar frame's scan plane (z = 0), mm; a line's direction points
the way the beam index increases.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Line2D", "cross", "fit_line_tls", "tls"]


@dataclass(frozen=True, eq=False)
class Line2D:
    """A line in the scan plane (lidar frame, mm).

    point_mm:  (2,) a point on the line: the centroid of its inliers, lidar frame, mm.
    direction: (2,) unit direction, pointing the way the beam index increases.
    n_points:  number of inliers the line was fitted to.
    rms_mm:    RMS orthogonal residual of those inliers, mm.
    """

    point_mm: np.ndarray
    direction: np.ndarray
    n_points: int
    rms_mm: float

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit normal facing the lidar (pointing from the line towards the frame origin).

        For a line through the origin it is the direction turned by +90 deg.
        """
        d = self.direction
        n = np.array([-d[1], d[0]])
        return -n if n @ self.point_mm > 0 else n

    def distance_mm(self, xy: np.ndarray) -> np.ndarray:
        """(m,) signed orthogonal distances (mm) of points ``xy`` (m, 2), lidar frame, mm.

        Positive on the lidar's side of the line, negative behind it.
        """
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return (xy - self.point_mm) @ self.normal

    def intersect(self, other: Line2D) -> np.ndarray:
        """(2,) intersection point with ``other``, lidar frame, mm. ValueError if parallel."""
        c = cross(self.direction, other.direction)
        if abs(c) < 1e-12:
            raise ValueError("lines are parallel: no intersection")
        t = cross(other.point_mm - self.point_mm, other.direction) / c
        return self.point_mm + t * self.direction

    def angle_to_deg(self, other: Line2D) -> float:
        """Acute angle between this line and ``other``, degrees (0..90)."""
        d, e = self.direction, other.direction
        return float(np.degrees(np.arctan2(abs(cross(d, e)), abs(d @ e))))


def cross(a: np.ndarray, b: np.ndarray):
    """z component of the 2D cross product; works on (2,) or stacked (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def tls(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (2,) and unit direction (2,), oriented first -> last point, of points xy (m, 2)."""
    c = xy.sum(axis=0) / xy.shape[0]
    q = xy - c
    sxx, sxy, syy = float(q[:, 0] @ q[:, 0]), float(q[:, 0] @ q[:, 1]), float(q[:, 1] @ q[:, 1])
    # Major axis of the 2x2 scatter matrix in closed form: cheaper than eigh and exact to rounding.
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    d = np.array([math.cos(theta), math.sin(theta)])
    if d @ (xy[-1] - xy[0]) < 0:
        d = -d
    return c, d


def fit_line_tls(xy: np.ndarray) -> Line2D:
    """Total-least-squares (orthogonal regression) line through points ``xy`` (m, 2), mm.

    The points are taken in beam order: the direction points from the first towards the last.
    Raises ValueError for fewer than two finite points or points that all coincide.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (m, 2), got {xy.shape}")
    if xy.shape[0] < 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"a line needs at least 2 finite points, got {xy.shape[0]}")
    if np.ptp(xy, axis=0).max() == 0:
        raise ValueError(f"all {xy.shape[0]} points coincide: no line direction")
    c, d = tls(xy)
    res = cross(d, xy - c)
    return Line2D(c, d, int(xy.shape[0]), float(np.sqrt(np.mean(res**2))))
