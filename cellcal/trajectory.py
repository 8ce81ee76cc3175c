"""The flange's pose at any time inside a controller's pose stream, and nowhere else.

A pose stream is (M,) stamps (s, strictly increasing, the controller's measurement times on the
host clock) with (M, 4, 4) poses T_base_tool (mm). Between two neighbouring poses the position
is interpolated linearly and the orientation by slerp, R(t) = R_i exp(f log(R_i^T R_i+1)) with
f the fraction of the interval: constant speed and constant rotation rate over one pose period,
as a MoveL (docs/protocols/moving-scans.md, "What the paper did") moves between two samples of
a 250 Hz stream. It is scipy.spatial.transform.Slerp's formula (the tests hold the two equal),
evaluated by Rodrigues' formula on per-interval tables: with log(R_i^T R_i+1) = theta_i k_i
(k_i a unit axis, K_i its cross-product matrix),
R(f) = R_i + sin(f theta_i) R_i K_i + (1 - cos(f theta_i)) R_i K_i^2, two trigonometric
functions and a few multiply-adds per time, because scipy's Rotation takes over a second to
compose 500k rotations and one second of scanning asks 600 scans x 841 beams.

Time is data (docs/DESIGN.md, "Conventions"): a time outside the stream, or inside a gap longer
than ``max_gap_s`` (a lost stretch of the stream, where the robot may have done anything), gets
no pose: it is refused with its reason, never extrapolated or bridged.

Scans (``PoseTrack.apply_fans``): a scan's beams are evenly timed over a fraction of a
millisecond, inside one pose interval or across a stamp or two. Along one interval the angle
about its axis is linear in the beam number, so per scan the rotation of beam k is the scan's
first rotation times exp(u x K) (u = k / (n - 1), x the turn over the scan, 1e-4 rad for a robot
turning 0.3 rad/s); with sin and 1 - cos as their series in u x, cut below 1e-16, every beam is
a sum of fixed vectors (powers of u times the beam directions) weighted by per-scan matrices:
two BLAS products for many scans, no trigonometry per beam. It is ``at``'s formula to rounding
(the tests hold them within 1e-9 mm at 2.5 m); a scan turning more than 0.5 rad takes sin and
cos per beam instead.

Without a pose stream (an ABB without the EGM option) the pose comes from the planned motion
(docs/protocols/moving-scans.md, "What the paper did"): ``PlannedTrack``, straight MoveL
segments from their start times with a trapezoidal speed profile (``trapezoid``), the one
motion model cellcal/simsweep.py's Motion simulates with. ``track_of(sweep)`` picks the stream
when there is one, else the plan; each track says which in ``pose_source``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.errors import CalibrationError
from cellcal.geometry import is_rigid

__all__ = [
    "PoseTrack",
    "PlannedTrack",
    "PlannedSegment",
    "PlanError",
    "TrackPoses",
    "TrackPoints",
    "FanPoints",
    "REASONS",
    "GAP_PERIODS",
    "apply_fans_by_beam",
    "trapezoid",
    "trapezoid_distance",
    "track_of",
]

#: Why a time gets no pose ("" = it has one): outside the stream or plan, in a gap of the stream
#: (or between planned segments with no measured motion between them), in a planned ramp refused.
REASONS = ("", "before_stream", "after_stream", "gap", "ramp")
#: The default max_gap_s, in median pose periods.
GAP_PERIODS = 3.0
_REASON_DTYPE = "<U13"
# Times per pass: the (n, 9) temporaries of a pass stay in a core's cache, which takes a third
# off the CPU time of 500k times against one pass over all of them.
_CHUNK = 8192
# Scans per pass of apply_fans: its (3, scans, beams) working arrays stay within a few hundred kB.
_FAN_SCANS = 48


@dataclass(frozen=True, eq=False)
class TrackPoses:
    """Poses at N asked times.

    T_base_tool: (N, 4, 4) flange poses in the base frame, mm; NaN where not ok.
    ok:          (N,) bool, True where the time lies inside the stream and outside any gap.
    reason:      (N,) str, "" where ok, else "before_stream" | "after_stream" | "gap".
    """

    T_base_tool: np.ndarray
    ok: np.ndarray
    reason: np.ndarray


@dataclass(frozen=True, eq=False)
class FanPoints:
    """Scans' beams mapped at their own times (PoseTrack.apply_fans, PlannedTrack.apply_fans).

    points_mm: (S, n, 3) base frame, mm; NaN rows for the scans not ok. A view of an (S, 3, n)
               array: ``points_mm[s, :, c]`` (a scan's beams' component c) is contiguous.
    ok:        (S,) bool, True where every beam of the scan has a pose.
    reason:    (S,) str, "" where ok, else the reason (REASONS) of the scan's first beam without one.
    """

    points_mm: np.ndarray
    ok: np.ndarray
    reason: np.ndarray


@dataclass(frozen=True, eq=False)
class TrackPoints:
    """Tool-frame points mapped at their times (PoseTrack.apply).

    points_mm: (N, 3) in the base frame, mm; NaN where not ok.
    ok:        (N,) bool, as TrackPoses.ok.
    reason:    (N,) str, as TrackPoses.reason.
    """

    points_mm: np.ndarray
    ok: np.ndarray
    reason: np.ndarray


class PoseTrack:
    """Interpolates a pose stream; see the module docstring.

    stamps_s:    (M,) measurement times, s, finite and strictly increasing, M >= 2.
    T_base_tool: (M, 4, 4) flange poses in the base frame, mm (rigid).
    max_gap_s:   longest interval between neighbouring poses that is bridged, s; None takes
                 GAP_PERIODS x the median pose period.
    """

    #: Where the poses come from: the controller's measurements.
    pose_source = "stream"

    def __init__(self, stamps_s, T_base_tool, max_gap_s: float | None = None):
        t = np.asarray(stamps_s, dtype=float).reshape(-1)
        T = np.asarray(T_base_tool, dtype=float)
        if T.shape != (t.size, 4, 4):
            raise CalibrationError(f"pose track: T_base_tool has shape {T.shape}, needs ({t.size}, 4, 4)")
        if t.size < 2:
            raise CalibrationError(f"pose track: {t.size} pose(s); interpolating needs at least 2")
        bad = np.flatnonzero(~np.isfinite(t))
        if bad.size:
            raise CalibrationError(f"pose track: stamp {int(bad[0])} is not finite ({t[bad[0]]})")
        step = np.diff(t)
        bad = np.flatnonzero(step <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise CalibrationError(
                f"pose track: stamp {i} ({float(t[i])!r} s) does not follow stamp {i - 1} ({float(t[i - 1])!r} s); "
                "stamps must increase")
        bad = np.argwhere(~np.isfinite(T.reshape(t.size, -1)))
        if bad.size:
            raise CalibrationError(f"pose track: pose {int(bad[0, 0])} is not finite")
        if max_gap_s is None:
            max_gap_s = GAP_PERIODS * float(np.median(step))
        elif not (np.isfinite(max_gap_s) and max_gap_s > 0):
            raise CalibrationError(f"pose track: max_gap_s {max_gap_s} is not a time > 0 s")
        self.stamps_s = t
        self.T_base_tool = T
        self.max_gap_s = float(max_gap_s)
        self._tables = _interval_tables(T)
        R0, RK, RKK, p0, dp, self._theta = self._tables
        # (M - 1, 3, 11) per interval: [R_i | R_i K_i | R_i K_i^2 | dp_i | p_i] (_fan's product).
        self._fan_tables = np.concatenate([R0.reshape(-1, 3, 3), RK.reshape(-1, 3, 3), RKK.reshape(-1, 3, 3),
                                           dp[:, :, None], p0[:, :, None]], axis=2)
        self._gap = step > self.max_gap_s  # (M - 1,) intervals not bridged

    @property
    def span_s(self) -> tuple[float, float]:
        """(first, last) stamp, s."""
        return float(self.stamps_s[0]), float(self.stamps_s[-1])

    def at(self, times_s) -> TrackPoses:
        """Poses at (N,) times on the pose clock, s (see TrackPoses). A time exactly on the first
        or last stamp is inside; a time on the stamp that ends a gap is that pose itself."""
        q = self._times(times_s)
        out = np.empty((q.size, 4, 4))

        def emit(part, rot, pos):
            o = out[part]
            o[:, :3, :3] = rot.reshape(-1, 3, 3)
            o[:, :3, 3] = pos
            o[:, 3, :] = (0.0, 0.0, 0.0, 1.0)

        ok, reason = self._passes(q, emit)
        out[~ok] = np.nan
        return TrackPoses(out, ok, reason)

    def apply(self, times_s, points_tool_mm) -> TrackPoints:
        """Points fixed to the flange, (N, 3) mm in the tool frame, each at its own time of (N,)
        times on the pose clock (s), into the base frame: T_base_tool(t_k) @ p_k, with at()'s
        poses and refusals. The same as at() followed by the product, without the (N, 4, 4)
        stack: a cloud maps half a million beams per second of scanning."""
        q = self._times(times_s)
        x = np.asarray(points_tool_mm, dtype=float)
        if x.shape != (q.size, 3):
            raise CalibrationError(f"pose track: points_tool_mm has shape {x.shape}, needs ({q.size}, 3)")
        out = np.empty((q.size, 3))

        def emit(part, rot, pos):
            pos += np.einsum("nij,nj->ni", rot.reshape(-1, 3, 3), x[part])
            out[part] = pos

        ok, reason = self._passes(q, emit)
        out[~ok] = np.nan
        return TrackPoints(out, ok, reason)

    def apply_fans(self, t0_s, dt_s, ranges_mm, directions, origin_mm) -> FanPoints:
        """Fans of beams fixed to the flange into the base frame, each beam at its own time.

        t0_s:       (S,) time of each scan's beam 0 on the pose clock, s; beam k is at
                    t0_s + k * dt_s.
        dt_s:       (S,) time from beam to beam, s, >= 0.
        ranges_mm:  (S, n) finite ranges, mm (0 where there is no return: that beam maps the
                    origin; the caller masks it).
        directions: (3, n) beam directions in the tool frame (unit vectors).
        origin_mm:  (3,) the beams' common origin in the tool frame, mm.
        Beam k of scan s maps to T_base_tool(t_sk) @ (ranges[s, k] * directions[:, k] + origin),
        at()'s pose to rounding (module docstring). A scan with any beam without a pose (before
        or after the stream, in a gap) is refused whole, with its first such beam's reason.
        """
        t0, dt, r, D, tau = _fan_args(t0_s, dt_s, ranges_mm, directions, origin_mm)
        S, n = r.shape
        out = np.empty((S, 3, n))
        ok = np.ones(S, dtype=bool)
        reason = np.full(S, "", dtype=_REASON_DTYPE)
        if S == 0 or n == 0:
            return FanPoints(out.transpose(0, 2, 1), ok, reason)
        st = self.stamps_s
        tl = t0 + (n - 1) * dt
        i0, i1 = self._interval(t0), self._interval(tl)
        gaps = np.concatenate([[0], np.cumsum(self._gap)])
        suspect = np.flatnonzero((t0 < st[0]) | (tl > st[-1]) | (gaps.take(i1 + 1) > gaps.take(i0)))
        if suspect.size:
            # Beam by beam for the few scans at the stream's ends or beside a gap: a beam exactly
            # on a stamp that ends a gap has its pose.
            beams = (t0[suspect, None] + np.arange(n) * dt[suspect, None]).reshape(-1)
            _, _, beam_ok, beam_reason = self._locate(beams)
            beam_ok = beam_ok.reshape(suspect.size, n)
            ok[suspect] = beam_ok.all(axis=1)
            first = np.argmin(beam_ok, axis=1)
            reason[suspect] = np.where(ok[suspect], "", beam_reason.reshape(suspect.size, n)[np.arange(suspect.size), first])
        rows = np.flatnonzero(ok)
        basis = _FanBasis(D, tau)
        for lo in range(0, rows.size, _FAN_SCANS):
            part = rows[lo:lo + _FAN_SCANS]
            a, b = i0.take(part), i1.take(part)
            whole = part[-1] - part[0] + 1 == part.size  # consecutive rows: write in place
            buf = self._scan_fan(a, t0[part], dt[part], r[part], basis, out[part[0]:part[-1] + 1] if whole else None)
            crossings = int((b - a).max())
            if crossings:
                times = t0[part, None] + np.arange(n) * dt[part, None]  # (m, n) s
            for c in range(1, crossings + 1):
                # Scans crossing c or more stamps: their beams after the c-th one, with the tables
                # of the interval they lie in (which beam lies in which interval as in at()).
                sub = np.flatnonzero(b - a >= c)
                j = a[sub] + c
                later = times[sub] >= st.take(j)[:, None]
                res = self._scan_fan(j, t0[part[sub]], dt[part[sub]], r[part[sub]], basis)
                buf[sub] = np.where(later[:, None, :], res, buf[sub])
            if not whole:
                out[part] = buf
        out[~ok] = np.nan
        return FanPoints(out.transpose(0, 2, 1), ok, reason)

    def _interval(self, q: np.ndarray) -> np.ndarray:
        """(N,) interval index of times q as _locate gives it (the last stamp in the last interval)."""
        return np.clip(np.searchsorted(self.stamps_s, q, side="right") - 1, 0, self.stamps_s.size - 2)

    def _scan_fan(self, i: np.ndarray, t0: np.ndarray, dt: np.ndarray, r: np.ndarray, basis: _FanBasis,
                  out: np.ndarray | None = None) -> np.ndarray:
        """(m, 3, n) base-frame points of m scans (beam k at t0 + k dt, s; ranges r (m, n) mm),
        every beam on the interpolation of its scan's interval i (m,), written into ``out`` if
        given. Beam k lies at the fraction u = k / (n - 1) of its scan, where the interval's
        fraction is f0 + u g and the rotation angle along the interval's axis phi0 + u x
        (x = theta g). With R_s = R(phi0) (the rotation at beam 0) the rotation at beam k is
        R_s exp(u x K) = R_s + sin(u x) R_s K + (1 - cos(u x)) R_s K^2, and the position is
        p_s + u g dp. sin and 1 - cos are their Taylor series in u x, cut where the next term
        is below 1e-16 (a picometre at 10 m; x is the rotation over a scan, 1e-4 rad for a
        robot turning 0.3 rad/s under a 0.32 ms scan): every beam is then a sum over the powers
        u^p of per-scan (3, 3) matrices times fixed vectors u^p d_k, u^p, which is two matrix
        products for all m scans, and r times one plus the other. A chunk turning more than
        _SERIES_RAD over a scan goes through _fan (sin and cos per beam)."""
        st = self.stamps_s
        R0, RK, RKK, p0, dp, _ = self._tables
        m, n = r.shape
        ts = st.take(i)
        span = st.take(i + 1) - ts
        f0 = (t0 - ts) / span
        g = (n - 1) * dt / span
        theta = self._theta.take(i)
        x = theta * g
        order = _series_order(float(np.max(np.abs(x))) if m else 0.0)
        if order is None:
            times = t0[:, None] + np.arange(n) * dt[:, None]
            return self._fan(i, times, r, basis.directions, basis.origin, out)
        phi0 = theta * f0
        s0 = np.sin(phi0)[:, None]
        v0 = (1.0 - np.cos(phi0))[:, None]
        R0, RK, RKK = R0.take(i, axis=0), RK.take(i, axis=0), RKK.take(i, axis=0)  # (m, 9)
        # R_s, R_s K, R_s K^2 from R_i, R_i K, R_i K^2 (K^3 = -K for a unit axis).
        Rs = R0 + s0 * RK + v0 * RKK
        RsK = RK + s0 * RKK - v0 * RK
        RsKK = RKK - s0 * RK - v0 * RKK
        # C_p, the matrix of u^p: x^p / p! with the signs of sin (odd p) and 1 - cos (even p > 0).
        C = np.empty((m, order + 1, 9))
        C[:, 0] = Rs
        coef = np.ones(m)
        for p in range(1, order + 1):
            coef = coef * x / p
            sign = 1.0 if p % 4 in (1, 2) else -1.0
            np.multiply((sign * coef)[:, None], RsK if p % 2 else RsKK, out=C[:, p])
        C = C.reshape(m, order + 1, 3, 3)
        # (m, 3, 3 (P + 1)): row c holds C_p[c, :] for p = 0..P, against basis rows u^p d_k.
        G = C.transpose(0, 2, 1, 3).reshape(3 * m, 3 * (order + 1))
        H = np.einsum("mpcj,j->mcp", C, basis.origin)  # (m, 3, P + 1): C_p tau
        H[:, :, 0] += p0.take(i, axis=0) + f0[:, None] * dp.take(i, axis=0)
        H[:, :, 1] += g[:, None] * dp.take(i, axis=0)
        E, F = basis.powers(order, n)
        A = np.empty((3 * m, n))
        rows = 3 * max(1, _GEMM_SIZE // (3 * E.size))
        for lo in range(0, 3 * m, rows):
            np.matmul(G[lo:lo + rows], E, out=A[lo:lo + rows])
        A = A.reshape(m, 3, n)
        A *= r[:, None, :]
        res = np.matmul(H, F, out=out)
        res += A
        return res

    def _fan(self, i: np.ndarray, times: np.ndarray, r: np.ndarray, D: np.ndarray, tau: np.ndarray,
             out: np.ndarray | None = None) -> np.ndarray:
        """(m, 3, n) base-frame points of m scans' beams at times (m, n), each scan with the
        tables of its interval i (m,): R(f) q + p_i + f dp_i, q = r d + tau the tool-frame point,
        R(f) = R_i + sin(f theta_i) R_i K_i + (1 - cos(f theta_i)) R_i K_i^2 (module docstring),
        as one (3, 11) x (11, n) product per scan: [R_i, R_i K_i, R_i K_i^2, dp_i, p_i] times
        the rows [q, sin q, (1 - cos) q, f, 1]. Written into ``out`` if given."""
        st = self.stamps_s
        m, n = times.shape
        ts = st.take(i)
        # Row-major over (row, scan, beam): every elementwise pass runs along whole (m, n) planes.
        W = np.empty((11, m, n))
        f = W[9]
        np.subtract(times, ts[:, None], out=f)
        f /= (st.take(i + 1) - ts)[:, None]
        phi = f * self._theta.take(i)[:, None]  # (m, n) rad
        q = W[0:3]
        np.multiply(r, D[:, None, :], out=q)
        q += tau[:, None, None]
        np.multiply(q, np.sin(phi), out=W[3:6])
        vers = np.cos(phi, out=phi)
        np.subtract(1.0, vers, out=vers)
        np.multiply(q, vers, out=W[6:9])
        W[10] = 1.0
        return np.matmul(self._fan_tables.take(i, axis=0), W.transpose(1, 0, 2), out=out)

    def _passes(self, q: np.ndarray, emit) -> tuple[np.ndarray, np.ndarray]:
        """(ok (N,), reason (N,)) of times q, calling emit(slice, (n, 9) rotations, (n, 3)
        positions) for each pass of at most _CHUNK of them."""
        ok = np.empty(q.size, dtype=bool)
        reason = np.empty(q.size, dtype=_REASON_DTYPE)
        for lo in range(0, q.size, _CHUNK):
            part = slice(lo, lo + _CHUNK)
            i, f, ok[part], reason[part] = self._locate(q[part])
            emit(part, *self._interpolate(i, f))
        return ok, reason

    @staticmethod
    def _times(times_s) -> np.ndarray:
        q = np.asarray(times_s, dtype=float).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            raise CalibrationError(f"pose track: asked time {int(bad[0])} is not finite ({q[bad[0]]})")
        return q

    def _locate(self, q: np.ndarray):
        """(interval i (n,) int, fraction f (n,) in [0, 1], ok (n,), reason (n,)) of finite times."""
        t = self.stamps_s
        # Interval i holds stamps[i] <= q < stamps[i+1]; the last stamp belongs to the last interval.
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, t.size - 2)
        t0, t1 = t.take(i), t.take(i + 1)
        before = q < t[0]
        after = q > t[-1]
        gap = self._gap.take(i) & ~before & ~after & (q != t0) & (q != t1)
        ok = ~(before | after | gap)
        reason = np.full(q.size, "", dtype=_REASON_DTYPE)
        reason[before] = "before_stream"
        reason[after] = "after_stream"
        reason[gap] = "gap"
        return i, (q - t0) / (t1 - t0), ok, reason

    def _interpolate(self, i: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((N, 9) row-major rotations, (N, 3) positions mm) at fraction f of intervals i."""
        R0, RK, RKK, p0, dp, theta = self._tables
        a = f * theta.take(i)
        # In place on gathered rows (take is twice as fast as fancy indexing): each pass over
        # (N, 9) arrays costs about as much as the trigonometry.
        rot = RK.take(i, axis=0)
        rot *= np.sin(a)[:, None]
        tmp = RKK.take(i, axis=0)
        tmp *= (1.0 - np.cos(a))[:, None]
        rot += tmp
        rot += R0.take(i, axis=0)
        pos = dp.take(i, axis=0)
        pos *= f[:, None]
        pos += p0.take(i, axis=0)
        return rot, pos


def _interval_tables(T: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per interval i of a (M, 4, 4) stream (M - 1 of them): R_i, R_i K_i and R_i K_i^2 as
    (M - 1, 9) row-major rows, p_i and p_i+1 - p_i (M - 1, 3) mm, theta_i (M - 1,) rad."""
    n = T.shape[0] - 1
    rot = Rotation.from_matrix(T[:, :3, :3])
    rotvec = (rot[:-1].inv() * rot[1:]).as_rotvec()  # (n, 3) log(R_i^T R_i+1), rad
    theta = np.linalg.norm(rotvec, axis=1)
    axis = np.divide(rotvec, theta[:, None], out=np.zeros_like(rotvec), where=theta[:, None] > 0)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    R0 = rot[:-1].as_matrix()  # orthonormalised, as Slerp uses them
    RK = R0 @ K
    xyz = T[:, :3, 3]
    return (R0.reshape(n, 9), RK.reshape(n, 9), (RK @ K).reshape(n, 9),
            xyz[:-1].copy(), xyz[1:] - xyz[:-1], theta)


# Largest matrix product (rows x inner x columns) _scan_fan hands to BLAS at once: beyond about
# 1e6 OpenBLAS splits a product over threads, which on a loaded machine costs several times the
# CPU time it saves (measured: 40 scans at once ran 8x slower than 32).
_GEMM_SIZE = 900_000
#: The rotation over a scan, rad, up to which _scan_fan sums series (beyond it, sin and cos per beam).
_SERIES_RAD = 0.5
# The largest series term left out, rad: below 1e-15 mm at 10 m.
_SERIES_CUT = 1e-16


def _series_order(x: float) -> int | None:
    """The highest power of the series of sin and 1 - cos in u x (u in [0, 1]) that _scan_fan
    needs for x (rad), the first term left out being below _SERIES_CUT; None beyond _SERIES_RAD."""
    if not x <= _SERIES_RAD:
        return None
    term, p = x, 1
    while term * x / (p + 1) > _SERIES_CUT:
        p += 1
        term = term * x / p
    return max(p, 1)


class _FanBasis:
    """A fan's fixed rows for _scan_fan: directions (3, n) and origin (3,) (tool frame, mm),
    and per series order P the (3 (P + 1), n) rows u^p d_k and the (P + 1, n) rows u^p."""

    def __init__(self, directions: np.ndarray, origin: np.ndarray):
        self.directions = directions
        self.origin = origin
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def powers(self, order: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        if order not in self._cache:
            u = np.arange(n) / max(n - 1, 1)
            F = u[None, :] ** np.arange(order + 1)[:, None]  # (P + 1, n)
            E = (F[:, None, :] * self.directions[None]).reshape(3 * (order + 1), n)
            self._cache[order] = (E, F)
        return self._cache[order]


def _fan_args(t0_s, dt_s, ranges_mm, directions, origin_mm):
    """apply_fans' arguments as float arrays of checked shapes; CalibrationError names the bad one."""
    t0 = np.asarray(t0_s, dtype=float).reshape(-1)
    dt = np.asarray(dt_s, dtype=float).reshape(-1)
    r = np.asarray(ranges_mm, dtype=float)
    D = np.asarray(directions, dtype=float)
    tau = np.asarray(origin_mm, dtype=float).reshape(-1)
    S = t0.size
    if dt.shape != (S,):
        raise CalibrationError(f"pose track: dt_s has shape {dt.shape}, needs ({S},)")
    if r.ndim != 2 or r.shape[0] != S:
        raise CalibrationError(f"pose track: ranges_mm has shape {r.shape}, needs ({S}, n)")
    if D.shape != (3, r.shape[1]):
        raise CalibrationError(f"pose track: directions has shape {D.shape}, needs (3, {r.shape[1]})")
    if tau.shape != (3,):
        raise CalibrationError(f"pose track: origin_mm has shape {tau.shape}, needs (3,)")
    for name, v in (("t0_s", t0), ("dt_s", dt), ("ranges_mm", r), ("directions", D), ("origin_mm", tau)):
        if not np.all(np.isfinite(v)):
            raise CalibrationError(f"pose track: {name} holds a value that is not finite")
    if np.any(dt < 0):
        raise CalibrationError("pose track: dt_s holds a negative beam spacing")
    return t0, dt, r, D, tau


def apply_fans_by_beam(track, t0_s, dt_s, ranges_mm, directions, origin_mm) -> FanPoints:
    """PoseTrack.apply_fans for any track: every beam through ``track.apply(times_s,
    points_tool_mm) -> TrackPoints`` where the track has it, else through ``track.at(times_s)
    -> TrackPoses`` and the product. Same arguments and result as PoseTrack.apply_fans."""
    t0, dt, r, D, tau = _fan_args(t0_s, dt_s, ranges_mm, directions, origin_mm)
    S, n = r.shape
    out = np.full((S, n, 3), np.nan)
    ok = np.ones(S, dtype=bool)
    reason = np.full(S, "", dtype=_REASON_DTYPE)
    if S == 0 or n == 0:
        return FanPoints(out, ok, reason)
    times = (t0[:, None] + np.arange(n) * dt[:, None]).reshape(-1)
    q = (r[:, None, :] * D[None] + tau[None, :, None]).transpose(0, 2, 1).reshape(-1, 3)  # (S n, 3) tool frame
    apply = getattr(track, "apply", None)
    if apply is not None:
        mapped = apply(times, q)
        points, beam_ok, beam_reason = mapped.points_mm, mapped.ok, mapped.reason
    else:
        poses = track.at(times)
        T = poses.T_base_tool
        points = np.einsum("nij,nj->ni", T[:, :3, :3], q) + T[:, :3, 3]
        beam_ok, beam_reason = np.asarray(poses.ok, dtype=bool), np.asarray(poses.reason, dtype=_REASON_DTYPE)
    beam_ok = beam_ok.reshape(S, n)
    ok[:] = beam_ok.all(axis=1)
    first = np.argmin(beam_ok, axis=1)
    reason[:] = np.where(ok, "", beam_reason.reshape(S, n)[np.arange(S), first])
    out[ok] = points.reshape(S, n, 3)[ok]
    return FanPoints(out, ok, reason)


# ----------------------------------------------------------------------------- planned motion


class PlanError(CalibrationError):
    """A planned motion that cannot be followed; ``field`` names the segment's field
    ("segments[2].start_s"), ``reason`` says what is wrong."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"planned motion: {field}: {reason}")


def trapezoid(length_mm, speed_mm_s, accel_mm_s2) -> tuple[np.ndarray, np.ndarray]:
    """(peak speed mm/s, duration s), each (S,), of MoveLs of (S,) lengths (mm > 0) to a stop:
    accelerate at accel_mm_s2 to speed_mm_s, cruise, decelerate at accel_mm_s2 (a line too short
    to reach the speed is a triangle, peak sqrt(a L)); speed and acceleration (S,) or scalars."""
    L = np.asarray(length_mm, dtype=float)
    v, a = np.asarray(speed_mm_s, dtype=float), np.asarray(accel_mm_s2, dtype=float)
    peak = np.minimum(v, np.sqrt(a * L))
    return peak, L / peak + peak / a


def trapezoid_distance(tau_s, length_mm, peak_mm_s, accel_mm_s2, duration_s) -> np.ndarray:
    """(N,) distance travelled, mm, at times tau_s (N,) after the start of MoveLs with trapezoid()'s
    profile (lengths, peaks, durations (N,) or scalars; accel_mm_s2 (N,) or a scalar);
    clipped to 0 before the start and to the length after the end."""
    tau = np.asarray(tau_s, dtype=float)
    L, v, T, a = (np.asarray(x, dtype=float) for x in (length_mm, peak_mm_s, duration_s, accel_mm_s2))
    ta = v / a
    s = np.where(tau < ta, 0.5 * a * tau**2,
                 np.where(tau > T - ta, L - 0.5 * a * (T - tau) ** 2, 0.5 * a * ta**2 + v * (tau - ta)))
    return np.clip(np.where(tau <= 0.0, 0.0, np.where(tau >= T, L, s)), 0.0, L)


@dataclass(frozen=True, eq=False)
class PlannedSegment:
    """One planned MoveL to a stop (a fine point).

    T_from, T_to: (4, 4) flange poses T_base_tool at its start and end, base frame, mm.
    start_s:      host time the move starts, on the pose clock, s.
    speed_mm_s:   programmed TCP speed, mm/s > 0.
    accel_mm_s2:  acceleration and deceleration, mm/s^2 > 0.
    ramp_mm:      no pose within this planned distance of either end (mm >= 0; "ramp"): where
                  the acceleration is a guess, the plan does not vouch for the time law.
    after_gap:    the motion before this segment is unknown: it need not start where the one
                  before it ended, and between the two there is no pose ("gap").
    start_sd_s:   sd of start_s where it was measured, s (None: not stated); informational.
    """

    T_from: np.ndarray
    T_to: np.ndarray
    start_s: float
    speed_mm_s: float
    accel_mm_s2: float
    ramp_mm: float = 0.0
    after_gap: bool = False
    start_sd_s: float | None = None


# A segment must start where the one before it ended (mm, rad): the plan says nothing of how
# the robot got from one place to another.
_JOIN_MM = 1e-3
_JOIN_RAD = 1e-6
# A segment may start this much before the one before it ends (s): the rounding of start times
# written back to back.
_JOIN_S = 1e-9


class PlannedTrack:
    """The flange pose at any time of a planned sequence of straight MoveLs, and nowhere else.

    segments: PlannedSegment, in time order, each starting where the one before it ended (unless
    after_gap) and no earlier than its end. Along a segment the position moves by trapezoid()'s
    profile and the orientation turns with the distance travelled (slerp from T_from to T_to);
    between segments the flange stands at the last end, and before a segment after_gap there is
    no pose ("gap"); within ramp_mm of a segment's ends neither ("ramp"). Outside [first start,
    last end] there is no pose ("before_stream" / "after_stream", as PoseTrack's refusals: the
    plan is this track's stream). Same interface as PoseTrack: span_s, at, apply, apply_fans; pose_source "planned".
    Raises PlanError naming the segment field that cannot be followed.
    """

    pose_source = "planned"

    def __init__(self, segments):
        segments = tuple(segments)
        if not segments:
            raise PlanError("segments", "empty; a planned motion needs at least one segment")
        poses = []
        for j, seg in enumerate(segments):
            for name in ("T_from", "T_to"):
                T = np.asarray(getattr(seg, name), dtype=float)
                if T.shape != (4, 4) or not is_rigid(T):
                    raise PlanError(f"segments[{j}].{_FIELD[name]}", "is not a finite (4, 4) rigid transform")
                poses.append(T)
            for name in ("speed_mm_s", "accel_mm_s2"):
                v = float(getattr(seg, name))
                if not (np.isfinite(v) and v > 0):
                    raise PlanError(f"segments[{j}].{name}", f"{v!r} is not a finite number > 0")
            ramp = float(getattr(seg, "ramp_mm", 0.0))
            if not (np.isfinite(ramp) and ramp >= 0):
                raise PlanError(f"segments[{j}].ramp_mm", f"{ramp!r} is not a finite distance >= 0 mm")
            if not np.isfinite(float(seg.start_s)):
                raise PlanError(f"segments[{j}].start_s", f"{seg.start_s!r} is not finite")
        W = np.stack(poses)  # (2 S, 4, 4): from_0, to_0, from_1, to_1, ...
        length = np.linalg.norm(W[1::2, :3, 3] - W[0::2, :3, 3], axis=1)
        short = np.flatnonzero(length < 1e-6)
        if short.size:
            raise PlanError(f"segments[{int(short[0])}].to", "is where the segment starts; a MoveL needs a length > 0 mm")
        start = np.array([float(s.start_s) for s in segments])
        speed = np.array([float(s.speed_mm_s) for s in segments])
        accel = np.array([float(s.accel_mm_s2) for s in segments])
        peak, dur = trapezoid(length, speed, accel)
        after_gap = np.array([bool(getattr(s, "after_gap", False)) for s in segments])
        after_gap[0] = False
        for j in range(1, len(segments)):
            if start[j] < start[j - 1] + dur[j - 1] - _JOIN_S:
                raise PlanError(f"segments[{j}].start_s", f"{start[j]!r} s is before segment {j - 1} ends "
                                f"({start[j - 1] + dur[j - 1]!r} s)")
            if after_gap[j]:
                continue
            step = np.linalg.norm(W[2 * j, :3, 3] - W[2 * j - 1, :3, 3])
            turn = np.linalg.norm(Rotation.from_matrix(W[2 * j - 1, :3, :3].T @ W[2 * j, :3, :3]).as_rotvec())
            if step > _JOIN_MM or turn > _JOIN_RAD:
                raise PlanError(f"segments[{j}].from", f"is {step:.3g} mm and {turn:.3g} rad from where segment "
                                f"{j - 1} ends; the plan must be continuous")
        self.segments = segments
        self._start, self._length, self._peak, self._dur, self._accel = start, length, peak, dur, accel
        self._ramp = np.array([float(getattr(s, "ramp_mm", 0.0)) for s in segments])
        # (S,) the next segment follows a gap: standing after this one's end is not known
        self._gap_after = np.append(after_gap[1:], False)
        # Path parameter x: 2 j + s / L_j along segment j, 2 j + 1 standing at its end; the
        # waypoint track interpolates the poses W at the integers as the stream's track does.
        self._path = PoseTrack(np.arange(W.shape[0], dtype=float), W, max_gap_s=1.5)

    @property
    def span_s(self) -> tuple[float, float]:
        """(start of the first segment, end of the last), s."""
        return float(self._start[0]), float(self._start[-1] + self._dur[-1])

    def segment_at(self, times_s) -> np.ndarray:
        """(N,) index of the segment under way at each time (its start and end included; at a
        time that ends one and starts the next, the next), -1 where none is."""
        t = PoseTrack._times(times_s)
        j = np.clip(np.searchsorted(self._start, t, side="right") - 1, 0, self._start.size - 1)
        tau = t - self._start[j]
        return np.where((tau >= 0.0) & (tau <= self._dur[j]), j, -1)

    def at(self, times_s) -> TrackPoses:
        """Poses at (N,) times on the pose clock, s (see TrackPoses)."""
        x, ok, reason = self._parameter(times_s)
        poses = self._path.at(x)
        T = poses.T_base_tool
        T[~ok] = np.nan
        return TrackPoses(T, ok, reason)

    def apply(self, times_s, points_tool_mm) -> TrackPoints:
        """As PoseTrack.apply: tool-frame points (N, 3) mm, each at its own time, into the base frame."""
        x, ok, reason = self._parameter(times_s)
        mapped = self._path.apply(x, points_tool_mm)
        points = mapped.points_mm
        points[~ok] = np.nan
        return TrackPoints(points, ok, reason)

    def apply_fans(self, t0_s, dt_s, ranges_mm, directions, origin_mm) -> FanPoints:
        """As PoseTrack.apply_fans. A scan whose beams all lie where the path parameter is
        linear in time (cruising on one segment, or standing between two) is its waypoint
        track's fan at that parameter rate; the others (on a ramp, across a phase) go beam by
        beam."""
        t0, dt, r, D, tau = _fan_args(t0_s, dt_s, ranges_mm, directions, origin_mm)
        S, n = r.shape
        if S == 0 or n == 0:
            return apply_fans_by_beam(self, t0, dt, r, D, tau)
        tl = t0 + (n - 1) * dt
        start, dur = self._start, self._dur
        j = np.clip(np.searchsorted(start, t0, side="right") - 1, 0, start.size - 1)
        a, b = t0 - start[j], tl - start[j]
        ramp = self._peak[j] / self._accel[j]
        cruising = (a >= ramp) & (b <= dur[j] - ramp)
        end = np.append(start[1:], np.inf)[j]  # the next segment's start
        standing = (a > dur[j]) & (tl < end) & (j < start.size - 1) & ~self._gap_after[j]
        _, first_ok, _ = self._parameter(t0)
        _, last_ok, _ = self._parameter(tl)
        linear = np.flatnonzero((t0 >= start[0]) & (cruising | standing) & first_ok & last_ok)
        other = np.setdiff1d(np.arange(S), linear)
        out = np.empty((S, n, 3))
        ok = np.ones(S, dtype=bool)
        reason = np.full(S, "", dtype=_REASON_DTYPE)
        if linear.size:
            x0, _, _ = self._parameter(t0[linear])
            rate = np.where(cruising[linear], self._peak[j[linear]] / self._length[j[linear]], 0.0)  # per s
            res = self._path.apply_fans(x0, rate * dt[linear], r[linear], D, tau)
            out[linear], ok[linear], reason[linear] = res.points_mm, res.ok, res.reason
        if other.size:
            res = apply_fans_by_beam(self, t0[other], dt[other], r[other], D, tau)
            out[other], ok[other], reason[other] = res.points_mm, res.ok, res.reason
        return FanPoints(out, ok, reason)

    def _parameter(self, times_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((N,) path parameter, (N,) ok, (N,) reason) of times."""
        t = PoseTrack._times(times_s)
        j = np.clip(np.searchsorted(self._start, t, side="right") - 1, 0, self._start.size - 1)
        tau = t - self._start[j]
        L = self._length[j]
        s = trapezoid_distance(tau, L, self._peak[j], self._accel[j], self._dur[j])
        moving = tau <= self._dur[j]
        x = np.where(moving, 2.0 * j + s / L, 2.0 * j + 1.0)
        lo, hi = self.span_s
        before, after = t < lo, t > hi
        inside = ~(before | after)
        ramp = inside & moving & ((s < self._ramp[j]) | (s > L - self._ramp[j]))
        gap = inside & ~moving & self._gap_after[j]
        bad = before | after | ramp | gap
        x = np.where(bad, 0.0, x)
        reason = np.full(t.size, "", dtype=_REASON_DTYPE)
        reason[before] = "before_stream"
        reason[after] = "after_stream"
        reason[ramp] = "ramp"
        reason[gap] = "gap"
        return x, ~bad, reason


_FIELD = {"T_from": "from", "T_to": "to"}


def track_of(sweep, max_gap_s: float | None = None) -> PoseTrack | PlannedTrack:
    """The poses of a sweep (cellcal.sweep.Sweep): its pose stream (PoseTrack with max_gap_s)
    when poses.jsonl holds poses, else the planned motion of sweep.json's "motion"
    (PlannedTrack; ``sweep.planned_motion``), else CalibrationError naming the sweep."""
    stamps = np.asarray(sweep.pose_stamps_s)
    if stamps.size:
        return PoseTrack(stamps, sweep.T_base_tool, max_gap_s=max_gap_s)
    plan = getattr(sweep, "planned_motion", None)
    if plan:
        return PlannedTrack(plan)
    where = getattr(sweep, "path", None) or "in memory"
    raise CalibrationError(f"sweep {where}: poses.jsonl holds no poses and sweep.json no planned motion "
                           '("motion": {"source": "planned", ...}); there is no pose for any scan')
