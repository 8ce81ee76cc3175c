"""Motion limits every robot driver checks before anything moves.

A target flange pose T_base_tool (4, 4, mm) is allowed only inside the configured workspace box
(base frame, mm), within a maximum rotation from a reference orientation (the taught pose the
plan is built around), and at a speed no higher than the cap. The check is pure, so the service
can preview a whole plan with the same rules the driver applies at motion time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellcal.geometry import rotation_error_deg
from drivers.errors import MotionRefused

__all__ = ["MotionLimits"]


@dataclass(frozen=True, eq=False)
class MotionLimits:
    """workspace_min_mm, workspace_max_mm: (3,) corners of the allowed box for the flange origin,
    base frame, mm. reference_R: (3, 3) orientation the tool may turn away from by at most
    max_rotation_deg (None: no orientation limit). speed_cap_mm_s: the fastest allowed TCP speed."""

    workspace_min_mm: np.ndarray
    workspace_max_mm: np.ndarray
    speed_cap_mm_s: float
    reference_R: np.ndarray | None = None
    max_rotation_deg: float = 180.0

    def __post_init__(self):
        lo = np.asarray(self.workspace_min_mm, dtype=float).reshape(3)
        hi = np.asarray(self.workspace_max_mm, dtype=float).reshape(3)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"workspace box min {lo.tolist()} must be below max {hi.tolist()} on every axis")
        if not (np.isfinite(self.speed_cap_mm_s) and self.speed_cap_mm_s > 0):
            raise ValueError(f"speed cap {self.speed_cap_mm_s} mm/s must be a positive number")
        if not 0 < self.max_rotation_deg <= 180:
            raise ValueError(f"max_rotation_deg {self.max_rotation_deg} must be in (0, 180]")
        object.__setattr__(self, "workspace_min_mm", lo)
        object.__setattr__(self, "workspace_max_mm", hi)
        if self.reference_R is not None:
            object.__setattr__(self, "reference_R", np.asarray(self.reference_R, dtype=float).reshape(3, 3))

    def problems(self, T_base_tool: np.ndarray, speed_mm_s: float) -> list[str]:
        """Every limit the move would break, in plain words (empty: allowed)."""
        T = np.asarray(T_base_tool, dtype=float)
        out = []
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return [f"target is not a finite 4 x 4 pose (shape {T.shape})"]
        p = T[:3, 3]
        for k, axis in enumerate("xyz"):
            if p[k] < self.workspace_min_mm[k]:
                out.append(f"{axis} {p[k]:.1f} mm is {self.workspace_min_mm[k] - p[k]:.1f} mm below the workspace box ({self.workspace_min_mm[k]:.1f})")
            elif p[k] > self.workspace_max_mm[k]:
                out.append(f"{axis} {p[k]:.1f} mm is {p[k] - self.workspace_max_mm[k]:.1f} mm above the workspace box ({self.workspace_max_mm[k]:.1f})")
        if self.reference_R is not None:
            ang = rotation_error_deg(T[:3, :3], self.reference_R)
            if ang > self.max_rotation_deg:
                out.append(f"orientation {ang:.1f} deg from the reference exceeds the limit of {self.max_rotation_deg:g} deg")
        if not (np.isfinite(speed_mm_s) and speed_mm_s > 0):
            out.append(f"speed {speed_mm_s} mm/s must be a positive number")
        elif speed_mm_s > self.speed_cap_mm_s:
            out.append(f"speed {speed_mm_s:g} mm/s exceeds the cap of {self.speed_cap_mm_s:g} mm/s")
        return out

    def check(self, T_base_tool: np.ndarray, speed_mm_s: float) -> None:
        """Raise MotionRefused naming every broken limit; return quietly if the move is allowed."""
        problems = self.problems(T_base_tool, speed_mm_s)
        if problems:
            raise MotionRefused("move refused: " + "; ".join(problems))
