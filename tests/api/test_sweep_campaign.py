"""Sweep campaigns through the service (api/sweep_campaigns.py, api/planning.py sweep_plan): a sweep
plan over the configured corner, run on the move by the in-process simulated arm and scanner of
one world (drivers/sim/inprocess.py: every scan ray-cast from the arm's pose at its measuring
time), then calibrated by cellcal.sweepcal.solve_sweep and stored like a campaign's calibration.
Refusals come before any motion; mode values are validated."""

from __future__ import annotations

import numpy as np
import pytest
from test_sweeps import DEADLINE_S, H, sim_service

from api.simcell import TRUE_T_TOOL_LIDAR
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.sweep import read_sweep

from waiting import When, wait_until

NOISE_MM = 2.0  # the paper's range noise (uniform, drivers/sim/inprocess.py)
# A short plan keeps the test's robot time near 6 s: 6 segments of 100 mm at 120 mm/s.
PLAN = {"mode": "sweep", "segments": 6, "length_mm": 100.0, "seed": 3}


@pytest.fixture
def cell(tmp_path):
    """(client, app, drivers made): the simulated cell's service on an in-process arm and a noisy
    scanner of one world."""
    with sim_service(tmp_path, f"sweep-campaign-{tmp_path.name}", noise_mm=NOISE_MM, seed=5) as made:
        yield made


def _plan(client, **over) -> dict:
    r = client.post("/v1/plans", json={**PLAN, **over}, headers=H["operate"])
    assert r.status_code == 201, r.text
    return r.json()


def _ended(client, campaign_id) -> dict:
    def done():
        c = client.get(f"/v1/sweeps/{campaign_id}", headers=H["read"]).json()
        return c if c["state"] != "running" else None

    return wait_until(done, DEADLINE_S, f"sweep campaign {campaign_id} ends")


# Tolerances, about 3x the worst of five runs (seed 3 plan, seed 5 noise, 100 Hz, at load 6-9):
# 0.021-0.061 deg, 0.29-1.21 mm, an offset of -0.90 to -1.10 ms (sd 0.04-0.08 ms). Which world
# times the scans fall on varies with the load, hence the spread. The in-process scanner casts
# all beams of a scan from the pose at its first shot (drivers/sim/inprocess.py _scan) while the
# recorder's beam_dt_s spreads them over the 1.9 ms fan: the offset found is minus the face
# beams' mean time in the fan (between -fan and 0, not 0), and what is left of that model error
# puts the translation's error above its sd (0.16 mm on x).
ROT_TOL_DEG = 0.18
TRANS_TOL_MM = 3.5


def test_a_sweep_campaign_runs_its_plan_on_the_move_and_calibrates_near_the_truth(cell):
    client, app, made = cell
    plan = _plan(client)
    assert plan["accepted"] and plan["plan"]["mode"] == "sweep" and len(plan["plan"]["targets"]) == 7
    r = client.post("/v1/campaigns/run", json={"plan_id": plan["id"], "mode": "sweep"}, headers=H["operate"])
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    assert r.json()["status"] == "running"
    p = client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()
    assert p["targets"] == 6 and p["rejected"] == 0 and p["error"] is None, p
    s = _ended(client, cid)
    p = client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()
    assert (p["status"], p["running"], p["samples"], p["progress_percent"]) == ("done", False, s["scans"], 100.0), p
    assert s["state"] == "done" and s["passes_done"] == 6 and s["scans"] > 300, s
    mine = [c for c in client.get("/v1/campaigns", headers=H["read"]).json() if c["id"] == cid]
    assert mine and mine[0]["status"] == "done" and mine[0]["sample_count"] == s["scans"], mine
    d = client.get(f"/v1/campaigns/{cid}", headers=H["read"])  # the detail says where its data are
    assert d.status_code == 200 and d.json()["sweep"] == f"/v1/sweeps/{cid}" and d.json()["samples"] == [], d.text
    assert d.json()["meta"]["mode"] == "sweep" and d.json()["sample_count"] == s["scans"]
    # The path reached the plan's last waypoint (where the arm stands at the end).
    last = np.asarray(plan["plan"]["targets"][-1]["matrix"])
    assert translation_error_mm(made["robot"].pose().T_base_tool, last) < 0.5
    sweep = read_sweep(s["directory"])
    assert sweep.target == {"kind": "inner-corner"} and sweep.pose_stamps_s.size == s["poses"]
    fan_ms = 1e3 * max(sc.beam_dt_s * (sc.scan.n_beams - 1) for sc in sweep.scans)

    r = client.post(f"/v1/campaigns/{cid}/calibrate", json={}, headers=H["operate"])
    assert r.status_code == 201, r.text
    cal = r.json()
    res = cal["result"]
    T = np.asarray(cal["T_tool_lidar"]["matrix"])
    rot, trans = rotation_error_deg(T, TRUE_T_TOOL_LIDAR), translation_error_mm(T, TRUE_T_TOOL_LIDAR)
    print(f"sweep campaign: {s['scans']} scans, rot {rot:.4f} deg, trans {trans:.3f} mm, offset "
          f"{res['time_offset_ms']:.3f} +- {res['time_offset_sd_ms']:.3f} ms (fan {fan_ms:.2f} ms), sd "
          f"{res['uncertainty']['sd_rot_deg']} deg {res['uncertainty']['sd_trans_mm']} mm")
    assert cal["method"] == "sweep" and cal["trusted"] and cal["campaign_id"] == cid, cal
    assert rot < ROT_TOL_DEG and trans < TRANS_TOL_MM, (rot, trans)
    assert -fan_ms < res["time_offset_ms"] < 0 and 0 < res["time_offset_sd_ms"] < 0.5, res
    u = res["uncertainty"]  # per axis (3,): deg and mm
    assert min(u["sd_rot_deg"]) > 0 and min(u["sd_trans_mm"]) > 0, u
    # listed with the campaign, and activatable like any trusted calibration
    assert [c["id"] for c in client.get("/v1/calibrations", params={"campaign_id": cid}, headers=H["read"]).json()] \
        == [cal["id"]]
    assert client.post(f"/v1/calibrations/{cal['id']}/activate", headers=H["admin"]).status_code == 200


def _nothing_moved(client, made, T_home):
    assert made["robot"].moves == 0
    assert translation_error_mm(made["robot"].pose().T_base_tool, T_home) < 1e-6
    assert client.get("/v1/sweeps", headers=H["read"]).json() == []


def test_mode_values_are_validated_naming_the_field(cell):
    client, app, made = cell
    r = client.post("/v1/plans", json={"mode": "moving"}, headers=H["operate"])
    assert r.status_code == 422 and "mode" in r.text, r.text
    r = client.post("/v1/campaigns/run", json={"plan_id": "x", "mode": "moving"}, headers=H["operate"])
    assert r.status_code == 422 and "mode" in r.text, r.text
    r = client.post("/v1/plans", json={"mode": "sweep", "n_poses": 5}, headers=H["operate"])
    assert r.status_code == 422 and "n_poses" in r.json()["detail"], r.text
    r = client.post("/v1/plans", json={"segments": 5}, headers=H["operate"])  # a stop-and-scan plan
    assert r.status_code == 422 and "segments" in r.json()["detail"], r.text


def test_a_sweep_campaign_is_refused_before_motion(cell):
    client, app, made = cell
    client.get("/v1/devices", params={"connect": "true"}, headers=H["read"])  # the drivers exist
    T_home = made["robot"].pose().T_base_tool.copy()
    sweep = _plan(client)
    stop = client.post("/v1/plans", json={"n_poses": 6}, headers=H["operate"])
    assert stop.status_code == 201, stop.text
    run = "/v1/campaigns/run"
    # a plan of the other mode
    r = client.post(run, json={"plan_id": stop.json()["id"], "mode": "sweep"}, headers=H["operate"])
    assert r.status_code == 409 and "stop-and-scan plan" in r.json()["detail"], r.text
    r = client.post(run, json={"plan_id": sweep["id"]}, headers=H["operate"])
    assert r.status_code == 409 and "sweep plan" in r.json()["detail"], r.text
    r = client.post(run, json={"plan_id": sweep["id"], "mode": "sweep", "settle_s": 1.0}, headers=H["operate"])
    assert r.status_code == 422 and "settle_s" in r.json()["detail"], r.text
    # the role, then a waypoint outside the workspace box (a stored plan edited by hand)
    assert client.post(run, json={"plan_id": sweep["id"], "mode": "sweep"}, headers=H["read"]).status_code == 403
    bad = dict(sweep["plan"])
    far = np.asarray(bad["targets"][2]["matrix"])
    far[0, 3] += 6000.0
    bad["targets"] = [*bad["targets"][:2], {"matrix": far.tolist()}, *bad["targets"][3:]]
    bad_id = app.state.store.add_plan(bad, "generated", len(bad["targets"])).id
    r = client.post(run, json={"plan_id": bad_id, "mode": "sweep"}, headers=H["operate"])
    assert r.status_code == 409 and "pose 'waypoint 2': x " in r.json()["detail"], r.text
    # not armed
    made["robot"].disarm()
    r = client.post(run, json={"plan_id": sweep["id"], "mode": "sweep"}, headers=H["operate"])
    assert r.status_code == 409 and "not armed" in r.json()["detail"], r.text
    _nothing_moved(client, made, T_home)
    assert client.get("/v1/campaigns", headers=H["read"]).json() == []


def test_a_link_lost_mid_run_fails_the_campaign_with_the_reason_and_keeps_its_data(cell):
    client, app, made = cell
    plan = _plan(client, speed_mm_s=40.0)  # 2.5 s a segment: the cut comes mid-run
    cid = client.post("/v1/campaigns/run", json={"plan_id": plan["id"], "mode": "sweep"}, headers=H["operate"]).json()["id"]
    runner = app.state.sweeps
    r = client.post(f"/v1/campaigns/{cid}/pause", headers=H["operate"])
    assert r.status_code == 409 and "sweep campaign" in r.json()["detail"], r.text
    cut = When(lambda: runner.job.counts.scans > 50 and runner.job.counts.passes_done < 6,
               lambda: made["robot"].lose_link(60.0), "the robot's link is lost mid-run", timeout_s=DEADLINE_S)
    s = _ended(client, cid)
    cut.check()
    assert s["state"] == "failed" and "link lost" in s["reason"] and s["passes_done"] < 6, s
    assert len(read_sweep(s["directory"]).scans) == s["scans"] > 50
    rec = app.state.store.campaign(cid)
    assert rec.status == "failed" and rec.sample_count == s["scans"]
    p = client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()
    assert p["status"] == "failed" and p["error"] == s["reason"] and p["progress_percent"] < 100.0, p
    r = client.post(f"/v1/campaigns/{cid}/calibrate", json={"method": "paper"}, headers=H["operate"])
    assert r.status_code == 422 and "method" in r.json()["detail"], r.text
