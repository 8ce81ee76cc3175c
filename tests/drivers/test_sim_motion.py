"""The simulated arm both controller fakes move (drivers/sim/motion.py), on a fake clock."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.geometry import make_T, rotation_error_deg
from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion
from drivers.sim.scanner import FakeLMS4121R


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


def test_scanner_link_moves_the_fake_scanners_pose_and_survives_a_missing_scanner():
    with FakeLMS4121R(port=0, control_port=0) as fake:
        link = ScannerLink(*fake.control_address)
        assert link.push(T_B, force=True)
        assert np.array_equal(fake._pose, T_B)
        assert not link.push(T_A)  # inside min_interval_s: rate-limited, not sent
        addr = fake.control_address
        link.close()
    dead = ScannerLink(*addr, timeout_s=0.5)
    assert not dead.push(T_A, force=True) and dead.failures == 1  # no scanner: counted, no raise
