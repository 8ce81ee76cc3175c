"""Universal Robots driver on the ur-rtde package (RTDE): :class:`drivers.ur.robot.UrRobot`."""

from drivers.ur.robot import UrRobot, read_controller_version

__all__ = ["UrRobot", "read_controller_version"]
