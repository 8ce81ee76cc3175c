"""Partial scans in a stop-and-scan solve (cellcal.partial): what enters, what it buys, what never enters."""

import numpy as np
import pytest

import cellcal.calibrate as calibrate
from cellcal.calibrate import extract, solve, start_estimate
from cellcal.dataset import Campaign, Sample
from cellcal.errors import CalibrationError
from cellcal.geometry import inv_T, log_so3
from cellcal.joint import solve_joint
from cellcal.partial import MIN_GROUP_POINTS, Partial, add_partial_scans
from cellcal.scan import Scan
from cellcal.sim import (
    Background,
    cast_background,
    lidar_corner_pose,
    paper_cell,
    sample_tool_poses,
    simulate_campaign,
    simulate_scan,
    view_report,
)
from cellcal.simdata import sim_to_campaign

N_FULL, N_TWO = 15, 30


def two_face_campaign(seed: int, clutter: bool = False) -> Campaign:
    """N_FULL poses that show the corner, then N_TWO that show exactly two faces; lambda = 2 mm."""
    cell = paper_cell(clutter=clutter)
    rng = np.random.default_rng(seed)
    poses = np.concatenate([sample_tool_poses(cell, N_FULL, rng), sample_tool_poses(cell, N_TWO, rng, faces=2)])
    return sim_to_campaign(simulate_campaign(cell, 0, rng, noise_mm=2.0, T_base_tool=poses))


def true_error(T, truth) -> np.ndarray:
    """(6,) rotation about tool x, y, z (rad), translation along them (mm): the uncertainty's own axes."""
    return np.r_[log_so3(T[:3, :3] @ truth[:3, :3].T), T[:3, 3] - truth[:3, 3]]


def full_only(c: Campaign) -> Campaign:
    return Campaign(None, c.meta, c.samples[:N_FULL], c.truth_T_tool_lidar)


def with_sample(c: Campaign, k: int, **changes) -> Campaign:
    s = c.samples[k]
    new = Sample(index=s.index, T_base_tool=changes.get("T_base_tool", s.T_base_tool), scan=changes.get("scan", s.scan))
    return Campaign(None, c.meta, c.samples[:k] + (new,) + c.samples[k + 1:], c.truth_T_tool_lidar)


@pytest.fixture(scope="module")
def campaigns():
    return [two_face_campaign(2000 + s) for s in range(8)]


def test_the_sampler_gives_two_face_views():
    cell = paper_cell()
    poses = sample_tool_poses(cell, 5, np.random.default_rng(4), faces=2)
    for T in poses:
        v = view_report(cell, inv_T(lidar_corner_pose(cell, T)))
        assert np.count_nonzero(v.points_per_face) == 2 and v.points_per_face.max() >= 40
    with pytest.raises(CalibrationError, match="faces 4 must be 1, 2 or 3"):
        sample_tool_poses(cell, 1, np.random.default_rng(0), faces=4)


def test_two_face_scans_enter_and_cut_the_error(campaigns):
    """Over 8 seeds of 15 full + 30 two-face scans: every two-face scan is rejected as a corner
    reading and all its points on the faces enter; the error and the sd fall. Measured: mean
    rotation error 0.77x and translation error 0.79x of the full scans' alone, per-axis sd
    0.52-0.69x, mean Mahalanobis d^2 6.0 with them vs 6.7 without (6 if the covariance is right)."""
    E, S, D2 = {"full": [], "partial": []}, {"full": [], "partial": []}, {"full": [], "partial": []}
    for c in campaigns:
        r = solve(c, trust=None)
        assert r.scans_used == tuple(range(N_FULL))
        two = tuple(range(N_FULL, N_FULL + N_TWO))
        assert tuple(x.index for x in r.scans_rejected) == two  # still rejected as corner readings ...
        assert all("only 2 of 3" in x.reason for x in r.scans_rejected)
        assert r.scans_partial == two  # ... and their face points entered
        returns = sum(int(c.samples[i].scan.valid().sum()) for i in two)
        assert MIN_GROUP_POINTS * N_TWO <= r.partial_points <= returns
        assert 0.9 * returns < r.partial_points  # measured 0.97-0.98: only edges and stray points left out
        js = r.to_json()
        assert js["scans_partial"] == list(two) and js["partial_points"] == r.partial_points
        assert js["scans_used"] == N_FULL
        for name, res in (("full", solve(full_only(c), trust=None)), ("partial", r)):
            e = true_error(res.T_tool_lidar, c.truth_T_tool_lidar)
            C = res.uncertainty.covariance
            E[name].append((np.linalg.norm(e[:3]), np.linalg.norm(e[3:])))
            S[name].append(np.sqrt(np.diag(C)))
            D2[name].append(e @ np.linalg.solve(C, e))
    e_full, e_part = np.mean(E["full"], axis=0), np.mean(E["partial"], axis=0)
    assert e_part[0] < 0.9 * e_full[0] and e_part[1] < 0.9 * e_full[1]  # rad, mm: measured 0.77x, 0.79x
    sd_ratio = np.mean(S["partial"], axis=0) / np.mean(S["full"], axis=0)
    assert np.all(sd_ratio < 0.8)  # measured 0.52-0.69 on the 6 axes
    # The uncertainty still covers the error: mean d^2 no worse than without them (measured 6.0 vs 6.7).
    assert np.mean(D2["partial"]) < max(1.25 * np.mean(D2["full"]), 9.0)


def test_without_partial_scans_the_result_is_the_full_scans_solve(monkeypatch):
    """A campaign whose rejected scans carry no face points (a blank scan, a scan whose corner
    pose disagrees) solves exactly as with the partial step switched off."""
    c = full_only(two_face_campaign(2100))
    blank = Scan(np.zeros(c.samples[3].scan.n_beams), c.samples[3].scan.start_angle_rad, c.samples[3].scan.step_rad)
    c = with_sample(c, 3, scan=blank)
    T = c.samples[5].T_base_tool.copy()
    T[:3, 3] += [60.0, -80.0, 40.0]
    c = with_sample(c, 5, T_base_tool=T)
    r = solve(c, trust=None)
    assert {x.index for x in r.scans_rejected} == {3, 5} and r.scans_partial == () and r.partial_points == 0
    calls = []

    def off(obs, samples, fit, **kw):  # the solve with the partial step switched off
        calls.append(len(samples))
        return fit, Partial(obs, (), (), ())

    monkeypatch.setattr(calibrate, "add_partial_scans", off)
    before = solve(c, trust=None)
    assert calls == [0]  # neither the blank scan nor the inconsistent one is a candidate
    np.testing.assert_array_equal(r.T_tool_lidar, before.T_tool_lidar)
    np.testing.assert_array_equal(r.planes, before.planes)
    np.testing.assert_array_equal(r.uncertainty.covariance, before.uncertainty.covariance)
    assert r.iterations == before.iterations and r.loss == before.loss


def test_a_two_face_scan_from_a_wrong_pose_cannot_enter(campaigns):
    c = campaigns[0]
    k = N_FULL + 4
    good = solve(c, trust=None)
    assert k in good.scans_partial
    for shift in ([60.0, -80.0, 40.0], [3.0, 3.0, 3.0]):  # mm: what the consistency check refuses, and far less
        T = c.samples[k].T_base_tool.copy()
        T[:3, 3] += shift
        r = solve(with_sample(c, k, T_base_tool=T), trust=None)
        assert k not in r.scans_partial and len(r.scans_partial) == N_TWO - 1
        assert k in {x.index for x in r.scans_rejected}
    # A 1 deg turn of the flange about its x axis moves points 1-2 m away by 17-35 mm: refused too.
    T = c.samples[k].T_base_tool.copy()
    a = np.radians(1.0)
    T[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    assert k not in solve(with_sample(c, k, T_base_tool=T), trust=None).scans_partial


def _partial_of(c: Campaign):
    """(Partial, the fit it started from) of a campaign, as solve() builds them."""
    ex = extract(c)
    j = solve_joint(ex.obs, start_estimate(ex, fixture_aware=False), iterations=10)
    return add_partial_scans(ex.obs, calibrate._partial_candidates(c, ex), j, loss="linear", iterations=10)


def test_clutter_never_enters_as_face_points():
    """In a cluttered cell (cell floor, back wall, posts, mixed edge returns, spikes) every point a
    partial scan contributes lies on its true plane within the 2 mm noise; and a scan that sees
    only a post standing on the floor plate, across the scan's floor line, contributes nothing."""
    c = two_face_campaign(2200, clutter=True)
    cell = paper_cell(clutter=True)
    fit, part = _partial_of(c)
    assert len(part.sample_index) >= N_TWO - 2
    # The solve's faces are one consistent reading: match them to the true planes by their normals.
    true_planes = cell.fixture.planes()
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n_base = true_planes[:, :3] @ R.T
    d_base = true_planes[:, 3] + n_base @ t
    match = np.argmax(np.abs(fit.planes[:, :3] @ n_base.T), axis=1)
    assert sorted(match) == [0, 1, 2]
    obs = part.obs
    mine = obs.scan >= obs.n_scans - len(part.sample_index)
    P = obs.points_base(c.truth_T_tool_lidar)[mine]
    dist = np.abs(np.einsum("pi,pi->p", P, n_base[match[obs.face[mine]]]) - d_base[match[obs.face[mine]]])
    assert dist.max() < 2.0 + 1e-6  # mm: U[-2, 2] range noise, no clutter return among them

    # A post (50 mm radius) standing on the floor plate where a two-face scan crosses the floor.
    k = next(i for i in range(N_FULL, N_FULL + N_TWO) if i in part.sample_index)
    s = c.samples[k]
    T_corner_lidar = inv_T(lidar_corner_pose(cell, s.T_base_tool))
    truth = simulate_scan(paper_cell(), s.T_base_tool, None)
    on_floor = np.flatnonzero(truth.face == 0)
    assert on_floor.size > 40
    mid = on_floor[on_floor.size // 2]
    ray = T_corner_lidar[:3, :2] @ s.scan.directions()[mid]
    p = T_corner_lidar[:3, 3] + truth.true_ranges_mm[mid] * ray
    post = Background(np.zeros((0, 3)), np.zeros(0), np.array([p[:2] + 20.0 * ray[:2] / np.linalg.norm(ray[:2])]),
                      50.0, (0.0, 400.0))
    dirs = s.scan.directions() @ T_corner_lidar[:3, :2].T
    rng = np.random.default_rng(5)
    r = cast_background(T_corner_lidar[:3, 3], dirs, post)
    hit = np.isfinite(r)
    assert hit.sum() > 20  # the post is in view, and its foot is at the floor's plane
    ranges = np.where(hit, r + rng.uniform(-2.0, 2.0, r.size), 0.0)
    only_post = with_sample(c, k, scan=Scan(ranges, s.scan.start_angle_rad, s.scan.step_rad))
    _, part2 = _partial_of(only_post)
    assert k not in part2.sample_index
    assert len(part2.sample_index) == len(part.sample_index) - 1

    # A sheet lying on the floor plate along the scan's floor line, rising 4 deg from it: its
    # first ~100 mm lie within the assignment tolerance of the floor, the rest above it.
    ends = T_corner_lidar[:3, 3] + truth.true_ranges_mm[on_floor[[0, -1]], None] * dirs[on_floor[[0, -1]]]
    d = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    a = np.radians(4.0)
    n = np.cos(a) * np.array([0.0, 0.0, 1.0]) - np.sin(a) * d
    o = T_corner_lidar[:3, 3]
    with np.errstate(divide="ignore"):
        t = (n @ (p - o)) / (dirs @ n)
    q = o + t[:, None] * dirs
    ahead = np.zeros(t.size, dtype=bool)
    ahead[on_floor] = (q[on_floor] - p) @ d > 0
    assert 30 < np.count_nonzero(ahead & (q[:, 2] < 5.0))  # beams on the sheet within 5 mm of the floor
    ranges = np.where(ahead, t + rng.uniform(-2.0, 2.0, t.size), 0.0)
    sheet = with_sample(c, k, scan=Scan(ranges, s.scan.start_angle_rad, s.scan.step_rad))
    _, part3 = _partial_of(sheet)
    assert k not in part3.sample_index and k in part3.refused  # its line stands off the floor's plane


def test_the_auto_loss_rule_sees_the_partial_points(campaigns):
    """Multipath (5 % of returns read 5-8 mm long) on the two-face scans alone: the full scans'
    residuals are clean, the partial points' are not, and loss="auto" turns to Huber."""
    c = campaigns[1]
    rng = np.random.default_rng(9)
    samples = list(c.samples)
    for k in range(N_FULL, N_FULL + N_TWO):
        s = samples[k]
        r = s.scan.ranges_mm.copy()
        hit = np.flatnonzero(r > 0)
        wild = rng.choice(hit, size=hit.size // 20, replace=False)
        r[wild] += rng.uniform(5.0, 8.0, wild.size)
        samples[k] = Sample(index=s.index, T_base_tool=s.T_base_tool, scan=Scan(r, s.scan.start_angle_rad, s.scan.step_rad))
    bad = Campaign(None, c.meta, tuple(samples), c.truth_T_tool_lidar)
    assert solve(full_only(bad), trust=None).loss.startswith("linear (auto: ")
    r = solve(bad, trust=None)
    assert len(r.scans_partial) == N_TWO and r.loss.startswith("huber (auto: ")


def test_scans_with_nearly_parallel_lines_give_their_face_points():
    """Views whose corner triangle is a sliver (no corner-angle rule in the sampler): the corner
    extraction rejects a few for nearly parallel lines (3 of these 300), and their points enter."""
    cell = paper_cell()
    rng = np.random.default_rng(3)
    poses = sample_tool_poses(cell, 300, rng, min_corner_angle_rad=0.0, min_points_per_face=20, min_cos_incidence=0.1)
    c = sim_to_campaign(simulate_campaign(cell, 0, rng, noise_mm=2.0, T_base_tool=poses))
    parallel = [r.index for r in extract(c).rejected if "nearly parallel" in r.reason]
    assert len(parallel) >= 2
    keep = sorted(set(range(20)) - set(parallel)) + parallel
    sub = Campaign(None, c.meta, tuple(c.samples[i] for i in sorted(keep)), c.truth_T_tool_lidar)
    r = solve(sub, trust=None)
    assert set(r.scans_partial) == set(parallel) and not set(parallel) & set(r.scans_used)
    assert r.partial_points >= 2 * MIN_GROUP_POINTS * len(parallel)
