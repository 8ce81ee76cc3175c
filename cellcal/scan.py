"""One 2D scan as the device reports it: ranges on a regular beam fan.

Lidar frame (shared/DESIGN.md): origin at the optical centre, x = the 0 deg beam, y = the 90 deg
beam, the scan plane is z = 0. Beam i points at ``start_angle_rad + i * step_rad``. A range of 0
(or any non-finite or negative value) means no return.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Scan"]


@dataclass(frozen=True, eq=False)
class Scan:
    """A scan: ``ranges_mm`` (n,) float64 along each beam, mm; 0 = no return.

    ``start_angle_rad`` and ``step_rad`` define the beam angles; ``rssi`` (n,) is optional and
    device-specific (kept, not used by the geometry).
    """

    ranges_mm: np.ndarray
    start_angle_rad: float
    step_rad: float
    rssi: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        r = np.asarray(self.ranges_mm, dtype=float).reshape(-1)
        object.__setattr__(self, "ranges_mm", r)
        if self.rssi is not None:
            s = np.asarray(self.rssi, dtype=float).reshape(-1)
            if s.shape != r.shape:
                raise ValueError(f"rssi has {s.size} values but ranges_mm has {r.size}")
            object.__setattr__(self, "rssi", s)
        if not np.isfinite(self.start_angle_rad) or not np.isfinite(self.step_rad) or self.step_rad == 0:
            raise ValueError(
                f"beam fan start {self.start_angle_rad} rad, step {self.step_rad} rad is not a valid fan"
            )

    @property
    def n_beams(self) -> int:
        return int(self.ranges_mm.size)

    def angles_rad(self) -> np.ndarray:
        """(n,) beam angles in the lidar's scan plane, rad."""
        return self.start_angle_rad + self.step_rad * np.arange(self.n_beams)

    def valid(self) -> np.ndarray:
        """(n,) bool: beams with a return (finite range > 0)."""
        r = self.ranges_mm
        return np.isfinite(r) & (r > 0)

    def directions(self) -> np.ndarray:
        """(n, 2) unit beam directions in the lidar frame's x-y plane."""
        a = self.angles_rad()
        return np.column_stack([np.cos(a), np.sin(a)])

    def points_xy(self) -> np.ndarray:
        """(n, 2) points in the lidar frame, mm; beams without a return give NaN."""
        r = np.where(self.valid(), self.ranges_mm, np.nan)
        return self.directions() * r[:, None]
