"""The vectorised paths of the solve give what the straightforward computations give.

Each test recomputes a quantity the plain way (explicit 4 x 4 products, per-scan loops,
np.median, Observations.points_base) and compares it with the batched code the solve runs.
"""

import dataclasses
from itertools import permutations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.calibrate import extract, solve
from cellcal.corner import (
    CornerCandidate,
    CornerLines,
    corner_candidates_many,
    corner_poses,
    corner_readings,
    reading_parity,
)
from cellcal.errors import CalibrationError
from cellcal.features import extract_corner
from cellcal.features.batch import extract_corners
from cellcal.features.fast import _grow_down, _grow_up
from cellcal.geometry import inv_T
from cellcal.handeye import screw_invariants
from cellcal.labelling import (
    _median_last,
    _motion_invariants,
    resolve_labelling,
    resolve_labelling_arrays,
)
from cellcal.scan import Scan
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign
from cellcal.validation import _distances


@pytest.fixture(scope="module")
def campaign():
    return sim_to_campaign(simulate_campaign(paper_cell(), 20, np.random.default_rng(21), noise_mm=2.0))


def test_motion_invariants_match_screw_invariants_of_the_products():
    rng = np.random.default_rng(1)
    N, C = 10, 6
    R = Rotation.random(N * C, random_state=2).as_matrix().reshape(N, C, 3, 3)
    # Pairs 180 deg apart (within 1e-5 and 2e-4 rad: the symmetric-part branch) and identical.
    R[3, 2] = R[0, 1] @ Rotation.from_rotvec([0, 0, np.pi - 1e-5]).as_matrix()
    R[5, 0] = R[0, 3] @ Rotation.from_rotvec([np.pi - 2e-4, 0, 0]).as_matrix()
    R[7, 1] = R[9, 4]
    t = rng.normal(size=(N, C, 3)) * 300.0
    refs = np.array([0, 4, 9])
    T = np.broadcast_to(np.eye(4), (N, C, 4, 4)).copy()
    T[..., :3, :3], T[..., :3, 3] = R, t
    B = np.einsum("rdab,kcbe->kcrdae", T[refs], inv_T(T))  # T_r[d] inv(T_k[c])
    angle0, pitch0 = screw_invariants(B)
    angle, pitch = _motion_invariants(R, t, refs)
    assert np.count_nonzero(angle0 > np.pi - 1e-3) >= 2  # the near-180 deg branch is exercised
    assert np.max(np.abs(angle - angle0)) < 1e-12  # rad
    assert np.max(np.abs(pitch - pitch0)) < 1e-9  # mm


def test_median_last_is_numpy_median_with_infinities():
    rng = np.random.default_rng(3)
    for m in (7, 8):
        a = rng.random((5, 4, m))
        a[0, 0, :3] = np.inf
        a[1, 2, :] = np.inf
        np.testing.assert_array_equal(_median_last(a), np.median(a, axis=-1))


def test_reading_parity_counts_inversions():
    for f in permutations(range(3)):
        inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if f[i] > f[j])
        expected = 1 if inversions % 2 == 0 else -1
        assert reading_parity(f) == expected
        assert reading_parity(list(f)) == expected  # not only tuples
        assert CornerCandidate(f, np.eye(4)).parity == expected


def _lines(campaign):
    """CornerLines of every scan, as the extractor gives them (lines not yet faces)."""
    out = []
    for s in campaign.samples:
        f = extract_corner(s.scan)
        out.append(
            CornerLines(
                np.array([l.point_mm for l in f.lines]),
                np.array([l.direction for l in f.lines]),
                tuple(f.points(s.scan, k) for k in range(3)),
            )
        )
    return out


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_corner_readings_are_the_candidates(campaign, kind):
    lines = _lines(campaign)
    cands = corner_candidates_many(lines, kind)
    pts = np.array([l.points for l in lines])
    dirs = np.array([l.directions for l in lines])
    sums = np.array([[fp.sum(axis=0) for fp in l.face_points] for l in lines])
    counts = np.array([[len(fp) for fp in l.face_points] for l in lines], dtype=float)
    readings, T, reasons = corner_readings(pts, dirs, sums, counts, kind)
    assert all(r is None for r in reasons)
    for k, ck in enumerate(cands):
        assert [c.faces for c in ck] == readings
        np.testing.assert_allclose(T[k], np.array([c.T_lidar_corner for c in ck]), atol=1e-12)  # mm, unitless


def test_corner_poses_of_no_scans_is_empty():
    T, reasons = corner_poses(np.zeros((0, 3, 2)), np.zeros((0, 3, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)))
    assert T.shape == (0, 4, 4) and reasons == []


def test_labelling_on_arrays_is_labelling_on_lists(campaign):
    lines = _lines(campaign)
    cands = corner_candidates_many(lines, "inner")
    T_base_tool = np.array([s.T_base_tool for s in campaign.samples])
    a = resolve_labelling(T_base_tool, cands)
    T = np.array([[c.T_lidar_corner for c in ck] for ck in cands])
    b = resolve_labelling_arrays(T_base_tool, T, [c.parity for c in cands[0]])
    np.testing.assert_array_equal(a.choice, b.choice)
    np.testing.assert_allclose(a.cost, b.cost, rtol=0, atol=1e-12)  # rad-equivalent


def test_labelling_with_a_missing_candidate_skips_it(campaign):
    lines = _lines(campaign)
    cands = corner_candidates_many(lines, "inner")
    T_base_tool = np.array([s.T_base_tool for s in campaign.samples])
    full = resolve_labelling(T_base_tool, cands)
    # Drop one reading (not the chosen one) of scan 4: the choice must stay, and the padded
    # slot must never be picked.
    k = 4
    drop = (full.choice[k] + 1) % len(cands[k])
    short = [list(c) for c in cands]
    kept = [c for i, c in enumerate(short[k]) if i != drop]
    short[k] = kept
    res = resolve_labelling(T_base_tool, short)
    assert kept[res.choice[k]].faces == cands[k][full.choice[k]].faces
    assert res.choice[k] < len(kept)


def test_validation_distances_are_point_to_plane(campaign):
    ex = extract(campaign)
    rng = np.random.default_rng(5)
    X = ex.T_tool_lidar_handeye
    n = rng.normal(size=(3, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    planes = np.column_stack([n, rng.normal(size=3) * 500.0])
    P = ex.obs.points_base(X)
    expected = np.einsum("pi,pi->p", P, planes[ex.obs.face, :3]) - planes[ex.obs.face, 3]
    assert np.max(np.abs(_distances(ex.obs, X, planes) - expected)) < 1e-9  # mm


def test_extracted_observations_are_the_labelled_beams(campaign):
    ex = extract(campaign)
    assert ex.obs.n_scans == len(campaign.samples)  # no scan rejected in this campaign
    # The solve extracts in batches (its lines equal extract_corner's to rounding, see
    # test_batch_features.py); the observations are those features' beams and lines exactly.
    batched = extract_corners([s.scan for s in campaign.samples], campaign.fixture_kind)
    for k, (s, f) in enumerate(zip(campaign.samples, batched)):
        assert np.array_equal(f.labels, extract_corner(s.scan).labels)
        beams = np.flatnonzero(f.labels >= 0)
        mine = ex.obs.scan == k
        np.testing.assert_array_equal(ex.obs.xy_mm[mine], s.scan.points_xy()[beams])
        np.testing.assert_array_equal(ex.obs.ray_xy[mine], s.scan.directions()[beams])
        # Each extractor line maps to one face, the same for all its beams, and the line's
        # point and direction are filed under that face.
        faces = ex.obs.face[mine]
        for line in range(3):
            on = f.labels[beams] == line
            assert np.unique(faces[on]).size == 1
            face = faces[on][0]
            np.testing.assert_array_equal(ex.lines_by_face[k, face, 0], f.lines[line].point_mm)
            np.testing.assert_array_equal(ex.lines_by_face[k, face, 1], f.lines[line].direction)


def _grow_reference(ok, beams, i0, step, max_gap):
    """The plain walk: from i0, step to the next in-band point while the beam gap allows."""
    i = i0
    while True:
        j = i + step
        while 0 <= j < ok.size and not ok[j]:
            j += step
        if not 0 <= j < ok.size or abs(int(beams[j]) - int(beams[i])) > max_gap + 1:
            return i
        i = j


def test_grow_shortcuts_match_the_plain_walk():
    rng = np.random.default_rng(8)
    for _ in range(300):
        m = int(rng.integers(5, 60))
        beams = np.cumsum(rng.integers(1, 4, size=m))
        ok = rng.random(m) < rng.random()
        i0 = int(rng.integers(0, m))
        for max_gap in (0, 2, 6):
            assert _grow_down(ok, beams, i0, max_gap) == _grow_reference(ok, beams, i0, -1, max_gap)
            assert _grow_up(ok, beams, i0, max_gap) == _grow_reference(ok, beams, i0, +1, max_gap)


def test_no_usable_scan_is_a_calibration_error(campaign):
    samples = [
        dataclasses.replace(s, scan=Scan(np.zeros_like(s.scan.ranges_mm), s.scan.start_angle_rad, s.scan.step_rad))
        for s in campaign.samples[:5]
    ]
    with pytest.raises(CalibrationError, match="only 0 of 5 scans show the corner"):
        solve(dataclasses.replace(campaign, samples=tuple(samples)))
