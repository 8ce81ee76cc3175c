"""Device drivers of the cell: the interfaces (drivers.base), the brands' drivers (drivers.abb,
drivers.ur, drivers.sick) and their fakes (drivers.sim), opened by kind through
:func:`open_robot` / :func:`open_scanner` (drivers/registry.py). Importing this package loads no
vendor stack: a driver's module is imported when its kind is opened."""

from drivers.registry import open_robot, open_scanner

__all__ = ["open_robot", "open_scanner"]
