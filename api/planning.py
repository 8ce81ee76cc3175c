"""From the service's settings to a cellcal.plan.PlanRequest: the configured fixture, taught
reference pose, CAD mount and the robot's limits (api.settings.limits_from_settings, the same
ones the driver enforces); and sweep plans (:func:`sweep_plan`) of short MoveL segments over the
same fixture for calibrating on the move (cellcal.sweepplan, cellcal.sweepcal)."""

from __future__ import annotations

import numpy as np

from cellcal.errors import CalibrationError
from cellcal.plan import PlanRequest
from cellcal.sweepplan import corner_segments

from .settings import Settings, limits_from_settings

__all__ = ["plan_request", "settings_problems", "sweep_plan", "SWEEP_MODE", "SWEEP_SPEED_MM_S"]

#: A plan's "mode" for a sweep plan (a stop-and-scan plan has none, or "stop").
SWEEP_MODE = "sweep"
#: A sweep plan's default TCP speed, mm/s (issue 12's sweep calibration figures: 120 mm/s, 600 Hz).
SWEEP_SPEED_MM_S = 120.0


def settings_problems(settings: Settings) -> list[str]:
    """What the config lacks for planning, in the words of its keys (empty: ready)."""
    out = []
    if settings.robot is None:
        out.append("no [robot] is configured (workspace box, speed cap)")
    if settings.fixture is None:
        out.append("no [fixture] pose is configured")
    if settings.plan.reference is None:
        out.append("no [plan.reference] pose is configured (the taught pose from which the scanner sees the corner)")
    if settings.plan.mount is None:
        out.append("no [plan.mount] is configured (the nominal T_tool_lidar of the scanner mount)")
    return out


def plan_request(settings: Settings, *, n_poses: int | None = None, speed_mm_s: float | None = None,
                 seed: int | None = None) -> PlanRequest:
    """The PlanRequest for the configured cell; None arguments take the [plan] defaults (the
    default speed capped by robot.speed_cap_mm_s)."""
    r, f, p = settings.robot, settings.fixture, settings.plan
    ref = p.reference.T()
    limits = limits_from_settings(settings)
    # The configured default is capped quietly; a speed asked for explicitly is checked (and
    # refused above the cap) by the planner.
    speed = min(p.speed_mm_s, r.speed_cap_mm_s) if speed_mm_s is None else speed_mm_s
    return PlanRequest(
        T_base_corner=f.T(), fixture_kind=f.kind, T_tool_lidar_nominal=p.mount.T(),
        T_base_tool_ref=ref, limits=limits, n_poses=p.n_poses if n_poses is None else n_poses,
        speed_mm_s=speed, plate_mm=f.plate_mm, seed=p.seed if seed is None else seed,
    )


def sweep_plan(settings: Settings, *, segments: int = 8, length_mm: float = 120.0, turn_deg: float = 10.0,
               speed_mm_s: float | None = None, seed: int | None = None) -> dict:
    """A sweep plan for the configured cell as stored JSON: ``segments`` straight MoveL segments
    of ``length_mm`` (mm) turning ``turn_deg`` (deg) each over the fixture
    (cellcal.sweepplan.corner_segments on the nominal cell of :func:`plan_request`, inside the
    configured MotionLimits), run at ``speed_mm_s`` (default SWEEP_SPEED_MM_S capped by the
    robot's speed cap). Returns {"mode": "sweep", "targets": [{"matrix"}] (the segments + 1
    waypoints, T_base_tool, base frame, mm), "sweep": {segments, length_mm, turn_deg, speed_mm_s,
    seed}, "request": the PlanRequest's JSON, "source": "generated"}.

    Every waypoint is checked again as a sweep's poses are (MotionLimits.pose_problems, and the
    speed by speed_problems); the view of the fixture is corner_segments' own rule (a segment's
    middle sees all three faces, its ends two: stop-and-scan's three-face check does not apply).
    Raises CalibrationError naming what limited it."""
    r, p = settings.robot, settings.plan
    speed = min(SWEEP_SPEED_MM_S, r.speed_cap_mm_s) if speed_mm_s is None else float(speed_mm_s)
    seed = p.seed if seed is None else int(seed)
    req = plan_request(settings, speed_mm_s=speed, seed=seed)
    problems = req.limits.speed_problems(speed)
    if problems:
        raise CalibrationError("sweep plan: " + "; ".join(problems))
    waypoints = corner_segments(req.cell(), np.random.default_rng(seed), segments, length_mm, turn_deg,
                                limits=req.limits)
    problems = [f"waypoint {k}: {m}" for k, T in enumerate(waypoints) for m in req.limits.pose_problems(T)]
    if problems:  # corner_segments keeps to the limits: a finding here is a bug, not a plan
        raise CalibrationError("sweep plan: " + "; ".join(problems))
    return {
        "mode": SWEEP_MODE, "source": "generated",
        "targets": [{"matrix": T.tolist()} for T in waypoints],
        "sweep": {"segments": int(segments), "length_mm": float(length_mm), "turn_deg": float(turn_deg),
                  "speed_mm_s": speed, "seed": seed},
        "request": req.to_json(),
    }
