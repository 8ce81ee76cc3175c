"""The fast pass of cellcal.features over many scans at once: the same features as
extract_corner gives each scan, with the per-scan Python of the heavy stages turned into
array operations over the concatenated returns of all scans.

Each stage does what its per-scan function in cellcal.features.fast does (the helpers name it),
for every scan still in the batch:

1. the valid returns and their band (returns.valid_returns): one mask over the (scans, beams)
   range table, the noise medians from the rows of one sorted table;
2. the chord split (fast._fast_tiles) level by level: at every level the farthest point of
   every open piece of every scan comes from one maximum.reduceat;
3. merging into pieces and choosing the chain (fast._fast_pieces, fast._fast_chain) per scan:
   they are a few float operations per piece;
4. the chain's refinement (fast._fast_refine: _fast_assign, _fast_fit) for all chains at once,
   with per-scan segment sums (bincount) and growth by runs of members;
5. the checks of the refined chain and the feature (fast._fast_verified, fast._fast_feature).

A scan any stage cannot answer leaves the batch and the careful pass decides it alone, as
extract_corner does after its own fast pass; it raises there, and its FeatureError is returned
in its place. Where the per-scan pass sums in another order (a matrix product against a
bincount) the lines agree to rounding (about 1e-13 rad / mm); tests/cellcal/test_batch_features.py
compares the two over clutter, spikes, dropouts and degenerate views.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FeatureError
from ..fixture import FixtureKind
from ..scan import Scan
from .careful import careful_extract
from .fast import (
    _X,
    _Y,
    _fast_chain,
    _fast_pieces,
    _Pts,
    beam_trig,
)
from .feature import DEFAULT_PARAMS, LINE_OF_PIECE, PATTERN, CornerFeature, FeatureParams
from .lines import Line2D
from .returns import _FLOAT_MAX, SIGMA_PER_MAD, valid_returns

__all__ = ["extract_corners"]

_SQRT6 = float(np.sqrt(6.0))
# Scans per batch: their few hundred thousand returns keep the batch's arrays in the caches;
# larger batches gain no Python and lose to memory traffic.
_CHUNK_SCANS = 512


def extract_corners(
    scans: list[Scan], kind: FixtureKind | str = FixtureKind.INNER, scan_ids=None, params: FeatureParams | None = None
) -> list[CornerFeature | FeatureError]:
    """extract_corner of every scan: for each, its CornerFeature or the FeatureError the
    careful pass raised (DegenerateScanError for nearly parallel lines).

    scans:    the scans (any mix of beam geometries; those sharing one are batched together).
    kind:     the FixtureKind or its name; scan_ids: names for error messages (default "?").
    """
    p = DEFAULT_PARAMS if params is None else params
    kind = FixtureKind.parse(kind)
    ids = ["?"] * len(scans) if scan_ids is None else ["?" if s is None else s for s in scan_ids]
    out: list = [None] * len(scans)
    groups: dict = {}
    for i, s in enumerate(scans):
        groups.setdefault((float(s.start_angle_rad), float(s.step_rad), s.n_beams), []).append(i)
    for geometry, members in groups.items():
        for a in range(0, len(members), _CHUNK_SCANS):
            part = members[a : a + _CHUNK_SCANS]
            for i, f in zip(part, _batch_fast(np.stack([scans[i].ranges_mm for i in part]), geometry, kind, p)):
                out[i] = f
    for i, f in enumerate(out):
        if f is None:
            try:
                out[i] = careful_extract(scans[i], kind, ids[i], p, valid_returns(scans[i], p))
            except FeatureError as e:
                out[i] = e
    return out


class _Batch:
    """The valid returns of n scans of one beam geometry, concatenated in scan and beam order.

    sc (M,) the scan of each return (0..n-1); beams (M,) its beam index; r (M,) range, mm;
    A (7, M) the rows of fast._Pts.A (x, y, 1, xx, xy, yy, beam); z (M,) x + iy, mm;
    band (n,) each scan's inlier half width, mm; off (n + 1,) where each scan's returns start.
    """

    def __init__(self, R: np.ndarray, cos: np.ndarray, sin: np.ndarray, p: FeatureParams):
        valid = (R > 0) & (R <= min(p.max_range_mm, _FLOAT_MAX))
        flat = valid.ravel().nonzero()[0]
        n, nb = R.shape
        self.n = n
        self.sc = flat // nb
        self.beams = flat - self.sc * nb
        self.r = R.ravel()[flat]
        self.off = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.count_nonzero(valid, axis=1), out=self.off[1:])
        self.band = np.maximum(p.inlier_mm, p.inlier_k * self._noise_sigma())
        M = flat.size
        A = np.empty((7, M))
        np.multiply(cos[self.beams], self.r, out=A[_X])
        np.multiply(sin[self.beams], self.r, out=A[_Y])
        A[2] = 1.0
        np.multiply(A[_X], A[_X], out=A[3])
        np.multiply(A[_X], A[_Y], out=A[4])
        np.multiply(A[_Y], A[_Y], out=A[5])
        A[6] = self.beams
        self.A = A
        self.z = A[_X] + 1j * A[_Y]

    def _noise_sigma(self) -> np.ndarray:
        """(n,) returns.noise_sigma_mm of every scan: the median of |second differences| of
        neighbouring beams from one sorted (scans, differences) table padded with inf."""
        r, beams, sc = self.r, self.beams, self.sc
        d2 = np.abs(r[:-2] - 2.0 * r[1:-1] + r[2:])
        use = ((beams[2:] - beams[:-2]) == 2) & (sc[2:] == sc[:-2])
        d2, who = d2[use], sc[:-2][use]
        cnt = np.bincount(who, minlength=self.n)
        sigma = np.zeros(self.n)
        if d2.size == 0:
            return sigma
        first = np.zeros(self.n, dtype=np.int64)
        np.cumsum(cnt[:-1], out=first[1:])
        table = np.full((self.n, int(cnt.max())), np.inf)
        table[who, np.arange(d2.size) - first[who]] = d2
        table.sort(axis=1)
        ok = cnt >= 5
        rows = np.flatnonzero(ok)
        h = cnt[rows] // 2
        med = table[rows, h]
        even = cnt[rows] % 2 == 0
        med[even] = 0.5 * (table[rows[even], h[even] - 1] + table[rows[even], h[even]])
        sigma[rows] = SIGMA_PER_MAD * med / _SQRT6
        return sigma

    def pts(self, i: int) -> _Pts:
        """Scan i's returns as the fast pass holds them (views into the batch)."""
        a, b = int(self.off[i]), int(self.off[i + 1])
        return _Pts(self.beams[a:b], self.r[a:b], self.A[:, a:b], self.z[a:b], float(self.band[i]))


def _batch_fast(R: np.ndarray, geometry: tuple, kind: FixtureKind, p: FeatureParams) -> list:
    """fast.fast_extract of every row of the range table R (n, beams): a CornerFeature, or
    None where the careful pass must decide."""
    start_angle, step, nb = geometry
    cos, sin = beam_trig(start_angle, step, nb)
    b = _Batch(R, cos, sin, p)
    out: list = [None] * b.n
    if not b.beams.size:
        return out
    ts, te = _batch_tiles(b, step, p)
    if kind is FixtureKind.INNER:
        chosen = _batch_chains(b, _batch_pieces(b, ts, te, p), p)
    else:
        chosen = _scan_chains(b, ts, te, kind, p)
    if chosen is None:
        return out
    scans, mom, head, tail = chosen
    refined = _batch_refine(b, scans, mom, head, tail, kind, step, start_angle, p)
    for i, f in zip(scans.tolist(), _features_of(b, scans, *refined, kind, p, nb)):
        out[i] = f
    return out


def _scan_chains(b: _Batch, ts: np.ndarray, te: np.ndarray, kind: FixtureKind, p: FeatureParams):
    """fast._fast_pieces and fast._fast_chain scan by scan (the outer corner's floor test
    reads the points of two pieces per window): (scans (K,), moments (K, q, 6), first and
    last point (K, q) of each chosen piece among its scan's returns), or None for no chain."""
    who = b.sc[ts]
    local_s = (ts - b.off[who]).tolist()
    local_e = (te - b.off[who]).tolist()
    bounds = np.searchsorted(who, np.arange(b.n + 1)).tolist()
    q = len(LINE_OF_PIECE[kind])
    scans, mom, head, tail = [], [], [], []
    for i in range(b.n):
        if b.off[i + 1] - b.off[i] < 3 * p.min_points_per_face:
            continue
        pts = b.pts(i)
        lo, hi = bounds[i], bounds[i + 1]
        pieces = _fast_pieces(pts, list(zip(local_s[lo:hi], local_e[lo:hi])), p)
        start = _fast_chain(pts, pieces, kind, p)
        if start is not None:
            pcs = pieces[start : start + q]
            scans.append(i)
            mom.append([pc.mom for pc in pcs])
            head.append([pc.first for pc in pcs])
            tail.append([pc.last for pc in pcs])
    if not scans:
        return None
    return np.array(scans), np.array(mom), np.array(head, dtype=np.int64), np.array(tail, dtype=np.int64)


def _batch_tiles(b: _Batch, step: float, p: FeatureParams) -> list:
    """fast._fast_tiles of every scan: the first and last point (into the batch) of every
    tile, (T,) each, in batch order (every scan's tiles in beam order, tiling its returns)."""
    x, y, beams, r = b.A[_X], b.A[_Y], b.beams, b.r
    band = b.band[b.sc]
    gap = beams[1:] - beams[:-1]
    dx, dy = x[1:] - x[:-1], y[1:] - y[:-1]
    per_beam = abs(step) / math.sin(math.radians(p.min_grazing_deg))
    lim = band[:-1] + gap * per_beam * np.maximum(r[:-1], r[1:])
    cut = ((gap > p.max_gap_beams + 1) | (dx * dx + dy * dy > lim * lim) | (b.sc[1:] != b.sc[:-1])).nonzero()[0]
    s = np.r_[0, cut + 1]
    e = np.r_[cut, beams.size - 1]
    done_s, done_e = [], []
    short = e - s + 1 < p.min_segment_points
    done_s.append(s[short])
    done_e.append(e[short])
    s, e = s[~short], e[~short]
    z = b.z
    while s.size:
        leaf = e - s < 2
        done_s.append(s[leaf])
        done_e.append(e[leaf])
        s, e = s[~leaf], e[~leaf]
        if not s.size:
            break
        L = e - s - 1  # interior points of each open piece
        head = np.zeros(s.size, dtype=np.int64)
        np.cumsum(L[:-1], out=head[1:])
        seg = np.repeat(np.arange(s.size), L)
        idx = np.arange(seg.size) - head[seg] + s[seg] + 1
        zs = z[s]
        v = z[e] - zs
        w = z[idx] - zs[seg]
        nil = v == 0
        dist = np.abs((w * v.conjugate()[seg]).imag)  # |cross(v, w)| = distance * |v|
        tol = band[s] * np.abs(v)
        if nil.any():
            at = nil[seg]
            dist[at] = np.abs(w[at])
            tol[nil] = band[s[nil]]
        top = np.maximum.reduceat(dist, head)
        hit = np.flatnonzero(dist == top[seg])
        first = hit[np.r_[True, seg[hit[1:]] != seg[hit[:-1]]]]  # argmax: the first of equals
        k = idx[first]
        fit = top <= tol
        done_s.append(s[fit])
        done_e.append(e[fit])
        s, e, k = s[~fit], e[~fit], k[~fit]
        s, e = np.concatenate((s, k + 1)), np.concatenate((k, e))
    ts = np.concatenate(done_s)
    te = np.concatenate(done_e)
    order = np.argsort(ts, kind="stable")
    return ts[order], te[order]


class _Geom:
    """Pieces as fast._Piece holds them, stacked (any shape ...): the line each is judged by
    (cx, cy, dx, dy), its end points (fx, fy), (lx, ly) and end beams fb, lb, its own centroid
    (mx, my) and mean spacing of neighbouring beams' points (mm)."""

    def __init__(self, b: _Batch, first: np.ndarray, last: np.ndarray, mom: np.ndarray, line: np.ndarray | None = None):
        self.fx, self.fy, self.fb = b.A[_X][first], b.A[_Y][first], b.beams[first]
        self.lx, self.ly, self.lb = b.A[_X][last], b.A[_Y][last], b.beams[last]
        self.mx, self.my = mom[..., 0] / mom[..., 2], mom[..., 1] / mom[..., 2]
        if line is None:
            line = _lines_of_moments(mom, self.lx - self.fx, self.ly - self.fy)
        self.line = line
        self.cx, self.cy, self.dx, self.dy = (line[..., j] for j in range(4))
        self.spacing = np.hypot(self.lx - self.fx, self.ly - self.fy) / np.maximum(self.lb - self.fb, 1)

    def take(self, idx) -> _Geom:
        """The pieces at idx (an index into the leading axes)."""
        g = object.__new__(_Geom)
        for k, v in vars(self).items():
            setattr(g, k, v[idx])
        return g


# Joint codes of _joint_codes: fast._fast_joint's None, "", "concave", "convex".
_APART, _MEET, _CONCAVE, _CONVEX = -1, 0, 1, 2
_CODE = {"concave": _CONCAVE, "convex": _CONVEX}


def _joint_codes(a: _Geom, c: _Geom, p: FeatureParams) -> np.ndarray:
    """fast._fast_joint of every piece a and the next piece c (arrays of one shape): codes."""
    cr = a.dx * c.dy - a.dy * c.dx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((c.cx - a.cx) * c.dy - (c.cy - a.cy) * c.dx) / cr
    jx, jy = a.cx + t * a.dx, a.cy + t * a.dy
    gap = np.maximum(c.fb - a.lb, 1)
    with np.errstate(invalid="ignore"):
        meet = (
            (np.abs(cr) > 1e-12)
            & (gap - 1 <= p.max_gap_beams)
            & (np.hypot(jx - a.lx, jy - a.ly) <= p.corner_tolerance_mm + (gap + 1) * a.spacing)
            & (np.hypot(jx - c.fx, jy - c.fy) <= p.corner_tolerance_mm + (gap + 1) * c.spacing)
        )
    nax, nay, _ = _facing_rows(a.line)
    ncx, ncy, _ = _facing_rows(c.line)
    sa = nax * (c.mx - jx) + nay * (c.my - jy)
    sb = ncx * (a.mx - jx) + ncy * (a.my - jy)
    kind = np.where((sa > 0) & (sb > 0), _CONCAVE, np.where((sa < 0) & (sb < 0), _CONVEX, _MEET))
    return np.where(meet, kind, _APART)


def _angles_ok(d: np.ndarray, p: FeatureParams) -> np.ndarray:
    """(k,) fast._min_angle_deg of the three unit directions d (k, 3, 2) at least
    min_angle_between_lines_deg."""
    ok = np.ones(d.shape[0], dtype=bool)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        u, v = d[:, i], d[:, j]
        ang = np.degrees(np.arctan2(np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]), np.abs(u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1])))
        ok &= ang >= p.min_angle_between_lines_deg
    return ok


def _energies(mom: np.ndarray) -> np.ndarray:
    """fast._energy_of_moments of stacked moment sums mom (..., 6), mm^2."""
    sx, sy, n, sxx, sxy, syy = (mom[..., j] for j in range(6))
    a = sxx - sx * sx / n
    b = sxy - sx * sy / n
    c = syy - sy * sy / n
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)


class _Pieces:
    """fast._fast_pieces of every scan: P pieces in batch order. scan (P,); first, last (P,)
    their end points (into the batch); mom (P, 6) moment sums; geom their _Geom."""

    def __init__(self, b: _Batch, ts: np.ndarray, te: np.ndarray, p: FeatureParams):
        mom_all = np.add.reduceat(b.A[:6], ts, axis=1).T
        long = te - ts + 1 >= p.min_segment_points
        s, e, mom = ts[long], te[long], mom_all[long]
        who = b.sc[s]
        T = s.size
        en = _energies(mom)
        rank = np.arange(T) - np.searchsorted(who, who)
        limit = p.split_gain_sigma2 * (b.band / p.inlier_k) ** 2
        # Merging runs along each scan's tiles in order: one step per tile rank for all scans.
        by_rank = np.argsort(rank, kind="stable")
        bounds = np.searchsorted(rank[by_rank], np.arange((rank.max() + 2) if T else 1))
        new_piece = np.ones(T, dtype=bool)
        run = np.empty((T, 6))  # the running sum of each tile's piece after the tile
        cur = np.zeros((b.n, 6))
        cur_en = np.zeros(b.n)
        last_end = np.zeros(b.n, dtype=np.int64)
        has = np.zeros(b.n, dtype=bool)
        for t in range(bounds.size - 1):
            idx = by_rank[bounds[t] : bounds[t + 1]]
            sc = who[idx]
            both = cur[sc] + mom[idx]
            e_both = _energies(both)
            near = has[sc] & (b.beams[s[idx]] - b.beams[last_end[sc]] - 1 <= p.max_gap_beams)
            with np.errstate(invalid="ignore"):
                merge = near & (e_both - cur_en[sc] - en[idx] <= limit[sc])
            new_piece[idx] = ~merge
            run[idx] = cur[sc] = np.where(merge[:, None], both, mom[idx])
            cur_en[sc] = np.where(merge, e_both, en[idx])
            last_end[sc] = e[idx]
            has[sc] = True
        starts = np.flatnonzero(new_piece)
        ends = np.r_[starts[1:], T] - 1
        total = run[ends]
        self.scan = who[starts]
        self.first, self.last = s[starts], e[ends]
        self.mom = total
        self.geom = _Geom(b, self.first, self.last, total)


def _batch_pieces(b: _Batch, ts: np.ndarray, te: np.ndarray, p: FeatureParams) -> _Pieces:
    return _Pieces(b, ts, te, p)


def _batch_chains(b: _Batch, pc: _Pieces, p: FeatureParams):
    """fast._fast_chain of every scan for the inner corner (three pieces, two concave joints):
    (scans (K,), moments (K, 3, 6), first and last point (K, 3) of each chosen piece among its
    scan's returns), or None for no chain."""
    P = pc.scan.size
    if P < 3:
        return None
    g = pc.geom
    codes = np.full(P, _APART)  # codes[j]: the joint of pieces j and j + 1
    same = pc.scan[1:] == pc.scan[:-1]
    codes[:-1] = np.where(same, _joint_codes(g.take(slice(0, -1)), g.take(slice(1, None)), p), _APART)
    i = np.arange(P - 2)
    n = pc.mom[:, 2]
    win = (pc.scan[i] == pc.scan[i + 2]) & (codes[i] == _CONCAVE) & (codes[i + 1] == _CONCAVE)
    enough = (b.off[1:] - b.off[:-1]) >= 3 * p.min_points_per_face
    win &= enough[pc.scan[i]]
    w3 = i[win][:, None] + np.arange(3)
    win_ok = (n[w3] >= p.min_points_per_face).all(axis=1)
    win_ok &= _angles_ok(np.stack([g.dx[w3], g.dy[w3]], axis=-1), p)
    start = i[win][win_ok]
    if not start.size:
        return None
    score = n[start] + n[start + 1] + n[start + 2]
    sc = pc.scan[start]
    order = np.lexsort((start, -score, sc))  # per scan: most points, the first of equals
    start, sc = start[order], sc[order]
    best = np.r_[True, sc[1:] != sc[:-1]]
    start, sc = start[best], sc[best]
    # A neighbour meeting an end of the chain: the careful pass decides (fast._fast_chain).
    before = np.where(start > 0, codes[np.maximum(start - 1, 0)], _APART)
    lone = (before == _APART) & (codes[start + 2] == _APART)
    start, sc = start[lone], sc[lone]
    if not start.size:
        return None
    w3 = start[:, None] + np.arange(3)
    off = b.off[sc][:, None]
    return sc, pc.mom[w3], pc.first[w3] - off, pc.last[w3] - off


def _facing_rows(L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals (nx, ny) of the lines L (..., 4) = (cx, cy, dx, dy) turned towards the lidar
    origin, and their offsets h = -(n . c): n . p + h is the signed distance (fast._distances)."""
    cx, cy, dx, dy = L[..., 0], L[..., 1], L[..., 2], L[..., 3]
    towards = dx * cy - dy * cx > 0
    nx = np.where(towards, dy, -dy)
    ny = np.where(towards, -dx, dx)
    return nx, ny, -(nx * cx + ny * cy)


def _lines_of_moments(mom: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
    """fast._line_of_moments of stacked moment sums mom (..., 6): lines (..., 4) (cx, cy, dx, dy)."""
    sx, sy, n, sxx, sxy, syy = (mom[..., j] for j in range(6))
    cx, cy = sx / n, sy / n
    theta = 0.5 * np.arctan2(2.0 * (sxy - sx * cy), (sxx - sx * cx) - (syy - sy * cy))
    dx, dy = np.cos(theta), np.sin(theta)
    flip = dx * ux + dy * uy < 0
    return np.stack([cx, cy, np.where(flip, -dx, dx), np.where(flip, -dy, dy)], axis=-1)


def _chains_lines(mom: np.ndarray, first: np.ndarray, last: np.ndarray, kind: FixtureKind) -> np.ndarray:
    """fast._chain_lines of K chains: mom (K, q, 6), end points first and last (K, q, 2) of
    each piece; lines (K, 3, 4)."""
    u = last[:, :3] - first[:, :3]
    lines = _lines_of_moments(mom[:, :3], u[..., 0], u[..., 1])
    if kind is FixtureKind.OUTER:
        u0 = last[:, 3] - first[:, 0]
        lines[:, 0] = _lines_of_moments(mom[:, 0] + mom[:, 3], u0[:, 0], u0[:, 1])
    return lines


def _run_ends(ok: np.ndarray, at: np.ndarray, c: np.ndarray, beams: np.ndarray, gap: int, up: bool) -> np.ndarray:
    """fast._grow_down / _grow_up of every chain at once: the first (down) or last (up) point
    of the run through the point ``at`` of each chain over in-band points (at itself counts as
    one), neighbours at most ``gap`` beams apart.

    ok (P,) in band; at (K,) one point position per chain, chains in order; c (P,) the chain
    of each point; beams (P,) beam index. Returns (K,) point positions (into P).
    """
    member = ok.copy()
    member[at] = True
    pos = np.flatnonzero(member)
    mc, mb = c[pos], beams[pos]
    step = (mc[1:] != mc[:-1]) | (mb[1:] - mb[:-1] > gap + 1)
    k = np.arange(pos.size)
    origin = np.searchsorted(pos, at)
    if up:
        end = np.where(np.r_[step, True], k, pos.size)
        end = np.minimum.accumulate(end[::-1])[::-1]
        return pos[end[origin]]
    start = np.where(np.r_[True, step], k, 0)
    start = np.maximum.accumulate(start)
    return pos[start[origin]]


def _batch_refine(b: _Batch, scans, mom, head, tail, kind: FixtureKind, step: float, start_angle: float, p: FeatureParams):
    """fast._fast_refine of K chains: scan (K,), the moments (K, q, 6) and first and last
    point (K, q) (among its scan's returns) of each chosen piece. Returns status (K,) (1
    settled, 2 iterations used up, -1 where the per-scan pass gives None), and per chain its
    labels (m,) and distances (3, m) (None for status -1), the final moments, lines (K, 3, 4),
    and first and last point of each piece."""
    lop = LINE_OF_PIECE[kind]
    q = len(lop)
    K = scans.size
    G = p.max_gap_beams
    size = b.off[scans + 1] - b.off[scans]
    mom, head, tail = mom.astype(float), head.copy(), tail.copy()
    gh, gt = b.off[scans][:, None] + head, b.off[scans][:, None] + tail
    first = np.stack([b.A[_X][gh], b.A[_Y][gh]], axis=-1)
    last = np.stack([b.A[_X][gt], b.A[_Y][gt]], axis=-1)
    lines = _chains_lines(mom, first, last, kind)
    lb = b.beams[gt]  # (K, q)
    fb0 = b.beams[gh[:, 0]]
    status = np.zeros(K, dtype=np.int8)  # 0 open, 1 settled, 2 iterations used up, -1 None
    labels: list = [None] * K  # each chain's labels (m,) once settled or used up
    dists: list = [None] * K  # and its (3, m) distances

    # The working set: the points of the open chains, chain after chain (w.* arrays).
    w = _Work(b, scans, size, np.arange(K))
    fitted = False  # every chain in the working set has been fitted once
    for _ in range(p.refit_iterations):
        act = w.chains
        k = act.size
        L = lines[act]
        D = _distances(L, w.size, w.x, w.y)
        ok = np.abs(D) <= w.band
        # The visible surface switches at the beam through each joint (fractional beam u).
        bad = np.zeros(k, dtype=bool)
        u = np.empty((k, q - 1))
        with np.errstate(divide="ignore", invalid="ignore"):
            for j in range(q - 1):
                ax, ay, adx, ady = (L[:, lop[j], i] for i in range(4))
                bx, by, bdx, bdy = (L[:, lop[j + 1], i] for i in range(4))
                cr = adx * bdy - ady * bdx
                bad |= np.abs(cr) < 1e-12
                t = ((bx - ax) * bdy - (by - ay) * bdx) / cr
                ref = lb[act, j]
                delta = np.arctan2(ay + t * ady, ax + t * adx) - (start_angle + step * ref)
                u[:, j] = ref + np.arctan2(np.sin(delta), np.cos(delta)) / step
        bad |= (np.diff(u, axis=1) <= 0).any(axis=1) | (u[:, 0] < fb0[act]) | (u[:, -1] > lb[act, -1])
        bad |= ~np.isfinite(u).all(axis=1)
        loc = w.loc
        # Growth from each chain's end points: members after (before) the start point do not
        # change the run that ends (begins) there, so every in-band point is a member.
        at = w.start[:-1] + head[act, 0]
        lo = loc[_run_ends(ok[lop[0]], at, w.pc, w.beams, G, up=False)]
        at = w.start[:-1] + tail[act, -1]
        hi = loc[_run_ends(ok[lop[-1]], at, w.pc, w.beams, G, up=True)] + 1
        # Piece j holds the points from the first beam at or past u[j - 1] up to the one before
        # u[j], within [lo, hi) (fast._fast_assign's cuts): the beams below u are those below
        # ceil(u), found in the (chain, beam) keys.
        step_at = np.zeros(loc.size + 1, dtype=np.int64)  # +1 where the piece index steps up
        for j in range(q - 1):
            ceil_u = np.ceil(np.where(bad, 0.0, u[:, j])).astype(np.int64)
            below = np.searchsorted(w.key, w.chains_key + ceil_u) - w.start[:-1]
            np.add.at(step_at, w.start[:-1] + np.minimum(np.maximum(below, lo), hi), 1)
        # Each chain's steps end at its own last point: take them off again at the next chain.
        np.add.at(step_at, w.start[1:], -(q - 1))
        piece = np.cumsum(step_at[:-1])
        edge = np.zeros(loc.size + 1, dtype=np.int64)
        np.add.at(edge, w.start[:-1] + lo, 1)
        np.add.at(edge, w.start[:-1] + hi, -1)
        inside = np.cumsum(edge[:-1]) > 0
        new = np.where(inside & np.choose(piece, [ok[lk] for lk in lop]), piece, -1)
        status[act[bad]] = -1
        if fitted:
            same = ~np.logical_or.reduceat(new != w.lab, w.start[:-1])
            settled = same & ~bad
        else:
            settled = np.zeros(k, dtype=bool)
        for c, a, z in zip(act[settled].tolist(), w.start[:-1][settled].tolist(), w.start[1:][settled].tolist()):
            status[c] = 1
            labels[c], dists[c] = w.lab[a:z], D[:, a:z]
        go = ~bad & ~settled
        if not go.any():
            w = None
            break
        # Refit the chains whose labels moved (fast._fast_fit).
        on = (new >= 0) & np.repeat(go, w.size)
        key = w.pc[on] * q + new[on]
        gon = w.g[on]
        A6 = b.A[:6].take(gon, axis=1)
        m = np.stack([np.bincount(key, weights=A6[j], minlength=k * q) for j in range(6)], axis=1)
        m = m.reshape(k, q, 6)
        counts = m[:, :, 2]
        floor = counts[:, 0] + counts[:, -1] if q == 4 else counts[:, 0]
        short = np.minimum(floor, np.minimum(counts[:, 1], counts[:, 2])) < 2
        if q == 4:
            short |= np.minimum(counts[:, 0], counts[:, 3]) < min(2, p.min_segment_points)
        status[act[go & short]] = -1
        fit = go & ~short
        # Labelled points run in (chain, piece) order: each piece's first and last point.
        every = np.arange(k * q)
        f = np.flatnonzero(fit)
        lo_i = np.searchsorted(key, every, "left").reshape(k, q)[f]
        hi_i = np.searchsorted(key, every, "right").reshape(k, q)[f] - 1
        locon = loc[on]
        gh, gt = gon[lo_i], gon[hi_i]
        ca = act[f]
        mom[ca], head[ca], tail[ca] = m[f], locon[lo_i], locon[hi_i]
        first = np.stack([b.A[_X][gh], b.A[_Y][gh]], axis=-1)
        last = np.stack([b.A[_X][gt], b.A[_Y][gt]], axis=-1)
        lines[ca] = _chains_lines(m[f], first, last, kind)
        lb[ca] = b.beams[gt]
        fb0[ca] = b.beams[gh[:, 0]]
        w.lab = new
        w = w.keep(fit)
        fitted = True
    if w is not None and w.chains.size:
        # Iterations used up: the lines fitted last, their labels and distances.
        D = _distances(lines[w.chains], w.size, w.x, w.y)
        for c, a, z in zip(w.chains.tolist(), w.start[:-1].tolist(), w.start[1:].tolist()):
            status[c] = 2
            labels[c], dists[c] = w.lab[a:z], D[:, a:z]
    return status, labels, dists, mom, lines, head, tail


class _Work:
    """The points of the chains ``chains`` (positions into the batch's chain list), chain after
    chain: size (k,) and start (k + 1,) of each chain's run; pc (P,) the run of each point;
    g (P,) its index into the batch; loc (P,) into its scan's returns; x, y, beams, band as
    the batch holds them; lab (P,) its current label (piece, -1 for none)."""

    def __init__(self, b: _Batch, scans, size, chains):
        self.b, self.scans_all, self.size_all = b, scans, size
        self.chains = chains
        self.size = size[chains]
        self.start = np.zeros(chains.size + 1, dtype=np.int64)
        np.cumsum(self.size, out=self.start[1:])
        self.pc = np.repeat(np.arange(chains.size), self.size)
        self.loc = np.arange(self.pc.size) - np.repeat(self.start[:-1], self.size)
        self.g = np.repeat(b.off[scans[chains]], self.size) + self.loc
        self.x, self.y, self.beams = b.A[_X][self.g], b.A[_Y][self.g], b.beams[self.g]
        self.band = np.repeat(b.band[scans[chains]], self.size)
        # (chain, beam) of every point as one sorted key: a chain's beams below a bound are
        # a binary search away.
        self.chains_key = np.arange(chains.size, dtype=np.int64) * (1 << 20)
        self.key = np.repeat(self.chains_key, self.size) + self.beams
        self.lab = np.full(self.pc.size, -1, dtype=np.int64)

    def keep(self, which: np.ndarray) -> _Work:
        """The working set of the chains ``which`` (k,) bool selects, their labels kept."""
        if which.all():
            return self
        nxt = _Work(self.b, self.scans_all, self.size_all, self.chains[which])
        nxt.lab = self.lab[np.repeat(which, self.size)]
        return nxt


def _features_of(b: _Batch, scans, status, labels, dists, mom, lines, head, tail, kind: FixtureKind, p: FeatureParams, nb: int) -> list:
    """fast._fast_verified and fast._fast_feature of every refined chain (status 1 settled,
    2 iterations used up): its CornerFeature, or None (status -1, or a check fails)."""
    lop = LINE_OF_PIECE[kind]
    q = len(lop)
    out: list = [None] * len(status)
    done = np.flatnonzero(status > 0)
    if not done.size:
        return out
    counts = mom[done, :, 2]
    floor = counts[:, 0] + counts[:, -1] if q == 4 else counts[:, 0]
    good = np.minimum(floor, np.minimum(counts[:, 1], counts[:, 2])) >= p.min_points_per_face
    # Every piece judged by the line of its face, with its own ends and centroid (fast._Piece).
    L = lines[done][:, list(lop)]  # (k, q, 4)
    gh = b.off[scans[done]][:, None] + head[done]
    gt = b.off[scans[done]][:, None] + tail[done]
    fx, fy, fb = b.A[_X][gh], b.A[_Y][gh], b.beams[gh]
    lx, ly, lb = b.A[_X][gt], b.A[_Y][gt], b.beams[gt]
    mx, my = mom[done, :, 0] / counts, mom[done, :, 1] / counts
    spacing = np.hypot(lx - fx, ly - fy) / np.maximum(lb - fb, 1)
    nx, ny, _ = _facing_rows(L)
    for j, want in enumerate(PATTERN[kind]):
        a, c = j, j + 1
        ax, ay, adx, ady = (L[:, a, i] for i in range(4))
        bx, by, bdx, bdy = (L[:, c, i] for i in range(4))
        cr = adx * bdy - ady * bdx
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((bx - ax) * bdy - (by - ay) * bdx) / cr
        jx, jy = ax + t * adx, ay + t * ady
        gap = np.maximum(fb[:, c] - lb[:, a], 1)
        meet = (
            (np.abs(cr) > 1e-12)
            & (gap - 1 <= p.max_gap_beams)
            & (np.hypot(jx - lx[:, a], jy - ly[:, a]) <= p.corner_tolerance_mm + (gap + 1) * spacing[:, a])
            & (np.hypot(jx - fx[:, c], jy - fy[:, c]) <= p.corner_tolerance_mm + (gap + 1) * spacing[:, c])
        )
        sa = nx[:, a] * (mx[:, c] - jx) + ny[:, a] * (my[:, c] - jy)
        sb = nx[:, c] * (mx[:, a] - jx) + ny[:, c] * (my[:, a] - jy)
        good &= meet & ((sa > 0) & (sb > 0) if want == "concave" else (sa < 0) & (sb < 0))
    if kind is FixtureKind.OUTER:
        good &= np.minimum(counts[:, 0], counts[:, 3]) >= min(p.min_points_per_face, p.min_segment_points)
        for n in np.flatnonzero(good & (status[done] == 2)).tolist():
            # Settled, every labelled point lies in the band of the lines fitted to the labels.
            c = int(done[n])
            inband = np.abs(dists[c][0]) <= b.band[scans[c]]
            for j in (0, 3):
                if np.count_nonzero(inband & (labels[c] == j)) < p.floor_inlier_fraction * counts[n, j]:
                    good[n] = False
    d = lines[done][:, :, 2:]
    for i, j in ((0, 1), (0, 2), (1, 2)):
        u, v = d[:, i], d[:, j]
        ang = np.degrees(np.arctan2(np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]), np.abs(u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1])))
        good &= ang >= p.min_angle_between_lines_deg
    keep = done[good]
    if not keep.size:
        return out
    return _build(b, scans, keep, labels, dists, lines, fb[good], lb[good], kind, nb, out)


def _build(b: _Batch, scans, keep, labels, dists, lines, fb, lb, kind: FixtureKind, nb: int, out: list) -> list:
    """fast._fast_feature of the verified chains keep (k,): their CornerFeatures into out."""
    lop = LINE_OF_PIECE[kind]
    lop_arr = np.array(lop)
    lab = np.concatenate([labels[c] for c in keep.tolist()])
    size = np.array([labels[c].size for c in keep.tolist()])
    D = np.concatenate([dists[c] for c in keep.tolist()], axis=1)
    k = keep.size
    pc = np.repeat(np.arange(k), size)
    g = np.repeat(b.off[scans[keep]], size) + (np.arange(pc.size) - np.repeat(np.cumsum(size) - size, size))
    on = np.flatnonzero(lab >= 0)
    line_of = lop_arr[lab[on]]
    table = np.full((k, nb), -1, dtype=np.int64)
    table[pc[on], b.beams[g[on]]] = line_of
    own = D[line_of, on]
    key = pc[on] * 3 + line_of
    sq = np.bincount(key, weights=own * own, minlength=3 * k).reshape(k, 3).tolist()
    n_line = np.bincount(key, minlength=3 * k).reshape(k, 3).tolist()
    ln = lines[keep].tolist()
    fb_l, lb_l = fb.tolist(), lb.tolist()
    for n, c in enumerate(keep.tolist()):
        L = [
            Line2D(np.array(v[:2]), np.array(v[2:]), nl, math.sqrt(s / nl))
            for v, nl, s in zip(ln[n], n_line[n], sq[n])
        ]
        segments = tuple((fb_l[n][j], lb_l[n][j], lk) for j, lk in enumerate(lop))
        out[c] = CornerFeature(kind, tuple(L), table[n], segments)
    return out


def _distances(L: np.ndarray, size: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(3, P) signed distances (mm) of points (x, y) (P,) from the lines L (k, 3, 4) of the
    chains whose runs of size (k,) they fill, positive on the lidar's side (fast._distances)."""
    nx, ny, h = _facing_rows(L)  # (k, 3) each
    D = np.empty((3, x.size))
    for j in range(3):
        np.multiply(np.repeat(nx[:, j], size), x, out=D[j])
        D[j] += np.repeat(ny[:, j], size) * y
        D[j] += np.repeat(h[:, j], size)
    return D
