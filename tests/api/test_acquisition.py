"""Plans, automated campaigns, device status and the PLC's Modbus view, through the service's
REST API (fastapi TestClient) on the fake SICK scanner (CoLa-B, the real driver) and the
in-process arm double. The same over the real robot protocols, service and fakes as separate
processes, is tests/e2e."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from waiting import wait_until

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from api.app import create_app
from api.devices import Devices
from api.events import SampleStored, StateChanged
from api.runner import CampaignState
from api.security import KeyRing, Principal, Role, hash_key
from api.settings import settings_from_dict
from api.simcell import TRUE_T_TOOL_LIDAR, cell_settings_dict, reference_pose
from api.sse import read_events
from cellcal.geometry import T_to_xyz_quat, rotation_error_deg, translation_error_mm
from drivers.sick.device import SickLMS4000
from drivers.sim.scanner import FakeLMS4121R

from doubles import ScriptedRobot

KEYS = {"read": "k-read", "operate": "k-operate", "admin": "k-admin"}
H = {role: {"X-API-Key": key} for role, key in KEYS.items()}
N_POSES = 10


def _keyring():
    return KeyRing({hash_key(k): Principal(f"{role}-client", Role[role]) for role, k in KEYS.items()})


@pytest.fixture
def cell(tmp_path):
    with FakeLMS4121R(port=0, noise_mm=2.0, variants=4, seed=3) as fake:
        raw = cell_settings_dict("abb", "127.0.0.1", fake.address, rws_port=1, egm_port=1)
        raw["service"] = {"data_dir": str(tmp_path / "data")}
        raw["plan"].update(n_poses=N_POSES, scans_per_pose=3, speed_mm_s=900.0)
        settings = settings_from_dict(raw)
        robots = []

        def make_robot(s):
            r = ScriptedRobot(fake, reference_pose())
            from api.settings import limits_from_settings

            r.limits = limits_from_settings(s)  # the configured limits, as the real drivers get them
            robots.append(r)
            return r

        devices = Devices(settings, robot_factory=make_robot, scanner_factory=lambda s: SickLMS4000(*fake.address))
        app = create_app(settings, keyring=_keyring(), devices=devices)
        app.state.test_fake = fake  # the tests below make the scanner fail
        with TestClient(app) as client:
            yield client, app, robots


def _plan(client, **body) -> dict:
    r = client.post("/v1/plans", json=body, headers=H["operate"])
    assert r.status_code == 201, r.text
    return r.json()


def _events(client, cid) -> list[dict]:
    out = []
    with client.stream("GET", f"/v1/campaigns/{cid}/events", headers=H["read"]) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        out.extend(read_events(r))
    return out


def test_device_status_says_what_is_connected(cell):
    client, _, _ = cell
    r = client.get("/v1/devices", headers=H["read"]).json()
    assert r["robot"]["configured"] and not r["robot"]["connected"]  # not connected until needed
    r = client.get("/v1/devices", params={"connect": "true"}, headers=H["read"]).json()
    assert r["robot"]["connected"] and r["robot"]["armed"]
    assert r["scanner"]["connected"] and r["scanner"]["detail"]["state"] == "streaming"


def _wait_status(client, want, deadline_s: float) -> dict:
    """Poll /v1/devices until want(scanner status) holds; that status (fails after deadline_s)."""
    def status():
        sc = client.get("/v1/devices", headers=H["read"]).json()["scanner"]
        return sc if want(sc) else None

    return wait_until(status, deadline_s, "scanner status as wanted", poll_s=0.05)


def test_device_status_shows_a_stalled_scanner_as_not_connected_and_its_figures(cell):
    client, app, _ = cell
    sc = client.get("/v1/devices", params={"connect": "true"}, headers=H["read"]).json()["scanner"]
    assert sc["connected"] and sc["error"] is None
    d = sc["detail"]
    for key in ("scans_received", "scans_unstamped", "link_drops", "reconnects", "scans_dropped_buffer_full"):
        assert isinstance(d[key], int), key
    got = _wait_status(client, lambda s: s["detail"]["scans_received"] > d["scans_received"], 30)
    assert got["connected"]  # scans flow
    fake = app.state.test_fake
    fake.stall(60.0)
    down = _wait_status(client, lambda s: not s["connected"], 30)
    assert ("stalled" in down["error"]) or ("lost" in down["error"]), down
    fake.stall(0.0)
    back = _wait_status(client, lambda s: s["connected"] and s["detail"]["state"] == "streaming", 60)
    assert back["error"] is None


def test_plan_preview_then_run_then_calibrate_over_rest(cell):
    client, app, robots = cell
    plan = _plan(client)
    assert plan["accepted"] and len(plan["plan"]["targets"]) == N_POSES
    assert max(plan["plan"]["sd_rot_deg"]) < 0.05 and max(plan["plan"]["sd_trans_mm"]) < 0.5  # predicted, deg / mm
    assert client.post("/v1/campaigns/run", json={"plan_id": plan["id"]}, headers=H["read"]).status_code == 403
    r = client.post("/v1/campaigns/run", json={"plan_id": plan["id"]}, headers=H["operate"])
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    events = _events(client, cid)
    samples = [e for e in events if e["type"] == SampleStored.kind]
    assert [e["samples"] for e in samples] == list(range(1, N_POSES + 1))
    assert events[-1]["type"] == StateChanged.kind and events[-1]["state"] == CampaignState.DONE
    # A late reader resumes after an event id and gets only what followed.
    later = client.get(f"/v1/campaigns/{cid}/events", params={"after": samples[-2]["id"], "follow": "false"}, headers=H["read"])
    ids = [e["id"] for e in read_events(later)]
    assert min(ids) == samples[-2]["id"] + 1 and samples[-1]["id"] in ids
    prog = client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()
    assert prog["status"] == "done" and prog["samples"] == N_POSES and prog["progress_percent"] == 100.0
    cal = client.post(f"/v1/campaigns/{cid}/calibrate", json={}, headers=H["operate"])
    assert cal.status_code == 201, cal.text
    T = np.array(cal.json()["T_tool_lidar"]["matrix"])
    assert rotation_error_deg(T, TRUE_T_TOOL_LIDAR) < 0.05 and translation_error_mm(T, TRUE_T_TOOL_LIDAR) < 0.5
    # Every move the runner made was a planned target, inside the configured limits.
    assert robots[0].moves == N_POSES


def test_uploaded_plan_is_checked_and_refused_with_reasons(cell):
    client, _, _ = cell
    plan = _plan(client)
    targets = [dict(zip(("xyz_mm", "quat_wxyz"), (v.tolist() for v in T_to_xyz_quat(np.array(t["matrix"])))))
               for t in plan["plan"]["targets"]]
    ok = client.post("/v1/plans/check", json={"targets": targets}, headers=H["operate"]).json()
    assert ok["accepted"] and ok["id"]
    bad = [dict(t) for t in targets]
    bad[2] = {"xyz_mm": [9000.0, 0.0, 0.0], "quat_wxyz": targets[2]["quat_wxyz"]}
    r = client.post("/v1/plans/check", json={"targets": bad}, headers=H["operate"]).json()
    assert not r["accepted"] and r["id"] is None
    assert any(p["index"] == 2 and "above the workspace box" in p["reason"] for p in r["problems"])
    assert client.post("/v1/plans/check", json={"targets": []}, headers=H["operate"]).status_code == 422
    assert client.post("/v1/campaigns/run", json={"plan_id": "pln-nope"}, headers=H["operate"]).status_code == 404


def test_no_motion_without_an_armed_robot_and_controls_need_a_running_campaign(cell):
    client, app, robots = cell
    plan = _plan(client)
    robot = app.state.devices.robot()
    robot.disarm()
    r = client.post("/v1/campaigns/run", json={"plan_id": plan["id"]}, headers=H["operate"])
    assert r.status_code == 409 and r.json()["error"] == "not_armed" and robot.moves == 0
    camp = client.get("/v1/campaigns", headers=H["read"]).json()
    assert camp == []  # nothing was created either
    robot.arm()
    cid = client.post("/v1/campaigns/run", json={"plan_id": plan["id"]}, headers=H["operate"]).json()["id"]
    assert client.post("/v1/campaigns/run", json={"plan_id": plan["id"]}, headers=H["operate"]).status_code == 409
    assert client.post(f"/v1/campaigns/{cid}/abort", headers=H["operate"]).status_code == 200
    assert app.state.runner.wait(30)
    assert client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()["status"] == "aborted"
    r = client.post(f"/v1/campaigns/{cid}/pause", headers=H["operate"])
    assert r.status_code == 409 and "not running" in r.json()["detail"]
    # an aborted campaign resumes where it stopped
    assert client.post(f"/v1/campaigns/{cid}/start", headers=H["operate"]).status_code == 200
    assert app.state.runner.wait(120)
    assert client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()["samples"] == N_POSES


def test_plc_runs_calibrates_and_activates_over_modbus(cell):
    from pymodbus.client import ModbusTcpClient

    from api.modbus import HR, IR, ModbusServer
    from api.plc import ServiceControl

    client, app, _ = cell
    server = ModbusServer(ServiceControl(app), port=0, allow_activate=True, activate_key=4242)
    server.start()
    plc = ModbusTcpClient("127.0.0.1", port=server.port)
    try:
        assert plc.connect()

        def ir():
            return plc.read_input_registers(0, count=IR.COUNT, device_id=1).registers

        def command(code, seq, key=None, done=lambda regs: True, timeout_s=120.0):
            if key is not None:
                plc.write_registers(HR.KEY, [key >> 16, key & 0xFFFF], device_id=1)
            plc.write_registers(HR.COMMAND, [code, seq], device_id=1)
            def finished():
                regs = ir()
                return regs if regs[IR.ACK_SEQ] == seq and done(regs) else None

            return wait_until(finished, timeout_s, f"command {code} seq {seq} done", poll_s=0.05)

        regs = command(1, 1)  # start a campaign (the plan is generated: none stored yet)
        assert regs[IR.RESULT] == 0, regs
        regs = command(0, 2, done=lambda r: r[IR.CAMPAIGN_STATE] == 3)  # wait for DONE
        assert regs[IR.SAMPLES_TAKEN] == N_POSES
        assert command(5, 3)[IR.RESULT] == 0  # calibrate the last campaign
        assert command(6, 4, key=1)[IR.RESULT] == 8  # wrong key: refused
        assert command(6, 5, key=4242)[IR.RESULT] == 0
        active = client.get("/v1/calibrations/active", headers=H["read"])
        assert active.status_code == 200 and active.json()["active"]
        regs = command(0, 6, done=lambda r: r[IR.ACTIVE_NUMBER + 1] != 0)
        import struct

        xyz = [struct.unpack(">f", struct.pack(">HH", regs[IR.XYZ_MM + 2 * k], regs[IR.XYZ_MM + 2 * k + 1]))[0] for k in range(3)]
        assert np.allclose(xyz, active.json()["T_tool_lidar"]["xyz_mm"], atol=1e-3)  # float32, mm
    finally:
        plc.close()
        server.stop()


BAD = [
    ("post", "/v1/plans", {"n_poses": "30"}, 422),  # strict: a string is not a number
    ("post", "/v1/plans", {"n_poses": 2}, 422),
    ("post", "/v1/plans", {"n_poses": 30, "bogus": 1}, 422),
    ("post", "/v1/plans", {"speed_mm_s": -5}, 422),
    ("post", "/v1/plans/check", {"targets": [{"xyz_mm": [0, 0, 0], "quat_wxyz": [0, 0, 0, 0]}]}, 422),
    ("post", "/v1/plans/check", {"targets": [{"xyz_mm": [0, 0], "quat_wxyz": [1, 0, 0, 0]}]}, 422),
    ("post", "/v1/plans/check", '{"targets": [{"xyz_mm": [1e400, 0, 0], "quat_wxyz": [1, 0, 0, 0]}]}', 422),
    ("post", "/v1/plans/check", {"targets": "all of them"}, 422),
    ("post", "/v1/campaigns/run", {"plan_id": 5}, 422),
    ("post", "/v1/campaigns/run", {}, 422),
    ("post", "/v1/campaigns/run", {"plan_id": "pln-x", "scans_per_pose": 0}, 422),
    ("post", "/v1/campaigns/cmp-nope/pause", None, 404),
    ("post", "/v1/campaigns/cmp-nope/start", None, 404),
    ("get", "/v1/campaigns/cmp-nope/progress", None, 404),
    ("get", "/v1/campaigns/cmp-nope/events", None, 404),
    ("get", "/v1/plans/pln-nope", None, 404),
    ("get", "/v1/devices?connect=maybe", None, 422),
]


def test_bad_requests_to_the_acquisition_routes_get_a_4xx_saying_what(cell):
    client, _, robots = cell
    for method, path, body, status in BAD:
        if isinstance(body, str):  # raw JSON text, e.g. a number no float holds
            r = client.post(path, content=body.encode(), headers={**H["admin"], "content-type": "application/json"})
        else:
            r = getattr(client, method)(path, headers=H["admin"], **({} if body is None else {"json": body}))
        assert r.status_code == status, (path, body, r.status_code, r.text)
        assert r.json()["detail"], (path, body)
    r = client.post("/v1/plans", content=b"{not json", headers={**H["operate"], "content-type": "application/json"})
    assert r.status_code == 422 and "not valid JSON" in r.json()["detail"]
    assert client.post("/v1/devices/robot/arm", headers=H["operate"]).status_code == 403  # admin only
    assert all(r.moves == 0 for r in robots)


def test_planning_without_a_configured_cell_says_what_is_missing(tmp_path):
    app = create_app(settings_from_dict({"service": {"data_dir": str(tmp_path)}}), keyring=_keyring())
    with TestClient(app) as client:
        r = client.post("/v1/plans", json={}, headers=H["operate"])
        assert r.status_code == 422 and "no [robot]" in r.json()["detail"] and "[plan.reference]" in r.json()["detail"]
        r = client.post("/v1/devices/robot/arm", headers=H["admin"])
        assert r.status_code == 503 and "no robot is configured" in r.json()["detail"]


def test_modbus_starts_and_stops_with_the_service_when_enabled(tmp_path):
    import socket

    from pymodbus.client import ModbusTcpClient

    from api.modbus import IR

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = settings_from_dict({"service": {"data_dir": str(tmp_path)},
                                   "modbus": {"enabled": True, "port": port}})
    with TestClient(create_app(settings, keyring=_keyring())):
        plc = ModbusTcpClient("127.0.0.1", port=port)
        assert plc.connect()
        regs = plc.read_input_registers(0, count=IR.COUNT, device_id=1).registers
        plc.close()
        assert regs[IR.MAP_VERSION] == 1 and regs[IR.SERVICE_STATE] == 1  # 1: not configured (no devices)
    plc = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    assert not plc.connect()  # stopped with the service
    plc.close()
