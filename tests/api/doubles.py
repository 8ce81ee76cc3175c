"""Test doubles shared by the service tests: the simulated arm in-process as a Robot, and a
Devices holder. They stand in for a brand driver so the runner and the routes are tested
without a controller process; the protocol-level runs are in tests/e2e."""

import time


from cellcal.sim import paper_cell
from drivers.base import Robot, RobotState, StampedPose
from drivers.errors import DriverConnectionError
from cellcal.limits import MotionLimits
from drivers.sim.motion import MotionSettings, SimMotion

CELL = paper_cell()
LIMITS = MotionLimits([-3000, -3000, -1000], [3000, 3000, 3000], 1000.0)


class ArmDouble(Robot):
    """A robot double: the simulated arm in-process, its settled pose pushed to the scanner
    fake. Stands in for a brand driver so the runner's logic is tested without a controller."""

    def __init__(self, fake_scanner, T_home, fail_on_move: int | None = None, after_move=None):
        super().__init__(LIMITS)
        self.after_move = after_move  # called with the move's number once it has settled
        self.fake = fake_scanner
        self.arm = SimMotion(T_home, MotionSettings(max_speed_mm_s=4000, accel_mm_s2=40000,
                                                    rot_speed_rad_s=20, rot_accel_rad_s2=200),
                             on_settled=fake_scanner.set_pose)
        self.moves = 0
        self.fail_on_move = fail_on_move
        self.armed = True
        self.connected = True
        self.link_down_s = 0.0  # after the failing move, connect() fails for this long
        self._down_until = 0.0
        self.connects = 0

    def connect(self, timeout_s=None):
        self.connects += 1
        if time.monotonic() < self._down_until:
            raise DriverConnectionError("connection refused (test double)")
        self.connected = True

    def close(self):
        pass

    def state(self):
        if not self.connected:
            return RobotState(False, False, False, fault="link lost (test double)")
        return RobotState(True, self.armed, self.arm.moving())

    def pose(self, timeout_s=None):
        return StampedPose(self.arm.pose(), time.time())

    def stop(self):
        self.arm.stop()

    def start_stream(self, timeout_s=None):
        pass

    def stop_stream(self):
        pass

    def _move_to(self, T, speed, timeout_s):
        self.moves += 1
        if self.fail_on_move is not None and self.moves == self.fail_on_move:
            self.connected = False
            self._down_until = time.monotonic() + self.link_down_s
            raise DriverConnectionError("link lost (test double)")
        self.arm.start_move(T, speed)
        assert self.arm.wait_settled(timeout_s)
        if self.after_move is not None:
            self.after_move(self.moves)
        return self.pose()


class Devices:
    def __init__(self, robot, scanner):
        self._robot, self._scanner = robot, scanner

    def robot(self):
        # as api.devices.Devices: a robot that is not connected is connected again
        if not self._robot.state().connected:
            self._robot.connect()
        return self._robot

    def scanner(self):
        return self._scanner


