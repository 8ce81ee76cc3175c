"""PoseTrack: poses between stream samples against analytic motions; refusal outside and in gaps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from cellcal.errors import CalibrationError
from cellcal.geometry import exp_so3, make_T
from cellcal.trajectory import (
    GAP_PERIODS,
    PlanError,
    PlannedSegment,
    PlannedTrack,
    PoseTrack,
    apply_fans_by_beam,
    track_of,
)

T0 = 1_700_000_000.0  # host epoch seconds
PERIOD_S = 1 / 250  # EGM's pose rate
R_MOUNT = exp_so3([0.3, -0.2, 1.0])
P0 = np.array([1200.0, -300.0, 900.0])


def stream(motion, n=500, period=PERIOD_S, t0=T0):
    """(stamps (n,), poses (n, 4, 4)) of motion(dt) -> (R, p) sampled every period."""
    stamps = t0 + np.arange(n) * period
    return stamps, np.stack([make_T(*motion(t - t0)) for t in stamps])


def line(v):
    return lambda dt: (R_MOUNT, P0 + np.asarray(v) * dt)


def assert_rigid(T):
    R = T[:, :3, :3]
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-12
    assert np.all(np.linalg.det(R) > 0)
    assert np.array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(T), 1)))


def test_constant_speed_line_is_reproduced_to_rounding():
    v = np.array([80.0, -20.0, 5.0])  # mm/s, a MoveL
    stamps, T = stream(line(v))
    q = np.random.default_rng(0).uniform(stamps[0], stamps[-1], 100_000)
    got = PoseTrack(stamps, T).at(q)
    assert got.ok.all() and set(got.reason) == {""}
    # Linear interpolation is exact on a line: measured 0 mm and 1e-16 in the rotation.
    assert np.abs(got.T_base_tool[:, :3, 3] - (P0 + np.outer(q - T0, v))).max() < 1e-9  # mm
    assert np.abs(got.T_base_tool[:, :3, :3] - R_MOUNT).max() < 1e-12
    assert_rigid(got.T_base_tool)


def test_constant_rate_turn_slerps_exactly_and_chords_the_arc():
    """Turning at 0.5 rad/s about a fixed axis while the flange runs on a 300 mm circle: slerp
    follows a constant-rate rotation exactly; the position follows the chord, off the arc by
    at most the sagitta r (1 - cos(omega period / 2)) = 1.5e-4 mm."""
    omega, radius = 0.5, 300.0
    axis = np.array([0.2, 0.5, -0.3]) / np.linalg.norm([0.2, 0.5, -0.3])

    def turn(dt):
        return R_MOUNT @ exp_so3(axis * omega * dt), P0 + radius * np.array([np.cos(omega * dt), np.sin(omega * dt), 0])

    stamps, T = stream(turn)
    q = np.random.default_rng(1).uniform(stamps[0], stamps[-1], 100_000)
    got = PoseTrack(stamps, T).at(q)
    assert got.ok.all()
    true = np.stack([make_T(*turn(dt)) for dt in q[:5000] - T0])
    # Matrix entries, not an arccos angle (which cannot resolve below ~1e-6 deg).
    assert np.abs(got.T_base_tool[:5000, :3, :3] - true[:, :3, :3]).max() < 1e-12  # measured 6e-16
    arc = P0 + radius * np.column_stack([np.cos(omega * (q - T0)), np.sin(omega * (q - T0)), np.zeros_like(q)])
    p_err = np.linalg.norm(got.T_base_tool[:, :3, 3] - arc, axis=1)
    sagitta = radius * (1 - np.cos(omega * PERIOD_S / 2))
    # mm: never beyond the chord's sagitta, give or take the speed times the stamps' resolution
    # at 1.7e9 s (150 mm/s x 2.4e-7 s = 3.6e-5 mm; measured 1.4e-8 mm beyond the sagitta).
    assert p_err.max() <= sagitta + omega * radius * np.spacing(T0)
    assert p_err.max() >= 0.99 * sagitta  # and the chord is what it interpolates (200 times an interval)
    assert_rigid(got.T_base_tool)


def test_orientation_is_scipys_slerp_even_for_large_steps():
    rng = np.random.default_rng(2)
    stamps = np.cumsum(rng.uniform(0.002, 0.006, 60))
    rot = Rotation.from_rotvec(rng.normal(size=(60, 3)))  # steps of ~90 deg between poses
    T = np.stack([make_T(R, rng.uniform(-1000, 1000, 3)) for R in rot.as_matrix()])
    q = rng.uniform(stamps[0], stamps[-1], 20_000)
    got = PoseTrack(stamps, T, max_gap_s=1.0).at(q)
    want = Slerp(stamps, rot)(q).as_matrix()
    assert np.abs(got.T_base_tool[:, :3, :3] - want).max() < 1e-12  # measured 1.2e-15
    assert_rigid(got.T_base_tool)


def test_a_pose_on_a_stamp_is_that_pose():
    rng = np.random.default_rng(3)
    stamps = T0 + np.arange(10) * PERIOD_S
    T = np.stack([make_T(exp_so3(rng.normal(size=3)), rng.uniform(-1000, 1000, 3)) for _ in range(10)])
    got = PoseTrack(stamps, T).at(stamps)
    assert got.ok.all()
    np.testing.assert_allclose(got.T_base_tool, T, rtol=0, atol=1e-12)


def test_span_edges_are_inside_and_beyond_them_refused():
    stamps, T = stream(line([80.0, 0.0, 0.0]), n=20)
    ulp = np.spacing(stamps[-1])
    q = np.array([stamps[0] - ulp, stamps[0], stamps[-1], stamps[-1] + ulp, stamps[0] - 10.0, stamps[-1] + 10.0])
    got = PoseTrack(stamps, T).at(q)
    assert got.ok.tolist() == [False, True, True, False, False, False]
    assert got.reason.tolist() == ["before_stream", "", "", "after_stream", "before_stream", "after_stream"]
    assert np.isnan(got.T_base_tool[~got.ok]).all() and np.isfinite(got.T_base_tool[got.ok]).all()
    np.testing.assert_allclose(got.T_base_tool[[1, 2]], T[[0, -1]], rtol=0, atol=1e-12)


def test_gaps_longer_than_max_gap_are_refused_with_reason():
    stamps, T = stream(line([80.0, 0.0, 0.0]), n=40)
    keep = np.ones(40, bool)
    keep[10:14] = False  # a 5-period hole between stamps 9 and 14
    keep[25] = False  # a 2-period hole between stamps 24 and 26: bridged by default (3 x median)
    s, P = stamps[keep], T[keep]
    track = PoseTrack(s, P)
    # The median period, to the stamps' resolution at 1.7e9 s (2.4e-7 s).
    assert track.max_gap_s == pytest.approx(GAP_PERIODS * PERIOD_S, rel=1e-4)
    in_hole = np.linspace(stamps[9], stamps[14], 7)[1:-1]
    in_short = np.linspace(stamps[24], stamps[26], 7)[1:-1]
    got = track.at(np.concatenate([in_hole, [stamps[9], stamps[14]], in_short]))
    assert got.reason.tolist() == ["gap"] * 5 + ["", ""] + [""] * 5
    assert np.isnan(got.T_base_tool[:5]).all()
    # The bridged hole is still a line: interpolated across it exactly.
    assert np.abs(got.T_base_tool[7:, 0, 3] - (P0[0] + 80.0 * (in_short - T0))).max() < 1e-9
    # An explicit max_gap_s refuses the shorter hole too, and stays refused with any asked order.
    strict = PoseTrack(s, P, max_gap_s=1.5 * PERIOD_S).at(in_short[::-1])
    assert strict.reason.tolist() == ["gap"] * 5 and not strict.ok.any()


def test_mixed_times_keep_their_order_and_counts():
    stamps, T = stream(line([0.0, 250.0, 0.0]), n=100)
    rng = np.random.default_rng(4)
    q = rng.uniform(stamps[0] - 0.1, stamps[-1] + 0.1, 10_000)  # unsorted
    got = PoseTrack(stamps, T).at(q)
    assert got.T_base_tool.shape == (10_000, 4, 4) and got.ok.shape == got.reason.shape == (10_000,)
    assert np.array_equal(got.reason == "before_stream", q < stamps[0])
    assert np.array_equal(got.reason == "after_stream", q > stamps[-1])
    assert np.array_equal(got.ok, (q >= stamps[0]) & (q <= stamps[-1]))
    assert np.abs(got.T_base_tool[got.ok, 1, 3] - (P0[1] + 250.0 * (q[got.ok] - T0))).max() < 1e-9
    assert PoseTrack(stamps, T).at(np.array([])).T_base_tool.shape == (0, 4, 4)


@pytest.mark.parametrize(
    "stamps, poses, kw, words",
    [
        ([0.0], np.eye(4)[None], {}, "at least 2"),
        ([0.0, 0.0, 1.0], np.tile(np.eye(4), (3, 1, 1)), {}, "stamp 1 (0.0 s) does not follow"),
        ([0.0, 2.0, 1.0], np.tile(np.eye(4), (3, 1, 1)), {}, "stamp 2 (1.0 s) does not follow"),
        ([0.0, np.nan], np.tile(np.eye(4), (2, 1, 1)), {}, "stamp 1 is not finite"),
        ([0.0, 1.0], np.tile(np.eye(4), (3, 1, 1)), {}, "shape (3, 4, 4)"),
        ([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)), {"max_gap_s": 0.0}, "not a time > 0"),
    ],
)
def test_bad_streams_are_refused(stamps, poses, kw, words):
    with pytest.raises(CalibrationError) as e:
        PoseTrack(stamps, poses, **kw)
    assert words in str(e.value)


def test_a_non_finite_time_is_refused():
    track = PoseTrack([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(CalibrationError, match="asked time 1 is not finite"):
        track.at([0.5, np.nan])


def test_apply_maps_tool_points_as_the_poses_do():
    rng = np.random.default_rng(5)
    stamps = np.cumsum(rng.uniform(0.003, 0.005, 80))
    T = np.stack([make_T(exp_so3(rng.normal(size=3)), rng.uniform(-1000, 1000, 3)) for _ in range(80)])
    track = PoseTrack(stamps, T)
    q = rng.uniform(stamps[0] - 0.01, stamps[-1] + 0.01, 20_000)
    x = rng.uniform(-2500.0, 2500.0, (20_000, 3))  # mm, tool frame
    poses = track.at(q)
    mapped = track.apply(q, x)
    assert np.array_equal(mapped.ok, poses.ok) and np.array_equal(mapped.reason, poses.reason)
    assert 0 < mapped.ok.sum() < 20_000  # both kinds, over several of PoseTrack's passes of 8192
    want = np.einsum("nij,nj->ni", poses.T_base_tool[:, :3, :3], x) + poses.T_base_tool[:, :3, 3]
    assert np.abs(mapped.points_mm[mapped.ok] - want[mapped.ok]).max() < 1e-9  # mm; measured 0 (the same arithmetic)
    assert np.isnan(mapped.points_mm[~mapped.ok]).all()
    with pytest.raises(CalibrationError, match=r"points_tool_mm has shape \(19999, 3\), needs \(20000, 3\)"):
        track.apply(q, x[1:])


# --- apply_fans: whole scans, each beam at its own time ------------------------------------


def fan_case(rng, n_scans=400, n_beams=120, period=PERIOD_S):
    """A random rigid stream (turning faster from pose to pose, up to 15 rad a period), and
    scans of n_beams beams 0 to 50 us apart (up to 6 ms a scan, more than a 250 Hz period:
    scans cross 0, 1 or 2 stamps) with a (3, n) fan of directions, an origin and ranges up to
    2.5 m, tool frame."""
    stamps = T0 + np.cumsum(rng.uniform(0.8, 1.2, 60)) * period
    T = np.stack([make_T(exp_so3(rng.normal(size=3) * 0.3 * k), rng.uniform(-1000, 1000, 3)) for k in range(60)])
    track = PoseTrack(stamps, T)
    t0 = rng.uniform(stamps[0] - 0.01, stamps[-1] + 0.005, n_scans)
    dts = rng.uniform(0.0, 5e-5, n_scans)
    D = exp_so3([0.1, 0.2, 0.3])[:, :2] @ np.stack([np.cos(np.linspace(-2, 2, n_beams)), np.sin(np.linspace(-2, 2, n_beams))])
    origin = np.array([40.0, -25.0, 120.0])
    ranges = rng.uniform(0.0, 2500.0, (n_scans, n_beams))
    return track, t0, dts, ranges, D, origin


def test_apply_fans_is_the_track_applied_beam_by_beam():
    rng = np.random.default_rng(21)
    track, t0, dt, ranges, D, origin = fan_case(rng)
    got = track.apply_fans(t0, dt, ranges, D, origin)
    n = ranges.shape[1]
    times = t0[:, None] + np.arange(n) * dt[:, None]
    crossed = np.searchsorted(track.stamps_s, times[:, -1]) - np.searchsorted(track.stamps_s, times[:, 0])
    inside = (times[:, 0] >= track.stamps_s[0]) & (times[:, -1] <= track.stamps_s[-1])
    assert {0, 1, 2} <= set(crossed[inside].tolist())  # scans inside one interval and across one or two stamps
    q = ranges[:, :, None] * D.T[None] + origin  # (S, n, 3) tool frame
    want = track.apply(times.reshape(-1), q.reshape(-1, 3))
    beam_ok = want.ok.reshape(-1, n)
    assert np.array_equal(got.ok, beam_ok.all(axis=1))
    assert 0 < got.ok.sum() < got.ok.size
    # The same rotation formula, rearranged: measured 1.4e-12 mm at 2.5 m.
    assert np.abs(got.points_mm[got.ok] - want.points_mm.reshape(-1, n, 3)[got.ok]).max() < 1e-9
    assert np.isnan(got.points_mm[~got.ok]).all()
    # A scan refused names its first beam without a pose.
    first = np.argmin(beam_ok, axis=1)
    reasons = want.reason.reshape(-1, n)[np.arange(len(t0)), first]
    assert got.reason[~got.ok].tolist() == reasons[~got.ok].tolist()
    assert {"before_stream", "after_stream"} <= set(got.reason.tolist())
    # The by-beam route of any other track gives the same, at() and apply() alike.
    for wrapped in (track, type("AtOnly", (), {"at": track.at, "span_s": track.span_s})()):
        by_beam = apply_fans_by_beam(wrapped, t0, dt, ranges, D, origin)
        assert np.array_equal(by_beam.ok, got.ok) and np.array_equal(by_beam.reason, got.reason)
        assert np.abs(by_beam.points_mm[got.ok] - got.points_mm[got.ok]).max() < 1e-9


def test_apply_fans_refuses_a_scan_in_a_gap_but_not_one_ending_on_its_stamp():
    stamps, T = stream(line([80.0, 0.0, 0.0]), n=40)
    keep = np.ones(40, bool)
    keep[10:14] = False  # a hole between stamps 9 and 14
    track = PoseTrack(stamps[keep], T[keep])
    dt = PERIOD_S / 10
    t0 = np.array([stamps[9] - 9 * dt, stamps[9] - 5 * dt, stamps[14], stamps[20]])  # the first ends on stamp 9
    D = np.tile(R_MOUNT.T[:, :1], (1, 10))  # along base x
    got = track.apply_fans(t0, np.full(4, dt), np.full((4, 10), 1000.0), D, np.zeros(3))
    assert got.ok.tolist() == [True, False, True, True] and got.reason.tolist() == ["", "gap", "", ""]
    # Beam times relative to T0 (at 1.7e9 s a stamp itself is only good to 2.4e-7 s, 2e-5 mm at
    # 80 mm/s; apply_fans takes the beams' offsets from beam 0 as exactly).
    beam_x = P0[0] + 1000.0 + 80.0 * ((t0 - T0)[:, None] + np.arange(10) * dt)
    assert np.abs(got.points_mm[got.ok][..., 0] - beam_x[got.ok]).max() < 1e-9  # mm, a line is exact


def test_apply_fans_refuses_bad_arguments_naming_them():
    track = PoseTrack([0.0, 1.0], np.tile(np.eye(4), (2, 1, 1)))
    good = dict(t0_s=[0.1], dt_s=[1e-6], ranges_mm=np.ones((1, 3)), directions=np.ones((3, 3)), origin_mm=np.zeros(3))
    for key, value, words in (("dt_s", [1e-6, 1e-6], "dt_s has shape"), ("directions", np.ones((3, 2)), "directions"),
                              ("ranges_mm", np.full((1, 3), np.nan), "ranges_mm holds a value that is not finite"),
                              ("dt_s", [-1e-6], "negative beam spacing"), ("origin_mm", np.zeros(2), "origin_mm")):
        with pytest.raises(CalibrationError, match=words):
            track.apply_fans(**{**good, key: value})


# --- PlannedTrack: the planned MoveLs, without a pose stream -------------------------------


def plan_segments(start=10.0, speed=100.0, accel=1000.0, wait=0.5):
    """Out 200 mm along x turning 20 deg about z, a wait of ``wait`` s, and back."""
    A = make_T(R_MOUNT, P0)
    B = make_T(exp_so3([0.0, 0.0, np.radians(20.0)]) @ R_MOUNT, P0 + [200.0, 0.0, 0.0])
    out_s = 200.0 / speed + speed / accel
    return [PlannedSegment(A, B, start, speed, accel), PlannedSegment(B, A, start + out_s + wait, speed, accel)]


def test_planned_track_moves_by_the_trapezoid_and_turns_with_the_distance():
    track = PlannedTrack(plan_segments())
    assert track.pose_source == "planned"
    # 200 mm at 100 mm/s with 1000 mm/s^2 ramps: 0.1 s up, 1.9 s cruising... 2.1 s a segment.
    assert track.span_s == pytest.approx((10.0, 10.0 + 2.1 + 0.5 + 2.1), abs=1e-12)
    tau = np.array([0.0, 0.05, 0.1, 1.0, 2.0, 2.05, 2.1, 2.3, 2.6])
    got = track.at(10.0 + tau)
    s = np.array([0.0, 1.25, 5.0, 95.0, 195.0, 198.75, 200.0, 200.0, 200.0])  # mm: a t^2 / 2, cruise, ramp down, wait
    assert got.ok.all()
    assert np.abs(got.T_base_tool[:, 0, 3] - (P0[0] + s)).max() < 1e-9
    turned = Rotation.from_matrix(np.einsum("ji,njk->nik", R_MOUNT, got.T_base_tool[:, :3, :3])).magnitude()
    assert np.abs(turned - np.radians(20.0) * s / 200.0).max() < 1e-12  # slerp by the distance travelled
    back = track.at([10.0 + 2.6 + 0.1])  # 5 mm into the way back
    assert back.T_base_tool[0, 0, 3] == pytest.approx(P0[0] + 195.0, abs=1e-9)
    assert track.segment_at(10.0 + np.array([-0.1, 1.0, 2.3, 3.0, 4.7, 4.8])).tolist() == [-1, 0, -1, 1, 1, -1]


def test_planned_track_refuses_times_outside_the_plan_and_maps_points():
    track = PlannedTrack(plan_segments())
    got = track.at([9.99, 14.71, 12.0])
    assert got.reason.tolist() == ["before_stream", "after_stream", ""] and np.isnan(got.T_base_tool[:2]).all()
    x = np.array([[10.0, 20.0, 30.0]] * 3)
    mapped = track.apply([9.99, 14.71, 12.0], x)
    assert mapped.ok.tolist() == [False, False, True] and np.isnan(mapped.points_mm[:2]).all()
    T = got.T_base_tool[2]
    assert np.abs(mapped.points_mm[2] - (T[:3, :3] @ x[2] + T[:3, 3])).max() < 1e-9


@pytest.mark.parametrize("change, field", [
    (lambda s: [s[0], PlannedSegment(s[1].T_from, s[1].T_to, s[0].start_s + 1.0, 100.0, 1000.0)], "segments[1].start_s"),
    (lambda s: [s[0], PlannedSegment(make_T(R_MOUNT, P0 + [200.0, 0.01, 0.0]), s[1].T_to, s[1].start_s, 100.0, 1000.0)],
     "segments[1].from"),
    (lambda s: [PlannedSegment(s[0].T_from, s[0].T_from, 10.0, 100.0, 1000.0)], "segments[0].to"),
    (lambda s: [PlannedSegment(s[0].T_from, s[0].T_to, 10.0, 0.0, 1000.0)], "segments[0].speed_mm_s"),
    (lambda s: [], "segments"),
])
def test_a_plan_that_cannot_be_followed_is_refused_naming_the_field(change, field):
    with pytest.raises(PlanError) as e:
        PlannedTrack(change(plan_segments()))
    assert e.value.field == field and field in str(e.value)


def test_track_of_takes_the_stream_else_the_plan_else_refuses():
    stamps, T = stream(line([80.0, 0.0, 0.0]), n=20)
    plan = tuple(plan_segments())
    with_stream = type("S", (), {"pose_stamps_s": stamps, "T_base_tool": T, "planned_motion": plan, "path": None})()
    assert isinstance(track_of(with_stream), PoseTrack)
    assert track_of(with_stream, max_gap_s=0.5).max_gap_s == 0.5
    planned = type("S", (), {"pose_stamps_s": np.zeros(0), "T_base_tool": np.zeros((0, 4, 4)),
                             "planned_motion": plan, "path": None})()
    assert isinstance(track_of(planned), PlannedTrack)
    neither = type("S", (), {"pose_stamps_s": np.zeros(0), "T_base_tool": np.zeros((0, 4, 4)),
                             "planned_motion": None, "path": "/data/sweep-7"})()
    with pytest.raises(CalibrationError, match="sweep /data/sweep-7: poses.jsonl holds no poses and sweep.json no planned"):
        track_of(neither)


def test_planned_fans_are_the_plan_applied_beam_by_beam():
    # Scans everywhere: before, on the ramps, cruising, standing between the segments, across
    # phases, after. Cruising and standing scans take the waypoint track's fan path.
    track = PlannedTrack(plan_segments())
    rng = np.random.default_rng(22)
    n = 200
    t0 = np.sort(rng.uniform(9.9, 14.8, 3000))
    dt = np.full(t0.size, 2e-6)
    D = exp_so3([0.2, -0.1, 0.4])[:, :2] @ np.stack([np.cos(np.linspace(-1, 1, n)), np.sin(np.linspace(-1, 1, n))])
    ranges = rng.uniform(0.0, 2500.0, (t0.size, n))
    got = track.apply_fans(t0, dt, ranges, D, np.array([40.0, -25.0, 120.0]))
    want = apply_fans_by_beam(track, t0, dt, ranges, D, np.array([40.0, -25.0, 120.0]))
    assert np.array_equal(got.ok, want.ok) and np.array_equal(got.reason, want.reason)
    assert {"before_stream", "after_stream", ""} == set(got.reason.tolist())
    assert np.abs(got.points_mm[got.ok] - want.points_mm[got.ok]).max() < 1e-9  # mm; measured 2e-12
    assert np.isnan(got.points_mm[~got.ok]).all()
    seg = track.segment_at(t0)
    assert (seg == -1).sum() > 100 and (seg == 0).sum() > 1000 and (seg == 1).sum() > 1000  # standing and moving
