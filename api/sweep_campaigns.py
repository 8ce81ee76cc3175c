"""Sweep campaigns: calibrating on the move through the service (issue 12 part 5).

A sweep plan (api.planning.sweep_plan, ``POST /v1/plans {"mode": "sweep"}``) holds the waypoints
of short MoveL segments over the fixture. ``POST /v1/campaigns/run {"plan_id", "mode": "sweep"}``
(:func:`start_sweep_campaign`) makes the same role, armed and limits checks as a stop-and-scan
campaign before anything moves, then runs the path on api.sweeps.SweepRunner: to the first
waypoint (stop and go), then every segment at the plan's speed without stopping, poses and scans
recorded into one sweep directory (cellcal.sweep/1) by the sweep recorder, progress as the
sweep's events. One id names both records: the sweep (``GET /v1/sweeps/{id}``, its events and
cloud) and the campaign (``GET /v1/campaigns`` lists it with meta "mode": "sweep"; its status
follows the sweep: running, then done or failed, sample_count the scans kept).

``POST /v1/campaigns/{id}/calibrate`` on a sweep campaign (:func:`solve_sweep_campaign`) runs
cellcal.sweepcal.solve_sweep (T_tool_lidar, the planes and the clock offset together; its
result JSON has time_offset_ms and time_offset_sd_ms beside the uncertainty and trust of a
stop-and-scan result); an untrusted result is stored and refused as for campaigns. A failed
sweep (a lost link) keeps its data and can still be calibrated if enough of it was recorded.
"""

from __future__ import annotations

import numpy as np

from cellcal.calibrate import TrustLimits
from cellcal.fixture import FixtureKind
from cellcal.sweep import read_sweep
from cellcal.sweepcal import solve_sweep

from .errors import BadRequest, Conflict
from .planning import SWEEP_MODE
from .runner import CampaignState
from .sweeps import SweepOptions, SweepState

__all__ = ["start_sweep_campaign", "solve_sweep_campaign", "is_sweep_campaign", "SWEEP_METHOD"]

#: The method a sweep campaign's calibration is stored under.
SWEEP_METHOD = "sweep"
_CAMPAIGN_STATE = {SweepState.DONE: CampaignState.DONE, SweepState.FAILED: CampaignState.FAILED}


def is_sweep_campaign(meta: dict) -> bool:
    """The campaign record's meta is a sweep campaign's."""
    return meta.get("mode") == SWEEP_MODE


def start_sweep_campaign(app, plan_rec, started_by: str) -> str:
    """Run the stored sweep plan ``plan_rec`` (api.store.PlanRecord) as a sweep campaign; returns
    its id (the sweep's). Refuses before motion as SweepRunner.start does (RunnerBusy, MotionRefused,
    DriverError); Conflict for a plan that is not a sweep plan."""
    store, settings, sweeps = app.state.store, app.state.settings, app.state.sweeps
    plan = plan_rec.plan or {}
    if plan.get("mode") != SWEEP_MODE:
        raise Conflict(f"plan {plan_rec.id} is a stop-and-scan plan; run it with mode \"stop\", or make a sweep plan "
                       "with POST /v1/plans {\"mode\": \"sweep\"}")
    waypoints = np.asarray([t["matrix"] for t in plan["targets"]], dtype=float)
    speed = float(plan["sweep"]["speed_mm_s"])
    kind = FixtureKind.parse(settings.fixture.kind, "fixture.kind")
    r = settings.robot
    meta = {"mode": SWEEP_MODE, "plan_id": plan_rec.id, "fixture": {"kind": kind.short},
            "robot": {"kind": r.kind, "address": r.address, "tool": r.tool, "work_object": r.work_object},
            "scanner": {"model": "SICK LMS4121R", "address": settings.scanner.address},
            "started_by": started_by}

    ids: list[str] = []

    def created(sweep_id, directory, _sweep_meta):
        store.add_campaign(directory, CampaignState.RUNNING, 0, {**meta, "sweep_id": sweep_id}, sweep_id)
        ids.append(sweep_id)

    def ended(state, counts, _reason):
        store.update_campaign(ids[0], status=_CAMPAIGN_STATE[state], sample_count=counts.scans)

    return sweeps.start_path(waypoints, SweepOptions(speed_mm_s=speed), {"kind": kind.value}, started_by,
                             extra_meta={"plan_id": plan_rec.id, "campaign": True}, on_created=created, on_end=ended)


def solve_sweep_campaign(rec, body):
    """The SweepCalibrationResult of the sweep campaign ``rec`` (api.store.CampaignRecord) under
    the calibrate request ``body`` (api.routes.calibrations.CalibrateRequest): solve_sweep with
    the request's loss when given, else "auto"; raises as solve_sweep does (UntrustedResultError
    with the result). Conflict while it records; BadRequest for options a sweep solve does not take."""
    if rec.status in CampaignState.ACTIVE:
        raise Conflict(f"sweep campaign {rec.id} is still recording; calibrate it once it ended")
    if body.method != "joint":
        raise BadRequest(f"method {body.method!r}: a sweep campaign is solved by the joint estimator on the move "
                         "(method \"joint\")")
    if body.holdout:
        raise BadRequest("holdout: a sweep campaign has no held-out scans; give holdout 0")
    loss = body.loss if "loss" in body.model_fields_set else "auto"
    return solve_sweep(read_sweep(rec.directory), loss=loss, trust=TrustLimits())
