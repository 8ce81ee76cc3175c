"""The implementations the contract suites run against, each behind one small adapter
(the fixtures that open them are in conftest.py).

Robots: "sim" (drivers.sim.inprocess.SimRobot), "abb" (AbbRobot against the ABB controller fake)
and "ur" (UrRobot against the UR fake), each opened by kind through drivers.open_robot. The fakes
run as processes of a simulated cell (api.simcell.SimCellProcesses, one per robot kind and test
module; the UR fake on a reserved loopback address), pose noise off. Scanners: "sim"
(SimScanner) and "sick-lms4000" (SickLMS4000 against the scanner fake, drivers/sim/scanner.py).

An adapter is the test's view of the device side, as the fakes' control ports give it: what the
controller did (``status``: moving, true flange pose, moves started) and the faults to inject.
"""

from __future__ import annotations

import socket

import numpy as np

from cellcal.limits import MotionLimits
from drivers import open_robot, open_scanner
from drivers.errors import DriverError

from waiting import wait_until

# Bounds (s) on waits and moves expected to end: a test fails past them, never sleeps for them
# (a loaded 2-core machine can be seconds late, and connecting a UR spawns a process).
WAIT_S = 30.0
MOVE_S = 60.0
CONNECT_S = 60.0
FAKE_START_S = 120.0
# The limits every robot gets: a box of +-BOX_MM around where its arm stood at the start, mm,
# and a speed cap, mm/s.
BOX_MM = 400.0
SPEED_CAP_MM_S = 500.0


def attempt(fn):
    """``fn()``, or None if it raised a DriverError (a device still coming back)."""
    try:
        return fn()
    except DriverError:
        return None


class RobotBackend:
    """One robot implementation under test. ``open()`` builds a new driver (not connected) with
    the backend's limits; ``status()`` is the controller's own account: {"moving", "pose"
    (4, 4, mm), "moves_started"}; ``inject(fault, seconds)``: "down" (the controller unreachable),
    "stall" (its pose stream stops, the link up), "protective_stop", "clear_protective_stop"; it
    returns the controller time of the fault (s, the clock of StampedPose.controller_stamp_s)
    where the backend has one, else None. ``disarm(robot)``: motors off / program stopped, as at
    the pendant."""

    kind = ""
    limits: MotionLimits

    def open(self, **options):
        raise NotImplementedError

    def status(self) -> dict:
        raise NotImplementedError

    def inject(self, fault: str, seconds: float | None = None) -> float | None:
        raise NotImplementedError

    def disarm(self, robot) -> None:
        raise NotImplementedError

    def connected(self, **options):
        """A connected, armed driver."""
        r = self.open(**options)
        wait_until(lambda: attempt(lambda: r.connect() or True), CONNECT_S, f"{self.kind}: connect", poll_s=0.1)
        if not r.state().armed:
            r.arm()
        return r

    def recover(self, robot) -> None:
        """After a fault: the link up again and the robot armed, with no fault left."""
        def ready():
            if not robot.state().connected:
                robot.connect()
            self._acknowledge(robot)
            st = robot.state() if robot.state().armed else robot.arm()
            return st.armed and st.fault is None and self._idle(robot)

        wait_until(lambda: attempt(ready), CONNECT_S, f"{self.kind}: connected and armed again", poll_s=0.1)

    def _acknowledge(self, robot) -> None:
        """Acknowledge what the brand needs acknowledged after a failed move."""

    def _idle(self, robot) -> bool:
        """No command left over from an interrupted move."""
        return True

    def _box(self, T_home: np.ndarray) -> MotionLimits:
        c = T_home[:3, 3]
        return MotionLimits(c - BOX_MM, c + BOX_MM, SPEED_CAP_MM_S)


class SimBackend(RobotBackend):
    kind = "sim"

    def __init__(self):
        self.address = "contract-sim"
        self._keep = open_robot("sim", self.address, MotionLimits([-1, -1, -1], [1, 1, 1], 1.0))  # holds the world
        self.world = self._keep.world
        self.limits = self._box(self.world.arm.pose())
        self._robots: list = []

    def open(self, **options):
        r = open_robot("sim", self.address, self.limits, **options)
        self._robots.append(r)
        return r

    def status(self) -> dict:
        arm = self.world.arm
        return {"moving": arm.moving(), "pose": arm.pose(), "moves_started": arm.moves_started}

    def inject(self, fault: str, seconds: float | None = None) -> float | None:
        live = [r for r in self._robots if r.state().connected] or self._robots
        r = live[-1]
        t = r.clock()
        if fault == "down":
            r.lose_link(seconds)
        elif fault == "stall":
            r.stall(seconds)
            t = r.faults.stall_from  # the controller's last sample is from then
        elif fault == "protective_stop":
            r.protective_stop()
        elif fault == "clear_protective_stop":
            r.clear_protective_stop()
        else:
            raise ValueError(fault)
        return t

    def disarm(self, robot) -> None:
        robot.disarm()


def _control(address: tuple[str, int], **cmd) -> dict:
    import json

    with socket.create_connection(address, timeout=WAIT_S) as s:
        s.sendall((json.dumps(cmd) + "\n").encode())
        reply = json.loads(s.makefile("rb").readline())
    assert reply.get("ok", True), reply
    return reply


class FakeBackend(RobotBackend):
    """A controller fake of a simulated cell (api.simcell.SimCellProcesses)."""

    def __init__(self, kind: str):
        from api.simcell import SimCellProcesses

        self.kind = kind
        self.cell = SimCellProcesses(kind, noise_mm=0.0, seed=1, startup_timeout_s=FAKE_START_S).start()
        self.control(cmd="noise", pose_mm=0.0, pose_deg=0.0)
        self.limits = self._box(np.array(self.control(cmd="status")["pose"]))

    def close(self) -> None:
        self.cell.stop()

    def control(self, **cmd) -> dict:
        return _control(self.cell.robot_control, **cmd)

    def open(self, **options):
        c = self.cell
        if self.kind == "abb":
            return open_robot("abb", c.robot_host, self.limits, rws_port=c.rws_port, egm_port=c.egm_port,
                              egm_host="127.0.0.1", **options)
        return open_robot("ur", c.robot_host, self.limits, connect_timeout_s=CONNECT_S, **options)

    def status(self) -> dict:
        st = self.control(cmd="status")
        return {"moving": st["moving"], "pose": np.array(st["pose"]), "moves_started": st["moves_started"]}

    def inject(self, fault: str, seconds: float | None = None) -> float | None:
        cmd = {"cmd": fault} if seconds is None else {"cmd": fault, "seconds": seconds}
        reply = self.control(**cmd)
        return reply.get("timestamp") if self.kind == "ur" else None

    def _acknowledge(self, robot) -> None:
        st = robot.state()
        if self.kind == "abb" and st.fault and "link lost" not in st.fault:
            robot.clear_fault()  # a failed move's cc_status (the controller's own faults clear there)

    def _idle(self, robot) -> bool:
        return self.kind != "abb" or not robot.pending()

    def disarm(self, robot) -> None:
        if self.kind == "abb":
            self.control(cmd="motors", on=False)
        else:
            assert robot.dashboard("stop").strip() == "Stopped"


# --- scanners --------------------------------------------------------------------------------


class ScannerBackend:
    """One scanner implementation under test: ``open(**options)`` a new driver (not connected);
    ``stall(seconds)``: the device sends nothing, its link up; ``close()`` ends the device."""

    kind = ""

    def open(self, **options):
        raise NotImplementedError

    def stall(self, seconds: float) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SimScannerBackend(ScannerBackend):
    kind = "sim"

    def __init__(self):
        self._made: list = []

    def open(self, **options):
        s = open_scanner("sim", "", rate_hz=200.0, noise_mm=2.0, **options)
        self._made.append(s)
        return s

    def stall(self, seconds: float) -> None:
        for s in self._made:
            s.stall(seconds)


class SickBackend(ScannerBackend):
    kind = "sick-lms4000"

    def __init__(self):
        from drivers.sim.scanner import FakeLMS4121R

        self.fake = FakeLMS4121R(port=0, noise_mm=2.0, variants=4, seed=5).start()

    def open(self, **options):
        host, port = self.fake.address
        return open_scanner("sick-lms4000", host, port=port, **options)

    def stall(self, seconds: float) -> None:
        self.fake.stall(seconds)

    def close(self) -> None:
        self.fake.stall(0.0)
        self.fake.stop()
