"""From the service's settings to a cellcal.plan.PlanRequest: the configured fixture, taught
reference pose, CAD mount and the robot's limits (api.settings.limits_from_settings, the same
ones the driver enforces)."""

from __future__ import annotations

from cellcal.plan import PlanRequest

from .settings import Settings, limits_from_settings

__all__ = ["plan_request", "settings_problems"]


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
