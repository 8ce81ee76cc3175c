"""The stop-and-scan campaign runner (api/runner.py) on the fake SICK scanner (real CoLa-B, the
project's SICK driver) and an in-process robot double on the simulated arm. The protocol-level
runs against the ABB and UR fakes are in tests/e2e."""

import json
import time

import numpy as np
import pytest

from api.events import EventLog, LinkLost, LinkRestored, ResumeSkipped, SampleStored, StateChanged
from api.runner import (
    REJECTED_FILE,
    CampaignRunner,
    CampaignState,
    RunnerBusy,
    RunOptions,
    create_campaign,
    median_scan,
)
from api.store import Store
from cellcal.calibrate import solve
from cellcal.dataset import read_campaign
from cellcal.geometry import exp_so3, make_T, rotation_error_deg, translation_error_mm
from cellcal.scan import Scan
from cellcal.sim import sample_tool_poses
from drivers.sick.device import SickLMS4000
from drivers.sim.scanner import FakeLMS4121R

from doubles import CELL, Devices, ScriptedRobot
from waiting import wait_until

# The plan's CAD mount: the true one off by 1.5 deg and 5 mm (the planner's mount margin).
CAD_MOUNT = CELL.T_tool_lidar @ make_T(exp_so3(np.radians(1.5) * np.array([0.6, -0.48, 0.64])), [3.0, 4.0, 0.0])

@pytest.fixture()
def cell(tmp_path):
    targets = sample_tool_poses(CELL, 14, np.random.default_rng(3))
    with FakeLMS4121R(port=0, noise_mm=2.0, variants=4, seed=5) as fake:
        sick = SickLMS4000(*fake.address)
        sick.connect()
        sick.start()
        store = Store(tmp_path / "db.sqlite3")
        yield fake, sick, store, targets, tmp_path
        sick.close()
        store.close()


def _campaign(store, tmp_path, targets, mount=CAD_MOUNT, **opt):
    return create_campaign(store, tmp_path / "campaigns", targets, RunOptions(speed_mm_s=900, **opt),
                           {"fixture": {"kind": "inner-corner"}}, T_tool_lidar_nominal=mount,
                           T_base_corner_nominal=None if mount is None else CELL.T_base_corner)


def test_runs_a_plan_to_a_campaign_that_calibrates(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0])
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets, scans_per_pose=3)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == len(targets)
    camp = read_campaign(rec.directory)
    assert [s.extra["target_index"] for s in camp.samples] == list(range(len(targets)))
    assert all(s.extra["scans_combined"] == 3 for s in camp.samples)
    assert all(s.scan_stamp_s >= s.robot_stamp_s for s in camp.samples)  # scanned after settling
    kinds = [e["type"] for e in events.since(0, cid)]
    assert kinds.count(SampleStored.kind) == len(targets) and kinds[-1] == StateChanged.kind
    res = solve(camp, method="joint")
    assert rotation_error_deg(res.T_tool_lidar[:3, :3], CELL.T_tool_lidar[:3, :3]) < 0.05  # deg
    assert translation_error_mm(res.T_tool_lidar, CELL.T_tool_lidar) < 0.5  # mm


def test_a_target_without_the_corner_is_kept_aside_and_the_run_goes_on(cell):
    fake, sick, store, targets, tmp = cell
    away = targets.copy()
    away[4] = make_T(np.eye(3), [0.0, 0.0, 2500.0])  # looks at nothing
    runner = CampaignRunner(store, Devices(ScriptedRobot(fake, targets[0]), sick))
    cid = _campaign(store, tmp, away[:8], scans_per_pose=2)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == 7
    rejected = [json.loads(line) for line in (read_campaign(rec.directory).path / REJECTED_FILE).read_text().splitlines()]
    assert [r["target_index"] for r in rejected] == [4] and "scan" in rejected[0]


def test_a_link_back_within_reconnect_s_costs_one_retake_not_the_run(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0], fail_on_move=4)
    robot.link_down_s = 0.5  # s, inside reconnect_s
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets[:8], scans_per_pose=2, reconnect_s=3.0)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == 8
    assert [s.extra["target_index"] for s in read_campaign(rec.directory).samples] == list(range(8))
    ev = [e for e in events.since(0, cid) if e["type"] in (LinkLost.kind, LinkRestored.kind)]
    assert [(e["type"], e["target"]) for e in ev] == [(LinkLost.kind, 3), (LinkRestored.kind, 3)]
    assert robot.connects >= 2  # refused while down, then connected
    assert robot.moves == 9  # target 3 was moved to twice


def test_a_link_that_stays_down_fails_the_run_after_reconnect_s(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0], fail_on_move=3)
    robot.link_down_s = 60.0
    runner = CampaignRunner(store, Devices(robot, sick))
    cid = _campaign(store, tmp, targets[:6], scans_per_pose=2, reconnect_s=0.6)
    t0 = time.monotonic()
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.FAILED and rec.sample_count == 2
    assert "target 2" in runner.job.error and "DriverConnectionError" in runner.job.error
    assert time.monotonic() - t0 >= 0.6  # s: it did try for reconnect_s


def test_link_loss_fails_the_run_and_a_restart_resumes_without_retaking(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0], fail_on_move=6)
    runner = CampaignRunner(store, Devices(robot, sick))
    cid = _campaign(store, tmp, targets[:10], scans_per_pose=2, reconnect_s=0.0)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.FAILED and rec.sample_count == 5
    before = read_campaign(rec.directory).samples
    # A new service on the same store: nothing is running, the failed campaign resumes.
    robot.fail_on_move = None
    runner2 = CampaignRunner(store, Devices(robot, sick))
    assert runner2.recover() == []
    runner2.start(cid)
    assert runner2.wait(120)
    after = read_campaign(rec.directory).samples
    assert store.campaign(cid).status == CampaignState.DONE
    assert [s.extra["target_index"] for s in after] == list(range(10))
    for a, b in zip(before, after[:5]):  # the samples before the failure are untouched
        assert np.array_equal(a.scan.ranges_mm, b.scan.ranges_mm)
    # the resumed run judged its first new sample against the five stored ones, not afresh
    assert after[5].extra["consistency"]["basis"] == "CAD mount"


def test_pause_resume_abort_and_one_campaign_at_a_time(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0])
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets, scans_per_pose=2)
    other = _campaign(store, tmp, targets[:3])
    runner.start(cid)
    with pytest.raises(RunnerBusy, match="one campaign runs at a time"):
        runner.start(other)
    runner.pause()
    assert events.wait(0, 10)
    wait_until(lambda: store.campaign(cid).status == CampaignState.PAUSED, 60.0, "paused")
    n_paused = store.campaign(cid).sample_count
    moves = robot.moves
    # An absence has no event to wait on: a paused runner must not move in a window far longer
    # than the runner takes between two targets when it runs.
    time.sleep(0.3)
    assert robot.moves == moves  # paused: no motion
    runner.resume()
    wait_until(lambda: store.campaign(cid).sample_count >= n_paused + 2, 60.0, "going on after resume")
    runner.abort()
    assert runner.wait(30)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.ABORTED and rec.sample_count < len(targets)
    with pytest.raises(RunnerBusy, match="no campaign is running"):
        runner.pause()


def test_recover_marks_a_campaign_left_running_interrupted(cell):
    _, _, store, targets, tmp = cell
    cid = _campaign(store, tmp, targets[:3])
    store.update_campaign(cid, status=CampaignState.RUNNING)
    runner = CampaignRunner(store, Devices(None, None))
    assert runner.recover() == [cid]
    assert store.campaign(cid).status == CampaignState.INTERRUPTED


def test_median_scan_combines_valid_returns_and_checks_the_fan():
    a = Scan(np.array([1000.0, 0.0, 1200.0, 0.0]), 0.1, 0.01)
    b = Scan(np.array([1002.0, 0.0, 1204.0, 900.0]), 0.1, 0.01)
    c = Scan(np.array([1001.0, 1500.0, 0.0, 0.0]), 0.1, 0.01)
    m = median_scan([a, b, c])
    # beam 0: median of 3; beam 1: 1 return in 3 -> none; beam 2: 2 of 3 -> their median
    assert m.ranges_mm.tolist() == [1001.0, 0.0, 1202.0, 0.0]
    with pytest.raises(ValueError, match="another fan"):
        median_scan([a, Scan(np.zeros(4), 0.2, 0.01)])


def test_a_robot_that_is_not_armed_fails_the_run_at_once_without_moving(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0])
    robot.disarm()
    runner = CampaignRunner(store, Devices(robot, sick))
    cid = _campaign(store, tmp, targets[:5])
    runner.start(cid)
    assert runner.wait(30)
    assert store.campaign(cid).status == CampaignState.FAILED and robot.moves == 0
    assert "not armed" in runner.job.error
    assert not (read_campaign(store.campaign(cid).directory).path / REJECTED_FILE).exists()  # no target blamed


def test_resume_interrupted_starts_the_campaign_only_with_an_armed_robot(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0])
    cid = _campaign(store, tmp, targets[:6], scans_per_pose=2)
    store.update_campaign(cid, status=CampaignState.RUNNING)  # left running by a killed service
    runner = CampaignRunner(store, Devices(robot, sick))
    assert runner.recover() == [cid]
    robot.disarm()
    assert runner.resume_interrupted() is None and robot.moves == 0
    assert runner.events.since(0, cid)[-1]["type"] == ResumeSkipped.kind
    robot.arm()
    assert runner.resume_interrupted() == cid
    assert runner.wait(60) and store.campaign(cid).status == CampaignState.DONE


def test_a_pose_read_that_times_out_once_is_read_again(cell):
    from drivers.errors import DriverTimeout

    fake, sick, store, targets, tmp = cell

    class Flaky(ScriptedRobot):
        timeouts = 0
        reads = 0

        def _move_to(self, T, speed, timeout_s):
            self.reads = -1  # the settled-pose read inside the move does not count
            return super()._move_to(T, speed, timeout_s)

        def pose(self, timeout_s=None):
            self.reads += 1
            if self.moves == 2 and self.reads == 1 and self.timeouts == 0:  # the read after move 2's scans
                self.timeouts += 1
                raise DriverTimeout("pose read timed out (test double)")
            return super().pose(timeout_s)

    robot = Flaky(fake, targets[0])
    runner = CampaignRunner(store, Devices(robot, sick))
    cid = _campaign(store, tmp, targets[:4], scans_per_pose=2, min_samples=3)
    runner.start(cid)
    assert runner.wait(60)
    assert robot.timeouts == 1 and store.campaign(cid).status == CampaignState.DONE
    assert store.campaign(cid).sample_count == 4


def test_device_after_is_wrap_aware():
    from api.runner import U32, device_after

    assert device_after(100, 100) and device_after(101, 100) and not device_after(99, 100)
    assert device_after(5, U32 - 10)  # just after the wrap is after a settle time just before it
    assert not device_after(U32 - 10, 5)
    assert not device_after(100 + (U32 >> 1), 100)  # half the range ahead counts as behind


def test_samples_are_scanned_after_settling_by_the_fakes_own_log(tmp_path):
    """Each stored sample's scans were measured (the fake's send log: its own schedule) after
    the robot reported settled, and the sample carries their device stamps and the settle time
    on the device clock."""
    from api.runner import device_after

    log_path = tmp_path / "send.jsonl"
    targets = sample_tool_poses(CELL, 6, np.random.default_rng(3))
    with FakeLMS4121R(port=0, noise_mm=2.0, variants=4, seed=5, send_log=str(log_path)) as fake:
        sick = SickLMS4000(*fake.address)
        sick.connect()
        sick.start()
        store = Store(tmp_path / "db.sqlite3")
        try:
            runner = CampaignRunner(store, Devices(ScriptedRobot(fake, targets[0]), sick))
            cid = _campaign(store, tmp_path, targets, scans_per_pose=3)
            runner.start(cid)
            assert runner.wait(120)
            rec = store.campaign(cid)
        finally:
            sick.close()
            store.close()
    assert rec.status == CampaignState.DONE
    truth = {}
    for line in log_path.read_text().splitlines():
        row = json.loads(line)
        truth[row["time_since_startup_us"]] = row["measured_s"]
    for s in read_campaign(rec.directory).samples:
        us, settle = s.extra["scan_device_us"], s.extra["settle_device_us"]
        assert len(us) == len(s.extra["scan_counters"]) == 3
        assert all(device_after(u, settle) for u in us)
        assert all(truth[u] >= s.robot_stamp_s for u in us), "a scan measured before the robot settled was stored"


def test_a_scan_before_the_settle_time_on_the_device_clock_is_not_used(cell):
    """Scans whose host stamps are after the settle time but whose device stamps are not (a
    clock map that moved) are not combined: the device clock has the last word."""
    from api.runner import U32

    fake, sick, store, targets, tmp = cell

    class Late(SickLMS4000):
        """The settle time 40 ms later on the device clock than the host stamps say."""

        def device_time_at(self, wall_s):
            return (super().device_time_at(wall_s) + 40_000) % U32

    late = Late(*fake.address)
    late.connect()
    late.start()
    try:
        runner = CampaignRunner(store, Devices(ScriptedRobot(fake, targets[0]), late))
        cid = _campaign(store, tmp, targets[:4], scans_per_pose=2, min_samples=4)
        runner.start(cid)
        assert runner.wait(120)
        rec = store.campaign(cid)
        assert rec.status == CampaignState.DONE
        for s in read_campaign(rec.directory).samples:
            ahead_us = [(u - s.extra["settle_device_us"]) % U32 for u in s.extra["scan_device_us"]]
            # every scan at or after the shifted settle time; by the host stamp alone the first
            # would be 0-2 ms after the true one, i.e. 38-40 ms before the shifted one
            assert all(a < U32 >> 1 for a in ahead_us), ahead_us
    finally:
        late.close()


class _LaggingView:
    """The scanner fake's pose input, which can lag behind the arm: for the targets in ``serve``
    the fake is shown another target's pose instead, and serves that pose's view with fresh
    stamps (a starved simulator)."""

    def __init__(self, fake, targets):
        self.fake, self.targets = fake, targets
        self.serve: dict[int, int] = {}  # target -> the target whose view it gets
        self.target = 0

    def set_pose(self, T):
        k = self.serve.get(self.target)
        self.fake.set_pose(T if k is None else self.targets[k])


def test_stale_views_are_rejected_with_their_reason_before_they_can_move_the_result(cell):
    fake, sick, store, targets, tmp = cell
    view = _LaggingView(fake, targets)
    view.serve = {6: 5, 9: 1}  # target 6 shows target 5's view; target 9 shows target 1's (not a recent one)

    class Lagging(ScriptedRobot):
        def _move_to(self, T, speed, timeout_s):
            view.target = self.moves  # this move takes target self.moves
            return super()._move_to(T, speed, timeout_s)

    robot = Lagging(view, targets[0])
    runner = CampaignRunner(store, Devices(robot, sick))
    cid = _campaign(store, tmp, targets, scans_per_pose=3)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == len(targets) - 2
    rejected = {r["target_index"]: r for r in
                (json.loads(line) for line in (read_campaign(rec.directory).path / REJECTED_FILE).read_text().splitlines())}
    assert sorted(rejected) == [6, 9]
    assert "repeats the view of target 5" in rejected[6]["reason"]
    assert "does not agree with its pose" in rejected[9]["reason"]
    c = rejected[9]["consistency"]
    assert c["d_trans_mm"] > c["bound_mm"] or c["d_rot_deg"] > c["bound_deg"]
    camp = read_campaign(rec.directory)
    assert all(s.extra["consistency"]["basis"] in ("nominal fixture", "CAD mount", "fitted mount") for s in camp.samples)
    res = solve(camp, method="joint")
    assert rotation_error_deg(res.T_tool_lidar[:3, :3], CELL.T_tool_lidar[:3, :3]) < 0.05  # deg
    assert translation_error_mm(res.T_tool_lidar, CELL.T_tool_lidar) < 0.5  # mm


def _link_events(events, cid):
    return [(e["type"], e["target"], e.get("device")) for e in events.since(0, cid)
            if e["type"] in (LinkLost.kind, LinkRestored.kind)]


def test_a_scanner_that_stalls_and_comes_back_costs_one_retake(cell):
    """A stream that stops for longer than scan_timeout_s (shorter than the driver's own stream
    timeout) is a lost scanner link: link_lost, the target taken again once scans flow."""
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0], after_move=lambda n: fake.stall(2.0) if n == 4 else None)
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets[:7], scans_per_pose=2, scan_timeout_s=1.0, reconnect_s=20.0)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == 7, runner.job.error
    ev = _link_events(events, cid)
    assert (LinkLost.kind, 3, "scanner") in ev and ev[ev.index((LinkLost.kind, 3, "scanner")) + 1] == (LinkRestored.kind, 3, "scanner")
    assert all(b[0] == LinkRestored.kind for a, b in zip(ev[::2], ev[1::2])) and len(ev) % 2 == 0  # each loss came back
    assert robot.moves >= 8  # target 3 was moved to again
    assert [s.extra["target_index"] for s in read_campaign(rec.directory).samples] == list(range(7))


def test_a_scanner_link_that_drops_and_reconnects_costs_one_retake(cell):
    """The scanner's TCP link is reset and the device stays mute for 3 s (the fake drops every
    client, then stalls): the driver reports its link down while it connects again, the runner
    waits for a fresh scan within reconnect_s and takes the target again."""
    fake, sick, store, targets, tmp = cell

    def die(n):
        if n == 3:
            fake.drop()
            fake.stall(3.0)

    robot = ScriptedRobot(fake, targets[0], after_move=die)
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets[:6], scans_per_pose=2, scan_timeout_s=1.0, reconnect_s=30.0)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.DONE and rec.sample_count == 6, runner.job.error
    ev = _link_events(events, cid)
    assert (LinkLost.kind, 2, "scanner") in ev and ev[ev.index((LinkLost.kind, 2, "scanner")) + 1] == (LinkRestored.kind, 2, "scanner")
    assert sick.link_drops >= 1 and sick.reconnects >= 1
    assert [s.extra["target_index"] for s in read_campaign(rec.directory).samples] == list(range(6))


def test_a_scanner_that_stays_silent_fails_the_run_after_reconnect_s_naming_it(cell):
    fake, sick, store, targets, tmp = cell
    robot = ScriptedRobot(fake, targets[0], after_move=lambda n: fake.stall(60.0) if n == 3 else None)
    events = EventLog()
    runner = CampaignRunner(store, Devices(robot, sick), events)
    cid = _campaign(store, tmp, targets[:6], scans_per_pose=2, scan_timeout_s=1.0, reconnect_s=1.0, min_samples=2)
    runner.start(cid)
    assert runner.wait(120)
    rec = store.campaign(cid)
    assert rec.status == CampaignState.FAILED and rec.sample_count == 2
    err = runner.job.error
    assert err.startswith("target 2: ScannerLinkLost") and "the scanner" in err and "did not come back within 1 s" in err
    assert _link_events(events, cid) == [(LinkLost.kind, 2, "scanner")]
    fake.stall(0.0)  # let the fixture close the driver promptly
