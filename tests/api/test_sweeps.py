"""Sweeps through the service (api/sweeps.py, api/routes/sweeps.py): the in-process simulated arm and
scanner (drivers/sim/inprocess.py) share one world, so every scan is ray-cast from the arm's pose
at that scan's time while it moves. A two-pass sweep over the corner is recorded and its cloud
lies on the fixture's plates; refusals move nothing; a lost link ends the sweep failed with its
data readable; the cloud, locate and picture endpoints on recorded and simulated sweeps."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import pytest
from disk_full import disk_full_halfway

from waiting import When, wait_until

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from api.app import create_app
from api.cloudio import read_cloud
from api.devices import Devices
from api.events import SWEEP_EVENT_TYPES, SweepFinished, SweepPassDone, SweepPassStarted, SweepStarted
from api.routes.sweeps import ESTIMATES
from api.security import KeyRing, Principal, Role, hash_key
from api.settings import limits_from_settings, settings_from_dict
from api.simcell import TRUE_T_TOOL_LIDAR, cell_settings_dict, reference_pose
from api.sse import read_events
from api.store import Store
from api.sweeps import SweepCounts, SweepOptions, _Job, _Recorder
from cellcal.geometry import T_to_xyz_quat
from cellcal.scan import Scan
from cellcal.sim import PAPER_T_BASE_CORNER
from cellcal.simsweep import simulate_sweep, write_sim_sweep
from cellcal.sweep import SweepWriter, read_sweep
from drivers.base import ScanBatch, StampedPose, StampedScan
from drivers.sim.inprocess import SimRobot, SimScanner

KEYS = {"read": "k-read", "operate": "k-operate", "admin": "k-admin"}
H = {role: {"X-API-Key": key} for role, key in KEYS.items()}
SPEED = 100.0  # mm/s
HALF_MM = 75.0  # the sweep runs from the reference pose -75 mm to +75 mm along base x
# Waits far beyond the normal time (a 2-pass sweep takes about 4 s on a loaded 2-core host).
DEADLINE_S = 90.0


def _keyring():
    return KeyRing({hash_key(k): Principal(f"{role}-client", Role[role]) for role, k in KEYS.items()})


def _pose(T) -> dict:
    xyz, q = T_to_xyz_quat(T)
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


def _shifted(dx_mm: float) -> np.ndarray:
    T = reference_pose().copy()
    T[0, 3] += dx_mm
    return T


def _body(**over) -> dict:
    return {"from": _pose(_shifted(-HALF_MM)), "to": _pose(_shifted(HALF_MM)), "speed_mm_s": SPEED, "passes": 2,
            **over}


@contextlib.contextmanager
def sim_service(tmp_path, name: str, **scanner):
    """(client, app, drivers made {"robot", "scanner"}): the simulated cell's settings (its limits,
    workspace box and speed cap) on an in-process arm and scanner (SimScanner options
    ``scanner``, 100 Hz unless given) of one world named ``name``."""
    raw = cell_settings_dict("abb", "127.0.0.1", ("127.0.0.1", 2112), rws_port=1, egm_port=1)
    raw["service"] = {"data_dir": str(tmp_path / "data")}
    settings = settings_from_dict(raw)
    made = {}

    def robot(s):
        made["robot"] = SimRobot(name, limits_from_settings(s), T_home=reference_pose())
        return made["robot"]

    def make_scanner(s):
        made["scanner"] = SimScanner(name, **{"rate_hz": 100.0, **scanner})
        return made["scanner"]

    app = create_app(settings, keyring=_keyring(),
                     devices=Devices(settings, robot_factory=robot, scanner_factory=make_scanner))
    with TestClient(app) as client:
        yield client, app, made


@pytest.fixture
def cell(tmp_path):
    """sim_service's (client, app, drivers made) for one test."""
    with sim_service(tmp_path, f"sweeps-{tmp_path.name}") as made:
        yield made


def _start(client, **over) -> dict:
    r = client.post("/v1/sweeps", json=_body(**over), headers=H["operate"])
    assert r.status_code == 201, r.text
    assert r.json()["state"] == "running"
    return r.json()


def _ended(client, sweep_id) -> dict:
    def done():
        s = client.get(f"/v1/sweeps/{sweep_id}", headers=H["read"]).json()
        return s if s["state"] != "running" else None

    return wait_until(done, DEADLINE_S, f"sweep {sweep_id} ends")


def _activate(app, T_tool_lidar, tmp_path) -> str:
    """Store a trusted calibration with T_tool_lidar and make it the cell's active one."""
    store: Store = app.state.store
    cmp = store.add_campaign(tmp_path / "calibration-campaign", "complete", 0, {})
    cal = store.add_calibration(cmp.id, "joint", {}, T_tool_lidar, {}, trusted=True)
    store.activate(app.state.settings.service.cell, cal.id, "test")
    return cal.id


def _off_plates_mm(points_mm: np.ndarray) -> np.ndarray:
    """(K,) distance of base-frame points to the nearest of the inner corner's three plates (its
    frame's coordinate planes), mm."""
    P = (np.linalg.inv(PAPER_T_BASE_CORNER) @ np.c_[points_mm, np.ones(len(points_mm))].T).T[:, :3]
    return np.min(np.abs(P), axis=1)


# ------------------------------------------------------------------------------ a recorded sweep


def test_a_two_pass_sweep_records_scans_and_poses_whose_cloud_lies_on_the_plates(cell, tmp_path):
    client, app, made = cell
    sweep_id = _start(client)["id"]
    with client.stream("GET", f"/v1/sweeps/{sweep_id}/events", headers=H["read"]) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        events = list(read_events(r))  # follows the sweep until it ends
    s = _ended(client, sweep_id)
    assert s["state"] == "done" and s["reason"] is None and s["passes_done"] == 2, s
    assert s["scans_dropped"] == {} and s["poses_dropped"] == {} and s["scans_missed"] == 0, s
    # 2 x 150 mm at 100 mm/s is 3 s: at 100 Hz about 300 scans; poses at 250 Hz, fewer on a busy host
    assert s["scans"] >= 200 and s["poses"] >= 100, s

    kinds = [e["type"] for e in events if e["type"] != "sweep_progress"]
    assert kinds == [SweepStarted.kind, SweepPassStarted.kind, SweepPassDone.kind, SweepPassStarted.kind,
                     SweepPassDone.kind, SweepFinished.kind]
    assert {e["type"] for e in events} <= set(SWEEP_EVENT_TYPES)
    assert [e["toward"] for e in events if e["type"] == SweepPassStarted.kind] == ["to", "from"]
    assert events[-1]["state"] == "done" and events[-1]["scans"] == s["scans"]

    sweep = read_sweep(s["directory"])
    assert len(sweep.scans) == s["scans"] and sweep.pose_stamps_s.size == s["poses"]
    stamps = sweep.scan_stamps_s()
    assert np.all(np.diff(stamps) > 0) and np.all(np.diff([sc.index for sc in sweep.scans]) == 1)
    assert np.all(np.diff(sweep.pose_stamps_s) > 0)
    # the scans lie inside the pose stream but for the first and last few (they end together)
    assert sweep.pose_stamps_s[0] - stamps[0] < 0.05 and stamps[-1] - sweep.pose_stamps_s[-1] < 0.05  # s
    dx = sweep.T_base_tool[:, 0, 3] - reference_pose()[0, 3]
    assert abs(dx.min() + HALF_MM) < 0.5 and abs(dx.max() - HALF_MM) < 0.5  # mm: both ends reached
    assert sweep.meta["request"]["passes"] == 2 and sweep.meta["target"] == {"kind": "none"}
    # the beam step's share of a 100 Hz mirror turn: 1/12 deg / 360 deg / 100 Hz = 2.31 us
    assert sweep.scans[10].beam_dt_s == pytest.approx(1 / 12 / 360 / 100, rel=1e-3)

    r = client.get(f"/v1/sweeps/{sweep_id}/cloud", params={"time_offset_ms": "0"}, headers=H["read"])
    assert r.status_code == 409 and "no calibration is active" in r.json()["detail"]

    cal_id = _activate(app, TRUE_T_TOOL_LIDAR, tmp_path)
    r = client.get(f"/v1/sweeps/{sweep_id}/cloud", params={"format": "ply", "time_offset_ms": "0"}, headers=H["read"])
    assert r.status_code == 200, r.text
    assert float(r.headers["X-Cellcal-Time-Offset-Ms"]) == 0.0 and r.headers["X-Cellcal-Time-Offset-Sd-Ms"] == ""
    assert r.headers["X-Cellcal-Pose-Source"] == "stream"
    (tmp_path / "c.ply").write_bytes(r.content)
    cloud = read_cloud(tmp_path / "c.ply")
    assert len(cloud) == int(r.headers["X-Cellcal-Points"]) > 50_000
    off = _off_plates_mm(cloud.points_mm)
    # Noise-free ranges: what is left is the fake casting a whole scan from its first beam's pose
    # while the cloud maps each beam at its own time (up to 0.19 mm along the motion at 100 mm/s)
    # and the float32 of the PLY. Measured: median 0.01 mm, p99 0.19 mm; the largest was 0.25 mm
    # idle and 1.8 mm at load 15, where the fake's scan thread, lagging, casts a few scans measured
    # at the end of a pass from the next pass's start (drivers/sim/motion.py keeps one segment).
    assert np.median(off) < 0.1 and np.quantile(off, 0.99) < 0.6, (np.median(off), np.quantile(off, 0.99))  # mm
    # the same scans 20 ms late on the pose clock are 2 mm along the motion: off the slanted plates
    r = client.get(f"/v1/sweeps/{sweep_id}/cloud", params={"time_offset_ms": "20"}, headers=H["read"])
    (tmp_path / "late.ply").write_bytes(r.content)
    late = _off_plates_mm(read_cloud(tmp_path / "late.ply").points_mm)
    assert np.quantile(late, 0.99) > 1.0, np.quantile(late, 0.99)  # mm

    r = client.get(f"/v1/sweeps/{sweep_id}/cloud", params={"format": "npz", "time_offset_ms": "0"}, headers=H["read"])
    assert r.status_code == 200
    (tmp_path / "c.npz").write_bytes(r.content)
    assert len(read_cloud(tmp_path / "c.npz")) == len(cloud)

    listed = client.get("/v1/sweeps", headers=H["read"]).json()
    assert [x["id"] for x in listed] == [sweep_id]
    assert cal_id


# ------------------------------------------------------------------------------ refusals


def _nothing_moved(client, made, T_home) -> None:
    robot = made["robot"]
    assert robot.moves == 0
    assert np.allclose(robot.pose().T_base_tool, T_home, atol=1e-9)
    assert client.get("/v1/sweeps", headers=H["read"]).json() == []


@pytest.mark.parametrize("over, status, words", [
    ({"to": _pose(_shifted(6000.0))}, 409, "sweep refused: pose 'to': x "),  # beyond the workspace box
    ({"speed_mm_s": 1500.0}, 409, "sweep refused: speed 1500 mm/s exceeds the cap"),  # the cell's 1000 mm/s
    ({"passes": 0}, 422, "passes"),
    ({"to": {"xyz_mm": [0, 0, 0], "quat_wxyz": [1, 1, 0, 0]}}, 422, "unit quaternion"),
    ({"target": {"kind": "nozzle"}}, 422, "diameter_mm"),
    ({"speed": 80}, 422, "speed"),  # an unknown key
])
def test_a_sweep_outside_the_limits_or_with_a_bad_body_is_refused_before_any_motion(cell, over, status, words):
    client, app, made = cell
    client.get("/v1/devices", params={"connect": "true"}, headers=H["read"])  # the drivers exist
    T_home = made["robot"].pose().T_base_tool.copy()
    r = client.post("/v1/sweeps", json=_body(**over), headers=H["operate"])
    assert r.status_code == status and words in r.json()["detail"], r.text
    _nothing_moved(client, made, T_home)


def test_a_sweep_is_refused_before_motion_when_the_robot_is_not_armed_or_the_role_too_low(cell):
    client, app, made = cell
    client.get("/v1/devices", params={"connect": "true"}, headers=H["read"])
    T_home = made["robot"].pose().T_base_tool.copy()
    assert client.post("/v1/sweeps", json=_body(), headers=H["read"]).status_code == 403
    made["robot"].disarm()
    r = client.post("/v1/sweeps", json=_body(), headers=H["operate"])
    assert r.status_code == 409 and "not armed" in r.json()["detail"], r.text
    _nothing_moved(client, made, T_home)


def test_one_sweep_at_a_time_no_campaign_beside_it_and_an_abort_stops_it_with_its_data_kept(cell):
    client, app, made = cell
    plan = client.post("/v1/plans", json={"n_poses": 6}, headers=H["operate"])
    assert plan.status_code == 201, plan.text
    sweep_id = _start(client, speed_mm_s=20.0)["id"]  # 7.5 s a pass: still running below
    runner = app.state.sweeps
    wait_until(lambda: runner.job.counts.scans > 20, DEADLINE_S, "the sweep records")
    moves = made["robot"].moves
    r = client.post("/v1/sweeps", json=_body(), headers=H["operate"])
    assert r.status_code == 409 and f"sweep {sweep_id} is running" in r.json()["detail"], r.text
    r = client.post("/v1/campaigns/run", json={"plan_id": plan.json()["id"]}, headers=H["operate"])
    assert r.status_code == 409 and f"sweep {sweep_id} is running" in r.json()["detail"], r.text
    assert made["robot"].moves == moves  # neither was handed a move
    r = client.post(f"/v1/sweeps/{sweep_id}/abort", headers=H["operate"])
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["state"] == "failed" and s["reason"] == "aborted by operate-client" and s["passes_done"] == 0, s
    assert not made["robot"].world.arm.moving()
    assert len(read_sweep(s["directory"]).scans) == s["scans"] > 20
    r = client.post(f"/v1/sweeps/{sweep_id}/abort", headers=H["operate"])
    assert r.status_code == 409 and "not running" in r.json()["detail"]


class _RwsPolledRobot(SimRobot):
    """The arm as an ABB without EGM streams it: poses stamped on arrival only, no controller time."""

    def _stamped(self, t):
        p = super()._stamped(t)
        return StampedPose(p.T_base_tool, p.host_stamp_s)


def test_a_robot_whose_pose_stream_has_no_measured_time_is_refused_before_motion(tmp_path):
    raw = cell_settings_dict("abb", "127.0.0.1", ("127.0.0.1", 2112), rws_port=1, egm_port=1)
    raw["service"] = {"data_dir": str(tmp_path / "data")}
    settings = settings_from_dict(raw)
    name = f"sweeps-rws-{tmp_path.name}"
    made = {}

    def robot(s):
        made["robot"] = _RwsPolledRobot(name, limits_from_settings(s), T_home=reference_pose())
        return made["robot"]

    devices = Devices(settings, robot_factory=robot, scanner_factory=lambda s: SimScanner(name, rate_hz=100.0))
    with TestClient(create_app(settings, keyring=_keyring(), devices=devices)) as client:
        r = client.post("/v1/sweeps", json=_body(), headers=H["operate"])
        assert r.status_code == 409 and "no measured time" in r.json()["detail"], r.text
        assert made["robot"].moves == 0 and client.get("/v1/sweeps", headers=H["read"]).json() == []
        assert not (tmp_path / "data" / "sweeps").exists() or not any((tmp_path / "data" / "sweeps").iterdir())


# ------------------------------------------------------------------------------ lost links


def _in_first_pass(runner, scans: int = 30):
    """A predicate: the sweep has recorded more than ``scans`` scans and is still in its first pass."""
    return lambda: runner.job is not None and runner.job.counts.scans > scans and runner.job.counts.passes_done == 0


@pytest.mark.parametrize("device, fault, words", [
    ("scanner", "lose_link", ("ScannerLinkLost",)),
    ("robot", "lose_link", ("link lost",)),
    # the pose stream stops while the arm moves on: the recorder or the move's last pose read sees it
    ("robot", "stall", ("pose stream sent no pose", "has not advanced")),
])
def test_a_link_lost_mid_sweep_ends_it_failed_with_the_reason_and_its_data_kept(cell, device, fault, words):
    client, app, made = cell
    sweep_id = _start(client)["id"]
    cut = When(_in_first_pass(app.state.sweeps), lambda: getattr(made[device], fault)(60.0),
               f"the {device} {fault} mid-sweep", timeout_s=DEADLINE_S)
    s = _ended(client, sweep_id)
    cut.check()
    # a starved recorder may notice a lost scanner only after the first pass ended
    assert s["state"] == "failed" and any(w in s["reason"] for w in words) and s["passes_done"] < 2, s
    assert s["finished"] is not None and s["scans"] > 30
    sweep = read_sweep(s["directory"])  # what was written reads back, whole
    assert len(sweep.scans) == s["scans"] and sweep.pose_stamps_s.size == s["poses"] > 0
    assert not made["robot"].world.arm.moving()  # stopped, not left running on
    if device == "robot" and fault == "lose_link":  # the move itself ends at once
        assert s["passes_done"] == 0
        dx = sweep.T_base_tool[-1, 0, 3] - reference_pose()[0, 3]
        assert dx < HALF_MM - 10.0  # mm: it never reached the end of the pass
    ev = [e for e in app.state.events.since(0, sweep_id) if e["type"] == SweepFinished.kind]
    assert len(ev) == 1 and ev[0]["state"] == "failed" and ev[0]["reason"] == s["reason"]
    # the service goes on: the next request is answered
    assert client.get(f"/v1/sweeps/{sweep_id}", headers=H["read"]).status_code == 200


def test_a_write_that_fails_mid_sweep_ends_it_failed_and_keeps_what_was_written(cell, monkeypatch):
    client, app, made = cell
    sweep_id = _start(client)["id"]
    full = disk_full_halfway(monkeypatch)
    cut = When(_in_first_pass(app.state.sweeps), full.__enter__, "the disk fills up mid-sweep", timeout_s=DEADLINE_S)
    s = _ended(client, sweep_id)
    cut.check()
    full.__exit__(None, None, None)
    assert s["state"] == "failed" and "No space left on device" in s["reason"], s
    assert not made["robot"].world.arm.moving()
    sweep = read_sweep(s["directory"])  # the half-written line is cut off; every whole line reads
    assert len(sweep.scans) == s["scans"] > 30 and sweep.pose_stamps_s.size == s["poses"]


def test_a_sweep_left_running_by_a_dead_service_is_failed_at_the_next_start(tmp_path):
    settings = settings_from_dict({"service": {"data_dir": str(tmp_path / "data")}})
    sim = simulate_sweep(np.random.default_rng(1), target="inner-corner", rate_hz=100.0, noise_mm=0.0)
    directory = write_sim_sweep(tmp_path / "data" / "sweeps" / "swp-dead", sim)
    with Store(settings.service.database_path) as store:
        store.add_sweep("swp-dead", directory, "running", {"scans": 0, "poses": 0}, {"target": {"kind": "none"}})
    with TestClient(create_app(settings, keyring=_keyring())) as client:
        s = client.get("/v1/sweeps/swp-dead", headers=H["read"]).json()
    assert s["state"] == "failed" and "service stopped" in s["reason"] and s["finished"] is not None
    assert s["scans"] == len(sim.scans) and s["poses"] == sim.pose_stamps_s.size


# ------------------------------------------------------------------------------ what is dropped


class _Feed:
    """A scanner and a robot stand-in for the recorder: latest() and poses.take() hand out the
    batches given, the driver's unstamped counts as given."""

    def __init__(self, batches, poses, unstamped):
        self.batches, self.unstamped_reasons = list(batches), unstamped[0]
        self.later_unstamped = unstamped[1]
        self.poses = self
        self._poses = list(poses)

    def latest(self):
        self.unstamped_reasons = self.later_unstamped
        return self.batches.pop(0)

    def take(self):
        return self._poses.pop(0)


def test_the_recorder_drops_and_counts_what_cannot_be_stamped_and_keeps_the_counter_gaps(tmp_path):
    period_us, t0 = 1667, 1000.0
    scan = Scan(np.full(841, 1500.0), np.radians(-35.0), np.radians(1 / 12))

    def stamped(counter, k, late=0.0):
        t = t0 + k * period_us * 1e-6
        return StampedScan(scan, t + late, t + 0.002, counter, counter, 10_000 + k * period_us, 0)

    # counters wrap after 65535; 0 never comes; 1 comes twice; 2 is stamped after it arrived
    scans = [stamped(65534, 0), stamped(65535, 1), stamped(1, 3), stamped(1, 3), stamped(2, 4, late=0.01),
             stamped(3, 5)]
    T = np.eye(4)
    poses = [StampedPose(T, 1.0, 0.0, t0), StampedPose(T, 1.0, None, None), StampedPose(T, 1.0, 0.0, t0),
             StampedPose(T, 1.0, 0.0, t0 + 0.004)]
    feed = _Feed([ScanBatch(scans[:3], 0), ScanBatch(scans[3:], 2)],
                 [ScanBatch(poses[:2], 0), ScanBatch(poses[2:], 1)],
                 ({"clock_not_ready": 5}, {"clock_not_ready": 7}))
    writer = SweepWriter.create(tmp_path / "s", {"target": {"kind": "none"}})
    job = _Job("swp-x", tmp_path / "s", np.stack([T, T]), ("from", "to"), SweepOptions(), writer, runner=None)
    rec = _Recorder(job, feed, feed, on_error=None)
    rec.drain()
    rec.drain()
    writer.close()
    assert job.counts.to_json() == SweepCounts(
        scans=4, poses=2, scans_missed=2, poses_dropped={"unstamped": 1, "not_increasing": 1, "buffer_full": 1},
        scans_dropped={"not_increasing": 1, "stamp_after_arrival": 1, "buffer_full": 2},
        unstamped={"clock_not_ready": 2}).to_json()
    sweep = read_sweep(tmp_path / "s")
    assert [s.index for s in sweep.scans] == [0, 1, 3, 5]  # the unwrapped counter from the first scan
    assert [s.scan_stamp_s for s in sweep.scans] == [scans[k].scan_stamp_s for k in (0, 1, 2, 5)]
    # beam 0 to 1: the 1/12 deg step's share of the 1667 us the device clock measured a scan to take
    assert sweep.scans[-1].beam_dt_s == pytest.approx(period_us * 1e-6 / 360 / 12, rel=1e-12)
    assert sweep.scans[0].beam_dt_s == 0.0  # no period known yet
    assert sweep.pose_stamps_s.tolist() == [t0, t0 + 0.004]


# ------------------------------------------------------------------------------ unknown ids


def test_an_unknown_sweep_is_404_on_every_route(cell):
    client, _, _ = cell
    for method, path in (("GET", ""), ("GET", "/events"), ("GET", "/cloud"), ("POST", "/locate"),
                         ("GET", "/picture.png"), ("POST", "/abort")):
        r = client.request(method, f"/v1/sweeps/swp-nope{path}", headers=H["operate"])
        assert r.status_code == 404 and "swp-nope" in r.json()["detail"], (method, path, r.text)


# ------------------------------------------------------------------------------ locate on a nozzle


def _register(app, tmp_path, sim, sweep_id) -> str:
    """A simulated sweep written to a directory and registered in the service's store as done."""
    directory = write_sim_sweep(tmp_path / sweep_id, sim)
    counts = {"scans": len(sim.scans), "poses": int(sim.pose_stamps_s.size)}
    app.state.store.add_sweep(sweep_id, directory, "done", counts, read_sweep(directory).meta)
    return sweep_id


def test_locate_finds_the_nozzle_of_a_simulated_sweep_and_refuses_a_cloud_without_one(cell, tmp_path):
    client, app, _ = cell
    # the paper's nozzle, two 160 mm passes at 250 mm/s, 600 scans/s, the scanner clock 6 ms behind
    nozzle = simulate_sweep(np.random.default_rng(4), target="nozzle", speed_mm_s=250.0, sweep_mm=160.0,
                            time_offset_s=0.006)
    corner = simulate_sweep(np.random.default_rng(5), target="inner-corner", rate_hz=100.0)
    _register(app, tmp_path, nozzle, "swp-nozzle")
    _register(app, tmp_path, corner, "swp-corner")
    truth = read_sweep(tmp_path / "swp-nozzle").truth
    cal_id = _activate(app, truth["T_tool_lidar"], tmp_path)
    centre = np.array(truth["center_mm"])

    r = client.post("/v1/sweeps/swp-nozzle/locate", json={"time_offset_ms": 6.0}, headers=H["operate"])
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration_id"] == cal_id and out["time_offset_source"] == "given" and out["time_offset_ms"] == 6.0
    assert out["pose_source"] == "stream"
    err = np.linalg.norm(np.array(out["center_mm"]) - centre)
    assert err < 0.05, (err, out)  # mm; measured 0.006 mm with the true offset and calibration

    # the offset estimated from the two directions of motion (cellcal.timeoffset), as the default
    out = client.post("/v1/sweeps/swp-nozzle/locate", json={}, headers=H["operate"]).json()
    assert out["time_offset_source"] == "auto" and out["time_offset_sd_ms"] is not None, out
    assert abs(out["time_offset_ms"] - 6.0) < 0.5, out  # ms, issue 12's bound; measured 0.03 ms off
    err = np.linalg.norm(np.array(out["center_mm"]) - centre)
    assert err < 0.5, (err, out)  # mm, issue 12's bound; measured 0.006 mm
    hits = ESTIMATES.hits
    r = client.get("/v1/sweeps/swp-nozzle/cloud", headers=H["read"])  # auto by default
    assert ESTIMATES.hits == hits + 1  # the estimate of the same files and calibration, not a new one
    assert r.status_code == 200 and r.headers["X-Cellcal-Time-Offset-Source"] == "auto"
    assert float(r.headers["X-Cellcal-Time-Offset-Ms"]) == pytest.approx(out["time_offset_ms"], abs=1e-9)
    assert float(r.headers["X-Cellcal-Time-Offset-Sd-Ms"]) == pytest.approx(out["time_offset_sd_ms"], abs=1e-9)

    r = client.post("/v1/sweeps/swp-corner/locate", json={"diameter_mm": 120.0, "time_offset_ms": 0.0},
                    headers=H["operate"])
    assert r.status_code == 422 and "no nozzle" in r.json()["detail"], r.text
    assert "(the cloud holds " in r.json()["detail"] and " scans" in r.json()["detail"], r.text  # what it was made of
    r = client.post("/v1/sweeps/swp-corner/locate", json={}, headers=H["operate"])
    assert r.status_code == 422 and "diameter_mm" in r.json()["detail"], r.text

    r = client.get("/v1/sweeps/swp-nozzle/picture.png", params={"time_offset_ms": "6"}, headers=H["read"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n" and len(r.content) > 10_000
