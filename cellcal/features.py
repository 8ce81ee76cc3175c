"""Corner feature extraction from one 2D scan (the paper's sections 2 and 3.1).

The scan plane cuts the fixture's plates in straight segments. This module finds them among
the returns of one :class:`~cellcal.scan.Scan`, fits a line to each by total least squares and
labels every beam with the line it lies on.

Pipeline:

1. valid beams become points in the lidar frame (mm); the range noise of the scan is estimated
   from second differences of neighbouring ranges and sets the inlier band
   ``max(inlier_mm, inlier_k * sigma)``;
2. the points are cut into runs at range jumps and long gaps, each run is split recursively
   at its farthest point from the chord, tiny pieces (spikes, mixed edge points) are dropped;
   then neighbouring pieces are merged when two lines explain them no better than noise
   would, else their common breakpoint is moved to where two lines fit best, and each piece
   grows over unassigned in-band returns (across dropouts and spikes) up to its neighbours;
3. chains of adjacent segments are searched whose joints are geometrically consistent: the
   two lines' intersection lies at the facing ends of both segments, the joint is concave
   (inner corner) or follows floor-wall-wall-floor = concave, convex, concave (outer corner),
   the lines are not nearly parallel; the chain with most points wins;
4. the chosen chain is refined: beams are assigned to lines by the beam angle of each joint
   (the visible surface switches exactly there), the outer ends are grown over contiguous
   inliers allowing small gaps, and the lines are refit until the labels stop changing.

Two passes run these steps. The careful pass does them as written above. The fast pass does
them the short way: points from a cached beam table, chord splitting and merging from moment
sums (one reduceat gives every piece's TLS fit), but no breakpoint moves or growth into gaps,
joints and chains in plain floats, and the refinement with one matrix product per assignment.
The fast pass answers only when its chain passes every test the careful pass makes and no
neighbouring segment meets the chain's ends (a sign its pieces needed those moves).
Otherwise the careful pass decides, and only the careful pass raises. In simulated campaigns
the fast pass answers about 98 % of scans (every noise-free one, 94-97 % in clutter). Where
both answer, they agree, except that now and then a noisy beam beside a joint lands on the
other side.

Line order (the corner solver depends on it): inner corner, three lines in the beam order of
their segments; outer corner, ``lines[0]`` is the floor fitted jointly to both floor pieces,
``lines[1]`` and ``lines[2]`` the two walls in beam order. ``labels`` index into ``lines``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache
from itertools import pairwise

import numpy as np

from .errors import DegenerateScanError, FeatureError
from .scan import Scan

__all__ = ["CornerFeature", "FeatureParams", "Line2D", "extract_corner", "fit_line_tls"]

KINDS = ("inner", "outer")

# Joint types each kind needs, in beam order.
_PATTERN = {"inner": ("concave", "concave"), "outer": ("concave", "convex", "concave")}
# Line index of each segment of the chain, in beam order.
_LINE_OF_PIECE = {"inner": (0, 1, 2), "outer": (0, 1, 2, 0)}


@dataclass(frozen=True, eq=False)
class Line2D:
    """A line in the scan plane (lidar frame, mm).

    point_mm:  (2,) a point on the line: the centroid of its inliers, lidar frame, mm.
    direction: (2,) unit direction, pointing the way the beam index increases.
    n_points:  number of inliers the line was fitted to.
    rms_mm:    RMS orthogonal residual of those inliers, mm.
    """

    point_mm: np.ndarray
    direction: np.ndarray
    n_points: int
    rms_mm: float

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit normal facing the lidar (pointing from the line towards the frame origin).

        For a line through the origin it is the direction turned by +90 deg.
        """
        d = self.direction
        n = np.array([-d[1], d[0]])
        return -n if n @ self.point_mm > 0 else n

    def distance_mm(self, xy: np.ndarray) -> np.ndarray:
        """(m,) signed orthogonal distances (mm) of points ``xy`` (m, 2), lidar frame, mm.

        Positive on the lidar's side of the line, negative behind it.
        """
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return (xy - self.point_mm) @ self.normal

    def intersect(self, other: Line2D) -> np.ndarray:
        """(2,) intersection point with ``other``, lidar frame, mm. ValueError if parallel."""
        c = _cross(self.direction, other.direction)
        if abs(c) < 1e-12:
            raise ValueError("lines are parallel: no intersection")
        t = _cross(other.point_mm - self.point_mm, other.direction) / c
        return self.point_mm + t * self.direction

    def angle_to_deg(self, other: Line2D) -> float:
        """Acute angle between this line and ``other``, degrees (0..90)."""
        d, e = self.direction, other.direction
        return float(np.degrees(np.arctan2(abs(_cross(d, e)), abs(d @ e))))


@dataclass(frozen=True, eq=False)
class CornerFeature:
    """The corner as one scan shows it.

    kind:     "inner" or "outer".
    lines:    three lines, see the module docstring for their order.
    labels:   (n_beams,) int, -1 = beam not on the feature, k = beam is an inlier of lines[k].
    segments: (first_beam, last_beam, line_index) of each segment in beam order; inner: three,
              outer: four (floor, wall, wall, floor; both floor pieces have line_index 0).
    """

    kind: str
    lines: tuple[Line2D, Line2D, Line2D]
    labels: np.ndarray
    segments: tuple[tuple[int, int, int], ...]

    def points(self, scan: Scan, k: int) -> np.ndarray:
        """(m, 2) inlier points of ``lines[k]`` in beam order, lidar frame, mm."""
        if scan.n_beams != self.labels.size:
            raise ValueError(f"scan has {scan.n_beams} beams but the feature labels {self.labels.size}")
        return scan.points_xy()[self.labels == k]


@dataclass(frozen=True)
class FeatureParams:
    """Tuning of :func:`extract_corner`.

    min_points_per_face: fewest inliers a line may have.
    inlier_mm:           floor of the inlier band (half width, mm); the band widens to
                         ``inlier_k`` times the scan's robust range-noise sigma when that is larger.
    inlier_k:            band width in robust sigmas.
    max_gap_beams:       most consecutive beams inside a face that may be missing or outliers
                         (dropouts, spikes) without cutting the face.
    corner_tolerance_mm: how far the intersection of two neighbouring lines may lie from the
                         facing ends of their segments, beyond the beam spacing across the gap.
    min_angle_between_lines_deg: the three lines must be at least this far from parallel.
    min_grazing_deg:     smallest angle between beam and surface at which neighbouring returns
                         still count as one surface (sets the range-jump breakpoints).
    min_segment_points:  pieces with fewer points are noise (spikes, mixed edge points).
    split_gain_sigma2:   two neighbouring segments stay apart only if two lines lower the
                         summed squared residual by more than this many sigma^2 below one line
                         (sigma = band / inlier_k).
    floor_inlier_fraction: outer corner: share of each floor piece's points that must lie in
                         the band of the line fitted to both pieces.
    max_range_mm:        returns farther than this are ignored (limits the search to the fixture).
    refit_iterations:    most assign-and-refit rounds on the chosen chain.
    """

    min_points_per_face: int = 8
    inlier_mm: float = 8.0
    inlier_k: float = 4.0
    max_gap_beams: int = 6
    corner_tolerance_mm: float = 15.0
    min_angle_between_lines_deg: float = 8.0
    min_grazing_deg: float = 5.0
    min_segment_points: int = 3
    split_gain_sigma2: float = 25.0
    floor_inlier_fraction: float = 0.8
    max_range_mm: float = float("inf")
    refit_iterations: int = 5

    def __post_init__(self):
        positive = {f.name for f in fields(self)} - {"max_gap_beams"}
        for name in positive:
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"FeatureParams.{name} must be > 0, got {v!r}")
        if self.max_gap_beams < 0:
            raise ValueError(f"FeatureParams.max_gap_beams must be >= 0, got {self.max_gap_beams!r}")
        if self.min_segment_points < 2 or self.min_points_per_face < 2:
            raise ValueError("FeatureParams.min_segment_points and min_points_per_face must be >= 2")
        if not 0 < self.floor_inlier_fraction <= 1:
            raise ValueError(
                f"FeatureParams.floor_inlier_fraction must be in (0, 1], got {self.floor_inlier_fraction!r}"
            )
        if not 0 < self.min_grazing_deg < 90 or not 0 < self.min_angle_between_lines_deg < 90:
            raise ValueError(
                "FeatureParams.min_grazing_deg and min_angle_between_lines_deg must be in (0, 90)"
            )


_DEFAULT_PARAMS = FeatureParams()  # frozen: one instance serves every call without params


# --------------------------------------------------------------------------------------------
# line fitting


def _cross(a: np.ndarray, b: np.ndarray):
    """z component of the 2D cross product; works on (2,) or stacked (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _tls(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (2,) and unit direction (2,), oriented first -> last point, of points xy (m, 2)."""
    c = xy.sum(axis=0) / xy.shape[0]
    q = xy - c
    sxx, sxy, syy = float(q[:, 0] @ q[:, 0]), float(q[:, 0] @ q[:, 1]), float(q[:, 1] @ q[:, 1])
    # Major axis of the 2x2 scatter matrix in closed form: cheaper than eigh and exact to rounding.
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    d = np.array([math.cos(theta), math.sin(theta)])
    if d @ (xy[-1] - xy[0]) < 0:
        d = -d
    return c, d


def fit_line_tls(xy: np.ndarray) -> Line2D:
    """Total-least-squares (orthogonal regression) line through points ``xy`` (m, 2), mm.

    The points are taken in beam order: the direction points from the first towards the last.
    Raises ValueError for fewer than two finite points or points that all coincide.
    """
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (m, 2), got {xy.shape}")
    if xy.shape[0] < 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"a line needs at least 2 finite points, got {xy.shape[0]}")
    if np.ptp(xy, axis=0).max() == 0:
        raise ValueError(f"all {xy.shape[0]} points coincide: no line direction")
    c, d = _tls(xy)
    res = _cross(d, xy - c)
    return Line2D(c, d, int(xy.shape[0]), float(np.sqrt(np.mean(res**2))))


# --------------------------------------------------------------------------------------------
# segmentation


def _noise_sigma_mm(r: np.ndarray, beams: np.ndarray) -> float:
    """Robust range-noise sigma (mm) from second differences of three neighbouring beams.

    On a plane the second difference of range is noise only (curvature is negligible at these
    beam steps); its variance is 6 sigma^2. Jumps and spikes are outliers the median ignores.
    """
    if r.size < 3:
        return 0.0
    d2 = r[:-2] - 2.0 * r[1:-1] + r[2:]
    if beams[-1] - beams[0] != beams.size - 1:  # else every triple is three neighbouring beams
        d2 = d2[(beams[2:] - beams[:-2]) == 2]
    if d2.size < 5:
        return 0.0
    return float(1.4826 * _median(np.abs(d2)) / np.sqrt(6.0))


def _median(a: np.ndarray) -> float:
    """Median of a 1-D array, the value np.median gives, without its generic overhead."""
    h = a.size // 2
    if a.size % 2:
        return float(np.partition(a, h)[h])
    part = np.partition(a, (h - 1, h))
    return float(0.5 * (part[h - 1] + part[h]))


def _split(P: np.ndarray, s: int, e: int, band: float, out: list) -> None:
    """Split points P[s..e] recursively at the farthest point from the chord (beam order kept)."""
    stack = [(s, e)]
    while stack:
        s, e = stack.pop()
        if e - s < 2:
            out.append((s, e))
            continue
        v = P[e] - P[s]
        w = P[s + 1 : e] - P[s]
        L = np.hypot(v[0], v[1])
        dist = np.abs(_cross(v, w)) / L if L > 0 else np.hypot(w[:, 0], w[:, 1])
        k = int(np.argmax(dist))
        if dist[k] <= band:
            out.append((s, e))
            continue
        k += s + 1
        stack.append((k + 1, e))
        stack.append((s, k))


def _segments(P: np.ndarray, beams: np.ndarray, r: np.ndarray, step: float, band: float, p: FeatureParams):
    """Index arrays (into P) of the straight segments, in beam order."""
    m = beams.size
    gap = np.diff(beams)
    jump = np.hypot(*np.diff(P, axis=0).T)
    cut = np.flatnonzero(
        (gap > p.max_gap_beams + 1) | (jump > _jump_limit_mm(gap, r[:-1], r[1:], step, band, p))
    )
    starts = np.r_[0, cut + 1]
    ends = np.r_[cut, m - 1]
    pieces: list[tuple[int, int]] = []
    for s, e in zip(starts.tolist(), ends.tolist()):
        if e - s + 1 >= p.min_segment_points:
            _split(P, s, e, band, pieces)
    segs = [np.arange(s, e + 1) for s, e in pieces if e - s + 1 >= p.min_segment_points]
    # Dropped pieces (spikes, mixed edge points) leave their beams as gaps between neighbours.
    return _refine_breakpoints(P, beams, r, step, segs, band, p)


def _jump_limit_mm(gap, r0, r1, step: float, band: float, p: FeatureParams):
    """Farthest apart (mm) two returns ``gap`` beams apart, at ranges r0 and r1, can be on one
    surface: the beam spacing on a surface seen at min_grazing_deg, plus the band."""
    return band + gap * abs(step) * np.maximum(r0, r1) / math.sin(math.radians(p.min_grazing_deg))


def _best_split(xy: np.ndarray, min_side: int) -> int:
    """Breakpoint k minimising the summed TLS residual energy of two lines fitted to xy[:k] and
    xy[k:] (xy (m, 2), beam order), with at least ``min_side`` points a side; -1 if impossible.

    Prefix sums of the moments give every candidate's scatter matrices at once.
    """
    m = xy.shape[0]
    if m < 2 * min_side:
        return -1
    q = xy - xy[0]  # smaller magnitudes: less cancellation in the moment differences
    mom = np.column_stack([np.ones(m), q[:, 0], q[:, 1], q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2])
    pre = np.cumsum(mom, axis=0)
    k = np.arange(min_side, m - min_side + 1)
    left = pre[k - 1]
    right = pre[-1] - left
    return int(k[np.argmin(_residual_energy(left) + _residual_energy(right))])


def _moments(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(6,) moment sums (n, x, y, xx, xy, yy) of points xy (m, 2) about origin (2,)."""
    q = xy - origin
    x, y = q[:, 0], q[:, 1]
    return np.array([xy.shape[0], x.sum(), y.sum(), x @ x, x @ y, y @ y])


def _split_gain(a: np.ndarray, b: np.ndarray, origin: np.ndarray) -> float:
    """How much (mm^2) two TLS lines through a (k, 2) and b (l, 2) lower the summed squared
    orthogonal residual below one line through both."""
    ma, mb = _moments(a, origin), _moments(b, origin)
    e = _residual_energy(np.vstack([ma + mb, ma, mb]))
    return float(e[0] - e[1] - e[2])


def _residual_energy(s: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of the centred scatter matrix from moment sums s (..., 6): (n, x, y, xx, xy, yy)."""
    n = s[:, 0]
    a = s[:, 3] - s[:, 1] ** 2 / n
    b = s[:, 4] - s[:, 1] * s[:, 2] / n
    c = s[:, 5] - s[:, 2] ** 2 / n
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b**2)


def _refine_breakpoints(P, beams, r, step: float, segs: list, band: float, p: FeatureParams) -> list:
    """Merge neighbouring segments whose union is straight; otherwise move their common
    breakpoint to where two lines fit best. Splitting is local and a short face at a joint
    can end up in a piece straddling the joint; this puts each of its points on its own side.
    Where the facing ends are a range jump apart (a silhouette) the breakpoint is already right.
    """
    # One line or two: merge unless two lines explain clearly more than noise would. Noise
    # alone lets two lines gain about 2 sigma^2 (two more parameters); a short face at a
    # shallow joint gains far more. (A chord-deviation test is spoilt by noisy end points.)
    sigma2 = (band / p.inlier_k) ** 2
    settled = set()  # pairs found stable, keyed by their index ranges
    for _ in range(6):
        changed = False
        i = 0
        while i < len(segs) - 1:
            a, b = segs[i], segs[i + 1]
            key = (a[0], a[-1], a.size, b[0], b[-1], b.size)
            if key in settled or beams[b[0]] - beams[a[-1]] - 1 > p.max_gap_beams:
                i += 1
                continue
            both = np.concatenate((a, b))
            if _split_gain(P[a], P[b], P[a[0]]) <= p.split_gain_sigma2 * sigma2:
                segs[i : i + 2] = [both]
                changed = True
                continue
            settled.add(key)
            ia, ib = a[-1], b[0]
            if np.hypot(*(P[ib] - P[ia])) > _jump_limit_mm(
                beams[ib] - beams[ia], r[ia], r[ib], step, band, p
            ):
                i += 1
                continue
            k = _best_split(P[both], 1)
            if k > 0 and k != a.size:
                changed = True
                # A side left too short is noise at the joint: its beams become a gap.
                kept = [x for x in (both[:k], both[k:]) if x.size >= p.min_segment_points]
                segs[i : i + 2] = kept
                if len(kept) < 2:
                    continue
            i += 1
        segs, grown = _grow_into_gaps(P, beams, segs, band, p)
        if not (changed or grown):
            break
    return segs


def _grow_into_gaps(P: np.ndarray, beams: np.ndarray, segs: list, band: float, p: FeatureParams):
    """Extend each segment over unassigned points in its line's band, up to its neighbours.

    Returns dropped by segmentation (beside spikes, say) would otherwise widen the gap at a
    joint beyond what the joint test accepts. Gives the new list and whether anything grew.
    """
    m = beams.size
    out: list[np.ndarray] = []
    grown = False
    for j, idx in enumerate(segs):
        lo_lim = out[-1][-1] + 1 if out else 0  # the previous one has grown already
        hi_lim = segs[j + 1][0] - 1 if j + 1 < len(segs) else m - 1
        if lo_lim == idx[0] and hi_lim == idx[-1]:
            out.append(idx)  # nothing unassigned on either side
            continue
        c, d = _tls(P[idx])
        ok = np.zeros(m, dtype=bool)
        ok[lo_lim : hi_lim + 1] = np.abs(_cross(d, P[lo_lim : hi_lim + 1] - c)) <= band
        lo = _grow(ok, beams, int(idx[0]), -1, p.max_gap_beams)
        hi = _grow(ok, beams, int(idx[-1]), +1, p.max_gap_beams)
        if lo == idx[0] and hi == idx[-1]:
            out.append(idx)
            continue
        before = np.arange(lo, idx[0])
        after = np.arange(idx[-1] + 1, hi + 1)
        out.append(np.concatenate((before[ok[before]], idx, after[ok[after]])))
        grown = True
    return out, grown


@dataclass(frozen=True, eq=False)
class _Segs:
    """Per-segment summaries, stacked: K segments."""

    idx: list  # K index arrays into the valid points
    c: np.ndarray  # (K, 2) a point of each segment's line, mm
    d: np.ndarray  # (K, 2) unit directions along increasing beam index
    mid: np.ndarray  # (K, 2) centroid of each segment's own points, mm
    first_pt: np.ndarray  # (K, 2)
    last_pt: np.ndarray  # (K, 2)
    first_beam: np.ndarray  # (K,)
    last_beam: np.ndarray  # (K,)
    n: np.ndarray  # (K,)
    spacing: np.ndarray  # (K,) mean distance between neighbouring beams' points, mm


def _summarise(P: np.ndarray, beams: np.ndarray, idx_list: list, line_idx=None) -> _Segs:
    """Stack line fits and end data of segments (index arrays into P, beam order).

    ``line_idx`` optionally gives, per segment, the points its line is fitted to (the outer
    corner's floor pieces share one line).
    """
    K = len(idx_list)
    c = np.empty((K, 2))
    d = np.empty((K, 2))
    for k, idx in enumerate(idx_list):
        c[k], d[k] = _tls(P[idx if line_idx is None else line_idx[k]])
    mid = (
        np.array([P[idx].mean(axis=0) for idx in idx_list]).reshape(K, 2)
        if line_idx is not None
        else c.copy()
    )
    first = np.array([i[0] for i in idx_list], dtype=np.int64)
    last = np.array([i[-1] for i in idx_list], dtype=np.int64)
    fb, lb = beams[first], beams[last]
    fp, lp = P[first], P[last]
    spacing = np.hypot(*(lp - fp).T) / np.maximum(lb - fb, 1)
    n = np.array([i.size for i in idx_list], dtype=np.int64)
    return _Segs(idx_list, c, d, mid, fp, lp, fb, lb, n, spacing)


# --------------------------------------------------------------------------------------------
# joints and chains


def _facing_normals(c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(K, 2) unit normals of lines (c, d) turned towards the lidar origin."""
    n = np.column_stack([-d[:, 1], d[:, 0]])
    flip = np.einsum("ij,ij->i", n, c) > 0
    n[flip] *= -1
    return n


def _joints(S: _Segs, a: np.ndarray, b: np.ndarray, p: FeatureParams) -> dict:
    """Geometry of the joints between segments a[i] and b[i] (b after a in beam order).

    Returns arrays: meet (the lines' intersection sits at both facing ends), kind ("concave",
    "convex" or ""), angle_deg (acute angle between the lines) and J (intersection, mm).
    """
    dA, dB, cA, cB = S.d[a], S.d[b], S.c[a], S.c[b]
    cr = _cross(dA, dB)
    dot = np.einsum("ij,ij->i", dA, dB)
    angle = np.degrees(np.arctan2(np.abs(cr), np.abs(dot)))
    ok = np.abs(cr) > 1e-12
    t = np.where(ok, _cross(cB - cA, dB) / np.where(ok, cr, 1.0), 0.0)
    J = cA + t[:, None] * dA
    gap = np.maximum(S.first_beam[b] - S.last_beam[a], 1)
    allow_a = p.corner_tolerance_mm + (gap + 1) * S.spacing[a]
    allow_b = p.corner_tolerance_mm + (gap + 1) * S.spacing[b]
    meet = (
        ok
        & (gap - 1 <= p.max_gap_beams)
        & (np.hypot(*(J - S.last_pt[a]).T) <= allow_a)
        & (np.hypot(*(J - S.first_pt[b]).T) <= allow_b)
    )
    # Concave: each segment lies on the lidar's side of the other's line (a valley); convex:
    # each lies behind the other's line (a ridge).
    nA, nB = _facing_normals(cA, dA), _facing_normals(cB, dB)
    sa = np.einsum("ij,ij->i", nA, S.mid[b] - J)
    sb = np.einsum("ij,ij->i", nB, S.mid[a] - J)
    kind = np.where((sa > 0) & (sb > 0), "concave", np.where((sa < 0) & (sb < 0), "convex", ""))
    return {"meet": meet, "kind": kind, "angle_deg": angle, "J": J}


def _min_pair_angle_deg(d: np.ndarray) -> float:
    """Smallest acute angle (deg) among all pairs of unit directions d (3, 2)."""
    i, j = np.triu_indices(d.shape[0], 1)
    cr = np.abs(_cross(d[i], d[j]))
    dot = np.abs(np.einsum("ij,ij->i", d[i], d[j]))
    return float(np.degrees(np.arctan2(cr, dot)).min())


def _floor_fit(P: np.ndarray, first: np.ndarray, last: np.ndarray):
    """Joint TLS fit of the two floor pieces: centroid, direction, residuals of each piece."""
    xy = P[np.concatenate((first, last))]
    c, d = _tls(xy)
    res = _cross(d, xy - c)
    return c, d, res[: first.size], res[first.size :]


@dataclass(frozen=True)
class _Verdict:
    """How well a window of segments matches the wanted chain. rank 0 = good ... 3 = wrong."""

    rank: int
    score: int
    start: int
    reason: str


def _judge_window(S: _Segs, P: np.ndarray, joints: dict, i: int, kind: str, band: float, p: FeatureParams):
    """Verdict for the chain of segments starting at i, or None if its joints do not all meet."""
    pattern = _PATTERN[kind]
    L = len(pattern) + 1
    js = slice(i, i + L - 1)
    if not joints["meet"][js].all():
        return None
    score = int(S.n[i : i + L].sum())
    if tuple(joints["kind"][js]) != pattern:
        want = (
            "a concave corner"
            if kind == "inner"
            else "floor-wall-wall-floor (concave, convex, concave joints)"
        )
        return _Verdict(3, score, i, f"segments do not meet at {want}")
    d = S.d[i : i + 3].copy()
    counts = S.n[i : i + 3].copy()
    if kind == "outer":
        _, fd, r0, r3 = _floor_fit(P, S.idx[i], S.idx[i + 3])
        frac = min(np.mean(np.abs(r0) <= band), np.mean(np.abs(r3) <= band))
        if frac < p.floor_inlier_fraction:
            return _Verdict(3, score, i, "the two floor pieces are not on one line")
        d = np.vstack([fd, S.d[i + 1], S.d[i + 2]])
        counts = np.array([S.n[i] + S.n[i + 3], S.n[i + 1], S.n[i + 2]])
    angle = _min_pair_angle_deg(d)
    if angle < p.min_angle_between_lines_deg:
        return _Verdict(2, score, i, f"lines nearly parallel ({angle:.1f} deg)")
    short = np.flatnonzero(counts < p.min_points_per_face)
    if short.size:
        k = int(short[0])
        return _Verdict(
            1, score, i, f"face {k + 1} has only {counts[k]} points (need {p.min_points_per_face})"
        )
    return _Verdict(0, score, i, "")


def _faces_found(joints: dict, kind: str) -> int:
    """Most segments in a row whose joints match a contiguous part of the wanted pattern."""
    pattern = _PATTERN[kind]
    good = list(zip(joints["meet"].tolist(), joints["kind"].tolist()))
    best = 0
    for s in range(len(good)):
        for off in range(len(pattern)):
            run = 0
            while (
                s + run < len(good)
                and off + run < len(pattern)
                and good[s + run] == (True, pattern[off + run])
            ):
                run += 1
            best = max(best, run)
    return best + 1


def _choose_chain(
    S: _Segs, P: np.ndarray, kind: str, band: float, p: FeatureParams, sid, n_returns: int
) -> int:
    """Start index of the best chain of segments; raises FeatureError when there is none."""
    K = S.n.size
    need = len(_PATTERN[kind]) + 1
    what = "corner faces" if kind == "inner" else "outer-corner segments (floor, wall, wall, floor)"
    if K == 0:
        raise FeatureError(
            sid, f"only 0 of {need} {what} found (no straight segments among {n_returns} returns)"
        )
    joints = _joints(S, np.arange(K - 1), np.arange(1, K), p)
    verdicts = [
        v for i in range(K - need + 1) if (v := _judge_window(S, P, joints, i, kind, band, p)) is not None
    ]
    if not verdicts:
        found = 1 if K == 1 else _faces_found(joints, kind)
        raise FeatureError(sid, f"only {min(found, need - 1)} of {need} {what} found")
    best = min(verdicts, key=lambda v: (v.rank, -v.score))
    if best.rank >= 2:
        err = DegenerateScanError if best.rank == 2 else FeatureError
        raise err(sid, best.reason)
    return best.start


# --------------------------------------------------------------------------------------------
# refinement of the chosen chain


def _grow(ok: np.ndarray, beams: np.ndarray, i0: int, step: int, max_gap: int) -> int:
    """Farthest point index reachable from i0 (stepping +1 or -1) over points where ``ok``,
    with at most ``max_gap`` beams missing between consecutive reached points."""
    if step > 0:
        cand = np.flatnonzero(ok[i0 + 1 :]) + i0 + 1
    else:
        cand = np.flatnonzero(ok[:i0])[::-1]
    if cand.size == 0:
        return i0
    hops = np.abs(np.diff(np.concatenate(([beams[i0]], beams[cand]))))
    broken = hops > max_gap + 1
    stop = int(np.argmax(broken)) if broken.any() else cand.size
    return int(cand[stop - 1]) if stop > 0 else i0


def _fractional_beam(J: np.ndarray, ref_beam: np.ndarray, scan: Scan) -> np.ndarray:
    """(q,) fractional beam index of the rays through points J (q, 2), unwrapped near ref_beam."""
    ref = scan.start_angle_rad + scan.step_rad * ref_beam
    delta = np.angle(np.exp(1j * (np.arctan2(J[:, 1], J[:, 0]) - ref)))
    return ref_beam + delta / scan.step_rad


def _fit_lines(P: np.ndarray, pieces: list, line_of_piece: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (3, 2) and directions (3, 2) of the three lines from their pieces' points."""
    c = np.empty((3, 2))
    d = np.empty((3, 2))
    for k in range(3):
        idx = np.concatenate([pc for pc, lk in zip(pieces, line_of_piece) if lk == k])
        c[k], d[k] = _tls(P[idx])
    return c, d


def _assign(P, beams, pieces, line_of_piece, c, d, band, scan, p, sid):
    """New piece index arrays: every beam goes to the piece whose joint-bounded beam range holds
    it, if it lies in that piece's line band; the outer ends grow over contiguous inliers."""
    lp = np.asarray(line_of_piece)
    n = _facing_normals(c, d)
    ok = np.abs(np.einsum("kj,mj->km", n, P) - np.einsum("kj,kj->k", n, c)[:, None]) <= band  # (3, m)
    q = len(pieces)
    ca, cb = c[lp[:-1]], c[lp[1:]]
    da, db = d[lp[:-1]], d[lp[1:]]
    cr = _cross(da, db)
    if np.any(np.abs(cr) < 1e-12):
        raise DegenerateScanError(sid, "lines nearly parallel (0.0 deg)")
    J = ca + (_cross(cb - ca, db) / cr)[:, None] * da
    u = _fractional_beam(J, beams[[pc[-1] for pc in pieces[:-1]]].astype(float), scan)
    if np.any(np.diff(u) <= 0) or u[0] < beams[pieces[0][0]] or u[-1] > beams[pieces[-1][-1]]:
        raise FeatureError(sid, "segments do not meet in beam order (corner joints out of sequence)")
    lo = _grow(ok[lp[0]], beams, int(pieces[0][0]), -1, p.max_gap_beams)
    hi = _grow(ok[lp[-1]], beams, int(pieces[-1][-1]), +1, p.max_gap_beams)
    piece_of = np.searchsorted(u, beams, side="right")  # (m,) 0..q-1 by joint angles
    inside = (np.arange(beams.size) >= lo) & (np.arange(beams.size) <= hi)
    hit = inside & ok[lp[piece_of], np.arange(beams.size)]
    return [np.flatnonzero(hit & (piece_of == k)) for k in range(q)]


def _refine_chain(P, beams, pieces, kind, band, scan, p, sid):
    """Iterate assignment and refit; returns the final pieces."""
    lines = _LINE_OF_PIECE[kind]
    for _ in range(p.refit_iterations):
        _check_counts(pieces, kind, p, sid, minimum=2)
        c, d = _fit_lines(P, pieces, lines)
        new = _assign(P, beams, pieces, lines, c, d, band, scan, p, sid)
        if all(a.size == b.size and np.array_equal(a, b) for a, b in zip(pieces, new)):
            break
        pieces = new
    return pieces


def _check_counts(pieces, kind: str, p: FeatureParams, sid, minimum: int | None = None) -> None:
    """Raise FeatureError if a line has fewer than ``minimum`` (default min_points_per_face)
    inliers, or an outer corner's floor piece fewer than min_segment_points."""
    need = p.min_points_per_face if minimum is None else minimum
    lines_of = _LINE_OF_PIECE[kind]
    for k in range(3):
        got = sum(pc.size for pc, lk in zip(pieces, lines_of) if lk == k)
        if got < need:
            raise FeatureError(sid, f"face {k + 1} has only {got} points (need {p.min_points_per_face})")
    if kind == "outer":
        for j, pc in ((1, pieces[0]), (2, pieces[-1])):
            if pc.size < min(need, p.min_segment_points):
                raise FeatureError(
                    sid, f"floor piece {j} has only {pc.size} points (need {p.min_segment_points})"
                )


def _verify(S: _Segs, P, kind, band, p, sid) -> None:
    """The refined chain must still be the wanted corner (joints, angles, counts)."""
    v = _judge_window(S, P, _joints(S, np.arange(S.n.size - 1), np.arange(1, S.n.size), p), 0, kind, band, p)
    if v is None:
        raise FeatureError(sid, f"refined segments no longer meet at their joints ({kind} corner)")
    if v.rank:
        raise (DegenerateScanError if v.rank == 2 else FeatureError)(sid, v.reason)


# --------------------------------------------------------------------------------------------
# fast pass
#
# The same stages as the careful pass, cut down to what a clean view needs and written so
# that one scan costs a few dozen whole-array numpy calls plus float arithmetic per segment:
# points from a cached beam table, segments by chord splitting with the moments of every
# piece from one reduceat (a TLS fit of any union of pieces is then a sum of six numbers),
# merges, joints and chain windows in plain floats, and the chain refinement with one matrix
# product for the distances and one for the refit. It answers only when its result passes
# every check the careful pass would make; anything else (no clean chain, a chain whose
# neighbours meet it, a refinement that would raise, a short face, a degenerate view) gives
# None and the careful pass decides, so errors and borderline scans are handled as before.

_FLOAT_MAX = float(np.finfo(float).max)
_PIECE_IDS = np.arange(4)[:, None]  # one-hot rows of the chain's pieces
_LOP = {kind: np.array(lop) for kind, lop in _LINE_OF_PIECE.items()}
# Rows of _Pts.A: x, y (mm), then the moment rows (1, xx, xy, yy) and the beam index.
_X, _Y, _N, _B = 0, 1, 2, 6


@lru_cache(maxsize=32)
def _beam_trig(start_angle_rad: float, step_rad: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,) cos and (n,) sin of the beam angles, computed as Scan.directions() does (so the
    points are bit for bit those of Scan.points_xy); read-only, shared between scans."""
    a = start_angle_rad + step_rad * np.arange(n)
    cos, sin = np.cos(a), np.sin(a)
    cos.flags.writeable = False
    sin.flags.writeable = False
    return cos, sin


@dataclass(eq=False, slots=True)
class _Pts:
    """The m valid returns of one scan in beam order, lidar frame.

    A rows: x, y (mm), 1, xx, xy, yy (mm^2), beam index; A[:6] sums over any set of points
    to its moments (sx, sy, n, sxx, sxy, syy), about the lidar origin (the along-line scatter
    of a face is 1e7 mm^2 and more, so rounding in the sums turns its direction by ~1e-13 rad).
    """

    beams: np.ndarray  # (m,) int beam index of each point
    r: np.ndarray  # (m,) range, mm
    A: np.ndarray  # (7, m) see above
    z: np.ndarray  # (m,) complex x + iy, mm
    band: float  # inlier half width, mm


class _Piece:
    """A straight run of points: its index intervals into _Pts, moment sums, the line it is
    judged by (cx, cy: a point, dx, dy: unit direction along increasing beam index, mm), its
    own centroid (mx, my), end points (fx, fy), (lx, ly), end beams fb, lb, and the mean
    distance between neighbouring beams' points (spacing, mm)."""

    __slots__ = (
        "cx", "cy", "dx", "dy", "fb", "first", "fx", "fy", "last", "lb", "lx", "ly", "mom", "mx", "my", "n",
        "parts", "spacing",
    )  # fmt: skip

    def __init__(self, parts, mom, first: int, last: int, end_first, end_last, line=None):
        self.parts = parts
        self.mom = mom
        self.n = int(mom[_N])
        self.first, self.last = first, last
        self.fx, self.fy, self.fb = end_first[_X], end_first[_Y], int(end_first[_B])
        self.lx, self.ly, self.lb = end_last[_X], end_last[_Y], int(end_last[_B])
        self.mx, self.my = mom[_X] / mom[_N], mom[_Y] / mom[_N]
        if line is None:
            line = _line_of_moments(mom, self.lx - self.fx, self.ly - self.fy)
        self.cx, self.cy, self.dx, self.dy = line
        self.spacing = math.hypot(self.lx - self.fx, self.ly - self.fy) / max(self.lb - self.fb, 1)


def _line_of_moments(mom, ux: float, uy: float) -> tuple[float, float, float, float]:
    """TLS line (cx, cy, dx, dy), mm, from moment sums (sx, sy, n, sxx, sxy, syy), its
    direction turned to have a non-negative component along (ux, uy) (as _tls does)."""
    sx, sy, n, sxx, sxy, syy = mom
    cx, cy = sx / n, sy / n
    theta = 0.5 * math.atan2(2.0 * (sxy - sx * cy), (sxx - sx * cx) - (syy - sy * cy))
    dx, dy = math.cos(theta), math.sin(theta)
    if dx * ux + dy * uy < 0:
        dx, dy = -dx, -dy
    return cx, cy, dx, dy


def _energy_of_moments(mom) -> float:
    """Smallest eigenvalue (mm^2) of the centred scatter matrix of moment sums (sx, sy, n,
    sxx, sxy, syy): the summed squared residual of their TLS line, as _residual_energy."""
    sx, sy, n, sxx, sxy, syy = mom
    a = sxx - sx * sx / n
    b = sxy - sx * sy / n
    c = syy - sy * sy / n
    return 0.5 * (a + c) - math.sqrt(0.25 * (a - c) ** 2 + b * b)


def _fast_points(scan: Scan, p: FeatureParams) -> _Pts | None:
    """The valid returns and the inlier band; None when too few to hold three faces."""
    r_all = scan.ranges_mm
    # NaN and inf fail the comparison: this is scan.valid() & (r <= max_range_mm).
    beams = ((r_all > 0) & (r_all <= min(p.max_range_mm, _FLOAT_MAX))).nonzero()[0]
    m = beams.size
    if m < 3 * p.min_points_per_face:
        return None
    cos, sin = _beam_trig(float(scan.start_angle_rad), float(scan.step_rad), scan.n_beams)
    r = r_all[beams]
    A = np.empty((7, m))
    x, y = A[_X], A[_Y]
    np.multiply(cos[beams], r, out=x)
    np.multiply(sin[beams], r, out=y)
    A[_N] = 1.0
    np.multiply(x, x, out=A[3])
    np.multiply(x, y, out=A[4])
    np.multiply(y, y, out=A[5])
    A[_B] = beams
    band = max(p.inlier_mm, p.inlier_k * _noise_sigma_mm(r, beams))
    return _Pts(beams, r, A, x + 1j * y, band)


def _fast_tiles(pts: _Pts, step: float, p: FeatureParams) -> list:
    """(s, e) index intervals tiling all m points in beam order: runs between range jumps and
    long gaps, the runs of at least min_segment_points split at their farthest point from the
    chord until every piece lies within the band of its chord (the careful pass's _split)."""
    x, y, beams, r = pts.A[_X], pts.A[_Y], pts.beams, pts.r
    dx, dy = x[1:] - x[:-1], y[1:] - y[:-1]
    gap = beams[1:] - beams[:-1]
    per_beam = abs(step) / math.sin(math.radians(p.min_grazing_deg))
    lim = pts.band + gap * per_beam * np.maximum(r[:-1], r[1:])  # _jump_limit_mm
    cut = ((gap > p.max_gap_beams + 1) | (dx * dx + dy * dy > lim * lim)).nonzero()[0].tolist()
    z, band = pts.z, pts.band
    tiles = []
    for s0, e0 in zip([0] + [c + 1 for c in cut], cut + [beams.size - 1]):
        if e0 - s0 + 1 < p.min_segment_points:
            tiles.append((s0, e0))
            continue
        stack = [(s0, e0)]
        while stack:
            s, e = stack.pop()
            if e - s < 2:
                tiles.append((s, e))
                continue
            zs = z[s]
            v = complex(z[e] - zs)
            if v:
                dist = np.abs(((z[s + 1 : e] - zs) * v.conjugate()).imag)  # |cross(v, w)| = distance * |v|
                tol = band * abs(v)
            else:
                dist, tol = np.abs(z[s + 1 : e] - zs), band
            k = int(dist.argmax())
            if dist[k] <= tol:
                tiles.append((s, e))
                continue
            k += s + 1
            stack.append((k + 1, e))
            stack.append((s, k))
    return tiles


def _fast_pieces(pts: _Pts, tiles: list, p: FeatureParams) -> list:
    """The straight pieces: tiles of at least min_segment_points, each merged into the one
    before (across gaps of up to max_gap_beams) when two lines would not explain their points
    clearly better than one (split gain at most split_gain_sigma2 sigma^2, as the careful
    pass merges)."""
    mom = np.add.reduceat(pts.A[:6], [s for s, _ in tiles], axis=1).T.tolist()
    limit = p.split_gain_sigma2 * (pts.band / p.inlier_k) ** 2
    beams = pts.beams
    out: list = []  # [parts, moments, energy] of each piece
    for (s, e), mo in zip(tiles, mom):
        if e - s + 1 < p.min_segment_points:
            continue
        en = _energy_of_moments(mo)
        if out and beams[s] - beams[out[-1][0][-1][1]] - 1 <= p.max_gap_beams:
            both = [a + b for a, b in zip(out[-1][1], mo)]
            e_both = _energy_of_moments(both)
            if e_both - out[-1][2] - en <= limit:
                out[-1] = [out[-1][0] + [(s, e)], both, e_both]
                continue
        out.append([[(s, e)], mo, en])
    if not out:
        return []
    ends = pts.A[:, [o[0][0][0] for o in out] + [o[0][-1][1] for o in out]].T.tolist()
    k = len(out)
    return [
        _Piece(o[0], o[1], o[0][0][0], o[0][-1][1], ends[j], ends[k + j]) for j, o in enumerate(out)
    ]


def _facing(cx: float, cy: float, dx: float, dy: float) -> tuple[float, float]:
    """Unit normal of the line (c, d) turned towards the lidar origin."""
    return (dy, -dx) if dx * cy - dy * cx > 0 else (-dy, dx)


def _fast_joint(a: _Piece, b: _Piece, p: FeatureParams) -> str | None:
    """The joint between piece a and the next piece b as _joints judges it: "concave",
    "convex", "" (the lines meet at both facing ends, but neither) or None (they do not)."""
    cr = a.dx * b.dy - a.dy * b.dx
    if not abs(cr) > 1e-12:
        return None
    t = ((b.cx - a.cx) * b.dy - (b.cy - a.cy) * b.dx) / cr
    jx, jy = a.cx + t * a.dx, a.cy + t * a.dy
    gap = max(b.fb - a.lb, 1)
    if (
        gap - 1 > p.max_gap_beams
        or math.hypot(jx - a.lx, jy - a.ly) > p.corner_tolerance_mm + (gap + 1) * a.spacing
        or math.hypot(jx - b.fx, jy - b.fy) > p.corner_tolerance_mm + (gap + 1) * b.spacing
    ):
        return None
    nax, nay = _facing(a.cx, a.cy, a.dx, a.dy)
    nbx, nby = _facing(b.cx, b.cy, b.dx, b.dy)
    sa = nax * (b.mx - jx) + nay * (b.my - jy)
    sb = nbx * (a.mx - jx) + nby * (a.my - jy)
    return "concave" if sa > 0 and sb > 0 else "convex" if sa < 0 and sb < 0 else ""


def _min_angle_deg(dirs) -> float:
    """Smallest acute angle (deg) between any two of the unit directions dirs [(dx, dy), ...]."""
    return min(
        math.degrees(math.atan2(abs(u[0] * v[1] - u[1] * v[0]), abs(u[0] * v[0] + u[1] * v[1])))
        for i, u in enumerate(dirs)
        for v in dirs[i + 1 :]
    )


def _floor_share(pts: _Pts, f0: _Piece, f3: _Piece, line) -> float:
    """The smaller share of the points of floor pieces f0 and f3 within the band of line
    (cx, cy, dx, dy), as _judge_window tests the outer corner's floor."""
    cx, cy, dx, dy = line
    z = np.concatenate([pts.z[s : e + 1] for s, e in f0.parts + f3.parts])
    inband = np.abs(((z - complex(cx, cy)) * complex(dx, -dy)).imag) <= pts.band  # |cross(d, p - c)|
    return min(np.count_nonzero(inband[: f0.n]) / f0.n, np.count_nonzero(inband[f0.n :]) / f3.n)


def _fast_chain(pts: _Pts, pieces: list, kind: str, p: FeatureParams) -> int | None:
    """Start of the chain the careful pass's _choose_chain would pick when that chain passes
    every test (rank 0, most points, first of equals) and no neighbour meets its ends; None
    otherwise."""
    pattern = list(_PATTERN[kind])
    need = len(pattern) + 1
    joints = [_fast_joint(a, b, p) for a, b in pairwise(pieces)]
    best, best_score = None, -1
    for i in range(len(pieces) - need + 1):
        if joints[i : i + need - 1] != pattern:
            continue
        win = pieces[i : i + need]
        score = sum(pc.n for pc in win)
        if score <= best_score:
            continue
        dirs = [(pc.dx, pc.dy) for pc in win[:3]]
        counts = [pc.n for pc in win[:3]]
        if kind == "outer":
            f0, f3 = win[0], win[3]
            floor = _line_of_moments([a + b for a, b in zip(f0.mom, f3.mom)], f3.lx - f0.fx, f3.ly - f0.fy)
            if _floor_share(pts, f0, f3, floor) < p.floor_inlier_fraction:
                continue
            dirs[0] = floor[2:]
            counts[0] += f3.n
        if _min_angle_deg(dirs) < p.min_angle_between_lines_deg or min(counts) < p.min_points_per_face:
            continue
        best, best_score = i, score
    # A neighbour meeting an end of the chain at a joint means the pieces around it are not
    # what the careful pass would have (a piece straddling a joint, a face cut in two): the
    # careful pass's breakpoint refinement decides then.
    if best is not None and (
        (best > 0 and joints[best - 1] is not None)
        or (best + need < len(pieces) and joints[best + need - 1] is not None)
    ):
        return None
    return best


def _chain_lines(mom: list, ends_first: list, ends_last: list, kind: str) -> list:
    """The three lines (cx, cy, dx, dy) of a chain's pieces from their moment sums and end
    points (rows of _Pts.A): the pieces' own fits, but for the outer corner the floor fitted
    to both floor pieces, oriented from the first piece's first point to the last's last."""
    fits = [
        _line_of_moments(mo, b[_X] - a[_X], b[_Y] - a[_Y]) for mo, a, b in zip(mom[:3], ends_first, ends_last)
    ]
    if kind == "outer":
        a, b = ends_first[0], ends_last[3]
        fits[0] = _line_of_moments([u + v for u, v in zip(mom[0], mom[3])], b[_X] - a[_X], b[_Y] - a[_Y])
    return fits


@dataclass(eq=False, slots=True)
class _Chain:
    """The chain during refinement: pieces (beam order) with the three lines fitted to them."""

    pieces: list  # q _Piece, each judged by the line of its face
    lines: list  # three (cx, cy, dx, dy), mm
    lab: np.ndarray | None = None  # (m,) piece of each point, -1 for none
    on: np.ndarray | None = None  # indices of the labelled points
    D: np.ndarray | None = None  # (3, m) signed distances from the lines, mm
    settled: bool = False  # the lines reproduce lab


def _distances(pts: _Pts, lines: list) -> np.ndarray:
    """(3, m) signed distances (mm) of all points from the lines, positive on the lidar's side."""
    NH = []
    for cx, cy, dx, dy in lines:
        nx, ny = _facing(cx, cy, dx, dy)
        NH.append((nx, ny, -(nx * cx + ny * cy)))
    # Rows x, y, 1 of A: n . p - h in one product.
    return np.array(NH) @ pts.A[:3]


def _grow_down(ok: np.ndarray, beams: np.ndarray, i0: int, max_gap: int) -> int:
    """_grow(ok, beams, i0, -1, max_gap): the first point index reached going down from i0."""
    # Beams rise by at least one per point: a point farther than max_gap + 1 points away is
    # farther than max_gap + 1 beams, so nothing in reach means no growth.
    if not ok[max(i0 - max_gap - 1, 0) : i0].any():
        return i0
    cand = ok[:i0].nonzero()[0]
    if cand.size == 0 or beams[i0] - beams[cand[-1]] > max_gap + 1:
        return i0
    breaks = np.flatnonzero(np.diff(beams[cand]) > max_gap + 1)
    return int(cand[breaks[-1] + 1]) if breaks.size else int(cand[0])


def _grow_up(ok: np.ndarray, beams: np.ndarray, i0: int, max_gap: int) -> int:
    """_grow(ok, beams, i0, +1, max_gap): the last point index reached going up from i0."""
    if not ok[i0 + 1 : i0 + max_gap + 2].any():  # nothing in reach (see _grow_down)
        return i0
    cand = ok[i0 + 1 :].nonzero()[0]
    if cand.size == 0:
        return i0
    cand += i0 + 1
    if beams[cand[0]] - beams[i0] > max_gap + 1:
        return i0
    breaks = np.flatnonzero(np.diff(beams[cand]) > max_gap + 1)
    return int(cand[breaks[0]]) if breaks.size else int(cand[-1])


def _fast_assign(pts: _Pts, ch: _Chain, kind: str, scan: Scan, p: FeatureParams):
    """_assign for chain ch: ((m,) new piece of each point or -1, (3, m) distances from the
    lines), or None where _assign would raise."""
    lop = _LINE_OF_PIECE[kind]
    beams, pcs = pts.beams, ch.pieces
    D = _distances(pts, ch.lines)
    ok = np.abs(D) <= pts.band
    # The visible surface switches at the beam through each joint (fractional beam index u).
    u = []
    start, step = scan.start_angle_rad, scan.step_rad
    for j in range(len(lop) - 1):
        ax, ay, adx, ady = ch.lines[lop[j]]
        bx, by, bdx, bdy = ch.lines[lop[j + 1]]
        cr = adx * bdy - ady * bdx
        if abs(cr) < 1e-12:
            return None
        t = ((bx - ax) * bdy - (by - ay) * bdx) / cr
        ref = pcs[j].lb
        delta = math.atan2(ay + t * ady, ax + t * adx) - (start + step * ref)
        u.append(ref + math.atan2(math.sin(delta), math.cos(delta)) / step)
    if any(b <= a for a, b in pairwise(u)) or u[0] < pcs[0].fb or u[-1] > pcs[-1].lb:
        return None
    lo = _grow_down(ok[lop[0]], beams, pcs[0].first, p.max_gap_beams)
    hi = _grow_up(ok[lop[-1]], beams, pcs[-1].last, p.max_gap_beams) + 1
    # Piece j holds the points from the first beam at or past u[j - 1] up to the one before
    # u[j] (searchsorted(u, beam, "right") == j), within [lo, hi).
    cuts = [lo] + [min(max(c, lo), hi) for c in np.searchsorted(beams, u).tolist()] + [hi]
    lab = np.full(beams.size, -1)
    for j, lk in enumerate(lop):
        a, b = cuts[j], cuts[j + 1]
        lab[a:b][ok[lk, a:b]] = j
    return lab, D


def _fast_fit(pts: _Pts, lab: np.ndarray, kind: str, p: FeatureParams) -> _Chain | None:
    """The chain of labels lab with its lines refitted; None where _check_counts(minimum=2)
    would raise. Labels are non-decreasing along the labelled points (pieces in beam order)."""
    q = len(_LINE_OF_PIECE[kind])
    mom = ((lab == _PIECE_IDS[:q]) @ pts.A[:6].T).tolist()
    counts = [int(mo[_N]) for mo in mom]
    floor = counts[0] + counts[-1] if q == 4 else counts[0]
    if min(floor, counts[1], counts[2]) < 2:
        return None
    if q == 4 and min(counts[0], counts[3]) < min(2, p.min_segment_points):
        return None
    on = (lab >= 0).nonzero()[0]
    heads = [0]
    for c in counts[:-1]:
        heads.append(heads[-1] + c)
    tails = [h + c - 1 for h, c in zip(heads, counts)]
    idx = on[heads + tails]
    ends = pts.A[:, idx].T.tolist()
    idx = idx.tolist()
    lines = _chain_lines(mom, ends[:q], ends[q:], kind)
    pieces = [
        _Piece(None, mo, idx[j], idx[q + j], ends[j], ends[q + j], lines[lk])
        for j, (mo, lk) in enumerate(zip(mom, _LINE_OF_PIECE[kind]))
    ]
    return _Chain(pieces, lines, lab, on)


def _fast_refine(pts: _Pts, chain: list, kind: str, scan: Scan, p: FeatureParams) -> _Chain | None:
    """_refine_chain from the chosen pieces: assign and refit until the labels stop changing,
    at most refit_iterations assignments, the last one kept as it is (as _refine_chain does).
    The chain returned has its lines fitted to its labels and their distances D; None where
    the careful pass would raise."""
    heads = [(pc.fx, pc.fy) for pc in chain]
    tails = [(pc.lx, pc.ly) for pc in chain]
    ch = _Chain(chain, _chain_lines([pc.mom for pc in chain], heads, tails, kind))
    for _ in range(p.refit_iterations):
        got = _fast_assign(pts, ch, kind, scan, p)
        if got is None:
            return None
        lab, D = got
        if ch.lab is not None and np.array_equal(lab, ch.lab):
            ch.D, ch.settled = D, True
            return ch
        ch = _fast_fit(pts, lab, kind, p)
        if ch is None:
            return None
    ch.D = _distances(pts, ch.lines)
    return ch


def _fast_verified(pts: _Pts, ch: _Chain, kind: str, p: FeatureParams) -> bool:
    """What _check_counts and _verify ask of the refined chain: enough points on every line
    and floor piece, joints that meet in the wanted pattern, both floor pieces in the band of
    the floor line, lines far enough from parallel."""
    counts = [pc.n for pc in ch.pieces]
    floor = counts[0] + counts[-1] if kind == "outer" else counts[0]
    if min(floor, counts[1], counts[2]) < p.min_points_per_face:
        return False
    pcs = ch.pieces
    if [_fast_joint(a, b, p) for a, b in pairwise(pcs)] != list(_PATTERN[kind]):
        return False
    if kind == "outer":
        if min(counts[0], counts[3]) < min(p.min_points_per_face, p.min_segment_points):
            return False
        # Settled, every labelled point lies in the band of the lines fitted to the labels.
        if not ch.settled:
            inband = np.abs(ch.D[0]) <= pts.band
            for j in (0, 3):
                if np.count_nonzero(inband & (ch.lab == j)) < p.floor_inlier_fraction * counts[j]:
                    return False
    return _min_angle_deg([ln[2:] for ln in ch.lines]) >= p.min_angle_between_lines_deg


def _fast_feature(pts: _Pts, ch: _Chain, kind: str, n_beams: int) -> CornerFeature:
    """The CornerFeature of a refined chain: what _build_feature gives for its pieces."""
    lop = _LINE_OF_PIECE[kind]
    counts = [pc.n for pc in ch.pieces]
    line_of = np.repeat(_LOP[kind], counts)  # labelled points are in piece order
    labels = np.full(n_beams, -1, dtype=np.int64)
    labels[pts.beams[ch.on]] = line_of
    # The distances are from the lines fitted to these labels: fit_line_tls's residuals.
    own = ch.D.ravel()[line_of * pts.beams.size + ch.on]
    sq = np.bincount(line_of, weights=own * own, minlength=3).tolist()
    per_line = [0, 0, 0]
    for c, lk in zip(counts, lop):
        per_line[lk] += c
    lines = [
        Line2D(np.array([cx, cy]), np.array([dx, dy]), n, math.sqrt(sq_k / n))
        for (cx, cy, dx, dy), n, sq_k in zip(ch.lines, per_line, sq)
    ]
    segments = tuple((pc.fb, pc.lb, lk) for pc, lk in zip(ch.pieces, lop))
    return CornerFeature(kind, tuple(lines), labels, segments)


def _fast_extract(scan: Scan, kind: str, p: FeatureParams) -> CornerFeature | None:
    """extract_corner's lean pass: the feature when the view is clean, else None."""
    pts = _fast_points(scan, p)
    if pts is None:
        return None
    pieces = _fast_pieces(pts, _fast_tiles(pts, scan.step_rad, p), p)
    start = _fast_chain(pts, pieces, kind, p)
    if start is None:
        return None
    ch = _fast_refine(pts, pieces[start : start + len(_LINE_OF_PIECE[kind])], kind, scan, p)
    if ch is None or not _fast_verified(pts, ch, kind, p):
        return None
    return _fast_feature(pts, ch, kind, scan.n_beams)


# --------------------------------------------------------------------------------------------


def extract_corner(
    scan: Scan, kind: str = "inner", scan_id=None, params: FeatureParams | None = None
) -> CornerFeature:
    """Find the fixture corner in one scan: three lines and the beam labels.

    scan:    the ranges (lidar frame; beam i at start_angle_rad + i * step_rad).
    kind:    "inner" (three faces, two concave joints) or "outer" (floor, wall, wall, floor).
    scan_id: names the scan in error messages ("?" if not given).
    Raises FeatureError (DegenerateScanError for nearly parallel lines) with the reason when the
    scan does not show the feature.

    The lean pass (:func:`_fast_extract`) answers clean views; whenever one of its own checks
    fails, the careful pass below decides, and it alone raises.
    """
    sid = "?" if scan_id is None else scan_id
    p = _DEFAULT_PARAMS if params is None else params
    if kind not in KINDS:
        raise ValueError(f"scan {sid}: kind must be one of {KINDS}, got {kind!r}")
    feature = _fast_extract(scan, kind, p)
    if feature is not None:
        return feature
    return _careful_extract(scan, kind, sid, p)


def _careful_extract(scan: Scan, kind: str, sid, p: FeatureParams) -> CornerFeature:
    """The careful pass of :func:`extract_corner` (module docstring, steps 1-4)."""
    valid = scan.valid() & (scan.ranges_mm <= p.max_range_mm)
    beams = np.flatnonzero(valid)
    if beams.size == 0:
        raise FeatureError(sid, "no returns")
    P = scan.points_xy()[beams]
    r = scan.ranges_mm[beams]
    band = max(p.inlier_mm, p.inlier_k * _noise_sigma_mm(r, beams))

    S = _summarise(P, beams, _segments(P, beams, r, scan.step_rad, band, p))
    start = _choose_chain(S, P, kind, band, p, sid, beams.size)
    q = len(_LINE_OF_PIECE[kind])
    pieces = _refine_chain(P, beams, S.idx[start : start + q], kind, band, scan, p, sid)
    _check_counts(pieces, kind, p, sid)
    floor = np.concatenate((pieces[0], pieces[-1])) if kind == "outer" else None
    line_idx = [floor, pieces[1], pieces[2], floor] if kind == "outer" else pieces
    _verify(_summarise(P, beams, pieces, line_idx), P, kind, band, p, sid)
    return _build_feature(P, beams, pieces, kind, scan.n_beams)


def _build_feature(P, beams, pieces, kind, n_beams) -> CornerFeature:
    lines_of = _LINE_OF_PIECE[kind]
    labels = np.full(n_beams, -1, dtype=np.int64)
    lines = []
    for k in range(3):
        idx = np.concatenate([pc for pc, lk in zip(pieces, lines_of) if lk == k])
        lines.append(fit_line_tls(P[idx]))
        labels[beams[idx]] = k
    segments = tuple((int(beams[pc[0]]), int(beams[pc[-1]]), int(lk)) for pc, lk in zip(pieces, lines_of))
    return CornerFeature(kind, tuple(lines), labels, segments)
