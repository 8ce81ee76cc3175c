"""Shared cases of the coverage tests (test_coverage*.py; one file per method so that the
suite's workers run them side by side): seeded simulated campaigns, the true error in the
uncertainty's parametrisation, and the binomial coverage check. Why these tolerances: see
test_coverage.py."""

from __future__ import annotations

from functools import cache

import numpy as np
from scipy.stats import chi2

from cellcal.calibrate import solve
from cellcal.errors import UntrustedResultError
from cellcal.geometry import log_so3
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign

N_POSES = 20
NOISE_MM = 2.0
AXIS_RATE = 0.6827  # P(|z| <= 1) for a Gaussian error
Q68, Q95 = chi2.ppf(0.6827, 6), chi2.ppf(0.95, 6)  # 7.04, 12.59


@cache
def campaign(seed: int):
    cell = paper_cell(plane_error_deg=PAPER_FIXTURE_ERRORS_DEG)
    return sim_to_campaign(simulate_campaign(cell, N_POSES, np.random.default_rng([10, seed]), noise_mm=NOISE_MM))


def true_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    return np.r_[log_so3(T_est[:3, :3] @ T_true[:3, :3].T), T_est[:3, 3] - T_true[:3, 3]]


def coverage(method: str, iterations: int, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(|error| / sd (k, 6), Mahalanobis d^2 (k,), k) over the trusted results of n campaigns."""
    z, d2 = [], []
    for seed in range(n):
        c = campaign(seed)
        try:
            r = solve(c, method, iterations)
        except UntrustedResultError:
            continue
        e = true_error(r.T_tool_lidar, c.truth_T_tool_lidar)
        C = r.uncertainty.covariance
        z.append(np.abs(e) / np.sqrt(np.diag(C)))
        d2.append(e @ np.linalg.solve(C, e))
    return np.array(z), np.array(d2), len(d2)


def assert_covers(z: np.ndarray, d2: np.ndarray) -> None:
    k = d2.size

    def band(p: float, width: float) -> float:
        return width * np.sqrt(p * (1 - p) / k)

    per_axis = np.mean(z <= 1.0, axis=0)
    assert np.all(np.abs(per_axis - AXIS_RATE) <= band(AXIS_RATE, 4.0)), per_axis
    assert abs(per_axis.mean() - AXIS_RATE) <= band(AXIS_RATE, 3.5), per_axis.mean()
    assert abs(np.mean(d2 <= Q68) - 0.6827) <= band(0.6827, 4.0), np.mean(d2 <= Q68)
    assert abs(np.mean(d2 <= Q95) - 0.95) <= band(0.95, 4.0), np.mean(d2 <= Q95)


