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
from scipy.spatial.transform import Rotation

from cellcal.geometry import is_rigid
from cellcal.trajectory import PoseTrack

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
    """Map one run of same-fan scans into ``parts``, in scan then beam order."""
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
    k = np.arange(n)
    times = t0[:, None] + k * dt[:, None]  # (S, n) beam times on the pose clock, s
    t1 = times[:, -1]
    ends = track.at(np.concatenate([t0, t1]))
    # A scan inside one pose interval, or across one pose stamp (a scan's beams span about 1 ms,
    # a 250 Hz pose period 4 ms), is mapped in one or two pieces by the fan path below; the
    # others (at the stream's ends, in or beside a gap, longer than a pose period) beam by beam
    # through the track.
    st = track.stamps_s
    after0 = np.searchsorted(st, t0, side="right")  # the first stamp after beam 0
    steps = np.searchsorted(st, t1, side="right") - after0  # pose stamps inside the scan
    ends_ok = ends.ok[:S] & ends.ok[S:]
    one = np.flatnonzero(ends_ok & (steps == 0))
    two = np.flatnonzero(ends_ok & (steps == 1))
    split = (times[two] < st[after0[two]][:, None]).sum(axis=1)  # first beam after the stamp
    inner = track.at(np.concatenate([times[two, split - 1], times[two, split]]))
    inner_ok = inner.ok[: two.size] & inner.ok[two.size:]
    two, split = two[inner_ok], split[inner_ok]
    Ta, Tb = ends.T_base_tool[:S], ends.T_base_tool[S:]
    # The poses at the last beam before the stamp and at the first beam after it.
    T_before = inner.T_base_tool[: inner_ok.size][inner_ok]
    T_after = inner.T_base_tool[inner_ok.size:][inner_ok]
    used = np.zeros(S, dtype=bool)
    used[one] = used[two] = True
    d = first.directions()  # (n, 2) unit, lidar x-y plane
    # Each beam's tool-frame point is r * a[:, k] + tau: the lidar points have z = 0.
    a = X[:3, :2] @ d.T  # (3, n)
    tau = X[:3, 3]
    P = np.empty((S, n, 3))
    rows = np.concatenate([one, two, two])
    if rows.size:
        zero = np.zeros(one.size + two.size, dtype=np.int64)
        last = np.full(one.size, n - 1)
        res = _fan_points(
            np.concatenate([Ta[one], Ta[two], T_after]), np.concatenate([Tb[one], T_before, Tb[two]]),
            np.concatenate([zero, split]), np.concatenate([last, split - 1, np.full(two.size, n - 1)]),
            ranges[rows], a, tau)
        m1, m2 = one.size, two.size
        P[one] = res[:m1].transpose(0, 2, 1)
        P[two] = np.where((k >= split[:, None])[:, None, :], res[m1 + m2:], res[m1:m1 + m2]).transpose(0, 2, 1)
    rest = np.flatnonzero(~used)
    if rest.size:
        _beam_by_beam(rest, ranges, valid, t0, dt, track, a, tau, P, used, parts)
    parts.used += int(used.sum())
    keep = valid & used[:, None]
    if not keep.any():
        return
    parts.points.append(P[keep])
    parts.stamps.append(times[keep])
    idx = np.fromiter((s.index for s in run), dtype=np.int64, count=S)
    parts.scans.append(np.broadcast_to(idx[:, None], (S, n))[keep])
    parts.beams.append(np.broadcast_to(k, (S, n))[keep])
    parts.rssi.append(_rssi(run, n)[keep])


def _fan_points(Ta, Tb, ka, kb, ranges: np.ndarray, a: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """(m, 3, n) base-frame points, mm, of m scan pieces, piece j the beams ka[j]..kb[j] of a
    scan inside one pose interval, from the flange poses Ta, Tb (m, 4, 4) at those two beams
    (PoseTrack.at); rows outside a piece's beams are of no use.

    Inside one interval the track moves at constant velocity and turns at a constant rate
    about one axis, so beam k, at the fraction g = (k - ka) / (kb - ka) of the piece's span (its
    beams are evenly timed), has the position p_a + g (p_b - p_a) and the rotation
    R_a exp(g log(R_a^T R_b)): the track's own interpolation, restricted to the piece (a part of
    a geodesic is the geodesic between its ends). By Rodrigues' formula, with
    log(R_a^T R_b) = theta u and K the cross-product matrix of u,
    R(g) q = R_a q + sin(g theta) R_a K q + (1 - cos(g theta)) R_a K^2 q, with q = r a_k + tau
    the beam's point in the tool frame: three (3, 3) x (3, n) products per scan. The arrays
    hold a component's n beams contiguously, so every elementwise pass runs along n."""
    m, n = ranges.shape
    Ra = Ta[:, :3, :3]
    w = Rotation.from_matrix(np.swapaxes(Ra, 1, 2) @ Tb[:, :3, :3]).as_rotvec()  # (m, 3) rad
    theta = np.linalg.norm(w, axis=1)
    u = np.divide(w, theta[:, None], out=np.zeros_like(w), where=theta[:, None] > 0)
    K = np.zeros((m, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = u[:, 2], -u[:, 1], u[:, 0]
    RK = Ra @ K
    g = (np.arange(n) - ka[:, None]) / np.maximum(kb - ka, 1)[:, None]  # (m, n)
    phi = theta[:, None] * g  # (m, n) rad
    q = a * ranges[:, None, :]  # (m, 3, n) tool frame, mm
    q += tau[:, None]
    out = Ra @ q
    term = np.empty_like(out)
    for M, weight in ((RK, np.sin(phi)), (RK @ K, 2.0 * np.sin(0.5 * phi) ** 2)):
        np.matmul(M, q, out=term)
        term *= weight[:, None, :]
        out += term
    out += Ta[:, :3, 3, None]
    np.multiply(g[:, None, :], (Tb[:, :3, 3] - Ta[:, :3, 3])[:, :, None], out=term)
    out += term
    return out


def _beam_by_beam(rows, ranges, valid, t0, dt, track: PoseTrack, a, tau, P, used, parts: _Parts) -> None:
    """Map the scans ``rows`` beam by beam with PoseTrack.apply into P, marking the ones with
    every asked beam on the track in ``used`` and counting the others by reason.

    Asked are the valid beams and each scan's first and last: a gap is longer than a scan, so
    it cannot hide between two checked beams."""
    ask = valid[rows].copy()
    ask[:, 0] = True
    ask[:, -1] = True
    ri, bi = np.nonzero(ask)  # row-major: scan then beam order
    si = rows[ri]
    times = t0[si] + bi * dt[si]
    x = ranges[si, bi, None] * a[:, bi].T + tau
    x[~np.isfinite(x)] = 0.0  # beams asked for their time only (no return): any point will do
    mapped = track.apply(times, x)
    P[si, bi] = mapped.points_mm
    bad = ~mapped.ok
    ok_rows = np.ones(rows.size, dtype=bool)
    if bad.any():
        ok_rows[ri[bad]] = False
        # The reason of a scan is that of its first beam off the track.
        first_bad = np.flatnonzero(bad)
        _, where = np.unique(ri[first_bad], return_index=True)
        for reason in mapped.reason[first_bad[where]]:
            parts.dropped[str(reason)] = parts.dropped.get(str(reason), 0) + 1
    used[rows] = ok_rows


def _rssi(run, n: int) -> np.ndarray:
    """(S, n) echo strengths of a run; NaN rows for scans without them."""
    out = np.full((len(run), n), np.nan)
    for j, s in enumerate(run):
        if s.scan.rssi is not None:
            out[j] = s.scan.rssi
    return out
