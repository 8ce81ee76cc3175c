"""One 2D scan as the device reports it: ranges on a regular beam fan.

Lidar frame (docs/DESIGN.md, "Conventions"): origin at the optical centre, x = the 0 deg beam, y = the 90 deg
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
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        # The ranges are copied and frozen so the cached points can never go stale.
        r = np.array(self.ranges_mm, dtype=float).reshape(-1)
        r.flags.writeable = False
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
        """(n, 2) unit beam directions in the lidar frame's x-y plane (read-only, computed once)."""
        d = self._cache.get("directions")
        if d is None:
            a = self.angles_rad()
            d = np.column_stack([np.cos(a), np.sin(a)])
            d.flags.writeable = False
            self._cache["directions"] = d
        return d

    def points_xy(self) -> np.ndarray:
        """(n, 2) points in the lidar frame, mm; beams without a return give NaN (read-only,
        computed once)."""
        p = self._cache.get("points_xy")
        if p is None:
            r = np.where(self.valid(), self.ranges_mm, np.nan)
            p = self.directions() * r[:, None]
            p.flags.writeable = False
            self._cache["points_xy"] = p
        return p
