"""Calibrations: solve a stored campaign, history, the active calibration, activation, export.

Routes are plain ``def`` functions: FastAPI runs them in its threadpool, so a solve (a fraction
of a second to seconds) never blocks the event loop and health checks keep answering.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends, Query
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from cellcal.calibrate import DEFAULT_ITERATIONS, TrustLimits, solve
from cellcal.dataset import read_campaign
from cellcal.errors import CalibrationError, UntrustedResultError
from cellcal.geometry import (
    T_to_xyz_quat,
    euler_sum_error_deg,
    rotation_error_deg,
    translation_error_mm,
)

from .. import export
from ..errors import BadRequest, Conflict, NotFound, UntrustedResult
from ..security import Principal, Role, require
from ..settings import Settings
from ..store import ActivationRecord, CalibrationRecord, Store
from ..sweep_campaigns import SWEEP_METHOD, is_sweep_campaign, solve_sweep_campaign
from .campaigns import campaign_url
from .deps import get_settings, get_store

router = APIRouter(tags=["calibrations"])


class CalibrateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    method: Literal["joint", "paper", "carlson", "handeye"] = "joint"
    iterations: int | None = Field(None, ge=0, le=1000,
                                   description="refinement iteration limit (default per method: joint and paper 10, carlson 200)")
    holdout: int = Field(0, ge=0, le=10_000, description="scans kept out of the solve to validate it")
    loss: Literal["linear", "huber"] = "linear"
    handeye: Literal["shah", "tsai", "park", "daniilidis"] = "shah"


class Pose(BaseModel):
    matrix: list[list[float]] = Field(description="(4, 4) T_tool_lidar, mm: p_tool = T @ p_lidar")
    xyz_mm: list[float]
    quat_wxyz: list[float]


class Drift(BaseModel):
    against_id: str = Field(description="the calibration compared with")
    rot_deg: float = Field(description="geodesic angle between the two rotations, deg")
    trans_mm: float = Field(description="distance between the two translations, mm")


class CalibrationSummary(BaseModel):
    id: str
    url: str
    campaign_id: str
    campaign_url: str
    created_s: float
    method: str
    params: dict
    trusted: bool
    untrusted_reason: str | None
    active: bool
    T_tool_lidar: Pose
    drift: Drift | None = Field(description="against the calibration active when this one was computed")
    drift_vs_active: Drift | None = Field(description="against the calibration active now (None if none, or this one)")


class CalibrationOut(CalibrationSummary):
    result: dict = Field(description="the full result: uncertainty, validation, rejected scans, ... "
                                     "(as `cellcal solve --json`), and error_vs_truth for simulated campaigns")


class ActivationOut(BaseModel):
    seq: int
    cell: str
    calibration_id: str
    previous_id: str | None
    activated_s: float
    activated_by: str
    drift_from_previous: Drift | None = None


def calibration_url(calibration_id: str) -> str:
    return f"/v1/calibrations/{calibration_id}"


def _finite_json(obj):
    """Non-finite numbers become None (JSON has no inf / NaN), numpy scalars plain Python."""
    if isinstance(obj, dict):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def drift(T_tool_lidar: np.ndarray, other: CalibrationRecord | None) -> dict | None:
    """Drift of a (4, 4) T_tool_lidar (mm) from another calibration, or None without one."""
    if other is None:
        return None
    return {
        "against_id": other.id,
        "rot_deg": rotation_error_deg(T_tool_lidar, other.T_tool_lidar),
        "trans_mm": translation_error_mm(T_tool_lidar, other.T_tool_lidar),
    }


_DRIFTS: dict[tuple[str, str], dict] = {}


def _drift_between(rec: CalibrationRecord, other: CalibrationRecord | None) -> dict | None:
    """drift() of two stored calibrations (immutable once stored), computed once per pair:
    listings ask for it on every read."""
    if other is None:
        return None
    key = (rec.id, other.id)
    d = _DRIFTS.get(key)
    if d is None:
        if len(_DRIFTS) > 4096:
            _DRIFTS.clear()
        d = _DRIFTS[key] = drift(rec.T_tool_lidar, other)
    return dict(d)


_POSES: dict[str, Pose] = {}


def _pose(T: np.ndarray, calibration_id: str | None = None) -> Pose:
    """The pose of a (4, 4) T in the API's three forms; a stored calibration's is computed once."""
    if calibration_id is not None and calibration_id in _POSES:
        return _POSES[calibration_id]
    xyz, q = T_to_xyz_quat(T)
    pose = Pose(matrix=T.tolist(), xyz_mm=xyz.tolist(), quat_wxyz=q.tolist())
    if calibration_id is not None:
        if len(_POSES) > 4096:
            _POSES.clear()
        _POSES[calibration_id] = pose
    return pose


def _fields(rec: CalibrationRecord, active: CalibrationRecord | None) -> dict:
    is_active = active is not None and active.id == rec.id
    return dict(
        id=rec.id, url=calibration_url(rec.id), campaign_id=rec.campaign_id, campaign_url=campaign_url(rec.campaign_id),
        created_s=rec.created_s, method=rec.method, params=rec.params, trusted=rec.trusted,
        untrusted_reason=rec.untrusted_reason, active=is_active, T_tool_lidar=_pose(rec.T_tool_lidar, rec.id), drift=rec.drift,
        drift_vs_active=None if is_active else _drift_between(rec, active),
    )


def _full(rec: CalibrationRecord, active: CalibrationRecord | None) -> CalibrationOut:
    return CalibrationOut(**_fields(rec, active), result=rec.result)


def _truth_errors(T_est: np.ndarray, T_true: np.ndarray) -> dict:
    return {
        "rot_deg": rotation_error_deg(T_est, T_true),
        "euler_sum_deg": euler_sum_error_deg(T_est, T_true),
        "trans_mm": translation_error_mm(T_est, T_true),
    }


def _solve(run):
    """(result, trusted, reason) of ``run()`` (a solve). An untrusted result is returned, not
    raised: it is stored."""
    try:
        return run(), True, None
    except UntrustedResultError as e:
        if e.result is None:
            raise
        return e.result, False, str(e)
    except CalibrationError:
        raise
    except ValueError as e:
        # The core's argument checks (e.g. a holdout leaving too few scans): the request's fault.
        raise BadRequest(str(e)) from None


@router.post("/campaigns/{campaign_id}/calibrate", response_model=CalibrationOut, status_code=201,
             tags=["calibrations"], summary="solve a stored campaign; store and return the result",
             responses={422: {"description": "the campaign cannot be calibrated, or the result is untrusted "
                                             "(then stored: calibration_id and url in the body)"}})
def calibrate(campaign_id: str, body: CalibrateRequest | None = None, store: Store = Depends(get_store),
              settings: Settings = Depends(get_settings), _: Principal = Depends(require(Role.operate))):
    cal, active = calibrate_campaign(store, settings, campaign_id, body)
    if not cal.trusted:
        raise UntrustedResult(cal.untrusted_reason, calibration_id=cal.id, url=calibration_url(cal.id))
    return _full(cal, active)


def calibrate_campaign(store: Store, settings: Settings, campaign_id: str, body: CalibrateRequest | None = None):
    """Solve a stored campaign and store the result (trusted or not): (calibration record, the
    active calibration it was compared with, or None). A sweep campaign is solved on the move
    (api/sweep_campaigns.py; stored with method "sweep"). Used by the REST route and the PLC."""
    body = body or CalibrateRequest()
    if body.iterations is None:  # stored with the limit the method really ran with
        body = body.model_copy(update={"iterations": DEFAULT_ITERATIONS[body.method]})
    rec = store.campaign(campaign_id)
    method = body.method
    if is_sweep_campaign(rec.meta):  # calibration on the move (api/sweep_campaigns.py)
        result, trusted, reason = _solve(lambda: solve_sweep_campaign(rec, body))
        doc, method = _finite_json(result.to_json()), SWEEP_METHOD
    else:
        campaign = read_campaign(rec.directory)
        result, trusted, reason = _solve(lambda: solve(
            campaign, method=body.method, iterations=body.iterations, loss=body.loss, trust=TrustLimits(),
            handeye_method=body.handeye, holdout=body.holdout))
        doc = _finite_json(result.to_json())
        if campaign.truth_T_tool_lidar is not None:
            doc["error_vs_truth"] = _truth_errors(result.T_tool_lidar, campaign.truth_T_tool_lidar)
    active = store.active(settings.service.cell)
    cal = store.add_calibration(
        campaign_id, method, body.model_dump(), result.T_tool_lidar, doc, trusted=trusted,
        untrusted_reason=reason, drift=drift(result.T_tool_lidar, active),
    )
    return cal, active


@router.get("/calibrations", response_model=list[CalibrationSummary], summary="calibration history, newest first")
async def list_calibrations(campaign_id: str | None = Query(None, description="only this campaign's"),
                      store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
                      _: Principal = Depends(require(Role.read))):
    if campaign_id is not None:
        store.campaign(campaign_id)  # an unknown campaign is a 404, not an empty history
    active = store.active(settings.service.cell)
    return [CalibrationSummary(**_fields(r, active)) for r in store.calibrations(campaign_id)]


def _active_or_404(store: Store, cell: str) -> CalibrationRecord:
    active = store.active(cell)
    if active is None:
        raise NotFound(f"no calibration is active for cell {cell!r}; activate one with POST /v1/calibrations/{{id}}/activate")
    return active


@router.get("/calibrations/active", response_model=CalibrationOut, summary="the cell's active calibration")
async def get_active(store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
               _: Principal = Depends(require(Role.read))):
    active = _active_or_404(store, settings.service.cell)
    return _full(active, active)


def _activation(a: ActivationRecord, store: Store) -> ActivationOut:
    d = None
    if a.previous_id is not None:
        d = drift(store.calibration(a.calibration_id).T_tool_lidar, store.calibration(a.previous_id))
    return ActivationOut(seq=a.seq, cell=a.cell, calibration_id=a.calibration_id, previous_id=a.previous_id,
                         activated_s=a.activated_s, activated_by=a.activated_by, drift_from_previous=d)


@router.get("/calibrations/active/history", response_model=list[ActivationOut], summary="activations, newest first")
async def activation_history(store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
                       _: Principal = Depends(require(Role.read))):
    return [_activation(a, store) for a in store.activations(settings.service.cell)]


@router.get("/calibrations/{calibration_id}", response_model=CalibrationOut, summary="one calibration with its result")
async def get_calibration(calibration_id: str, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
                    _: Principal = Depends(require(Role.read))):
    return _full(store.calibration(calibration_id), store.active(settings.service.cell))


@router.post("/calibrations/{calibration_id}/activate", response_model=ActivationOut,
             summary="make a trusted calibration the cell's active one (admin)")
def activate(calibration_id: str, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
             who: Principal = Depends(require(Role.admin))):
    rec = store.calibration(calibration_id)
    if not rec.trusted:
        raise Conflict(f"calibration {calibration_id} failed the trust check and cannot be activated: {rec.untrusted_reason}")
    return _activation(store.activate(settings.service.cell, calibration_id, who.name), store)


@router.get("/calibrations/{calibration_id}/export", summary="the calibration as JSON, YAML or a URDF joint snippet",
            responses={200: {"content": {"application/json": {}, "application/yaml": {}, "application/xml": {}}}})
def export_calibration(
    calibration_id: str,
    format: Literal["json", "yaml", "urdf"] = Query("json"),
    parent_link: str = Query("tool0", pattern=export.LINK_NAME_PATTERN, max_length=128, description="URDF parent link"),
    child_link: str = Query("lidar", pattern=export.LINK_NAME_PATTERN, max_length=128, description="URDF child link"),
    store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
    _: Principal = Depends(require(Role.read)),
):
    rec = store.calibration(calibration_id)
    cell = settings.service.cell
    if format == "json":
        return JSONResponse(export.to_json(rec, cell))
    text = export.to_yaml(rec, cell) if format == "yaml" else export.to_urdf(rec, parent_link, child_link)
    filename = f"{rec.id}.{'yaml' if format == 'yaml' else 'urdf'}"
    return Response(text, media_type=export.MEDIA_TYPES[format],
                    headers={"Content-Disposition": f'inline; filename="{filename}"'})
