"""The reported 1-sigma covers the true error at the rate it claims, for every method a result of
which can be trusted; a method without an honest uncertainty is refused.

Campaigns: cellcal.sim's paper cell (inner corner, the paper's fixture errors -0.49, -1.30,
-0.41 deg), U[-2, 2] mm range noise, 20 flange poses each, seeds fixed. The error is taken in
the uncertainty's own parametrisation (cellcal.quality): rotation log(R_est R_true^T) about the
tool axes (rad), translation t_est - t_true along them (mm). benchmarks/bench_coverage.py runs
the full-size check (200 campaigns of 30 poses per fixture and method).

Tolerances are binomial: a share p = 68.3 % (or 95 %) of N independent campaigns has standard
deviation sqrt(p (1 - p) / N); each share here must lie within 4 of those of its claimed rate
(a correct covariance fails one such check with probability ~6e-5), and the six axes' mean
coverage within 3.5 (the axes of one campaign are correlated, so the sd of their mean is taken
as that of a single axis). The covariances these methods reported before the delta method
(benchmarks/bench_coverage.py) gave 30-42 % within the chi2_6 68.3 % quantile and 60-80 % within
the 95 % one: far outside these bands.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.stats import chi2

from cellcal.calibrate import HANDEYE_METHODS, solve
from cellcal.errors import UntrustedResultError
from cellcal.geometry import log_so3
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign

pytestmark = pytest.mark.slow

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


@pytest.mark.parametrize(
    "method, iterations, n",
    [("joint", 10, 120), ("paper", 10, 80), ("carlson", 60, 60)],
    ids=["joint", "paper", "carlson"],
)
def test_reported_sd_covers_the_true_error_at_its_claimed_rate(method, iterations, n):
    z, d2, k = coverage(method, iterations, n)
    assert k >= 0.9 * n  # nearly every such campaign is trusted (the sd limits are far above these sds)
    assert_covers(z, d2)


def test_hand_eye_only_results_are_never_trusted_and_carry_no_sd():
    c = campaign(0)
    for he in HANDEYE_METHODS:
        with pytest.raises(UntrustedResultError, match="no uncertainty was computed: the hand-eye-only estimate") as e:
            solve(c, "handeye", handeye_method=he)
        r = e.value.result
        assert r.uncertainty is None and r.to_json()["uncertainty"] is None
        assert "no honest uncertainty" in r.to_json()["uncertainty_note"]


def test_an_iteration_stopped_short_of_its_fixed_point_is_refused_and_the_gap_is_predicted():
    """Carlson's alternation contracts slowly: after 10 iterations the estimate still carries part
    of the hand-eye start's error. The delta method's remainder predicts the step to the fixed
    point (the estimate after 300 iterations), and the trust check refuses the result."""
    c = campaign(1)
    with pytest.raises(UntrustedResultError, match="short of its fixed point") as e:
        solve(c, "carlson", 10)
    early = e.value.result
    late = solve(c, "carlson", 300, trust=None)
    gap = true_error(late.T_tool_lidar, early.T_tool_lidar)
    sd = np.sqrt(np.diag(early.uncertainty.covariance))
    assert np.max(np.abs(gap) / sd) > 1.0  # the gap is real: more than 1 sd on some axis
    # In sd units, the linearised prediction agrees to 5 % of the largest gap plus 0.05 sd.
    miss = np.abs(early.uncertainty.remainder - gap) / sd
    assert np.all(miss <= 0.05 * np.max(np.abs(gap) / sd) + 0.05), miss
