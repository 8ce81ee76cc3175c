"""Sweeps on an ABB without EGM (api/sweeps.py, planned motion): the service's real drivers
(drivers/abb/robot.py over RWS, drivers/sick/device.py over CoLa-B) against the protocol fakes
run in this process (drivers/sim/abb_controller.py FakeIRC5 without EGM, drivers/sim/scanner.py
FakeLMS4121R with the simulated cell's nozzle, its hidden clock offset and jitter), the arm's
trajectory told to the scanner fake over its control port. No pose stream: each pass's start is
measured from RWS position reads and checked against the fake's motion log
(drivers/sim/motion.py MotionLog); the nozzle is located in the cloud of the planned poses."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np
import pytest
from test_sweeps import H, _activate, _ended, _keyring, _pose

from waiting import wait_until

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from api.app import create_app
from api.settings import settings_from_dict
from api.simcell import CLOCK_JITTER_S, TRUE_CLOCK_OFFSET_S, TRUE_T_TOOL_LIDAR, cell_nozzle, cell_settings_dict
from api.sweeps import DEFAULT_ACCEL_MM_S2, SweepOptions
from cellcal.errors import CalibrationError
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.motionfit import cruise_guard_mm
from cellcal.sweep import read_sweep
from cellcal.trajectory import track_of
from drivers.sim.abb_controller import FakeIRC5
from drivers.sim.scanner import FakeLMS4121R
from drivers.sim.truth import load_jsonl

SPEED = 80.0  # mm/s, the paper's
# The scanner fake casts every moving scan on its own in this process, beside the service: at its
# native 600 Hz a loaded 2-core host refuses many views (counted, never sent stale).
RATE_HZ = 100.0
DEADLINE_S = 120.0  # s; the scanner's clock map is fitted in a few, generous for a busy host


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """(client, app, fake robot, motion log path, tmp dir), shared by the tests below."""
    tmp_path = tmp_path_factory.mktemp("planned")
    with abb_without_egm(tmp_path) as made:
        yield (*made, tmp_path)


@contextlib.contextmanager
def abb_without_egm(tmp_path, *, robot: dict | None = None):
    """(client, app, fake robot, motion log path): the service on the fakes above; ``robot``:
    [robot] settings over the cell's."""
    scene, waypoints = cell_nozzle()
    log = tmp_path / "robot-motion.jsonl"
    with FakeLMS4121R(port=0, control_port=0, rate_hz=RATE_HZ, noise_mm=2.0, seed=3, nozzle=scene,
                      clock_offset_s=TRUE_CLOCK_OFFSET_S, clock_jitter_s=CLOCK_JITTER_S) as scanner, \
            FakeIRC5(rws_port=0, egm_port=None, scanner_control=scanner.control_address, rapid_running=True,
                     T_home=waypoints[0], motion_log=str(log)) as irc5:
        raw = cell_settings_dict("abb", "127.0.0.1", scanner.address, rws_port=irc5.rws_address[1], egm_port=None)
        raw["robot"].update(robot or {})
        raw["service"] = {"data_dir": str(tmp_path / "data")}
        app = create_app(settings_from_dict(raw), keyring=_keyring())
        with TestClient(app) as client:
            scn = app.state.devices.scanner()
            wait_until(lambda: scn.clock.ready, DEADLINE_S, "the scanner's clock map is fitted")
            yield client, app, irc5, log


def _sweep(client, to=None, **over) -> dict:
    scene, waypoints = cell_nozzle()
    body = {"from": _pose(waypoints[0]), "to": _pose(waypoints[1] if to is None else to), "speed_mm_s": SPEED,
            "passes": 2,
            "target": {"kind": "nozzle", "diameter_mm": scene.diameter_mm}, **over}
    r = client.post("/v1/sweeps", json=body, headers=H["operate"])
    assert r.status_code == 201, r.text
    return _ended(client, r.json()["id"])


def _true_starts_mono(log, skip: int = 0) -> list[float]:
    """The start (CLOCK_MONOTONIC, s) of every move the fake's arm made after its first ``skip``
    segments, in order (its motion log)."""
    return [row["segment"]["profile"]["t0"] for row in load_jsonl(log)[skip:] if row["segment"].get("profile")]


def test_an_abb_without_egm_sweeps_with_planned_poses_whose_starts_are_measured_and_locates_the_nozzle(cell):
    client, app, _irc5, log, tmp_path = cell
    n_log = len(load_jsonl(log))
    s = _sweep(client)
    assert s["state"] == "done", s
    assert s["pose_source"] == "planned" and s["poses"] == 0 and s["passes_done"] == 2, s
    starts = s["pass_starts"]
    assert [p["pass"] for p in starts] == [1, 2] and all(p["reason"] == "" for p in starts), starts

    # each start against the fake's truth, on one clock (the driver's wall offset taken off)
    wall_minus_mono = app.state.devices.robot()._wall_minus_mono
    true = _true_starts_mono(log, n_log)
    assert len(true) == 2, true  # the approach to `from` is no move: the arm starts there
    for p, t in zip(starts, true, strict=True):
        err = p["start_s"] - wall_minus_mono - t
        assert p["start_sd_s"] * SPEED < SweepOptions().start_sd_max_mm, p
        assert abs(err) < 3.0 * p["start_sd_s"], (err, p)  # measured 0.01-0.2 ms (once 1.1) off, sd 0.7-1.6 ms
        assert p["lo_s"] - wall_minus_mono <= t <= p["hi_s"] - wall_minus_mono, (t, p)

    sweep = read_sweep(s["directory"])
    motion = sweep.meta["motion"]
    assert motion["source"] == "planned" and motion["accel_source"] == "assumed", motion
    assert [p["start_s"] for p in motion["passes"]] == [p["start_s"] for p in starts]
    guard = cruise_guard_mm(SPEED, DEFAULT_ACCEL_MM_S2)
    assert all(seg.ramp_mm == pytest.approx(guard) for seg in sweep.planned_motion)
    assert track_of(sweep).pose_source == "planned"
    # the acceleration is assumed: the scans in each pass's ramps get no pose, and say so
    assert s["scans_without_pose"].get("ramp", 0) > 0, s["scans_without_pose"]

    _activate(app, TRUE_T_TOOL_LIDAR, tmp_path)
    r = client.post(f"/v1/sweeps/{s['id']}/locate", json={}, headers=H["operate"])
    assert r.status_code == 200, r.text
    out = r.json()
    # a busy host thins the fake's scans (views refused, counted as missed), and a thinned sweep may
    # leave the offset unresolved (then 0 is used, and the centre's sd says how blurred it is)
    assert out["pose_source"] == "planned" and out["time_offset_source"] in ("auto", "auto-unresolved"), out
    scene, _ = cell_nozzle()
    err = np.array(out["center_mm"]) - scene.truth()["center_mm"]
    # Along the motion (base x) the passes' start errors e1, e2 shift the cloud by v (e2 - e1) / 2
    # once the auto offset has taken their mean: its sd joins the located centre's.
    sd = np.array(out["center_sd_mm"])
    sd[0] = np.hypot(sd[0], 0.5 * SPEED * np.hypot(starts[0]["start_sd_s"], starts[1]["start_sd_s"]))
    assert np.all(np.abs(err) < 3.0 * sd), (err, sd, out)
    assert np.linalg.norm(err) < 0.5, (err, out)  # mm, issue 12's bound; measured 0.003-0.034 mm (load 5-12)


def test_a_pass_the_speed_override_slowed_is_no_segment_and_its_scans_get_no_pose(cell, monkeypatch):
    client, app, irc5, log, _ = cell
    scene, waypoints = cell_nozzle()
    half = waypoints[0].copy()
    half[0, 3] += 150.0
    m0 = irc5.counters["move"]  # the approach is one command, pass 1 the next, pass 2 the one after
    begin = irc5._begin_command_locked

    def overridden(seq):
        # the override at the pendant is 50 % when pass 2 starts and 100 % otherwise: pass 2 runs at
        # 40 mm/s while the plan says 80, and its reads contradict the plan (set as the controller
        # takes the command, so no thread of this test races the sweep)
        irc5.speedratio = 50 if irc5.counters["move"] == m0 + 2 else 100
        begin(seq)

    monkeypatch.setattr(irc5, "_begin_command_locked", overridden)
    try:
        s = _sweep(client, to=half, passes=3)
    finally:
        monkeypatch.undo()
        irc5.speedratio = 100
    assert s["state"] == "done", s
    assert [p["reason"] for p in s["pass_starts"]] == ["", "inconsistent", ""], s["pass_starts"]
    sweep = read_sweep(s["directory"])
    plan = sweep.planned_motion
    assert len(plan) == 2 and not plan[0].after_gap and plan[1].after_gap, plan
    # pass 2's scans (and the standing around it) have no pose, counted as the gap, never guessed
    track = track_of(sweep)
    stamps = sweep.scan_stamps_s()
    pass2 = (stamps > track.span_s[0] + 2.0) & (stamps < plan[1].start_s)
    assert np.count_nonzero(pass2) > 50 and np.all(track.at(stamps[pass2]).reason != ""), np.count_nonzero(pass2)
    assert s["scans_without_pose"].get("gap", 0) >= np.count_nonzero(track.at(stamps).reason == "gap") > 50, s


def test_a_sweep_with_no_pass_measured_fails_with_its_data_kept(cell):
    client, app, irc5, log, _ = cell
    irc5.speedratio = 50
    try:
        s = _sweep(client, passes=1)
    finally:
        irc5.speedratio = 100
    assert s["state"] == "failed" and "no pass's start could be measured (pass 1: inconsistent)" in s["reason"], s
    sweep = read_sweep(s["directory"])
    assert len(sweep.scans) == s["scans"] > 100 and s["scans_without_pose"] == {"no_planned_motion": s["scans"]}, s
    assert sweep.planned_motion is None and sweep.meta["motion"]["passes"][0]["reason"] == "inconsistent"
    with pytest.raises(CalibrationError, match="no planned motion"):
        track_of(sweep)
    # a failed sweep stops the program (api/sweeps.py): armed again for what follows
    r = client.post("/v1/devices/robot/arm", headers=H["admin"])
    assert r.status_code == 200 and r.json()["armed"], r.text


# Tolerances about 3x the worst of three runs (seed 3 plan, 100 Hz with a third to half of the views
# refused, load 12-20): 0.021-0.040 deg, 0.37-1.56 mm, its sd 0.16 mm on x (once 0.21 deg with
# starts' sd to 3 ms at load 15, within the sd-grown tolerance below). The pass starts'
# errors (measured up to 2.7 ms on such a host, each within its sd of 1-3 ms) are not in the
# solve's uncertainty (api/sweep_campaigns.py): with the true starts the same data give 0.32 mm,
# and with the ramps kept too 0.16 mm. A sweep over EGM gets 0.06-0.13 mm (tests/e2e).
CAMPAIGN_ROT_TOL_DEG = 0.12
CAMPAIGN_TRANS_TOL_MM = 4.5


def test_a_sweep_campaign_on_an_abb_without_egm_runs_on_planned_poses_and_is_not_trusted(cell):
    client, app, _irc5, _log, _ = cell
    r = client.post("/v1/plans", json={"mode": "sweep", "segments": 6, "length_mm": 100.0, "seed": 3},
                    headers=H["operate"])
    assert r.status_code == 201, r.text
    r = client.post("/v1/campaigns/run", json={"plan_id": r.json()["id"], "mode": "sweep"}, headers=H["operate"])
    assert r.status_code == 201, r.text
    s = _ended(client, r.json()["id"])
    assert s["pose_source"] == "planned" and s["passes_done"] == 6 and len(s["pass_starts"]) == 6, s
    bound = SweepOptions().start_sd_max_mm
    measured = [p for p in s["pass_starts"] if not p["reason"]]
    # a pass is a segment with its sd within the bound, or refused because the reads could not tell
    # its start (on a host so busy that few RWS reads came back, or none quickly): never guessed.
    # Reads that contradict the plan ("inconsistent") would mean the plan is not the motion.
    assert all(p["start_sd_s"] * 120.0 <= bound for p in measured), measured
    assert all(p["reason"] == "few_cruise_polls" or f"above {bound:g} mm" in p["reason"]
               for p in s["pass_starts"] if p["reason"]), s["pass_starts"]
    plan = read_sweep(s["directory"]).planned_motion or ()
    assert len(plan) == len(measured) and s["state"] == ("done" if measured else "failed"), s
    if len(measured) < 4:
        return
    r = client.post(f"/v1/campaigns/{s['id']}/calibrate", json={}, headers=H["operate"])
    # Stored but refused: an error in a pass's start moves its points along its motion, a pose
    # error the uncertainty does not include (measured at load 12-20: 0.4-1.6 mm off where the
    # sd said 0.16 mm), so a calibration on planned poses is never trusted.
    assert r.status_code == 422 and "planned poses" in r.json()["detail"] and "EGM" in r.json()["detail"], r.text
    cal = client.get(r.json()["url"], headers=H["read"]).json()
    assert not cal["trusted"] and cal["untrusted_reason"] == r.json()["detail"]
    assert client.post(f"/v1/calibrations/{cal['id']}/activate", headers=H["admin"]).status_code in (409, 422)
    T = np.asarray(cal["T_tool_lidar"]["matrix"])
    rot, trans = rotation_error_deg(T, TRUE_T_TOOL_LIDAR), translation_error_mm(T, TRUE_T_TOOL_LIDAR)
    # the estimate is still near: the starts' errors move the segments along their lines by up to
    # v sd sqrt(3), which tilts the fitted mount by about that over a 100 mm segment
    along_mm = 120.0 * max(p["start_sd_s"] for p in measured) * np.sqrt(3.0)
    rot_tol = CAMPAIGN_ROT_TOL_DEG + 3.0 * np.degrees(along_mm / 100.0)
    trans_tol = CAMPAIGN_TRANS_TOL_MM + 3.0 * along_mm
    assert rot < rot_tol and trans < trans_tol, (rot, rot_tol, trans, trans_tol, cal["result"])


class _NoEgmRobot:
    """What the sweep runner sees of an ABB without EGM before anything moves: a pose stream whose
    poses carry no measured time, and position reads that say when (drivers/abb/robot.py)."""

    def __init__(self):
        from drivers.base import ScanBuffer

        self.poses = ScanBuffer(8)
        self.reads = 0

    def start_stream(self):
        from drivers.base import StampedPose

        self.poses.put(StampedPose(np.eye(4), 1.0))

    def stop_stream(self):
        pass

    def bracketed_pose(self):
        self.reads += 1


@pytest.mark.parametrize("accel, configured", [(None, False), (1500.0, True)])
def test_the_configured_acceleration_is_the_plans_and_only_an_assumed_one_refuses_the_ramps(tmp_path, accel,
                                                                                              configured):
    from api.sweeps import SweepRunner

    raw = cell_settings_dict("abb", "127.0.0.1", ("127.0.0.1", 2112), rws_port=1, egm_port=None)
    if accel is not None:
        raw["robot"]["accel_mm_s2"] = accel
    runner = SweepRunner(None, None, None, settings_from_dict(raw), tmp_path)
    robot = _NoEgmRobot()
    plan = runner._start_stream(robot, SweepOptions())
    assert robot.reads == 1  # the reads a pass is timed by were tried before anything moves
    assert (plan.accel_mm_s2, plan.accel_configured) == (accel or DEFAULT_ACCEL_MM_S2, configured)
    assert plan.motion_json([])["accel_source"] == ("setting" if configured else "assumed")
    raw["robot"]["accel_mm_s2"] = 0.0
    with pytest.raises(ValueError, match="accel_mm_s2"):
        settings_from_dict(raw)
