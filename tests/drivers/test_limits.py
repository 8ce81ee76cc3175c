"""Motion limits: refused before anything moves, with the limit and the excess named."""

import json

import numpy as np
import pytest

from cellcal.geometry import exp_so3, make_T
from cellcal.limits import MotionLimits
from drivers.errors import DriverError, MotionRefused
from drivers.limits import check_move

LIM = MotionLimits([0, -500, 0], [1500, 500, 1200], speed_cap_mm_s=250.0, reference_R=np.eye(3), max_rotation_deg=45)


def test_inside_everything_is_allowed():
    check_move(LIM, make_T(exp_so3([0, 0, np.radians(30)]), [700, 0, 600]), 100.0)
    assert LIM.problems(make_T(np.eye(3), [0, -500, 0]), 250.0) == []  # the box and the cap are inclusive


@pytest.mark.parametrize(
    "T, speed, words",
    [
        (make_T(np.eye(3), [1600, 0, 600]), 100, "x 1600.0 mm is 100.0 mm above the workspace box"),
        (make_T(np.eye(3), [700, -510, 600]), 100, "y -510.0 mm is 10.0 mm below"),
        (make_T(exp_so3([np.radians(60), 0, 0]), [700, 0, 600]), 100, "orientation 60.0 deg from the reference exceeds the limit of 45 deg"),
        (make_T(np.eye(3), [700, 0, 600]), 300, "speed 300 mm/s exceeds the cap of 250 mm/s"),
        (make_T(np.eye(3), [700, 0, 600]), -1, "must be a positive number"),
        (np.full((4, 4), np.nan), 100, "not a finite 4 x 4 pose"),
    ],
)
def test_each_limit_is_named(T, speed, words):
    with pytest.raises(MotionRefused, match="move refused: ") as e:
        check_move(LIM, T, speed)
    assert words in str(e.value)
    assert isinstance(e.value, DriverError)


def test_every_broken_limit_is_listed_at_once():
    p = LIM.problems(make_T(exp_so3([0, np.radians(90), 0]), [-10, 600, 600]), 1000)
    assert len(p) == 4  # x, y, orientation, speed


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="must be below max"):
        MotionLimits([0, 0, 0], [0, 1, 1], 100)
    with pytest.raises(ValueError, match="speed cap"):
        MotionLimits([0, 0, 0], [1, 1, 1], 0)
    with pytest.raises(ValueError, match="max_rotation_deg"):
        MotionLimits([0, 0, 0], [1, 1, 1], 10, max_rotation_deg=0)


def test_limits_round_trip_through_json_and_refuse_a_reference_that_is_not_a_rotation():
    back = MotionLimits.from_json(json.loads(json.dumps(LIM.to_json())))
    T = make_T(exp_so3([0, np.radians(50), 0]), [1600, 0, 600])
    assert back.problems(T, 300.0) == LIM.problems(T, 300.0) and len(back.problems(T, 300.0)) == 3
    with pytest.raises(ValueError, match="reference_R must be a \\(3, 3\\) rotation"):
        MotionLimits([0, 0, 0], [1, 1, 1], 10, reference_R=2 * np.eye(3))
    with pytest.raises(ValueError, match="missing field 'speed_cap_mm_s'"):
        MotionLimits.from_json({"workspace_min_mm": [0, 0, 0], "workspace_max_mm": [1, 1, 1]})
    # a speed that is not a number is a broken limit, not a crash
    assert LIM.problems(make_T(np.eye(3), [700, 0, 600]), "fast") == ["speed 'fast' mm/s must be a positive number"]


def test_a_stack_is_judged_pose_by_pose_as_the_driver_judges_one():
    rng = np.random.default_rng(4)
    T = np.array([make_T(exp_so3(rng.normal(size=3) * np.radians(30)), rng.uniform([-200, -700, -200], [1700, 700, 1400]))
                  for _ in range(300)])
    box, orient = LIM.allowed(T)
    assert 30 < (box & orient).sum() < 270  # both kinds of pose are present
    for k in range(len(T)):
        assert (LIM.pose_problems(T[k]) == []) == (box[k] and orient[k])


def _robot(armed=True, connected=True, fault=None):
    """A robot whose brand part only records the moves it was handed (a test double of the
    base class's contract, not a device fake)."""
    from drivers.base import Robot, RobotState, StampedPose

    class R(Robot):
        moved = []

        def connect(self, timeout_s=None):
            pass

        def close(self):
            pass

        def state(self):
            return RobotState(connected=connected, armed=armed, moving=False, fault=fault)

        def pose(self, timeout_s=None):
            return StampedPose(np.eye(4), 0.0)

        def stop(self):
            pass

        def start_stream(self, timeout_s=None):
            pass

        def stop_stream(self):
            pass

        def _move_to(self, T, speed, timeout_s):
            self.moved.append(T)
            return StampedPose(T, 0.0)

    return R(LIM)


def test_robot_moves_only_when_armed_and_within_limits():
    ok = make_T(np.eye(3), [700, 0, 600])
    r = _robot()
    assert r.move_to(ok, 100, 5.0).T_base_tool is ok and len(r.moved) == 1
    for robot, words in ((_robot(armed=False), "not armed"), (_robot(connected=False), "not connected"),
                         (_robot(fault="protective stop"), "protective stop")):
        with pytest.raises(MotionRefused, match=words):
            robot.move_to(ok, 100, 5.0)
        assert robot.moved == []  # refused before anything moved
    r = _robot()
    with pytest.raises(MotionRefused, match="above the workspace box"):
        r.move_to(make_T(np.eye(3), [2000, 0, 600]), 100, 5.0)
    with pytest.raises(MotionRefused, match="timeout"):
        r.move_to(ok, 100, 0)
    assert r.moved == []
