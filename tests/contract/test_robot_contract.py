"""The Robot contract (drivers/base.py), one suite run against every implementation: the
in-process SimRobot, AbbRobot on the ABB fake and UrRobot on the UR fake (conftest.py).

What every robot promises: connect gives the true pose and close is idempotent; moves land on
their targets; an unsafe move (outside the limits, too fast, robot not armed) is refused before
anything reaches the controller; the pose stream shows the motion; stop() ends a move short of
its target with an error and the arm stands still; a protective stop ends the move and leaves
the robot faulted and not armed until it is cleared and armed again; a lost link ends the move
with DriverConnectionError and connecting again works; a pose that stopped advancing is
refused, never returned.

Nothing races the host's clock: faults are injected when the controller reports the arm
moving, waits poll a condition up to a wide bound, and intervals are read on the controller's
clock. Link loss is detected within 1 s by each driver's own supervision (ABB: RWS requests of
0.5 s and EGM silence of 0.8 s; UR: a pose stale for 0.5 s or a request unanswered for 0.5 s;
sim: at once); a fault here lasts far longer than that, and the move's own deadline is MOVE_S,
so a move that ends with DriverConnectionError while the fault lasts was ended by that
supervision and not by its deadline, a landing or a reconnect by the library.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from cellcal.geometry import exp_so3, make_T, rotation_error_deg, translation_error_mm
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
    MotionRefused,
)

from backends import MOVE_S, WAIT_S, attempt
from waiting import When, wait_until

# mm / deg: the fakes' and the sim's arms land exactly (pose noise off); the drivers' arrival
# checks are 0.5 mm (UR), 1 mm (ABB), 0.01 mm (sim), so this is the landing, not that check.
LAND_MM = 0.01
LAND_DEG = 0.001
# s: a "down" or "stall" fault; well beyond every driver's 1 s detection bound.
FAULT_S = 2.0


def _shifted(T, dxyz_mm, rotvec_rad=(0.0, 0.0, 0.0)):
    return make_T(T[:3, :3] @ exp_so3(np.asarray(rotvec_rad, dtype=float)), T[:3, 3] + np.asarray(dxyz_mm, dtype=float))


def _away(backend, T0, mm: float = 1.0) -> bool:
    st = backend.status()
    return st["moving"] and translation_error_mm(st["pose"], T0) > mm


def test_connect_gives_the_true_pose_and_close_is_idempotent(backend):
    r = backend.open()
    assert not r.state().connected
    with pytest.raises(DriverError):
        r.pose()
    wait_until(lambda: attempt(lambda: r.connect() or True), WAIT_S * 2, "connect", poll_s=0.1)
    try:
        st = r.state()
        assert st.connected and st.fault is None and not st.moving
        p = r.pose()
        T_true = backend.status()["pose"]
        assert translation_error_mm(p.T_base_tool, T_true) < LAND_MM  # mm
        assert rotation_error_deg(p.T_base_tool, T_true) < LAND_DEG  # deg
        assert p.host_stamp_s > 0
    finally:
        r.close()
    r.close()
    assert not r.state().connected
    with pytest.raises(DriverError):
        r.pose()


def test_moves_land_on_their_targets(backend, robot):
    rng = np.random.default_rng(5)
    home = robot.pose().T_base_tool
    before = backend.status()["moves_started"]
    targets = [_shifted(home, rng.uniform(-60.0, 60.0, 3), rng.uniform(-0.05, 0.05, 3)) for _ in range(4)]
    for k, T in enumerate(targets):
        got = robot.move_to(T, 400.0, MOVE_S).T_base_tool
        assert translation_error_mm(got, T) < LAND_MM, k  # mm
        assert rotation_error_deg(got, T) < LAND_DEG, k  # deg
        T_true = backend.status()["pose"]  # the controller's own arm agrees
        assert translation_error_mm(T_true, T) < LAND_MM and rotation_error_deg(T_true, T) < LAND_DEG, k
        assert not robot.state().moving
    assert backend.status()["moves_started"] == before + len(targets)
    robot.move_to(home, 400.0, MOVE_S)


def test_unsafe_moves_are_refused_before_anything_reaches_the_controller(backend, robot):
    home = robot.pose().T_base_tool
    before = backend.status()["moves_started"]
    outside = _shifted(home, [0.0, 0.0, 0.0])
    outside[0, 3] = backend.limits.workspace_max_mm[0] + 50.0
    with pytest.raises(MotionRefused, match="above the workspace box"):
        robot.move_to(outside, 100.0, MOVE_S)
    with pytest.raises(MotionRefused, match="exceeds the cap"):
        robot.move_to(home, 2.0 * backend.limits.speed_cap_mm_s, MOVE_S)
    backend.disarm(robot)
    wait_until(lambda: attempt(lambda: not robot.state().armed), WAIT_S, "not armed after the pendant's stop")
    with pytest.raises(MotionRefused, match="not armed"):
        robot.move_to(home, 100.0, MOVE_S)
    assert backend.status()["moves_started"] == before  # nothing moved, nothing was started
    st = robot.arm()  # armed again remotely, and arming moves nothing
    assert st.armed and backend.status()["moves_started"] == before
    robot.move_to(_shifted(home, [10.0, 0.0, 0.0]), 100.0, MOVE_S)
    robot.move_to(home, 100.0, MOVE_S)


def test_the_pose_stream_shows_the_motion(robot):
    T0 = robot.pose().T_base_tool
    T1 = _shifted(T0, [80.0, -40.0, 30.0])
    robot.poses.clear()
    robot.start_stream(timeout_s=WAIT_S)
    try:
        settled = robot.move_to(T1, 50.0, MOVE_S)  # ~2 s on the way: a starved stream still shows it
        poses = []

        def caught_up():  # the stream has its own path: until it carried a pose at the target
            poses.extend(robot.poses.take().scans)
            return poses and translation_error_mm(poses[-1].T_base_tool, settled.T_base_tool) < LAND_MM

        wait_until(caught_up, WAIT_S, "the stream at the settled pose")
    finally:
        robot.stop_stream()
    host = np.array([p.host_stamp_s for p in poses])
    assert np.all(np.diff(host) >= 0)  # s: in the order they came
    measured = [p.measured_stamp_s for p in poses if p.measured_stamp_s is not None]
    if measured:  # a controller clock (EGM, RTDE, sim): when the pose was measured, not after receipt
        assert len(measured) == len(poses) and np.all(np.diff(measured) > 0)
        assert all(p.measured_stamp_s <= p.host_stamp_s + 1e-3 for p in poses)  # s
    d0 = np.array([translation_error_mm(p.T_base_tool, T0) for p in poses])
    d1 = np.array([translation_error_mm(p.T_base_tool, T1) for p in poses])
    between = (d0 > 1.0) & (d1 > 1.0)  # mm from both ends: on the way
    assert between.sum() >= 3
    L = translation_error_mm(T0, T1)
    assert np.all(np.abs(d0[between] + d1[between] - L) < 1e-3)  # mm: on the straight line
    robot.move_to(T0, 400.0, MOVE_S)


def test_stop_ends_a_move_short_of_its_target_and_the_arm_stands_still(backend, robot):
    T0 = robot.pose().T_base_tool
    T1 = _shifted(T0, [300.0, 0.0, 0.0])  # mm: ~3 s at 100 mm/s
    stopper = When(lambda: _away(backend, T0), robot.stop, "the arm on its way")
    with pytest.raises((DeviceFault, DeviceStateError), match="short of its target|stopped"):
        robot.move_to(T1, 100.0, MOVE_S)
    stopper.check()
    wait_until(lambda: not backend.status()["moving"], WAIT_S, "the arm standing still")
    T_stop = backend.status()["pose"]
    assert 1.0 < translation_error_mm(T_stop, T0) < 299.0  # mm: it stopped on the way
    backend.recover(robot)
    back = robot.move_to(T0, 400.0, MOVE_S)  # usable again
    assert translation_error_mm(back.T_base_tool, T0) < LAND_MM


def test_a_protective_stop_ends_the_move_and_faults_the_robot_until_cleared(backend, robot):
    T0 = robot.pose().T_base_tool
    T1 = _shifted(T0, [0.0, 0.0, -250.0])
    stop = When(lambda: _away(backend, T0), lambda: backend.inject("protective_stop"), "the arm on its way")
    try:
        with pytest.raises(DriverError):
            robot.move_to(T1, 100.0, MOVE_S)
        stop.check()
        st = wait_until(lambda: attempt(lambda: (s := robot.state()).fault and s), WAIT_S, "the fault reported")
        assert st.connected and not st.armed and ("protective" in st.fault or "guard" in st.fault), st
        before = backend.status()["moves_started"]
        with pytest.raises(MotionRefused, match="not armed"):
            robot.move_to(T0, 100.0, MOVE_S)
        assert backend.status()["moves_started"] == before
    finally:
        backend.inject("clear_protective_stop")
    backend.recover(robot)
    back = robot.move_to(T0, 400.0, MOVE_S)
    assert translation_error_mm(back.T_base_tool, T0) < LAND_MM


def test_a_lost_link_ends_the_move_with_a_connection_error_and_connecting_again_works(backend, robot):
    T0 = robot.pose().T_base_tool
    T1 = _shifted(T0, [0.0, 300.0, 0.0])  # mm: ~3 s at 100 mm/s
    injector = When(lambda: _away(backend, T0), lambda: backend.inject("down", FAULT_S), "the arm on its way")
    with pytest.raises(DriverConnectionError):
        robot.move_to(T1, 100.0, MOVE_S)
    injector.check()
    st = robot.state()
    assert not st.connected and not st.armed
    with pytest.raises(DriverError):
        robot.pose()
    with pytest.raises(MotionRefused, match="not connected"):
        robot.move_to(T0, 100.0, MOVE_S)
    backend.recover(robot)
    wait_until(lambda: not backend.status()["moving"], WAIT_S, "the arm standing still")
    p = robot.pose()
    assert translation_error_mm(p.T_base_tool, backend.status()["pose"]) < LAND_MM  # mm: the true pose again
    back = robot.move_to(T0, 400.0, MOVE_S)
    assert translation_error_mm(back.T_base_tool, T0) < LAND_MM


def test_a_pose_that_stopped_advancing_is_refused_not_returned(backend, robot):
    robot.pose()
    t_stall = backend.inject("stall", FAULT_S)
    # Poses measured before the stall may still arrive (a loaded host delivers them late); each
    # one returned is from before it, and then pose() refuses.
    deadline = time.monotonic() + WAIT_S
    while True:
        try:
            p = robot.pose()
        except (DriverTimeout, DriverConnectionError):
            break
        if t_stall is not None:
            assert p.controller_stamp_s <= t_stall  # s, controller clock: no pose made up in the stall
        assert time.monotonic() < deadline, "pose() never refused during the stall"

    def fresh():
        if not robot.state().connected:  # a driver may count a long stall as a lost link
            robot.connect()
        return robot.pose()

    p = wait_until(lambda: attempt(fresh), WAIT_S * 2, "a fresh pose after the stall", poll_s=0.05)
    if t_stall is not None:  # s: no data came during the stall, so one from its second half on is after it
        assert p.controller_stamp_s > t_stall + 0.5 * FAULT_S
    backend.recover(robot)
