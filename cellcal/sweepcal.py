"""Calibration on the move: T_tool_lidar, the corner's three planes and the clock offset from a sweep.

A sweep (cellcal.sweep, docs/protocols/moving-scans.md) streams scans while the robot moves over
the corner fixture. Each beam has its own time, ``scan_stamp_s + i * beam_dt_s``, and on the pose
clock ``+ time_offset_s``; its flange pose is the pose stream's at that time
(cellcal.trajectory.PoseTrack: position linear, orientation slerp, never extrapolated). So a
point of beam i maps to the base frame as

    P = T_base_tool(t_i + time_offset_s) @ T_tool_lidar @ (x_i, y_i, 0, 1)          (mm)

and its residual is the joint estimator's (cellcal.joint): the range error that puts it on its
face's plane. The estimate minimises those residuals over the 6 parameters of T_tool_lidar,
the 3 x 3 of the planes and the offset (16 in all):

1. Start: the scans that cut all three faces give stop-and-scan corner poses (cellcal.calibrate
   .extract on a spread of the sweep's scans, each with its pose at mid-scan), a hand-eye start
   and a joint solve of those scans: T_tool_lidar and the planes within a fraction of a mm.
2. Faces per point (cellcal.faces): every beam of every scan is labelled by the plane it lies
   near under the current estimate (along its beam; near an edge by where the beam meets the
   planes, so no point's own noise decides whether it is used), so scans that cut one or two
   faces count as well.
3. Levenberg-Marquardt over all 16 on those points, each with its own pose (cellcal.joint's
   parameters, residual and step rule, plus the offset, whose Jacobian column is the residual's
   change with the tool's motion at the point's time: the pose track's central difference).
   Repeat 2-3 until fewer than 0.1 % of the points change face (at most _MAX_PASSES passes).
   The offset stays within OFFSET_RANGE_S of its start; scans that could leave the pose stream
   within that range are dropped and counted up front.
4. Loss "auto": least squares, unless the residuals have a heavy tail (the stop-and-scan rule,
   cellcal.calibrate's AUTO_TAIL_FRACTION beyond AUTO_TAIL_SD robust sd), then Huber.
5. Uncertainty: the 16 x 16 information (residuals whitened with the fitted sigma) gives the
   covariance; T_tool_lidar's is reported as for stop-and-scan (cellcal.quality) with the
   planes and the offset marginalised out, and the offset's sd with it. Trust: the stop-and-scan
   rule (cellcal.calibrate's TrustLimits).

Points are subsampled (evenly over the sweep, at most ``max_points``) so the solve's time and
memory stay bounded however long the sweep (10,000+ scans: about 10 s of CPU at the default
budget); the uncertainty is that of the points used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .calibrate import (
    AUTO_TAIL_FRACTION,
    AUTO_TAIL_SD,
    CalibrationResult,
    RejectedScan,
    TrustLimits,
    check_trust,
    extract,
    start_estimate,
)
from .dataset import Campaign, Sample
from .errors import CalibrationError, UntrustedResultError
from .faces import NO_FACE, assign_faces, face_tolerance_mm, fixture_extent
from .fixture import FixtureKind
from .joint import N_PARAMS, retract, robust_objective, robust_tail, robust_weights, solve_joint, tangent_basis
from .quality import uncertainty
from .sweep import Sweep
from .trajectory import PoseTrack, track_of

__all__ = [
    "OFFSET_RANGE_S",
    "MAX_POINTS",
    "SweepCalibrationResult",
    "solve_sweep",
]

#: Points the solve uses at most (evenly spread over the sweep's face points). The translation
#: along the scan normal is seen only through the faces' tilt to the scan plane as the 10 deg
#: turns change it, so its sd is the weakest (about 3x the other axes') and falls as 1 / sqrt
#: of the points: a two-pass sweep at 600 Hz has about 3.3 million face points, and 1.6 million
#: of them bring that sd to ~0.035 mm (benchmarks/bench_sweep_solve.py).
MAX_POINTS = 1_600_000
#: Scans the start's stop-and-scan extraction looks at (spread evenly over the sweep).
START_SCANS = 120
# Beams looked at per point kept: the candidates the faces are assigned among.
_CANDIDATES_PER_POINT = 1.5
# Passes of face assignment and solve at most; a pass ends when fewer than this share of the
# points changed face.
_MAX_PASSES = 5
_FACE_CHANGES = 1e-3
# Levenberg-Marquardt iterations per pass at most, and its relative-decrease test.
_ITERATIONS = 30
_REL_TOL = 1e-10
# Huber's threshold in scale units (cellcal.joint's default).
HUBER_K = 1.345
# Points per block of the Jacobian (bounds its (block, 16) temporaries).
_CHUNK = 1 << 15
# Half-width of the central difference of the pose track, s (the pose period is ~4 ms: a
# difference across an interval boundary averages the two intervals' velocities).
_DT_S = 1e-3
#: How far the clock offset may move from its start (0 or the given value), s: a scan this near
#: the pose stream's ends (or a gap) is dropped, since at some offset within reach it has no pose.
OFFSET_RANGE_S = 0.05
_GRID_S = 2e-3
# Face assignment: the first pass's tolerance (mm); later ones' cellcal.faces.face_tolerance_mm.
_FIRST_TOL_MM = 10.0
_CORNER_KINDS = tuple(k.value for k in FixtureKind)


@dataclass(frozen=True, eq=False)
class SweepCalibrationResult(CalibrationResult):
    """A CalibrationResult (see there) from a sweep, with the clock offset estimated with it.

    time_offset_s: added to the scan clock to reach the pose clock, s (the given value when it
    is held). time_offset_sd_s: its standard deviation, s (None when given).
    time_offset_source: "auto" (estimated) or "given".
    """

    time_offset_s: float = 0.0
    time_offset_sd_s: float | None = None
    time_offset_source: str = "auto"

    def to_json(self) -> dict:
        out = super().to_json()
        out["time_offset_ms"] = 1e3 * float(self.time_offset_s)
        out["time_offset_sd_ms"] = None if self.time_offset_sd_s is None else 1e3 * float(self.time_offset_sd_s)
        out["time_offset_source"] = self.time_offset_source
        return out


def _name(sweep: Sweep) -> str:
    return f"sweep {sweep.path}" if sweep.path is not None else "sweep"


def _check_offset(time_offset) -> float | None:
    if isinstance(time_offset, str):
        if time_offset != "auto":
            raise CalibrationError(f"solve_sweep: time_offset {time_offset!r} must be 'auto' or a number of seconds")
        return None
    v = float(time_offset)
    if not math.isfinite(v):
        raise CalibrationError(f"solve_sweep: time_offset {time_offset!r} is not finite")
    return v


def _usable_scans(sweep: Sweep, track, offset_s: float) -> tuple[np.ndarray, list[RejectedScan]]:
    """Positions of the scans that have a pose for every beam at any offset within
    OFFSET_RANGE_S of offset_s (and the velocity difference's margin), and the others with
    PoseTrack's reason for the first time in that window without one."""
    n = np.array([s.scan.n_beams for s in sweep.scans])
    margin = OFFSET_RANGE_S + _DT_S
    t0 = sweep.scan_stamps_s() + offset_s - margin
    t1 = t0 + np.array([s.beam_dt_s for s in sweep.scans]) * (n - 1) + 2.0 * margin
    # A time grid finer than any gap PoseTrack refuses (> max_gap_s, at least 2 pose periods),
    # so a window holds a grid time without a pose exactly when some time in it has none.
    step = min(_GRID_S, 0.5 * getattr(track, "max_gap_s", _GRID_S))
    grid = np.arange(t0.min(), t1.max() + step, step)
    on = track.at(grid)
    bad = np.r_[0, np.cumsum(~on.ok)]
    i0 = np.searchsorted(grid, t0, side="left")
    i1 = np.searchsorted(grid, t1, side="right")
    first, last = track.at(t0), track.at(t1)
    ok = (bad[i1] == bad[i0]) & first.ok & last.ok
    rejected = []
    for i in np.flatnonzero(~ok):
        inside = [str(r) for r in on.reason[i0[i]:i1[i]] if r]
        why = first.reason[i] or (inside[0] if inside else "") or last.reason[i]
        rejected.append(RejectedScan(int(sweep.scans[i].index), str(why)))
    return np.flatnonzero(ok), rejected


def _candidates(sweep: Sweep, usable: np.ndarray, budget: int) -> tuple[_Points, np.ndarray]:
    """Every k-th beam with a return of the usable scans (k so that about ``budget`` remain,
    staggered from scan to scan so all beam angles are used), face unset; and (N,) the mid-scan
    time of every usable scan (scan clock, s). The points' k index usable."""
    valid = [sweep.scans[i].scan.valid() for i in usable]
    total = int(sum(int(v.sum()) for v in valid))
    stride = max(1, math.ceil(total / max(1, budget)))
    mid = np.empty(usable.size)
    parts = []
    for pos, (i, v) in enumerate(zip(usable, valid)):
        s = sweep.scans[i]
        half = 0.5 * s.beam_dt_s * (s.scan.n_beams - 1)
        mid[pos] = s.scan_stamp_s + half
        b = np.flatnonzero(v)[(pos % stride)::stride]
        if b.size:
            a = s.scan.start_angle_rad + s.scan.step_rad * b
            parts.append((np.full(b.size, pos), s.beam_dt_s * b - half, np.cos(a), np.sin(a), s.scan.ranges_mm[b]))
    if not parts:
        raise CalibrationError(f"{_name(sweep)}: no scan inside the pose stream has a return")
    k, delta, ux, uy, rng = (np.concatenate(c) for c in zip(*parts))
    return _Points(k, delta, ux * rng, uy * rng, ux, uy, np.full(k.size, NO_FACE)), mid


def _start(sweep: Sweep, track: PoseTrack, usable: np.ndarray, offset_s: float, kind: str, start):
    """(T_tool_lidar (4, 4), planes (3, 4), the start's extent (vertex (3,), radius mm)) from the
    scans that cut all three faces, each with its flange pose at mid-scan."""
    pick = usable[np.unique(np.linspace(0, usable.size - 1, min(START_SCANS, usable.size)).round().astype(int))]
    mid = np.array([sweep.scans[i].scan_stamp_s + 0.5 * sweep.scans[i].beam_dt_s * (sweep.scans[i].scan.n_beams - 1)
                    for i in pick])
    poses = track.at(mid + offset_s).T_base_tool
    samples = tuple(Sample(int(sweep.scans[i].index), T, sweep.scans[i].scan) for i, T in zip(pick, poses))
    campaign = Campaign(sweep.path, {"fixture": {"kind": kind}}, samples, None)
    try:
        ex = extract(campaign)
    except CalibrationError as e:
        raise CalibrationError(f"{_name(sweep)}: too few scans cut all three faces for a start ({e})") from None
    X0 = start_estimate(ex, fixture_aware=False) if start is None else _rigid(start)
    j = solve_joint(ex.obs, X0, iterations=10)
    vertex, radius = fixture_extent(ex.obs.points_base(j.T_tool_lidar), j.planes)
    return X0, j.T_tool_lidar, j.planes, vertex, radius


def _rigid(T) -> np.ndarray:
    X = np.asarray(T, dtype=float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        raise CalibrationError(f"solve_sweep: start must be a finite (4, 4) T_tool_lidar, got shape {X.shape}")
    return X


# --- the per-point model --------------------------------------------------------------------
#
# A scan lasts 0.32 ms (docs/protocols/sick.md, section 7, item 5); over it the flange moves on
# a straight line at constant velocity to ~1e-5 mm (1000 mm/s^2 x (0.16 ms)^2 / 2), so each
# beam's pose is its scan's pose at mid-scan plus delta = t_i - t_mid times the scan's rate of
# change: three pose look-ups per scan instead of one per beam, exact to far below the noise.
# Then, as in cellcal.joint, everything about a point is affine within its (scan, face) group,
# here in (x, y, 1, delta x, delta y, delta): s = (x, y, 1) . (S_0 + delta S_1) and c = (u_x, u_y)
# . (S_0 + delta S_1)[:2], with S_0, S_1 (3,) per group, so a residual costs a few vector
# multiplies. The Jacobian row of r = s / |c| is (x', y', 1) W_g / |c| with (x', y') the point
# moved along its beam onto the plane and W_g (3, 16) per group: the derivative of the delta
# terms is left out of it (delta <= 0.16 ms: they change a row by ~3e-5 of itself, which moves
# neither the Gauss-Newton steps' fixed point, where the residuals' gradient is exactly zero, nor
# the covariance noticeably), so the normal equations need each group's moments of (x', y', 1).


@dataclass(frozen=True, eq=False)
class _ScanMotion:
    """Per scan (N): R (N, 3, 3), t (N, 3) the flange pose at mid-scan + offset (base frame, mm);
    dR (N, 3, 3) per s and dt (N, 3) mm/s its rate of change (central difference of the track)."""

    R: np.ndarray
    t: np.ndarray
    dR: np.ndarray
    dt: np.ndarray


def _scan_motion(track: PoseTrack, mid_s: np.ndarray, offset_s: float) -> _ScanMotion:
    T = track.at(mid_s + offset_s).T_base_tool
    d = (track.at(mid_s + offset_s + _DT_S).T_base_tool - track.at(mid_s + offset_s - _DT_S).T_base_tool) / (2.0 * _DT_S)
    return _ScanMotion(T[:, :3, :3], T[:, :3, 3], d[:, :3, :3], d[:, :3, 3])


@dataclass(frozen=True, eq=False)
class _Points:
    """Beams: k (P,) their scan (an index of _ScanMotion), delta (P,) time after mid-scan (s),
    x, y (P,) lidar-frame point (mm), ux, uy (P,) unit beam direction, face (P,) or NO_FACE."""

    k: np.ndarray
    delta: np.ndarray
    x: np.ndarray
    y: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    face: np.ndarray

    def take(self, i) -> _Points:
        return _Points(*(getattr(self, f)[i] for f in ("k", "delta", "x", "y", "ux", "uy", "face")))

    def labelled(self, face: np.ndarray) -> _Points:
        return _Points(self.k, self.delta, self.x, self.y, self.ux, self.uy, face)

    @property
    def size(self) -> int:
        return int(self.k.size)


def _points_base(pts: _Points, mo: _ScanMotion, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((P, 3) base-frame points, mm, each with its own pose; (P, 3) their beam directions)."""
    # Per scan, the map of (x, y, 1) to the base frame and its rate: (N, 3, 3) each.
    Q = np.concatenate([mo.R @ X[:3, :2], (mo.R @ X[:3, 3] + mo.t)[:, :, None]], axis=2)
    dQ = np.concatenate([mo.dR @ X[:3, :2], (mo.dR @ X[:3, 3] + mo.dt)[:, :, None]], axis=2)
    out = np.empty((pts.size, 3))
    ray = np.empty((pts.size, 3))
    for a in range(0, pts.size, _CHUNK):
        c = pts.take(slice(a, a + _CHUNK))
        M = Q[c.k] + c.delta[:, None, None] * dQ[c.k]
        out[a:a + _CHUNK] = np.einsum("pij,pj->pi", M, np.column_stack([c.x, c.y, np.ones(c.size)]))
        ray[a:a + _CHUNK] = np.einsum("pij,pj->pi", M[:, :, :2], np.column_stack([c.ux, c.uy]))
    return out, ray


@dataclass(frozen=True, eq=False)
class _Problem:
    """Labelled points sorted by (scan, face) group: the sorted _Points, g_scan, g_face (G,)
    each group's scan and face, starts, counts (G,) its first point and size."""

    pts: _Points
    g_scan: np.ndarray
    g_face: np.ndarray
    starts: np.ndarray
    counts: np.ndarray

    def spread(self, per_group: np.ndarray) -> np.ndarray:
        return np.repeat(per_group, self.counts, axis=0)


def _prepare(pts: _Points) -> _Problem:
    gid = pts.k * 3 + pts.face
    order = np.argsort(gid, kind="stable")
    g = gid[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    counts = np.diff(np.r_[starts, g.size])
    ids = g[starts]
    return _Problem(pts.take(order), ids // 3, ids % 3, starts, counts)


def _groups(prob: _Problem, mo: _ScanMotion, X: np.ndarray, planes: np.ndarray, with_jacobian: bool):
    """(S (G, 6): S_0 then S_1, W (G, 3, 16) or None): see the comment above."""
    a1, a2, t0 = X[:3, 0], X[:3, 1], X[:3, 3]
    R, dR = mo.R[prob.g_scan], mo.dR[prob.g_scan]
    t, dt = mo.t[prob.g_scan], mo.dt[prob.g_scan]
    n = planes[prob.g_face, :3]
    m = np.einsum("gji,gj->gi", R, n)  # the normal in the tool frame ...
    dm = np.einsum("gji,gj->gi", dR, n)  # ... and its rate
    S = np.column_stack([m @ a1, m @ a2, m @ t0 + np.einsum("gi,gi->g", n, t) - planes[prob.g_face, 3],
                         dm @ a1, dm @ a2, dm @ t0 + np.einsum("gi,gi->g", n, dt)])
    if not with_jacobian:
        return S, None
    G = prob.g_scan.size
    W = np.zeros((G, 3, N_PARAMS + 1))
    # d s / d dw = (R0 p) x m with R0 p = x a1 + y a2; d s / d dt = m.
    W[:, 0, 0:3], W[:, 1, 0:3] = np.cross(a1, m), np.cross(a2, m)
    W[:, 2, 3:6] = m
    # Normal tilts: d s / d a_k = e_k . P' (base frame), P' = R (x' a1 + y' a2 + t0) + t.
    E = np.stack([tangent_basis(nj) for nj in planes[:, :3]])[prob.g_face]  # (G, 2, 3)
    e = np.einsum("gji,gkj->gki", R, E)
    rows = np.arange(G)[:, None]
    cols = 6 + 3 * prob.g_face[:, None] + np.arange(2)
    W[rows, 0, cols], W[rows, 1, cols] = e @ a1, e @ a2
    W[rows, 2, cols] = e @ t0 + np.einsum("gkj,gj->gk", E, t)
    W[np.arange(G), 2, 8 + 3 * prob.g_face] = -1.0
    # The offset: d s / d offset = n . (dR (x' a1 + y' a2 + t0) + dt) = (x', y', 1) . S_1.
    W[:, :, N_PARAMS] = S[:, 3:6]
    return S, W


@dataclass(frozen=True, eq=False)
class _Eval:
    """s, c, r (P,) as cellcal.joint's; xp, yp (P,) the point moved onto the plane (sorted order)."""

    W: np.ndarray | None
    s: np.ndarray
    c: np.ndarray
    r: np.ndarray
    xp: np.ndarray
    yp: np.ndarray


def _evaluate(prob: _Problem, mo: _ScanMotion, X, planes, with_jacobian: bool) -> _Eval:
    S, W = _groups(prob, mo, X, planes, with_jacobian)
    p = prob.pts
    Sp = prob.spread(S)
    dl = p.delta
    s = p.x * (Sp[:, 0] + dl * Sp[:, 3]) + p.y * (Sp[:, 1] + dl * Sp[:, 4]) + Sp[:, 2] + dl * Sp[:, 5]
    c = p.ux * (Sp[:, 0] + dl * Sp[:, 3]) + p.uy * (Sp[:, 1] + dl * Sp[:, 4])
    with np.errstate(divide="ignore", invalid="ignore"):
        r = s / np.abs(c)
        along = s / c
    return _Eval(W, s, c, r, p.x - along * p.ux, p.y - along * p.uy)


def _normal_equations(prob: _Problem, ev: _Eval, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(16, 16) J^T W J and (16,) J^T W r, residuals in mm (per unit range variance): each
    group's weighted moments of (x', y', 1) through its W_g (cellcal.joint's construction)."""
    omega = w / (ev.c * ev.c)
    xo, yo = omega * ev.xp, omega * ev.yp
    feats = np.empty((9, ev.s.size))
    np.multiply(xo, ev.xp, out=feats[0])
    np.multiply(xo, ev.yp, out=feats[1])
    np.multiply(yo, ev.yp, out=feats[2])
    feats[3], feats[4], feats[5] = xo, yo, omega
    np.multiply(xo, ev.s, out=feats[6])
    np.multiply(yo, ev.s, out=feats[7])
    np.multiply(omega, ev.s, out=feats[8])
    S = np.add.reduceat(feats, prob.starts, axis=1).T  # (G, 9)
    M = S[:, [0, 1, 3, 1, 2, 4, 3, 4, 5]].reshape(-1, 3, 3)
    W = ev.W
    G = W.shape[0]
    WtM = np.einsum("gki,gkl->gil", W, M)
    H = WtM.transpose(1, 0, 2).reshape(N_PARAMS + 1, 3 * G) @ W.reshape(3 * G, N_PARAMS + 1)
    g = np.einsum("gki,gk->i", W, S[:, 6:9])
    return 0.5 * (H + H.T), g


def _weights(r: np.ndarray, loss: str) -> tuple[np.ndarray, float]:
    """cellcal.joint's robust weights (min(1, k / |r / scale|), scale the normal-consistent MAD
    about zero) and that scale (mm); all 1 (scale 1) for least squares."""
    if loss == "linear":
        return np.ones_like(r), 1.0
    scale = robust_tail(r)[1]
    return robust_weights(r / scale, loss, HUBER_K), scale


@dataclass(frozen=True, eq=False)
class _Fit:
    X: np.ndarray
    planes: np.ndarray
    offset_s: float
    r: np.ndarray  # (P,) residuals, mm (sorted order)
    info: np.ndarray  # (16, 16) J^T W J per unit range variance
    sigma_mm: float  # sqrt(sum w r^2 / (P - free parameters))
    iterations: int
    converged: bool


def _fit(prob: _Problem, track: PoseTrack, mid_s: np.ndarray, X, planes, offset_s: float, loss: str,
         free_offset: bool, offset0: float) -> _Fit:
    """Levenberg-Marquardt over the 16 parameters (15 with the offset held) on labelled points;
    a step is kept only if the objective goes down (cellcal.joint's rule) and leaves the offset
    within OFFSET_RANGE_S of offset0 (s)."""
    mo = _scan_motion(track, mid_s, offset_s)
    ev = _evaluate(prob, mo, X, planes, True)
    n_free = N_PARAMS + (1 if free_offset else 0)
    lam, k, converged = 1e-6, 0, False
    while k < _ITERATIONS and not converged:
        k += 1
        w, scale = _weights(ev.r, loss)
        obj = robust_objective(ev.r / scale, loss, HUBER_K)
        H, g = _normal_equations(prob, ev, w)
        H, g = H[:n_free, :n_free], g[:n_free]
        D = np.diag(np.diag(H))
        while True:
            try:
                delta = np.linalg.solve(H + lam * D, -g)
            except np.linalg.LinAlgError:
                raise CalibrationError("sweep solve: the normal equations are singular: the sweep does not "
                                       "determine every parameter") from None
            X_try, planes_try = retract(X, planes, delta[:N_PARAMS])
            off_try = offset_s + (float(delta[N_PARAMS]) if free_offset else 0.0)
            if abs(off_try - offset0) > OFFSET_RANGE_S:  # beyond the scans' pose margin
                obj_try = np.inf
            else:
                mo_try = _scan_motion(track, mid_s, off_try) if free_offset else mo
                ev_try = _evaluate(prob, mo_try, X_try, planes_try, True)
                obj_try = robust_objective(ev_try.r / scale, loss, HUBER_K)
            if obj_try <= obj:
                X, planes, offset_s, mo, ev = X_try, planes_try, off_try, mo_try, ev_try
                converged = (obj - obj_try) <= _REL_TOL * obj_try
                lam = max(lam / 10.0, 1e-12)
                break
            if lam >= 1e10:
                converged = True  # no decrease even for a vanishing step: at the floor
                break
            lam *= 10.0
    w, _ = _weights(ev.r, loss)
    info, _ = _normal_equations(prob, ev, w)
    sigma = float(np.sqrt(np.sum(w * ev.r * ev.r) / max(1, ev.r.size - n_free)))
    return _Fit(X, planes, offset_s, ev.r, info, sigma, k, converged)


def _select(faces: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of the labelled points, evenly thinned to at most max_points."""
    on = np.flatnonzero(faces != NO_FACE)
    if on.size > max_points:  # a step above 1: the rounded positions are distinct
        on = on[np.linspace(0, on.size - 1, max_points).round().astype(np.int64)]
    return on


def solve_sweep(
    sweep: Sweep,
    *,
    time_offset="auto",
    loss: str = "auto",
    trust: TrustLimits | None = TrustLimits(),
    start=None,
    max_points: int = MAX_POINTS,
    max_gap_s: float | None = None,
) -> SweepCalibrationResult:
    """Calibrate T_tool_lidar from a sweep over the corner fixture (see the module docstring).

    sweep: a cellcal.sweep.Sweep whose target is "inner-corner" or "outer-corner".
    time_offset: "auto" (estimated with T_tool_lidar and the planes, its sd reported) or the
    offset in s held fixed. loss: "auto", "linear" or "huber". trust: the result's limits (None:
    any result). start: None (hand-eye from the scans that cut all three faces) or a (4, 4)
    T_tool_lidar (mm) to start from. max_points: points used at most. max_gap_s: PoseTrack's.
    Raises CalibrationError naming the sweep and what is missing (not a corner, too few corner
    scans, nothing inside the pose stream), UntrustedResultError (its .result holds the
    estimate) when the result is not to be trusted.
    """
    given = _check_offset(time_offset)
    if loss not in ("auto", "linear", "huber"):
        raise CalibrationError(f"solve_sweep: loss {loss!r} must be 'auto', 'linear' or 'huber'")
    kind = sweep.target.get("kind")
    if kind not in _CORNER_KINDS:
        raise CalibrationError(f"{_name(sweep)}: target {kind!r} is not a corner fixture "
                               f"({' or '.join(_CORNER_KINDS)}); a sweep calibrates over the corner")
    max_points = int(max_points)
    if max_points < 100:
        raise CalibrationError(f"solve_sweep: max_points {max_points} must be at least 100")
    track = track_of(sweep, max_gap_s)
    offset = start_offset = 0.0 if given is None else given
    usable, rejected = _usable_scans(sweep, track, offset)
    if usable.size < 2:
        raise CalibrationError(f"{_name(sweep)}: {usable.size} of {len(sweep.scans)} scans lie inside the pose "
                               f"stream ({track.span_s[0]:.3f}..{track.span_s[1]:.3f} s)")
    X_init, X, planes, vertex, radius = _start(sweep, track, usable, offset, kind, start)
    cand, mid = _candidates(sweep, usable, int(_CANDIDATES_PER_POINT * max_points))

    free = given is None
    use_loss = "linear" if loss == "auto" else loss
    tol = _FIRST_TOL_MM
    history = [X_init, X]
    faces_prev = None
    why = ""
    converged = False
    for n_pass in range(1, _MAX_PASSES + 1):
        P, rays = _points_base(cand, _scan_motion(track, mid, offset), X)
        faces = assign_faces(P, planes, tol, center_mm=vertex, radius_mm=radius, rays=rays)
        sel = _select(faces, max_points)
        prob = _prepare(cand.labelled(faces).take(sel))
        pts = prob.pts
        if np.bincount(pts.face, minlength=3).min() < 3:
            raise CalibrationError(f"{_name(sweep)}: the scans show fewer than 3 points on face "
                                   f"{int(np.argmin(np.bincount(pts.face, minlength=3)))} of the corner")
        fit = _fit(prob, track, mid, X, planes, offset, use_loss, free, start_offset)
        passes = n_pass
        X, planes, offset = fit.X, fit.planes, fit.offset_s
        history.append(X)
        tail, scale = robust_tail(fit.r, AUTO_TAIL_SD)
        tol = face_tolerance_mm(scale)
        switched = False
        if use_loss == "linear" and loss == "auto":
            why = f"auto: {100.0 * tail:.2g} % of points beyond {AUTO_TAIL_SD:g} sd"
            if tail > AUTO_TAIL_FRACTION:
                use_loss, switched = "huber", True
        changed = 1.0 if faces_prev is None else float(np.mean(faces_prev != faces))
        faces_prev = faces
        if changed < _FACE_CHANGES and fit.converged and not switched:
            converged = True
            break
    # T_tool_lidar's covariance with the offset marginalised (its Schur complement), in
    # cellcal.joint's 15-parameter layout, so cellcal.quality's warnings name the planes right.
    I = fit.info
    info15 = I[:N_PARAMS, :N_PARAMS]
    offset_sd = None
    if free:
        I_tt = I[N_PARAMS, N_PARAMS] - I[N_PARAMS, :N_PARAMS] @ np.linalg.lstsq(I[:N_PARAMS, :N_PARAMS], I[:N_PARAMS, N_PARAMS], rcond=None)[0]
        offset_sd = fit.sigma_mm / math.sqrt(I_tt) if I_tt > 0 else math.inf
        info15 = info15 - np.outer(I[:N_PARAMS, N_PARAMS], I[N_PARAMS, :N_PARAMS]) / I[N_PARAMS, N_PARAMS]
    unc = uncertainty(info15, fit.sigma_mm, R_tool_lidar=X)
    if offset_sd is not None and not math.isfinite(offset_sd):
        unc = replace(unc, warnings=(*unc.warnings, "the motion does not determine the clock offset: give it "
                                     "(time_offset) or sweep in more than one direction"))
    if free and abs(offset - start_offset) > 0.99 * OFFSET_RANGE_S:
        raise CalibrationError(f"{_name(sweep)}: the clock offset ran to {1e3 * offset:.1f} ms, the edge of the "
                               f"+-{1e3 * OFFSET_RANGE_S:g} ms it may take: the data do not place it")
    # Faces each used scan has points on: most moving scans cut fewer than three.
    seen = np.bincount(np.unique(pts.k * 3 + pts.face) // 3)
    by_faces = np.bincount(seen[seen > 0], minlength=4)[1:4].tolist()
    dropped: dict[str, int] = {}
    for rj in rejected:
        dropped[rj.reason] = dropped.get(rj.reason, 0) + 1
    result = SweepCalibrationResult(
        T_tool_lidar=X,
        method="joint",
        loss=f"{use_loss} ({why})" if why else use_loss,
        iterations=passes,
        converged=converged,
        scans_used=tuple(int(sweep.scans[usable[k]].index) for k in np.unique(pts.k)),
        scans_rejected=tuple(rejected),
        T_tool_lidar_initial=X_init,
        planes=planes,
        rms_mm=float(np.sqrt(np.mean(fit.r**2))),
        history=tuple(history),
        uncertainty=unc,
        sigma_hat_mm=fit.sigma_mm,
        extras={
            "input": "sweep",
            "pose_source": getattr(track, "pose_source", "stream"),
            "points_used": pts.size,
            "points_on_faces": int(np.count_nonzero(faces != NO_FACE)),
            "points_per_face": np.bincount(pts.face, minlength=3).tolist(),
            "scans_by_faces_seen": {"1": by_faces[0], "2": by_faces[1], "3": by_faces[2]},
            "scans_total": len(sweep.scans),
            "scans_dropped": dict(sorted(dropped.items())),
        },
        time_offset_s=float(offset),
        time_offset_sd_s=offset_sd,
        time_offset_source="auto" if free else "given",
    )
    if trust is not None:
        check_trust(result, trust)
    if offset_sd is not None and not math.isfinite(offset_sd) and trust is not None:
        raise UntrustedResultError(f"calibration not trusted from sweep: {unc.warnings[-1]}", result)
    if trust is not None and result.extras["pose_source"] == "planned":
        raise UntrustedResultError(_planned_note(track), result)
    return result


def _planned_note(track) -> str:
    """Why a calibration on planned poses is not trusted: each pass's start time is measured (to
    its sd, cellcal.motionfit), and an error in it moves that pass's points along its motion by
    speed x error, a pose error of the pass the solve's uncertainty does not include (measured on
    the fakes: errors of 0.4-1.6 mm where the sd said 0.16 mm)."""
    stated = [seg for seg in track.segments if seg.start_sd_s is not None]
    known = (f"each pass's start is known to {1e3 * max(seg.start_sd_s for seg in stated):.2f} ms at worst, so its "
             f"points may lie {max(seg.speed_mm_s * seg.start_sd_s for seg in stated):.2f} mm off along the motion"
             if stated else "the passes' start times carry no sd")
    return ("calibration not trusted from a sweep on planned poses: " + known + ", an error the uncertainty does "
            "not include; calibrate on a measured pose stream (an ABB's EGM)")
