"""`cellcal solve` on a campaign with two-face scans: --json and the summary say which gave face points."""

import json

import numpy as np

from api.cli import main
from cellcal.sim import paper_cell, sample_tool_poses, simulate_campaign
from cellcal.simdata import write_sim_campaign


def test_solve_reports_the_partial_scans(tmp_path, capsys):
    cell = paper_cell()
    rng = np.random.default_rng(7)
    poses = np.concatenate([sample_tool_poses(cell, 12, rng), sample_tool_poses(cell, 6, rng, faces=2)])
    d = write_sim_campaign(tmp_path / "c", simulate_campaign(cell, 0, rng, noise_mm=2.0, T_base_tool=poses))
    assert main(["solve", str(d), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["scans_used"] == 12 and obj["scans_partial"] == list(range(12, 18))
    assert [r["index"] for r in obj["scans_rejected"]] == list(range(12, 18))  # rejected as corner readings
    assert obj["partial_points"] > 6 * 100  # each two-face view has >= 40 beams on each of its faces
    assert main(["solve", str(d)]) == 0
    out = capsys.readouterr().out
    assert f"12 used, 6 rejected (6 of them gave {obj['partial_points']} face points)" in out
    assert "rejected scan 12: only 2 of 3 corner faces found; its face points used" in out
