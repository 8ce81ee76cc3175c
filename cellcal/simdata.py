"""Writing a simulated campaign as a cellcal.campaign/1 directory (with its truth.json)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Campaign, CampaignWriter, Sample
from .scanner_model import LMS4121R, BeamModel
from .sim import SimCampaign

__all__ = ["write_sim_campaign", "scanner_meta", "sim_meta", "sim_to_campaign"]


def scanner_meta(beam: BeamModel) -> dict:
    """The "scanner" object of a simulated dataset's metadata: model name and fan."""
    return {
        "model": "simulated LMS4121R-13000" if beam.n_beams == LMS4121R.n_beams else "simulated 2D lidar",
        "n_beams": beam.n_beams,
        "start_angle_deg": float(np.degrees(beam.start_angle_rad)),
        "step_deg": float(np.degrees(beam.step_rad)),
    }


def sim_meta(sim: SimCampaign, **extra) -> dict:
    """campaign.json contents describing a simulated campaign."""
    cell = sim.cell
    return {
        "fixture": {
            "kind": cell.fixture.kind.value,
            "plate_mm": cell.fixture.plate_mm,
            "plane_error_deg": list(cell.fixture.plane_error_deg),
        },
        "scanner": scanner_meta(cell.beam),
        "robot": {"model": "simulated"},
        "simulated": True,
        **extra,
    }


def _samples(sim: SimCampaign) -> list[Sample]:
    return [
        Sample(index=k, T_base_tool=T, scan=scan, robot_stamp_s=float(k), scan_stamp_s=float(k))
        for k, (T, scan) in enumerate(zip(sim.T_base_tool, sim.scans))
    ]


def sim_to_campaign(sim: SimCampaign, **meta_extra) -> Campaign:
    """The same campaign as write_sim_campaign would write, held in memory (path None)."""
    meta = {"format": "cellcal.campaign/1", **sim_meta(sim, **meta_extra)}
    return Campaign(path=None, meta=meta, samples=tuple(_samples(sim)), truth_T_tool_lidar=sim.cell.T_tool_lidar.copy())


def write_sim_campaign(directory: str | Path, sim: SimCampaign, *, exist_ok: bool = False, **meta_extra) -> Path:
    """Write every sample of ``sim`` and its truth to ``directory``; returns the path."""
    directory = Path(directory)
    with CampaignWriter.create(directory, sim_meta(sim, **meta_extra), exist_ok=exist_ok) as w:
        for sample in _samples(sim):
            w.append(sample)
        w.write_truth(sim.cell.T_tool_lidar)
    return directory
