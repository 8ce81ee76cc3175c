"""The per-sample consistency check (cellcal/consistency.py) on simulated campaigns: the paper's
fixture errors, 2 mm uniform range noise, one scan per pose, the CAD mount off by the planner's
mount margin (1.5 deg, 5 mm). A stale view is the previous pose's scan paired with this pose.
These 8 campaigns: 0 of 240 good samples refused, 1 of 232 stale views passed.

Measured over 40 such campaigns of 30 poses (1,200 good samples, 1,160 stale views): no good
sample refused; 0.3 % of the stale views passed against the CAD mount and 0.14 % against the
fitted one (consecutive poses whose views nearly agree). The test runs 8 of those campaigns."""

import numpy as np
import pytest

from cellcal.consistency import Bound, FixtureConsistency, corner_pose_candidates
from cellcal.errors import CalibrationError
from cellcal.features import extract_corner
from cellcal.geometry import exp_so3, make_T
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, paper_cell, sample_tool_poses, simulate_scan

CELL = paper_cell(plane_error_deg=PAPER_FIXTURE_ERRORS_DEG)


def _cad_mount(rng, deg=1.5, mm=5.0):
    w = rng.normal(size=3)
    t = rng.normal(size=3)
    return CELL.T_tool_lidar @ make_T(exp_so3(np.radians(deg) * w / np.linalg.norm(w)), mm * t / np.linalg.norm(t))


def _campaign(seed, n=30):
    """Poses and each one's corner pose candidates (None where the scan shows no corner)."""
    rng = np.random.default_rng(seed)
    poses = sample_tool_poses(CELL, n, rng)
    cands = []
    for T in poses:
        scan = simulate_scan(CELL, T, rng, noise_mm=2.0).scan
        try:
            cands.append(corner_pose_candidates(scan, extract_corner(scan, "inner")))
        except CalibrationError:
            cands.append(None)
    return rng, poses, cands


def _run(check, poses, cands):
    """Feed a campaign through the check in order; (good refused, stale passed, stale checked, bases)."""
    refused = passed = stale_checked = 0
    bases = set()
    for i, T in enumerate(poses):
        if cands[i] is None:
            continue
        if i and cands[i - 1] is not None:
            v = check.check(T, cands[i - 1])
            if v.basis != "unchecked":
                stale_checked += 1
                passed += v.ok
        v = check.check(T, cands[i])
        bases.add(v.basis)
        if v.ok:
            check.accept(T, cands[i], v)
        else:
            refused += 1
    return refused, passed, stale_checked, bases


def test_stale_views_are_caught_and_good_samples_pass():
    refused = passed = checked = good = 0
    for seed in range(8):
        rng, poses, cands = _campaign(seed)
        r, p, c, bases = _run(FixtureConsistency("inner", _cad_mount(rng), CELL.T_base_corner), poses, cands)
        refused, passed, checked = refused + r, passed + p, checked + c
        good += sum(x is not None for x in cands)
        assert bases == {"nominal fixture", "CAD mount", "fitted mount"}
    assert good >= 200 and checked >= 200
    assert refused == 0, f"{refused} of {good} good samples refused"
    assert passed <= 2, f"{passed} of {checked} stale views passed"  # measured: 1 of 232 here


def test_without_a_mount_the_first_samples_are_unchecked_then_the_fitted_mount_checks():
    rng, poses, cands = _campaign(11)
    check = FixtureConsistency("inner", min_fit=12)
    verdicts = []
    for i, T in enumerate(poses):
        if cands[i] is None:
            continue
        v = check.check(T, cands[i])
        verdicts.append(v)
        if v.ok:
            check.accept(T, cands[i], v)
    assert [v.basis for v in verdicts[:12]] == ["unchecked"] * 12
    assert {v.basis for v in verdicts[12:]} == {"fitted mount"} and all(v.ok for v in verdicts)
    # with the mount fitted from 12+ samples, a stale view of this campaign is refused
    last = [k for k, c in enumerate(cands) if c is not None][-2:]
    v = check.check(poses[last[1]], cands[last[0]])
    assert not v.ok and "does not agree with its pose" in v.reason and "mm" in v.reason and "deg" in v.reason


def test_the_first_samples_are_judged_against_the_nominal_fixture_pose():
    rng, poses, cands = _campaign(5, n=6)
    nominal_off = CELL.T_base_corner @ make_T(exp_so3([0.0, 0.0, np.radians(20.0)]), [0.0, 0.0, 0.0])
    check = FixtureConsistency("inner", _cad_mount(rng), nominal_off)
    k = next(i for i, c in enumerate(cands) if c is not None)
    v = check.check(poses[k], cands[k])
    # the fixture is 20 deg from where the config says: refused against the nominal pose
    assert not v.ok and v.basis == "nominal fixture" and v.d_rot_deg > 12.0


def test_bad_inputs_are_named():
    with pytest.raises(CalibrationError, match="CAD mount"):
        FixtureConsistency("inner", np.eye(3))
    with pytest.raises(ValueError, match="positive"):
        Bound(0.0, 10.0)
    rng, poses, cands = _campaign(5, n=4)
    check = FixtureConsistency("inner", _cad_mount(rng), CELL.T_base_corner @ make_T(np.eye(3), [500.0, 0, 0]))
    k = next(i for i, c in enumerate(cands) if c is not None)
    v = check.check(poses[k], cands[k])
    assert not v.ok
    with pytest.raises(ValueError, match="refused"):
        check.accept(poses[k], cands[k], v)


def test_a_repeated_view_is_named_and_a_new_view_is_not():
    from cellcal.consistency import repeated_view, same_view_fraction

    rng, poses, _ = _campaign(3, n=3)
    a0 = simulate_scan(CELL, poses[0], rng, noise_mm=2.0).scan
    a0_again = simulate_scan(CELL, poses[0], rng, noise_mm=2.0).scan
    a1 = simulate_scan(CELL, poses[1], rng, noise_mm=2.0).scan
    frac, n = same_view_fraction(a0, a0_again)
    assert frac == 1.0 and n > 100  # 2 mm uniform noise: every common beam within 4 mm
    assert same_view_fraction(a0, a1)[0] < 0.5
    # pose 0's view served at pose 1: named; pose 1's own view: not
    why = repeated_view(a0_again, poses[1], [("target 0", poses[0], a0)])
    assert why is not None and "target 0" in why and "stale view" in why
    assert repeated_view(a1, poses[1], [("target 0", poses[0], a0)]) is None
    # the same pose taken twice may look the same
    assert repeated_view(a0_again, poses[0], [("target 0", poses[0], a0)]) is None
    with pytest.raises(ValueError, match="beams"):
        same_view_fraction(a0, type(a0)(a0.ranges_mm[:10], a0.start_angle_rad, a0.step_rad))
