"""Sweeps: the robot moves while the scanner streams; the recording, its cloud and the nozzle in it.

    POST /v1/sweeps                         start a sweep (operate; refused before motion, as a campaign)
    GET  /v1/sweeps, /v1/sweeps/{id}        sweeps newest first / one: state, reason, counts (read)
    POST /v1/sweeps/{id}/abort              stop the robot and end the sweep failed, its data kept (operate)
    GET  /v1/sweeps/{id}/events             its events as server-sent events (read; Last-Event-ID)
    GET  /v1/sweeps/{id}/cloud              its point cloud in the base frame, PLY or npz, built
                                            with the active calibration (read)
    POST /v1/sweeps/{id}/locate             the nozzle's bottom centre in that cloud (operate)
    GET  /v1/sweeps/{id}/picture.png        the cloud seen from above and from the side (read)

The recording itself is api/sweeps.py; the cloud cellcal/cloud.py, the clock offset
cellcal/timeoffset.py, the nozzle cellcal/nozzle.py, the picture api/cloudplot.py. Routes that
read sweep directories are plain ``def`` (FastAPI's threadpool): file I/O and a cloud's
computation never block the event loop.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellcal.dataset import read_json_file, write_json_atomic
from cellcal.geometry import T_from_xyz_quat
from cellcal.sweep import POSES_FILE, SCANS_FILE, SWEEP_FILE, TARGET_KINDS, read_sweep

from .. import sse
from ..errors import BadRequest, Conflict
from ..events import SweepFinished
from ..filecache import StatCache
from ..security import Principal, Role, require
from ..settings import Settings
from ..store import Store, SweepRecord
from ..sweeps import SweepOptions, SweepState
from .acquisition import Pose
from .deps import get_settings, get_store

router = APIRouter(tags=["sweeps"])
__all__ = ["router"]

#: the last locate result of a sweep, kept in its directory beside the dataset's files
LOCATED_FILE = "located.json"
#: offsets estimated from a sweep's files with a calibration (seconds of work each): the cloud,
#: locate and picture of one sweep share one estimate while its files are unchanged
ESTIMATES = StatCache(capacity=32)


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, populate_by_name=True)


class SweepTarget(_Request):
    kind: Literal[TARGET_KINDS] = Field(description="what the sweep looks at: the nozzle, a corner fixture, or none")
    diameter_mm: float | None = Field(None, gt=0, le=5000, description="the nozzle's diameter, mm (nozzle only)")

    @model_validator(mode="after")
    def _diameter(self):
        if self.kind == "nozzle" and self.diameter_mm is None:
            raise ValueError("a nozzle target needs diameter_mm")
        if self.kind != "nozzle" and self.diameter_mm is not None:
            raise ValueError(f"diameter_mm belongs to a nozzle, not to a {self.kind!r} target")
        return self

    def to_json(self) -> dict:
        return {"kind": self.kind, **({"diameter_mm": self.diameter_mm} if self.diameter_mm is not None else {})}


class SweepStart(_Request):
    from_: Pose = Field(alias="from", description="start flange pose T_base_tool, base frame (mm); passes start here")
    to: Pose = Field(description="end flange pose T_base_tool, base frame (mm)")
    speed_mm_s: float = Field(80.0, gt=0, le=2000, description="TCP speed of every pass, mm/s (within the speed cap)")
    passes: int = Field(2, ge=1, le=50, description="straight moves: 1 to `to`, 2 back to `from`, ...")
    target: SweepTarget | None = Field(None, description='what is scanned (default {"kind": "none"})')


class SweepOut(BaseModel):
    id: str
    url: str
    directory: str = Field(description="the sweep directory (cellcal.sweep/1) on the service's machine")
    state: Literal["running", "done", "failed"]
    reason: str | None = Field(description="why it failed (None otherwise)")
    scans: int = Field(description="scans written to scans.jsonl")
    poses: int = Field(description="controller poses written to poses.jsonl")
    scans_dropped: dict[str, int] = Field(description="scans left out, by reason (api/sweeps.py)")
    poses_dropped: dict[str, int] = Field(description="poses left out, by reason")
    scans_missed: int = Field(description="scans the device counted that the sweep does not hold")
    passes: int
    passes_done: int
    pose_source: str = Field("stream", description='where the poses come from: "stream" (the controller\'s measured '
                             'poses) or "planned" (an ABB without EGM: the planned MoveLs, each start measured)')
    pass_starts: list[dict] = Field([], description="planned poses: each pass's measured start (start_s, start_sd_s, "
                                    "polls, cruise_polls, reason: why it is no segment, \"\" when it is one)")
    scans_without_pose: dict[str, int] = Field({}, description="planned poses: scans the plan gives no pose, by reason")
    speed_mm_s: float = Field(description="TCP speed, mm/s")
    target: dict = Field(description="sweep.json's target")
    created: float = Field(description="host time it was started, s")
    finished: float | None = Field(description="host time it ended, s (None while running)")


class LocateRequest(_Request):
    diameter_mm: float | None = Field(None, gt=0, le=5000,
                                      description="the nozzle's diameter, mm (default: the sweep's target's)")
    time_offset_ms: float | Literal["auto"] = Field(
        "auto", description="scan clock to pose clock offset, ms, or auto: estimated from the sweep")


class LocateOut(BaseModel):
    sweep_id: str
    center_mm: list[float] = Field(description="centre of the nozzle's bottom face, base frame, mm")
    axis: list[float] = Field(description="unit axis from the bottom face up into the nozzle, base frame")
    center_sd_mm: list[float] = Field(description="sd of center_mm per base axis, mm: the fit's and, on planned poses, "
                                               "start_sd_mm's (not the calibration's)")
    start_sd_mm: list[float] | None = Field(None, description="planned poses: the passes' measured starts' share of "
                                                            "center_sd_mm per base axis, mm (along the motion)")
    axis_sd_deg: float
    radius_mm: float
    bottom_points: int
    side_points: int
    rms_mm: float
    points: int = Field(description="points of the cloud searched")
    time_offset_ms: float
    time_offset_sd_ms: float | None
    time_offset_source: str
    calibration_id: str = Field(description="the active calibration the cloud was built with")
    pose_source: str = Field(description='where the poses came from: "stream" (measured) or "planned" (sweep.json)')


def _url(sweep_id: str) -> str:
    return f"/v1/sweeps/{sweep_id}"


def _out(rec: SweepRecord) -> SweepOut:
    c, req = rec.counts, rec.meta.get("request", {})
    return SweepOut(id=rec.id, url=_url(rec.id), directory=rec.directory, state=rec.state, reason=rec.reason,
                    scans=c.get("scans", 0), poses=c.get("poses", 0), scans_dropped=c.get("scans_dropped", {}),
                    poses_dropped=c.get("poses_dropped", {}), scans_missed=c.get("scans_missed", 0),
                    passes=req.get("passes", 0), passes_done=c.get("passes_done", 0),
                    pose_source=c.get("pose_source", "stream"), pass_starts=c.get("pass_starts", []),
                    scans_without_pose=c.get("scans_without_pose", {}),
                    speed_mm_s=req.get("speed_mm_s", 0.0), target=rec.meta.get("target", {}),
                    created=rec.created_s, finished=rec.finished_s)


def _sweeps(request: Request):
    return request.app.state.sweeps


def _pose(p: Pose):
    return T_from_xyz_quat(p.xyz_mm, [q / math.sqrt(sum(x * x for x in p.quat_wxyz)) for q in p.quat_wxyz])


@router.post("/sweeps", response_model=SweepOut, status_code=201,
             summary="start a sweep: the robot moves straight from `from` to `to` and back `passes` times at "
                     "speed_mm_s while scans and poses are recorded (the robot must be armed; refused before "
                     "motion outside the limits)")
def start_sweep(body: SweepStart, request: Request, store: Store = Depends(get_store),
                who: Principal = Depends(require(Role.operate))):
    target = body.target.to_json() if body.target is not None else {"kind": "none"}
    options = SweepOptions(speed_mm_s=body.speed_mm_s, passes=body.passes)
    sweep_id = _sweeps(request).start(_pose(body.from_), _pose(body.to), options, target, who.name)
    return _out(store.sweep(sweep_id))


@router.get("/sweeps", response_model=list[SweepOut], summary="every sweep, newest first")
async def list_sweeps(store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    return [_out(r) for r in store.sweeps()]


@router.get("/sweeps/{sweep_id}", response_model=SweepOut, summary="one sweep: state, reason, counts")
async def get_sweep(sweep_id: str, store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    return _out(store.sweep(sweep_id))


@router.post("/sweeps/{sweep_id}/abort", response_model=SweepOut,
             summary="stop the robot and end the running sweep as failed (what it recorded stays)")
def abort_sweep(sweep_id: str, request: Request, store: Store = Depends(get_store),
                who: Principal = Depends(require(Role.operate))):
    store.sweep(sweep_id)  # 404 for an unknown id
    runner = _sweeps(request)
    runner.abort(sweep_id, f"aborted by {who.name}")
    runner.wait(30.0)
    return _out(store.sweep(sweep_id))


@router.get("/sweeps/{sweep_id}/events", summary="the sweep's events as server-sent events (text/event-stream)")
async def sweep_events(sweep_id: str, request: Request, last_event_id: int | None = Header(None),
                       after: int = Query(0, ge=0, description="send events after this id (or the Last-Event-ID header)"),
                       follow: bool = Query(True, description="keep the stream open until the sweep ends"),
                       store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    await asyncio.to_thread(store.sweep, sweep_id)  # 404 before the stream starts
    return sse.event_response(
        request, request.app.state.events, sweep_id, last_event_id if last_event_id is not None else after,
        follow=follow, is_last=lambda ev: ev["type"] == SweepFinished.kind,
        has_ended=lambda: store.sweep(sweep_id).state in SweepState.FINAL)


# --- the cloud and what is found in it -------------------------------------------------------


def _active(store: Store, settings: Settings):
    rec = store.active(settings.service.cell)
    if rec is None:
        raise Conflict(f"no calibration is active for cell {settings.service.cell!r}: a sweep's cloud is built "
                       "with the active one; activate one with POST /v1/calibrations/{id}/activate")
    return rec


def _offset_ms(text: str) -> float | Literal["auto"]:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        raise BadRequest(f"time_offset_ms {text!r}: needs a number of ms or auto") from None
    if not math.isfinite(v) or abs(v) > 1000.0:
        raise BadRequest(f"time_offset_ms {text!r}: must be a finite number of ms within +-1000, or auto")
    return v


def _cloud(sweep_id: str, offset_ms: float | Literal["auto"], store: Store, settings: Settings):
    """(the sweep, its cloud with the active calibration, the OffsetEstimate, the calibration)."""
    from cellcal.cloud import build_cloud
    from cellcal.timeoffset import OffsetEstimate, estimate_time_offset

    rec = store.sweep(sweep_id)
    cal = _active(store, settings)
    sweep = read_sweep(rec.directory)
    if not sweep.scans:
        raise Conflict(f"sweep {sweep_id} holds no scans ({rec.state})")
    if offset_ms == "auto":
        files = tuple(Path(rec.directory) / name for name in (SWEEP_FILE, SCANS_FILE, POSES_FILE))
        est = ESTIMATES.get(f"{rec.directory}\n{cal.id}", files, lambda: estimate_time_offset(sweep, cal.T_tool_lidar))
    else:
        est = OffsetEstimate.given(offset_ms / 1000.0)
    cloud = build_cloud(sweep, cal.T_tool_lidar, est.offset_s)
    if cloud.scans_used == 0:
        why = ", ".join(f"{n} {r}" for r, n in cloud.scans_dropped.items())
        raise Conflict(f"sweep {sweep_id}: no scan lies inside its pose stream ({why} dropped)")
    return sweep, cloud, est, cal


def _offset_headers(est, cloud) -> dict:
    j = est.to_json()
    sd = j["time_offset_sd_ms"]
    return {"X-Cellcal-Time-Offset-Ms": repr(j["time_offset_ms"]),
            "X-Cellcal-Time-Offset-Sd-Ms": "" if sd is None else repr(sd),
            "X-Cellcal-Time-Offset-Source": j["time_offset_source"],
            "X-Cellcal-Points": str(len(cloud)), "X-Cellcal-Scans-Used": str(cloud.scans_used),
            "X-Cellcal-Pose-Source": cloud.pose_source}


@router.get("/sweeps/{sweep_id}/cloud", summary="the sweep's points in the robot's base frame (mm), built with the "
            "active calibration: binary PLY (x y z stamp_s scan_index beam_index rssi) or npz; the headers "
            "X-Cellcal-Time-Offset-Ms, X-Cellcal-Time-Offset-Sd-Ms, X-Cellcal-Points and X-Cellcal-Pose-Source "
            "(stream or planned) say what was used",
            response_class=Response, responses={200: {"content": {"application/octet-stream": {}}}})
def sweep_cloud(sweep_id: str, format: Literal["ply", "npz"] = Query("ply", description="file format"),
                time_offset_ms: str = Query("auto", description="scan clock to pose clock offset, ms, or auto"),
                store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
                _: Principal = Depends(require(Role.read))):
    from ..cloudio import write_cloud

    _, cloud, est, _cal = _cloud(sweep_id, _offset_ms(time_offset_ms), store, settings)
    with tempfile.TemporaryDirectory(prefix="cellcal-cloud-") as tmp:
        path = write_cloud(Path(tmp) / f"{sweep_id}.{format}", cloud)
        data = path.read_bytes()
    headers = {**_offset_headers(est, cloud), "Content-Disposition": f'attachment; filename="{sweep_id}.{format}"'}
    return Response(data, media_type="application/octet-stream", headers=headers)


@router.post("/sweeps/{sweep_id}/locate", response_model=LocateOut,
             summary="find the nozzle in the sweep's cloud (active calibration): the centre of its bottom face "
                     "and its axis, base frame, with their sd; 422 when the cloud does not show it")
def locate(sweep_id: str, body: LocateRequest | None = None, store: Store = Depends(get_store),
           settings: Settings = Depends(get_settings), _: Principal = Depends(require(Role.operate))):
    from cellcal.nozzle import TargetNotFound, locate_nozzle

    body = body or LocateRequest()
    rec = store.sweep(sweep_id)
    diameter = body.diameter_mm
    if diameter is None:
        target = rec.meta.get("target", {})
        if target.get("kind") != "nozzle":
            raise BadRequest(f"sweep {sweep_id} looks at a {target.get('kind', 'none')!r} target: give diameter_mm")
        diameter = float(target["diameter_mm"])
    sweep, cloud, est, cal = _cloud(sweep_id, body.time_offset_ms, store, settings)
    try:
        fit = locate_nozzle(cloud.points_mm, diameter)
    except TargetNotFound as e:  # a CalibrationError: 422, with what the cloud was made of
        dropped = sum(cloud.scans_dropped.values())
        why = ", ".join(f"{n} {r}" for r, n in cloud.scans_dropped.items())
        raise TargetNotFound(f"{e} (the cloud holds {cloud.scans_used} scans"
                             + (f"; {dropped} dropped: {why}" if dropped else "") + ")") from None
    j = est.to_json()
    located = fit.to_json()
    start_sd = _start_share_sd_mm(sweep) if cloud.pose_source == "planned" else None
    if start_sd is not None:
        located["center_sd_mm"] = np.hypot(located["center_sd_mm"], start_sd).tolist()
        located["start_sd_mm"] = start_sd.tolist()
    out = LocateOut(sweep_id=sweep_id, **located, points=len(cloud), time_offset_ms=j["time_offset_ms"],
                    time_offset_sd_ms=j["time_offset_sd_ms"], time_offset_source=j["time_offset_source"],
                    calibration_id=cal.id, pose_source=cloud.pose_source)
    write_json_atomic(Path(rec.directory) / LOCATED_FILE, out.model_dump())
    return out


def _start_share_sd_mm(sweep) -> np.ndarray | None:
    """(3,) sd per base axis (mm) that the measured starts of a planned sweep's passes add to a
    centre located from all of them: an error e_k in pass k's start moves its points by
    v_k e_k along its direction u_k, and the centre by their mean over the passes (the auto
    offset takes the errors' common part, which passes in opposite directions cancel anyway), so
    cov = sum_k (v_k sd_k / N)^2 u_k u_k^T. None when a pass states no sd."""
    segments = sweep.planned_motion or ()
    if not segments or any(seg.start_sd_s is None for seg in segments):
        return None
    cov = np.zeros((3, 3))
    for seg in segments:
        d = np.asarray(seg.T_to, dtype=float)[:3, 3] - np.asarray(seg.T_from, dtype=float)[:3, 3]
        u = d / max(float(np.linalg.norm(d)), 1e-12)
        cov += (seg.speed_mm_s * seg.start_sd_s / len(segments)) ** 2 * np.outer(u, u)
    return np.sqrt(np.diag(cov))


@router.get("/sweeps/{sweep_id}/picture.png", summary="the sweep's cloud from above and from the side, coloured by "
            "height, with the last located nozzle centre marked", response_class=Response,
            responses={200: {"content": {"image/png": {}}}})
def picture(sweep_id: str, time_offset_ms: str = Query("auto", description="scan clock to pose clock offset, ms, or auto"),
            store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
            _: Principal = Depends(require(Role.read))):
    rec = store.sweep(sweep_id)
    from ..cloudplot import NOZZLE_WINDOW_DIAMETERS, write_cloud_png

    _, cloud, est, cal = _cloud(sweep_id, _offset_ms(time_offset_ms), store, settings)
    located = Path(rec.directory) / LOCATED_FILE
    center = axis = window = None
    if located.is_file():
        found = read_json_file(located)
        if isinstance(found, dict) and found.get("calibration_id") == cal.id:
            center, axis = found.get("center_mm"), found.get("axis")
            # Framed as cellcal locate frames it: the plate, metres across, would dwarf the nozzle.
            radius = found.get("radius_mm")
            if isinstance(radius, int | float) and radius > 0:
                window = NOZZLE_WINDOW_DIAMETERS * 2.0 * float(radius)
    title = f"sweep {sweep_id}, time offset {est.offset_s * 1e3:.2f} ms ({est.source})"
    with tempfile.TemporaryDirectory(prefix="cellcal-picture-") as tmp:
        path = write_cloud_png(Path(tmp) / f"{sweep_id}.png", cloud.points_mm, center_mm=center, axis=axis,
                               title=title, window_mm=window)
        data = Path(path).read_bytes()
    return Response(data, media_type="image/png", headers=_offset_headers(est, cloud))
