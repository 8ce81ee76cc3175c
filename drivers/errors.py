"""The drivers' error tree, rooted at DriverError (docs/DESIGN.md, "Conventions", Errors).

    DriverError
    +-- DriverConnectionError   connect failed, link lost     (also a ConnectionError)
    +-- DriverTimeout           a blocking call ran out of time (also a TimeoutError)
    +-- ProtocolError           malformed bytes, unexpected reply
    +-- DeviceStateError        the device (or driver) is in the wrong state, e.g. not logged in
    +-- DeviceFault             the device itself reports an error (SICK code, robot fault)
    |   +-- SopasError          a SICK ``sFA`` reply, with its SOPAS error code
    +-- UnknownDriverKind       no driver is registered under that kind (also a ValueError)
    +-- DriverUnavailable       the kind's driver module or a library it needs is missing

Raise them with ``raise ... from exc`` so the cause stays chained; the API maps the tree to
HTTP/CLI status codes in one place. The stdlib bases let generic code catch a timeout or a lost
link without knowing this package.
"""

from __future__ import annotations

__all__ = [
    "DriverError",
    "DriverConnectionError",
    "DriverTimeout",
    "ProtocolError",
    "DeviceStateError",
    "DeviceFault",
    "SopasError",
    "UnknownDriverKind",
    "DriverUnavailable",
    "SOPAS_ERROR_NAMES",
    "sopas_error_name",
]


class DriverError(Exception):
    """Base of every error a device driver raises."""


class DriverConnectionError(DriverError, ConnectionError):
    """Connecting failed, or an open link was lost."""


class DriverTimeout(DriverError, TimeoutError):
    """A blocking call did not complete within its timeout."""


class ProtocolError(DriverError):
    """Bytes that do not parse, or a reply that does not answer the request."""


class DeviceStateError(DriverError):
    """The operation is not allowed in the current state (e.g. not logged in, not armed)."""


class DeviceFault(DriverError):
    """The device reported an error. ``code`` is the device's own code (None if it gave none)."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.code = code


# SOPAS error codes as numbered by sick_scan_xd (driver/src/tcp/SopasBase.cpp,
# convertSopasErrorCodeToText) and Wireshark's CoLa dissector; the wording is ours.
SOPAS_ERROR_NAMES: dict[int, str] = {
    0: "ok",
    1: "access denied (wrong user level: log in with SetAccessMode first)",
    2: "unknown method",
    3: "unknown variable",
    4: "local condition failed (value out of range)",
    5: "invalid data",
    6: "unknown error",
    7: "buffer overflow",
    8: "buffer underflow",
    9: "unknown type",
    10: "variable is read-only (write access denied)",
    11: "unknown command for name server",
    12: "unknown CoLa command",
    13: "server busy",
    14: "flex array or string out of bounds",
    15: "unknown event",
    16: "CoLa-A value overflow",
    17: "CoLa-A invalid character",
    18: "OSAI: no message",
    19: "OSAI: no answer message",
    20: "internal error",
    21: "hub address corrupted",
    22: "hub address decoding",
    23: "hub address exceeded",
    24: "hub address: blank expected",
    25: "asynchronous methods are suppressed",
    32: "complex arrays not supported",
}


def sopas_error_name(code: int) -> str:
    """The meaning of SOPAS error ``code``, or ``"unknown SOPAS error"``."""
    return SOPAS_ERROR_NAMES.get(int(code), "unknown SOPAS error")


class SopasError(DeviceFault):
    """The device answered ``sFA <code>``. ``request`` names the command it refused."""

    def __init__(self, code: int, request: str | None = None):
        self.name = sopas_error_name(code)
        self.request = request
        what = f"{request}: " if request else ""
        super().__init__(f"{what}device answered sFA, SOPAS error {int(code)} ({self.name})", code=int(code))


class MotionRefused(DriverError):
    """A move was refused before anything moved: outside the workspace box, beyond the
    orientation limit, above the speed cap, or the robot is not armed. The message says which
    limit and by how much."""


class UnknownDriverKind(DriverError, ValueError):
    """``drivers.open_robot`` / ``open_scanner`` was asked for a kind no driver is registered
    under; the message lists the known kinds."""


class DriverUnavailable(DriverError, ImportError):
    """The driver registered under a kind cannot be imported (its module, or a library it
    needs such as ur_rtde, is missing); the message names the kind and the import error."""
