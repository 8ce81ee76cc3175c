"""Motion limits as every robot driver enforces them before anything moves.

The limits are cellcal.limits.MotionLimits (the planner's too, so a plan's preview and the
driver agree on every target); ``check_move`` is the one place a driver turns a broken limit
into drivers.errors.MotionRefused.
"""

from __future__ import annotations

import numpy as np

from cellcal.limits import MotionLimits
from drivers.errors import MotionRefused

__all__ = ["check_move"]


def check_move(limits: MotionLimits, T_base_tool: np.ndarray, speed_mm_s: float) -> None:
    """Raise MotionRefused naming every limit the move to T_base_tool (4, 4, base frame, mm) at
    speed_mm_s (mm/s) breaks; return quietly if the move is allowed."""
    problems = limits.problems(T_base_tool, speed_mm_s)
    if problems:
        raise MotionRefused("move refused: " + "; ".join(problems))
