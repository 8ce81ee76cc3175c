"""A sweep through the real service, drivers and fakes as separate processes: the robot fake moves
the arm straight (ABB: MoveL through RWS while EGM streams the poses; UR: moveL while RTDE streams
them), the scanner fake streams CoLa-B scans of the cell as the arm moves, and the service records
both into a sweep whose cloud (built with a calibration of the same cell) lies on the corner's
plates. Parametrised over both robot kinds (conftest.sim_cell)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from api.cloudio import read_cloud
from api.simcell import reference_pose
from api.sse import read_events
from cellcal.geometry import T_to_xyz_quat
from cellcal.sim import PAPER_T_BASE_CORNER
from cellcal.sweep import read_sweep

from conftest import check, poll

SPEED = 100.0  # mm/s
HALF_MM = 75.0  # the sweep runs along base x, the reference pose -75 mm to +75 mm
# The simulated campaign the service calibrates well (tests/api/test_service.py's ACCURATE).
ACCURATE = {"poses": 20, "noise_mm": 2.0, "seed": 1}


def _pose(dx_mm: float) -> dict:
    T = reference_pose().copy()
    T[0, 3] += dx_mm
    xyz, q = T_to_xyz_quat(T)
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


def _activate_a_calibration(c) -> str:
    cmp = check(c.post("/v1/campaigns/simulate", json=ACCURATE), 201)["id"]
    cal = check(c.post(f"/v1/campaigns/{cmp}/calibrate", json={}), 201)["id"]
    check(c.post(f"/v1/calibrations/{cal}/activate"))
    return cal


def test_a_two_pass_sweep_over_the_real_protocols_records_a_cloud_on_the_plates(sim_cell, service_factory, tmp_path):
    svc = service_factory(sim_cell).start()
    with svc.client() as c:
        assert check(c.post("/v1/devices/robot/arm"))["armed"]
        body = {"from": _pose(-HALF_MM), "to": _pose(HALF_MM), "speed_mm_s": SPEED, "passes": 2}
        sweep_id = check(c.post("/v1/sweeps", json=body), 201)["id"]
        with c.stream("GET", f"/v1/sweeps/{sweep_id}/events") as r:
            assert r.status_code == 200
            kinds = [e["type"] for e in read_events(r)]
        s = poll(lambda: (x := check(c.get(f"/v1/sweeps/{sweep_id}")))["state"] != "running" and x, 240.0,
                 f"sweep {sweep_id} ends")
        assert s["state"] == "done" and s["passes_done"] == 2, s
        assert kinds[-1] == "sweep_state" and kinds.count("sweep_pass_done") == 2

        sweep = read_sweep(s["directory"])
        n_scans, n_poses = len(sweep.scans), sweep.pose_stamps_s.size
        assert n_scans == s["scans"] and n_poses == s["poses"]
        duration = sweep.pose_stamps_s[-1] - sweep.pose_stamps_s[0]
        # 2 x 150 mm at 100 mm/s: 3 s of motion; the fake scanner streams at 600 Hz, the pose
        # streams at 250 Hz (EGM) or 500 Hz (RTDE): at least half of that arrives on a busy host
        assert duration > 2.5 and n_scans > 0.5 * 600 * 3.0 and n_poses > 0.5 * 250 * 3.0, (duration, n_scans, n_poses)
        assert np.all(np.diff(sweep.scan_stamps_s()) > 0)
        dx = sweep.T_base_tool[:, 0, 3] - reference_pose()[0, 3]
        assert abs(dx.min() + HALF_MM) < 1.0 and abs(dx.max() - HALF_MM) < 1.0  # mm: both ends reached
        assert sweep.scans[10].beam_dt_s > 0  # from the device clock's scan period

        r = c.get(f"/v1/sweeps/{sweep_id}/cloud", params={"time_offset_ms": "0"})
        assert r.status_code == 409  # no active calibration yet
        _activate_a_calibration(c)
        r = c.get(f"/v1/sweeps/{sweep_id}/cloud", params={"format": "ply", "time_offset_ms": "0"})
        assert r.status_code == 200, r.text
    path = Path(tmp_path) / "sweep.ply"
    path.write_bytes(r.content)
    cloud = read_cloud(path)
    P = (np.linalg.inv(PAPER_T_BASE_CORNER) @ np.c_[cloud.points_mm, np.ones(len(cloud))].T).T[:, :3]
    off = np.min(np.abs(P), axis=1)
    # 2 mm (lambda) range noise, the calibration's error and the fakes' clock offset at 100 mm/s.
    # Measured at load 12-15: median 0.75 mm (ABB and UR), p90 1.3 mm; 0.74-0.93 million points.
    assert len(cloud) > 100_000 and np.median(off) < 2.0, (len(cloud), np.median(off))  # mm
