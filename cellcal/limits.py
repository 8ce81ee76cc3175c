"""Motion limits: where the flange may go and how fast, one definition for planner and drivers.

A target flange pose T_base_tool (4, 4, base frame, mm) is allowed only inside the configured
workspace box (base frame, mm), within a maximum rotation from a reference orientation (the
taught pose a plan is built around), and at a speed no higher than the cap. The check is pure
and has one implementation, ``MotionLimits.allowed`` on a stack of poses: the planner
(cellcal.plan) keeps its candidates with it and the drivers refuse a move with it
(drivers/limits.py), so a plan's preview and the driver's check at motion time agree on every
pose, at the boundary too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CalibrationError
from .geometry import is_rigid, make_T, rotvecs

__all__ = ["MotionLimits"]


def _err(msg: str) -> CalibrationError:
    return CalibrationError(f"motion limits: {msg}")


def _not_a_pose(T: np.ndarray) -> str | None:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return f"target is not a finite 4 x 4 pose (shape {T.shape})"
    return None


@dataclass(frozen=True, eq=False)
class MotionLimits:
    """workspace_min_mm, workspace_max_mm: (3,) corners of the allowed box for the flange origin,
    base frame, mm (inclusive). reference_R: (3, 3) orientation (or a (4, 4) pose, whose rotation
    is taken) the tool may turn away from by at most max_rotation_deg (None: no orientation
    limit). speed_cap_mm_s: the fastest allowed TCP speed, mm/s (inclusive).

    Bad limits raise CalibrationError (a ValueError) naming the field."""

    workspace_min_mm: np.ndarray
    workspace_max_mm: np.ndarray
    speed_cap_mm_s: float
    reference_R: np.ndarray | None = None
    max_rotation_deg: float = 180.0

    def __post_init__(self):
        try:
            lo = np.asarray(self.workspace_min_mm, dtype=float).reshape(3)
            hi = np.asarray(self.workspace_max_mm, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise _err("workspace_min_mm and workspace_max_mm must be 3 numbers each") from None
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise _err(f"workspace box min {lo.tolist()} must be below max {hi.tolist()} on every axis")
        try:
            speed = float(self.speed_cap_mm_s)
            rot = float(self.max_rotation_deg)
        except (TypeError, ValueError):
            raise _err(f"speed cap {self.speed_cap_mm_s!r} mm/s and max_rotation_deg {self.max_rotation_deg!r} must be numbers") from None
        if not (np.isfinite(speed) and speed > 0):
            raise _err(f"speed cap {self.speed_cap_mm_s} mm/s must be a finite number > 0")
        if not 0 < rot <= 180:
            raise _err(f"max_rotation_deg {self.max_rotation_deg} must be in (0, 180]")
        object.__setattr__(self, "workspace_min_mm", lo)
        object.__setattr__(self, "workspace_max_mm", hi)
        object.__setattr__(self, "speed_cap_mm_s", speed)
        object.__setattr__(self, "max_rotation_deg", rot)
        if self.reference_R is not None:
            R = np.asarray(self.reference_R, dtype=float)
            if R.shape == (4, 4):
                R = R[:3, :3]
            if R.shape != (3, 3) or not is_rigid(make_T(R, np.zeros(3))):
                raise _err(f"reference_R must be a (3, 3) rotation (shape {R.shape})")
            object.__setattr__(self, "reference_R", R)

    def turn_deg(self, T_base_tool: np.ndarray) -> np.ndarray:
        """(M,) geodesic angle, deg, of each flange orientation of a (M, 4, 4) stack from
        reference_R (zeros without one).

        R @ reference_R.T is summed element by element rather than by a matrix product, whose
        rounding may depend on the array's memory layout (numpy hands some layouts to BLAS):
        one pose gets the same angle, to the last bit, alone or in a stack of any layout."""
        T = np.asarray(T_base_tool, dtype=float)
        if self.reference_R is None:
            return np.zeros(len(T))
        R_rel = np.sum(T[:, :3, None, :3] * self.reference_R[None, None, :, :], axis=-1)
        return np.degrees(np.linalg.norm(rotvecs(R_rel), axis=1))

    def allowed(self, T_base_tool: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(in the box (M,), within the orientation limit (M,)) for a (M, 4, 4) stack of finite
        flange poses: THE check, of the planner and the drivers alike."""
        T = np.asarray(T_base_tool, dtype=float)
        p = T[:, :3, 3]
        box = np.all((p >= self.workspace_min_mm) & (p <= self.workspace_max_mm), axis=1)
        return box, self.turn_deg(T) <= self.max_rotation_deg

    def pose_problems(self, T_base_tool: np.ndarray) -> list[str]:
        """Every box and orientation limit the flange pose T_base_tool (4, 4, base, mm) breaks,
        in plain words (empty: allowed)."""
        T = np.asarray(T_base_tool, dtype=float)
        if bad := _not_a_pose(T):
            return [bad]
        box, orient = self.allowed(T[None])
        out = []
        if not box[0]:
            p = T[:3, 3]
            for k, axis in enumerate("xyz"):
                lo, hi = self.workspace_min_mm[k], self.workspace_max_mm[k]
                if p[k] < lo:
                    out.append(f"{axis} {p[k]:.1f} mm is {lo - p[k]:.1f} mm below the workspace box ({lo:.1f})")
                elif p[k] > hi:
                    out.append(f"{axis} {p[k]:.1f} mm is {p[k] - hi:.1f} mm above the workspace box ({hi:.1f})")
        if not orient[0]:
            ang = float(self.turn_deg(T[None])[0])
            out.append(f"orientation {ang:.1f} deg from the reference exceeds the limit of {self.max_rotation_deg:g} deg")
        return out

    def speed_problems(self, speed_mm_s: float) -> list[str]:
        """The speed limit broken by moving at speed_mm_s (mm/s), if any."""
        try:
            v = float(speed_mm_s)
        except (TypeError, ValueError):
            return [f"speed {speed_mm_s!r} mm/s must be a positive number"]
        if not (np.isfinite(v) and v > 0):
            return [f"speed {speed_mm_s} mm/s must be a positive number"]
        if v > self.speed_cap_mm_s:
            return [f"speed {speed_mm_s:g} mm/s exceeds the cap of {self.speed_cap_mm_s:g} mm/s"]
        return []

    def problems(self, T_base_tool: np.ndarray, speed_mm_s: float) -> list[str]:
        """Every limit moving to T_base_tool (4, 4, base, mm) at speed_mm_s (mm/s) would break,
        in plain words (empty: allowed)."""
        T = np.asarray(T_base_tool, dtype=float)
        if bad := _not_a_pose(T):
            return [bad]  # nothing else about such a target means anything
        return self.pose_problems(T) + self.speed_problems(speed_mm_s)

    def to_json(self) -> dict:
        return {
            "workspace_min_mm": self.workspace_min_mm.tolist(),
            "workspace_max_mm": self.workspace_max_mm.tolist(),
            "speed_cap_mm_s": self.speed_cap_mm_s,
            "reference_R": None if self.reference_R is None else self.reference_R.tolist(),
            "max_rotation_deg": self.max_rotation_deg,
        }

    @classmethod
    def from_json(cls, d: dict) -> MotionLimits:
        """The limits from their to_json form (max_rotation_deg and reference_R optional)."""
        if not isinstance(d, dict):
            raise _err(f"must be a JSON object, got {type(d).__name__}")
        try:
            return cls(
                workspace_min_mm=d["workspace_min_mm"],
                workspace_max_mm=d["workspace_max_mm"],
                speed_cap_mm_s=d["speed_cap_mm_s"],
                reference_R=d.get("reference_R"),
                max_rotation_deg=d.get("max_rotation_deg", 180.0),
            )
        except KeyError as e:
            raise _err(f"missing field {e}") from None
