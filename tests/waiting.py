"""The one way tests wait: poll a condition until it holds, failing after a generous deadline.

A loaded host makes everything later, never earlier, so a test waits for what it needs to see
(with a deadline far beyond the normal time) instead of sleeping for a time it hopes is enough.
"""

from __future__ import annotations

import time

import pytest


def wait_until(pred, timeout_s: float, what: str, poll_s: float = 0.01):
    """``pred()``'s first truthy value; fails the test naming ``what`` after ``timeout_s`` s."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout_s:g} s")
        time.sleep(poll_s)
