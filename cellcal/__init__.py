"""cellcal: hand-eye calibration of a 2D LiDAR on an industrial robot with an orthogonal corner.

The calibration core: pure numpy/scipy, arrays in, arrays and frozen dataclasses out.
``cellcal.solve(path_or_campaign, method="joint", iterations=10)`` calibrates a campaign and
returns a CalibrationResult whose ``.T_tool_lidar`` is the (4, 4) transform in mm; given a sweep
directory (one holding sweep.json) or a cellcal.sweep.Sweep it calibrates on the move
(cellcal.sweepcal.solve_sweep) and the result also carries the clock offset.
"""

from importlib.metadata import version as _version

#: The installed distribution's version (pyproject.toml is the one place it is written).
__version__ = _version("cellcal")


def solve(source, method="joint", iterations=None, **kwargs):
    """Calibrate a campaign directory or Campaign; see cellcal.calibrate.solve (iterations: the
    refinement's iteration limit, None for the method's DEFAULT_ITERATIONS). A sweep directory
    (with sweep.json) or Sweep goes to cellcal.sweepcal.solve_sweep with kwargs (time_offset,
    loss, trust, start, max_points, max_gap_s); it has one method, joint, and no iteration limit."""
    from pathlib import Path

    from .sweep import Sweep, read_sweep

    if isinstance(source, Sweep) or (isinstance(source, str | Path) and (Path(source) / "sweep.json").is_file()):
        from .sweepcal import solve_sweep

        if method != "joint" or iterations is not None:
            raise ValueError(f"a sweep is solved by the joint estimator only (method {method!r}, iterations {iterations!r})")
        return solve_sweep(source if isinstance(source, Sweep) else read_sweep(source), **kwargs)
    from .calibrate import solve as _solve

    return _solve(source, method=method, iterations=iterations, **kwargs)


__all__ = ["solve", "__version__"]
