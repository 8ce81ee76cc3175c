"""Tests of api.paper.draw and api.paper.experiments: the seed paper's simulation experiments
(section 5.1).

Draw counts are tiny (the statistics themselves are the job of `cellcal reproduce`); what is
tested is that a draw is the paper's simulation and the project's pipeline, that the experiment
drivers return what they say, and that the numbers depend on the seed only.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from api.paper import draw as dr
from api.paper import experiments as ex
from cellcal.corner import CornerLines, corner_candidates_many
from cellcal.errors import CalibrationError
from cellcal.geometry import euler_sum_error_deg, make_T, translation_error_mm
from cellcal.sim import lidar_corner_pose, simulate_campaign


@cache
def scene() -> dr.Scene:
    return dr.make_scene(np.random.default_rng(11))


# --- the simulation and the pipeline pieces ----------------------------------------------------


def test_scene_holds_the_papers_truth_and_noise_free_scans():
    s = scene()
    assert s.n_poses == dr.N_POSES
    np.testing.assert_array_equal(s.truth[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]])  # eq. 20
    np.testing.assert_array_equal(s.truth[:3, 3], [110.0, -160.0, 130.0])  # mm
    assert s.true_ranges_mm.shape == s.face.shape == (50, s.cell.beam.n_beams)
    # every scan shows all three faces
    for k in range(s.n_poses):
        assert set(np.unique(s.face[k])) >= {0, 1, 2}
    # noise-free points lie on their true planes (base frame), to 1e-9 mm
    obs = dr.observations(s, 0.0, None)
    P = obs.points_base(s.truth)
    dist = np.einsum("pi,pi->p", s.planes[obs.face, :3], P) - s.planes[obs.face, 3]
    assert np.abs(dist).max() < 1e-9


@pytest.mark.parametrize("poses", [None, np.array([2, 7, 8, 30, 41])], ids=["all", "subset"])
def test_draw_points_are_those_of_the_simulated_campaign(poses):
    s = scene()
    fast = dr.observations(s, 2.0, np.random.default_rng(5), poses)
    T = s.T_base_tool if poses is None else s.T_base_tool[poses]
    slow = simulate_campaign(s.cell, len(T), np.random.default_rng(5), noise_mm=2.0, T_base_tool=T).observations()
    for name in ("T_base_tool", "scan", "face", "xy_mm", "ray_xy"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))


def test_paper_errors_match_the_geometry_metrics():
    rng = np.random.default_rng(3)
    truth = scene().truth
    # random estimates, a few near the +-180 deg wrap of the Euler angles
    R = Rotation.random(20, random_state=4).as_matrix()
    T = np.array([make_T(r, truth[:3, 3] + rng.normal(0, 5, 3)) for r in R])
    T[0, :3, :3] = Rotation.from_euler("xyz", [179.999, 0.0, -179.999], degrees=True).as_matrix()
    got = dr.paper_errors(T, truth)
    want = np.array([[euler_sum_error_deg(t, truth), translation_error_mm(t, truth)] for t in T])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)  # deg, mm


def test_corner_poses_are_the_identity_reading_of_the_closed_form():
    s = scene()
    obs = dr.observations(s, 2.0, np.random.default_rng(6), np.arange(8))
    T, lines = dr.corner_poses_true_labels(obs)
    assert T.shape == (8, 4, 4) and lines.shape == (8, 3, 2, 2)
    cands = corner_candidates_many(
        [
            CornerLines(lines[k, :, 0], lines[k, :, 1], tuple(obs.xy_mm[(obs.scan == k) & (obs.face == j)] for j in range(3)))
            for k in range(8)
        ],
        "inner",
    )
    want = np.array([next(c.T_lidar_corner for c in cs if c.faces == (0, 1, 2)) for cs in cands])
    np.testing.assert_allclose(T, want, rtol=0, atol=1e-12)


def test_noise_free_corner_poses_are_the_true_ones():
    s = scene()
    obs = dr.observations(s, 0.0, None)
    T, _ = dr.corner_poses_true_labels(obs)
    true = np.array([lidar_corner_pose(s.cell, Tb) for Tb in s.T_base_tool])
    np.testing.assert_allclose(T[:, :3, :3], true[:, :3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:, :3, 3], true[:, :3, 3], atol=1e-6)  # mm


def test_a_noise_free_draw_has_zero_error_for_every_method():
    r = dr.draw(scene(), 0.0, None, paper_iterations=10, carlson_iterations=3)
    assert not r.errors
    assert r.paper.shape == (11, 2) and r.carlson.shape == (4, 2)
    for e in (r.handeye[None], r.paper, r.carlson, r.joint):
        assert np.abs(e).max() < 1e-6  # deg and mm: the corner solve alone is exact


def test_a_draw_whose_start_fails_reports_why_and_skips_the_refinements():
    s = scene()
    # one pose seen five times: no robot motion, so no hand-eye start
    same = np.zeros(5, dtype=int)
    still = dr.Scene(s.cell, s.T_base_tool[same], s.true_ranges_mm[same], s.face[same], s.directions, s.planes)
    r = dr.draw(still, 2.0, np.random.default_rng(0), paper_iterations=3)
    assert set(r.errors) == {"start"} and r.errors["start"]
    assert r.paper.shape == (4, 2) and np.isnan(r.paper).all() and np.isnan(r.joint).all()
    assert not r.refused


def test_refused_and_wild():
    base = {
        "poses": np.arange(3), "handeye": np.zeros(2), "paper": np.zeros((1, 2)), "carlson": np.zeros((0, 2)),
        "joint": np.zeros((1, 2)), "bound": np.zeros(2),
    }
    ok = dr.DrawResult(joint_sd=np.array([0.001, 0.1]), joint_warnings=(), **base)
    assert not ok.refused
    assert dr.DrawResult(joint_sd=np.array([2 * dr.REFUSE_SD_ROT_DEG, 0.1]), joint_warnings=(), **base).refused
    assert dr.DrawResult(joint_sd=np.array([0.001, 2 * dr.REFUSE_SD_TRANS_MM]), joint_warnings=(), **base).refused
    assert dr.DrawResult(joint_sd=np.array([0.001, 0.1]), joint_warnings=("correlated",), **base).refused
    raised = dr.DrawResult(joint_sd=np.full(2, np.nan), joint_warnings=(), errors={"joint": "singular"}, **base)
    assert not raised.refused  # counted as raised, not refused

    e = np.array([[[0.5, 1.0], [1.5, 1.0], [0.5, 11.0], [np.nan, np.nan]]])
    t = ex.Table1Result(
        Ns=np.array([10]), lam_mm=2.0, iterations=10, paper=e, joint=e, bound=e, joint_sd=e,
        refused=np.zeros((1, 4), bool), raised=np.array([[False, False, False, True]]),
    )
    np.testing.assert_array_equal(t.wild("paper"), [[False, True, True, False]])


# --- the experiments ---------------------------------------------------------------------------


@cache
def small_fig6() -> ex.Fig6Result:
    return ex.fig6(np.random.default_rng(21), scene(), lambdas_mm=(0.0, 2.0), draws=4, iterations=10)


def test_fig6_shapes_and_the_refinement_lowers_the_error():
    f = small_fig6()
    assert f.paper.shape == (2, 4, 11, 2)
    assert f.joint.shape[:2] == (2, 4) and f.joint.shape[3] == 2
    assert f.handeye.shape == (2, 4, 2) and f.bound.shape == (2, 2)
    assert np.all(np.isfinite(f.paper)) and np.all(np.isfinite(f.joint)) and np.all(np.isfinite(f.bound))
    assert list(f.failures) == [0, 0]
    assert np.abs(f.paper[0]).max() < 1e-6 and np.abs(f.joint[0]).max() < 1e-6  # lambda = 0: deg, mm
    np.testing.assert_array_equal(f.bound[0], 0.0)
    mean = f.paper[1].mean(axis=0)  # lambda = 2 mm
    assert mean[10, 0] < mean[0, 0] and mean[10, 1] < mean[0, 1]  # E_R deg, E_T mm
    assert np.all(f.bound[1] > 0)
    # the joint estimate starts where the paper's refinement starts
    np.testing.assert_array_equal(f.joint[:, :, 0], f.paper[:, :, 0])
    s = f.summary()
    assert [lv["lambda_mm"] for lv in s["levels"]] == [0.0, 2.0]
    assert len(s["levels"][1]["paper_mean_E_R_deg"]) == 11


def test_joint_is_no_worse_than_the_paper_on_average():
    f = small_fig6()
    paper, joint = f.paper[1, :, -1].mean(axis=0), f.joint[1, :, -1].mean(axis=0)  # lambda = 2 mm
    assert joint[0] <= paper[0] and joint[1] <= paper[1]  # E_R deg, E_T mm


def test_table1_shapes_counts_and_bound():
    t = ex.table1(np.random.default_rng(22), scene(), Ns=(6, 50), draws=3)
    assert t.paper.shape == t.joint.shape == t.bound.shape == t.joint_sd.shape == (2, 3, 2)
    assert t.refused.shape == t.raised.shape == (2, 3)
    assert np.all(np.isfinite(t.paper)) and np.all(np.isfinite(t.joint)) and np.all(np.isfinite(t.bound))
    assert np.all(t.bound > 0)
    rows = t.summary()["rows"]
    assert [r["N"] for r in rows] == [6, 50]
    assert rows[1]["published"] == ex.PUBLISHED_TABLE1[50] and rows[0]["published"] is None
    assert rows[0]["paper_mean_E_R_deg"] == pytest.approx(t.paper[0, :, 0].mean(), rel=1e-12)
    assert rows[0]["joint_sd_E_T_mm"] == pytest.approx(t.joint[0, :, 1].std(ddof=1), rel=1e-12)
    for r in rows:
        assert r["raised"] == 0 and r["wild_paper"] == 0 and 0 <= r["refused_joint"] <= 3
    # fewer poses, a larger bound (expected errors of the best estimator)
    assert t.bound[0].mean(axis=0)[0] > t.bound[1].mean(axis=0)[0]


class _FakeClock:
    """A timer that advances 1 ms per call."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1e-3
        return self.t


def test_table2_same_start_for_both_refinements_and_injected_timer():
    t = ex.table2(np.random.default_rng(23), scene(), runs=2, iterations=20, timer=_FakeClock())
    assert t.paper.shape == t.carlson.shape == (2, 21, 2) and t.joint.shape == (2, 2)
    assert np.all(np.isfinite(t.paper)) and np.all(np.isfinite(t.carlson))
    np.testing.assert_array_equal(t.paper[:, 0], t.carlson[:, 0])  # the same initial value
    for k in ("paper", "carlson", "joint"):
        # the fake clock makes two calls per timed method: 1 ms over its iterations
        assert np.all(t.ms_per_iteration[k] > 0) and np.all(t.ms_per_iteration[k] <= 1.0 + 1e-9)
    np.testing.assert_allclose(t.ms_per_iteration["paper"], 1.0 / 20)  # ms
    s = t.summary()
    assert set(s["methods"]) == {"paper", "carlson", "joint"}
    assert len(s["methods"]["carlson"]["mean_E_R_deg_per_iteration"]) == 21
    assert s["methods"]["paper"]["published"] == ex.PUBLISHED_TABLE2["paper"]

    untimed = ex.table2(np.random.default_rng(23), scene(), runs=2, iterations=20)
    assert np.isnan(untimed.ms_per_iteration["paper"]).all()
    np.testing.assert_array_equal(untimed.paper, t.paper)  # the clock does not change the numbers


def test_iterations_to_reach():
    curve = np.array([[0.1, 2.0], [0.02, 0.5], [0.009, 0.9], [0.011, 0.8], [0.008, 0.7], [0.008, 0.7]])
    t = ex.Table2Result(
        lam_mm=2.0, iterations=5, paper=curve[None], carlson=curve[None] * 10, joint=np.zeros((1, 2)),
        ms_per_iteration={}, bound=np.zeros(2), failures=0,
    )
    assert t.iterations_to_reach("paper") == 4.0  # iteration 3 went back above 0.01 deg
    assert np.isnan(t.iterations_to_reach("carlson"))  # never below


# --- determinism and order independence --------------------------------------------------------


def test_same_seed_same_numbers_in_any_order():
    s = scene()
    plan = ex.table1_plan(np.random.default_rng(31), Ns=(5, 8), draws=2)
    forward = ex.collect_table1(plan, ex.run_plan(s, plan))
    plan2 = ex.table1_plan(np.random.default_rng(31), Ns=(5, 8), draws=2)
    backward = [None] * len(plan2.tasks)
    for i in reversed(range(len(plan2.tasks))):
        backward[i] = ex.run_task(s, plan2.tasks[i])
    again = ex.collect_table1(plan2, backward)
    for name in ("paper", "joint", "bound", "joint_sd"):
        np.testing.assert_array_equal(getattr(forward, name), getattr(again, name))
    plan3 = ex.table1_plan(np.random.default_rng(32), Ns=(5, 8), draws=2)
    other = ex.collect_table1(plan3, ex.run_plan(s, plan3))
    assert not np.array_equal(other.paper, forward.paper)


def test_bad_arguments_are_refused():
    s = scene()
    rng = np.random.default_rng(0)
    with pytest.raises(CalibrationError, match="draws 0"):
        ex.fig6_plan(rng, draws=0)
    with pytest.raises(CalibrationError, match="N 2"):
        ex.table1_plan(rng, Ns=(2,), draws=1)
    with pytest.raises(CalibrationError, match="n_poses 60"):
        dr.draw(s, 2.0, rng, n_poses=60)
    with pytest.raises(CalibrationError, match="Generator"):
        ex.fig6_plan(0, draws=1)
    plan = ex.table2_plan(rng, runs=1, iterations=1)
    with pytest.raises(CalibrationError, match="table2 plan given to collect_table1"):
        ex.collect_table1(plan, [None])
    with pytest.raises(CalibrationError, match="noise needs"):
        dr.observations(s, 1.0, None)
