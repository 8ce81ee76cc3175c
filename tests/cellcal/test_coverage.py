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

import numpy as np
import pytest
from coverage_cases import assert_covers, campaign, coverage, true_error

from cellcal.calibrate import HANDEYE_METHODS, solve
from cellcal.errors import UntrustedResultError

pytestmark = pytest.mark.slow


def test_reported_sd_covers_the_true_error_at_its_claimed_rate_joint():
    z, d2, k = coverage("joint", 10, 120)
    assert k >= 0.9 * 120  # nearly every such campaign is trusted (the sd limits are far above these sds)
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
