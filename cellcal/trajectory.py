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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.errors import CalibrationError

__all__ = ["PoseTrack", "TrackPoses", "TrackPoints", "REASONS", "GAP_PERIODS"]

#: Why a time gets no pose ("" = it has one).
REASONS = ("", "before_stream", "after_stream", "gap")
#: The default max_gap_s, in median pose periods.
GAP_PERIODS = 3.0
_REASON_DTYPE = "<U13"
# Times per pass: the (n, 9) temporaries of a pass stay in a core's cache, which takes a third
# off the CPU time of 500k times against one pass over all of them.
_CHUNK = 8192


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
