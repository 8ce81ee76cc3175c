"""Partial scans in a service campaign (api/runner.py): a target whose scan shows two faces of
the fixture is stored with its settled pose and stamps, flagged as partial, counted apart in the
events, kept once across a resume, and its face points enter POST /v1/campaigns/{id}/calibrate
(cellcal.partial). On the fake SICK scanner (CoLa-B, the real driver) and the in-process arm
double, through the service's REST API."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

from api.app import create_app
from api.devices import Devices
from api.events import RunStarted, SampleStored, StateChanged
from api.runner import REJECTED_FILE, CampaignState, RunOptions, create_campaign, device_after, is_partial_sample
from api.security import KeyRing, Principal, Role, hash_key
from api.settings import settings_from_dict
from api.simcell import cell_settings_dict
from cellcal.calibrate import solve
from cellcal.dataset import Campaign, read_campaign
from cellcal.geometry import exp_so3, log_so3, make_T
from cellcal.partial import is_partial_candidate
from cellcal.scan import Scan
from cellcal.sim import sample_tool_poses
from drivers.sick.device import SickLMS4000
from drivers.sim.scanner import FakeLMS4121R

from doubles import CELL, ScriptedRobot
from waiting import wait_until

KEYS = {"read": "k-read", "operate": "k-operate"}
H = {role: {"X-API-Key": key} for role, key in KEYS.items()}
N_FULL, N_TWO = 12, 10
# The link is lost at this move (1-based): the run fails, a start resumes it.
FAIL_ON_MOVE = 12
# The plan's CAD mount: the true one off by 1 deg and 4 mm.
CAD_MOUNT = CELL.T_tool_lidar @ make_T(exp_so3(np.radians(1.0) * np.array([0.6, 0.0, -0.8])), [0.0, 4.0, 0.0])


def _targets() -> tuple[np.ndarray, list[int]]:
    """(N_FULL + N_TWO, 4, 4) flange poses, full and two-face views interleaved; the indices of
    the two-face ones."""
    rng = np.random.default_rng(21)
    full, two = sample_tool_poses(CELL, N_FULL, rng), sample_tool_poses(CELL, N_TWO, rng, faces=2)
    order = rng.permutation(N_FULL + N_TWO)
    order = np.r_[order[order < 3], order[order >= 3]]  # three full views first: the check's start
    targets = np.concatenate([full, two])[order]
    return targets, sorted(int(k) for k in np.flatnonzero(order >= N_FULL))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One campaign over the targets: the link lost at FAIL_ON_MOVE fails it, POST start resumes
    it to the end. Yields (client, campaign id, targets, two-face target indices, events)."""
    tmp = tmp_path_factory.mktemp("partial")
    targets, two = _targets()
    with FakeLMS4121R(port=0, noise_mm=2.0, variants=4, seed=5) as fake:
        raw = cell_settings_dict("abb", "127.0.0.1", fake.address, rws_port=1, egm_port=1)
        raw["service"] = {"data_dir": str(tmp / "data")}
        settings = settings_from_dict(raw)
        robots = []

        def make_robot(s):
            # the double's own workspace limits (the cell's orientation limit would refuse
            # sampled views: that is the planner's concern, not this test's)
            r = ScriptedRobot(fake, targets[0], fail_on_move=None if robots else FAIL_ON_MOVE)
            robots.append(r)
            return r

        devices = Devices(settings, robot_factory=make_robot, scanner_factory=lambda s: SickLMS4000(*fake.address))
        keyring = KeyRing({hash_key(k): Principal(f"{role}-client", Role[role]) for role, k in KEYS.items()})
        app = create_app(settings, keyring=keyring, devices=devices)
        with TestClient(app) as client:
            store, runner = app.state.store, app.state.runner
            cid = create_campaign(store, tmp / "campaigns", targets,
                                  RunOptions(speed_mm_s=900, scans_per_pose=3, reconnect_s=0.0),
                                  {"fixture": {"kind": "inner-corner"}}, T_tool_lidar_nominal=CAD_MOUNT,
                                  T_base_corner_nominal=CELL.T_base_corner)
            runner.start(cid)
            assert runner.wait(300)
            assert store.campaign(cid).status == CampaignState.FAILED, runner.job.error
            robots[0].fail_on_move = None
            r = client.post(f"/v1/campaigns/{cid}/start", headers=H["operate"])
            assert r.status_code == 200, r.text
            assert runner.wait(300)
            wait_until(lambda: store.campaign(cid).status == CampaignState.DONE, 30.0, "campaign done")
            yield client, cid, targets, two, runner.events.since(0, cid)


def _campaign(client, cid) -> Campaign:
    return read_campaign(client.get(f"/v1/campaigns/{cid}", headers=H["read"]).json()["directory"])


def test_two_face_targets_are_stored_with_their_pose_and_stamps_and_flagged(run):
    client, cid, targets, two, _ = run
    camp = _campaign(client, cid)
    assert not (camp.path / REJECTED_FILE).exists()  # nothing rejected: every target is a sample
    by_target = {s.extra["target_index"]: s for s in camp.samples}
    assert sorted(by_target) == list(range(len(targets))) and len(camp.samples) == len(targets)
    partial = sorted(t for t, s in by_target.items() if is_partial_sample(s))
    assert partial == two
    for t, s in by_target.items():
        # the settled pose of the target (the double settles on it), scanned after settling
        assert np.abs(s.T_base_tool - targets[t]).max() < 1e-6, t
        assert all(device_after(u, s.extra["settle_device_us"]) for u in s.extra["scan_device_us"])
        assert s.scan_stamp_s >= s.robot_stamp_s and s.extra["scans_combined"] == 3
        if t in two:
            assert s.extra["corner"] is False and "consistency" not in s.extra
            assert is_partial_candidate(s.scan, s.extra["reason"]) and "of 3" in s.extra["reason"], s.extra["reason"]
        else:
            assert "corner" not in s.extra and s.extra["consistency"]["basis"] in ("nominal fixture", "CAD mount", "fitted mount")


def test_events_and_the_record_count_partial_samples_apart(run):
    client, cid, targets, two, events = run
    stored = [e for e in events if e["type"] == SampleStored.kind]
    assert [e["target"] for e in stored] == list(range(len(targets)))
    assert [e["target"] for e in stored if "reason" in e] == two
    # partial: how many partial samples the campaign holds once the event's sample is stored
    assert [e.get("partial", 0) for e in stored] == [sum(t in two for t in range(e["target"] + 1)) for e in stored]
    assert [e["samples"] for e in stored] == list(range(1, len(targets) + 1))
    final = events[-1]
    assert final["type"] == StateChanged.kind and final["state"] == CampaignState.DONE
    assert final["samples"] == len(targets) and final["partial"] == N_TWO
    detail = client.get(f"/v1/campaigns/{cid}", headers=H["read"]).json()
    assert detail["sample_count"] == len(targets)
    # the detail marks each partial sample (sample index order: the targets' order, one each)
    assert [k for k, smp in enumerate(detail["samples"]) if not smp["corner"]] == two
    prog = client.get(f"/v1/campaigns/{cid}/progress", headers=H["read"]).json()
    assert prog["samples"] == len(targets) and prog["progress_percent"] == 100.0


def test_a_resumed_campaign_keeps_its_partial_samples_once(run):
    client, cid, targets, two, events = run
    failed_at = FAIL_ON_MOVE - 1  # the target whose move lost the link
    starts = [e for e in events if e["type"] == RunStarted.kind]
    assert [(e["already"], e["samples"]) for e in starts] == [(0, 0), (failed_at, failed_at)]
    assert any(t < failed_at for t in two) and any(t >= failed_at for t in two)  # partial ones on both sides
    camp = _campaign(client, cid)
    assert [s.extra["target_index"] for s in camp.samples] == list(range(len(targets)))
    # the run after the resume counted the stored partial samples in, not again
    after = [e for e in events if e["type"] == SampleStored.kind and e["target"] >= failed_at]
    assert after[0].get("partial", 0) == sum(t <= failed_at for t in two)


def _error6(T) -> np.ndarray:
    """(6,) error against the simulated truth: rotation about tool x, y, z (rad), translation
    along them (mm), the uncertainty's own axes."""
    return np.r_[log_so3(T[:3, :3] @ CELL.T_tool_lidar[:3, :3].T), T[:3, 3] - CELL.T_tool_lidar[:3, 3]]


def _error(T) -> tuple[float, float]:
    """(rotation error, deg; translation error, mm) against the simulated truth."""
    e = _error6(T)
    return float(np.degrees(np.linalg.norm(e[:3]))), float(np.linalg.norm(e[3:]))


def test_calibrate_over_rest_uses_the_partial_samples(run):
    """Measured on 7 such service campaigns (this plan and 6 more seeds; which of the fake's
    scans a sample combines varies with timing, so the figures vary run to run): with the partial
    samples the error is 0.72x (rotation) / 0.78x (translation) of the corner samples' alone on
    average, the largest sd 0.74-0.88x; one campaign's error may still come out a little larger
    with them (at most by 0.0010 deg / 0.043 mm measured), and the error with them stood within
    d^2 = 11.2 of its covariance (6 dof). Bounds: no worse than without by 3x that excess, d^2
    under chi2(6) at 0.999, every axis's sd smaller."""
    client, cid, _, two, _ = run
    camp = _campaign(client, cid)
    r = client.post(f"/v1/campaigns/{cid}/calibrate", json={}, headers=H["operate"])
    assert r.status_code == 201, r.text
    res = r.json()["result"]
    partial_index = tuple(s.index for s in camp.samples if is_partial_sample(s))
    assert len(partial_index) == N_TWO and tuple(res["scans_partial"]) == partial_index
    assert res["partial_points"] > 2 * 40 * N_TWO  # two faces of at least 40 beams each
    # the corner samples are the solve's full scans; the partial ones stay rejected as corner readings
    assert res["scans_used"] == N_FULL and set(res["scans_used_indices"]).isdisjoint(partial_index)
    assert {x["index"] for x in res["scans_rejected"]} == set(partial_index)
    T = np.array(r.json()["T_tool_lidar"]["matrix"])
    e = _error6(T)
    cov = np.array(res["uncertainty"]["covariance"])
    assert float(e @ np.linalg.solve(cov, e)) < 22.5
    full = Campaign(None, camp.meta, tuple(s for s in camp.samples if not is_partial_sample(s)), None)
    alone = solve(full)
    assert alone.scans_partial == ()
    (with_rot, with_t), (alone_rot, alone_t) = _error(T), _error(alone.T_tool_lidar)
    print(f"with partial: {with_rot:.4f} deg {with_t:.3f} mm; without: {alone_rot:.4f} deg {alone_t:.3f} mm")
    assert with_rot <= alone_rot + 0.003 and with_t <= alone_t + 0.13  # deg, mm
    assert np.all(np.array(res["uncertainty"]["sd_rot_deg"]) < alone.uncertainty.sd_rot_deg)
    assert np.all(np.array(res["uncertainty"]["sd_trans_mm"]) < alone.uncertainty.sd_trans_mm)


def test_a_scan_without_enough_returns_is_no_partial_candidate():
    """The runner's and the solve's one test: returns, and a reason other than a disagreeing pose."""
    r = np.zeros(841)
    r[:100] = 1500.0
    fan = (np.radians(-70.0), np.radians(140.0 / 840))
    assert is_partial_candidate(Scan(r, *fan), "only 2 of 3 faces found")
    assert not is_partial_candidate(Scan(r, *fan), "corner pose disagrees with the other scans by 3.00 deg / 9.0 mm")
    assert not is_partial_candidate(Scan(np.zeros(841), *fan), "no returns")
