"""The batched fast pass (cellcal.features.batch.extract_corners) gives every scan what
extract_corner gives it alone: the same labels and segments, lines equal to rounding, the same
rejections with the same reasons, over clean, noisy and cluttered campaigns of both corner
kinds, spikes, dropouts, scans without returns, two faces only, nearly parallel lines and a
second beam fan in the same batch."""

from __future__ import annotations

import numpy as np
import pytest
from test_features import (
    BOWL,
    FAN_COARSE,
    INNER,
    INNER_CLUTTER,
    OUTER,
    OUTER_CLUTTER,
    T_INNER_A,
    T_OUTER,
    _random_inner_views,
    make_scan,
    polyline_scan,
)

from cellcal.errors import DegenerateScanError, FeatureError
from cellcal.features import extract_corner
from cellcal.features.batch import extract_corners
from cellcal.features.fast import fast_extract
from cellcal.features.feature import DEFAULT_PARAMS
from cellcal.fixture import FixtureKind
from cellcal.scan import Scan
from cellcal.sim import paper_cell, simulate_campaign

# Lines agree to rounding: the batch sums moments by bincount where the per-scan pass uses a
# matrix product; measured differences are below 1e-12 mm / rad.
LINE_TOL = 1e-9  # mm for points and rms, unit vector components for directions


def _campaign_scans(kind: str, clutter: bool, seed: int, n: int, **noise) -> list[Scan]:
    cell = paper_cell(kind, clutter=clutter)
    sim = simulate_campaign(cell, n, np.random.default_rng([7, seed]), noise_mm=2.0, **noise)
    return list(sim.scans)


def _cut(scan: Scan, keep: slice) -> Scan:
    """The scan with every beam outside ``keep`` reading 0 (no return)."""
    r = np.zeros_like(scan.ranges_mm)
    r[keep] = scan.ranges_mm[keep]
    return Scan(r, scan.start_angle_rad, scan.step_rad)


def _hard_scans(base: list[Scan]) -> list[Scan]:
    """Views the campaigns rarely give: no returns, a handful, part of a view (often two faces
    only), nearly parallel lines, a ridge, a coarse fan in clutter."""
    s0 = base[0]
    n = s0.n_beams
    out = [
        Scan(np.zeros(n), s0.start_angle_rad, s0.step_rad),
        _cut(s0, slice(100, 110)),
        polyline_scan(BOWL + [(450, 1500 - 300 * np.tan(np.radians(6)))]),
        polyline_scan([(-500, 1500), (-150, 1000), (150, 1000), (500, 1500)]),
    ]
    for s in base[1:13]:
        out += [_cut(s, slice(0, n // 2)), _cut(s, slice(n // 3, n)), _cut(s, slice(n // 4, 3 * n // 4))]
    out += [scan for scan, _ in _random_inner_views(np.random.default_rng(11), 40)]
    rng = np.random.default_rng(5)
    for _ in range(3):
        out.append(make_scan(T_INNER_A, INNER + INNER_CLUTTER, FAN_COARSE, lam=2.0, mixed=True, spikes=4, dropout=0.03, rng=rng)[0])
    return out


def _outer_hard_scans() -> list[Scan]:
    rng = np.random.default_rng(6)
    return [
        make_scan(T_OUTER, OUTER + OUTER_CLUTTER, lam=2.0, mixed=True, spikes=s, dropout=0.03, rng=rng)[0]
        for s in (0, 2, 4, 6, 8) * 4
    ]


def _per_scan(scans, kind):
    out = []
    for i, s in enumerate(scans):
        try:
            out.append(extract_corner(s, kind, scan_id=i))
        except FeatureError as e:
            out.append(e)
    return out


def _assert_same(batched, single):
    assert len(batched) == len(single)
    for i, (b, s) in enumerate(zip(batched, single)):
        if isinstance(s, FeatureError):
            assert type(b) is type(s) and str(b) == str(s), (i, b, s)
            continue
        assert not isinstance(b, FeatureError), (i, b)
        assert b.kind is s.kind, i
        assert np.array_equal(b.labels, s.labels), i
        assert b.segments == s.segments, i
        for lb, ls in zip(b.lines, s.lines):
            assert lb.n_points == ls.n_points, i
            assert np.max(np.abs(lb.point_mm - ls.point_mm)) < LINE_TOL, i
            assert np.max(np.abs(lb.direction - ls.direction)) < LINE_TOL, i
            assert abs(lb.rms_mm - ls.rms_mm) < LINE_TOL, i


@pytest.mark.parametrize("kind", ["inner", "outer"])
def test_batched_features_equal_the_per_scan_pass(kind):
    scans = []
    for seed in range(3):
        scans += _campaign_scans(kind, clutter=seed > 0, seed=seed, n=60, dropout=0.01 * seed, spikes=0.005 * seed)
    scans += _hard_scans(scans) if kind == "inner" else _outer_hard_scans() + [_cut(s, slice(0, 420)) for s in scans[:20]]
    single = _per_scan(scans, kind)
    batched = extract_corners(scans, kind, scan_ids=list(range(len(scans))))
    _assert_same(batched, single)
    # Both paths are exercised: scans the batch answers, scans the careful pass decides (a
    # feature or an error), and rejections of more than one kind.
    answered = sum(fast_extract(s, FixtureKind.parse(kind), DEFAULT_PARAMS) is not None for s in scans)
    errors = [e for e in single if isinstance(e, FeatureError)]
    careful_features = len(scans) - answered - len(errors)
    assert answered >= 100, answered
    assert careful_features >= 2, careful_features  # 3 of either kind
    assert len(errors) >= 5 and len({str(e).split(": ", 1)[1][:20] for e in errors}) >= 2, errors
    if kind == "inner":
        assert any(isinstance(e, DegenerateScanError) for e in errors)


def test_batched_features_of_no_scans_and_names_in_errors():
    assert extract_corners([], "inner") == []
    s = Scan(np.zeros(841), 0.0, np.radians(1 / 12))
    (e,) = extract_corners([s], "inner", scan_ids=[42])
    assert isinstance(e, FeatureError) and str(e).startswith("scan 42:"), e
    with pytest.raises(ValueError, match="kind"):
        extract_corners([s], "sideways")
