"""Fixtures of the contract suites: each suite runs once per implementation (backends.py)."""

from __future__ import annotations

import pytest

from backends import FakeBackend, SickBackend, SimBackend, SimScannerBackend


@pytest.fixture(scope="module", params=["sim", "abb", "ur"])
def backend(request):
    if request.param == "sim":
        yield SimBackend()
        return
    b = FakeBackend(request.param)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def robot(backend):
    """A connected, armed driver of the backend; closed after the test."""
    r = backend.connected()
    yield r
    r.close()


@pytest.fixture(scope="module", params=["sim", "sick-lms4000"])
def scanner_backend(request):
    b = SimScannerBackend() if request.param == "sim" else SickBackend()
    try:
        yield b
    finally:
        b.close()
