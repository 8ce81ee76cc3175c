"""Scan geometry and the plane observations container."""

import numpy as np
import pytest

from cellcal.observations import PlaneObservations
from cellcal.scan import Scan


def test_beam_angles_points_and_no_returns():
    s = Scan([1000.0, 0.0, np.nan, 2000.0], np.radians(90.0), np.radians(-90.0))
    np.testing.assert_allclose(np.degrees(s.angles_rad()), [90, 0, -90, -180])
    assert list(s.valid()) == [True, False, False, True]
    p = s.points_xy()
    np.testing.assert_allclose(p[0], [0.0, 1000.0], atol=1e-9)
    np.testing.assert_allclose(p[3], [-2000.0, 0.0], atol=1e-9)
    assert np.all(np.isnan(p[1])) and np.all(np.isnan(p[2]))


def test_scan_is_immutable_so_cached_points_stay_true():
    r = np.array([1000.0, 1000.0])
    s = Scan(r, 0.0, 0.1)
    r[0] = 5.0  # the caller's array is copied
    assert s.ranges_mm[0] == 1000.0
    with pytest.raises(ValueError):
        s.ranges_mm[0] = 1.0
    with pytest.raises(ValueError):
        s.points_xy()[0, 0] = 1.0
    assert s.points_xy() is s.points_xy()  # computed once


def test_scan_rejects_bad_fan_and_rssi():
    with pytest.raises(ValueError, match="not a valid fan"):
        Scan([1.0], 0.0, 0.0)
    with pytest.raises(ValueError, match="rssi has 1 values but ranges_mm has 2"):
        Scan([1.0, 2.0], 0.0, 0.1, rssi=[3])


def test_observations_map_to_base_and_subset():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, 3] = [10.0, 0.0, 0.0]
    X = np.eye(4)
    X[:3, 3] = [0.0, 0.0, 5.0]
    obs = PlaneObservations(T, [0, 1, 2, 1], [0, 1, 2, 0], [[1, 2], [3, 4], [5, 6], [7, 8]], np.tile([1.0, 0.0], (4, 1)))
    np.testing.assert_allclose(obs.points_base(X)[1], [13.0, 4.0, 5.0])
    sub = obs.subset([1])
    assert sub.n_scans == 1 and list(sub.scan) == [0, 0] and list(sub.face) == [1, 0]
    with pytest.raises(ValueError, match="scan index out of range"):
        PlaneObservations(T, [3], [0], [[0, 0]], [[1, 0]])
    with pytest.raises(ValueError, match="lengths differ"):
        PlaneObservations(T, [0, 1], [0], [[0, 0]], [[1, 0]])
