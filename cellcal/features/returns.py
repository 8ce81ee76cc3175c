"""The first step of both passes of cellcal.features: a scan's valid returns and the inlier
band their range noise sets (the cellcal.features docstring, step 1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from ..scan import Scan
from .feature import FeatureParams

__all__ = ["SIGMA_PER_MAD", "Returns", "median", "noise_sigma_mm", "valid_returns"]

# sigma of a normal distribution per unit of its median absolute deviation: the scale="normal"
# of scipy.stats.median_abs_deviation. That function costs about twenty times the median below
# on one scan's ~800 second differences, a whole scan's extraction on a clean view, so the
# noise estimate takes its scale and not the call.
SIGMA_PER_MAD = 1.0 / float(ndtri(0.75))
_FLOAT_MAX = float(np.finfo(float).max)


@dataclass(eq=False, slots=True)
class Returns:
    """The m valid returns of one scan, in beam order.

    beams:   (m,) int beam index of each return.
    r:       (m,) its range, mm.
    band_mm: inlier half width, mm: max(inlier_mm, inlier_k * the robust range-noise sigma).
    """

    beams: np.ndarray
    r: np.ndarray
    band_mm: float


def valid_returns(scan: Scan, p: FeatureParams) -> Returns:
    """The returns of ``scan`` with a finite range > 0 and at most p.max_range_mm, and their band."""
    r_all = scan.ranges_mm
    # NaN and inf fail the comparison: this is scan.valid() & (r <= max_range_mm).
    beams = ((r_all > 0) & (r_all <= min(p.max_range_mm, _FLOAT_MAX))).nonzero()[0]
    r = r_all[beams]
    return Returns(beams, r, max(p.inlier_mm, p.inlier_k * noise_sigma_mm(r, beams)))


def noise_sigma_mm(r: np.ndarray, beams: np.ndarray) -> float:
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
    return float(SIGMA_PER_MAD * median(np.abs(d2)) / np.sqrt(6.0))


def median(a: np.ndarray) -> float:
    """Median of a 1-D array, the value np.median gives, without its generic overhead."""
    h = a.size // 2
    if a.size % 2:
        return float(np.partition(a, h)[h])
    part = np.partition(a, (h - 1, h))
    return float(0.5 * (part[h - 1] + part[h]))

