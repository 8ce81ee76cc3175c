"""The careful pass of cellcal.features: every step of its docstring as written, for any scan.

Segments are index arrays into the valid returns P (m, 2) (lidar frame, mm) in beam order; the
chain's lines are refitted by total least squares (cellcal.features.lines). This pass decides
every scan the fast pass (cellcal.features.fast) does not answer, and it alone raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import DegenerateScanError, FeatureError
from ..fixture import FixtureKind
from ..scan import Scan
from .feature import LINE_OF_PIECE, PATTERN, CornerFeature, FeatureParams
from .lines import cross, fit_line_tls, tls
from .returns import Returns, valid_returns

__all__ = ["careful_extract"]


def careful_extract(scan: Scan, kind: FixtureKind, sid, p: FeatureParams, returns: Returns | None = None) -> CornerFeature:
    """The corner in ``scan`` (cellcal.features docstring, steps 1-4), or FeatureError naming
    ``sid`` (DegenerateScanError for nearly parallel lines) with the reason.

    returns: the scan's valid returns and band (valid_returns(scan, p)) if already known.
    """
    ret = valid_returns(scan, p) if returns is None else returns
    beams, r, band = ret.beams, ret.r, ret.band_mm
    if beams.size == 0:
        raise FeatureError(sid, "no returns")
    P = scan.points_xy()[beams]

    S = _summarise(P, beams, _segments(P, beams, r, scan.step_rad, band, p))
    start = _choose_chain(S, P, kind, band, p, sid, beams.size)
    q = len(LINE_OF_PIECE[kind])
    pieces = _refine_chain(P, beams, S.idx[start : start + q], kind, band, scan, p, sid)
    _check_counts(pieces, kind, p, sid)
    floor = np.concatenate((pieces[0], pieces[-1])) if kind is FixtureKind.OUTER else None
    line_idx = [floor, pieces[1], pieces[2], floor] if kind is FixtureKind.OUTER else pieces
    _verify(_summarise(P, beams, pieces, line_idx), P, kind, band, p, sid)
    return _build_feature(P, beams, pieces, kind, scan.n_beams)


def _build_feature(P, beams, pieces, kind, n_beams) -> CornerFeature:
    lines_of = LINE_OF_PIECE[kind]
    labels = np.full(n_beams, -1, dtype=np.int64)
    lines = []
    for k in range(3):
        idx = np.concatenate([pc for pc, lk in zip(pieces, lines_of) if lk == k])
        lines.append(fit_line_tls(P[idx]))
        labels[beams[idx]] = k
    segments = tuple((int(beams[pc[0]]), int(beams[pc[-1]]), int(lk)) for pc, lk in zip(pieces, lines_of))
    return CornerFeature(kind, tuple(lines), labels, segments)


# --------------------------------------------------------------------------------------------
# segmentation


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
        dist = np.abs(cross(v, w)) / L if L > 0 else np.hypot(w[:, 0], w[:, 1])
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
        c, d = tls(P[idx])
        ok = np.zeros(m, dtype=bool)
        ok[lo_lim : hi_lim + 1] = np.abs(cross(d, P[lo_lim : hi_lim + 1] - c)) <= band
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
        c[k], d[k] = tls(P[idx if line_idx is None else line_idx[k]])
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
    cr = cross(dA, dB)
    dot = np.einsum("ij,ij->i", dA, dB)
    angle = np.degrees(np.arctan2(np.abs(cr), np.abs(dot)))
    ok = np.abs(cr) > 1e-12
    t = np.where(ok, cross(cB - cA, dB) / np.where(ok, cr, 1.0), 0.0)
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
    cr = np.abs(cross(d[i], d[j]))
    dot = np.abs(np.einsum("ij,ij->i", d[i], d[j]))
    return float(np.degrees(np.arctan2(cr, dot)).min())


def _floor_fit(P: np.ndarray, first: np.ndarray, last: np.ndarray):
    """Joint TLS fit of the two floor pieces: centroid, direction, residuals of each piece."""
    xy = P[np.concatenate((first, last))]
    c, d = tls(xy)
    res = cross(d, xy - c)
    return c, d, res[: first.size], res[first.size :]


@dataclass(frozen=True)
class _Verdict:
    """How well a window of segments matches the wanted chain. rank 0 = good ... 3 = wrong."""

    rank: int
    score: int
    start: int
    reason: str


def _judge_window(S: _Segs, P: np.ndarray, joints: dict, i: int, kind: FixtureKind, band: float, p: FeatureParams):
    """Verdict for the chain of segments starting at i, or None if its joints do not all meet."""
    pattern = PATTERN[kind]
    L = len(pattern) + 1
    js = slice(i, i + L - 1)
    if not joints["meet"][js].all():
        return None
    score = int(S.n[i : i + L].sum())
    if tuple(joints["kind"][js]) != pattern:
        want = (
            "a concave corner"
            if kind is FixtureKind.INNER
            else "floor-wall-wall-floor (concave, convex, concave joints)"
        )
        return _Verdict(3, score, i, f"segments do not meet at {want}")
    d = S.d[i : i + 3].copy()
    counts = S.n[i : i + 3].copy()
    if kind is FixtureKind.OUTER:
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


def _faces_found(joints: dict, kind: FixtureKind) -> int:
    """Most segments in a row whose joints match a contiguous part of the wanted pattern."""
    pattern = PATTERN[kind]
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
    S: _Segs, P: np.ndarray, kind: FixtureKind, band: float, p: FeatureParams, sid, n_returns: int
) -> int:
    """Start index of the best chain of segments; raises FeatureError when there is none."""
    K = S.n.size
    need = len(PATTERN[kind]) + 1
    what = "corner faces" if kind is FixtureKind.INNER else "outer-corner segments (floor, wall, wall, floor)"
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
        c[k], d[k] = tls(P[idx])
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
    cr = cross(da, db)
    if np.any(np.abs(cr) < 1e-12):
        raise DegenerateScanError(sid, "lines nearly parallel (0.0 deg)")
    J = ca + (cross(cb - ca, db) / cr)[:, None] * da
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
    lines = LINE_OF_PIECE[kind]
    for _ in range(p.refit_iterations):
        _check_counts(pieces, kind, p, sid, minimum=2)
        c, d = _fit_lines(P, pieces, lines)
        new = _assign(P, beams, pieces, lines, c, d, band, scan, p, sid)
        if all(a.size == b.size and np.array_equal(a, b) for a, b in zip(pieces, new)):
            break
        pieces = new
    return pieces


def _check_counts(pieces, kind: FixtureKind, p: FeatureParams, sid, minimum: int | None = None) -> None:
    """Raise FeatureError if a line has fewer than ``minimum`` (default min_points_per_face)
    inliers, or an outer corner's floor piece fewer than min_segment_points."""
    need = p.min_points_per_face if minimum is None else minimum
    lines_of = LINE_OF_PIECE[kind]
    for k in range(3):
        got = sum(pc.size for pc, lk in zip(pieces, lines_of) if lk == k)
        if got < need:
            raise FeatureError(sid, f"face {k + 1} has only {got} points (need {p.min_points_per_face})")
    if kind is FixtureKind.OUTER:
        for j, pc in ((1, pieces[0]), (2, pieces[-1])):
            if pc.size < min(need, p.min_segment_points):
                raise FeatureError(
                    sid, f"floor piece {j} has only {pc.size} points (need {p.min_segment_points})"
                )


def _verify(S: _Segs, P, kind, band, p, sid) -> None:
    """The refined chain must still be the wanted corner (joints, angles, counts)."""
    v = _judge_window(S, P, _joints(S, np.arange(S.n.size - 1), np.arange(1, S.n.size), p), 0, kind, band, p)
    if v is None:
        raise FeatureError(sid, f"refined segments no longer meet at their joints ({kind.short} corner)")
    if v.rank:
        raise (DegenerateScanError if v.rank == 2 else FeatureError)(sid, v.reason)
