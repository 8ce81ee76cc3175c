"""cellcal: hand-eye calibration of a 2D LiDAR on an industrial robot with an orthogonal corner.

The calibration core: pure numpy/scipy, arrays in, arrays and frozen dataclasses out.
``cellcal.solve(path_or_campaign, method="joint", iterations=10)`` calibrates a campaign and
returns a CalibrationResult whose ``.T_tool_lidar`` is the (4, 4) transform in mm.
"""

__version__ = "0.1.0"


def solve(source, method="joint", iterations=10, **kwargs):
    """Calibrate a campaign directory or Campaign; see cellcal.calibrate.solve."""
    from .calibrate import solve as _solve

    return _solve(source, method=method, iterations=iterations, **kwargs)


__all__ = ["solve", "__version__"]
