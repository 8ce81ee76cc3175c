"""Devices, plans and automated campaigns: what makes the robot move.

    GET  /v1/devices                        robot and scanner status (read; a stalled or recovering
                                            scanner is not connected)
    POST /v1/devices/robot/arm              arm the robot where the controller allows it remotely (admin)
    POST /v1/plans                          generate a plan from the configured cell (operate);
                                            {"mode": "sweep"}: a sweep plan (api/sweep_campaigns.py)
    POST /v1/plans/check                    check an uploaded list of targets; stored if it passes (operate)
    GET  /v1/plans, /v1/plans/{id}          stored plans (read)
    POST /v1/campaigns/run                  start a campaign on a stored plan (operate, robot armed);
                                            {"mode": "sweep"} runs a sweep plan on the move
    POST /v1/campaigns/{id}/pause|resume|abort|start   control it (operate); start resumes a
                                            campaign that was interrupted, failed or aborted
    GET  /v1/campaigns/{id}/progress        where it is (read)
    GET  /v1/campaigns/{id}/events          its events as server-sent events (read; Last-Event-ID)

A plan is data: it is previewed (targets, predicted uncertainty, reasons for rejection) and
stored before anything moves; a campaign runs only a stored plan that passed the checks.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, Header, Query, Request
from pydantic import BaseModel, ConfigDict, Field, field_validator

from cellcal.geometry import T_from_xyz_quat

from .. import sse
from ..errors import BadRequest, Conflict
from ..events import StateChanged
from ..planning import SWEEP_MODE, SWEEP_SPEED_MM_S, plan_request, settings_problems, sweep_plan
from ..runner import PLAN_FILE, REJECTED_FILE, CampaignState, RunnerBusy, RunOptions, create_campaign
from ..security import Principal, Role, require
from ..settings import Settings
from ..store import Store
from ..sweep_campaigns import is_sweep_campaign, start_sweep_campaign
from .campaigns import CACHE, CampaignSummary, _summary
from .deps import get_settings, get_store

router = APIRouter(tags=["acquisition"])
__all__ = ["router", "start_run", "progress_of", "NotArmed"]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class Pose(_Request):
    xyz_mm: list[float] = Field(min_length=3, max_length=3, description="flange position, base frame, mm")
    quat_wxyz: list[float] = Field(min_length=4, max_length=4, description="unit quaternion (w, x, y, z)")

    @field_validator("xyz_mm")
    @classmethod
    def _finite(cls, v):
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite numbers (mm)")
        return v

    @field_validator("quat_wxyz")
    @classmethod
    def _unit(cls, v):
        n = math.sqrt(sum(x * x for x in v)) if all(math.isfinite(x) for x in v) else float("nan")
        if not abs(n - 1.0) <= 1e-3:
            raise ValueError(f"must be a unit quaternion (w, x, y, z); its norm is {n:.6g}")
        return v


class PlanGenerate(_Request):
    mode: Literal["stop", "sweep"] = Field("stop", description="stop: stop-and-scan targets; sweep: waypoints of "
                                           "MoveL segments scanned on the move")
    n_poses: int | None = Field(None, ge=3, le=500, description="targets (default [plan].n_poses); mode stop")
    speed_mm_s: float | None = Field(None, gt=0, le=2000, description="TCP speed (default [plan].speed_mm_s; "
                                     f"mode sweep: {SWEEP_SPEED_MM_S:g} mm/s), capped by the robot's speed cap")
    seed: int | None = Field(None, ge=0, le=2**31 - 1)
    segments: int | None = Field(None, ge=1, le=50, description="mode sweep: MoveL segments (default 8)")
    length_mm: float | None = Field(None, gt=0, le=1000, description="mode sweep: each segment's length, mm (default 120)")
    turn_deg: float | None = Field(None, ge=0, le=45, description="mode sweep: each segment's turn, deg (default 10)")


class PlanCheck(_Request):
    targets: list[Pose] = Field(min_length=1, max_length=500, description="flange poses T_base_tool, base frame")
    speed_mm_s: float | None = Field(None, gt=0, le=2000)


class PlanOut(BaseModel):
    id: str | None
    source: str
    accepted: bool
    problems: list[dict]
    plan: dict | None


class RunRequest(_Request):
    plan_id: str = Field(min_length=1)
    mode: Literal["stop", "sweep"] = Field("stop", description="stop: stop-and-scan; sweep: the sweep plan's "
                                           "segments scanned on the move (api/sweep_campaigns.py)")
    scans_per_pose: int | None = Field(None, ge=1, le=100)
    settle_s: float | None = Field(None, ge=0, le=10)


class Progress(BaseModel):
    campaign_id: str
    status: str
    running: bool
    targets: int
    current_target: int | None
    samples: int
    rejected: int
    progress_percent: float
    error: str | None
    last_event_id: int


def _devices(request: Request):
    return request.app.state.devices


def _runner(request: Request):
    return request.app.state.runner


@router.get("/devices", summary="robot and scanner status; ?connect=true tries to connect first. The scanner is "
            "connected only while its link is up and scans arrive (not while recovering or stalled); its detail "
            "has state, scans_received, scans_unstamped (by reason), link_drops, reconnects, quiet_s")
async def devices(request: Request, connect: bool = False, _: Principal = Depends(require(Role.read))):
    st = None if connect else _devices(request).cached_status()
    if st is None:  # asks the controller and the scanner: off the event loop
        st = await asyncio.to_thread(_devices(request).status, connect)
    return {name: s.__dict__ for name, s in st.items()}


@router.post("/devices/robot/arm", summary="arm the robot remotely where its controller allows it (admin): "
             "ABB motors on and the CellCal program started in AUTO, UR power on and brakes released")
def arm_robot(request: Request, who: Principal = Depends(require(Role.admin))):
    st = _devices(request).robot().arm()
    return {"connected": st.connected, "armed": st.armed, "moving": st.moving, "fault": st.fault, "mode": st.mode}


def _plan_out(rec_id, source, plan_json, problems) -> PlanOut:
    return PlanOut(id=rec_id, source=source, accepted=not problems, problems=problems, plan=plan_json)


@router.post("/plans", response_model=PlanOut, status_code=201, summary="generate a pose plan for the configured cell")
def generate(body: PlanGenerate | None = None, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
             _: Principal = Depends(require(Role.operate))):
    from cellcal.plan import generate_plan

    body = body or PlanGenerate()
    problems = settings_problems(settings)
    if problems:
        raise BadRequest("cannot plan: " + "; ".join(problems))
    if body.mode == SWEEP_MODE:
        if body.n_poses is not None:
            raise BadRequest("n_poses: a sweep plan has segments, not poses (give segments)")
        sweep = {k: v for k, v in body.model_dump(include={"segments", "length_mm", "turn_deg"}).items() if v is not None}
        pj = sweep_plan(settings, speed_mm_s=body.speed_mm_s, seed=body.seed, **sweep)
        rec = store.add_plan(pj, "generated", len(pj["targets"]))
        return _plan_out(rec.id, "generated", pj, [])
    extra = [k for k in ("segments", "length_mm", "turn_deg") if getattr(body, k) is not None]
    if extra:
        raise BadRequest(f"{', '.join(extra)}: only a sweep plan (mode \"sweep\") takes these")
    req = plan_request(settings, n_poses=body.n_poses, speed_mm_s=body.speed_mm_s, seed=body.seed)
    plan = generate_plan(req)  # CalibrationError -> 422 with what limited it
    pj = plan.to_json()
    rec = store.add_plan(pj, "generated", len(plan.targets))
    return _plan_out(rec.id, "generated", pj, [])


@router.post("/plans/check", response_model=PlanOut, summary="check uploaded targets; stored (with an id) only if they pass")
def check(body: PlanCheck, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
          _: Principal = Depends(require(Role.operate))):
    from cellcal.plan import check_plan

    problems = settings_problems(settings)
    if problems:
        raise BadRequest("cannot check a plan: " + "; ".join(problems))
    T = np.stack([T_from_xyz_quat(p.xyz_mm, np.asarray(p.quat_wxyz) / np.linalg.norm(p.quat_wxyz)) for p in body.targets])
    req = plan_request(settings, n_poses=len(T), speed_mm_s=body.speed_mm_s)
    found = [p.to_json() for p in check_plan(T, req)]
    pj = {"targets": [{"matrix": t.tolist()} for t in T], "request": req.to_json(), "source": "uploaded"}
    if found:
        return _plan_out(None, "uploaded", pj, found)
    rec = store.add_plan(pj, "uploaded", len(T))
    return _plan_out(rec.id, "uploaded", pj, [])


@router.get("/plans", summary="stored plans, newest first")
async def list_plans(store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    return [{"id": r.id, "created_s": r.created_s, "source": r.source, "n_targets": r.n_targets} for r in store.plans()]


@router.get("/plans/{plan_id}", response_model=PlanOut, summary="one stored plan")
async def get_plan(plan_id: str, store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    rec = store.plan(plan_id)
    return _plan_out(rec.id, rec.source, rec.plan, [])


def _targets(plan_json: dict) -> np.ndarray:
    return np.asarray([t["matrix"] for t in plan_json["targets"]], dtype=float)


@router.post("/campaigns/run", response_model=CampaignSummary, status_code=201,
             summary="start an automated stop-and-scan campaign on a stored plan (the robot must be armed)")
def run(body: RunRequest, request: Request, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
        who: Principal = Depends(require(Role.operate))):
    if body.mode == SWEEP_MODE:
        extra = [k for k in ("scans_per_pose", "settle_s") if getattr(body, k) is not None]
        if extra:
            raise BadRequest(f"{', '.join(extra)}: a sweep campaign scans on the move and takes neither")
        if request.app.state.runner.busy():
            job = request.app.state.runner.job
            raise Conflict(f"campaign {job.campaign_id} is {job.state}; one campaign runs at a time")
        return _summary(store.campaign(start_sweep_campaign(request.app, store.plan(body.plan_id), who.name)))
    cid = start_run(request.app, body.plan_id, who.name, scans_per_pose=body.scans_per_pose, settle_s=body.settle_s)
    return _summary(store.campaign(cid))


def start_run(app, plan_id: str, started_by: str, *, scans_per_pose: int | None = None,
              settle_s: float | None = None) -> str:
    """Create a campaign for the stored plan ``plan_id`` and start it; returns its id. Refuses
    (Conflict) when a campaign or a sweep runs or the robot is not armed; DriverError when a device cannot
    be reached. Used by the REST route and the PLC."""
    store, settings, runner, devices = app.state.store, app.state.settings, app.state.runner, app.state.devices
    rec = store.plan(plan_id)
    if (rec.plan or {}).get("mode") == SWEEP_MODE:
        raise Conflict(f"plan {plan_id} is a sweep plan; run it with mode \"sweep\"")
    if runner.busy():
        raise Conflict(f"campaign {runner.job.campaign_id} is {runner.job.state}; one campaign runs at a time")
    if app.state.sweeps.busy():
        raise Conflict(f"sweep {app.state.sweeps.job.sweep_id} is running; a campaign waits until it ends")
    st = devices.robot().state()
    if not st.armed or st.fault:
        raise NotArmed("the robot is not armed" + (f" ({st.fault})" if st.fault else "") +
                       ": motors on, automatic mode and the program running are needed before a campaign moves it")
    devices.scanner()
    p = settings.plan
    speed = float(rec.plan.get("request", {}).get("speed_mm_s", p.speed_mm_s))
    options = RunOptions(speed_mm_s=min(speed, settings.robot.speed_cap_mm_s),
                         scans_per_pose=scans_per_pose or p.scans_per_pose,
                         settle_s=p.settle_s if settle_s is None else settle_s, reconnect_s=p.reconnect_s)
    meta = {"fixture": {"kind": settings.fixture.kind},
            "robot": {"kind": settings.robot.kind, "address": settings.robot.address, "tool": settings.robot.tool,
                      "work_object": settings.robot.work_object},
            "scanner": {"model": "SICK LMS4121R", "address": settings.scanner.address},
            "started_by": started_by}
    # The plan's CAD mount and fixture pose start the runner's per-sample consistency check.
    req = rec.plan.get("request") or {}
    mount = req.get("T_tool_lidar_nominal") or (None if p.mount is None else p.mount.T())
    fixture = req.get("T_base_corner") or (None if settings.fixture is None else settings.fixture.T())
    cid = create_campaign(store, settings.service.campaigns_path, _targets(rec.plan), options, meta, plan_id=rec.id,
                          T_tool_lidar_nominal=mount, T_base_corner_nominal=fixture)
    runner.start(cid)
    return cid


class NotArmed(Conflict):
    kind = "not_armed"


def _control(request: Request, campaign_id: str, action: str, store: Store, who: Principal):
    runner = _runner(request)
    rec = store.campaign(campaign_id)  # 404 for an unknown id
    if is_sweep_campaign(rec.meta):
        if action != "abort":
            raise Conflict(f"campaign {campaign_id} is a sweep campaign: it cannot {action} (a sweep runs "
                           "without stopping); abort it, or run its plan again")
        try:
            request.app.state.sweeps.abort(campaign_id, f"aborted by {who.name}")
        except RunnerBusy as e:
            raise Conflict(str(e)) from None
        request.app.state.sweeps.wait(30.0)
        return _summary(store.campaign(campaign_id))
    if action == "start":
        runner.start(campaign_id)
    else:
        job = runner.job
        if job is None or job.campaign_id != campaign_id or not runner.busy():
            raise Conflict(f"campaign {campaign_id} is not running; cannot {action} it")
        getattr(runner, action)()
    return _summary(store.campaign(campaign_id))


for _action, _doc in (("pause", "pause after the current pose"), ("resume", "resume a paused campaign"),
                      ("abort", "stop the robot and end the campaign (its samples stay)"),
                      ("start", "resume an interrupted, failed or aborted campaign where it stopped")):
    def _make(action):
        def handler(campaign_id: str, request: Request, store: Store = Depends(get_store),
                    who: Principal = Depends(require(Role.operate))):
            return _control(request, campaign_id, action, store, who)
        handler.__name__ = f"campaign_{action}"
        return handler

    router.add_api_route(f"/campaigns/{{campaign_id}}/{_action}", _make(_action), methods=["POST"],
                         response_model=CampaignSummary, summary=_doc)


def progress_of(request: Request, campaign_id: str, store: Store) -> Progress:
    rec = store.campaign(campaign_id)
    runner = _runner(request)
    if is_sweep_campaign(rec.meta):  # its targets are the segments, its samples the scans
        sweeps, sw = request.app.state.sweeps, store.sweep(campaign_id)
        job = sweeps.job if sweeps.job is not None and sweeps.job.sweep_id == campaign_id and sweeps.busy() else None
        n, done = int(sw.meta.get("request", {}).get("passes", 0)), int(sw.counts.get("passes_done", 0))
        if job is not None:
            done = job.counts.passes_done
        return Progress(campaign_id=campaign_id, status=rec.status, running=job is not None, targets=n,
                        current_target=done if job is not None else None,
                        samples=job.counts.scans if job is not None else rec.sample_count, rejected=0,
                        progress_percent=round(100.0 * done / n, 1) if n else 0.0, error=sw.reason,
                        last_event_id=runner.events.last_id)
    job = runner.job if runner.job is not None and runner.job.campaign_id == campaign_id else None
    d = Path(rec.directory)

    def counts():
        n = len(json.loads((d / PLAN_FILE).read_text())["targets"]) if (d / PLAN_FILE).exists() else 0
        rej = sum(1 for _ in open(d / REJECTED_FILE)) if (d / REJECTED_FILE).exists() else 0
        return n, rej

    n, rejected_on_disk = CACHE.get("progress:" + rec.directory, (d / PLAN_FILE, d / REJECTED_FILE), counts)
    rejected = job.rejected if job else rejected_on_disk
    handled = rec.sample_count + rejected
    return Progress(campaign_id=campaign_id, status=rec.status, running=job is not None and runner.busy(),
                    targets=n, current_target=job.current if job else None, samples=rec.sample_count,
                    rejected=rejected, progress_percent=round(100.0 * handled / n, 1) if n else 0.0,
                    error=job.error if job else None, last_event_id=runner.events.last_id)


@router.get("/campaigns/{campaign_id}/progress", response_model=Progress, summary="where a campaign is")
async def progress(campaign_id: str, request: Request, store: Store = Depends(get_store),
             _: Principal = Depends(require(Role.read))):
    return progress_of(request, campaign_id, store)


@router.get("/campaigns/{campaign_id}/events", summary="the campaign's events as server-sent events (text/event-stream)")
async def events(campaign_id: str, request: Request, last_event_id: int | None = Header(None),
                 after: int = Query(0, ge=0, description="send events after this id (or the Last-Event-ID header)"),
                 follow: bool = Query(True, description="keep the stream open until the campaign ends"),
                 store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    await asyncio.to_thread(store.campaign, campaign_id)  # 404 before the stream starts
    return sse.event_response(
        request, _runner(request).events, campaign_id, last_event_id if last_event_id is not None else after,
        follow=follow, is_last=lambda ev: ev["type"] == StateChanged.kind and ev.get("state") in CampaignState.FINAL,
        has_ended=lambda: store.campaign(campaign_id).status in CampaignState.FINAL)

