"""`cellcal demo` as a user runs it (issue 6, acceptance): the simulated cell's fakes, the
service and a 30-pose automated campaign over the real protocols, for both robot kinds, with
the result against the hidden truth within 0.05 deg and 0.5 mm."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest


@pytest.mark.parametrize("robot", ["abb", "ur"])
def test_demo_recovers_the_mount_over_the_real_protocols(robot):
    exe = shutil.which("cellcal")
    cmd = ([exe] if exe else [sys.executable, "-m", "api.cli"]) + ["demo", "--robot", robot, "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)  # s: a bound, not a wait
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["robot"] == robot and out["samples"] == 30
    assert {"matrix", "xyz_mm", "quat_wxyz"} <= set(out["T_tool_lidar"])
    assert out["error_rot_deg"] < 0.05 and out["error_trans_mm"] < 0.5  # deg, mm against the hidden truth
