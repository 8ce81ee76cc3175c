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
                   "planned" (the planned motion, sweep.json's "motion"), "given" (a track of
                   the caller's that does not say), or "unknown" (a cloud made elsewhere, e.g.
                   read from a file that does not record it).
    """

    points_mm: np.ndarray
    stamp_s: np.ndarray
    scan_index: np.ndarray
    beam_index: np.ndarray
    rssi: np.ndarray
    scans_used: int
    scans_dropped: dict[str, int] = field(default_factory=dict)
    time_offset_s: float = 0.0
    pose_source: str = "unknown"

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])


class _Out:
    """The cloud's arrays, allocated once for the most points the sweep can give (its returns)
    and filled run by run, in scan then beam order; ``fill`` points are written."""

    def __init__(self, capacity: int):
        self.points = np.empty((capacity, 3))
        self.stamps = np.empty(capacity)
        self.scans = np.empty(capacity, dtype=np.int64)
        self.beams = np.empty(capacity, dtype=np.int64)
        self.rssi = np.empty(capacity)
        self.fill = 0
        self.used = 0
        self.dropped: dict[str, int] = {}

    def arrays(self) -> tuple[np.ndarray, ...]:
        """(points, stamps, scans, beams, rssi) of the points written (views where most were)."""
        n = self.fill
        full = (self.points, self.stamps, self.scans, self.beams, self.rssi)
        # Scans dropped leave room unused: copy out when that is more than a tenth.
        return tuple(a[:n] if n * 10 >= 9 * len(self.stamps) else a[:n].copy() for a in full)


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
    runs = []
    for run in _fan_runs(sweep.scans):
        ranges = np.stack([s.scan.ranges_mm for s in run]) if run[0].scan.n_beams else np.zeros((len(run), 0))
        valid = np.isfinite(ranges) & (ranges > 0)
        runs.append((run, ranges, valid))
    out = _Out(sum(int(np.count_nonzero(v)) for _, _, v in runs))
    for run, ranges, valid in runs:
        _map_run(run, ranges, valid, fans, X, offset, out)
    return Cloud(*out.arrays(), out.used, dict(sorted(out.dropped.items())), offset,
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


def _map_run(run, ranges: np.ndarray, valid: np.ndarray, fans, X: np.ndarray, offset: float, out: _Out) -> None:
    """Map one run of same-fan scans (ranges (S, n) mm, valid (S, n) their returns) into
    ``out``, in scan then beam order, through ``fans`` (a track's apply_fans)."""
    first = run[0].scan
    S, n = ranges.shape
    if n == 0:
        out.used += S
        return
    t0 = np.fromiter((s.scan_stamp_s for s in run), dtype=float, count=S) + offset
    dt = np.fromiter((s.beam_dt_s for s in run), dtype=float, count=S)
    # Each beam's tool-frame point is r * a[:, k] + tau: the lidar points have z = 0.
    a = X[:3, :2] @ first.directions().T  # (3, n)
    mapped = fans(t0, dt, np.where(valid, ranges, 0.0), a, X[:3, 3])
    for reason in mapped.reason[~mapped.ok]:
        out.dropped[str(reason)] = out.dropped.get(str(reason), 0) + 1
    out.used += int(mapped.ok.sum())
    keep = valid & mapped.ok[:, None]
    count = int(np.count_nonzero(keep))
    if not count:
        return
    k = np.arange(n)
    idx = np.fromiter((s.index for s in run), dtype=np.int64, count=S)
    rows = slice(out.fill, out.fill + count)
    out.fill += count
    if count == keep.size:  # every beam returned: no selection
        for c in range(3):
            out.points[rows, c].reshape(S, n)[...] = mapped.points_mm[..., c]
        np.add(t0[:, None], k * dt[:, None], out=out.stamps[rows].reshape(S, n))
        out.beams[rows].reshape(S, n)[...] = k
        out.rssi[rows] = _rssi(run, n).reshape(-1)
        out.scans[rows].reshape(S, n)[...] = idx[:, None]
        return
    # Gathers by flat index, over the kept beams only (a nozzle returns a third of them).
    flat = np.flatnonzero(keep)  # scan then beam order
    scan, beam = np.divmod(flat, n)
    out.stamps[rows] = t0.take(scan) + beam * dt.take(scan)
    out.beams[rows] = beam
    out.scans[rows] = idx.take(scan)
    out.rssi[rows] = _rssi(run, n).reshape(-1).take(flat)
    # mapped.points_mm is a view of an (S, 3, n) array: component c of beam (s, k) at
    # s 3n + c n + k = flat + 2 n s + c n.
    base = mapped.points_mm.transpose(0, 2, 1)
    where = flat + 2 * n * scan if base.flags.c_contiguous else None
    for c in range(3):
        out.points[rows, c] = (base.reshape(-1).take(where + c * n) if where is not None
                               else mapped.points_mm[..., c].reshape(-1).take(flat))


def _rssi(run, n: int) -> np.ndarray:
    """(S, n) echo strengths of a run; NaN rows for scans without them."""
    out = np.full((len(run), n), np.nan)
    for j, s in enumerate(run):
        if s.scan.rssi is not None:
            out[j] = s.scan.rssi
    return out
