"""Universal Robots driver on the ur-rtde package (RTDE): :class:`drivers.ur.robot.UrRobot`, and
the RTDE codec it shares with the UR fake (drivers/sim/ur.py): :mod:`drivers.ur.rtde`."""

from drivers.ur.robot import UrRobot, read_controller_version

__all__ = ["UrRobot", "read_controller_version"]
