"""The cellcal command line: simulate, solve, demo, and bad input (exit 2, one line)."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from api.cli import main
from cellcal.dataset import read_campaign

REQUIRED_T = {"matrix", "xyz_mm", "quat_wxyz"}


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "camp"
    assert main(["simulate", str(d), "--poses", "20", "--seed", "3"]) == 0
    return d


def test_simulate_writes_a_campaign_with_truth(sim_dir):
    c = read_campaign(sim_dir)
    assert len(c.samples) == 20 and c.truth_T_tool_lidar is not None
    assert c.meta["format"] == "cellcal.campaign/1" and c.fixture_kind == "inner-corner"
    assert c.samples[0].scan.n_beams == 841
    assert np.degrees(c.samples[0].scan.start_angle_rad) == pytest.approx(55.0)


def test_simulate_options(tmp_path, capsys):
    d = tmp_path / "outer"
    code, out, _ = run(capsys, "simulate", str(d), "--poses", "10", "--fixture", "outer", "--noise", "gauss",
                       "--noise-mm", "1.0", "--plane-error-deg", "-0.49", "-1.30", "-0.41", "--clutter", "--seed", "2")
    assert code == 0 and "wrote 10 samples" in out
    c = read_campaign(d)
    assert c.fixture_kind == "outer-corner" and c.meta["fixture"]["plane_error_deg"] == [-0.49, -1.30, -0.41]
    assert c.meta["noise"] == "gauss"


def test_solve_json(sim_dir, capsys):
    code, out, err = run(capsys, "solve", str(sim_dir), "--json")
    assert code == 0 and err == ""
    obj = json.loads(out)
    assert REQUIRED_T <= set(obj["T_tool_lidar"]) and np.array(obj["T_tool_lidar"]["matrix"]).shape == (4, 4)
    assert obj["method"] == "joint" and obj["converged"] and obj["scans_used"] == 20
    assert len(obj["uncertainty"]["sd_rot_deg"]) == 3 and obj["uncertainty"]["warnings"] == []
    assert obj["scans_rejected"] == []
    assert obj["error_trans_mm"] < 1.0 and obj["error_rot_deg"] < 0.05  # mm, deg against truth.json


def test_solve_readable_summary_and_options(sim_dir, capsys):
    # hand-eye alone has no honest uncertainty, so it is never trusted: shown with the check off
    code, out, _ = run(capsys, "solve", str(sim_dir), "--method", "handeye", "--handeye", "park", "--no-trust-check")
    assert code == 0 and "T_tool_lidar (mm)" in out and "start: park" in out and "error vs truth" in out
    code, out, _ = run(capsys, "solve", str(sim_dir), "--iterations", "3", "--json")
    assert json.loads(out)["iterations"] == 3


def test_solve_reports_rejected_scans(sim_dir, tmp_path, capsys):
    d = tmp_path / "bad"
    shutil.copytree(sim_dir, d)
    lines = (d / "samples.jsonl").read_text().splitlines()
    s = json.loads(lines[4])
    s["scan"]["ranges_mm"] = [0] * len(s["scan"]["ranges_mm"])
    lines[4] = json.dumps(s)
    (d / "samples.jsonl").write_text("\n".join(lines) + "\n")
    code, out, _ = run(capsys, "solve", str(d), "--json")
    obj = json.loads(out)
    assert code == 0 and obj["scans_rejected"] == [{"index": 4, "reason": "no returns"}] and obj["scans_used"] == 19
    code, out, _ = run(capsys, "solve", str(d))
    assert "rejected scan 4: no returns" in out


@pytest.mark.parametrize(
    "setup, argv_tail, expect",
    [
        ("missing", [], "does not exist"),
        ("badline", [], "samples.jsonl:3"),
        ("ok", ["--method", "nope"], "unknown method 'nope'"),
        ("ok", ["--iterations", "-2"], "iterations must be"),
        ("ok", ["--handeye", "nope"], "unknown hand-eye method"),
    ],
)
def test_bad_input_exits_2_with_one_line(sim_dir, tmp_path, capsys, setup, argv_tail, expect):
    d = tmp_path / "c"
    if setup != "missing":
        shutil.copytree(sim_dir, d)
    if setup == "badline":
        lines = (d / "samples.jsonl").read_text().splitlines()
        lines[2] = '{"index": 2, "T_base_tool": "oops"}'
        (d / "samples.jsonl").write_text("\n".join(lines) + "\n")
    code, out, err = run(capsys, "solve", str(d), *argv_tail)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and expect in err and err.startswith("cellcal solve: ")


def test_simulate_refuses_to_overwrite(sim_dir, capsys):
    code, _, err = run(capsys, "simulate", str(sim_dir), "--poses", "5")
    assert code == 2 and err.count("\n") == 1
    assert "--force" in err and str(sim_dir) in err  # the CLI's remedy, not the Python API's


def test_a_robust_loss_with_a_method_that_has_none_is_refused(sim_dir, capsys):
    code, out, err = run(capsys, "solve", str(sim_dir), "--method", "paper", "--loss", "huber")
    assert code == 2 and out == ""
    assert "huber" in err and "paper" in err


def test_sim_robot_help_needs_no_kind_and_a_bad_kind_is_named(capsys):
    code, out, _ = run(capsys, "sim", "robot", "--help")
    assert code == 0 and "--kind abb|ur" in out
    code, _, err = run(capsys, "sim", "robot", "--kind", "kuka")
    assert code == 2 and "'kuka'" in err


def test_demo_json_meets_the_headline(capsys):
    code, out, _ = run(capsys, "demo", "--offline", "--json")
    obj = json.loads(out)
    assert code == 0 and REQUIRED_T <= set(obj["T_tool_lidar"])
    assert obj["error_rot_deg"] < 0.01 and obj["error_trans_mm"] < 1.0  # deg, mm


def test_console_script_runs_demo():
    exe = shutil.which("cellcal")
    cmd = [exe] if exe else [sys.executable, "-m", "api.cli"]
    p = subprocess.run(cmd + ["demo", "--offline"], capture_output=True, text=True, timeout=600)  # s: a bound
    assert p.returncode == 0, p.stderr
    assert "error vs truth" in p.stdout and "T_tool_lidar (mm)" in p.stdout


def test_solve_holdout_and_carlson(sim_dir, capsys):
    code, out, _ = run(capsys, "solve", str(sim_dir), "--holdout", "5", "--json")
    obj = json.loads(out)
    assert code == 0 and obj["scans_used"] == 15 and len(obj["validation"]["table3"]) == 3
    assert len(obj["validation"]["held_out"]) == 5
    code, out, _ = run(capsys, "solve", str(sim_dir), "--holdout", "5")
    assert "held out         5 scans" in out and "E_|d|" in out
    code, out, _ = run(capsys, "solve", str(sim_dir), "--method", "carlson", "--iterations", "30", "--json")
    obj = json.loads(out)
    assert code == 0 and obj["method"] == "carlson" and obj["error_trans_mm"] < 1.0
    code, _, err = run(capsys, "solve", str(sim_dir), "--holdout", "19")
    assert code == 2 and "at least 3" in err


def test_untrusted_result_exits_3(tmp_path, capsys):
    d = tmp_path / "few"
    assert main(["simulate", str(d), "--poses", "3", "--seed", "5", "--noise-mm", "3"]) == 0
    capsys.readouterr()
    code, out, err = run(capsys, "solve", str(d))
    assert code == 3 and out == "" and "not trusted from 3 scans" in err and err.count("\n") == 1
    code, out, _ = run(capsys, "solve", str(d), "--no-trust-check", "--json")
    assert code == 0 and json.loads(out)["scans_used"] == 3
