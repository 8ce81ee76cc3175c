"""`cellcal demo` as a user runs it: the simulated cell's fakes, the service and a 30-pose
automated campaign over the real protocols, for both robot kinds, with the result against the
hidden truth within ROT_LIMIT_DEG and TRANS_LIMIT_MM."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

# deg, mm against the hidden truth. Measured over 3 runs of each robot (seed 0, 30 poses; at load
# 11-35, two of the runs beside 4 CPU hogs): at most 0.0056 deg / 0.076 mm, median 0.0023 deg /
# 0.043 mm. The error differs run to run (the fakes' noise draws follow the host's timing) at
# about the reported sd (0.0022 deg / 0.049 mm an axis), so the bound is set on the worst seen:
# 0.02 deg is 3.6x it, 0.25 mm 3.3x it and over 5 reported sd.
ROT_LIMIT_DEG, TRANS_LIMIT_MM = 0.02, 0.25


@pytest.mark.parametrize("robot", ["abb", "ur"])
def test_demo_recovers_the_mount_over_the_real_protocols(robot):
    exe = shutil.which("cellcal")
    cmd = ([exe] if exe else [sys.executable, "-m", "api.cli"]) + ["demo", "--robot", robot, "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)  # s: a bound, not a wait
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["robot"] == robot and out["samples"] == 30
    assert {"matrix", "xyz_mm", "quat_wxyz"} <= set(out["T_tool_lidar"])
    err = out["error_rot_deg"], out["error_trans_mm"]
    assert err[0] < ROT_LIMIT_DEG and err[1] < TRANS_LIMIT_MM, err
