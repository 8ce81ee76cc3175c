"""A sweep campaign through the real service, drivers and fakes as separate processes (ABB: MoveL
through RWS while EGM streams the poses; UR: moveL while RTDE streams them; the scanner fake's
CoLa-B scans stamped with its hidden clock offset, api/simcell.py): a sweep plan over the corner,
run on the move, calibrated by solve_sweep near the fakes' true T_tool_lidar and clock offset."""

from __future__ import annotations

import numpy as np
import pytest

from api.simcell import TRUE_CLOCK_OFFSET_S, TRUE_T_TOOL_LIDAR, SimCellProcesses
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.sweep import read_sweep
from drivers.sim.truth import true_time_offset_s

from conftest import FAKE_START_S, check, poll

# The default sweep plan (issue 12's: 8 segments of 120 mm turning 10 deg, at 120 mm/s): 8 s of
# robot time.
PLAN = {"mode": "sweep", "seed": 3}
# Measured on the ABB cell (22:52-22:57 UTC, load 5-7, three runs): 0.003-0.006 deg, 0.055-0.13 mm,
# offset error -0.04..+0.01 ms against the clocks' true difference (sd 0.01 ms); each translation
# axis and the offset within 2.2 sd. The UR cell (01:40 UTC, 4 busy processes beside it, two
# runs): 0.0024-0.0040 deg, 0.018-0.042 mm, offset error 0.002-0.021 ms (sd 0.006 ms). The
# tolerances are about 3x the worst of those.
ROT_TOL_DEG = 0.03
TRANS_TOL_MM = 0.4
OFFSET_TOL_MS = 0.1
#: the uncertainty must cover the error: no translation axis nor the offset further off than this
#: many of its sd (rest scans repeating 4 cached noise draws put the solve 5-7 sd off, trusted)
COVER_SD = 4.0


@pytest.mark.parametrize("kind", ["abb", "ur"])
def test_a_sweep_campaign_over_the_real_protocols_calibrates_near_the_truth(kind, service_factory, tmp_path):
    with SimCellProcesses(kind, seed=2, startup_timeout_s=FAKE_START_S, log_dir=tmp_path / "truth") as sim_cell:
        _calibrate_on_the_move(sim_cell, service_factory)


def _calibrate_on_the_move(sim_cell, service_factory):
    svc = service_factory(sim_cell).start()
    with svc.client() as c:
        assert check(c.post("/v1/devices/robot/arm"))["armed"]
        plan = check(c.post("/v1/plans", json=PLAN), 201)
        cid = check(c.post("/v1/campaigns/run", json={"plan_id": plan["id"], "mode": "sweep"}), 201)["id"]
        s = poll(lambda: (x := check(c.get(f"/v1/sweeps/{cid}")))["state"] != "running" and x, 240.0,
                 f"sweep campaign {cid} ends")
        assert s["state"] == "done" and s["passes_done"] == 8, s
        cal = check(c.post(f"/v1/campaigns/{cid}/calibrate", json={}, timeout=120.0), 201)
        res = cal["result"]
        T = np.asarray(cal["T_tool_lidar"]["matrix"])
        rot, trans = rotation_error_deg(T, TRUE_T_TOOL_LIDAR), translation_error_mm(T, TRUE_T_TOOL_LIDAR)
        # The offset between the two clocks is the scanner's hidden one plus how late the pose
        # stamps are (the least latency the controller clock's lower envelope keeps in,
        # drivers/clock.py) less how late the scan stamps are (the device clock's mapping),
        # measured against the fakes' motion and send logs.
        sweep = read_sweep(s["directory"])
        true_offset_s = true_time_offset_s(sweep, sim_cell.send_log, sim_cell.motion_log, TRUE_CLOCK_OFFSET_S)
        off_err = res["time_offset_ms"] - 1e3 * true_offset_s
        print(f"{sim_cell.kind}: {s['scans']} scans {s['poses']} poses; rot {rot:.4f} deg, trans {trans:.3f} mm, "
              f"offset {res['time_offset_ms']:.3f} +- {res['time_offset_sd_ms']:.3f} ms (error {off_err:.3f} ms; "
              f"true {1e3 * true_offset_s:.3f} ms), "
              f"sd {res['uncertainty']['sd_rot_deg']} deg {res['uncertainty']['sd_trans_mm']} mm; translation error "
              f"{np.round(T[:3, 3] - TRUE_T_TOOL_LIDAR[:3, 3], 3)} mm")
        assert cal["trusted"] and cal["method"] == "sweep", cal
        assert rot < ROT_TOL_DEG and trans < TRANS_TOL_MM, (rot, trans)
        assert abs(off_err) < OFFSET_TOL_MS, res
        sd_t = np.asarray(res["uncertainty"]["sd_trans_mm"])
        assert np.all(np.abs(T[:3, 3] - TRUE_T_TOOL_LIDAR[:3, 3]) <= COVER_SD * sd_t), (T[:3, 3], sd_t)
        assert abs(off_err) <= COVER_SD * res["time_offset_sd_ms"], res
