"""Point clouds of a sweep in the robot's base frame (docs/protocols/moving-scans.md).

Each beam with a return is mapped with the tool pose at its own time::

    t_beam   = scan_stamp_s + i * beam_dt_s + time_offset_s        (pose clock, s)
    p_base   = T_base_tool(t_beam) @ T_tool_lidar @ p_lidar           (mm)

``T_base_tool(t)`` comes from the sweep's pose stream through cellcal.trajectory.PoseTrack
(position linear, orientation slerp, never extrapolated), or where the sweep has no stream from
its planned motion (cellcal.trajectory.PlannedTrack; the cloud says which in pose_source). A
scan with any beam outside the track (before or after the stream, or in a gap) is dropped whole
and counted by reason: a scan half mapped would put a partial, differently timed line into the
cloud.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from cellcal.geometry import is_rigid
from cellcal.trajectory import apply_fans_by_beam, track_of

__all__ = ["Cloud", "build_cloud"]

# Beams mapped at once: the (S, n, 3) working arrays of a run stay within a few MB.
_CHUNK_BEAMS = 1 << 16


@dataclass(frozen=True, eq=False)
class Cloud:
    """Base-frame points of a sweep, one row per beam with a return, in scan then beam order.

    points_mm:     (K, 3) float64, base frame, mm.
    stamp_s:       (K,) float64, the beam's time on the pose clock, s.
    scan_index:    (K,) int64, the sweep scan's ``index``.
    beam_index:    (K,) int64, beam number within its scan (0 = the scan's first beam).
    rssi:          (K,) float64, the device's echo strength; NaN where the scan has none.
    scans_used:    scans mapped (all their beams inside the pose track), those without a return
                   included.
    scans_dropped: {reason: count} of scans left out whole; reasons are PoseTrack's
                   ("before_stream", "after_stream", "gap").
    time_offset_s: the offset added to the scan clock to reach the pose clock, s.
    pose_source:   where the poses came from: "stream" (the controller's measured poses),
                   "planned" (the planned motion, sweep.json's "motion"), or "given" (a track
                   of the caller's that does not say).
    """

    points_mm: np.ndarray
    stamp_s: np.ndarray
    scan_index: np.ndarray
    beam_index: np.ndarray
    rssi: np.ndarray
    scans_used: int
    scans_dropped: dict[str, int] = field(default_factory=dict)
    time_offset_s: float = 0.0
    pose_source: str = "stream"

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])


@dataclass
class _Parts:
    points: list = field(default_factory=list)
    stamps: list = field(default_factory=list)
    scans: list = field(default_factory=list)
    beams: list = field(default_factory=list)
    rssi: list = field(default_factory=list)
    used: int = 0
    dropped: dict = field(default_factory=dict)


def build_cloud(sweep, T_tool_lidar, time_offset_s: float = 0.0, *, max_gap_s: float | None = None,
                track=None) -> Cloud:
    """The base-frame cloud of ``sweep`` (a cellcal.sweep.Sweep) with the calibration
    ``T_tool_lidar`` ((4, 4), mm) and the scan-to-pose clock offset ``time_offset_s`` (s).

    ``track``: where the poses come from, any object with ``.at(times_s) -> TrackPoses`` and
    ``.span_s`` (PoseTrack, PlannedTrack: their apply_fans maps the scans fast); None takes
    ``track_of(sweep, max_gap_s)`` (the pose stream, else sweep.json's planned motion;
    ``max_gap_s`` is PoseTrack's, None: 3 x the median pose period). Raises ValueError for a
    calibration that is not a finite rigid transform, an offset that is not finite, or a
    max_gap_s given beside a track (the track has its own); CalibrationError for a sweep with
    neither poses nor a plan.
    """
    X = np.asarray(T_tool_lidar, dtype=float)
    if X.shape != (4, 4) or not is_rigid(X):
        raise ValueError(f"T_tool_lidar is not a finite (4, 4) rigid transform: {X.tolist()}")
    offset = float(time_offset_s)
    if not math.isfinite(offset):
        raise ValueError(f"time_offset_s {time_offset_s!r} is not finite")
    if track is None:
        track = track_of(sweep, max_gap_s)
    elif max_gap_s is not None:
        raise ValueError("max_gap_s is given with a track: the track has its own")
    fans = getattr(track, "apply_fans", None) or partial(apply_fans_by_beam, track)
    parts = _Parts()
    for run in _fan_runs(sweep.scans):
        _map_run(run, fans, X, offset, parts)
    if parts.points:
        cat = np.concatenate
        points, stamps = cat(parts.points), cat(parts.stamps)
        scans, beams, rssi = cat(parts.scans), cat(parts.beams), cat(parts.rssi)
    else:
        points, stamps = np.zeros((0, 3)), np.zeros(0)
        scans, beams, rssi = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    return Cloud(points, stamps, scans, beams, rssi, parts.used, dict(sorted(parts.dropped.items())), offset,
                 str(getattr(track, "pose_source", "given")))


def _fan_runs(scans):
    """Consecutive scans sharing one beam fan (count, start, step), cut so that a run holds at
    most _CHUNK_BEAMS beams: each run is mapped with one set of beam directions."""
    run: list = []
    key = None
    beams = 0
    for s in scans:
        sc = s.scan
        k = (sc.n_beams, sc.start_angle_rad, sc.step_rad)
        if run and (k != key or beams + sc.n_beams > _CHUNK_BEAMS):
            yield run
            run, beams = [], 0
        key = k
        run.append(s)
        beams += sc.n_beams
    if run:
        yield run


def _map_run(run, fans, X: np.ndarray, offset: float, parts: _Parts) -> None:
    """Map one run of same-fan scans into ``parts``, in scan then beam order, through
    ``fans`` (a track's apply_fans)."""
    first = run[0].scan
    n = first.n_beams
    S = len(run)
    if n == 0:
        parts.used += S
        return
    ranges = np.stack([s.scan.ranges_mm for s in run])  # (S, n) mm
    valid = np.isfinite(ranges) & (ranges > 0)
    t0 = np.fromiter((s.scan_stamp_s for s in run), dtype=float, count=S) + offset
    dt = np.fromiter((s.beam_dt_s for s in run), dtype=float, count=S)
    # Each beam's tool-frame point is r * a[:, k] + tau: the lidar points have z = 0.
    a = X[:3, :2] @ first.directions().T  # (3, n)
    mapped = fans(t0, dt, np.where(valid, ranges, 0.0), a, X[:3, 3])
    for reason in mapped.reason[~mapped.ok]:
        parts.dropped[str(reason)] = parts.dropped.get(str(reason), 0) + 1
    parts.used += int(mapped.ok.sum())
    keep = valid & mapped.ok[:, None]
    count = int(keep.sum())
    if not count:
        return
    k = np.arange(n)
    points = np.empty((count, 3))
    stamps = t0[:, None] + k * dt[:, None]  # (S, n) s
    idx = np.fromiter((s.index for s in run), dtype=np.int64, count=S)
    if count == keep.size:  # every beam returned: no selection
        for c in range(3):
            points[:, c] = mapped.points_mm[..., c].reshape(-1)
        parts.stamps.append(stamps.reshape(-1))
        parts.beams.append(np.tile(k, S))
        parts.rssi.append(_rssi(run, n).reshape(-1))
    else:
        for c in range(3):
            points[:, c] = mapped.points_mm[..., c][keep]
        parts.stamps.append(stamps[keep])
        parts.beams.append(np.broadcast_to(k, (S, n))[keep])
        parts.rssi.append(_rssi(run, n)[keep])
    parts.points.append(points)
    parts.scans.append(np.repeat(idx, keep.sum(axis=1)))


def _rssi(run, n: int) -> np.ndarray:
    """(S, n) echo strengths of a run; NaN rows for scans without them."""
    out = np.full((len(run), n), np.nan)
    for j, s in enumerate(run):
        if s.scan.rssi is not None:
            out[j] = s.scan.rssi
    return out
