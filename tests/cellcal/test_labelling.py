"""One consistent face reading over a campaign, from lines given in arbitrary order."""

import numpy as np
import pytest

from cellcal.corner import CornerLines, corner_candidates
from cellcal.errors import HandEyeError
from cellcal.geometry import rotation_error_deg
from cellcal.labelling import resolve_labelling
from cellcal.sim import paper_cell, simulate_campaign


def tls(pts):
    c = pts.mean(axis=0)
    return c, np.linalg.svd(pts - c)[2][0]


def shuffled_lines(sim, k, rng, kind):
    """CornerLines of scan k from its true face labels, lines in a random order (inner) or with
    the walls in random order (outer), as an extractor that cannot tell the faces apart gives."""
    scan, face = sim.scans[k], sim.faces[k]
    xy = scan.points_xy()
    order = rng.permutation(3) if kind == "inner" else np.r_[0, rng.permutation([1, 2])]
    pts = [xy[face == f] for f in order]
    fits = [tls(p) for p in pts]
    return CornerLines(np.array([f[0] for f in fits]), np.array([f[1] for f in fits]), tuple(pts))


def consistency(sim, T_lidar_corner):
    """Largest rotation (deg) and translation (mm) spread of T_base_corner over the scans."""
    T = sim.T_base_tool @ sim.cell.T_tool_lidar @ T_lidar_corner
    rot = max(rotation_error_deg(Tk, T[0]) for Tk in T)
    trans = float(np.max(np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1)))
    return rot, trans


@pytest.mark.parametrize("kind, seed", [("inner", 1), ("inner", 2), ("outer", 3)])
def test_noise_free_reading_is_consistent(kind, seed):
    rng = np.random.default_rng(seed)
    sim = simulate_campaign(paper_cell(kind), 30, rng)
    cands = [corner_candidates(shuffled_lines(sim, k, rng, kind), kind, scan=k) for k in range(30)]
    res = resolve_labelling(sim.T_base_tool, cands)
    T_lc = np.array([cands[k][c].T_lidar_corner for k, c in enumerate(res.choice)])
    rot, trans = consistency(sim, T_lc)
    assert rot < 1e-6 and trans < 1e-6  # deg, mm: one fixture pose for every scan
    assert res.total_cost < 1e-6


def test_noisy_reading_is_consistent():
    rng = np.random.default_rng(5)
    sim = simulate_campaign(paper_cell("inner"), 40, rng, noise_mm=2.0)
    cands = [corner_candidates(shuffled_lines(sim, k, rng, "inner"), "inner", scan=k) for k in range(40)]
    res = resolve_labelling(sim.T_base_tool, cands)
    T_lc = np.array([cands[k][c].T_lidar_corner for k, c in enumerate(res.choice)])
    rot, trans = consistency(sim, T_lc)
    # Single-scan corner poses at lambda = 2 mm scatter by about a degree and ~10 mm; a wrong
    # reading would be tens of degrees off.
    assert rot < 5.0 and trans < 60.0


def test_wrong_reading_costs_more():
    rng = np.random.default_rng(6)
    sim = simulate_campaign(paper_cell("inner"), 20, rng)
    cands = [corner_candidates(shuffled_lines(sim, k, rng, "inner"), "inner", scan=k) for k in range(20)]
    res = resolve_labelling(sim.T_base_tool, cands)
    worse = res.choice.copy()
    worse[3] = (worse[3] + 1) % len(cands[3])
    T_lc = np.array([cands[k][c].T_lidar_corner for k, c in enumerate(worse)])
    assert consistency(sim, T_lc)[0] > 1.0  # deg: the other readings really are different poses


def test_needs_three_scans():
    rng = np.random.default_rng(7)
    sim = simulate_campaign(paper_cell("inner"), 3, rng)
    cands = [corner_candidates(shuffled_lines(sim, k, rng, "inner"), "inner", scan=k) for k in range(3)]
    with pytest.raises(HandEyeError, match="at least 3"):
        resolve_labelling(sim.T_base_tool[:2], cands[:2])
