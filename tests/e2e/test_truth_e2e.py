"""A campaign on a busy host, judged by the simulated cell's own truth (api/simtruth.py,
drivers/sim/truth.py): CPU hogs and campaign readers beside the cell and the service; every
stored sample's scans must have been measured with the arm at rest at that sample's pose, and
the result must be right (ROT_LIMIT_DEG / TRANS_LIMIT_MM of the hidden truth) or refused as
untrusted.

The figures under heavier load (6 hogs, 50 pollers, 100 SSE followers, 30 poses) come from
benchmarks/bench_campaign_load.py; this test keeps to a load a loaded CI machine survives.
"""

import pytest

from api.simtruth import run_campaign_under_load

# deg, mm against the hidden truth. Measured over 3 runs (seed 3, 12 poses; at load 7 and 30
# with the run's own 2 hogs, and beside 4 more): 0.0022 / 0.0053 / 0.0057 deg, 0.035 / 0.102 /
# 0.089 mm. The error differs run to run (the fakes' noise draws follow the host's timing) at the
# reported sd (0.0039 deg / 0.080 mm an axis), that of test_campaign_e2e.py's 12-pose campaigns,
# whose worst of 16 was 0.0091 deg / 0.196 mm: the same bound, 3.3x / 2.6x that worst, over 6
# reported sd, and about 5x this run's worst.
ROT_LIMIT_DEG, TRANS_LIMIT_MM = 0.03, 0.5


@pytest.mark.parametrize("robot", ["abb"])
def test_a_campaign_beside_hogs_and_readers_stores_no_stale_sample(robot, tmp_path):
    out = run_campaign_under_load(robot, hogs=2, pollers=10, followers=20, n_poses=12, seed=3,
                                  work_dir=tmp_path, campaign_timeout_s=600.0)
    # Right or refused: a host so busy that no scan can be stamped with confidence fails the run
    # with its reason (seen at load 40+), but what was stored must still be true.
    assert out["state"] in ("done", "failed"), out
    if out["state"] == "failed":
        assert out["error"] and "link" in out["error"].lower(), out["error"]
    else:
        assert out["samples"] >= 8
    assert out["samples_checked"] == out["samples"]
    assert out["unverified"] == 0, out["stale_reasons"]  # every stored scan is in the fake's log
    assert out["stale"] == 0, out["stale_reasons"]
    if out["samples"]:
        assert out["pose_offset_mm_max"] < 0.01  # mm: each stored pose is a pose the arm rested at
    if out["state"] != "done":
        return
    assert out["readers"].get("polls", 0) > 0 and out["readers"].get("events", 0) > 0  # the readers read
    if out["trusted"]:
        assert out["error_rot_deg"] <= ROT_LIMIT_DEG and out["error_trans_mm"] <= TRANS_LIMIT_MM, out
    else:
        assert out["trusted"] is False and out["untrusted_reason"]  # refused, with its reason
