"""The REST service (api.app): health, keys and roles, simulate -> calibrate -> activate -> export,
drift, error mapping (never a 500 for bad input), settings and key files, restart."""

from __future__ import annotations

import importlib.metadata
import json
import logging
import tomllib
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's note about httpx vs httpx2; irrelevant here
    from fastapi.testclient import TestClient

import cellcal
from api import export
from api.app import create_app
from api.security import KeyRing, Principal, Role, hash_key, load_key_file, prepare_keys
from api.settings import ConfigError, load_settings, settings_from_dict
from cellcal.geometry import T_from_xyz_quat
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import write_sim_campaign

ROOT = Path(__file__).resolve().parents[2]
KEYS = {"read": "key-read", "operate": "key-operate", "admin": "key-admin"}
H = {role: {"X-API-Key": key} for role, key in KEYS.items()}
# The simulated campaign that the core recovers well: 20 poses, lambda = 2 mm (uniform).
ACCURATE = {"poses": 20, "noise_mm": 2.0, "seed": 1}
# Few poses and 10 mm noise: the solve runs, but its sd exceeds the trust limits.
UNTRUSTED = {"poses": 5, "noise_mm": 10.0, "seed": 2}


def _keyring() -> KeyRing:
    return KeyRing({hash_key(k): Principal(f"{role}-client", Role[role]) for role, k in KEYS.items()})


def _settings(tmp_path, **service):
    return settings_from_dict({"service": {"data_dir": str(tmp_path / "data"), **service}})


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(_settings(tmp_path), keyring=_keyring())) as c:
        yield c


def _simulate(client, **body) -> str:
    r = client.post("/v1/campaigns/simulate", json=body, headers=H["operate"])
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _calibrate(client, campaign_id, **body) -> dict:
    r = client.post(f"/v1/campaigns/{campaign_id}/calibrate", json=body, headers=H["operate"])
    assert r.status_code == 201, r.text
    return r.json()


def _truth(directory) -> np.ndarray:
    t = json.loads((directory / "truth.json").read_text())["T_tool_lidar"]
    return T_from_xyz_quat(t["xyz_mm"], t["quat_wxyz"])


def _angle_deg(Ra, Rb) -> float:
    c = (np.trace(np.asarray(Ra)[:3, :3] @ np.asarray(Rb)[:3, :3].T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _rpy_matrix(r, p, y) -> np.ndarray:
    """URDF's fixed-axis rpy written out by hand: Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# --------------------------------------------------------------------------- health, docs


def test_health_and_ready_need_no_key_and_do_not_fake_devices(client):
    assert client.get("/v1/health").json() == {"status": "ok"}
    r = client.get("/v1/ready")
    assert r.status_code == 200
    body = r.json()
    assert body["ready"] is True and body["store"] == "ok" and body["schema_version"] >= 1
    assert {d["status"] for d in body["devices"].values()} == {"not configured"}


def test_ready_says_configured_devices_are_not_connected(tmp_path):
    s = settings_from_dict({
        "service": {"data_dir": str(tmp_path)},
        "scanner": {"address": "192.168.0.1"},
    })
    with TestClient(create_app(s, keyring=_keyring())) as c:
        dev = c.get("/v1/ready").json()["devices"]
    assert dev["scanner"]["address"] == "192.168.0.1" and "not connected" in dev["scanner"]["status"]
    assert dev["robot"]["status"] == "not configured"


def test_ready_is_503_when_the_store_is_unreachable(tmp_path):
    app = create_app(_settings(tmp_path), keyring=_keyring())
    with TestClient(app) as c:
        app.state.store.close()
        r = c.get("/v1/ready")
        assert r.status_code == 503
        assert r.json()["ready"] is False and r.json()["store"].startswith("unreachable")
        assert c.get("/v1/health").status_code == 200  # liveness is not readiness


def test_openapi_docs_list_the_versioned_paths(client):
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/v1/health", "/v1/campaigns/simulate", "/v1/campaigns/{campaign_id}/calibrate",
              "/v1/calibrations/{calibration_id}/activate", "/v1/calibrations/{calibration_id}/export"):
        assert p in paths


def test_the_service_reports_the_version_pyproject_toml_declares(client):
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert cellcal.__version__ == importlib.metadata.version("cellcal") == declared
    assert client.get("/openapi.json").json()["info"]["version"] == declared


# --------------------------------------------------------------------------- keys and roles


def test_missing_or_unknown_key_is_401_and_a_low_role_403(client):
    r = client.get("/v1/campaigns")
    assert r.status_code == 401 and "missing X-API-Key" in r.json()["detail"]
    r = client.get("/v1/campaigns", headers={"X-API-Key": "not-a-key"})
    assert r.status_code == 401 and "unknown API key" in r.json()["detail"]
    assert client.get("/v1/campaigns", headers=H["read"]).status_code == 200
    r = client.post("/v1/campaigns/simulate", json={"poses": 3}, headers=H["read"])
    assert r.status_code == 403 and "needs operate" in r.json()["detail"] and "read" in r.json()["detail"]
    assert client.get("/v1/calibrations", headers=H["admin"]).status_code == 200  # admin > operate > read


def test_generated_admin_key_is_printed_once_and_kept_as_a_hash(tmp_path):
    s = _settings(tmp_path)
    shown = []
    with TestClient(create_app(s, on_new_key=lambda k, _: shown.append(k))) as c:
        assert len(shown) == 1
        assert c.get("/v1/calibrations", headers={"X-API-Key": shown[0]}).status_code == 200
    stored = s.service.generated_key_path.read_text()
    assert shown[0] not in stored and hash_key(shown[0]) in stored
    assert s.service.generated_key_path.stat().st_mode & 0o077 == 0  # owner-only file
    with TestClient(create_app(s, on_new_key=lambda k, _: shown.append(k))) as c:
        assert len(shown) == 1  # not generated again on restart
        assert c.post("/v1/campaigns/simulate", json={"poses": 3, "seed": 5}, headers={"X-API-Key": shown[0]}).status_code == 201


def test_key_files_json_and_toml(tmp_path):
    h = hash_key("s3cret")
    (tmp_path / "k.json").write_text(json.dumps({"keys": {h: {"role": "operate", "name": "mes"}}}))
    (tmp_path / "k.toml").write_text(f'[keys.{h}]\nrole = "read"\nname = "plc"\n')
    assert load_key_file(tmp_path / "k.json").lookup("s3cret") == Principal("mes", Role.operate)
    assert load_key_file(tmp_path / "k.toml").lookup("s3cret") == Principal("plc", Role.read)
    assert load_key_file(tmp_path / "k.toml").lookup("other") is None
    s = settings_from_dict({"service": {"data_dir": str(tmp_path), "api_key_file": str(tmp_path / "k.toml")}})
    ring, new = prepare_keys(s)
    assert new is None and len(ring) == 1


@pytest.mark.parametrize("content, message", [
    ('{"keys": {"plainkey": {"role": "admin", "name": "x"}}}', "not a SHA-256 hex digest"),
    ('{"keys": {"' + hash_key("k") + '": {"role": "root", "name": "x"}}}', "role 'root' is not one of read, operate, admin"),
    ('{"keys": {}}', "holds no keys"),
    ("{not json", "not valid JSON"),
])
def test_bad_key_file_names_the_key_and_why(tmp_path, content, message):
    (tmp_path / "k.json").write_text(content)
    with pytest.raises(ConfigError, match=message):
        load_key_file(tmp_path / "k.json")


# --------------------------------------------------------------------------- settings


def test_example_config_loads(tmp_path):
    s = load_settings(ROOT / "deploy" / "cell.example.toml")
    assert s.robot.kind == "abb" and s.scanner.port == 2112 and s.fixture.kind == "inner-corner"
    assert s.service.database_path == s.service.data_dir / "cellcal.sqlite3"


def test_defaults_without_a_file():
    s = load_settings(None)
    assert str(s.service.data_dir) == "cellcal-data" and s.service.campaigns_path.name == "campaigns"
    assert s.robot is None and s.service.api_key_file is None


@pytest.mark.parametrize("toml, message", [
    ('[robot]\nkind = "kuka"\naddress = "x"\nspeed_cap_mm_s = 1\n[robot.workspace_box_mm]\nmin_mm=[0,0,0]\nmax_mm=[1,1,1]\n',
     "key robot.kind: Input should be 'abb' or 'ur'"),
    ('[robot]\nkind = "ur"\naddress = "x"\nspeed_cap_mm_s = 1\n[robot.workspace_box_mm]\nmin_mm=[0,0,0]\nmax_mm=[1,-1,1]\n',
     "key robot.workspace_box_mm: .*must be below max_mm"),
    ('[fixture]\nxyz_mm = [0, 0, 0]\nquat_wxyz = [1, 1, 0, 0]\n', "key fixture.quat_wxyz: must be a unit quaternion"),
    ('[scanner]\naddress = "a"\nprot = 2112\n', "key scanner.prot: Extra inputs are not permitted"),
    ("[service\n", "not valid TOML"),
])
def test_bad_config_names_the_key_and_why(tmp_path, toml, message):
    (tmp_path / "cell.toml").write_text(toml)
    with pytest.raises(ConfigError, match=message):
        load_settings(tmp_path / "cell.toml")


def test_relative_config_paths_are_relative_to_the_file(tmp_path):
    (tmp_path / "cell.toml").write_text('[service]\ndata_dir = "d"\n')
    assert load_settings(tmp_path / "cell.toml").service.data_dir == tmp_path.resolve() / "d"


# --------------------------------------------------------------------------- calibration


def test_simulate_calibrate_recovers_the_truth(client):
    cid = _simulate(client, **ACCURATE)
    camp = client.get(f"/v1/campaigns/{cid}", headers=H["read"]).json()
    assert camp["sample_count"] == 20 and len(camp["samples"]) == 20 and camp["has_truth"]
    assert camp["fixture"]["kind"] == "inner-corner" and camp["status"] == "complete"
    cal = _calibrate(client, cid, method="joint", iterations=10)
    T = np.array(cal["T_tool_lidar"]["matrix"])
    from pathlib import Path

    truth = _truth(Path(camp["directory"]))
    # Acceptance of the brief for 20 poses, lambda = 2 mm: < 0.02 deg and < 0.5 mm.
    assert _angle_deg(T, truth) < 0.02
    assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.5
    assert cal["trusted"] and cal["campaign_id"] == cid and cal["campaign_url"] == f"/v1/campaigns/{cid}"
    u = cal["result"]["uncertainty"]
    assert len(u["sd_rot_deg"]) == 3 and max(u["sd_rot_deg"]) < 0.05 and max(u["sd_trans_mm"]) < 0.5
    assert "scan_rms_mm" in cal["result"]["validation"]
    assert cal["result"]["error_vs_truth"]["trans_mm"] == pytest.approx(np.linalg.norm(T[:3, 3] - truth[:3, 3]), abs=1e-9)
    again = client.get(cal["url"], headers=H["read"]).json()
    assert again["T_tool_lidar"] == cal["T_tool_lidar"] and again["result"] == cal["result"]


def test_holdout_validation_is_returned(client):
    cid = _simulate(client, **ACCURATE)
    cal = _calibrate(client, cid, holdout=4)
    assert len(cal["result"]["validation"]["held_out"]) == 4
    assert cal["params"]["holdout"] == 4


def test_history_newest_first_and_per_campaign(client):
    a, b = _simulate(client, **ACCURATE), _simulate(client, poses=20, seed=2)
    c1 = _calibrate(client, a)["id"]
    c2 = _calibrate(client, b, method="paper", iterations=3)["id"]
    c3 = _calibrate(client, a, method="paper", iterations=5)["id"]
    hist = client.get("/v1/calibrations", headers=H["read"]).json()
    assert [h["id"] for h in hist] == [c3, c2, c1]
    assert [h["method"] for h in hist] == ["paper", "paper", "joint"]
    only_a = client.get("/v1/calibrations", params={"campaign_id": a}, headers=H["read"]).json()
    assert [h["id"] for h in only_a] == [c3, c1]
    r = client.get("/v1/calibrations", params={"campaign_id": "cmp-nope"}, headers=H["read"])
    assert r.status_code == 404 and "cmp-nope" in r.json()["detail"]
    listed = client.get("/v1/campaigns", headers=H["read"]).json()
    assert [c["id"] for c in listed] == [b, a]


def test_activate_as_admin_refused_as_operate(client):
    cid = _simulate(client, **ACCURATE)
    cal = _calibrate(client, cid)
    r = client.get("/v1/calibrations/active", headers=H["read"])
    assert r.status_code == 404 and "no calibration is active" in r.json()["detail"]
    r = client.post(f"/v1/calibrations/{cal['id']}/activate", headers=H["operate"])
    assert r.status_code == 403 and "needs admin" in r.json()["detail"]
    assert client.get("/v1/calibrations/active", headers=H["read"]).status_code == 404  # nothing changed
    r = client.post(f"/v1/calibrations/{cal['id']}/activate", headers=H["admin"])
    assert r.status_code == 200 and r.json()["activated_by"] == "admin-client" and r.json()["previous_id"] is None
    active = client.get("/v1/calibrations/active", headers=H["read"]).json()
    assert active["id"] == cal["id"] and active["active"] is True
    assert active["T_tool_lidar"] == cal["T_tool_lidar"]


def test_untrusted_result_is_422_stored_and_cannot_be_activated(client):
    cid = _simulate(client, **UNTRUSTED)
    r = client.post(f"/v1/campaigns/{cid}/calibrate", json={}, headers=H["operate"])
    assert r.status_code == 422
    body = r.json()
    assert body["error"] == "untrusted_result" and "not trusted" in body["detail"] and " > " in body["detail"]
    stored = client.get(f"/v1/calibrations/{body['calibration_id']}", headers=H["read"]).json()
    assert stored["trusted"] is False and stored["untrusted_reason"] == body["detail"]
    assert "uncertainty" in stored["result"]  # nothing computed is lost
    r = client.post(f"/v1/calibrations/{body['calibration_id']}/activate", headers=H["admin"])
    assert r.status_code == 409 and "trust check" in r.json()["detail"]
    assert client.get("/v1/calibrations/active", headers=H["read"]).status_code == 404


def test_drift_against_the_active_calibration(client):
    first = _calibrate(client, _simulate(client, **ACCURATE))
    assert first["drift"] is None  # nothing was active
    client.post(f"/v1/calibrations/{first['id']}/activate", headers=H["admin"]).raise_for_status()
    second = _calibrate(client, _simulate(client, poses=20, noise_mm=2.0, seed=7))
    T1, T2 = np.array(first["T_tool_lidar"]["matrix"]), np.array(second["T_tool_lidar"]["matrix"])
    d = second["drift"]
    assert d["against_id"] == first["id"]
    assert d["rot_deg"] == pytest.approx(_angle_deg(T2, T1), abs=1e-6)  # deg
    assert d["trans_mm"] == pytest.approx(np.linalg.norm(T2[:3, 3] - T1[:3, 3]), abs=1e-9)  # mm
    assert 0 < d["trans_mm"] < 1.0 and 0 < d["rot_deg"] < 0.05  # two good solves of the same truth
    assert second["drift_vs_active"] == d
    act = client.post(f"/v1/calibrations/{second['id']}/activate", headers=H["admin"]).json()
    assert act["previous_id"] == first["id"] and act["drift_from_previous"]["trans_mm"] == pytest.approx(d["trans_mm"], abs=1e-9)
    hist = client.get("/v1/calibrations/active/history", headers=H["read"]).json()
    assert [h["calibration_id"] for h in hist] == [second["id"], first["id"]]


# --------------------------------------------------------------------------- export


@pytest.fixture
def calibrated(client):
    cal = _calibrate(client, _simulate(client, **ACCURATE))
    return client, cal["id"], np.array(cal["T_tool_lidar"]["matrix"])


def test_export_json_and_yaml(calibrated):
    client, cal_id, T = calibrated
    r = client.get(f"/v1/calibrations/{cal_id}/export", params={"format": "json"}, headers=H["read"])
    assert r.headers["content-type"].startswith("application/json")
    doc = r.json()
    np.testing.assert_array_equal(np.array(doc["T_tool_lidar"]["matrix"]), T)
    assert doc["calibration_id"] == cal_id and doc["frames"]["parent"] == "tool"
    r = client.get(f"/v1/calibrations/{cal_id}/export", params={"format": "yaml"}, headers=H["read"])
    assert r.headers["content-type"].startswith("application/yaml")
    ydoc = yaml.safe_load(r.text)
    np.testing.assert_array_equal(np.array(ydoc["T_tool_lidar"]["matrix"]), T)
    assert ydoc["T_tool_lidar"]["quat_wxyz"] == doc["T_tool_lidar"]["quat_wxyz"]


def test_export_urdf_joint_round_trips(calibrated):
    client, cal_id, T = calibrated
    r = client.get(f"/v1/calibrations/{cal_id}/export",
                   params={"format": "urdf", "parent_link": "flange", "child_link": "lms4121r"}, headers=H["read"])
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/xml")
    joint = ET.fromstring(r.text)
    assert (joint.tag, joint.get("name"), joint.get("type")) == ("joint", "tool_to_lidar", "fixed")
    assert joint.find("parent").get("link") == "flange" and joint.find("child").get("link") == "lms4121r"
    origin = joint.find("origin")
    xyz_m = np.array([float(v) for v in origin.get("xyz").split()])
    rpy = np.array([float(v) for v in origin.get("rpy").split()])
    np.testing.assert_allclose(xyz_m * 1000.0, T[:3, 3], rtol=0, atol=1e-9)  # mm
    np.testing.assert_allclose(_rpy_matrix(*rpy), T[:3, :3], rtol=0, atol=1e-9)


def test_urdf_rpy_round_trip_over_many_rotations():
    rng = np.random.default_rng(11)
    Rs = list(Rotation.random(200, random_state=rng).as_matrix())
    # Near and at gimbal lock (pitch +-90 deg), where rpy is not unique but the matrix must be.
    Rs += [_rpy_matrix(0.3, s * (np.pi / 2 - e), -1.2) for s in (1, -1) for e in (0.0, 1e-7, 1e-3)]
    for R in Rs:
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.uniform(-300, 300, 3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy warns at gimbal lock
            xyz_m, rpy = export.urdf_origin(T)
        np.testing.assert_allclose(_rpy_matrix(*rpy), R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(export.T_from_urdf_origin(xyz_m, rpy), T, rtol=0, atol=1e-9)


def test_bad_export_requests_are_4xx(calibrated):
    client, cal_id, _ = calibrated
    r = client.get(f"/v1/calibrations/{cal_id}/export", params={"format": "pdf"}, headers=H["read"])
    assert r.status_code == 422 and "format" in r.json()["detail"]
    r = client.get(f"/v1/calibrations/{cal_id}/export", params={"format": "urdf", "parent_link": '"/><x'}, headers=H["read"])
    assert r.status_code == 422 and "parent_link" in r.json()["detail"]
    assert client.get("/v1/calibrations/cal-nope/export", headers=H["read"]).status_code == 404


# --------------------------------------------------------------------------- import


def _write_campaign(path, seed=3, poses=6):
    sim = simulate_campaign(paper_cell(), poses, np.random.default_rng(seed), noise_mm=1.0)
    return write_sim_campaign(path, sim)


def test_import_an_existing_campaign_directory(client, tmp_path):
    d = _write_campaign(tmp_path / "camp")
    r = client.post("/v1/campaigns/import", json={"path": str(d)}, headers=H["operate"])
    assert r.status_code == 201 and r.json()["sample_count"] == 6
    got = client.get(r.json()["url"], headers=H["read"]).json()
    assert [s["index"] for s in got["samples"]] == list(range(6)) and got["samples"][0]["beams"] == 841
    r = client.post("/v1/campaigns/import", json={"path": str(d)}, headers=H["operate"])
    assert r.status_code == 409 and "already registered" in r.json()["detail"]


def test_import_of_a_malformed_campaign_names_file_line_and_field(client, tmp_path):
    d = _write_campaign(tmp_path / "camp")
    lines = (d / "samples.jsonl").read_text().splitlines()
    bad = json.loads(lines[2])
    bad["T_base_tool"]["quat_wxyz"] = "north"
    lines[2] = json.dumps(bad)
    (d / "samples.jsonl").write_text("\n".join(lines) + "\n")
    r = client.post("/v1/campaigns/import", json={"path": str(d)}, headers=H["operate"])
    assert r.status_code == 422
    body = r.json()
    assert body["error"] == "dataset_error" and body["line"] == 3 and "quat_wxyz" in body["field"]
    assert body["file"].endswith("samples.jsonl") and "samples.jsonl:3" in body["detail"]
    assert client.get("/v1/campaigns", headers=H["read"]).json() == []  # not registered


# --------------------------------------------------------------------------- never a 500


def _bad_requests(tmp_path, campaign_id):
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "empty-dir").mkdir()
    sim, cal = "/v1/campaigns/simulate", f"/v1/campaigns/{campaign_id}/calibrate"
    return [
        ("POST", sim, {"content": b"{not json", "headers": {"Content-Type": "application/json"}}),
        ("POST", sim, {"content": b"\xff\xfe\x00", "headers": {"Content-Type": "application/json"}}),
        ("POST", sim, {"json": [1, 2, 3]}),
        ("POST", sim, {"json": {"poses": "30"}}),
        ("POST", sim, {"json": {"poses": 1.5}}),
        ("POST", sim, {"json": {"poses": 2}}),
        ("POST", sim, {"json": {"poses": 10**30}}),
        ("POST", sim, {"json": {"noise_mm": "lots"}}),
        ("POST", sim, {"json": {"noise_mm": -1.0}}),
        ("POST", sim, {"json": {"plane_error_deg": [1, 2]}}),
        ("POST", sim, {"json": {"fixture": "triangle"}}),
        ("POST", sim, {"json": {"seed": -1}}),
        ("POST", sim, {"json": {"poses": 20, "colour": "red"}}),
        ("POST", cal, {"json": {"method": "magic"}}),
        ("POST", cal, {"json": {"iterations": -1}}),
        ("POST", cal, {"json": {"iterations": "10"}}),
        ("POST", cal, {"json": {"holdout": 19}}),
        ("POST", cal, {"json": {"loss": "cauchy"}}),
        ("POST", cal, {"content": b"[", "headers": {"Content-Type": "application/json"}}),
        ("POST", "/v1/campaigns/cmp-nope/calibrate", {"json": {}}),
        ("GET", "/v1/campaigns/cmp-nope", {}),
        ("GET", "/v1/calibrations/cal-nope", {}),
        ("POST", "/v1/calibrations/cal-nope/activate", {}),
        ("POST", "/v1/campaigns/import", {"json": {}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": 42}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": ""}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": str(tmp_path / "missing")}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": str(tmp_path / "a-file")}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": str(tmp_path / "empty-dir")}}),
        ("POST", "/v1/campaigns/import", {"json": {"path": "bad\x00path"}}),
        ("GET", "/v1/nothing-here", {}),
        ("DELETE", "/v1/campaigns", {}),
    ]


def test_malformed_requests_get_4xx_with_a_message_never_500(client, tmp_path):
    cid = _simulate(client, **ACCURATE)
    for method, path, kw in _bad_requests(tmp_path, cid):
        headers = {**H["admin"], **kw.pop("headers", {})}
        # TestClient re-raises any unhandled server exception, so a 500 path fails loudly here too.
        r = client.request(method, path, headers=headers, **kw)
        assert 400 <= r.status_code < 500, (method, path, kw, r.status_code, r.text)
        body = r.json()
        assert isinstance(body["detail"], str) and body["detail"], (method, path, body)
    assert len(client.get("/v1/campaigns", headers=H["read"]).json()) == 1  # no stray campaigns
    assert client.get("/v1/calibrations", headers=H["read"]).json() == []


def test_validation_errors_name_the_field(client):
    r = client.post("/v1/campaigns/simulate", json={"poses": "many"}, headers=H["operate"])
    assert r.status_code == 422 and r.json()["detail"].startswith("body.poses:")
    assert r.json()["errors"][0]["field"] == "body.poses"
    r = client.post("/v1/campaigns/cmp-nope/calibrate", json={}, headers=H["operate"])
    assert r.status_code == 404 and "no campaign 'cmp-nope'" in r.json()["detail"]


def test_bad_json_says_so_and_missing_bodies_take_the_defaults(client):
    r = client.post("/v1/campaigns/simulate", content=b'{"poses": 20,}',
                    headers={**H["operate"], "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"].startswith("body: request body is not valid JSON at character")
    r = client.post("/v1/campaigns/simulate", headers=H["operate"])
    assert r.status_code == 201 and r.json()["sample_count"] == 30  # the documented default
    r = client.post(f"/v1/campaigns/{r.json()['id']}/calibrate", headers=H["operate"])
    assert r.status_code == 201 and r.json()["params"] == {
        "method": "joint", "iterations": 10, "holdout": 0, "loss": "linear", "handeye": "shah"}


def test_a_running_solve_does_not_block_other_requests(client, monkeypatch):
    import threading

    import api.routes.calibrations as routes

    started, health_done, seen = threading.Event(), threading.Event(), {}
    real_solve = routes.solve

    def slow_solve(*args, **kwargs):
        started.set()
        # True only if /v1/health was answered while this solve was still running.
        seen["answered"] = health_done.wait(5.0)
        return real_solve(*args, **kwargs)

    monkeypatch.setattr(routes, "solve", slow_solve)
    cid = _simulate(client, **ACCURATE)
    out = {}
    worker = threading.Thread(target=lambda: out.setdefault("r", client.post(f"/v1/campaigns/{cid}/calibrate", json={},
                                                                              headers=H["operate"])))
    worker.start()
    assert started.wait(5.0)
    assert client.get("/v1/health").status_code == 200
    health_done.set()
    worker.join(20)
    assert seen["answered"] is True and out["r"].status_code == 201


def test_unexpected_error_is_500_with_a_logged_id(tmp_path, caplog):
    app = create_app(_settings(tmp_path), keyring=_keyring())
    with TestClient(app, raise_server_exceptions=False) as c:
        def boom():
            raise RuntimeError("disk on fire")

        app.state.store.campaigns = boom
        with caplog.at_level(logging.ERROR, logger="cellcal.api"):
            r = c.get("/v1/campaigns", headers=H["read"])
    assert r.status_code == 500
    error_id = r.json()["error_id"]
    assert error_id in r.json()["detail"] and "disk on fire" not in r.text
    assert any(error_id in rec.getMessage() and rec.exc_info for rec in caplog.records)


# --------------------------------------------------------------------------- restart


def test_restarted_service_keeps_everything(tmp_path):
    s = _settings(tmp_path)
    with TestClient(create_app(s, keyring=_keyring())) as c:
        cid = _simulate(c, **ACCURATE)
        cal = _calibrate(c, cid)
        c.post(f"/v1/calibrations/{cal['id']}/activate", headers=H["admin"]).raise_for_status()
    with TestClient(create_app(s, keyring=_keyring())) as c:
        assert [x["id"] for x in c.get("/v1/campaigns", headers=H["read"]).json()] == [cid]
        assert len(c.get(f"/v1/campaigns/{cid}", headers=H["read"]).json()["samples"]) == 20
        again = c.get(f"/v1/calibrations/{cal['id']}", headers=H["read"]).json()
        assert again["result"] == cal["result"] and again["T_tool_lidar"] == cal["T_tool_lidar"]
        assert c.get("/v1/calibrations/active", headers=H["read"]).json()["id"] == cal["id"]
        assert len(c.get("/v1/calibrations/active/history", headers=H["read"]).json()) == 1
        assert c.get("/v1/ready").json()["ready"] is True


# --------------------------------------------------------------------------- cellcal serve


def test_serve_with_a_bad_config_exits_2_naming_the_key(tmp_path, capsys):
    from api.cli import main

    (tmp_path / "cell.toml").write_text('[scanner]\naddress = "a"\nport = 99999\n')
    assert main(["serve", "--config", str(tmp_path / "cell.toml")]) == 2
    err = capsys.readouterr().err
    assert "cell.toml" in err and "scanner.port" in err and "65535" in err


def test_serve_starts_uvicorn_and_prints_a_generated_key_once(tmp_path):
    import socket
    import subprocess
    import sys
    import time

    import httpx

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "api.cli", "serve", "--data-dir", str(tmp_path / "d"), "--port", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline, r = time.monotonic() + 120.0, None  # s: a bound on the start (imports are slow when loaded)
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/v1/ready", timeout=1.0)
                break
            except httpx.TransportError:
                time.sleep(0.1)
        assert r is not None and r.status_code == 200 and r.json()["ready"] is True
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    # uvicorn shuts down cleanly on SIGTERM, then re-raises it so the exit status tells why it stopped.
    assert proc.returncode in (0, -15), err
    assert "Application shutdown complete" in err
    key_lines = [line.split("X-API-Key:")[1].strip() for line in err.splitlines() if "X-API-Key:" in line]
    assert len(key_lines) == 1
    assert (tmp_path / "d" / "cellcal.sqlite3").is_file()
    assert hash_key(key_lines[0]) in (tmp_path / "d" / "api-keys.json").read_text()
