"""Campaigns: list, inspect, import an existing directory, simulate one.

Routes that read or write campaign directories are plain ``def`` functions: FastAPI runs them
in its threadpool, so file I/O never blocks the event loop. Cheap store lookups are ``async``:
the threadpool hop costs more than they do when many clients poll.
"""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field

from cellcal.dataset import Campaign, read_campaign
from cellcal.errors import CalibrationError
from cellcal.fixture import SHORT_SPELLINGS, FixtureKind
from cellcal.geometry import T_to_xyz_quat

from ..errors import BadRequest
from ..filecache import StatCache
from ..security import Principal, Role, require
from ..settings import Settings
from ..store import CampaignRecord, Store, new_id
from ..sweep_campaigns import is_sweep_campaign
from .deps import get_settings, get_store

router = APIRouter(tags=["campaigns"])

STATUS_COMPLETE = "complete"
MAX_SIM_POSES = 500


class _Request(BaseModel):
    # strict: a PLC sending "30" for 30 has a bug worth hearing about; unknown keys are typos.
    model_config = ConfigDict(extra="forbid", strict=True)


class ImportRequest(_Request):
    path: str = Field(min_length=1, description="campaign directory (cellcal.campaign/1) on the service's machine")


class SimulateRequest(_Request):
    poses: int = Field(30, ge=3, le=MAX_SIM_POSES, description="robot poses, each scan seeing all three faces")
    noise_mm: float = Field(2.0, ge=0, le=50, description="range noise along the ray, mm (lambda of U[-l, l], or sigma)")
    noise: Literal["uniform", "gauss"] = "uniform"
    seed: int = Field(1, ge=0, le=2**63 - 1, description="random seed (poses and noise)")
    fixture: Literal[SHORT_SPELLINGS] = FixtureKind.INNER.short
    plane_error_deg: list[float] = Field(
        [0.0, 0.0, 0.0], min_length=3, max_length=3,
        description="dihedral angles minus 90 deg: (floor, x-z), (floor, y-z), (x-z, y-z)",
    )
    clutter: bool = False


class SampleSummary(BaseModel):
    index: int
    xyz_mm: list[float] = Field(description="T_base_tool translation, base frame, mm")
    quat_wxyz: list[float] = Field(description="T_base_tool rotation")
    beams: int
    returns: int
    robot_stamp_s: float | None
    scan_stamp_s: float | None
    corner: bool = Field(True, description="false for a partial sample: no corner in its scan, but face points "
                                           "the solve uses (extra.reason says why)")


class CampaignSummary(BaseModel):
    id: str
    directory: str
    created_s: float
    status: str
    sample_count: int
    fixture: dict
    simulated: bool
    url: str


class CampaignDetail(CampaignSummary):
    meta: dict = Field(description="campaign.json as stored (a sweep campaign: its record's meta)")
    has_truth: bool
    truncated_tail: bool
    samples: list[SampleSummary] = Field(description="stop-and-scan samples (none for a sweep campaign: see sweep)")
    sweep: str | None = Field(None, description="a sweep campaign's sweep (its scans, poses, events and cloud)")


def campaign_url(campaign_id: str) -> str:
    return f"/v1/campaigns/{campaign_id}"


def _summary(rec: CampaignRecord) -> CampaignSummary:
    return CampaignSummary(
        id=rec.id, directory=rec.directory, created_s=rec.created_s, status=rec.status, sample_count=rec.sample_count,
        fixture=rec.meta.get("fixture", {}), simulated=bool(rec.meta.get("simulated", False)), url=campaign_url(rec.id),
    )


def _samples(campaign: Campaign) -> list[SampleSummary]:
    out = []
    for s in campaign.samples:
        xyz, q = T_to_xyz_quat(s.T_base_tool)
        out.append(SampleSummary(
            index=s.index, xyz_mm=xyz.tolist(), quat_wxyz=q.tolist(), beams=int(s.scan.ranges_mm.size),
            returns=int(np.count_nonzero(s.scan.ranges_mm > 0)), robot_stamp_s=s.robot_stamp_s, scan_stamp_s=s.scan_stamp_s,
            corner=s.extra.get("corner", True) is not False,
        ))
    return out


def _register(store: Store, campaign: Campaign, directory: Path, campaign_id: str | None = None) -> CampaignRecord:
    # The whole of campaign.json is kept: it is small, and listings need its fixture and flags.
    return store.add_campaign(directory, STATUS_COMPLETE, len(campaign), dict(campaign.meta), campaign_id)


@router.get("/campaigns", response_model=list[CampaignSummary], summary="every campaign, newest first")
async def list_campaigns(store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    return [_summary(r) for r in store.campaigns()]


#: campaign files parsed for reads, valid while the files are unchanged
CACHE = StatCache()


def _detail_files(directory: str) -> tuple[Path, ...]:
    d = Path(directory)
    return (d / "samples.jsonl", d / "campaign.json", d / "truth.json")


def _detail_parts(directory: str) -> dict:
    d = Path(directory)

    def compute():
        campaign = read_campaign(d)
        return {"meta": campaign.meta, "has_truth": campaign.truth_T_tool_lidar is not None,
                "truncated_tail": campaign.truncated_tail, "samples": _samples(campaign)}

    return CACHE.get("detail:" + directory, _detail_files(directory), compute)


@router.get("/campaigns/{campaign_id}", response_model=CampaignDetail, summary="one campaign: status, fixture, samples")
async def get_campaign(campaign_id: str, store: Store = Depends(get_store), _: Principal = Depends(require(Role.read))):
    rec = store.campaign(campaign_id)
    if is_sweep_campaign(rec.meta):
        return CampaignDetail(**_summary(rec).model_dump(), meta=rec.meta,
                              has_truth=(Path(rec.directory) / "truth.json").is_file(), truncated_tail=False,
                              samples=[], sweep=f"/v1/sweeps/{rec.id}")
    parts = CACHE.peek("detail:" + rec.directory, _detail_files(rec.directory))
    if parts is None:  # parsing the samples takes long enough to matter: off the event loop
        parts = await asyncio.to_thread(_detail_parts, rec.directory)
    return CampaignDetail(**_summary(rec).model_dump(), **parts)


@router.post("/campaigns/import", response_model=CampaignSummary, status_code=201,
             summary="register an existing campaign directory (read and checked first)")
def import_campaign(body: ImportRequest, store: Store = Depends(get_store),
                    _: Principal = Depends(require(Role.operate))):
    directory = Path(body.path).expanduser()
    try:
        campaign = read_campaign(directory)
    except CalibrationError:
        raise
    except (ValueError, OSError) as e:
        # The path itself is unusable (a NUL byte, no permission): still the client's input.
        raise BadRequest(f"path {body.path!r}: {e}") from None
    return _summary(_register(store, campaign, directory))


@router.post("/campaigns/simulate", response_model=CampaignSummary, status_code=201,
             summary="simulate a campaign on the paper's cell into the store's campaigns directory")
def simulate_campaign(body: SimulateRequest | None = None, store: Store = Depends(get_store), settings: Settings = Depends(get_settings),
                      _: Principal = Depends(require(Role.operate))):
    from cellcal.sim import paper_cell
    from cellcal.sim import simulate_campaign as simulate
    from cellcal.simdata import write_sim_campaign

    body = body or SimulateRequest()
    campaign_id = new_id("cmp")
    directory = settings.service.campaigns_path / campaign_id
    cell = paper_cell(kind=body.fixture, plane_error_deg=tuple(body.plane_error_deg), clutter=body.clutter)
    sim = simulate(cell, body.poses, np.random.default_rng(body.seed), noise_mm=body.noise_mm, noise=body.noise)
    try:
        write_sim_campaign(directory, sim, seed=body.seed, noise_mm=body.noise_mm, noise=body.noise)
        return _summary(_register(store, read_campaign(directory), directory, campaign_id))
    except BaseException:
        # A half-written directory nobody knows about would only confuse a later import.
        shutil.rmtree(directory, ignore_errors=True)
        raise
