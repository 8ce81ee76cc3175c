"""Paths for calibrating on the move: short straight MoveL segments over the corner fixture.

A sweep calibration (cellcal.sweepcal) estimates T_tool_lidar, the three planes and the clock
offset together. What makes all of them observable (docs/method.md, "Observability"): the
orientation must turn about several axes (as for AX = XB), and the direction of motion must
vary in the tool frame, or the offset (a shift of every point by velocity x offset) cannot be
told from a translation of T_tool_lidar. So each segment runs a given length in a new direction
(mostly across the scan plane, so the plane slides over the fixture, with a random part within
it) while the orientation turns by a fixed angle about a random axis (of a few such moves, the
one that takes the orientation farthest from the earlier ones); each waypoint is one from
which the corner is seen (cellcal.sim.view_report), each segment's middle one from which it
scans well, and inside the motion limits if given.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import CalibrationError
from .geometry import exp_so3, inv_T, rotation_angles_deg
from .limits import MotionLimits
from .sim import SimCell, lidar_corner_pose, sample_tool_poses, view_report

__all__ = ["corner_segments"]

# Proposals per segment before a new start, and new starts before giving up.
_TRIES = 100
_RESTARTS = 20
# Valid continuations drawn per segment; the one turning farthest from the path is taken.
_CHOICES = 8
#: Beams on each of two faces a segment's end must still show.
MIN_END_BEAMS = 20


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _allowed(T_base_tool: np.ndarray, limits: MotionLimits | None) -> bool:
    return limits is None or all(bool(a[0]) for a in limits.allowed(T_base_tool[None]))


def _view(cell: SimCell, T_base_tool: np.ndarray):
    return view_report(cell, inv_T(lidar_corner_pose(cell, T_base_tool)))


def _crosses(cell: SimCell, T_base_tool: np.ndarray, limits: MotionLimits | None) -> bool:
    """The pose scans all three faces well (the rules of cellcal.sim.sample_tool_poses)."""
    return _allowed(T_base_tool, limits) and _view(cell, T_base_tool).ok


def _sees(cell: SimCell, T_base_tool: np.ndarray, limits: MotionLimits | None) -> bool:
    """The pose's scan still cuts at least two faces with MIN_END_BEAMS beams each."""
    return _allowed(T_base_tool, limits) and int(np.sum(_view(cell, T_base_tool).points_per_face >= MIN_END_BEAMS)) >= 2


def _between(Ta: np.ndarray, Tb: np.ndarray, f: float) -> np.ndarray:
    """The MoveL pose a fraction f from Ta to Tb: position linear, orientation slerped."""
    T = np.eye(4)
    T[:3, 3] = (1.0 - f) * Ta[:3, 3] + f * Tb[:3, 3]
    T[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([Ta[:3, :3], Tb[:3, :3]])))([f]).as_matrix()[0]
    return T


def corner_segments(
    cell: SimCell,
    rng: np.random.Generator,
    segments: int = 8,
    length_mm: float = 120.0,
    turn_deg: float = 10.0,
    *,
    limits: MotionLimits | None = None,
    across: float = 0.8,
) -> np.ndarray:
    """(segments + 1, 4, 4) waypoints T_base_tool (base frame, mm) of ``segments`` straight
    MoveL segments of length_mm (mm) over the cell's corner fixture, the orientation turning by
    turn_deg (deg) about a random axis along each.

    The first waypoint is a pose of cellcal.sim.sample_tool_poses; each segment's direction is
    a unit vector with weight ``across`` along the scan plane's normal (either sign) and the rest
    random within the plane. Every segment's midpoint (and the first waypoint) scans all three
    faces well (cellcal.sim.view_report), every later waypoint still cuts two faces (so towards
    a segment's ends the scans are partial, which cellcal.sweepcal uses too), and, given
    ``limits``, every waypoint and midpoint is allowed by them. A walk that finds no such
    continuation starts again from another pose; raises CalibrationError naming the segment
    when none of _RESTARTS walks gets through.
    """
    n_seg = int(segments)
    if n_seg < 1 or n_seg != segments:
        raise CalibrationError(f"corner_segments: segments {segments!r} must be an integer >= 1")
    L = float(length_mm)
    turn = math.radians(float(turn_deg))
    if not (math.isfinite(L) and L > 0) or not (math.isfinite(turn) and 0 <= turn < math.pi):
        raise CalibrationError(f"corner_segments: length_mm {length_mm!r} must be > 0 and turn_deg {turn_deg!r} in [0, 180)")
    if not 0.0 <= across <= 1.0:
        raise CalibrationError(f"corner_segments: across {across!r} must be in [0, 1]")
    failed = ""
    for _ in range(_RESTARTS):
        path, failed = _walk(cell, rng, n_seg, L, turn, limits, across)
        if path is not None:
            return np.stack(path)
    raise CalibrationError(f"corner_segments: {failed} in {_RESTARTS} attempts from different start poses")


def _walk(cell, rng, n_seg, L, turn, limits, across):
    """(the waypoints, "") or (None, why not) of one attempt from a sampled start pose."""
    for _ in range(_TRIES):
        start = sample_tool_poses(cell, 1, rng)[0]
        if _crosses(cell, start, limits):
            break
    else:
        return None, f"no start pose within the motion limits ({_TRIES} tries)"
    path = [start]
    for k in range(n_seg):
        T = path[-1]
        lidar = T @ cell.T_tool_lidar
        normal, in_plane = lidar[:3, 2], lidar[:3, :2]
        found = []
        for _ in range(_TRIES):
            a = rng.normal(size=2)
            d = across * rng.choice([-1.0, 1.0]) * normal + math.sqrt(1.0 - across**2) * (in_plane @ _unit(a))
            T_next = np.eye(4)
            T_next[:3, :3] = exp_so3(turn * _unit(rng.normal(size=3))) @ T[:3, :3]
            T_next[:3, 3] = T[:3, 3] + L * _unit(d)
            if _crosses(cell, _between(T, T_next, 0.5), limits) and _sees(cell, T_next, limits):
                found.append(T_next)
                if len(found) == _CHOICES:
                    break
        if found:
            # The orientation farthest (summed angle) from the earlier ones: the turns spread the
            # orientations (what determines T_tool_lidar's translation) instead of wandering back.
            R_path = np.stack([P[:3, :3] for P in path])
            far = [rotation_angles_deg(np.swapaxes(R_path, 1, 2) @ C[:3, :3]).sum() for C in found]
            path.append(found[int(np.argmax(far))])
        else:
            where = " within the motion limits" if limits is not None else ""
            return None, (f"segment {k + 1} of {n_seg}: no {L:g} mm move turning {np.degrees(turn):g} deg keeps the "
                          f"corner in view{where} ({_TRIES} tries)")
    return path, ""
