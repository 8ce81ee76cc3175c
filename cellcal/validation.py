"""Validation of a calibration: held-out scans against the fitted planes (the paper's Table 3),
per-scan residuals and outlier scans.

A held-out scan took no part in the solve; mapped into the base frame with the calibrated
T_tool_lidar, its points should lie on the fitted fixture planes to within the scanner's noise.
The signed point-to-plane distance d is positive on the side the plane's normal points to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import median_abs_deviation

from .observations import PlaneObservations

__all__ = ["FaceStats", "Validation", "face_stats", "scan_rms", "flag_outlier_scans", "holdout_indices", "validate"]

# A scan whose RMS exceeds the campaign median by this many robust standard deviations (and by
# at least OUTLIER_MIN_RATIO times the median) is flagged.
OUTLIER_MAD_K = 6.0
OUTLIER_MIN_RATIO = 1.5


@dataclass(frozen=True)
class FaceStats:
    """Table 3 of the paper for one face: number of points, mean and sd of the signed distance
    d, mean and sd of |d| (mm)."""

    face: int
    points: int
    E_d: float
    sd_d: float
    E_abs_d: float
    sd_abs_d: float

    def to_json(self) -> dict:
        return {
            "face": self.face + 1,
            "points": self.points,
            "E_d_mm": self.E_d,
            "sd_d_mm": self.sd_d,
            "E_abs_d_mm": self.E_abs_d,
            "sd_abs_d_mm": self.sd_abs_d,
        }


@dataclass(frozen=True, eq=False)
class Validation:
    """held_out: sample indices kept out of the solve; faces: Table 3 over their points;
    scan_rms_mm: {sample index: RMS point-to-plane distance} of every scan (solved and held
    out); outliers: sample indices whose RMS is far above the rest."""

    held_out: tuple[int, ...]
    faces: tuple[FaceStats, ...]
    scan_rms_mm: dict
    outliers: tuple[int, ...]

    def to_json(self) -> dict:
        return {
            "held_out": list(self.held_out),
            "table3": [f.to_json() for f in self.faces],
            "scan_rms_mm": {str(k): v for k, v in self.scan_rms_mm.items()},
            "outlier_scans": list(self.outliers),
        }


def holdout_indices(n: int, k: int) -> np.ndarray:
    """Positions (0..n-1) of k scans to hold out, spread evenly over the campaign so that the
    test scans cover its range of poses; k must leave at least 3 scans to solve with."""
    if not isinstance(k, (int, np.integer)) or k < 0:
        raise ValueError(f"holdout must be a whole number >= 0, got {k!r}")
    if k == 0:
        return np.zeros(0, dtype=int)
    if n - k < 3:
        raise ValueError(f"holding out {k} of {n} usable scans leaves {n - k}: at least 3 are needed to solve")
    return np.unique(np.round((np.arange(k) + 0.5) * n / k - 0.5).astype(int))


def _distances(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(P,) signed distances (mm) of the points of obs from planes (F, 4), base frame.

    Each plane is first turned into every scan's lidar frame (n_l = R^T n, d_l = d - n . t
    with T_base_lidar = [R | t]); the points then need one 2D dot product each, not a 3D map.
    """
    T_base_lidar = obs.T_base_tool @ T_tool_lidar
    n = planes[:, :3]
    n_l = np.einsum("sij,fi->sfj", T_base_lidar[:, :3, :2], n)  # (N, F, 2): z = 0 in the scan plane
    d_l = planes[:, 3][None, :] - T_base_lidar[:, :3, 3] @ n.T  # (N, F)
    k = obs.scan * planes.shape[0] + obs.face
    a = n_l.reshape(-1, 2)[k]
    return a[:, 0] * obs.xy_mm[:, 0] + a[:, 1] * obs.xy_mm[:, 1] - d_l.reshape(-1)[k]


def face_stats(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> tuple[FaceStats, ...]:
    """Table 3 per face for the points of ``obs`` against planes (F, 4) rows (n, d), base frame."""
    d = _distances(obs, T_tool_lidar, planes)
    out = []
    for j in range(planes.shape[0]):
        dj = d[obs.face == j]
        if dj.size == 0:
            out.append(FaceStats(j, 0, float("nan"), float("nan"), float("nan"), float("nan")))
            continue
        a = np.abs(dj)
        sd = float(np.std(dj, ddof=1)) if dj.size > 1 else 0.0
        sd_a = float(np.std(a, ddof=1)) if a.size > 1 else 0.0
        out.append(FaceStats(j, int(dj.size), float(dj.mean()), sd, float(a.mean()), sd_a))
    return tuple(out)


def scan_rms(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(N,) RMS point-to-plane distance (mm) of each scan of ``obs`` (NaN for a scan with no points)."""
    d = _distances(obs, T_tool_lidar, planes)
    ss = np.bincount(obs.scan, weights=d * d, minlength=obs.n_scans)
    n = np.bincount(obs.scan, minlength=obs.n_scans)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(ss / n)


def flag_outlier_scans(rms: np.ndarray) -> np.ndarray:
    """(N,) bool: scans whose RMS is far above the campaign's (robust: median + k MAD)."""
    rms = np.asarray(rms, dtype=float)
    ok = np.isfinite(rms)
    if ok.sum() < 3:
        return np.zeros(rms.shape, dtype=bool)
    med = np.median(rms[ok])
    mad = median_abs_deviation(rms[ok], scale="normal")
    limit = max(med + OUTLIER_MAD_K * mad, OUTLIER_MIN_RATIO * med)
    return ok & (rms > limit)


def validate(
    obs_all: PlaneObservations,
    sample_index: np.ndarray,
    held_out: np.ndarray,
    T_tool_lidar: np.ndarray,
    planes: np.ndarray,
) -> Validation:
    """Validation of a result over every usable scan.

    obs_all: observations of all usable scans (solved and held out); sample_index: (N,) the
    campaign sample index of each of its scans; held_out: positions (into obs_all's scans) that
    took no part in the solve; planes: (F, 4) the fitted fixture planes, base frame.
    """
    sample_index = np.asarray(sample_index)
    held_out = np.asarray(held_out, dtype=int)
    faces = face_stats(obs_all.subset(held_out), T_tool_lidar, planes) if held_out.size else ()
    rms = scan_rms(obs_all, T_tool_lidar, planes)
    flags = flag_outlier_scans(rms)
    return Validation(
        held_out=tuple(int(sample_index[k]) for k in held_out),
        faces=faces,
        scan_rms_mm={int(sample_index[k]): float(rms[k]) for k in range(rms.size)},
        outliers=tuple(int(sample_index[k]) for k in np.flatnonzero(flags)),
    )
