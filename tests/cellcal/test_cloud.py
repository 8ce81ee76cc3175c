"""cellcal.cloud: a sweep's beams in the base frame, each with the pose at its own time.

The sweeps (tests/sweep_cases.py) look at a tilted plane along an exactly interpolated
trajectory, so a correctly timed cloud lies on the plane to rounding.
"""

import numpy as np
import pytest
from sweep_cases import POSE_RATE_HZ, T0, X_TRUE, pass_masks, plane_distance, plane_sweep

from cellcal.cloud import build_cloud
from cellcal.errors import CalibrationError
from cellcal.scan import Scan
from cellcal.sweep import Sweep, SweepScan
from cellcal.trajectory import PoseTrack


@pytest.fixture(scope="module")
def sweep():
    return plane_sweep(np.random.default_rng(1))


def test_right_offset_puts_every_point_on_the_plane(sweep):
    cloud = build_cloud(sweep, X_TRUE, 0.004)
    assert cloud.scans_used == len(sweep.scans) and cloud.scans_dropped == {}
    returns = sum(int(s.scan.valid().sum()) for s in sweep.scans)
    assert len(cloud) == returns > 400 * len(sweep.scans)
    # Exact interpolation and exact ranges: rounding only (measured 1.4e-11 mm).
    assert np.max(np.abs(plane_distance(cloud))) < 5e-11


def test_wrong_offset_splits_the_passes_by_the_motion_in_that_time(sweep):
    # Pure translation at 250 mm/s: a 4 ms error moves every point by 1 mm along x, which is
    # 0.5 mm off this plane, toward opposite sides on the forward and the backward pass.
    cloud = build_cloud(sweep, X_TRUE, 0.0)
    dist = plane_distance(cloud)
    forward, backward = pass_masks(cloud)
    assert forward.sum() > 100_000 and backward.sum() > 100_000
    assert np.max(np.abs(dist[forward] + 0.5)) < 5e-11  # mm; measured 1.6e-11
    assert np.max(np.abs(dist[backward] - 0.5)) < 5e-11


def test_each_beam_has_its_own_time_and_pose():
    rng = np.random.default_rng(2)
    # A slow fan (20 us a beam: 17 ms a scan) under a fast yaw: the pose changes along a scan.
    sw = plane_sweep(rng, yaw_rate=0.5, beam_dt_s=2e-5)
    cloud = build_cloud(sw, X_TRUE, 0.004)
    by_index = {s.index: s for s in sw.scans}
    j = len(cloud) // 2
    s = by_index[int(cloud.scan_index[j])]
    assert cloud.stamp_s[j] == pytest.approx(s.scan_stamp_s + cloud.beam_index[j] * 2e-5 + 0.004, abs=1e-12)
    assert np.max(np.abs(plane_distance(cloud))) < 1e-10  # mm; measured 2.5e-11 (rounding of the series in cellcal/trajectory.py)
    # The same data recorded without beam timing (all beams at the scan's stamp) is off the plane.
    flat = build_cloud(plane_sweep(rng, yaw_rate=0.5, beam_dt_s=2e-5, recorded_beam_dt_s=0.0), X_TRUE, 0.004)
    assert np.max(np.abs(plane_distance(flat))) > 2.0  # mm; measured 6.7


def test_the_cloud_is_the_track_applied_beam_by_beam():
    # build_cloud maps a scan inside one pose interval, or each side of the one pose stamp it
    # crosses, from the poses at the ends of that piece; that must be PoseTrack's own pose at
    # every beam. Here under a fast turn, with the LMS4000's beam timing (1 / 864 kHz,
    # docs/protocols/sick.md), against PoseTrack.apply.
    sw = plane_sweep(np.random.default_rng(8), yaw_rate=2.0, beam_dt_s=1 / 864_000)
    cloud = build_cloud(sw, X_TRUE, 0.004)
    track = PoseTrack(sw.pose_stamps_s, sw.T_base_tool)
    t0 = np.array([x.scan_stamp_s + 0.004 for x in sw.scans])
    crossing = np.searchsorted(track.stamps_s, t0) != np.searchsorted(track.stamps_s, t0 + 840 / 864_000)
    assert 0.15 < crossing.mean() < 0.35  # a quarter of the scans cross a pose stamp
    s = {x.index: x for x in sw.scans}
    r = np.array([s[i].scan.ranges_mm[b] for i, b in zip(cloud.scan_index, cloud.beam_index)])
    d = sw.scans[0].scan.directions()[cloud.beam_index]
    p_lidar = np.column_stack([r[:, None] * d, np.zeros(r.size), np.ones(r.size)])
    p_tool = (p_lidar @ X_TRUE.T)[:, :3]
    want = track.apply(cloud.stamp_s, p_tool)
    assert want.ok.all()
    assert np.max(np.abs(cloud.points_mm - want.points_mm)) < 1e-9  # mm; measured 2.1e-10


def test_range_noise_moves_a_point_along_its_beam_only():
    sw = plane_sweep(np.random.default_rng(3), noise_mm=2.0, yaw_rate=0.2)
    sw_clean = plane_sweep(np.random.default_rng(3), yaw_rate=0.2)
    cloud, clean = build_cloud(sw, X_TRUE, 0.004), build_cloud(sw_clean, X_TRUE, 0.004)
    assert np.array_equal(cloud.beam_index, clean.beam_index)  # the noise moves no range out of the window
    by_index = {s.index: s.scan.ranges_mm for s in sw.scans}
    clean_ranges = {s.index: s.scan.ranges_mm for s in sw_clean.scans}
    e = np.array([by_index[i][b] - clean_ranges[i][b] for i, b in zip(cloud.scan_index[::97], cloud.beam_index[::97])])
    moved = np.linalg.norm(cloud.points_mm[::97] - clean.points_mm[::97], axis=1)
    assert np.max(np.abs(moved - np.abs(e))) < 2e-12  # mm; measured 5.3e-13
    dist = plane_distance(cloud)
    assert np.max(np.abs(dist)) <= 2.0  # U[-2, 2] mm along a beam, at most that along the normal
    # With the offset 4 ms off, the passes' means part by 1.0 mm (0.5 mm each way) through the noise.
    wrong = build_cloud(sw, X_TRUE, 0.0)
    d = plane_distance(wrong)
    forward, backward = pass_masks(wrong)
    assert d[backward].mean() - d[forward].mean() == pytest.approx(1.0, abs=0.03)  # mm; measured 0.991


def test_per_point_fields_follow_the_scans(sweep):
    cloud = build_cloud(sweep, X_TRUE, 0.004)
    first = sweep.scans[0]
    valid = np.flatnonzero(first.scan.valid())
    rows = cloud.scan_index == first.index
    assert np.array_equal(cloud.beam_index[rows], valid)
    assert np.all(cloud.rssi[rows] == 100.0)
    assert cloud.stamp_s[rows] == pytest.approx(first.scan_stamp_s + 0.004 + valid * 4e-7, abs=1e-12)
    assert np.all(np.diff(cloud.scan_index) >= 0)
    assert set(np.unique(cloud.scan_index)) == {s.index for s in sweep.scans if s.scan.valid().any()}


def test_zero_ranges_and_missing_rssi_give_no_point_and_nan():
    sw = plane_sweep(np.random.default_rng(4), passes=1)
    s0 = sw.scans[0]
    r = s0.scan.ranges_mm.copy()
    r[::2] = 0.0
    r[1] = np.nan
    blank = SweepScan(s0.index, s0.scan_stamp_s, Scan(r, s0.scan.start_angle_rad, s0.scan.step_rad), s0.beam_dt_s)
    sw = Sweep(sw.meta, (blank, *sw.scans[1:]), sw.pose_stamps_s, sw.T_base_tool)
    cloud = build_cloud(sw, X_TRUE, 0.004)
    rows = cloud.scan_index == s0.index
    want = np.flatnonzero((r > 0) & np.isfinite(r))
    assert np.array_equal(cloud.beam_index[rows], want) and np.all(np.isnan(cloud.rssi[rows]))
    assert np.all(cloud.rssi[~rows] > 0)


def test_scans_outside_the_track_are_dropped_whole_and_counted():
    rng = np.random.default_rng(5)
    # Scans from 19.5 ms before the stream to 20.5 ms after it, and a 44 ms hole in the poses.
    keep = np.ones(round(0.8 * POSE_RATE_HZ) + 1, dtype=bool)
    keep[100:110] = False  # poses 0.400..0.436 s missing: a 44 ms gap around the turnaround
    sw = plane_sweep(rng, scan_span=(-0.0195, 0.8205), pose_keep=keep)
    cloud = build_cloud(sw, X_TRUE, 0.004)
    t_first = np.array([s.scan_stamp_s + 0.004 for s in sw.scans])
    t_last = t_first + 840 * 4e-7
    before = np.sum(t_first < T0)
    after = np.sum(t_last > T0 + 0.8)
    in_gap = np.sum((t_last > T0 + 0.396) & (t_first < T0 + 0.440))
    assert before == 12 and after == 12 and in_gap == 26  # 1/600 s scans in 19.5 ms and in 44 ms
    assert cloud.scans_dropped == {"after_stream": after, "before_stream": before, "gap": in_gap}
    assert cloud.scans_used == len(sw.scans) - before - after - in_gap
    used = {int(i) for i in np.unique(cloud.scan_index)}
    for s, t0, t1 in zip(sw.scans, t_first, t_last):
        inside = T0 <= t0 and t1 <= T0 + 0.8 and not (t1 > T0 + 0.396 and t0 < T0 + 0.440)
        assert (s.index in used) == inside, s.index
    assert np.max(np.abs(plane_distance(cloud))) < 5e-11
    # A gap allowance wider than the hole maps the scans in it (interpolated across 44 ms).
    wide = build_cloud(sw, X_TRUE, 0.004, max_gap_s=0.05)
    assert "gap" not in wide.scans_dropped and wide.scans_used == cloud.scans_used + in_gap


def test_a_scan_straddling_the_stream_start_is_dropped_not_cut():
    sw = plane_sweep(np.random.default_rng(6), beam_dt_s=2e-5, scan_span=(-0.01, 0.5))
    cloud = build_cloud(sw, X_TRUE, 0.004)
    straddling = [s for s in sw.scans if s.scan_stamp_s + 0.004 < T0 < s.scan_stamp_s + 0.004 + 840 * 2e-5]
    assert straddling
    assert not np.isin([s.index for s in straddling], cloud.scan_index).any()


def test_an_empty_sweep_and_bad_arguments():
    sw = plane_sweep(np.random.default_rng(7), passes=1)
    empty = build_cloud(Sweep(sw.meta, (), sw.pose_stamps_s, sw.T_base_tool), X_TRUE)
    assert len(empty) == 0 and empty.points_mm.shape == (0, 3) and empty.scans_used == 0
    bad = X_TRUE.copy()
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="T_tool_lidar is not a finite"):
        build_cloud(sw, bad)
    with pytest.raises(ValueError, match="time_offset_s nan is not finite"):
        build_cloud(sw, X_TRUE, float("nan"))



def test_a_given_track_is_used_and_says_where_its_poses_come_from(sweep):
    default = build_cloud(sweep, X_TRUE, 0.004)
    assert default.pose_source == "stream"
    track = PoseTrack(sweep.pose_stamps_s, sweep.T_base_tool)
    given = build_cloud(sweep, X_TRUE, 0.004, track=track)
    assert given.pose_source == "stream" and np.array_equal(given.points_mm, default.points_mm)
    # Any object with at() and span_s: mapped beam by beam, the same cloud; it says "given".
    foreign = type("Foreign", (), {"at": track.at, "span_s": track.span_s})()
    other = build_cloud(sweep, X_TRUE, 0.004, track=foreign)
    assert other.pose_source == "given" and other.scans_used == default.scans_used
    assert np.abs(other.points_mm - default.points_mm).max() < 1e-9  # mm; measured 2e-12
    assert np.array_equal(other.stamp_s, default.stamp_s) and np.array_equal(other.beam_index, default.beam_index)
    with pytest.raises(ValueError, match="max_gap_s is given with a track"):
        build_cloud(sweep, X_TRUE, 0.004, max_gap_s=0.05, track=track)


def test_a_sweep_with_neither_poses_nor_a_plan_is_refused(sweep):
    bare = Sweep(sweep.meta, sweep.scans, np.zeros(0), np.zeros((0, 4, 4)))
    with pytest.raises(CalibrationError, match="poses.jsonl holds no poses and sweep.json no planned motion"):
        build_cloud(bare, X_TRUE)
