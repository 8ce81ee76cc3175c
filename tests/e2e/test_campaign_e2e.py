"""The service, its drivers and the fakes as separate processes: a campaign over the real
protocols survives a killed service, a lost robot link, and refuses unsafe motion before anything
moves. Parametrised over both robot kinds (conftest.sim_cell)."""

from __future__ import annotations

import json as _json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np

from api.events import CampaignInterrupted, LinkLost, LinkRestored, RunStarted
from api.security import hash_key
from api.simcell import TRUE_T_TOOL_LIDAR
from api.sse import read_events
from cellcal.geometry import rotation_error_deg, translation_error_mm

from conftest import HEADERS, KEY, _free_port, check, control, poll, robot_listening, toml, wait_for

N = 12

# deg, mm against the hidden truth, for N poses of 3 scans. Measured over 4 runs of each robot
# (16 results, a resumed and a plain campaign a run; at load 4-30, one run beside 4 CPU hogs):
# at most 0.0091 deg / 0.196 mm, median 0.0075 deg / 0.138 mm. The errors differ run to run (the
# fakes' noise draws follow the host's timing) at about the reported sd (0.0034 deg / 0.075 mm an
# axis), so the bound is set on the worst seen: 0.03 deg is 3.3x it, 0.5 mm 2.6x it and over 6
# times the reported sd (a draw of that size is rarer than one in a million, a 10x regression not).
ROT_LIMIT_DEG, TRANS_LIMIT_MM = 0.03, 0.5


def _start(client, plan_id=None) -> tuple[str, str]:
    st = check(client.post("/v1/devices/robot/arm"))
    assert st["armed"], st
    if plan_id is None:
        plan_id = check(client.post("/v1/plans", json={"n_poses": N}), 201)["id"]
    cid = check(client.post("/v1/campaigns/run", json={"plan_id": plan_id}), 201)["id"]
    return plan_id, cid


def _calibrate(client, cid) -> tuple[np.ndarray, dict]:
    cal = check(client.post(f"/v1/campaigns/{cid}/calibrate", json={}), 201)
    return np.array(cal["T_tool_lidar"]["matrix"]), cal["result"]["uncertainty"]


def _samples_file(client, cid) -> Path:
    return Path(check(client.get(f"/v1/campaigns/{cid}"))["directory"]) / "samples.jsonl"


def test_killed_service_resumes_the_campaign_without_losing_a_sample(sim_cell, service_factory):
    svc = service_factory(sim_cell, {"resume_interrupted": True}, n_poses=N, scans_per_pose=3).start()
    with svc.client() as c:
        plan_id, cid = _start(c)
        wait_for(c, cid, lambda p: p["samples"] >= 4)
        path = _samples_file(c, cid)
    svc.kill()
    before = path.read_bytes()
    n_before = before.count(b"\n")
    assert n_before >= 4
    svc.start()
    with svc.client() as c:
        # resume_interrupted: the new service found the campaign interrupted and, the robot
        # being armed, resumed it by itself.
        prog = wait_for(c, cid, lambda p: p["status"] in ("done", "failed"))
        kinds = _event_kinds(c, cid)
        assert kinds[:2] == [CampaignInterrupted.kind, RunStarted.kind], kinds
        assert prog["status"] == "done", prog
        after = path.read_bytes()
        assert after.startswith(before)  # every sample stored before the kill is there, unchanged
        assert prog["samples"] + prog["rejected"] == N
        T_resumed, u1 = _calibrate(c, cid)
        # The same plan again, uninterrupted.
        _, cid2 = _start(c, plan_id)
        prog2 = wait_for(c, cid2, lambda p: p["status"] in ("done", "failed"))
        assert prog2["status"] == "done", prog2
        T_plain, u2 = _calibrate(c, cid2)
    for T in (T_resumed, T_plain):
        assert rotation_error_deg(T, TRUE_T_TOOL_LIDAR) < ROT_LIMIT_DEG
        assert translation_error_mm(T, TRUE_T_TOOL_LIDAR) < TRANS_LIMIT_MM
    # The two agree to within their own uncertainty (5 sd of the difference; deg and mm).
    tol_deg = 5 * math.hypot(max(u1["sd_rot_deg"]), max(u2["sd_rot_deg"]))
    tol_mm = 5 * math.hypot(max(u1["sd_trans_mm"]), max(u2["sd_trans_mm"]))
    assert rotation_error_deg(T_resumed, T_plain) < tol_deg
    assert translation_error_mm(T_resumed, T_plain) < tol_mm


def test_lost_robot_link_fails_the_campaign_cleanly_and_it_resumes(sim_cell, service_factory):
    svc = service_factory(sim_cell, n_poses=8, scans_per_pose=2).start()
    with svc.client() as c:
        _, cid = _start(c)
        wait_for(c, cid, lambda p: p["samples"] >= 2)
        # Down for longer than the runner's reconnect_s (2 s): the campaign must fail.
        assert control(sim_cell.robot_control, cmd="down", seconds=6.0)["ok"]
        prog = wait_for(c, cid, lambda p: p["status"] in ("failed", "done"), timeout_s=120)
        assert prog["status"] == "failed" and "Driver" in (prog["error"] or ""), prog
        kept = prog["samples"]
        kinds = _event_kinds(c, cid)
        assert LinkLost.kind in kinds and LinkRestored.kind not in kinds, kinds
        # The service still answers, and reports the robot's trouble.
        assert c.get("/v1/health").status_code == 200
        poll(lambda: robot_listening(sim_cell), 120, "the robot fake listening again")
        r = c.post("/v1/devices/robot/arm")
        assert r.status_code == 200, (r.text, control(sim_cell.robot_control, cmd="status"))
        check(c.post(f"/v1/campaigns/{cid}/start"))
        prog = wait_for(c, cid, lambda p: p["status"] in ("failed", "done"))
        assert prog["status"] == "done" and prog["samples"] >= kept, prog


def test_short_robot_link_loss_is_ridden_out_and_the_campaign_completes(sim_cell, service_factory):
    svc = service_factory(sim_cell, n_poses=8, scans_per_pose=2).start()
    with svc.client() as c:
        _, cid = _start(c)
        wait_for(c, cid, lambda p: p["samples"] >= 2)
        # The controller is unreachable for less than reconnect_s (2 s): a switch hiccup.
        assert control(sim_cell.robot_control, cmd="down", seconds=0.8)["ok"]
        prog = wait_for(c, cid, lambda p: p["status"] in ("failed", "done"), timeout_s=120)
        assert prog["status"] == "done", prog
        assert prog["samples"] + prog["rejected"] == N, prog
        kinds = _event_kinds(c, cid)
        i_lost = kinds.index(LinkLost.kind)
        assert LinkRestored.kind in kinds[i_lost:], kinds


def _event_kinds(client, cid) -> list[str]:
    """The kinds of the campaign's events so far, in order (its SSE stream, not followed)."""
    r = client.get(f"/v1/campaigns/{cid}/events", params={"follow": "false"})
    assert r.status_code == 200, r.text
    return [e["type"] for e in read_events(r)]


def test_unsafe_targets_never_reach_the_controller(sim_cell, service_factory):
    svc = service_factory(sim_cell, n_poses=N).start()
    with svc.client() as c:
        check(c.post("/v1/devices/robot/arm"))
        plan = check(c.post("/v1/plans", json={"n_poses": N}), 201)["plan"]
        moves = control(sim_cell.robot_control, cmd="status")["moves_started"]
        targets = [{"xyz_mm": t["xyz_mm"], "quat_wxyz": t["quat_wxyz"]} for t in plan["targets"]]
        targets[0] = {**targets[0], "xyz_mm": [v + 9000.0 for v in targets[0]["xyz_mm"]]}
        r = check(c.post("/v1/plans/check", json={"targets": targets}))
        assert not r["accepted"] and any("workspace box" in p["reason"] for p in r["problems"])
        r = c.post("/v1/plans", json={"n_poses": N, "speed_mm_s": 1999.0})
        assert r.status_code == 422 and "speed" in r.json()["detail"]
        assert control(sim_cell.robot_control, cmd="status")["moves_started"] == moves


def test_serve_sim_starts_the_fakes_and_takes_them_down_with_it(tmp_path):
    keys = tmp_path / "keys.json"
    keys.write_text(_json.dumps({"keys": {hash_key(KEY): {"role": "admin", "name": "e2e"}}}))
    cfg = tmp_path / "cell.toml"
    cfg.write_text(toml({"service": {"data_dir": str(tmp_path / "data"), "api_key_file": str(keys)}}))
    port = _free_port()
    log_path = tmp_path / "serve.log"  # a file, not a pipe: a pipe nobody reads fills and stalls the service
    with open(log_path, "wb") as log:
        p = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--config", str(cfg), "--sim", "--robot", "abb",
                              "--port", str(port)], stdout=log, stderr=log)

    def devices():
        assert p.poll() is None, log_path.read_text()[-3000:]  # the service exited: its log says why
        try:
            return [httpx.get(f"http://127.0.0.1:{port}/v1/devices", params={"connect": "true"}, headers=HEADERS,
                              timeout=60)]
        except httpx.TransportError:
            return None

    try:
        # s: a bound; the fakes, the service and a connect start
        (r,) = poll(devices, 180, "the service answering /v1/devices")
        dev = r.json()
        assert dev["robot"]["connected"] and dev["robot"]["kind"] == "abb" and dev["scanner"]["connected"]
        children = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) >= 2  # the scanner and robot fakes
    finally:
        p.send_signal(signal.SIGTERM)
        code = p.wait(120)
    assert code in (0, -signal.SIGTERM), log_path.read_text()[-3000:]  # uvicorn re-raises the signal after a clean shutdown
    for pid in children:  # the fakes went with the service
        poll(lambda child=int(pid): not _alive(child), 60, f"fake {pid} exiting with the service")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
