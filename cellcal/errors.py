"""The core's error tree: every error is a ValueError whose message names what and where."""

from __future__ import annotations

__all__ = [
    "CalibrationError",
    "DatasetError",
    "FeatureError",
    "DegenerateScanError",
    "HandEyeError",
    "RefinementError",
    "UntrustedResultError",
]


class CalibrationError(ValueError):
    """Base of every error the calibration core raises."""


class DatasetError(CalibrationError):
    """A campaign file is malformed. Carries the file, line (1-based, or None) and field."""

    def __init__(self, file: str, line: int | None, field: str | None, reason: str):
        self.file = str(file)
        self.line = line
        self.field = field
        self.reason = reason
        where = self.file
        if line is not None:
            where += f":{line}"
        if field:
            where += f": field {field!r}"
        super().__init__(f"{where}: {reason}")


class FeatureError(CalibrationError):
    """A scan does not show the corner feature. ``scan`` names the scan, ``reason`` says why."""

    def __init__(self, scan, reason: str):
        self.scan = scan
        self.reason = reason
        super().__init__(f"scan {scan}: {reason}")


class DegenerateScanError(FeatureError):
    """The scan shows three lines, but their geometry gives no reliable corner pose."""


class HandEyeError(CalibrationError):
    """AX = XB (or AX = ZB) has no reliable solution for the given motions."""


class RefinementError(CalibrationError):
    """The plane-based refinement cannot proceed (too few points or scans, singular system)."""


class UntrustedResultError(CalibrationError):
    """A calibration was computed but is not to be trusted (too uncertain, undetermined
    parameters). ``result`` holds it, for inspection only."""

    def __init__(self, message: str, result=None):
        self.result = result
        super().__init__(message)
