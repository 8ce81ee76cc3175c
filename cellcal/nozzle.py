"""Locating the ladle nozzle in a base-frame point cloud (issue 12, part 3; docs/protocols/moving-scans.md).

The nozzle is a vertical cylinder of known diameter hanging from a plate, seen from below
(cellcal/simsweep.py NozzleScene): the cloud holds its bottom face (a disc), the part of its side
the scanner sees, the plate above, and whatever else the fan met. The fit is staged so none of
the rest can pull it:

1. Levels: peaks of the histogram of base z (bins of ``_BIN_MM``); the bottom face is one of them.
2. Patches: at each level, the points within ``_SLAB_MM`` of it, gridded in x-y (cells of D / 12);
   the connected patches whose width and depth are those of a disc of the given diameter D
   (within ``_SIZE_TOL``) and that fill a disc's area are candidates.
3. Candidate: a plane fitted to the patch (its normal, pointing up, is the first axis); the disc's
   edge as a circle through the patch's outline (its convex hull); then the side as the points
   above the disc at the known radius from the axis.
4. Fit: scipy.optimize.least_squares over the centre of the bottom face (3), the axis (2) and the
   edge radius: the disc's points on the plane, the side's at the known radius, the outline on the
   edge circle, each residual in units of its own noise, soft-L1 loss, then the outliers of that
   fit dropped (beyond ``_GATE_SD`` sd) and the fit repeated without a robust loss.
5. Uncertainty: per parameter the largest of three variances: the Gauss-Newton inverse scaled
   by the residuals' chi-square per degree of freedom, and two delete-a-block jackknifes (blocks
   of consecutive points, i.e. of consecutive scans; and the side cut by height, i.e. by beam),
   which see the errors neighbouring points share. Over 24 simulated sweeps (150 mm, two passes
   at 250 mm/s, as tests/cellcal/test_nozzle.py) the largest |error| / sd was 2.3 of 72 centre
   components; benchmarks/bench_locate.py measures it on longer sweeps. The sd is that of
   the fit in the cloud as given: an error of the calibration or of the clock offset moves the
   whole cloud and comes on top (a clock offset error dt moves a one-pass cloud by speed x dt
   along the motion; passes both ways cancel it in the centre).

The candidate with the most side points wins. A free-radius fit of the side (or of the edge,
where no side is seen) checks the diameter: a nozzle narrower or wider than said by more than
``_RADIUS_TOL_MM`` is refused, not fitted.

Pure numpy/scipy, no I/O. Base frame, mm; base z is up, and the nozzle's axis within
``_MAX_TILT_DEG`` of it (a tilted one is refused, naming its tilt).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.signal import find_peaks
from scipy.spatial import ConvexHull, QhullError

from .errors import CalibrationError

__all__ = ["NozzleFit", "TargetNotFound", "locate_nozzle"]

# Histogram bin of the level search, mm.
_BIN_MM = 2.0
# Half thickness of the slab a level's patches are taken from, mm: the range noise (a few mm)
# and a tilt of the face of up to about 5 deg over 120 mm.
_SLAB_MM = 6.0
# A patch is a disc candidate when its width and depth are within this fraction of the diameter
# and it covers at least _FILL of the disc's area.
_SIZE_TOL = 0.2
_FILL = 0.6
# Fewest points a level, a patch and a side must hold to count.
_MIN_LEVEL_POINTS = 50
_MIN_DISC_POINTS = 100
_MIN_SIDE_POINTS = 100
# Points within this many noise sd of the fitted surfaces are kept for the final fit.
_GATE_SD = 4.0
# Floor of every noise sd, mm: the device's 0.1 mm range steps make a noise-free surface look
# thinner than it can be measured.
_MIN_SD_MM = 0.1
# Largest difference between the free radius of the side (or edge) and the given one, mm.
_RADIUS_TOL_MM = 3.0
# Largest tilt of the axis from base z, deg: the level search slices the bottom face by height,
# which holds to here (10 deg: 0.01 mm off measured; 15 deg: 0.2 mm, 3 sd).
_MAX_TILT_DEG = 10.0
# Largest robust sd of a patch's outline (convex hull) about its circle, mm: a disc's is the
# sampling's (0.04 to 0.1 mm measured, 0.5 mm with a clock offset of 6 ms left
# out at 250 mm/s); a 100 mm square's 4.0 mm.
_ROUND_TOL_MM = 1.0
# Points the final fit uses at most per surface: evenly strided beyond this.
_MAX_FIT_POINTS = 200_000
# Blocks of the jackknife behind the sd.
_JACKKNIFE_BLOCKS = 10
# For a uniformly filled disc the 0.5 % and 99.5 % quantiles of a coordinate lie 0.959 D apart.
_QUANTILE = 0.5
_QUANTILE_SPAN = 0.959


class TargetNotFound(CalibrationError):
    """The cloud does not show the target; the message says what was looked for and what was found."""


@dataclass(frozen=True)
class NozzleFit:
    """The located nozzle, base frame.

    center_mm:     (3,) centre of the bottom face, mm.
    axis:          (3,) unit axis from the bottom face up into the nozzle.
    center_sd_mm:  (3,) sd of center_mm per base axis, mm (of the fit in the cloud as given: not
                   including the calibration's or the clock offset's errors; module docstring).
    axis_sd_deg:   sd of the axis direction, deg (the larger of its two tilt directions).
    radius_mm:     radius fitted freely to the side (or to the edge, where no side is seen), mm.
    bottom_points, side_points: points of the bottom face and of the side the fit used.
    rms_mm:        rms distance of those points to the fitted disc and cylinder, mm.
    """

    center_mm: np.ndarray
    axis: np.ndarray
    center_sd_mm: np.ndarray
    axis_sd_deg: float
    radius_mm: float
    bottom_points: int
    side_points: int
    rms_mm: float

    def to_json(self) -> dict:
        return {"center_mm": [float(v) for v in self.center_mm], "axis": [float(v) for v in self.axis],
                "center_sd_mm": [float(v) for v in self.center_sd_mm], "axis_sd_deg": float(self.axis_sd_deg),
                "radius_mm": float(self.radius_mm), "bottom_points": int(self.bottom_points),
                "side_points": int(self.side_points), "rms_mm": float(self.rms_mm)}


@dataclass(frozen=True)
class _Patch:
    """A horizontal patch at one level: its points' indices into the cloud, size (mm) and fill."""

    idx: np.ndarray
    level_mm: float
    width_mm: float
    depth_mm: float
    fill: float


def locate_nozzle(points_mm, diameter_mm: float) -> NozzleFit:
    """The nozzle of ``diameter_mm`` (mm) in the cloud ``points_mm`` (K, 3), base frame, mm, base
    z up (module docstring). Non-finite points are ignored.

    Raises TargetNotFound (a CalibrationError) when no disc of that diameter with a cylinder of it
    above is in the cloud, naming what was found instead; CalibrationError for bad arguments."""
    P = np.asarray(points_mm, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationError(f"locate_nozzle: points_mm must be (K, 3), got shape {P.shape}")
    try:
        D = float(diameter_mm)
    except (TypeError, ValueError):
        raise CalibrationError(f"locate_nozzle: diameter_mm {diameter_mm!r} is not a number") from None
    if not (math.isfinite(D) and D > 0):
        raise CalibrationError(f"locate_nozzle: diameter_mm {diameter_mm!r} must be a finite number > 0")
    P = P[np.all(np.isfinite(P), axis=1)]
    look = f"no nozzle of {D:g} mm among {P.shape[0]:,} points"
    if P.shape[0] < _MIN_DISC_POINTS:
        raise TargetNotFound(f"{look}: too few points to hold one")
    patches = [p for z in _levels(P[:, 2]) for p in _patches(P, z, D)]
    candidates = [p for p in patches if _is_disc(p, D)]
    # Levels holding a patch more than twice the nozzle across: the plate (and the like), where the
    # side ends.
    plates = np.array(sorted({p.level_mm for p in patches if max(p.width_mm, p.depth_mm) > 2 * D}))
    if not candidates:
        raise TargetNotFound(f"{look}: no horizontal disc of {D:g} mm; {_patch_summary(patches, D)}")
    fits, misses = [], []
    for patch in candidates:
        try:
            fits.append(_fit_candidate(P, patch, D, plates))
        except TargetNotFound as e:
            misses.append(str(e))
    if not fits:
        raise TargetNotFound(f"{look}: " + "; ".join(misses[:3]))
    return max(fits, key=lambda f: (f.side_points, f.bottom_points))


# ----------------------------------------------------------------------------- levels and patches


def _levels(z: np.ndarray) -> list[float]:
    """Levels to look for horizontal patches at, mm, most points first, from the points' heights
    z (K,), mm."""
    lo, hi = np.percentile(z, [0.01, 99.99])
    lo, hi = lo - 2 * _SLAB_MM, hi + 2 * _SLAB_MM
    n_bins = int(math.ceil((hi - lo) / _BIN_MM)) + 1
    keep = (z >= lo) & (z <= hi)
    counts = np.bincount(((z[keep] - lo) / _BIN_MM).astype(np.int64), minlength=n_bins).astype(float)
    width = max(1, int(round(2 * _SLAB_MM / _BIN_MM)))
    smooth = np.convolve(counts, np.ones(width), mode="same")
    peaks, props = find_peaks(smooth, height=_MIN_LEVEL_POINTS, distance=width, prominence=_MIN_LEVEL_POINTS)
    order = np.argsort(-props["peak_heights"])
    centres = lo + (peaks + 0.5) * _BIN_MM - (0.5 * _BIN_MM if width % 2 == 0 else 0.0)
    return [float(centres[i]) for i in order[:16]]


def _patches(P: np.ndarray, level_mm: float, D: float) -> list[_Patch]:
    """The connected patches of the points within _SLAB_MM of height level_mm, gridded in x-y."""
    idx = np.flatnonzero(np.abs(P[:, 2] - level_mm) <= _SLAB_MM)
    if idx.size < _MIN_DISC_POINTS:
        return []
    xy = P[idx, :2]
    cell = D / 12.0
    lo, hi = np.percentile(xy, [0.01, 99.99], axis=0)
    inside = np.all((xy >= lo) & (xy <= hi), axis=1)
    idx, xy = idx[inside], xy[inside]
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    shape = tuple(int(v) for v in ij.max(axis=0) + 1)
    if shape[0] * shape[1] > 16_000_000:  # a slab of scattered points only
        return []
    counts = np.zeros(shape, dtype=np.int64)
    np.add.at(counts, (ij[:, 0], ij[:, 1]), 1)
    # A lone point in a cell is a spike or a stray; two rows of beams more than a cell apart
    # still join (the closing).
    occupied = ndimage.binary_closing(np.pad(counts >= 2, 1), structure=np.ones((3, 3)))[1:-1, 1:-1]
    occupied &= counts >= 1
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3)))
    point_label = labels[ij[:, 0], ij[:, 1]]
    out = []
    sizes = np.bincount(point_label, minlength=n + 1)
    cells = np.bincount(labels.ravel(), minlength=n + 1)
    for lab in np.flatnonzero(sizes >= _MIN_DISC_POINTS):
        if lab == 0:
            continue
        mine = idx[point_label == lab]
        q = np.percentile(P[mine, :2], [_QUANTILE, 100 - _QUANTILE], axis=0)
        width, depth = (q[1] - q[0]) / _QUANTILE_SPAN
        fill = cells[lab] * cell * cell / (math.pi * D * D / 4)
        out.append(_Patch(mine, level_mm, float(width), float(depth), float(fill)))
    return out


def _is_disc(p: _Patch, D: float) -> bool:
    return (abs(p.width_mm / D - 1) <= _SIZE_TOL and abs(p.depth_mm / D - 1) <= _SIZE_TOL
            and _FILL <= p.fill <= 1.0 / _FILL)


def _patch_summary(patches: list[_Patch], D: float) -> str:
    if not patches:
        return "no horizontal patch at all"
    near = sorted(patches, key=lambda p: abs(math.log(max(p.width_mm, 1e-3) / D))
                  + abs(math.log(max(p.depth_mm, 1e-3) / D)))[:3]
    return "the horizontal patches nearest that size are " + ", ".join(
        f"{p.width_mm:.0f} x {p.depth_mm:.0f} mm at z {p.level_mm:.0f} mm" for p in near)


# ----------------------------------------------------------------------------- the fit


def _plane(points: np.ndarray, rounds: int = 3) -> tuple[np.ndarray, float, float]:
    """(unit normal with n_z >= 0, offset d with n . p = d, robust sd of the distances, mm) of a
    plane fitted to points (N, 3), refitted to the points within _GATE_SD sd."""
    keep = np.ones(points.shape[0], dtype=bool)
    for _ in range(rounds):
        c = points[keep].mean(axis=0)
        n = np.linalg.svd(points[keep] - c, full_matrices=False)[2][2]
        n = n if n[2] >= 0 else -n
        r = (points - c) @ n
        sd = max(1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep])))), _MIN_SD_MM)
        keep = np.abs(r) <= _GATE_SD * sd
    return n, float(n @ c), sd


def _basis(n: np.ndarray) -> np.ndarray:
    """(3, 3) rows u, v, n: an orthonormal frame whose third axis is the unit vector n."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(n, u), n])


def _outline(uv: np.ndarray) -> np.ndarray:
    """(H, 2) vertices of the convex hull of in-plane points uv (N, 2)."""
    try:
        return uv[ConvexHull(uv).vertices]
    except QhullError:
        return uv[:0]


def _circle(uv: np.ndarray, start: np.ndarray, r0: float, scale: float) -> tuple[np.ndarray, float]:
    """(centre (2,), radius) of a circle fitted to uv (N, 2), soft-L1 with f_scale ``scale`` mm."""
    sol = least_squares(lambda x: np.hypot(*(uv - x[:2]).T) - x[2], np.r_[start, r0], loss="soft_l1",
                        f_scale=scale)
    return sol.x[:2], float(sol.x[2])


def _stride(idx: np.ndarray) -> np.ndarray:
    step = int(math.ceil(idx.size / _MAX_FIT_POINTS))
    return idx[::step] if step > 1 else idx


class _Model:
    """Residuals of the nozzle for parameters x = (centre (3), tilt (2) about the frame's u and v,
    edge radius), base frame, mm. The axis is frame n tilted by (a, b): normalise(n + a u + b v)."""

    def __init__(self, frame: np.ndarray, R: float, disc: np.ndarray, side: np.ndarray, edge: np.ndarray):
        self.frame, self.R, self.disc, self.side, self.edge = frame, R, disc, side, edge
        self.sd = np.ones(3)

    def axis(self, x) -> np.ndarray:
        a = self.frame[2] + x[3] * self.frame[0] + x[4] * self.frame[1]
        return a / np.linalg.norm(a)

    def radial(self, x, points: np.ndarray) -> np.ndarray:
        """(N,) distance of points (N, 3) from the axis, mm."""
        d = points - x[:3]
        h = d @ self.axis(x)
        return np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - h * h, 0.0))

    def parts(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(disc heights over the bottom face, side radial errors, edge radial errors), mm."""
        return ((self.disc - x[:3]) @ self.axis(x), self.radial(x, self.side) - self.R,
                self.radial(x, self.edge) - x[5])

    def residuals(self, x) -> np.ndarray:
        return np.concatenate([r / s for r, s in zip(self.parts(x), self.sd)])


def _fit_candidate(P: np.ndarray, patch: _Patch, D: float, plates: np.ndarray) -> NozzleFit:
    R = D / 2.0
    n, d, sd_disc = _plane(P[patch.idx])
    frame = _basis(n)
    uv_patch = P[patch.idx] @ frame[:2].T
    hull = _outline(uv_patch)
    if hull.shape[0] < 8:
        raise TargetNotFound(f"the {patch.width_mm:.0f} mm patch at z {patch.level_mm:.0f} mm has no outline")
    centre_uv, r_edge = _circle(hull, uv_patch.mean(axis=0), R, max(sd_disc, 1.0))
    off = np.hypot(*(hull - centre_uv).T) - r_edge
    round_sd = 1.4826 * float(np.median(np.abs(off - np.median(off))))
    if round_sd > _ROUND_TOL_MM:
        raise TargetNotFound(f"the {patch.width_mm:.0f} x {patch.depth_mm:.0f} mm patch at z {patch.level_mm:.0f} mm "
                             f"is not round: its outline is {round_sd:.1f} mm (sd) off a circle")
    c0 = frame[:2].T @ centre_uv + d * n
    rel = P - c0
    h = rel @ n
    r = np.linalg.norm(rel - h[:, None] * n, axis=1)
    tol = _GATE_SD * sd_disc
    # The face's points stop short of the edge: the side's lowest points lie within the slab too.
    disc = np.flatnonzero((np.abs(h) <= tol) & (r <= R - max(tol, 0.05 * R)))
    rim = np.flatnonzero((np.abs(h) <= tol) & (r <= R + tol))
    # The side: above the bottom face, below the next level up (the plate), at the radius.
    above = plates[plates > patch.level_mm + 2 * _SLAB_MM]
    top = (float(above[0]) - patch.level_mm - _SLAB_MM) if above.size else np.inf
    side = np.flatnonzero((h > tol) & (h < top) & (np.abs(r - R) <= max(tol, 0.05 * R)))
    if disc.size < _MIN_DISC_POINTS:
        raise TargetNotFound(f"the patch at z {patch.level_mm:.0f} mm holds {disc.size} points on its plane")
    if side.size < _MIN_SIDE_POINTS:
        side = side[:0]
    edge = _outline((P[rim] - c0) @ frame[:2].T)
    edge = frame[:2].T @ edge.T
    model = _Model(frame, R, P[_stride(disc)], P[_stride(side)], (edge.T + c0) if edge.size else np.zeros((0, 3)))
    model.sd = np.array([sd_disc, max(sd_disc, 1.0), max(sd_disc, 1.0)])
    x = np.r_[c0, 0.0, 0.0, r_edge]
    x = least_squares(model.residuals, x, loss="soft_l1", f_scale=1.0, x_scale=np.r_[1, 1, 1, 1e-3, 1e-3, 1]).x
    # Gate the outliers of the robust fit with each surface's own robust sd, then fit plainly.
    keep = []
    for part, pts in zip(model.parts(x), (model.disc, model.side, model.edge)):
        sd = max(1.4826 * float(np.median(np.abs(part))) if part.size else 1.0, _MIN_SD_MM)
        k = np.abs(part) <= _GATE_SD * sd
        keep.append((pts[k], sd))
    model = _Model(frame, R, keep[0][0], keep[1][0], keep[2][0])
    model.sd = np.array([keep[0][1], keep[1][1], keep[2][1]])
    sol = least_squares(model.residuals, x, x_scale=np.r_[1, 1, 1, 1e-3, 1e-3, 1])
    x = sol.x
    m, k = sol.fun.size, x.size
    chi2 = float(sol.fun @ sol.fun) / max(m - k, 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * chi2
    except np.linalg.LinAlgError:
        raise TargetNotFound(f"the disc at z {patch.level_mm:.0f} mm does not fix the nozzle's pose") from None
    # Neighbouring points share errors the residuals do not show as such (a scan's stamp, the
    # beams' fixed angles): the jackknife over blocks of consecutive points sees them.
    covs = [cov] + [_jackknife(model, x, sol.jac, sol.fun, order) for order in ("cloud", "height")]
    sd = np.sqrt(np.max([np.clip(np.diag(C), 0, None) for C in covs], axis=0))
    tilt_var = max(max(np.linalg.eigvalsh(C[3:5, 3:5])[-1] for C in covs), 0.0)
    axis = model.axis(x)
    tilt_sd = math.degrees(math.sqrt(tilt_var))
    tilt_deg = math.degrees(math.acos(min(1.0, abs(float(axis[2])))))
    if tilt_deg > _MAX_TILT_DEG:
        raise TargetNotFound(f"the disc at z {patch.level_mm:.0f} mm is tilted {tilt_deg:.1f} deg from vertical; "
                             f"a nozzle's axis is looked for within {_MAX_TILT_DEG:g} deg of base z")
    radius = _free_radius(model, x)
    if abs(radius - R) > _RADIUS_TOL_MM:
        seen = "side" if model.side.shape[0] else "edge"
        raise TargetNotFound(f"the disc at z {patch.level_mm:.0f} mm has a {seen} of {2 * radius:.1f} mm, "
                             f"not {D:g} mm")
    parts = model.parts(x)
    rms = math.sqrt(float(np.mean(np.concatenate(parts[:2]) ** 2)))
    return NozzleFit(center_mm=x[:3].copy(), axis=axis, center_sd_mm=sd[:3],
                     axis_sd_deg=tilt_sd, radius_mm=radius, bottom_points=int(model.disc.shape[0]),
                     side_points=int(model.side.shape[0]), rms_mm=rms)


def _jackknife(model: _Model, x: np.ndarray, jac: np.ndarray, fun: np.ndarray, order: str) -> np.ndarray:
    """(6, 6) delete-a-block jackknife covariance of the plain fit's parameters x, from its
    Jacobian jac (m, 6) and residuals fun (m,) at x: each surface's points cut into
    _JACKKNIFE_BLOCKS blocks, in the cloud's order (order "cloud": runs of consecutive scans) or,
    for the side, by height along the axis ("height": the same beams of every scan together);
    the fit without each block is one Gauss-Newton step from x (the blocks are small, so the
    step is as good as a refit)."""
    parts = (model.disc, model.side, model.edge)
    starts = np.cumsum([0] + [p.shape[0] for p in parts])
    blocks = [np.array_split(np.arange(p.shape[0]), _JACKKNIFE_BLOCKS) for p in parts]
    if order == "height":
        h = (model.side - x[:3]) @ model.axis(x)
        blocks[1] = np.array_split(np.argsort(h), _JACKKNIFE_BLOCKS)
    A, grad = jac.T @ jac, jac.T @ fun
    steps = []
    for g in range(_JACKKNIFE_BLOCKS):
        rows = np.concatenate([s + b[g] for s, b in zip(starts, blocks)])
        Jg, rg = jac[rows], fun[rows]
        steps.append(-np.linalg.solve(A - Jg.T @ Jg, grad - Jg.T @ rg))
    d = np.array(steps)
    d -= d.mean(axis=0)
    return d.T @ d * (_JACKKNIFE_BLOCKS - 1) / _JACKKNIFE_BLOCKS


def _free_radius(model: _Model, x: np.ndarray) -> float:
    """Radius of the side fitted with the pose free too (the edge's, where no side is seen), mm."""
    if model.side.shape[0] == 0:
        return float(x[5])

    def res(y):
        return model.radial(y, model.side) - y[5]

    return float(least_squares(res, np.r_[x[:5], model.R], x_scale=np.r_[1, 1, 1, 1e-3, 1e-3, 1]).x[5])
