"""The flange's pose at any time inside a controller's pose stream, and nowhere else.

A pose stream is (M,) stamps (s, strictly increasing, the controller's measurement times on the
host clock) with (M, 4, 4) poses T_base_tool (mm). Between two neighbouring poses the position
is interpolated linearly and the orientation by slerp (scipy.spatial.transform.Slerp): constant
speed and constant rotation rate over one pose period, which a controller streaming at 250 Hz
or more makes exact to well under the scanner's noise on a MoveL (docs/protocols/moving-scans.md).

Time is data (docs/DESIGN.md): a time outside the stream, or inside a gap longer than
``max_gap_s`` (a lost stretch of the stream, where the robot may have done anything), gets no
pose: it is refused with its reason, never extrapolated or bridged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cellcal.errors import CalibrationError

__all__ = ["PoseTrack", "TrackPoses", "REASONS", "GAP_PERIODS"]

#: Why a time gets no pose ("" = it has one).
REASONS = ("", "before_stream", "after_stream", "gap")
#: The default max_gap_s, in median pose periods.
GAP_PERIODS = 3.0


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
                f"pose track: stamp {i} ({t[i]!r} s) does not follow stamp {i - 1} ({t[i - 1]!r} s); "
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
        self._xyz = T[:, :3, 3]
        self._slerp = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))
        self._gap = step > self.max_gap_s  # (M - 1,) intervals not bridged

    @property
    def span_s(self) -> tuple[float, float]:
        """(first, last) stamp, s."""
        return float(self.stamps_s[0]), float(self.stamps_s[-1])

    def at(self, times_s) -> TrackPoses:
        """Poses at (N,) times on the pose clock, s (see TrackPoses). A time exactly on the first
        or last stamp is inside; a time on the stamp that ends a gap is that pose itself."""
        q = np.asarray(times_s, dtype=float).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            raise CalibrationError(f"pose track: asked time {int(bad[0])} is not finite ({q[bad[0]]})")
        t = self.stamps_s
        # Interval i holds stamps[i] <= q < stamps[i+1]; the last stamp belongs to the last interval.
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, t.size - 2)
        before = q < t[0]
        after = q > t[-1]
        on_stamp = (q == t[i]) | (q == t[i + 1])
        gap = self._gap[i] & ~before & ~after & ~on_stamp
        ok = ~(before | after | gap)
        reason = np.full(q.size, "", dtype="<U13")
        reason[before] = "before_stream"
        reason[after] = "after_stream"
        reason[gap] = "gap"

        out = np.full((q.size, 4, 4), np.nan)
        if np.any(ok):
            qi, ii = q[ok], i[ok]
            frac = (qi - t[ii]) / (t[ii + 1] - t[ii])
            xyz = self._xyz[ii] + frac[:, None] * (self._xyz[ii + 1] - self._xyz[ii])
            sel = out[ok]
            sel[:, :3, :3] = self._slerp(qi).as_matrix()
            sel[:, :3, 3] = xyz
            sel[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
            out[ok] = sel
        return TrackPoses(out, ok, reason)
