"""Partial scans of a stop-and-scan campaign: face points of scans that show no corner.

A scan that cuts only two faces of the fixture, or whose lines are nearly parallel, gives no
corner pose (cellcal.corner), so the corner extraction rejects it; its points still lie on the
faces. Once the full scans' joint solve has put T_tool_lidar and the planes near the truth,
such a scan's returns are mapped to the base frame with its flange pose and that estimate,
labelled by the plane they lie near (cellcal.faces.assign_faces: along the beam, nothing near
an edge or beyond the fixture's extent), and the joint solve is redone with them added
(docs/method.md: the estimator needs points, not corners). So a partial scan never pulls the
start, and a scan's own noise never decides whether its points are used.

A partial scan has no corner pose, so the consistency check (every scan sees the fixture at one
place) cannot judge its flange pose; here each of its (scan, face) groups must lie on its plane
instead: the straight line fitted to the group's range residuals along the group may stand off
the plane at either end by at most MAX_DEVIATION_SD of that fitted value's sd plus
DEVIATION_FLOOR_MM, or the whole scan is refused. A pose error moves a scan's points off the
planes by about the error (a few mm and up); a right pose leaves the line on its plane within
its noise and the estimate's error.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .faces import NO_FACE, assign_faces, face_tolerance_mm, fixture_extent
from .features import FeatureParams
from .joint import JointResult, robust_tail, solve_joint
from .observations import PlaneObservations

__all__ = ["DEVIATION_FLOOR_MM", "INCONSISTENT", "MAX_DEVIATION_SD", "MIN_GROUP_POINTS", "PARTIAL_PASSES", "Partial",
           "add_partial_scans", "is_partial_candidate"]

#: A group's fitted residual line may stand off its plane at its ends by this many sd of the
#: fitted value (a right pose exceeds it with probability ~6e-7 per end) ...
MAX_DEVIATION_SD = 5.0
#: ... plus this (mm): about 3x what the full scans' estimate error puts on a point 1-2 m away
#: (0.005 deg and 0.1 mm at 50 poses give ~0.2 mm).
DEVIATION_FLOOR_MM = 0.5
#: Passes of assignment and joint solve at most; a pass after the first runs only when some
#: point changed face. On 16 simulated campaigns (15 full + 30 two-face scans) the second pass
#: changed the face of 0-9 of ~10,000 points and moved the estimate by up to 0.08 sd; a third
#: changed nothing in 15 of them (0.014 sd in the other).
PARTIAL_PASSES = 2
#: Fewest points of one face in one scan that enter (fewer cannot be tested as a line).
MIN_GROUP_POINTS = FeatureParams().min_points_per_face
#: How the reason of a scan begins whose corner pose disagrees with the other scans' (the
#: consistency check of cellcal.calibrate.extract): its flange pose is suspect.
INCONSISTENT = "corner pose disagrees"


def is_partial_candidate(scan, reason: str) -> bool:
    """True if a scan rejected as a corner reading for ``reason`` may still give face points:
    it was refused for what it shows (two faces, nearly parallel lines, too few lines...), not
    because its corner pose disagrees with the other scans' (INCONSISTENT), and it has at least
    MIN_GROUP_POINTS returns (fewer can form no group). scan: cellcal.scan.Scan. The one test of
    the stop-and-scan solve (cellcal.calibrate) and of the service's runner (api/runner.py),
    which keeps such a scan as a sample with its pose."""
    return not reason.startswith(INCONSISTENT) and int(np.count_nonzero(scan.valid())) >= MIN_GROUP_POINTS


@dataclass(frozen=True, eq=False)
class Partial:
    """What the partial scans added.

    obs:            the full scans' observations with the partial scans' face points appended
                    (partial scans numbered after the full ones, in sample order of those used).
    sample_index:   sample indices of the partial scans whose points entered.
    points:         (len(sample_index),) points each contributed.
    refused:        sample indices of candidates whose points stand off the planes (a pose error).
    """

    obs: PlaneObservations
    sample_index: tuple[int, ...]
    points: tuple[int, ...]
    refused: tuple[int, ...]

    @property
    def n_points(self) -> int:
        return int(sum(self.points))


@dataclass(frozen=True, eq=False)
class _Candidates:
    """The candidate scans' returns: sample_index (M,), T_base_tool (M, 4, 4) mm; per point
    k (P,) its scan (0..M-1, ascending), xy (P, 2) mm and ray (P, 2) unit, lidar frame."""

    sample_index: np.ndarray
    T_base_tool: np.ndarray
    k: np.ndarray
    xy: np.ndarray
    ray: np.ndarray


def _candidates(samples) -> _Candidates:
    keep, xy, ray = [], [], []
    for s in samples:
        v = s.scan.valid()
        if v.any():
            keep.append(s)
            xy.append(s.scan.points_xy()[v])
            ray.append(s.scan.directions()[v])
    if not keep:
        return _Candidates(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)), np.zeros(0, dtype=np.int64),
                           np.zeros((0, 2)), np.zeros((0, 2)))
    return _Candidates(
        np.array([s.index for s in keep], dtype=np.int64),
        np.array([s.T_base_tool for s in keep]),
        np.repeat(np.arange(len(keep)), [p.shape[0] for p in xy]),
        np.concatenate(xy),
        np.concatenate(ray),
    )


def _face_points(c: _Candidates, T_tool_lidar, planes, tol_mm: float, vertex, radius_mm: float,
                sigma_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """((P,) face of each candidate point, (M,) bool: scan refused).

    A point gets NO_FACE when it is near no face, near an edge or beyond the extent (vertex (3,),
    radius_mm; cellcal.faces.assign_faces along its beam, tolerance tol_mm), or when its (scan,
    face) group has fewer than MIN_GROUP_POINTS; every point of a refused scan (a group standing
    off its plane, see the module docstring; sigma_mm the fit's range noise, mm) gets NO_FACE.
    T_tool_lidar: (4, 4) mm; planes: (3, 4) rows (n, d), base frame, mm.
    """
    T = c.T_base_tool @ T_tool_lidar
    Tk = T[c.k]
    P = np.einsum("pij,pj->pi", Tk[:, :3, :2], c.xy) + Tk[:, :3, 3]
    U = np.einsum("pij,pj->pi", Tk[:, :3, :2], c.ray)
    face = assign_faces(P, planes, tol_mm, center_mm=vertex, radius_mm=radius_mm, rays=U)
    refused = np.zeros(c.sample_index.size, dtype=bool)
    on = np.flatnonzero(face != NO_FACE)
    if on.size == 0:
        return face, refused
    gid = 3 * c.k[on] + face[on]
    order = np.argsort(gid, kind="stable")
    on, gid = on[order], gid[order]
    size = np.diff(np.r_[np.flatnonzero(np.r_[True, gid[1:] != gid[:-1]]), gid.size])
    small = np.repeat(size < MIN_GROUP_POINTS, size)
    face[on[small]] = NO_FACE
    on, gid = on[~small], gid[~small]
    if on.size == 0:
        return face, refused
    starts = np.flatnonzero(np.r_[True, gid[1:] != gid[:-1]])
    size = np.diff(np.r_[starts, gid.size])
    n = size.astype(float)

    def sums(v):
        return np.add.reduceat(v, starts)

    pl = planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    f = face[on]
    r = (np.einsum("pi,pi->p", P[on], pl[f, :3]) - pl[f, 3]) / np.abs(np.einsum("pi,pi->p", U[on], pl[f, :3]))
    # Each group's line: the principal direction of its lidar-frame points.
    x, y = c.xy[on, 0], c.xy[on, 1]
    mx, my = sums(x) / n, sums(y) / n
    dx, dy = x - np.repeat(mx, size), y - np.repeat(my, size)
    theta = 0.5 * np.arctan2(2.0 * sums(dx * dy), sums(dx * dx) - sums(dy * dy))
    t = dx * np.repeat(np.cos(theta), size) + dy * np.repeat(np.sin(theta), size)  # along the line, mm
    stt = sums(t * t)
    a, b = sums(r) / n, sums(t * r) / stt
    dev_ok = np.ones(n.size, dtype=bool)
    for end in (np.minimum.reduceat(t, starts), np.maximum.reduceat(t, starts)):
        sd = sigma_mm * np.sqrt(1.0 / n + end**2 / stt)
        dev_ok &= np.abs(a + b * end) <= MAX_DEVIATION_SD * sd + DEVIATION_FLOOR_MM
    refused[np.unique(gid[starts[~dev_ok]] // 3)] = True
    face[refused[c.k]] = NO_FACE
    return face, refused


def add_partial_scans(
    obs: PlaneObservations, samples, fit: JointResult, *, loss: str, iterations: int,
) -> tuple[JointResult, Partial]:
    """The joint solve redone with the face points of the candidate partial scans added.

    obs: the full scans' observations and fit their joint solve (loss, iterations as it was
    solved with). samples: the candidate Samples (rejected as corner readings for lack of a
    corner, not for their pose). Returns (the new JointResult, its history and iteration count
    running on from fit's; Partial). With no candidate point entering, fit and obs come back
    unchanged.
    """
    c = _candidates(samples)
    if c.sample_index.size == 0:
        return fit, Partial(obs, (), (), ())
    extent = fixture_extent(obs.points_base(fit.T_tool_lidar), fit.planes)
    out, prev, part = fit, None, Partial(obs, (), (), ())
    for _ in range(PARTIAL_PASSES):
        tol = face_tolerance_mm(robust_tail(out.residuals_mm)[1])
        face, refused = _face_points(c, out.T_tool_lidar, out.planes, tol, *extent, out.sigma_hat_mm)
        if prev is not None and np.array_equal(face, prev):
            break
        prev = face
        part = _observations(obs, c, face, refused)
        if not part.sample_index:
            return fit, replace(part, obs=obs)
        j = solve_joint(part.obs, out.T_tool_lidar, out.planes, loss=loss, iterations=iterations)
        out = replace(j, iterations=out.iterations + j.iterations, history=out.history + j.history[1:])
    return out, part


def _observations(obs: PlaneObservations, c: _Candidates, face: np.ndarray, refused: np.ndarray) -> Partial:
    on = np.flatnonzero(face != NO_FACE)
    counts = np.bincount(c.k[on], minlength=c.sample_index.size)
    used = np.flatnonzero(counts)
    renumber = np.full(c.sample_index.size, -1, dtype=np.int64)
    renumber[used] = obs.n_scans + np.arange(used.size)
    all_obs = PlaneObservations(
        np.concatenate([obs.T_base_tool, c.T_base_tool[used]]),
        np.concatenate([obs.scan, renumber[c.k[on]]]),
        np.concatenate([obs.face, face[on]]),
        np.concatenate([obs.xy_mm, c.xy[on]]),
        np.concatenate([obs.ray_xy, c.ray[on]]),
    )
    return Partial(all_obs, tuple(int(i) for i in c.sample_index[used]), tuple(int(n) for n in counts[used]),
                   tuple(int(i) for i in c.sample_index[refused]))
