"""Drivers by name (drivers/registry.py) and the in-process simulated cell (drivers/sim/inprocess.py).

The Robot and Scanner behaviours of SimRobot and SimScanner are in tests/contract; here: the
registry's lookup and its errors, that importing drivers loads no vendor stack, the service's
builders going through it, and what only the sim has (a world shared by address, its clock).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from cellcal.limits import MotionLimits
from drivers import open_robot, open_scanner, registry
from drivers.errors import DriverConnectionError, DriverError, DriverUnavailable, UnknownDriverKind
from drivers.sim.inprocess import SimRobot, SimScanner

from waiting import ManualClock, wait_until

LIMITS = MotionLimits([-3000.0, -3000.0, -1000.0], [3000.0, 3000.0, 3000.0], 1000.0)
WAIT_S = 30.0


def test_kinds_open_their_drivers_without_connecting():
    from drivers.abb.robot import AbbRobot
    from drivers.sick.device import SickLMS4000
    from drivers.ur.robot import UrRobot

    abb = open_robot("abb", "192.0.2.1", LIMITS, rws_port=8080, egm_port=None)
    assert isinstance(abb, AbbRobot) and abb.base_url == "http://192.0.2.1:8080" and abb.limits is LIMITS
    assert isinstance(open_robot("ur", "192.0.2.2", LIMITS), UrRobot)
    assert isinstance(open_robot("sim", "", LIMITS), SimRobot)
    sick = open_scanner("sick-lms4000", "192.0.2.3", port=2113)
    assert isinstance(sick, SickLMS4000) and (sick.host, sick.port) == ("192.0.2.3", 2113)
    assert isinstance(open_scanner("sim", ""), SimScanner)
    assert not abb.state().connected and sick.state.value == "disconnected"


def test_an_unknown_kind_names_the_known_ones():
    with pytest.raises(UnknownDriverKind, match="unknown robot kind 'kuka': the known kinds are 'abb', 'sim', 'ur'"):
        open_robot("kuka", "192.0.2.1", LIMITS)
    with pytest.raises(UnknownDriverKind, match="unknown scanner kind 'lms5xx'.*'sick-lms4000', 'sim'"):
        open_scanner("lms5xx", "192.0.2.1")
    assert issubclass(UnknownDriverKind, ValueError) and issubclass(UnknownDriverKind, DriverError)


def test_a_driver_that_cannot_be_imported_is_refused_naming_its_kind(monkeypatch):
    monkeypatch.setitem(registry.ROBOTS, "acme", "drivers.acme_not_installed:AcmeRobot")
    with pytest.raises(DriverUnavailable, match="the robot driver 'acme' .*cannot be loaded.*acme_not_installed"):
        open_robot("acme", "192.0.2.1", LIMITS)


def test_importing_drivers_loads_no_vendor_stack():
    code = ("import sys, drivers; bad = [m for m in ('drivers.abb.robot', 'drivers.ur.robot', 'drivers.sick.device', "
            "'drivers.sim.inprocess', 'httpx', 'rtde_control') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_services_builders_open_the_configured_kinds():
    from api.devices import _build_robot, _build_scanner
    from api.settings import settings_from_dict
    from api.simcell import cell_settings_dict
    from drivers.abb.robot import AbbRobot
    from drivers.ur.robot import UrRobot

    for kind, cls in (("abb", AbbRobot), ("ur", UrRobot)):
        raw = cell_settings_dict(kind, "192.0.2.7", ("192.0.2.8", 2112), rws_port=8081, egm_port=6511)
        settings = settings_from_dict(raw)
        robot = _build_robot(settings)
        assert isinstance(robot, cls)
        assert np.allclose(robot.limits.workspace_min_mm, raw["robot"]["workspace_box_mm"]["min_mm"])
        if kind == "abb":
            assert robot.base_url == "http://192.0.2.7:8081" and robot.egm_port == 6511
        scanner = _build_scanner(settings)
        assert (scanner.host, scanner.port) == ("192.0.2.8", 2112)


def test_a_robot_and_a_scanner_on_one_address_share_the_cell():
    """The scanner sees the cell from wherever the robot put the arm."""
    robot = open_robot("sim", "test-registry-shared", LIMITS)
    scanner = open_scanner("sim", "test-registry-shared")
    with robot, scanner:
        assert robot.world is scanner.world
        before = scanner.poll().scan.ranges_mm
        T = robot.pose().T_base_tool.copy()
        T[:3, 3] += [40.0, -30.0, 20.0]  # mm
        robot.move_to(T, 500.0, WAIT_S)
        after = scanner.poll().scan.ranges_mm
        assert np.abs(after - before).max() > 5.0  # mm: another view
        with pytest.raises(ValueError, match="exists already"):
            open_robot("sim", "test-registry-shared", LIMITS, T_home=np.eye(4))


def test_a_lost_link_and_a_stall_on_the_sims_clock():
    """On a hand-advanced clock: the link is noticed lost when it is lost, connecting is refused
    until the controller is back, and a pose stale by more than stale_after_s is refused."""
    clock = ManualClock()
    robot = SimRobot("", LIMITS, clock=clock, stale_after_s=0.5)
    robot.connect()
    p0 = robot.pose()
    assert p0.controller_stamp_s == clock.t
    clock.advance(0.1)
    robot.lose_link(2.0)
    assert robot.link_lost_at == clock.t  # s, world clock: at once
    with pytest.raises(DriverConnectionError, match="link lost"):
        robot.pose()
    clock.advance(1.9)
    with pytest.raises(DriverConnectionError, match="refused"):
        robot.connect()
    clock.advance(0.2)
    robot.connect()
    t_stall = clock.t
    robot.stall(5.0)
    clock.advance(0.4)
    assert robot.pose().controller_stamp_s == t_stall  # the last sample, 0.4 s old: still fresh enough
    clock.advance(0.2)
    with pytest.raises(DriverError, match="has not advanced for 0.60 s"):
        robot.pose(timeout_s=0.0)
    clock.advance(5.0)
    assert robot.pose().controller_stamp_s == clock.t
    robot.close()


def test_the_sim_scanner_counts_what_it_could_not_send():
    """A stall on the scanner's clock: the scans measured meanwhile are not sent, and counted."""
    clock = ManualClock()
    s = SimScanner("", clock=clock, rate_hz=100.0)
    s.connect()
    s.start()
    try:
        clock.advance(0.1)
        wait_until(lambda: s.scans_received >= 9, WAIT_S, "the first 0.1 s of scans")
        first = s.latest().scans
        s.stall(0.5)
        clock.advance(0.5)
        clock.advance(0.1)
        wait_until(lambda: s.scans_received >= len(first) + 9, WAIT_S, "scans after the stall")
        later = s.latest().scans
        gap = (later[0].scan_counter - first[-1].scan_counter) % (1 << 16) - 1
        assert gap == s.scans_missed >= 49  # every missing counter is a counted scan (0.5 s at 100 Hz)
        assert s.scans_unstamped == 0 and s.dropped_total == 0
    finally:
        s.close()
