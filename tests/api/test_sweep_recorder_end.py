"""The end of a sweep's recording (api/sweeps.py _Recorder.finish): after the last pass the
recorder waits for a scan and a pose measured after the robot settled as long as newer data
keeps coming (a busy host's drivers deliver late), and fails the sweep when nothing newer comes
for drain_s before that, so that a sweep cut short never reads as done."""

from __future__ import annotations

import numpy as np
import pytest

from api.sweeps import RecordingBehind, SweepOptions, _Job, _Recorder
from cellcal.scan import Scan
from cellcal.sweep import SweepWriter, read_sweep
from drivers.base import ScanBatch, StampedPose, StampedScan

PERIOD_US = 1667
T0 = 1000.0  # host s of the first scan
JOIN_S = 60.0  # s: a bound on the recorder's end, not a wait


class _LateFeed:
    """Scanner and pose-stream stand-in: each latest() / take() hands out the next batch (empty
    batches once they are used up), as drivers that deliver a backlog one poll at a time."""

    def __init__(self, scan_batches, pose_batches):
        self.scan_batches, self.pose_batches = list(scan_batches), list(pose_batches)
        self.poses = self
        self.unstamped_reasons = {}

    def latest(self):
        return self.scan_batches.pop(0) if self.scan_batches else ScanBatch([], 0)

    def take(self):
        return self.pose_batches.pop(0) if self.pose_batches else ScanBatch([], 0)


def _feed(n: int) -> _LateFeed:
    """n scans at 600 Hz and a pose beside each, one of each per poll."""
    scan = Scan(np.full(841, 1500.0), np.radians(-35.0), np.radians(1 / 12))
    scans, poses = [], []
    for k in range(n):
        t = T0 + k * PERIOD_US * 1e-6
        scans.append(ScanBatch([StampedScan(scan, t, t + 0.002, k + 1, k + 1, 10_000 + k * PERIOD_US, 0)], 0))
        poses.append(ScanBatch([StampedPose(np.eye(4), t + 0.001, float(k), t)], 0))
    return _LateFeed(scans, poses)


def _recorder(tmp_path, feed) -> tuple[_Recorder, SweepWriter]:
    writer = SweepWriter.create(tmp_path / "s", {"target": {"kind": "none"}})
    options = SweepOptions(drain_s=0.2, poll_s=0.005, scan_timeout_s=JOIN_S, pose_timeout_s=JOIN_S)
    job = _Job("swp-x", tmp_path / "s", np.stack([np.eye(4), np.eye(4)]), ("from", "to"), options, writer, runner=None)
    return _Recorder(job, feed, feed, on_error=lambda e: None), writer


def test_a_backlog_delivered_late_is_recorded_to_the_end_however_long_it_takes(tmp_path):
    """300 polls of late data (more than drain_s at any poll rate): every scan and pose is
    written, no error."""
    n = 300
    rec, writer = _recorder(tmp_path, _feed(n))
    rec.start()
    rec.finish(T0 + (n - 1) * PERIOD_US * 1e-6, JOIN_S)  # settled at the last scan's time
    assert not rec.is_alive() and rec.error is None, rec.error
    writer.close()
    sweep = read_sweep(tmp_path / "s")
    assert len(sweep.scans) == n and sweep.pose_stamps_s.size == n


def test_data_that_stops_short_of_the_settle_fails_the_recording_saying_how_far(tmp_path):
    n = 50
    rec, writer = _recorder(tmp_path, _feed(n))
    rec.start()
    settled = T0 + 2.0  # the robot settled 2 s after the first scan; the data ends at 0.08 s
    rec.finish(settled, JOIN_S)
    assert not rec.is_alive()
    assert isinstance(rec.error, RecordingBehind), rec.error
    last = T0 + (n - 1) * PERIOD_US * 1e-6
    assert f"measured {settled - last:.2f} s before" in str(rec.error) and "the data is kept" in str(rec.error)
    writer.close()
    assert len(read_sweep(tmp_path / "s").scans) == n  # what came is written


@pytest.mark.parametrize("settled_offset_s", [None, -1.0])
def test_a_recording_that_reached_the_settle_or_had_none_to_reach_ends_cleanly(tmp_path, settled_offset_s):
    rec, writer = _recorder(tmp_path, _feed(20))
    rec.start()
    rec.finish(None if settled_offset_s is None else T0 + settled_offset_s, JOIN_S)
    assert not rec.is_alive() and rec.error is None
    writer.close()
