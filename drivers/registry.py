"""Drivers by name: ``open_robot(kind, address, limits, **options)`` and ``open_scanner(kind,
address, **options)`` build the driver registered under ``kind`` (docs/DESIGN.md, "Devices").

Each registry maps a kind to ``"module:Class"`` and imports the module only when that kind is
opened, so importing drivers loads no vendor stack: a cell PC without ur_rtde still opens an
ABB robot, and only ``kind="ur"`` fails, saying what is missing. ``options`` are the driver's
own keyword arguments (its class docstring lists them).

    robots:   "abb" AbbRobot (RWS/EGM), "ur" UrRobot (RTDE), "sim" SimRobot (in-process)
    scanners: "sick-lms4000" SickLMS4000 (CoLa-B), "sim" SimScanner (in-process)
"""

from __future__ import annotations

import importlib

from drivers.errors import DriverUnavailable, UnknownDriverKind

__all__ = ["ROBOTS", "SCANNERS", "open_robot", "open_scanner", "robot_class", "scanner_class"]

#: Robot kind -> "module:Class" of its driver (a drivers.base.Robot).
ROBOTS: dict[str, str] = {
    "abb": "drivers.abb.robot:AbbRobot",
    "ur": "drivers.ur.robot:UrRobot",
    "sim": "drivers.sim.inprocess:SimRobot",
}

#: Scanner kind -> "module:Class" of its driver (a drivers.base.Scanner).
SCANNERS: dict[str, str] = {
    "sick-lms4000": "drivers.sick.device:SickLMS4000",
    "sim": "drivers.sim.inprocess:SimScanner",
}


def _load(registry: dict[str, str], what: str, kind: str) -> type:
    try:
        target = registry[kind]
    except (KeyError, TypeError):
        raise UnknownDriverKind(f"unknown {what} kind {kind!r}: the known kinds are "
                                + ", ".join(repr(k) for k in sorted(registry))) from None
    module, _, name = target.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except ImportError as e:
        raise DriverUnavailable(f"the {what} driver {kind!r} ({target}) cannot be loaded: {e}") from e


def robot_class(kind: str) -> type:
    """The Robot class registered under ``kind`` (imported now). UnknownDriverKind for a kind
    not in :data:`ROBOTS`, DriverUnavailable when its module (or a library it needs) is missing."""
    return _load(ROBOTS, "robot", kind)


def scanner_class(kind: str) -> type:
    """The Scanner class registered under ``kind``; errors as :func:`robot_class`."""
    return _load(SCANNERS, "scanner", kind)


def open_robot(kind: str, address: str, limits, **options):
    """A new, not yet connected robot driver of ``kind`` for the controller at ``address`` (for
    "sim": the name of an in-process cell), enforcing ``limits`` (cellcal.limits.MotionLimits)."""
    return robot_class(kind)(address, limits, **options)


def open_scanner(kind: str, address: str, **options):
    """A new, not yet connected scanner driver of ``kind`` for the device at ``address`` (for
    "sim": the name of an in-process cell)."""
    return scanner_class(kind)(address, **options)
