"""The scanner model: a 2D scanner's beam fan, and the SICK LMS4121R's, in one place.

``BeamModel`` is the fan as the calibration and the simulation use it (radians, one beam per
angle in the lidar's scan plane). ``DeviceFan`` is the same fan in the device's own integer
units (SOPAS angles, 1/10000 deg: docs/protocols/sick.md, LMPoutputRange and the LMDscandata
channels), which the SICK driver (drivers/sick/device.py) writes and the scanner fake
(drivers/sim/scanner.py) sends; ``LMS4121R_FAN.beam_model()`` is ``LMS4121R``, so the
simulated cell, the fake's telegrams and the driver's configuration describe one fan.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import radians

import numpy as np

from .errors import CalibrationError

__all__ = ["ANGLE_UNITS_PER_DEG", "LMS4121R", "LMS4121R_FAN", "BeamModel", "DeviceFan"]

#: SOPAS angles and angle steps are integers in 1/10000 deg.
ANGLE_UNITS_PER_DEG = 10_000


@dataclass(frozen=True)
class BeamModel:
    """A 2D scanner's beam fan: beam i at ``start_angle_rad + i * step_rad`` in the lidar's
    scan plane (direction (cos a, sin a, 0) in the lidar frame). Returns outside
    [min_range_mm, max_range_mm] read as 0 (no return)."""

    start_angle_rad: float
    step_rad: float
    n_beams: int
    min_range_mm: float = 700.0
    max_range_mm: float = 3000.0

    def __post_init__(self):
        if not (np.isfinite(self.start_angle_rad) and np.isfinite(self.step_rad) and self.step_rad != 0):
            raise CalibrationError(
                f"beam model: start {self.start_angle_rad} rad, step {self.step_rad} rad is not a fan"
            )
        if int(self.n_beams) != self.n_beams or self.n_beams < 2:
            raise CalibrationError(f"beam model: n_beams {self.n_beams} must be an integer >= 2")
        if not 0.0 <= self.min_range_mm < self.max_range_mm:
            raise CalibrationError(f"beam model: range window [{self.min_range_mm}, {self.max_range_mm}] mm is empty")

    def angles_rad(self) -> np.ndarray:
        """(n_beams,) beam angles in the scan plane, rad (the same formula as Scan.angles_rad)."""
        return self.start_angle_rad + self.step_rad * np.arange(int(self.n_beams))

    @property
    def centre_angle_rad(self) -> float:
        """Angle (rad) of the middle of the fan."""
        return float(self.start_angle_rad + 0.5 * (int(self.n_beams) - 1) * self.step_rad)

    def directions(self) -> np.ndarray:
        """(n_beams, 3) unit beam directions in the lidar frame (z = 0)."""
        a = self.angles_rad()
        return np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])


@dataclass(frozen=True)
class DeviceFan:
    """A SICK scanner's whole fan in the device's units: ``start_angle`` and ``stop_angle`` the
    first and last beam, 1/10000 deg (SOPAS angles, LMPoutputRange's sector); the resolution is
    1/``beams_per_deg`` deg (SICK resolutions are 1/n deg)."""

    start_angle: int
    stop_angle: int
    beams_per_deg: int

    def __post_init__(self):
        if self.beams_per_deg < 1 or self.stop_angle <= self.start_angle:
            raise CalibrationError(f"device fan: {self} is not a fan")
        if (self.stop_angle - self.start_angle) * self.beams_per_deg % ANGLE_UNITS_PER_DEG:
            raise CalibrationError(f"device fan: {self} does not end on a beam")

    @property
    def step(self) -> int:
        """The beam step as the telegram gives it: the true step rounded to 1/10000 deg (833
        for 1/12 deg; drivers.sick.codec.nominal_step_deg reads it back)."""
        return round(ANGLE_UNITS_PER_DEG / self.beams_per_deg)

    @property
    def pitch(self) -> float:
        """The true beam step, 1/10000 deg (833.33... for 1/12 deg)."""
        return ANGLE_UNITS_PER_DEG / self.beams_per_deg

    @property
    def n_beams(self) -> int:
        return (self.stop_angle - self.start_angle) * self.beams_per_deg // ANGLE_UNITS_PER_DEG + 1

    def beam_model(self, **ranges) -> BeamModel:
        """The fan as a BeamModel (rad); ``ranges``: its min_range_mm / max_range_mm."""
        return BeamModel(radians(self.start_angle / ANGLE_UNITS_PER_DEG), radians(1.0 / self.beams_per_deg),
                         self.n_beams, **ranges)


# SICK LMS4121R-13000 as it reports itself: 841 beams from 55 deg in 1/12 deg steps (to 125 deg),
# a 70 deg fan centred on the lidar's +y axis.
LMS4121R_FAN = DeviceFan(550_000, 1_250_000, 12)
LMS4121R = LMS4121R_FAN.beam_model()
