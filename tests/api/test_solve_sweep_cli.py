"""`cellcal solve SWEEP_DIR` (api/cli.py over cellcal/sweepcal.py): a directory holding sweep.json
is calibrated on the move; --json prints a campaign's object plus the clock offset and its sd;
what cannot be solved exits 2 with one line naming the sweep and why."""

import dataclasses
import json

import numpy as np
import pytest

from api.cli import main
from cellcal.sim import paper_cell
from cellcal.simsweep import CornerScene, simulate_sweep, write_sim_sweep
from cellcal.sweepplan import corner_segments

OFFSET_S = 0.005


@pytest.fixture(scope="module")
def sim():
    # The figure's path and noise at a quarter of the scan rate (tests/cellcal/test_sweepcal.py).
    cell = paper_cell("inner-corner")
    rng = np.random.default_rng(11)
    return simulate_sweep(rng, target="inner-corner", scene=CornerScene(cell), waypoints=corner_segments(cell, rng),
                          speed_mm_s=120.0, passes=1, time_offset_s=OFFSET_S, noise_mm=2.0, rate_hz=150.0)


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory, sim):
    """``sim`` written once for the module; the tests only read it."""
    return write_sim_sweep(tmp_path_factory.mktemp("solve") / "sweep", sim)


def test_solve_json_on_a_sweep(capsys, sweep_dir):
    path = sweep_dir
    assert main(["solve", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("T_tool_lidar", "uncertainty", "scans_used", "scans_rejected", "rms_mm", "plane_angles_deg",
                "sigma_hat_mm", "loss", "points_used", "scans_dropped", "scans_by_faces_seen"):
        assert key in out
    assert out["time_offset_source"] == "auto" and 0 < out["time_offset_sd_ms"] < 0.07  # measured 0.023
    # Against truth.json, measured: 0.0022 deg, 0.028 mm, +0.0076 ms (every one of the 417,564
    # face points: the default budget, cellcal.sweepcal.MAX_POINTS, is above them).
    assert abs(out["error_time_offset_ms"]) < 0.025 and out["time_offset_ms"] == pytest.approx(5.0, abs=0.025)
    assert out["error_rot_deg"] < 0.008 and out["error_trans_mm"] < 0.09
    assert out["loss"].startswith("linear") and out["points_used"] == out["points_on_faces"] > 300_000
    assert out["uncertainty"]["sd_trans_mm"] and max(out["uncertainty"]["sd_trans_mm"]) < 0.5

    assert main(["solve", str(path)]) == 0
    text = capsys.readouterr().out
    assert "clock offset" in text and "offset vs truth" in text and "T_tool_lidar (mm)" in text


def test_what_cannot_be_solved_exits_2_in_one_line(tmp_path, capsys, sim, sweep_dir):
    blank = dataclasses.replace(sim, scans=tuple(
        dataclasses.replace(s, scan=dataclasses.replace(s.scan, ranges_mm=np.zeros(s.scan.n_beams))) for s in sim.scans))
    path = write_sim_sweep(tmp_path / "blank", blank)
    assert main(["solve", str(path), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"sweep {path}: too few scans cut all three faces" in err

    nozzle = simulate_sweep(np.random.default_rng(2), target="nozzle", passes=1, speed_mm_s=250.0, rate_hz=50.0)
    path = write_sim_sweep(tmp_path / "nozzle", nozzle)
    assert main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "target 'nozzle' is not a corner fixture" in err

    assert main(["solve", str(sweep_dir), "--method", "paper"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--method paper: a sweep is solved by the joint estimator only" in err


def test_a_given_time_offset_is_held(capsys, sweep_dir):
    path = sweep_dir
    assert main(["solve", str(path), "--json", "--time-offset-ms", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["time_offset_source"] == "given" and out["time_offset_ms"] == 5.0 and out["time_offset_sd_ms"] is None
    # Measured 0.027 mm.
    assert out["error_time_offset_ms"] == pytest.approx(0.0, abs=1e-9) and out["error_trans_mm"] < 0.09
    # Held at 0 instead of the true 5 ms, every point moves 0.6 mm along the motion, and the
    # translation takes it (measured 2.23 mm).
    assert main(["solve", str(path), "--json", "--time-offset-ms", "0", "--no-trust-check"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["time_offset_ms"] == 0.0 and out["time_offset_source"] == "given" and out["error_trans_mm"] > 0.8
    for value, words in (("soon", "needs a number of ms or auto"), ("nan", "must be finite")):
        assert main(["solve", str(path), "--time-offset-ms", value]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--time-offset-ms {value}" in err and words in err


def test_a_time_offset_on_a_campaign_is_refused(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "c"), "--poses", "10"]) == 0
    capsys.readouterr()
    assert main(["solve", str(tmp_path / "c"), "--time-offset-ms", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a stop-and-scan campaign, which has no clock offset" in err
