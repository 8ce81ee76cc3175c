"""Helpers of the service tests: the shipped in-process robot (drivers.sim.inprocess.SimRobot)
showing its settled pose to a scanner fake and losing its link at a scripted move, and a Devices
holder. The runner and the routes are tested on them without a controller process; the
protocol-level runs are in tests/e2e and the robot behaviours in tests/contract."""

from cellcal.limits import MotionLimits
from cellcal.sim import paper_cell
from drivers.sim.inprocess import SimRobot

CELL = paper_cell()
LIMITS = MotionLimits([-3000, -3000, -1000], [3000, 3000, 3000], 1000.0)


class ScriptedRobot(SimRobot):
    """A SimRobot whose settled poses go to ``view.set_pose`` (a scanner fake, which then scans
    from there). Move number ``fail_on_move`` (1-based, counted in ``moves``) loses the link
    for ``link_down_s`` before the arm moves; ``after_move(n)`` is called once move n settled."""

    def __init__(self, view, T_home, fail_on_move: int | None = None, after_move=None, link_down_s: float = 0.0):
        super().__init__("", LIMITS, T_home=T_home, on_settled=view.set_pose)
        self.fail_on_move = fail_on_move
        self.after_move = after_move
        self.link_down_s = link_down_s

    def _move_to(self, T, speed, timeout_s):
        if self.fail_on_move is not None and self.moves + 1 == self.fail_on_move:
            self.moves += 1
            self.lose_link(self.link_down_s)
            self._link()  # raises the lost link
        settled = super()._move_to(T, speed, timeout_s)
        if self.after_move is not None:
            self.after_move(self.moves)
        return settled


class Devices:
    """What the runner asks of api.devices.Devices, on given drivers."""

    def __init__(self, robot, scanner):
        self._robot, self._scanner = robot, scanner

    def robot(self):
        # as api.devices.Devices: a robot that is not connected is connected again
        if not self._robot.state().connected:
            self._robot.connect()
        return self._robot

    def scanner(self):
        return self._scanner
