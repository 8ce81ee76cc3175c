"""Locating the nozzle (cellcal/nozzle.py) in clouds of simulated sweeps (cellcal/simsweep.py).

Clouds are built with the truth's calibration and clock offset, so what is left is the range
noise (U[-2, 2] mm), the sampling and the fit. Short sweeps (150 mm under the 120 mm nozzle, two
passes) keep a sweep to a second or two. Tolerances are about 3x the errors measured over seeds
1..8 and 10..25 at 250 mm/s and 1..4 at 80 mm/s: centre at most 0.018 mm off per axis, axis at most
0.0036 deg, radius within 0.007 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.cloud import build_cloud
from cellcal.errors import CalibrationError
from cellcal.geometry import make_T
from cellcal.nozzle import NozzleFit, TargetNotFound, locate_nozzle
from cellcal.simsweep import NozzleScene, paper_nozzle, simulate_sweep

D = 120.0
CENTRE_TOL_MM = 0.05
AXIS_TOL_DEG = 0.012


def nozzle_cloud(seed: int, speed: float = 250.0, sweep_mm: float = 150.0, **kw):
    """(points (K, 3) mm, truth centre (3,), truth axis (3,)) of a two-pass sweep at 6 ms offset."""
    sim = simulate_sweep(np.random.default_rng(seed), target="nozzle", speed_mm_s=speed, passes=2,
                         sweep_mm=sweep_mm, time_offset_s=0.006, **kw)
    cloud = build_cloud(sim.sweep(), sim.truth["T_tool_lidar"], sim.truth["time_offset_s"])
    return cloud.points_mm, np.array(sim.truth["center_mm"]), np.array(sim.truth["axis"])


def axis_error_deg(fit: NozzleFit, axis) -> float:
    return float(np.degrees(np.arccos(np.clip(fit.axis @ axis, -1.0, 1.0))))


@pytest.fixture(scope="module")
def fast():
    return nozzle_cloud(1)


@pytest.fixture(scope="module")
def fast_fit(fast):
    return locate_nozzle(fast[0], D)


def test_centre_axis_and_radius_at_250_mm_s(fast, fast_fit):
    _, centre, axis = fast
    f = fast_fit
    # measured: 0.004, 0.015, 0.008 mm; 0.0035 deg; radius 59.993 mm
    assert np.all(np.abs(f.center_mm - centre) <= CENTRE_TOL_MM)
    assert axis_error_deg(f, axis) <= AXIS_TOL_DEG
    assert abs(f.radius_mm - D / 2) <= 0.02
    assert f.axis[2] > 0.99  # from the bottom face up into the nozzle
    # measured: 12,067 bottom and 4,194 side points, rms 1.04 mm (the U[-2, 2] noise has sd 1.15)
    assert f.bottom_points > 10_000 and f.side_points > 3_000
    assert 0.8 <= f.rms_mm <= 1.3


def test_centre_at_80_mm_s():
    points, centre, axis = nozzle_cloud(2, speed=80.0, sweep_mm=130.0)
    f = locate_nozzle(points, D)
    # measured (150 mm sweeps, seeds 1..4): at most 0.009 mm, 0.001 deg
    assert np.all(np.abs(f.center_mm - centre) <= CENTRE_TOL_MM)
    assert axis_error_deg(f, axis) <= AXIS_TOL_DEG


def test_sd_covers_the_error_over_seeds():
    # Over 24 seeds (1..8, 10..25) the largest |error| / sd was 2.3 (y) of 72 components and 1.9 for the axis
    # (per tilt direction); 3 sd must cover every one. The sd is not inflated to do it: 0.004 to
    # 0.011 mm measured.
    for seed in (21, 22, 23):
        points, centre, axis = nozzle_cloud(seed)
        f = locate_nozzle(points, D)
        assert np.all(np.abs(f.center_mm - centre) <= 3.0 * f.center_sd_mm), (seed, f.center_mm - centre, f.center_sd_mm)
        assert axis_error_deg(f, axis) <= 3.5 * f.axis_sd_deg, seed
        assert np.all(f.center_sd_mm <= 0.03) and f.axis_sd_deg <= 0.01


def test_spikes_and_background_do_not_move_it(fast):
    points, centre, _ = fast
    rng = np.random.default_rng(5)
    lo, hi = points.min(axis=0), points.max(axis=0)
    spikes = rng.uniform(lo - 200, hi + 200, (points.shape[0] // 20, 3))  # 5 % of the points, anywhere
    far = rng.uniform(-1e4, 1e4, (100, 3))
    # A 40 mm puck and a 150 x 60 mm girder below the plate: horizontal patches of other sizes.
    puck = np.column_stack([rng.uniform(-20, 20, (3000, 2)) + [1620, -400], rng.uniform(-1, 1, 3000) + 3100])
    puck = puck[np.hypot(puck[:, 0] - 1620, puck[:, 1] + 400) < 20]
    girder = np.column_stack([rng.uniform(1535, 1685, 5000), rng.uniform(400, 460, 5000),
                              rng.uniform(-1, 1, 5000) + 3150])
    f = locate_nozzle(np.vstack([points, spikes, far, puck, girder]), D)
    # measured: 0.004, 0.016, 0.008 mm off
    assert np.all(np.abs(f.center_mm - centre) <= CENTRE_TOL_MM)


def test_seen_from_straight_below_the_edge_alone_fixes_it():
    scene, waypoints = paper_nozzle(lateral_mm=0.0, sweep_mm=150.0)
    sim = simulate_sweep(np.random.default_rng(2), target="nozzle", speed_mm_s=250.0, scene=scene, waypoints=waypoints)
    cloud = build_cloud(sim.sweep(), sim.truth["T_tool_lidar"], sim.truth["time_offset_s"])
    f = locate_nozzle(cloud.points_mm, D)
    err = f.center_mm - np.array(sim.truth["center_mm"])
    assert f.side_points == 0  # the bottom face hides the side
    # measured: 0.008, 0.047, 0.001 mm off, sd 0.019, 0.043, 0.012 mm
    assert np.all(np.abs(err) <= 0.15)
    assert np.all(np.abs(err) <= 3.0 * f.center_sd_mm)


def tilted_cloud(tilt_deg: float):
    """(points, scene) of a sweep under the nozzle tilted tilt_deg from vertical (about x and y)."""
    scene, waypoints = paper_nozzle(sweep_mm=150.0)
    R = Rotation.from_euler("xy", [0.6 * tilt_deg, 0.8 * tilt_deg], degrees=True).as_matrix()
    tilted = NozzleScene(make_T(R, scene.center_mm), scene.diameter_mm, scene.length_mm, scene.T_tool_lidar, scene.beam)
    sim = simulate_sweep(np.random.default_rng(3), target="nozzle", speed_mm_s=250.0, scene=tilted, waypoints=waypoints)
    return build_cloud(sim.sweep(), sim.truth["T_tool_lidar"], sim.truth["time_offset_s"]).points_mm, tilted


def test_a_tilted_nozzle_within_10_deg_is_located_and_beyond_refused():
    points, scene = tilted_cloud(6.0)
    f = locate_nozzle(points, D)
    # measured: 0.001, 0.007, 0.0003 mm and 0.0008 deg off (at 10 deg: 0.011 mm, 0.005 deg)
    assert np.all(np.abs(f.center_mm - scene.center_mm) <= CENTRE_TOL_MM)
    assert axis_error_deg(f, scene.axis) <= AXIS_TOL_DEG
    points, _ = tilted_cloud(15.0)
    with pytest.raises(TargetNotFound, match=r"is tilted 1\d\.\d deg from vertical; a nozzle's axis is looked for "
                                             r"within 10 deg of base z"):
        locate_nozzle(points, D)


def test_the_plate_alone_is_no_nozzle(fast):
    points = fast[0]
    plate = points[points[:, 2] > 3500.0]
    with pytest.raises(TargetNotFound, match=r"no horizontal disc of 120 mm; the horizontal patches nearest that "
                                             r"size are \d+ x \d+ mm at z 35\d\d mm") as e:
        locate_nozzle(plate, D)
    assert isinstance(e.value, CalibrationError)
    assert f"among {plate.shape[0]:,} points" in str(e.value)


def test_a_square_plate_of_about_that_size_is_no_nozzle(fast):
    points = fast[0]
    rng = np.random.default_rng(1)
    square = np.column_stack([rng.uniform(-50, 50, (40_000, 2)) + [1600, 100], rng.uniform(-2, 2, 40_000) + 3000])
    # measured: its outline 4.0 mm (sd) off a circle, a disc's 0.04 to 0.1 mm
    with pytest.raises(TargetNotFound, match=r"the 10\d x 10\d mm patch at z 299\d mm is not round"):
        locate_nozzle(np.vstack([square, points[points[:, 2] > 3500.0]]), D)


def test_background_alone_is_no_nozzle():
    scattered = np.random.default_rng(3).uniform([1000, -1000, 2000], [2000, 1000, 4000], (30_000, 3))
    with pytest.raises(TargetNotFound, match="no horizontal patch at all"):
        locate_nozzle(scattered, D)
    with pytest.raises(TargetNotFound, match="too few points"):
        locate_nozzle(scattered[:10], D)


def test_wrong_diameter_is_refused(fast):
    points = fast[0]
    with pytest.raises(TargetNotFound, match=r"no horizontal disc of 240 mm"):
        locate_nozzle(points, 2 * D)
    # Within the patch search's 20 %, the side's own radius refuses it.
    with pytest.raises(TargetNotFound, match=r"has a side of 120\.\d mm, not 132 mm"):
        locate_nozzle(points, 132.0)


@pytest.mark.parametrize("points, diameter, match", [
    (np.zeros((10, 2)), D, r"points_mm must be \(K, 3\)"),
    (np.zeros((10, 3)), 0.0, "must be a finite number > 0"),
    (np.zeros((10, 3)), float("nan"), "must be a finite number > 0"),
    (np.zeros((10, 3)), "wide", "is not a number"),
])
def test_bad_arguments(points, diameter, match):
    with pytest.raises(CalibrationError, match=match):
        locate_nozzle(points, diameter)


def test_to_json(fast_fit):
    doc = fast_fit.to_json()
    assert set(doc) == {"center_mm", "axis", "center_sd_mm", "axis_sd_deg", "radius_mm", "bottom_points",
                        "side_points", "rms_mm"}
    assert doc["center_mm"] == list(fast_fit.center_mm) and len(doc["axis"]) == 3
    assert all(type(v) is float for v in doc["center_sd_mm"]) and type(doc["side_points"]) is int
