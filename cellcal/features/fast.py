"""The fast pass of cellcal.features: the same stages as the careful pass
(cellcal.features.careful), cut down to what a clean view needs.

Written so that one scan costs a few dozen whole-array numpy calls plus float arithmetic per
segment: points from a cached beam table, segments by chord splitting with the moments of every
piece from one reduceat (a TLS fit of any union of pieces is then a sum of six numbers), merges,
joints and chain windows in plain floats, and the chain refinement with one matrix product for
the distances and one for the refit. It answers only when its result passes every check the
careful pass would make; anything else (no clean chain, a chain whose neighbours meet it, a
refinement that would raise, a short face, a degenerate view) gives None and the careful pass
decides, so errors and borderline scans are handled there alone. The helpers name the careful
pass's function each one stands for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from itertools import pairwise

import numpy as np

from ..fixture import FixtureKind
from ..scan import Scan
from .feature import LINE_OF_PIECE, PATTERN, CornerFeature, FeatureParams
from .lines import Line2D
from .returns import Returns, valid_returns

__all__ = ["beam_trig", "fast_extract"]

_PIECE_IDS = np.arange(4)[:, None]  # one-hot rows of the chain's pieces
_LOP = {kind: np.array(lop) for kind, lop in LINE_OF_PIECE.items()}
# Rows of _Pts.A: x, y (mm), then the moment rows (1, xx, xy, yy) and the beam index.
_X, _Y, _N, _B = 0, 1, 2, 6
# Read per window and per refit: a global costs a fraction of the enum's class attribute.
_OUTER = FixtureKind.OUTER


def fast_extract(scan: Scan, kind: FixtureKind, p: FeatureParams, returns: Returns | None = None) -> CornerFeature | None:
    """The corner in ``scan`` when the view is clean, else None (never raises FeatureError).

    returns: the scan's valid returns and band (valid_returns(scan, p)) if already known.
    """
    pts = _fast_points(scan, valid_returns(scan, p) if returns is None else returns, p)
    if pts is None:
        return None
    pieces = _fast_pieces(pts, _fast_tiles(pts, scan.step_rad, p), p)
    start = _fast_chain(pts, pieces, kind, p)
    if start is None:
        return None
    ch = _fast_refine(pts, pieces[start : start + len(LINE_OF_PIECE[kind])], kind, scan, p)
    if ch is None or not _fast_verified(pts, ch, kind, p):
        return None
    return _fast_feature(pts, ch, kind, scan.n_beams)


@lru_cache(maxsize=32)
def beam_trig(start_angle_rad: float, step_rad: float, n: int) -> tuple[np.ndarray, np.ndarray]:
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
    direction turned to have a non-negative component along (ux, uy) (as lines.tls does)."""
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


def _fast_points(scan: Scan, ret: Returns, p: FeatureParams) -> _Pts | None:
    """The valid returns ``ret`` of ``scan`` as points; None when too few to hold three faces."""
    beams, r = ret.beams, ret.r
    m = beams.size
    if m < 3 * p.min_points_per_face:
        return None
    cos, sin = beam_trig(float(scan.start_angle_rad), float(scan.step_rad), scan.n_beams)
    A = np.empty((7, m))
    x, y = A[_X], A[_Y]
    np.multiply(cos[beams], r, out=x)
    np.multiply(sin[beams], r, out=y)
    A[_N] = 1.0
    np.multiply(x, x, out=A[3])
    np.multiply(x, y, out=A[4])
    np.multiply(y, y, out=A[5])
    A[_B] = beams
    return _Pts(beams, r, A, x + 1j * y, ret.band_mm)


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


def _fast_chain(pts: _Pts, pieces: list, kind: FixtureKind, p: FeatureParams) -> int | None:
    """Start of the chain the careful pass's _choose_chain would pick when that chain passes
    every test (rank 0, most points, first of equals) and no neighbour meets its ends; None
    otherwise."""
    pattern = list(PATTERN[kind])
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
        if kind is _OUTER:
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


def _chain_lines(mom: list, ends_first: list, ends_last: list, kind: FixtureKind) -> list:
    """The three lines (cx, cy, dx, dy) of a chain's pieces from their moment sums and end
    points (rows of _Pts.A): the pieces' own fits, but for the outer corner the floor fitted
    to both floor pieces, oriented from the first piece's first point to the last's last."""
    fits = [
        _line_of_moments(mo, b[_X] - a[_X], b[_Y] - a[_Y]) for mo, a, b in zip(mom[:3], ends_first, ends_last)
    ]
    if kind is _OUTER:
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


def _fast_assign(pts: _Pts, ch: _Chain, kind: FixtureKind, scan: Scan, p: FeatureParams):
    """_assign for chain ch: ((m,) new piece of each point or -1, (3, m) distances from the
    lines), or None where _assign would raise."""
    lop = LINE_OF_PIECE[kind]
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


def _fast_fit(pts: _Pts, lab: np.ndarray, kind: FixtureKind, p: FeatureParams) -> _Chain | None:
    """The chain of labels lab with its lines refitted; None where _check_counts(minimum=2)
    would raise. Labels are non-decreasing along the labelled points (pieces in beam order)."""
    q = len(LINE_OF_PIECE[kind])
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
        for j, (mo, lk) in enumerate(zip(mom, LINE_OF_PIECE[kind]))
    ]
    return _Chain(pieces, lines, lab, on)


def _fast_refine(pts: _Pts, chain: list, kind: FixtureKind, scan: Scan, p: FeatureParams) -> _Chain | None:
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


def _fast_verified(pts: _Pts, ch: _Chain, kind: FixtureKind, p: FeatureParams) -> bool:
    """What _check_counts and _verify ask of the refined chain: enough points on every line
    and floor piece, joints that meet in the wanted pattern, both floor pieces in the band of
    the floor line, lines far enough from parallel."""
    counts = [pc.n for pc in ch.pieces]
    floor = counts[0] + counts[-1] if kind is _OUTER else counts[0]
    if min(floor, counts[1], counts[2]) < p.min_points_per_face:
        return False
    pcs = ch.pieces
    if [_fast_joint(a, b, p) for a, b in pairwise(pcs)] != list(PATTERN[kind]):
        return False
    if kind is _OUTER:
        if min(counts[0], counts[3]) < min(p.min_points_per_face, p.min_segment_points):
            return False
        # Settled, every labelled point lies in the band of the lines fitted to the labels.
        if not ch.settled:
            inband = np.abs(ch.D[0]) <= pts.band
            for j in (0, 3):
                if np.count_nonzero(inband & (ch.lab == j)) < p.floor_inlier_fraction * counts[j]:
                    return False
    return _min_angle_deg([ln[2:] for ln in ch.lines]) >= p.min_angle_between_lines_deg


def _fast_feature(pts: _Pts, ch: _Chain, kind: FixtureKind, n_beams: int) -> CornerFeature:
    """The CornerFeature of a refined chain: what _build_feature gives for its pieces."""
    lop = LINE_OF_PIECE[kind]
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
