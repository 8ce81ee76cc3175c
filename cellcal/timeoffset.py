"""The scan-to-pose clock offset of a sweep, told from the sweep itself (docs/protocols/moving-scans.md, "Time").

A beam measured at scan time t lies at t + offset_s on the pose clock (cellcal/cloud.py). A
wrong offset moves every point of a pass by (the point's velocity) x (the error): a pass forward
and one back over the same surface move apart, by twice that, and wherever a surface faces the
motion the two passes no longer lie on one surface. The estimate is the offset that puts the
points seen while moving in one direction back onto the surfaces seen while moving in the
others:

- Directions: each scan's flange velocity from the pose track (central difference over
  ``_VELOCITY_H_S``); scans slower than ``_MOVING_FRACTION`` of the sweep's top speed carry
  next to no offset (standing still: none) and are left out. Scans are grouped into directions
  whose velocity directions lie within ``_DIRECTION_DEG`` of each other.
- Thinning: every m-th moving scan, m such that they lie about ``_SPACING_MM`` apart.
- Informative points: on each direction's own cloud (which a wrong offset moves rigidly, so its
  shape does not depend on the offset), a local plane by PCA of a window of the sweep's image
  (scans x beams): the beams within ``_WINDOW_BEAMS`` in the scans of the same run whose flange
  lies within ``_WINDOW_MM`` along the motion, however many scans are missing. (Nearest
  neighbours in space are one beam's line along the motion, the scans a fraction of a millimetre
  apart and the beams millimetres; cut short by missing scans, that line's PCA normal is set by
  the range noise and turns level surfaces into false queries.) The planes are fitted at a scan
  every ``_CLASSIFY_EVERY`` spacings and taken over by the same beam of the scans between. A
  point is a query when its surface faces the motion (|n . v| >= ``_FACING`` of the speed) and
  is planar there; a point is a reference for the other directions when its surface faces
  their motion at all. A level surface swept along itself tells nothing (docs/DESIGN.md's
  known finding on the nozzle's bottom face) and is skipped. Only scans holding such points are
  rebuilt, with the other beams blanked, and at most ``_MAX_QUERIES`` queries are kept (every
  m-th): a 10 s sweep is estimated in a few seconds.
- Residual: for an offset, the kept beams are mapped with cellcal.cloud.build_cloud (the one
  pose interpolation of the project); a query's residual is its height, along its own normal,
  above the surface of its ``_K`` nearest reference points of the OTHER directions: the
  intercept of their heights fitted linear in the two tangent coordinates and quadratic along
  the motion (a centroid of neighbours to one side of a gap sits off a curved surface). A query
  without reference points on both sides of it along the motion, within ``_BRACKET_MM``, has
  no residual: where scans are missing (a loaded recorder drops them in bursts) it is not
  guessed across the gap.
- Search: a grid over +-search_s whose step moves the passes apart by about a quarter of c, on
  the bounded loss r^2 / (r^2 + c^2) over at most ``_GRID_QUERIES`` queries (a query without a residual costs 1, as an outlier,
  whatever the offset; c is 3x the robust spread of the residuals); from its best point
  Gauss-Newton with Cauchy weights, the neighbours held fixed within a step and the residuals'
  derivative by a finite difference of ``_DIFF_S``. Unresolved, saying why: fewer than
  ``_MIN_MATCHED`` queries with a residual at the grid's best point (too few overlapping
  surface points between the directions), or a second basin of the grid's cost within
  ``_BASIN_MARGIN`` of the best (two offsets fit about equally well; the jackknife sees one
  basin only and would give a small sd to a wrong one).
- sd: a delete-a-group jackknife. Queries are binned in ``_CELL_MM`` cubes (large: the errors
  of a sweep thinned in bursts are correlated over tens of millimetres) and the cubes dealt to
  ``_GROUPS`` groups; the last Gauss-Newton step's sums are sums over groups, so the step
  without group g, and so the estimate without it, follows from them. The spread of those
  estimates, with a floor of ``_SD_FLOOR_S`` added in quadrature for the small bias seen on
  simulated sweeps, is the sd (checked against the truth over seeded simulated sweeps in
  tests/cellcal/test_timeoffset.py and benchmarks/bench_time_offset.py).

A sweep that moves in one direction only, or sees no surface facing its motion, cannot tell the
offset: the estimate is then "auto-unresolved", uses the fallback, and its message says why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from cellcal.cloud import build_cloud
from cellcal.errors import CalibrationError
from cellcal.geometry import is_rigid
from cellcal.scan import Scan
from cellcal.sweep import Sweep, SweepScan
from cellcal.trajectory import track_of

__all__ = ["OffsetEstimate", "estimate_time_offset"]

# Half the time step of the velocity's central difference, s.
_VELOCITY_H_S = 0.005
# A scan moving slower than this fraction of the sweep's top speed is left out.
_MOVING_FRACTION = 0.2
# Velocities within this angle are one direction of motion, deg.
_DIRECTION_DEG = 5.0
# Scans are thinned to about this spacing along the motion before anything else, mm: a sweep's
# 0.1-0.4 mm between scans is far denser than a local plane needs.
_SPACING_MM = 0.4
# Neighbours of a query among the other directions' points.
_K = 10
# The local planes that classify the points are fitted on a scan every this many spacings along the motion.
_CLASSIFY_EVERY = 4
# Their window: the beams within this many of a point's own, in the scans within this of its
# own along the motion (mm), and the points it needs.
_WINDOW_BEAMS = 2
_WINDOW_MM = 10.0
_MIN_WINDOW = 12
# Fitted scans whose windows' planes are solved together (bounds the memory of their moments).
_PLANE_BATCH = 32
# Neighbours farther than this are not of the same surface patch, mm.
_RADIUS_MM = 20.0
# A query's neighbours of the other passes lie on both sides of it along the motion, the nearest
# on each side within this, mm.
_BRACKET_MM = 2.0
# Ridge on the slopes of the neighbours' height fit, mm^2 (per neighbour): neighbours on one line
# leave the slope across it to the ridge (0), not to the noise.
_RIDGE_MM2 = 0.05
# Ridge on the curvature term (height ~ s^2 along the motion), per neighbour, unitless (s in mm).
_CURVE_RIDGE = 1.0
# A query's surface normal has at least this component along its motion's direction...
_FACING = 0.3
# ...and a reference point's normal at least this along the queries' motion.
_REF_FACING = 0.1
# A local plane is a plane when its smallest scatter eigenvalue is below this fraction of the middle one.
_PLANAR = 0.1
# Queries kept at most (every m-th of the informative points).
_MAX_QUERIES = 40_000
# Jackknife: groups, and the side of the cubes dealt to them, mm.
_GROUPS = 20
_CELL_MM = 80.0
# Queries of the grid (every m-th), at most: the grid finds the basin, Gauss-Newton uses them all.
_GRID_QUERIES = 5_000
# Most grid points of the first stage.
_MAX_GRID = 41
# The smallest loss scale c, mm.
_MIN_C_MM = 0.3
# Added (in quadrature) to the jackknife's sd, s: over seeded simulated sweeps (nozzle and corner,
# 250 mm/s, benchmarks/bench_time_offset.py) the estimate sits 0.02-0.05 ms low on average, a bias
# the jackknife cannot see (alone it covered 35 % of the nozzle's errors at 2 sd).
_SD_FLOOR_S = 50e-6
# A second basin of the grid's cost within this fraction of the cost's range above the least
# leaves the offset unresolved.
_BASIN_MARGIN = 0.25
# Points a resolved estimate needs, and of them with the other directions' points around them.
_MIN_QUERIES = 200
_MIN_MATCHED = 100
# Gauss-Newton: most rounds, the step of the offset's finite difference, and the step that ends it, s.
_GN_ROUNDS = 8
_DIFF_S = 0.5e-3
_TOL_S = 1e-6


@dataclass(frozen=True)
class OffsetEstimate:
    """The scan-to-pose clock offset of a sweep.

    offset_s:   the offset, s: a beam measured at scan time t is at t + offset_s on the pose clock.
    sd_s:       its standard deviation, s (None when not estimated from the data).
    source:     "auto" (estimated), "given" (taken as given), "auto-unresolved" (asked to
                estimate, but the sweep cannot tell it: offset_s is the fallback).
    directions: directions of motion seen (0 for a given offset).
    points:     query points the estimate used.
    message:    one line: what was done, or why the offset cannot be told.
    """

    offset_s: float
    sd_s: float | None
    source: str
    directions: int = 0
    points: int = 0
    message: str = ""

    def to_json(self) -> dict:
        """{"time_offset_ms", "time_offset_sd_ms", "time_offset_source", "time_offset_note"}."""
        return {
            # Rounded to the nanosecond: a given 3.3 ms prints as 3.3, not 3.3000000000000003.
            "time_offset_ms": round(self.offset_s * 1e3, 6),
            "time_offset_sd_ms": None if self.sd_s is None else round(self.sd_s * 1e3, 6),
            "time_offset_source": self.source,
            "time_offset_note": self.message,
        }

    @classmethod
    def given(cls, offset_s: float) -> OffsetEstimate:
        """An offset taken as given (no estimate)."""
        offset_s = float(offset_s)
        if not math.isfinite(offset_s):
            raise CalibrationError(f"time offset {offset_s!r} s is not finite")
        return cls(offset_s, None, "given", 0, 0, f"time offset {offset_s * 1e3:g} ms as given")


def estimate_time_offset(sweep: Sweep, T_tool_lidar, *, track=None, max_gap_s: float | None = None,
                         search_s: float = 0.05, fallback_s: float = 0.0) -> OffsetEstimate:
    """Estimate the clock offset of ``sweep`` (module docstring) with the calibration
    ``T_tool_lidar`` ((4, 4), mm), searching offsets in [-search_s, search_s] (s).

    track: the flange's poses (an object with .at(times_s) -> TrackPoses and .span_s, as
    cellcal.cloud.build_cloud takes); None takes cellcal.trajectory.track_of(sweep, max_gap_s).
    A sweep that cannot tell the offset gives source "auto-unresolved" with offset fallback_s.
    Raises CalibrationError naming what is wrong for a calibration that is not rigid, a sweep
    without scans or poses, or a search range or fallback that is not a finite time.
    """
    X = np.asarray(T_tool_lidar, dtype=float)
    if X.shape != (4, 4) or not is_rigid(X):
        raise CalibrationError(f"estimate_time_offset: T_tool_lidar is not a finite (4, 4) rigid transform: "
                               f"{X.tolist()}")
    if not (isinstance(search_s, int | float) and math.isfinite(search_s) and search_s > 0):
        raise CalibrationError(f"estimate_time_offset: search_s {search_s!r} is not a time > 0 s")
    if not (isinstance(fallback_s, int | float) and math.isfinite(fallback_s)):
        raise CalibrationError(f"estimate_time_offset: fallback_s {fallback_s!r} is not a finite time, s")
    where = f"sweep {sweep.path}" if getattr(sweep, "path", None) else "the sweep"
    if not sweep.scans:
        raise CalibrationError(f"estimate_time_offset: {where} holds no scans")
    if track is None:
        track = track_of(sweep, max_gap_s)
    fallback_s = float(fallback_s)

    def unresolved(why: str, directions: int = 0, points: int = 0) -> OffsetEstimate:
        return OffsetEstimate(fallback_s, None, "auto-unresolved", directions, points,
                              f"{why}: the offset cannot be told from it; using {fallback_s * 1e3:g} ms")

    motion = _directions(sweep, track, search_s)
    if motion.n_directions == 0:
        return unresolved(f"{where} does not move")
    if motion.n_directions < 2:
        return unresolved(f"{where} moves in one direction only", 1)
    problem = _Problem.build(sweep, X, track, motion, fallback_s)
    if problem is None or problem.n_queries < _MIN_QUERIES:
        n = 0 if problem is None else problem.n_queries
        return unresolved(f"{where} shows {n} points on surfaces facing its motion (fewer than {_MIN_QUERIES})",
                          motion.n_directions, n)
    return problem.solve(search_s, fallback_s, where)


# ----------------------------------------------------------------------------- directions


@dataclass(frozen=True)
class _Motion:
    """Scans of a sweep by direction of motion.

    direction: (N,) int, the direction of each scan (-1: standing, slow, or off the track).
    units:     (D, 3) unit velocity direction of each direction, base frame.
    speed:     (N,) flange speed at each scan, mm/s (0 off the track).
    """

    direction: np.ndarray
    units: np.ndarray
    speed: np.ndarray

    @property
    def n_directions(self) -> int:
        return int(self.units.shape[0])


def _directions(sweep: Sweep, track, search_s: float) -> _Motion:
    """Each scan's direction of motion from the flange velocity at its middle beam. A scan whose
    beams leave the track at an offset of +-search_s is left out, so that every offset searched
    maps the same scans."""
    n = len(sweep.scans)
    t0 = sweep.scan_stamps_s()
    t1 = np.array([s.scan_stamp_s + (s.scan.n_beams - 1) * s.beam_dt_s for s in sweep.scans])
    mid = 0.5 * (t0 + t1)
    h = _VELOCITY_H_S
    at = track.at(np.concatenate([mid - h, mid + h]))
    vel = (at.T_base_tool[n:, :3, 3] - at.T_base_tool[:n, :3, 3]) / (2.0 * h)  # (N, 3) mm/s
    ok = at.ok[:n] & at.ok[n:]
    for shift in (-search_s, search_s):
        ends = track.at(np.concatenate([t0 + shift, t1 + shift]))
        ok &= ends.ok[:n] & ends.ok[n:]
    speed = np.where(ok, np.linalg.norm(np.where(ok[:, None], vel, 0.0), axis=1), 0.0)
    direction = np.full(n, -1, dtype=np.int64)
    top = float(np.quantile(speed[ok], 0.95)) if ok.any() else 0.0
    moving = ok & (speed > _MOVING_FRACTION * top) & (speed > 0)
    units: list[np.ndarray] = []
    cos_max = math.cos(math.radians(_DIRECTION_DEG))
    sums: list[np.ndarray] = []
    for i in np.flatnonzero(moving):
        u = vel[i] / speed[i]
        for d, c in enumerate(units):
            if float(u @ c) >= cos_max:
                direction[i] = d
                sums[d] += u
                break
        else:
            direction[i] = len(units)
            units.append(u)
            sums.append(u.copy())
    mean = np.array([s / np.linalg.norm(s) for s in sums]).reshape(-1, 3)
    return _Motion(direction, mean, speed)


# ----------------------------------------------------------------------------- local planes


# ----------------------------------------------------------------------------- the problem


@dataclass
class _Problem:
    """The blanked sub-sweep and what its cost is made of (see the module docstring)."""

    sub: Sweep
    X: np.ndarray
    track: object
    keys: np.ndarray  # (P,) sorted scan_index * stride + beam of the beams kept
    direction: np.ndarray  # (P,) direction of each kept beam
    is_query: np.ndarray  # (P,) bool
    ref_for: np.ndarray  # (D, P) bool: reference of direction d's queries
    normal: np.ndarray  # (Q, 3) unit surface normal at each query (of its own direction's points)
    group: np.ndarray  # (Q,) jackknife group of each query
    speed: float  # top speed, mm/s
    units: np.ndarray  # (D, 3) unit direction of motion of each direction, base frame
    n_directions: int
    stride: int

    @property
    def n_queries(self) -> int:
        return int(self.is_query.sum())

    @classmethod
    def build(cls, sweep: Sweep, X: np.ndarray, track, motion: _Motion, offset0: float) -> _Problem | None:
        moving = np.flatnonzero(motion.direction >= 0)
        moving = moving[:: _every(sweep, moving, motion)]
        scans = [sweep.scans[i] for i in moving]
        sdir = motion.direction[moving]
        flags = _classify(sweep, scans, sdir, X, track, motion, offset0)
        if flags is None:
            return None
        q, r, nrm = flags  # (S, n) bool, (D, S, n) bool, (S, n, 3) unit
        n = q.shape[1]
        # Queries are every k-th candidate (scan then beam order), at most _MAX_QUERIES.
        qj, qb = np.nonzero(q)
        if qj.size > _MAX_QUERIES:
            take = np.arange(0, qj.size, -(-qj.size // _MAX_QUERIES))
            q[:] = False
            q[qj[take], qb[take]] = True
        used = q | r.any(axis=0)
        if not q.any():
            return None
        uj, ub = np.nonzero(used)  # scan then beam order
        stride = n + 1
        idx = np.array([s.index for s in scans], dtype=np.int64)
        keys = idx[uj] * stride + ub
        sub = _blanked(scans, idx[uj], ub, sweep)
        qn = nrm[q]  # (Q, 3) in scan then beam order, as the queries among the kept beams
        problem = cls(sub, X, track, keys, sdir[uj], q[uj, ub], r[:, uj, ub], qn, np.zeros(0, dtype=np.int64),
                      float(motion.speed.max()), motion.units, motion.n_directions, stride)
        pts = problem.points(offset0)
        cells = np.floor(np.nan_to_num(pts[problem.is_query]) / _CELL_MM).astype(np.int64)
        # A fixed mix of the cube's indices deals the cubes to the groups.
        h = (cells[:, 0] * 73856093) ^ (cells[:, 1] * 19349663) ^ (cells[:, 2] * 83492791)
        problem.group = np.mod(h, _GROUPS)
        return problem

    def thinned(self, most: int) -> _Problem:
        """The problem with every m-th of its queries, at most ``most`` (the grid's)."""
        m = -(-self.n_queries // most)
        if m <= 1:
            return self
        qi = np.flatnonzero(self.is_query)
        take = np.arange(0, qi.size, m)
        is_query = np.zeros_like(self.is_query)
        is_query[qi[take]] = True
        return replace(self, is_query=is_query, normal=self.normal[take], group=self.group[take])

    def points(self, offset_s: float) -> np.ndarray:
        """(P,) kept beams' base-frame points at ``offset_s``, mm (NaN for a beam not mapped)."""
        cloud = build_cloud(self.sub, self.X, offset_s, track=self.track)
        key = cloud.scan_index * self.stride + cloud.beam_index
        pos = np.searchsorted(key, self.keys)
        pts = np.full((self.keys.size, 3), np.nan)
        found = (pos < key.size) & (key[np.minimum(pos, key.size - 1)] == self.keys)
        pts[found] = cloud.points_mm[pos[found]]
        return pts

    def matches(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each query's _K nearest reference points of the other directions in ``pts`` (P, 3) mm:
        (rows into pts (Q, _K), ok (Q,): all within _RADIUS_MM)."""
        found = np.isfinite(pts[:, 0])
        qi = np.flatnonzero(self.is_query)
        nb = np.zeros((qi.size, _K), dtype=np.int64)
        ok = np.zeros(qi.size, dtype=bool)
        for d in range(self.n_directions):
            ref = np.flatnonzero(self.ref_for[d] & found)
            mine = np.flatnonzero((self.direction[qi] == d) & found[qi])
            if ref.size < _K or mine.size == 0:
                continue
            # A tree per offset, queried once: the unbalanced, uncompacted one builds in half the time.
            tree = cKDTree(pts[ref], balanced_tree=False, compact_nodes=False)
            dist, idx = tree.query(pts[qi[mine]], k=_K, distance_upper_bound=_RADIUS_MM)
            good = np.isfinite(dist).all(axis=1)
            nb[mine[good]] = ref[idx[good]]
            ok[mine[good]] = True
        return nb, ok

    def plane_residuals(self, pts: np.ndarray, nb: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """(Q,) height of each query in ``pts`` above the surface of its neighbours ``nb``, along
        its own normal, mm (NaN where not ok or not surrounded).

        The normal is the query's own (a large patch of its own direction, fixed): the few
        neighbours of the other passes would tilt a plane of their own by the noise. The height
        of the other passes' surface at the query is the intercept of a least-squares fit of
        their heights, linear in the two tangent coordinates (the motion's, and across it) and
        quadratic along the motion (ridged by ``_RIDGE_MM2`` and ``_CURVE_RIDGE``): a
        centroid of neighbours that all lie to one side, across a gap of missing scans, sits off
        a curved surface by (distance)^2 / (2 radius) and that bias changes with the offset. A
        query whose neighbours do not lie on both sides of it along the motion, within
        ``_BRACKET_MM``, is not surrounded and has no residual."""
        q = pts[self.is_query]
        out = np.full(q.shape[0], np.nan)
        rows = np.flatnonzero(ok)
        n = self.normal[rows]
        d = pts[nb[rows]] - q[rows][:, None, :]  # (R, K, 3) mm
        u = self.units[self.direction[self.is_query][rows]]
        t1 = u - np.einsum("ri,ri->r", u, n)[:, None] * n
        t1 /= np.maximum(np.linalg.norm(t1, axis=1), 1e-12)[:, None]
        t2 = np.cross(n, t1)
        h = np.einsum("rki,ri->rk", d, n)
        s = np.einsum("rki,ri->rk", d, t1)
        w = np.einsum("rki,ri->rk", d, t2)
        near = (s.min(axis=1) <= 0.0) & (s.max(axis=1) >= 0.0) & (np.abs(s).min(axis=1) <= _BRACKET_MM)
        near &= (np.where(s <= 0, -s, np.inf).min(axis=1) <= _BRACKET_MM) & (np.where(s >= 0, s, np.inf).min(axis=1)
                                                                            <= _BRACKET_MM)
        A = np.stack([np.ones_like(s), s, w, s * s], axis=2)  # (R, K, 4)
        M = np.einsum("rki,rkj->rij", A, A) + np.diag([0.0, _RIDGE_MM2, _RIDGE_MM2, _CURVE_RIDGE]) * s.shape[1]
        coef = np.linalg.solve(M, np.einsum("rki,rk->ri", A, h)[:, :, None])[:, :, 0]
        out[rows] = np.where(near, -coef[:, 0], np.nan)
        return out

    def residuals(self, offset_s: float) -> np.ndarray:
        """(Q,) distance of each query to the plane of its nearest other-direction points at
        ``offset_s``, mm (NaN: no plane near)."""
        pts = self.points(offset_s)
        return self.plane_residuals(pts, *self.matches(pts))

    def cost(self, offset_s: float, c_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(per-query bounded loss (Q,), residuals (Q,) mm) at ``offset_s``: r^2 / (r^2 + c^2), 1
        where a query has no plane."""
        r = self.residuals(offset_s)
        loss = np.where(np.isfinite(r), r * r / (r * r + c_mm * c_mm), 1.0)
        return loss, r

    def solve(self, search_s: float, fallback_s: float, where: str) -> OffsetEstimate:
        """Grid, then Gauss-Newton, then jackknife (module docstring)."""
        _, r = self.cost(fallback_s, 1.0)
        c = _scale(r)
        step = max(c / (4.0 * self.speed), 2.0 * search_s / (_MAX_GRID - 1))
        grid = np.arange(-search_s, search_s + 0.5 * step, step)
        coarse = self.thinned(_GRID_QUERIES)
        costs = [coarse.cost(float(t), c) for t in grid]
        totals = np.array([loss.sum() for loss, _ in costs])
        best = int(np.argmin(totals))
        matched = int(np.isfinite(costs[best][1]).sum())
        if matched < min(_MIN_MATCHED, coarse.n_queries):
            return OffsetEstimate(fallback_s, None, "auto-unresolved", self.n_directions, matched,
                                  f"{where}: too few overlapping surface points between the directions ({matched} "
                                  f"of the {coarse.n_queries} points facing the motion the grid tried have the other "
                                  f"directions' "
                                  f"points around them, fewer than {_MIN_MATCHED}): the offset cannot be told from "
                                  f"it; using {fallback_s * 1e3:g} ms")
        rival = _rival_basin(totals, best)
        if rival is not None:
            return OffsetEstimate(fallback_s, None, "auto-unresolved", self.n_directions, matched,
                                  f"{where}: its passes fit about as well at {grid[rival] * 1e3:.1f} ms as at "
                                  f"{grid[best] * 1e3:.1f} ms (too few overlapping surface points between the "
                                  f"directions): the offset cannot be told from it; using {fallback_s * 1e3:g} ms")
        x = float(grid[best])
        for _ in range(_GN_ROUNDS):
            pts = self.points(x)
            nb, ok = self.matches(pts)
            r = self.plane_residuals(pts, nb, ok)
            J = (self.plane_residuals(self.points(x + _DIFF_S), nb, ok) - r) / _DIFF_S  # mm/s
            good = np.isfinite(r) & np.isfinite(J)
            r, J, g = r[good], J[good], self.group[good]
            c = _scale(r)
            w = 1.0 / (1.0 + (r / c) ** 2)  # Cauchy weights: a query off every surface of the others counts little
            grad = np.bincount(g, weights=w * J * r, minlength=_GROUPS)
            hess = np.bincount(g, weights=w * J * J, minlength=_GROUPS)
            H = float(hess.sum())
            if not H > 0:
                return OffsetEstimate(fallback_s, None, "auto-unresolved", self.n_directions, self.n_queries,
                                      f"{where}: its points do not move apart with the offset: the offset cannot "
                                      f"be told from it; using {fallback_s * 1e3:g} ms")
            move = float(np.clip(-grad.sum() / H, -step, step))
            x_prev, x = x, x + move
            if abs(move) < _TOL_S:
                break
        loo = x_prev - (grad.sum() - grad) / (H - hess)
        sd_groups = math.sqrt((_GROUPS - 1) / _GROUPS * float(np.sum((loo - loo.mean()) ** 2)))
        sd = math.hypot(sd_groups, _SD_FLOOR_S)
        n = int(good.sum())
        return OffsetEstimate(x, sd, "auto", self.n_directions, n,
                              f"time offset {x * 1e3:.2f} ms (sd {sd * 1e3:.2f} ms) from {n} points on "
                              f"surfaces facing the motion, {self.n_directions} directions of motion")


def _rival_basin(totals: np.ndarray, best: int) -> int | None:
    """The grid index of another local minimum of the grid's ``totals`` whose cost is within
    ``_BASIN_MARGIN`` of the cost's range above the least (at ``best``), or None. Such a rival
    means the passes are matched about as well at two offsets: the data do not tell which (a
    sweep thinned to few overlapping points), and the jackknife, which sees only the basin of
    the least, would give a small sd to a wrong one."""
    span = float(totals.max() - totals[best])
    if not span > 0:
        return None
    for i in range(totals.size):
        if i == best:
            continue
        lower = (i == 0 or totals[i] <= totals[i - 1]) and (i == totals.size - 1 or totals[i] <= totals[i + 1])
        # A rival lies beyond a ridge: the cost rises between it and the least.
        lo, hi = sorted((i, best))
        ridge = float(totals[lo:hi + 1].max())
        if lower and totals[i] - totals[best] < _BASIN_MARGIN * span and ridge > totals[i] + 0.02 * span:
            return i
    return None


def _scale(r: np.ndarray) -> float:
    """The loss scale c, mm: 3x the robust spread (1.4826 MAD) of the residuals r (mm), at least _MIN_C_MM."""
    r = r[np.isfinite(r)]
    if r.size == 0:
        return _MIN_C_MM
    mad = float(np.median(np.abs(r - np.median(r))))
    return max(3.0 * 1.4826 * mad, _MIN_C_MM)


def _every(sweep: Sweep, moving: np.ndarray, motion: _Motion) -> int:
    """m such that every m-th of the ``moving`` scans lie about _SPACING_MM apart at the top speed."""
    if moving.size < 2:
        return 1
    period = float(np.median(np.diff(sweep.scan_stamps_s()[moving])))
    return max(1, int(_SPACING_MM / max(float(motion.speed.max()) * period, 1e-9)))


def _classify(sweep: Sweep, scans: list, sdir: np.ndarray, X: np.ndarray, track, motion: _Motion, offset0: float):
    """Flags of the beams of ``scans`` (directions sdir): (query (S, n), reference for each
    direction (D, S, n), unit normal (S, n, 3)), from each direction's own local planes (module
    docstring); None when the scans do not share one fan size or hold no point.

    The sweep is an image, scans x beams. A local plane is fitted, by PCA, to the points of a
    window of that image: the beams within ``_WINDOW_BEAMS`` of its own in the scans of its run
    (consecutive scans of one direction) whose flange lies within ``_WINDOW_MM`` of its own along
    the motion. The window spans the surface across the fan and along the motion, however many
    scans are missing: nearest neighbours in space would be one beam's line along the motion (the
    scans lie a fraction of a millimetre apart, the beams millimetres), whose PCA normal is
    decided by the range noise. Planes are fitted at a scan every ``_CLASSIFY_EVERY`` spacings
    along the motion; a scan between takes the plane of the same beam of the nearest fitted scan
    of its run."""
    n = scans[0].scan.n_beams if scans else 0
    if n == 0 or any(s.scan.n_beams != n for s in scans):
        return None
    cloud = build_cloud(Sweep(sweep.meta, tuple(scans), sweep.pose_stamps_s, sweep.T_base_tool), X, offset0,
                        track=track)
    if len(cloud) == 0:
        return None
    S, D = len(scans), motion.n_directions
    idx = np.fromiter((s.index for s in scans), dtype=np.int64, count=S)  # increasing
    rows = np.searchsorted(idx, cloud.scan_index)
    beams = cloud.beam_index
    pdir = sdir[rows]
    img = np.full((S, n, 3), np.nan)
    img[rows, beams] = cloud.points_mm - cloud.points_mm.mean(axis=0)
    mid = np.array([s.scan_stamp_s + 0.5 * (n - 1) * s.beam_dt_s for s in scans]) + offset0
    at = track.at(mid)
    pos = np.einsum("si,si->s", at.T_base_tool[:, :3, 3], motion.units[sdir])  # (S,) mm along each row's motion
    run = np.concatenate([[0], np.cumsum(sdir[1:] != sdir[:-1])])
    normal = np.zeros((S, n, 3))
    planar = np.zeros((S, n), dtype=bool)
    rep = np.zeros(S, dtype=np.int64)
    step = _CLASSIFY_EVERY * _SPACING_MM
    for r in range(int(run[-1]) + 1):
        rr = np.flatnonzero(run == r)
        p = pos[rr]
        order = np.argsort(p, kind="stable")
        rr, p = rr[order], p[order]
        fitted = [0]
        for j in range(1, rr.size):
            if p[j] - p[fitted[-1]] >= step:
                fitted.append(j)
        fitted = np.array(fitted)
        lo = np.searchsorted(p, p[fitted] - _WINDOW_MM, side="left")
        hi = np.maximum(np.searchsorted(p, p[fitted] + _WINDOW_MM, side="left"), fitted + 1)
        run_img = img[rr]
        for a in range(0, fitted.size, _PLANE_BATCH):
            b = slice(a, a + _PLANE_BATCH)
            normal[rr[fitted[b]]], planar[rr[fitted[b]]] = _window_planes(run_img, lo[b], hi[b])
        # The nearest fitted scan of the run, along the motion.
        fp = p[fitted]
        k = np.clip(np.searchsorted(fp, p), 1, max(fp.size - 1, 1))
        k = np.where(np.abs(p - fp[k - 1]) <= np.abs(p - fp[np.minimum(k, fp.size - 1)]), k - 1,
                     np.minimum(k, fp.size - 1))
        rep[rr] = rr[fitted[k]]
    nrm = normal[rep[rows], beams]  # (K, 3)
    flat = planar[rep[rows], beams]
    facing = np.abs(nrm @ motion.units.T).T  # (D, K): |n . u_d|
    own = facing[pdir, np.arange(len(cloud))]
    query = flat & (own >= _FACING)
    ref_for = (facing >= _REF_FACING) & flat[None, :] & (pdir[None, :] != np.arange(D)[:, None])
    for d in range(D):
        if not ref_for[d].any():  # a direction's queries need the others' surfaces
            query &= pdir != d
    q = np.zeros((S, n), dtype=bool)
    q[rows, beams] = query
    r = np.zeros((D, S, n), dtype=bool)
    r[:, rows, beams] = ref_for
    out = np.zeros((S, n, 3))
    out[rows, beams] = nrm
    return q, r, out


def _window_planes(run: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA planes of image windows of the scans of one run ``run`` (R, n, 3) mm (NaN: no point),
    in order along the motion: window k holds the scans lo[k]:hi[k] and, around beam b, their
    beams b +- _WINDOW_BEAMS. Returns (unit normal (K, n, 3), planar (K, n) bool: at least
    _MIN_WINDOW points, its smallest scatter eigenvalue below _PLANAR of the middle one, and a
    point of beam b itself in the window's scans; the normal is 0 where not planar).

    The windows' moments (count, sums, second moments) are differences of running sums over
    the scans lo[0]:hi.max() only, so each scan's moments are formed once, and the running
    sums stay over a few hundred scans (their rounding is some 1e-12 of the scatter)."""
    first, last = int(lo.min()), int(hi.max())
    win = run[first:last]
    ok = np.isfinite(win[..., 0])
    x = np.where(ok[..., None], win, 0.0)
    mom = np.concatenate([ok[..., None].astype(float), x, (x[..., :, None] * x[..., None, :]).reshape(*x.shape[:2], 9)],
                         axis=2)  # (R, n, 13): count, sums, second moments
    c = np.concatenate([np.zeros((1, *mom.shape[1:])), np.cumsum(mom, axis=0)])
    per_beam = c[hi - first] - c[lo - first]  # (K, n, 13): each window's scans, beam by beam
    seen = per_beam[:, :, 0] > 0
    cb = np.concatenate([np.zeros((per_beam.shape[0], 1, 13)), np.cumsum(per_beam, axis=1)], axis=1)
    b = np.arange(per_beam.shape[1])
    m = cb[:, np.minimum(b + _WINDOW_BEAMS + 1, b.size)] - cb[:, np.maximum(b - _WINDOW_BEAMS, 0)]  # (K, n, 13)
    enough = (m[..., 0] >= _MIN_WINDOW) & seen
    normal = np.zeros((*m.shape[:2], 3))
    planar = np.zeros(m.shape[:2], dtype=bool)
    mk = m[enough]
    cnt = mk[:, 0]
    mean = mk[:, 1:4] / cnt[:, None]
    cov = mk[:, 4:].reshape(-1, 3, 3) / cnt[:, None, None] - mean[:, :, None] * mean[:, None, :]
    lam, vec = np.linalg.eigh(cov)
    flat = lam[:, 0] < _PLANAR * np.maximum(lam[:, 1], 1e-12)
    normal[enough] = np.where(flat[:, None], vec[:, :, 0], 0.0)
    planar[enough] = flat
    return normal, planar


def _blanked(scans, scan_index: np.ndarray, beam_index: np.ndarray, sweep: Sweep) -> Sweep:
    """The sweep of the scans holding kept beams, every other beam's range blanked (0: no return)."""
    by_index = {s.index: s for s in scans}
    order = np.argsort(scan_index, kind="stable")
    si, bi = scan_index[order], beam_index[order]
    cuts = np.flatnonzero(np.diff(si)) + 1
    out = []
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, si.size], strict=True):
        s = by_index[int(si[lo])]
        r = np.zeros(s.scan.n_beams)
        r[bi[lo:hi]] = s.scan.ranges_mm[bi[lo:hi]]
        out.append(SweepScan(s.index, s.scan_stamp_s, Scan(r, s.scan.start_angle_rad, s.scan.step_rad), s.beam_dt_s))
    return Sweep(sweep.meta, tuple(out), sweep.pose_stamps_s, sweep.T_base_tool)
