"""PoseTrack: poses between stream samples against analytic motions; refusal outside and in gaps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from cellcal.errors import CalibrationError
from cellcal.geometry import exp_so3, make_T
from cellcal.trajectory import GAP_PERIODS, PoseTrack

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
