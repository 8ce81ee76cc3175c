"""`cellcal demo --sweep` as a user runs it: the demo's campaign and calibration, then a two-pass
sweep at 80 mm/s under the simulated cell's nozzle through the service (POST /v1/sweeps, locate
with the clock offset "auto", the picture), for both robot kinds, against the cell's hidden
truth (api.simcell: the nozzle's bottom centre; the clocks' true difference, the scanner's hidden
6 ms plus the pose stamps' delivery delay, from the fakes' logs)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from api.simcell import TRUE_CLOCK_OFFSET_S, cell_nozzle

# mm: the located bottom centre against the truth. Measured (ABB, 12 and 30 poses, load 9-17):
# 0.06 and 0.16 mm, with the offset unresolved (0 used: the two passes' shifts of +-v x 6 ms
# = 0.48 mm cancel in the centre); the paper's probe check was 10 mm.
CENTER_LIMIT_MM = 0.5
# ms: an offset estimated ("auto") must lie within this of the hidden truth and within 3 of its
# own sd; the figure for two passes is 0.5 ms at 250 mm/s, and at 80 mm/s the passes
# move apart 3x less per ms, so the bound is 3x that.
OFFSET_LIMIT_MS = 1.5


@pytest.mark.parametrize("robot", ["abb", "ur"])
def test_demo_sweep_locates_the_nozzle_and_says_what_it_made_of_the_clock_offset(robot, tmp_path):
    exe = shutil.which("cellcal")
    cmd = ([exe] if exe else [sys.executable, "-m", "api.cli"]) + [
        "demo", "--sweep", "--robot", robot, "--json", "--out", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)  # s: a bound, not a wait
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    assert out["robot"] == robot and out["samples"] == 30
    scene, _ = cell_nozzle()
    assert out["truth"]["nozzle_center_mm"] == scene.center_mm.tolist()
    # The clocks' true difference: the hidden offset plus the pose stamps' least delivery delay
    # (0.6-1.1 ms measured on the ABB fake) less the scan stamps' mapping lag (tens of us).
    assert TRUE_CLOCK_OFFSET_S * 1e3 - 0.2 < out["truth"]["time_offset_ms"] < TRUE_CLOCK_OFFSET_S * 1e3 + 3.0, out["truth"]
    assert out["sweep"]["passes"] == 2 and out["sweep"]["speed_mm_s"] == 80.0 and out["sweep"]["scans"] > 0
    assert out["nozzle"]["bottom_points"] > 0 and out["nozzle"]["side_points"] > 0
    assert out["nozzle_center_error_mm"] < CENTER_LIMIT_MM, out
    assert abs(out["nozzle"]["radius_mm"] - scene.radius_mm) < 1.0, out["nozzle"]  # mm: fitted 60.08, 60.09
    err, sd = out["time_offset_error_ms"], out["time_offset_sd_ms"]
    if out["time_offset_source"] == "auto":
        assert sd is not None and sd > 0
        assert abs(err) < OFFSET_LIMIT_MS and abs(err) <= 3.0 * sd, (err, sd)
    else:
        # the offset could not be told: said so, the fallback used, no sd claimed
        assert out["time_offset_source"] == "auto-unresolved" and sd is None and out["time_offset_ms"] == 0.0, out
    png = Path(out["picture_png"])
    assert png.parent == tmp_path.resolve() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
