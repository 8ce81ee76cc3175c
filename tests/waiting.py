"""The one way tests wait: poll a condition until it holds, failing after a generous deadline.

A loaded host makes everything later, never earlier, so a test waits for what it needs to see
(with a deadline far beyond the normal time) instead of sleeping for a time it hopes is enough.
Where the outcome depends on how far time has run (a move half done), the test hands the fake a
:class:`ManualClock` and advances it itself.
"""

from __future__ import annotations

import threading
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


class ManualClock:
    """A clock (s) that moves only when the test advances it: pass it where a fake or a driver
    takes ``clock=``, and what depends on time is exactly as far along as the test says."""

    def __init__(self, t: float = 1000.0):
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


class When(threading.Thread):
    """Runs ``action()`` on a thread of its own as soon as ``pred()`` holds (polled every 5 ms,
    at most ``timeout_s``): a fault injected when the device reports the moment, not after a
    timer. :meth:`check` joins and re-raises what went wrong in the thread."""

    def __init__(self, pred, action, what: str, timeout_s: float = 30.0):
        super().__init__(daemon=True)
        self.pred, self.action, self.what, self.timeout_s, self.error = pred, action, what, timeout_s, None
        self.start()

    def run(self):
        try:
            wait_until(self.pred, self.timeout_s, self.what, poll_s=0.005)
            self.action()
        except BaseException as e:  # noqa: BLE001 - handed to the test thread by check()
            self.error = e

    def check(self):
        self.join(self.timeout_s + 10.0)
        assert not self.is_alive(), f"{self.what}: the action did not finish"
        if self.error is not None:
            raise self.error
