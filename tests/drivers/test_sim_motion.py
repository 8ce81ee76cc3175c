"""The simulated arm both controller fakes move (drivers/sim/motion.py), on a fake clock."""

import json
import math
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.geometry import make_T, rotation_error_deg
from drivers.sim.motion import MotionSettings, ScannerLink, Segment, SimMotion
from drivers.sim.scanner import FakeLMS4121R

from waiting import wait_until


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


T_A = make_T(np.eye(3), [1000.0, 0.0, 500.0])
T_B = make_T(Rotation.from_euler("xyz", [0.3, -0.2, 0.1]).as_matrix(), [1300.0, 400.0, 450.0])


def _arm(**kw):
    clock = Clock()
    settled = []
    arm = SimMotion(T_A, MotionSettings(**kw), clock=clock, on_settled=settled.append)
    return arm, clock, settled


def test_move_takes_time_follows_the_line_and_lands_exactly():
    arm, clock, settled = _arm(max_speed_mm_s=250, accel_mm_s2=1000)
    duration = arm.start_move(T_B, 250)
    dist = np.linalg.norm(T_B[:3, 3] - T_A[:3, 3])  # 503 mm
    # Trapezoid: at least distance / speed plus the ramps (v / a).
    assert duration >= dist / 250 + 250 / 1000 - 1e-9
    prev = -1.0
    for t in np.linspace(0.0, duration, 21)[1:-1]:
        clock.t = t
        p = arm.pose()[:3, 3]
        u = np.dot(p - T_A[:3, 3], T_B[:3, 3] - T_A[:3, 3]) / dist**2
        # on the straight line (1e-9 mm off it) and monotone along it
        assert np.linalg.norm(T_A[:3, 3] + u * (T_B[:3, 3] - T_A[:3, 3]) - p) < 1e-9
        assert u > prev
        prev = u
        assert arm.moving()
        v, _ = arm.tcp_speed()
        assert np.linalg.norm(v) <= 250 + 1e-9  # never faster than the speed (mm/s)
    assert settled == []
    clock.t = duration + 1e-6
    assert not arm.moving()
    assert np.abs(arm.pose() - T_B).max() < 1e-9
    assert len(settled) == 1 and np.abs(settled[0] - T_B).max() < 1e-9


def test_rotation_limit_sets_the_pace_of_a_pure_rotation():
    arm, clock, _ = _arm(rot_speed_rad_s=math.radians(30), rot_accel_rad_s2=math.radians(120))
    T_rot = make_T(Rotation.from_euler("z", 60, degrees=True).as_matrix(), T_A[:3, 3])
    duration = arm.start_move(T_rot, 500)
    assert duration == pytest.approx(60 / 30 + 30 / 120, rel=1e-9)  # s
    clock.t = duration / 2
    assert rotation_error_deg(arm.pose()[:3, :3], T_A[:3, :3]) == pytest.approx(30.0, abs=1e-6)


def test_stop_decelerates_on_the_path_and_protective_stop_latches():
    arm, clock, settled = _arm(max_speed_mm_s=200, accel_mm_s2=400)
    arm.start_move(T_B, 200)
    clock.t = 1.0
    p_stop = arm.pose()[:3, 3]
    arm.stop()
    clock.t = 1.2
    assert arm.moving()  # a ramp, not a jump
    clock.t = 10.0
    p_end = arm.pose()[:3, 3]
    assert not arm.moving() and len(settled) == 1
    overshoot = np.linalg.norm(p_end - p_stop)
    assert 0 < overshoot <= 200**2 / (2 * 400) + 1e-9  # v^2 / 2a = 50 mm at most
    arm.trigger_protective_stop()
    with pytest.raises(RuntimeError, match="protective stop"):
        arm.start_move(T_A, 100)
    arm.clear_protective_stop()
    assert arm.start_move(T_A, 100) > 0


def test_reported_pose_noise_is_off_by_default_and_on_when_set():
    arm, _, _ = _arm()
    assert np.array_equal(arm.reported_pose(), arm.pose())
    noisy, _, _ = _arm(pose_noise_mm=0.5)
    d = np.linalg.norm(noisy.reported_pose()[:3, 3] - T_A[:3, 3])
    assert 0 < d < 5 * 0.5 * math.sqrt(3)  # mm


class LinkRecorder:
    """Stands in for ScannerLink: records what the arm tells the scanner, in order."""

    lead_s = 0.05
    heartbeat_s = 0.01

    def __init__(self):
        self.msgs = []

    def attach(self, seg):
        self.msgs.append(("trajectory", seg.to_dict()))

    def segment(self, seg):
        self.msgs.append(("segment", seg.to_dict()))

    def until(self, t):
        self.msgs.append(("until", t))


def test_segment_round_trip_evaluates_the_same_law_bit_for_bit():
    """The scanner fake rebuilds each segment from its JSON and evaluates the same code: the
    poses must be identical, not just close (its rest-view cache is keyed by the exact pose)."""
    arm, clock, _ = _arm(max_speed_mm_s=300, accel_mm_s2=900)
    duration = arm.start_move(T_B, 300)
    clock.t = 0.4 * duration
    arm.stop()
    seg = Segment.from_dict(json.loads(json.dumps(arm.segment())))
    for t in np.linspace(-0.5, 2 * duration, 57):
        assert np.array_equal(seg.pose_at(t)[0], arm.pose(t))
    assert seg.moving_at(0.2 * duration) and not seg.moving_at(2 * duration)


def test_a_command_takes_effect_at_the_promised_horizon_and_is_told_before_it():
    clock = Clock()
    link = LinkRecorder()
    arm = SimMotion(T_A, MotionSettings(), clock=clock, link=link)
    arm.heartbeat()  # promises "no change before 0.05 s"
    assert link.msgs[-1] == ("until", pytest.approx(0.05))
    clock.t = 0.005
    arm.heartbeat()  # less than heartbeat_s later: no new promise
    assert len(link.msgs) == 2
    arm.start_move(T_B, 500)
    kind, seg = link.msgs[-1]
    assert kind == "segment" and seg["t_start"] == pytest.approx(0.05)  # not 0.005: the promise holds
    assert np.array_equal(arm.pose(0.049), T_A) and arm.moving()  # still at rest, already "moving"
    clock.t = 0.3
    arm.heartbeat()
    assert link.msgs[-1] == ("until", pytest.approx(0.35))
    arm.stop()  # the stop, too, waits for the horizon and is told as a changed segment
    kind, seg = link.msgs[-1]
    assert kind == "segment" and seg["profile"]["stop_at"] == pytest.approx(0.35)
    # every segment start / stop is at or after every horizon told before it
    horizon = -math.inf
    for kind, m in link.msgs:
        if kind == "until":
            horizon = max(horizon, m)
        elif kind == "segment":
            assert m["t_start"] >= horizon - 1e-12 or m["profile"]["stop_at"] >= horizon - 1e-12


def test_motion_log_records_each_segment_with_its_times_and_poses(tmp_path):
    path = tmp_path / "motion.jsonl"
    clock = Clock()
    arm = SimMotion(T_A, MotionSettings(), clock=clock, motion_log=str(path))
    d1 = arm.start_move(T_B, 500)
    clock.t = d1 / 2
    d2 = arm.start_move(T_A, 500)  # replaces the first from where it is
    clock.t = d1 / 2 + d2 + 0.1
    assert not arm.moving()
    arm.close()
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r.get("replaced", False) for r in rows] == [True, False]
    assert rows[0]["start_mono"] == 0.0 and rows[0]["end_mono"] == pytest.approx(d1 / 2, abs=1e-6)
    assert rows[1]["start_mono"] == pytest.approx(d1 / 2, abs=1e-6)
    assert rows[1]["end_mono"] == pytest.approx(d1 / 2 + d2, abs=1e-6)
    assert np.allclose(rows[0]["T_end"], rows[1]["T_start"], atol=1e-6)  # continuous
    assert np.allclose(rows[1]["T_end"], T_A, atol=1e-6)
    # wall and monotonic differ by one offset
    offs = [r["start_s"] - r["start_mono"] for r in rows] + [r["end_s"] - r["end_mono"] for r in rows]
    assert max(offs) - min(offs) < 1e-5


def test_scanner_link_tells_the_fake_scanner_the_trajectory_and_survives_a_missing_scanner():
    with FakeLMS4121R(port=0, control_port=0) as fake:
        link = ScannerLink(*fake.control_address)
        arm = SimMotion(T_A, MotionSettings(max_speed_mm_s=200, accel_mm_s2=800), link=link)
        arm.heartbeat()
        assert link.wait_idle(10.0)  # connected: the scanner knows the arm from now on
        arm.start_move(T_B, 200)
        t_end = arm._seg.end_time()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < min(deadline, t_end + 0.2):
            arm.heartbeat()
            time.sleep(0.005)
        arm.heartbeat()
        assert link.wait_idle(10.0)
        # the scanner evaluates the arm's own law: the same pose at any time it knows
        for t in np.linspace(arm._seg.t_start - 0.04, t_end + 0.1, 23):
            assert np.array_equal(fake.pose_at(t), arm.pose(t))
        assert fake.pose_at(time.monotonic() + 5.0) is None  # past the horizon: not known yet
        assert link.failures == 0 and link.refused == 0 and link.acknowledged >= 2
        addr = fake.control_address
        link.close()
    dead = ScannerLink(*addr, timeout_s=0.5, retry_s=0.05)
    arm = SimMotion(T_A, MotionSettings(), link=dead)
    arm.start_move(T_B, 500)  # the arm moves without its scanner: counted, no raise
    wait_until(lambda: dead.failures > 0, 10.0, "the failed push counted")
    assert dead.failures >= 1 and arm.moving()
    dead.close()


def test_the_motion_log_tells_how_late_pose_stamps_are(tmp_path):
    from drivers.sim.motion import MotionLog, Profile
    from drivers.sim.truth import load_jsonl, pose_stamp_lag_s

    T0 = make_T(np.eye(3), [1000.0, 0.0, 500.0])
    T1 = make_T(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [1000.0, 120.0, 500.0])
    seg = Segment(1, T0, T1, Profile(100.0, 120.0 / 120.0, 2000.0 / 120.0))  # 120 mm at 120 mm/s
    log = MotionLog(str(tmp_path / "motion.jsonl"))
    log.write(seg, seg.end_time(), seg.end_pose())
    log.close()
    rows = load_jsonl(tmp_path / "motion.jsonl")
    wall_minus_mono = rows[0]["start_s"] - rows[0]["start_mono"]
    true_mono = np.arange(100.0, seg.end_time(), 0.004)  # a pose every 4 ms, as EGM streams them
    xyz = np.array([seg.pose_at(t)[0][:3, 3] for t in true_mono])
    lag = 1.3e-3 + 0.2e-3 * np.sin(np.arange(true_mono.size))  # s: stamps late by 1.1-1.5 ms
    got = pose_stamp_lag_s(true_mono + wall_minus_mono + lag, xyz, rows)
    cruise = [seg.pose_at(t + lg)[1] >= 0.5 * seg.profile.v for t, lg in zip(true_mono, lag)]
    assert got.size == int(np.sum(cruise)) >= 200
    # s: the log's 1 us rounding of start_s / start_mono
    np.testing.assert_allclose(got, lag[cruise], atol=2e-6)


def test_the_send_log_tells_how_late_scan_stamps_are():
    from drivers.sim.truth import scan_stamp_lag_s

    measured = 1.8e9 + np.arange(600) / 600.0  # host wall s: a scan's true first shot, 600 Hz
    rows = [{"measured_s": float(m)} for m in measured]
    jitter = np.random.default_rng(4).normal(0.0, 50e-6, 300)  # s
    stamps = measured[::2] - 0.006 + 20e-6 + jitter  # every other scan sent, stamped 6 ms early
    lag = scan_stamp_lag_s(stamps, rows, 0.006)
    assert lag.size == 300
    np.testing.assert_allclose(lag, 20e-6 + jitter, atol=1e-6)  # s: float round-off at 1.8e9 s (2.4e-7)
    assert scan_stamp_lag_s(stamps, rows, 0.0).size == 0  # 6 ms off: no scan matches
