"""api/cloudplot.py: the cloud's PNG opens, has its size, shows something, marks the centre, and
is replaced whole or not at all."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from api import cloudplot
from api.cloudplot import write_cloud_png

CENTRE = np.array([1610.0, 140.0, 3230.0])


@pytest.fixture(scope="module")
def points():
    """A 120 mm disc 300 mm under a 1 m plate, with noise and a few spikes (mm)."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-60, 60, (20_000, 2))
    disc = np.column_stack([xy[np.hypot(*xy.T) < 60] + CENTRE[:2], np.full(int(np.sum(np.hypot(*xy.T) < 60)), CENTRE[2])])
    plate = np.column_stack([rng.uniform(1100, 2100, 30_000), rng.uniform(-400, 600, 30_000), np.full(30_000, 3530.0)])
    cloud = np.vstack([disc, plate])
    cloud[:, 2] += rng.uniform(-2, 2, cloud.shape[0])
    return np.vstack([cloud, rng.uniform(-5e3, 5e3, (20, 3))])


def red_pixels(image) -> int:
    """Pixels of the centre's pure red (viridis, the colour map, has none)."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(np.sum((r > 0.8) & (g < 0.3) & (b < 0.3)))


def test_png_opens_with_its_size_and_is_not_blank(tmp_path, points):
    path = write_cloud_png(tmp_path / "c.png", points, title="plain")
    image = mpimg.imread(path)
    assert image.shape == (550, 1200, 4)
    assert float(image[..., :3].std()) > 0.04  # measured 0.127: points, axes and text, not one colour
    # The points are coloured by height: the disc's dark violet and the plate's yellow are both there
    # (measured 1835 and 1153 pixels).
    assert np.sum((image[..., 0] < 0.35) & (image[..., 2] > 0.3) & (image[..., 1] < 0.2)) > 100
    assert np.sum((image[..., 0] > 0.8) & (image[..., 1] > 0.8) & (image[..., 2] < 0.3)) > 100
    assert red_pixels(image) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["c.png"]  # no temporary file left


def test_a_marked_centre_changes_the_image(tmp_path, points):
    plain = mpimg.imread(write_cloud_png(tmp_path / "a.png", points))
    marked = mpimg.imread(write_cloud_png(tmp_path / "b.png", points, center_mm=CENTRE, axis=[0, 0, 2]))
    zoomed = mpimg.imread(write_cloud_png(tmp_path / "c.png", points, center_mm=CENTRE, axis=[0, 0, 1],
                                          window_mm=360.0))
    assert red_pixels(plain) == 0
    assert red_pixels(marked) > 300 and red_pixels(zoomed) > 300  # two crosses and the axis: 1157 measured
    assert not np.array_equal(plain, marked) and not np.array_equal(marked, zoomed)


def test_a_large_cloud_is_subsampled_and_an_empty_one_drawn(tmp_path, points, monkeypatch):
    monkeypatch.setattr(cloudplot, "MAX_DRAWN_POINTS", 1000)
    few = mpimg.imread(write_cloud_png(tmp_path / "few.png", points))
    monkeypatch.setattr(cloudplot, "MAX_DRAWN_POINTS", 200_000)
    assert not np.array_equal(few, mpimg.imread(write_cloud_png(tmp_path / "all.png", points)))
    empty = mpimg.imread(write_cloud_png(tmp_path / "empty.png", np.zeros((0, 3))))
    assert empty.shape == (550, 1200, 4)


def test_replaces_a_file_whole(tmp_path, points):
    path = tmp_path / "c.png"
    path.write_bytes(b"old")
    write_cloud_png(path, points)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(FileNotFoundError):
        write_cloud_png(tmp_path / "missing" / "c.png", points)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.png"]


@pytest.mark.parametrize("kwargs, match", [
    (dict(points_mm=np.zeros((5, 2))), r"points_mm must be \(K, 3\)"),
    (dict(center_mm=[1.0, 2.0]), "center_mm must be 3 finite numbers"),
    (dict(axis=[0.0, 0.0, 0.0], center_mm=[0, 0, 0]), "axis is the zero vector"),
    (dict(window_mm=100.0), "window_mm needs center_mm"),
    (dict(window_mm=-1.0, center_mm=[0, 0, 0]), "window_mm -1.0 must be a finite number > 0"),
])
def test_bad_arguments(tmp_path, points, kwargs, match):
    args = {"points_mm": points, **kwargs}
    with pytest.raises(ValueError, match=match):
        write_cloud_png(tmp_path / "x.png", args.pop("points_mm"), **args)
    assert not (tmp_path / "x.png").exists()
