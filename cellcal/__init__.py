"""cellcal: hand-eye calibration of a 2D LiDAR on an industrial robot with an orthogonal corner.

The calibration core: pure numpy/scipy, arrays in, arrays and frozen dataclasses out.
``cellcal.solve(path_or_campaign, method="joint", iterations=10)`` calibrates a campaign and
returns a CalibrationResult whose ``.T_tool_lidar`` is the (4, 4) transform in mm.
"""

from importlib.metadata import version as _version

#: The installed distribution's version (pyproject.toml is the one place it is written).
__version__ = _version("cellcal")


def solve(source, method="joint", iterations=None, **kwargs):
    """Calibrate a campaign directory or Campaign; see cellcal.calibrate.solve (iterations: the
    refinement's iteration limit, None for the method's DEFAULT_ITERATIONS)."""
    from .calibrate import solve as _solve

    return _solve(source, method=method, iterations=iterations, **kwargs)


__all__ = ["solve", "__version__"]
