"""Point clouds of a sweep in the robot's base frame (docs/protocols/moving-scans.md).

Each beam with a return is mapped with the tool pose at its own time::

    t_beam   = scan_stamp_s + i * beam_dt_s + time_offset_s        (pose clock, s)
    p_base   = T_base_tool(t_beam) @ T_tool_lidar @ p_lidar           (mm)

``T_base_tool(t)`` comes from the sweep's pose stream through cellcal.trajectory.PoseTrack
(position linear, orientation slerp, never extrapolated). A scan with any beam outside the
track (before or after the stream, or in a gap) is dropped whole and counted by reason: a
scan half mapped would put a partial, differently timed line into the cloud.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cellcal.geometry import is_rigid
from cellcal.trajectory import PoseTrack

__all__ = ["Cloud", "build_cloud"]

# Beams mapped per PoseTrack call: bounds the (N, 4, 4) pose stack to about 30 MB.
_CHUNK_BEAMS = 1 << 18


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
    """

    points_mm: np.ndarray
    stamp_s: np.ndarray
    scan_index: np.ndarray
    beam_index: np.ndarray
    rssi: np.ndarray
    scans_used: int
    scans_dropped: dict[str, int] = field(default_factory=dict)
    time_offset_s: float = 0.0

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


def build_cloud(sweep, T_tool_lidar, time_offset_s: float = 0.0, *, max_gap_s: float | None = None) -> Cloud:
    """The base-frame cloud of ``sweep`` (a cellcal.sweep.Sweep) with the calibration
    ``T_tool_lidar`` ((4, 4), mm) and the scan-to-pose clock offset ``time_offset_s`` (s).

    ``max_gap_s`` is PoseTrack's (None: 3 x the median pose period). Raises ValueError for a
    calibration that is not a finite rigid transform or an offset that is not finite.
    """
    X = np.asarray(T_tool_lidar, dtype=float)
    if X.shape != (4, 4) or not is_rigid(X):
        raise ValueError(f"T_tool_lidar is not a finite (4, 4) rigid transform: {X.tolist()}")
    offset = float(time_offset_s)
    if not math.isfinite(offset):
        raise ValueError(f"time_offset_s {time_offset_s!r} is not finite")
    track = PoseTrack(sweep.pose_stamps_s, sweep.T_base_tool, max_gap_s=max_gap_s)
    parts = _Parts()
    for run in _fan_runs(sweep.scans):
        _map_run(run, track, X, offset, parts)
    if parts.points:
        cat = np.concatenate
        points, stamps = cat(parts.points), cat(parts.stamps)
        scans, beams, rssi = cat(parts.scans), cat(parts.beams), cat(parts.rssi)
    else:
        points, stamps = np.zeros((0, 3)), np.zeros(0)
        scans, beams, rssi = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    return Cloud(points, stamps, scans, beams, rssi, parts.used, dict(sorted(parts.dropped.items())), offset)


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


def _map_run(run, track: PoseTrack, X: np.ndarray, offset: float, parts: _Parts) -> None:
    """Map one run of same-fan scans into ``parts`` (all beams of all scans at once)."""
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
    # Beam times of the valid beams, and of every scan's first and last beam: a scan is inside
    # the track when its whole span is (a gap is longer than a scan, so it cannot hide between
    # two checked beams), whichever beams returned.
    ask = valid.copy()
    ask[:, 0] = True
    ask[:, -1] = True
    si, bi = np.nonzero(ask)  # row-major: scan then beam order
    times = t0[si] + bi * dt[si]
    poses = track.at(times)
    bad = ~poses.ok
    if bad.any():
        bad_scans = np.zeros(S, dtype=bool)
        bad_scans[si[bad]] = True
        # The reason of a scan is that of its first beam off the track.
        first_bad = np.flatnonzero(bad)
        _, where = np.unique(si[first_bad], return_index=True)
        for r in poses.reason[first_bad[where]]:
            parts.dropped[str(r)] = parts.dropped.get(str(r), 0) + 1
    else:
        bad_scans = None
    keep = valid[si, bi]
    if bad_scans is not None:
        keep &= ~bad_scans[si]
    parts.used += S - (0 if bad_scans is None else int(bad_scans.sum()))
    if not keep.any():
        return
    si, bi, times = si[keep], bi[keep], times[keep]
    T = poses.T_base_tool[keep]
    d = first.directions()  # (n, 2) unit, lidar x-y plane
    r = ranges[si, bi]
    # p_tool = R_tl[:, :2] @ (r * d) + t_tl: the lidar points have z = 0.
    p_tool = (r[:, None] * d[bi]) @ X[:3, :2].T + X[:3, 3]
    p_base = np.einsum("kij,kj->ki", T[:, :3, :3], p_tool) + T[:, :3, 3]
    parts.points.append(p_base)
    parts.stamps.append(times)
    parts.scans.append(np.fromiter((s.index for s in run), dtype=np.int64, count=S)[si])
    parts.beams.append(bi.astype(np.int64))
    parts.rssi.append(_rssi(run, n)[si, bi])


def _rssi(run, n: int) -> np.ndarray:
    """(S, n) echo strengths of a run; NaN rows for scans without them."""
    out = np.full((len(run), n), np.nan)
    for j, s in enumerate(run):
        if s.scan.rssi is not None:
            out[j] = s.scan.rssi
    return out
