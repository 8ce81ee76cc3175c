"""Simulated sweeps (cellcal/simsweep.py): the scans agree with the truth they were made from.

Small sweeps (a 120 mm path at 250 mm/s, about 0.6 s a pass) keep each test to a second or two.
Tolerances: a noise-free reading is off its surface by at most half the 0.1 mm range resolution
(measured: 0.050 mm nozzle, 0.045 mm corner); a noisy one by at most lambda plus that.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.cloud import build_cloud
from cellcal.errors import CalibrationError
from cellcal.scanner_model import LMS4121R
from cellcal.simsweep import (
    RANGE_RESOLUTION_MM,
    CornerScene,
    Motion,
    beam_dt_s,
    paper_nozzle,
    simulate_sweep,
    write_sim_sweep,
)
from cellcal.sweep import read_sweep
from cellcal.trajectory import PlannedSegment, PlannedTrack, PoseTrack

SPEED = 250.0  # mm/s
OFFSET_S = 0.008  # at 250 mm/s, 2 mm of smear when ignored
HALF_STEP = 0.5 * RANGE_RESOLUTION_MM + 1e-9


def small(target="nozzle", seed=5, **kw):
    args = dict(target=target, speed_mm_s=SPEED, time_offset_s=OFFSET_S, sweep_mm=120.0, noise_mm=0.0)
    args.update(kw)
    return simulate_sweep(np.random.default_rng(seed), **args)


def base_points(sim, times_of_scan):
    """(K, 3) base-frame points of every return, each beam through the motion's true pose at
    times_of_scan(scan k) + i * beam_dt_s; and (K,) the scan index of each point."""
    # Every return of every scan through one pose_at call (scans share the fan's beam count).
    valid = np.array([s.scan.valid() for s in sim.scans])  # (S, n)
    xy = np.array([s.scan.points_xy() for s in sim.scans])  # (S, n, 2)
    t0 = np.array([times_of_scan(k) for k in range(len(sim.scans))])
    dt = np.array([s.beam_dt_s for s in sim.scans])
    t = t0[:, None] + dt[:, None] * np.arange(valid.shape[1])
    T = sim.motion.pose_at(t[valid] - sim.pose_stamps_s[0]) @ sim.truth["T_tool_lidar"]
    pts = np.einsum("nij,nj->ni", T[:, :3, :2], xy[valid]) + T[:, :3, 3]
    return pts, np.nonzero(valid)[0]


@pytest.fixture(scope="module")
def nozzle():
    return small("nozzle")


@pytest.fixture(scope="module")
def corner():
    return small("inner-corner")


@pytest.fixture(scope="module")
def outer():
    return small("outer-corner", seed=3)


@pytest.fixture(scope="module")
def noisy():
    """Both scenes with lambda = 2 mm uniform range noise."""
    return {"nozzle": small("nozzle", noise_mm=2.0, seed=6), "corner": small("inner-corner", noise_mm=2.0, seed=6)}


def test_beam_timing_is_the_fans_share_of_a_mirror_turn():
    # 1/12 deg of 360 deg at 600 Hz: 0.386 us a beam, 0.324 ms over the 841 beams.
    assert beam_dt_s(LMS4121R, 600.0) == pytest.approx(1.0 / (12 * 360 * 600), rel=1e-12)
    assert 840 * beam_dt_s(LMS4121R, 600.0) == pytest.approx(0.324e-3, abs=1e-6)


@pytest.mark.parametrize("which", ["nozzle", "corner", "outer"])
def test_points_cast_back_at_true_beam_times_lie_on_the_scene(which, request):
    sim = request.getfixturevalue(which)
    p, _ = base_points(sim, lambda k: sim.true_scan_times_s[k])
    d = sim.scene.distance_mm(p)
    assert p.shape[0] > 100_000
    assert np.max(d) <= HALF_STEP


@pytest.mark.parametrize("which", ["nozzle", "corner"])
def test_noisy_points_stay_within_lambda_of_the_scene(which, noisy):
    sim = noisy[which]
    p, _ = base_points(sim, lambda k: sim.true_scan_times_s[k])
    d = sim.scene.distance_mm(p)
    assert np.max(d) <= 2.0 + HALF_STEP
    # Uniform noise along the ray: the spread is that of U[-2, 2] (sd 1.155 mm) shrunk by the
    # incidence, so well above the quantisation alone.
    assert 0.5 < np.sqrt(np.mean(d**2)) < 1.2


def test_ignoring_the_offset_at_250_mm_s_puts_points_off_the_corner(corner):
    on = base_points(corner, lambda k: corner.true_scan_times_s[k])[0]
    off = base_points(corner, lambda k: corner.scans[k].scan_stamp_s)[0]
    rms_on = np.sqrt(np.mean(corner.scene.distance_mm(on) ** 2))
    rms_off = np.sqrt(np.mean(corner.scene.distance_mm(off) ** 2))
    # 8 ms at 250 mm/s is 2 mm along the scan plane's normal; measured 0.020 vs 0.74 mm RMS (the
    # first is the 0.1 mm range resolution's, at most 0.029 mm).
    assert rms_on < 0.04
    assert rms_off > 0.3


def test_ignoring_the_offset_splits_the_nozzles_bottom_face_between_the_passes(noisy):
    # The bottom face is level and the motion along it, so a wrong time slides its points
    # within its plane: forward by v * dt in one pass, back in the other (docs/protocols/
    # moving-scans.md, "Time"). Its centre along x per pass: measured 0.009 mm apart with the
    # true times, 3.28 mm apart with the offset ignored (2 x 250 mm/s x 8 ms = 4 mm at full
    # speed; less where the ramps at the ends cross the face).
    sim = noisy["nozzle"]
    c = np.asarray(sim.truth["center_mm"])
    split = {}
    for name, times in (("true", lambda k: sim.true_scan_times_s[k]), ("ignored", lambda k: sim.scans[k].scan_stamp_s)):
        p, k = base_points(sim, times)
        rel = p - c
        bottom = np.abs(rel[:, 2]) < 3.0
        x = [rel[bottom & (sim.scan_pass[k] == q), 0].mean() for q in (0, 1)]
        split[name] = x[1] - x[0]
    assert abs(split["true"]) < 0.05
    assert 2.5 < split["ignored"] < 4.0


def test_stamps_lag_the_true_times_by_the_offset_with_the_stated_jitter(nozzle):
    sim = nozzle  # simulate_sweep's default jitter, 50 us
    assert sim.truth["offset_jitter_s"] == 50e-6
    stamps = np.array([s.scan_stamp_s for s in sim.scans])
    err = stamps + sim.truth["time_offset_s"] - sim.true_scan_times_s
    assert len(stamps) > 500
    # The mean of n errors of sd 50 us is within 3 sd / sqrt(n); the sample sd within 10 %.
    assert abs(err.mean()) < 3 * 50e-6 / np.sqrt(len(stamps))
    assert err.std(ddof=1) == pytest.approx(50e-6, rel=0.1)
    assert np.all(np.diff(stamps) > 0)
    # The true times run at the scan rate, every beam inside the pose stream.
    assert np.allclose(np.diff(sim.true_scan_times_s), 1 / 600.0, rtol=0, atol=1e-12)
    last_beam = sim.true_scan_times_s + 840 * sim.scans[0].beam_dt_s
    assert sim.true_scan_times_s[0] >= sim.pose_stamps_s[0] and last_beam[-1] <= sim.pose_stamps_s[-1]


def test_the_recorded_poses_rebuild_the_scene_through_the_pose_track(nozzle):
    # What a cloud builder does: the pose stream (250 Hz), interpolated at stamp + offset.
    track = PoseTrack(nozzle.pose_stamps_s, nozzle.T_base_tool)
    T_tl = nozzle.truth["T_tool_lidar"]
    worst = 0.0
    for s in nozzle.scans:
        v = s.scan.valid()
        poses = track.at(s.beam_stamps_s()[v] + nozzle.truth["time_offset_s"])
        assert poses.ok.all()
        T = poses.T_base_tool @ T_tl
        p = np.einsum("nij,nj->ni", T[:, :3, :2], s.scan.points_xy()[v]) + T[:, :3, 3]
        worst = max(worst, float(np.max(nozzle.scene.distance_mm(p))))
    # Quantisation (0.05 mm), the stamps' 50 us jitter (0.0125 mm sd at 250 mm/s along x, which
    # only the rim shows) and interpolating the speed ramps; measured 0.050 mm.
    assert worst < 0.15


def test_the_cloud_builder_reads_the_offset_with_the_simulators_sign(corner):
    # cellcal.cloud maps beam i to scan_stamp_s + i * beam_dt_s + time_offset_s on the pose
    # clock; the truth's offset must put the corner's points back on its plates, its negative
    # (a sign slip) smears them by 2 x 250 mm/s x 8 ms.
    sweep = corner.sweep()
    d = {}
    for sign in (1.0, -1.0):
        cloud = build_cloud(sweep, corner.truth["T_tool_lidar"], sign * corner.truth["time_offset_s"])
        assert cloud.scans_used == len(corner.scans) or sign < 0
        d[sign] = corner.scene.distance_mm(cloud.points_mm)
    # Measured: max 0.058 mm (quantisation, the stamps' 50 us jitter, the pose interpolation)
    # against 1.47 mm RMS.
    assert np.max(d[1.0]) < 0.18
    assert np.sqrt(np.mean(d[-1.0] ** 2)) > 0.6


def test_the_nozzles_bottom_face_is_seen_in_both_passes(nozzle):
    p, k = base_points(nozzle, lambda i: nozzle.true_scan_times_s[i])
    c = np.asarray(nozzle.truth["center_mm"])
    rel = p - c
    on_bottom = (np.abs(rel[:, 2]) <= HALF_STEP) & (np.hypot(rel[:, 0], rel[:, 1]) < 60.0)
    passes = nozzle.scan_pass[k]
    for pass_ in (0, 1):
        bottom = rel[on_bottom & (passes == pass_)]
        # The scan plane crosses the whole 120 mm face in each pass: points from edge to edge.
        assert bottom.shape[0] > 1000
        assert bottom[:, 0].min() < -55.0 and bottom[:, 0].max() > 55.0
    # The side seen too (the scanner passes 300 mm to one side): points on the cylinder above the face.
    r = np.hypot(rel[:, 0], rel[:, 1])
    assert np.count_nonzero((np.abs(r - 60.0) <= 0.1) & (rel[:, 2] > 10.0) & (rel[:, 2] < 290.0)) > 1000


def test_motion_runs_the_passes_forward_and_back_at_the_speed():
    scene, waypoints = paper_nozzle(sweep_mm=120.0)
    m = Motion(waypoints, speed_mm_s=250.0, accel_mm_s2=1000.0, passes=3, dwell_s=0.1)
    t = np.linspace(0.0, m.duration_s, 20001)
    x = m.pose_at(t)[:, 0, 3]
    v = np.gradient(x, t)
    assert x[0] == waypoints[0, 0, 3] and x[-1] == waypoints[1, 0, 3]  # three passes end at the far end
    assert np.max(np.abs(v)) == pytest.approx(250.0, rel=1e-3)
    assert np.max(np.abs(np.gradient(v, t))) < 1000.0 * 1.05
    assert list(np.unique(m.pass_at(t))) == [-1, 0, 1, 2]
    assert np.all(v[m.pass_at(t) == 1] <= 0.5)  # the second pass runs back (0.5 mm/s: the gradient at its ends)
    assert np.min(v) == pytest.approx(-250.0, rel=1e-3)
    # 120 mm at 250 mm/s with 1000 mm/s^2 ramps: 0.48 + 0.25 s a pass, and the two dwells.
    assert m.duration_s == pytest.approx(3 * (120 / 250 + 250 / 1000) + 0.2, abs=1e-12)


def test_orientation_turns_with_the_distance_between_waypoints():
    from scipy.spatial.transform import Rotation

    W = np.repeat(np.eye(4)[None], 2, axis=0)
    W[1, :3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    W[1, 0, 3] = 100.0
    m = Motion(W, speed_mm_s=100.0, accel_mm_s2=1e6, passes=1, dwell_s=0.0)
    T = m.pose_at(np.array([0.5 * m.duration_s]))[0]
    # Halfway along (the ramps are symmetric): 15 deg about z.
    assert T[0, 3] == pytest.approx(50.0, abs=1e-9)
    assert Rotation.from_matrix(T[:3, :3]).magnitude() == pytest.approx(np.radians(15.0), abs=1e-12)


def test_same_seed_same_sweep_bit_for_bit_other_seed_other(tmp_path):
    a, b, c = (small("inner-corner", seed=s, noise_mm=2.0, passes=1, sweep_mm=60.0) for s in (11, 11, 12))
    for x, y in zip(a.scans, b.scans):
        assert np.array_equal(x.scan.ranges_mm, y.scan.ranges_mm) and x.scan_stamp_s == y.scan_stamp_s
    assert np.array_equal(a.T_base_tool, b.T_base_tool)
    assert not np.array_equal(a.T_base_tool, c.T_base_tool)
    write_sim_sweep(tmp_path / "a", a, seed=11)
    write_sim_sweep(tmp_path / "b", b, seed=11)
    for name in ("sweep.json", "scans.jsonl", "poses.jsonl", "truth.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_written_sweep_reads_back_as_simulated(tmp_path, nozzle):
    write_sim_sweep(tmp_path / "s", nozzle, seed=5)
    got = read_sweep(tmp_path / "s")
    want = nozzle.sweep()
    assert got.meta == {**want.meta, "seed": 5}
    assert got.target == {"kind": "nozzle", "diameter_mm": 120.0}
    assert len(got.scans) == len(want.scans)
    for x, y in zip(got.scans, want.scans):
        assert x.index == y.index and x.scan_stamp_s == y.scan_stamp_s and x.beam_dt_s == y.beam_dt_s
        assert np.array_equal(x.scan.ranges_mm, y.scan.ranges_mm)
    assert np.array_equal(got.pose_stamps_s, want.pose_stamps_s)
    assert np.allclose(got.T_base_tool, want.T_base_tool, rtol=0, atol=1e-9)
    assert np.allclose(got.truth["T_tool_lidar"], nozzle.truth["T_tool_lidar"], rtol=0, atol=1e-12)
    assert got.truth["time_offset_s"] == OFFSET_S
    assert got.truth["center_mm"] == list(nozzle.scene.center_mm) and got.truth["axis"] == [0.0, 0.0, 1.0]


def test_corner_truth_gives_the_planes_the_points_lie_on(corner):
    p, _ = base_points(corner, lambda k: corner.true_scan_times_s[k])
    planes = np.asarray(corner.truth["planes_base"])
    d = np.abs(p @ planes[:, :3].T - planes[:, 3])
    assert np.max(d.min(axis=1)) <= HALF_STEP
    assert corner.sweep().target == {"kind": "inner-corner"}


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        ({"speed_mm_s": 0.0}, "speed_mm_s 0.0 must be a finite number > 0"),
        ({"speed_mm_s": float("nan")}, "speed_mm_s nan"),
        ({"passes": 0}, "passes 0 must be an integer >= 1"),
        ({"passes": 1.5}, "passes 1.5"),
        ({"passes": None}, "passes None must be an integer >= 1"),
        ({"target": "ladle"}, "target 'ladle' is not one of 'nozzle', 'inner-corner', 'outer-corner'"),
        ({"rate_hz": -600.0}, "rate_hz -600.0"),
        ({"pose_rate_hz": 0.0}, "pose_rate_hz 0.0"),
        ({"time_offset_s": float("inf")}, "time_offset_s inf must be a finite number"),
        ({"offset_jitter_s": -1e-6}, "offset_jitter_s -1e-06 must be a finite number >= 0"),
        ({"noise_mm": -1.0}, "noise_mm -1.0 must be finite and >= 0"),
        ({"accel_mm_s2": 0.0}, "accel_mm_s2 0.0"),
        ({"dwell_s": -0.1}, "dwell_s -0.1"),
        ({"speed_mm_s": 0.5}, "more than 120 s"),
        ({"waypoints": np.eye(4)[None]}, "waypoints must be (W, 4, 4) with W >= 2"),
        ({"waypoints": np.stack([np.eye(4), np.eye(4)])}, "waypoints 0 and 1 are at the same place"),
        ({"waypoints": np.stack([np.eye(4), 2 * np.eye(4)])}, "waypoint 1 is not a rigid transform"),
        ({"target": "nozzle", "scene": CornerScene()}, "does not match the CornerScene given (inner-corner)"),
        ({"target": "outer-corner", "scene": CornerScene()}, "does not match the CornerScene given (inner-corner)"),
    ],
)
def test_bad_parameters_are_refused_naming_them(kw, words):
    args = dict(target="nozzle", speed_mm_s=SPEED, sweep_mm=120.0)
    args.update(kw)
    with pytest.raises(CalibrationError, match="simulate_sweep: ") as e:
        simulate_sweep(np.random.default_rng(0), **args)
    assert words in str(e.value)



# --- poses from the planned motion (no pose stream) ------------------------------------------


def test_motion_is_its_plan_back_to_back():
    _, waypoints = paper_nozzle(sweep_mm=120.0)
    m = Motion(waypoints, speed_mm_s=250.0, accel_mm_s2=1000.0, passes=2, dwell_s=0.1)
    segs = m.plan.segments
    assert len(segs) == 2 and segs[0].start_s == 0.1 and segs[1].start_s == pytest.approx(0.1 + 0.73, abs=1e-12)
    assert np.array_equal(segs[0].T_to, segs[1].T_from) and np.array_equal(segs[1].T_to, waypoints[0])
    t = np.linspace(0.1, m.duration_s - 0.1, 999)
    assert np.array_equal(m.pose_at(t), m.plan.at(t).T_base_tool)


@pytest.fixture(scope="module")
def exact():
    """A noise-free, jitter-free two-pass nozzle sweep at 250 mm/s (the issue's nozzle case)."""
    return small("nozzle", seed=8, offset_jitter_s=0.0)


def common_beams(a, b):
    """Row indices (ia, ib) of the beams both clouds hold."""
    key_a, key_b = a.scan_index * 100_000 + a.beam_index, b.scan_index * 100_000 + b.beam_index
    _, ia, ib = np.intersect1d(key_a, key_b, return_indices=True)
    return ia, ib


def test_a_planned_sweep_builds_the_streamed_cloud(tmp_path, exact):
    write_sim_sweep(tmp_path / "p", exact, poses="planned")
    planned = read_sweep(tmp_path / "p")
    assert planned.pose_stamps_s.size == 0 and (tmp_path / "p" / "poses.jsonl").read_bytes() == b""
    assert planned.meta["motion"]["source"] == "planned" and planned.meta["motion"]["passes"] == 2
    X = exact.truth["T_tool_lidar"]
    cloud = build_cloud(planned, X, OFFSET_S)
    streamed = build_cloud(exact.sweep(), X, OFFSET_S)
    assert cloud.pose_source == "planned" and streamed.pose_source == "stream"
    # The plan covers the motion only: the scans of the dwells before and after are dropped.
    dwell_scans = int(np.sum(exact.scan_pass < 0))
    assert cloud.scans_used == len(exact.scans) - dwell_scans == streamed.scans_used - dwell_scans
    assert set(cloud.scans_dropped) == {"before_stream", "after_stream"}
    ia, ib = common_beams(cloud, streamed)
    assert ia.size == len(cloud)
    # The plan is the truth; the 250 Hz stream chords it by a dt^2 / 8 = 2 um while accelerating
    # at 1000 mm/s^2 (measured 2.0e-3 mm).
    assert np.abs(cloud.points_mm[ia] - streamed.points_mm[ib]).max() < 6e-3
    assert np.max(exact.scene.distance_mm(cloud.points_mm)) <= HALF_STEP  # on the nozzle to the range rounding
    in_memory = exact.sweep(poses="planned").planned_motion
    assert [g.start_s for g in in_memory] == [g.start_s for g in planned.planned_motion]


def test_a_plan_started_10_ms_late_moves_the_cruising_points_back_along_the_motion(exact):
    X = exact.truth["T_tool_lidar"]
    sweep = exact.sweep(poses="planned")
    on_time = build_cloud(sweep, X, OFFSET_S)
    late = tuple(PlannedSegment(g.T_from, g.T_to, g.start_s + 0.010, g.speed_mm_s, g.accel_mm_s2)
                 for g in sweep.planned_motion)
    shifted = build_cloud(sweep, X, OFFSET_S, track=PlannedTrack(late))
    ia, ib = common_beams(on_time, shifted)
    # While cruising on both plans (0.25 s ramps at 1000 mm/s^2 to 250 mm/s), a beam's pose is
    # the one 10 ms earlier on the path: 2.5 mm back along the pass, the orientation unchanged.
    m = exact.motion
    tau = on_time.stamp_s[ia] - exact.start_s
    seg = m.plan.segment_at(tau)
    since = tau - np.array([g.start_s for g in m.plan.segments])[seg]
    cruising = (seg >= 0) & (since > 0.25 + 0.010) & (since < 120.0 / 250.0)
    assert cruising.sum() > 10_000
    move = shifted.points_mm[ib] - on_time.points_mm[ia]
    direction = np.where(seg == 0, 1.0, -1.0)[cruising]  # pass 0 runs +x, pass 1 back
    assert np.abs(move[cruising, 0] + 2.5 * direction).max() < 1e-6  # mm
    assert np.abs(move[cruising, 1:]).max() < 1e-6
