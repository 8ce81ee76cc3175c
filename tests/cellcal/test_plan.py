"""Pose plans (cellcal.plan): feasibility, conditioning, checking, JSON."""

from __future__ import annotations

import json
from functools import cache
from math import radians

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal import sim
from cellcal.calibrate import extract, solve
from cellcal.errors import CalibrationError
from cellcal.geometry import (
    inv_T,
    make_T,
    orthonormalize,
    rotation_error_deg,
    translation_error_mm,
)
from cellcal.limits import MotionLimits
from cellcal.plan import (
    PlanRequest,
    candidate_targets,
    check_plan,
    generate_plan,
    plan_from_json,
    planned_observations,
)
from cellcal.quality import bound
from cellcal.simdata import sim_to_campaign
from drivers.errors import MotionRefused
from drivers.limits import check_move

# Taught reference views (T_corner_lidar, mm) of the paper cell's corners: found once by a
# search over sample_tool_poses-style views for the one whose faces keep the most beams with
# the mount off by 1.5 deg / 5 mm; printed to 6 decimals, re-orthonormalised here.
_REF_CORNER_LIDAR = {
    "inner": [[0.736648, -0.344698, 0.581836, 550.97613], [-0.672829, -0.460313, 0.579148, 567.676678],
              [0.068196, -0.818105, -0.571012, 922.337986]],
    "outer": [[-0.688555, 0.565555, -0.453915, -562.956484], [0.721725, 0.47337, -0.505008, -582.805157],
              [-0.07074, -0.675328, -0.734117, 898.432752]],
}
BOX_HALF_MM = 800.0
MAX_ROTATION_DEG = 40.0
SPEED_CAP_MM_S = 250.0


def _ref_tool(kind: str) -> np.ndarray:
    cell = sim.paper_cell(kind)
    A = np.array(_REF_CORNER_LIDAR[kind])
    return cell.T_base_corner @ make_T(orthonormalize(A[:, :3]), A[:, 3]) @ inv_T(cell.T_tool_lidar)


def _request(kind: str = "inner", **kw) -> PlanRequest:
    cell = sim.paper_cell(kind)
    ref = _ref_tool(kind)
    limits = kw.pop("limits", None) or MotionLimits(
        ref[:3, 3] - BOX_HALF_MM, ref[:3, 3] + BOX_HALF_MM, SPEED_CAP_MM_S, ref[:3, :3], MAX_ROTATION_DEG
    )
    return PlanRequest(cell.T_base_corner, kind, cell.T_tool_lidar, ref, limits, **kw)


@cache
def _plan(kind: str):
    req = _request(kind)
    return req, generate_plan(req)


def _planes_base(cell: sim.SimCell) -> np.ndarray:
    """Nominal planes in the base frame, computed here from the fixture and its pose."""
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    rows = []
    for n_c in cell.fixture.normals():
        n = R @ n_c
        rows.append(np.r_[n, n @ t])
    return np.array(rows)


def _lidar_view(cell, origin, aim, roll_deg):
    """T_base_tool whose lidar sits at origin (corner frame, mm), centre beam towards aim,
    rolled by roll_deg about it."""
    w = aim - origin
    w /= np.linalg.norm(w)
    f0 = np.cross(w, [0.0, 0.0, 1.0])
    f0 /= np.linalg.norm(f0)
    r = radians(roll_deg)
    T_cl = sim._lidar_frame(cell.beam, origin, w, np.cos(r) * f0 + np.sin(r) * np.cross(w, f0))
    return cell.T_base_corner @ T_cl @ inv_T(cell.T_tool_lidar)


# --- the generated plan -----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_generated_plan_passes_check_plan_and_the_drivers_limits(kind):
    req, plan = _plan(kind)
    assert plan.targets.shape == (30, 4, 4)
    assert check_plan(plan.targets, req) == []
    for T in plan.targets:  # what the robot driver does before each move: refuses none
        check_move(req.limits, T, req.speed_mm_s)
    # Spread in rotation: the targets turn by several degrees about all three axes (rms, deg).
    rv = Rotation.from_matrix(plan.targets[:, :3, :3] @ req.T_base_tool_ref[:3, :3].T).as_rotvec()
    sv = np.linalg.svd(rv - rv.mean(axis=0), compute_uv=False) / np.sqrt(len(rv))
    assert np.degrees(sv.min()) > 3.0
    assert np.all(plan.points_per_face >= req.min_points_per_face)
    assert np.all(plan.min_cos_incidence > req.min_cos_incidence)
    # Travel is the path from the reference through the targets in order (mm), at speed (s).
    path = np.concatenate([req.T_base_tool_ref[None, :3, 3], plan.targets[:, :3, 3]])
    assert plan.travel_mm == pytest.approx(np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), rel=1e-12)
    assert plan.duration_s == pytest.approx(plan.travel_mm / req.speed_mm_s, rel=1e-12)


def test_nearest_neighbour_order_is_shorter_than_the_greedy_pick_order():
    req, plan = _plan("inner")
    rng = np.random.default_rng(5)

    def path(T):
        return np.linalg.norm(np.diff(np.concatenate([req.T_base_tool_ref[None, :3, 3], T[:, :3, 3]]), axis=0), axis=1).sum()

    shuffled = [path(plan.targets[rng.permutation(len(plan.targets))]) for _ in range(10)]
    assert plan.travel_mm < 0.7 * min(shuffled)


def test_the_planner_and_the_driver_decide_alike_at_the_orientation_limit():
    # Poses turned from the reference by the limit itself, +-1e-14..1e-11 deg (1e-14 deg is the
    # rounding of an angle near 40 deg): where two formulas for the angle (a rotation vector's
    # norm, a matrix logarithm's) disagree. The planner's stack check (kept or dropped) and the
    # driver's per-move refusal must agree on every one.
    req = _request("inner")
    lim, ref = req.limits, req.T_base_tool_ref
    rng = np.random.default_rng(2)
    n = 400
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    off = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-14, -11, n)
    R = Rotation.from_rotvec(axis * np.radians(MAX_ROTATION_DEG + off)[:, None]).as_matrix() @ ref[:3, :3]
    T = np.tile(ref, (n, 1, 1))
    T[:, :3, :3] = R
    box, orient = lim.allowed(T)
    assert box.all()
    assert 50 < orient.sum() < n - 50  # both sides of the limit are exercised
    for k in range(n):
        if orient[k]:
            check_move(lim, T[k], req.speed_mm_s)
        else:
            with pytest.raises(MotionRefused, match=f"exceeds the limit of {MAX_ROTATION_DEG:g} deg"):
                check_move(lim, T[k], req.speed_mm_s)
    # And the box is inclusive on both sides, as the driver's.
    edge = ref.copy()
    edge[:3, 3] = lim.workspace_max_mm
    assert lim.allowed(edge[None])[0][0] and lim.problems(edge, req.speed_mm_s) == []
    edge[0, 3] = np.nextafter(lim.workspace_max_mm[0], np.inf)
    assert not lim.allowed(edge[None])[0][0] and "above the workspace box" in lim.problems(edge, req.speed_mm_s)[0]


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_every_target_scans_to_a_corner_the_extractor_accepts(kind):
    req, plan = _plan(kind)
    cell = req.cell()
    camp = sim.simulate_campaign(cell, 0, None, T_base_tool=plan.targets)
    ex = extract(sim_to_campaign(camp))
    assert ex.rejected == ()
    assert list(ex.sample_index) == list(range(len(plan.targets)))
    seen = np.zeros((len(plan.targets), 3), dtype=bool)
    seen[ex.obs.scan, ex.obs.face] = True
    assert seen.all()


def test_predicted_sd_agrees_with_the_bound_from_simulated_scans():
    _, plan = _plan("inner")
    cell = sim.paper_cell("inner")
    camp = sim.simulate_campaign(cell, 0, None, T_base_tool=plan.targets)
    u = bound(camp.observations(), cell.T_tool_lidar, _planes_base(cell), 2.0 / np.sqrt(3.0))
    np.testing.assert_allclose(plan.sd_rot_deg, u.sd_rot_deg, rtol=1e-6)
    np.testing.assert_allclose(plan.sd_trans_mm, u.sd_trans_mm, rtol=1e-6)
    assert plan.condition_number == pytest.approx(u.condition_number, rel=1e-6)
    # The figure is what the solver's trust limits (0.05 deg, 0.5 mm) are compared with.
    assert plan.sd_rot_deg.max() < 0.01 and plan.sd_trans_mm.max() < 0.2


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_greedy_choice_beats_random_feasible_subsets(kind):
    req, plan = _plan(kind)
    pool = candidate_targets(req)
    assert 2 * len(plan.targets) <= len(pool) <= plan.n_feasible
    X, planes, sigma = req.T_tool_lidar_nominal, req.planes_base(), req.sigma_mm
    u_plan = bound(planned_observations(req, plan.targets), X, planes, sigma)
    logdet_plan = np.linalg.slogdet(u_plan.covariance)[1]
    rng = np.random.default_rng(11)
    for _ in range(5):
        sub = pool[rng.choice(len(pool), len(plan.targets), replace=False)]
        u = bound(planned_observations(req, sub), X, planes, sigma)
        # A smaller covariance volume, the worst axis at least 10 % better determined (deg and
        # mm), and a lower condition number.
        assert logdet_plan < np.linalg.slogdet(u.covariance)[1]
        assert u_plan.sd_rot_deg.max() < 0.9 * u.sd_rot_deg.max()
        assert u_plan.sd_trans_mm.max() < 0.9 * u.sd_trans_mm.max()
        assert u_plan.condition_number < u.condition_number


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_noisy_campaign_on_the_plan_recovers_an_offset_mount(kind):
    req, plan = _plan(kind)
    # The real mount: ~1 deg and a few mm off the CAD one.
    delta = make_T(Rotation.from_rotvec(radians(1.0) * np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)).as_matrix(), [3.0, -2.0, 2.5])
    X_true = req.T_tool_lidar_nominal @ delta
    true_cell = req.cell(X_true)
    for k, T in enumerate(plan.targets):
        rep = sim.view_report(true_cell, inv_T(true_cell.T_base_corner) @ T @ X_true)
        assert rep.ok, f"target {k}: {rep.problems}"
    camp = sim.simulate_campaign(true_cell, 0, np.random.default_rng(7), noise_mm=2.0, noise="uniform", T_base_tool=plan.targets)
    res = solve(sim_to_campaign(camp), method="joint")
    assert rotation_error_deg(res.T_tool_lidar, X_true) < 0.05
    assert translation_error_mm(res.T_tool_lidar, X_true) < 0.5


def test_a_marginal_reference_still_leads_to_a_robust_plan():
    # A reference that barely sees the corner with the CAD mount (a pose taught by eye), the
    # true mount ~1 deg / a few mm off: the later proposal rounds find the good views.
    cell = sim.paper_cell("inner")
    ref = sim.sample_tool_poses(cell, 1, np.random.default_rng(7))[0]
    delta = make_T(Rotation.from_euler("xyz", [0.6, -0.4, 0.5], degrees=True).as_matrix(), [2.0, -3.0, 1.5])
    X_cad = cell.T_tool_lidar @ delta
    assert not sim.view_report(cell, inv_T(cell.T_base_corner) @ ref @ X_cad).ok
    c = cell.T_base_corner[:3, 3]
    limits = MotionLimits(c - 2600.0, c + 2600.0, 1000.0, ref[:3, :3], 75.0)
    req = PlanRequest(cell.T_base_corner, "inner", X_cad, ref, limits, speed_mm_s=800.0)
    plan = generate_plan(req)
    assert check_plan(plan.targets, req) == []
    for k, T in enumerate(plan.targets):  # seen with the true mount, too
        rep = sim.view_report(cell, inv_T(cell.T_base_corner) @ T @ cell.T_tool_lidar)
        assert rep.ok, f"target {k}: {rep.problems}"
    assert plan.sd_rot_deg.max() < 0.01 and plan.sd_trans_mm.max() < 0.2  # deg, mm at sigma 2/sqrt(3) mm


def test_tight_box_and_small_orientation_limit_raise_with_reasons():
    ref = _ref_tool("inner")
    tight = MotionLimits(ref[:3, 3] - 15.0, ref[:3, 3] + 15.0, SPEED_CAP_MM_S, ref[:3, :3], MAX_ROTATION_DEG)
    with pytest.raises(CalibrationError, match=r"found only \d+ of 30 feasible targets") as e:
        generate_plan(_request("inner", limits=tight, n_proposals=400))
    msg = str(e.value)
    n_box = int(msg.split(" outside the workspace box")[0].split()[-1])
    assert n_box > 300  # of 400 proposals, most leave a 30 mm box
    # A small orientation limit leaves feasible targets, but they hardly turn: named as such.
    small = MotionLimits(ref[:3, 3] - BOX_HALF_MM, ref[:3, 3] + BOX_HALF_MM, SPEED_CAP_MM_S, ref[:3, :3], 0.5)
    with pytest.raises(CalibrationError, match=r"capped at 0.5 deg by the orientation limit of 0.5 deg") as e:
        generate_plan(_request("inner", limits=small, n_proposals=400))
    assert "ill-conditioned" in str(e.value)
    with pytest.raises(CalibrationError, match="exceeds the cap of 250 mm/s"):
        generate_plan(_request("inner", speed_mm_s=400.0))


# --- check_plan -------------------------------------------------------------------------------


def test_check_plan_names_the_broken_limit_and_the_missing_face():
    req, plan = _plan("inner")
    cell = req.cell()
    T = plan.targets.copy()
    hi = req.limits.workspace_max_mm[0]
    T[7, 0, 3] = hi + 150.0
    # Looking down the corner's diagonal with the scan plane through the z edge: faces 0 and 1 only.
    T[3] = _lidar_view(cell, 1500.0 * np.ones(3) / np.sqrt(3.0), np.full(3, 80.0), 60.0)
    # The same view rolled to cross the floor at a sliver: 1 beam on face 0.
    T[4] = _lidar_view(cell, 1500.0 * np.ones(3) / np.sqrt(3.0), np.full(3, 80.0), 0.0)
    msgs = [p.message for p in check_plan(T, req)]
    assert f"target 7: x {hi + 150.0:.1f} mm is 150.0 mm above the workspace box ({hi:.1f})" in msgs
    assert "target 3: the scan sees only faces 0, 1 (face 2: 0 beams)" in msgs
    assert "target 4: 1 beams on face 0, need 40" in msgs
    assert not any(m.startswith(("target 0:", "target 1:", "target 2:")) for m in msgs)


def test_check_plan_names_a_target_that_loses_the_corner_with_the_mount_off():
    req, plan = _plan("inner")
    # The reference is robust; a grazing view of the same corner is not (found by scanning rolls).
    cell = req.cell()
    origin = np.array([1250.0, 700.0, 700.0])
    for roll in range(0, 360, 5):
        T = _lidar_view(cell, origin, np.array([150.0, 120.0, 60.0]), roll)
        probs = check_plan(np.concatenate([plan.targets[:3], T[None]]), req)
        mine = [p.reason for p in probs if p.index == 3]
        if mine and all(r.startswith("with the mount off by") for r in mine):
            break
    else:
        pytest.fail("no view that passes nominally and fails with the mount off")
    assert "beams on face" in mine[0] or "sees only" in mine[0]
    # With no margin asked for, the same target is accepted.
    loose = _request("inner", mount_margin_deg=0.0, mount_margin_mm=0.0)
    assert [p for p in check_plan(np.concatenate([plan.targets[:3], T[None]]), loose) if p.index == 3] == []


def test_check_plan_whole_plan_problems():
    req, plan = _plan("inner")
    few = check_plan(plan.targets[:2], req)
    assert any(p.index is None and "2 targets: the estimator needs at least 3" in p.reason for p in few)
    # Targets that only move (no turns) leave the estimator ill-conditioned, and check_plan says so.
    T = np.repeat(req.T_base_tool_ref[None], 6, axis=0)
    T[:, :3, 3] += np.random.default_rng(3).uniform(-40.0, 40.0, (6, 3))
    whole = [p.reason for p in check_plan(T, req) if p.index is None]
    assert any("turn about no axis by more than 2 deg" in r and "ill-conditioned" in r for r in whole)
    # Turning about one tool axis only: named as one axis.
    axis = np.array([0.0, 0.0, 1.0])
    T1 = np.array([make_T(Rotation.from_rotvec(axis * radians(a)).as_matrix(), [0, 0, 0]) @ req.T_base_tool_ref for a in (-6, -3, 0, 3, 6)])
    T1[:, :3, 3] = req.T_base_tool_ref[:3, 3]
    whole = [p.reason for p in check_plan(T1, req) if p.index is None]
    assert any("turn about one axis only, base (0.00, 0.00, 1.00)" in r and "ill-conditioned" in r for r in whole)
    fast = _request("inner", speed_mm_s=300.0)
    assert any(p.index is None and "exceeds the cap of 250 mm/s" in p.reason for p in check_plan(plan.targets, fast))


def test_check_plan_rejects_malformed_targets():
    req, plan = _plan("inner")
    with pytest.raises(CalibrationError, match=r"\(N, 4, 4\)"):
        check_plan(np.zeros((3, 3, 3)), req)
    T = plan.targets[:4].copy()
    T[2, 0, 0] = 5.0
    T[3, 1, 3] = np.nan
    msgs = [p.message for p in check_plan(T, req)]
    assert "target 2: is not a finite rigid 4 x 4 pose" in msgs
    assert "target 3: is not a finite rigid 4 x 4 pose" in msgs
    # The two usable targets are not enough for a plan, and that is said, not raised.
    assert "plan: 2 targets: the estimator needs at least 3" in msgs


# --- data -------------------------------------------------------------------------------------


def test_json_round_trip_is_exact():
    req, plan = _plan("inner")
    text = json.dumps(plan.to_json())
    back = plan_from_json(text)
    assert back.to_json() == plan.to_json()
    np.testing.assert_array_equal(back.targets, plan.targets)
    np.testing.assert_array_equal(back.request.T_base_tool_ref, req.T_base_tool_ref)
    np.testing.assert_array_equal(back.request.limits.reference_R, req.limits.reference_R)
    assert back.request.beam == req.beam
    assert check_plan(back.targets, back.request) == []
    with pytest.raises(CalibrationError, match="not a cellcal.plan/1"):
        plan_from_json({"format": "something else"})


def test_request_from_bad_json_names_the_problem():
    req, _ = _plan("inner")
    d = req.to_json()
    del d["limits"]
    with pytest.raises(CalibrationError, match="missing field"):
        PlanRequest.from_json(d)
    d = req.to_json()
    d["n_poses"] = "thirty"
    with pytest.raises(CalibrationError, match="n_poses 'thirty'"):
        PlanRequest.from_json(d)
    d = req.to_json()
    d["colour"] = "red"
    with pytest.raises(CalibrationError, match="bad field"):
        PlanRequest.from_json(d)


def test_deterministic_for_a_seed():
    _, plan = _plan("inner")
    again = generate_plan(_request("inner"))
    np.testing.assert_array_equal(again.targets, plan.targets)
    other = generate_plan(_request("inner", seed=1))
    assert not np.array_equal(other.targets, plan.targets)


def test_request_validation_names_the_field():
    ref = _ref_tool("inner")
    cell = sim.paper_cell("inner")
    lim = MotionLimits(ref[:3, 3] - 100, ref[:3, 3] + 100, 100.0)
    with pytest.raises(CalibrationError, match="fixture_kind 'middle'"):
        PlanRequest(cell.T_base_corner, "middle", cell.T_tool_lidar, ref, lim)
    with pytest.raises(CalibrationError, match="T_base_tool_ref must be a finite"):
        PlanRequest(cell.T_base_corner, "inner", cell.T_tool_lidar, np.eye(3), lim)
    with pytest.raises(CalibrationError, match="n_poses 0"):
        PlanRequest(cell.T_base_corner, "inner", cell.T_tool_lidar, ref, lim, n_poses=0)
    with pytest.raises(CalibrationError, match="motion limits: workspace box min"):
        MotionLimits(ref[:3, 3] + 100, ref[:3, 3] - 100, 100.0)
    with pytest.raises(CalibrationError, match="speed_mm_s"):
        PlanRequest(cell.T_base_corner, "inner", cell.T_tool_lidar, ref, lim, speed_mm_s=-5)


@pytest.mark.parametrize("errors", [(0.0, 0.0, 0.0), sim.PAPER_FIXTURE_ERRORS_DEG])
@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_view_report_decides_as_sample_tool_poses(kind, errors):
    cell = sim.paper_cell(kind, plane_error_deg=errors)
    rng = np.random.default_rng(4)
    rules = sim._PoseRules(40, 0.25, radians(10.0))
    agree, n_ok = 0, 0
    for _ in range(300):
        T = sim._propose_lidar_pose(cell, rng, (700.0, 2500.0), radians(60.0), radians(35.0))
        ok = sim._pose_ok(cell, T, rules)
        rep = sim.view_report(cell, T)
        n_ok += ok
        agree += ok == rep.ok
        assert rep.ok == (not rep.problems)
    assert agree == 300
    assert 0 < n_ok < 300  # both outcomes exercised
