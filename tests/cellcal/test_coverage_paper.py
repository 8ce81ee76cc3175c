"""The paper method's reported 1-sigma covers its true error at the claimed rate (the cases and
tolerances of test_coverage.py, in a file of its own so the suite's workers run it beside the
others)."""

import pytest
from coverage_cases import assert_covers, coverage

pytestmark = pytest.mark.slow


def test_reported_sd_covers_the_true_error_at_its_claimed_rate_paper():
    z, d2, k = coverage("paper", 10, 80)
    assert k >= 0.9 * 80  # nearly every such campaign is trusted (the sd limits are far above these sds)
    assert_covers(z, d2)
