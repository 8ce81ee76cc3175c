"""`cellcal demo --sweep`: after the demo's campaign and calibration, the paper's application on
the simulated cell, over the service's sweep endpoints (api/routes/sweeps.py).

1. activate the demo's calibration (a sweep's cloud is built with the active one);
2. ``POST /v1/sweeps``: two passes at 80 mm/s along the 300 mm line under the cell's nozzle
   (api.simcell.cell_nozzle), the scanner looking straight up at its bottom face 2.5 m away;
   follow ``GET /v1/sweeps/{id}`` until it ends;
3. ``POST /v1/sweeps/{id}/locate`` with ``time_offset_ms`` "auto": the scanner clock's offset
   estimated from the two passes, then the centre of the nozzle's bottom face in the base frame;
4. ``GET /v1/sweeps/{id}/picture.png`` saved into the output directory;
5. the offset and the centre against the cell's truth: the nozzle scene's centre, and the true
   difference of the two clocks (the scanner's hidden TRUE_CLOCK_OFFSET_S plus the pose stamps'
   least delivery delay, which no host can see, less the scan stamps' mapping lag: measured
   from the fakes' logs by drivers.sim.truth.true_time_offset_s).
"""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np

from cellcal.geometry import T_to_xyz_quat
from cellcal.sweep import read_sweep
from drivers.sim.truth import TruthError, true_time_offset_s

from .demo import LONG_WORK_TIMEOUT, DemoError, check_response
from .simcell import TRUE_CLOCK_OFFSET_S, cell_nozzle

__all__ = ["SWEEP_SPEED_MM_S", "SWEEP_PASSES", "run_sweep", "sweep_summary"]

SWEEP_SPEED_MM_S = 80.0  # the paper's (section 5.2)
SWEEP_PASSES = 2  # forward and back: two directions of motion, so the offset can be told
# s: a bound on the sweep's wall time (about 10 s of robot time; a loaded host is slower, never faster)
SWEEP_TIMEOUT_S = 600.0


def _pose(T: np.ndarray) -> dict:
    xyz, q = T_to_xyz_quat(T)
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


def run_sweep(c: httpx.Client, calibration_id: str, out_dir: Path, say, progress, *, truth_logs) -> dict:
    """Steps 1-5 of the module docstring on the service ``c`` talks to (DemoError naming the
    step that failed); truth_logs: the fakes' (send log, motion log) paths. Returns the sweep's
    part of the demo's result (see sweep_summary)."""
    check = check_response
    scene, waypoints = cell_nozzle()
    check(c.post(f"/v1/calibrations/{calibration_id}/activate"), "activate the calibration")
    say(f"sweep: {SWEEP_PASSES} passes at {SWEEP_SPEED_MM_S:g} mm/s under the nozzle "
        f"({scene.diameter_mm:g} mm, about {scene.center_mm[2] - (waypoints[0] @ scene.T_tool_lidar)[2, 3]:.0f} mm "
        "above the scanner) ...")
    body = {"from": _pose(waypoints[0]), "to": _pose(waypoints[1]), "speed_mm_s": SWEEP_SPEED_MM_S,
            "passes": SWEEP_PASSES, "target": scene.target()}
    sweep = check(c.post("/v1/sweeps", json=body), "start the sweep")
    sid = sweep["id"]
    deadline = time.monotonic() + SWEEP_TIMEOUT_S
    shown = None
    while sweep["state"] == "running":
        if time.monotonic() > deadline:
            raise DemoError(f"sweep {sid} still running after {SWEEP_TIMEOUT_S:g} s")
        line = f"  sweep {sid}: {sweep['passes_done']}/{sweep['passes']} passes done, {sweep['scans']} scans"
        if line != shown:
            progress("\r" + line)
            shown = line
        time.sleep(0.25)
        sweep = check(c.get(f"/v1/sweeps/{sid}"), "sweep status")
    progress("\n" if shown else "")
    if sweep["state"] != "done":
        raise DemoError(f"sweep {sid} ended {sweep['state']}: {sweep['reason']}")
    say(f"sweep {sid}: {sweep['scans']} scans, {sweep['poses']} poses; locating the nozzle "
        "(time offset: auto) ...")
    found = check(c.post(f"/v1/sweeps/{sid}/locate", json={"time_offset_ms": "auto"}, timeout=LONG_WORK_TIMEOUT),
                  "locate the nozzle")
    r = c.get(f"/v1/sweeps/{sid}/picture.png", params={"time_offset_ms": repr(found["time_offset_ms"])},
              timeout=LONG_WORK_TIMEOUT)
    if r.status_code >= 400:
        check(r, "the sweep's picture")
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / f"sweep-{sid}.png"
    png.write_bytes(r.content)
    center = np.asarray(found["center_mm"], dtype=float)
    axis = np.asarray(found["axis"], dtype=float)
    try:
        true_ms = 1e3 * true_time_offset_s(read_sweep(sweep["directory"]), *truth_logs, TRUE_CLOCK_OFFSET_S)
    except TruthError as e:
        raise DemoError(f"sweep {sid}: {e}") from e
    return {
        "sweep_id": sid,
        "time_offset_ms": found["time_offset_ms"],
        "time_offset_sd_ms": found["time_offset_sd_ms"],
        "time_offset_source": found["time_offset_source"],
        "time_offset_error_ms": found["time_offset_ms"] - true_ms,
        "nozzle_center_mm": center.tolist(),
        "nozzle_center_sd_mm": found["center_sd_mm"],
        "nozzle_center_error_mm": float(np.linalg.norm(center - scene.center_mm)),
        "nozzle_axis_error_deg": float(np.degrees(np.arccos(np.clip(axis @ scene.axis, -1.0, 1.0)))),
        "truth": {"time_offset_ms": true_ms, "nozzle_center_mm": scene.center_mm.tolist()},
        "sweep": {k: sweep[k] for k in ("scans", "poses", "scans_dropped", "poses_dropped", "passes", "speed_mm_s")},
        "nozzle": {k: found[k] for k in ("radius_mm", "bottom_points", "side_points", "rms_mm", "points")},
        "picture_png": str(png.resolve()),
    }


def sweep_summary(s: dict) -> str:
    """The human-readable lines of the sweep's part of the demo."""
    sd = s["time_offset_sd_ms"]
    c, csd = s["nozzle_center_mm"], s["nozzle_center_sd_mm"]
    return "\n".join([
        f"sweep {s['sweep_id']}: {s['sweep']['scans']} scans, {s['sweep']['poses']} poses, "
        f"{s['sweep']['passes']} passes at {s['sweep']['speed_mm_s']:g} mm/s",
        f"time offset {s['time_offset_ms']:.3f} ms" + ("" if sd is None else f" (sd {sd:.3f} ms)")
        + f", {s['time_offset_source']}; error vs the hidden {s['truth']['time_offset_ms']:g} ms: "
        f"{s['time_offset_error_ms']:+.3f} ms",
        "nozzle bottom centre (mm): " + " ".join(f"{v:.2f}" for v in c)
        + " (sd " + " ".join(f"{v:.2f}" for v in csd) + f"); error vs the truth {s['nozzle_center_error_mm']:.2f} mm, "
        f"axis {s['nozzle_axis_error_deg']:.2f} deg",
        f"picture: {s['picture_png']}",
    ])
