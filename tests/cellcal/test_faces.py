"""cellcal.faces: per-point face labels from plane estimates."""

import numpy as np
import pytest

from cellcal.errors import CalibrationError
from cellcal.faces import NO_FACE, assign_faces, plane_distances

# The unit corner: floor z = 0, walls y = 0 and x = 0 (rows n, d), plates 0..400 mm.
PLANES = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])


def _points_on(face: int, rng, n: int, noise_mm: float) -> np.ndarray:
    p = rng.uniform(30.0, 400.0, (n, 3))
    p[:, 2 - face] = rng.uniform(-noise_mm, noise_mm, n)
    return p


def test_points_near_one_plane_get_that_face():
    rng = np.random.default_rng(3)
    P = np.vstack([_points_on(j, rng, 200, 2.0) for j in range(3)])
    face = assign_faces(P, PLANES, 5.0)
    np.testing.assert_array_equal(face, np.repeat([0, 1, 2], 200))


def test_far_points_edges_and_nan_get_no_face():
    P = np.array([
        [100.0, 100.0, 20.0],   # 20 mm above the floor, far from the walls
        [100.0, 2.0, 1.0],      # within 5 mm of the floor and the x-z wall: an edge
        [1.0, 1.0, 1.0],        # the vertex: near all three
        [np.nan, 0.0, 0.0],
        [100.0, 100.0, -4.9],   # under the floor, within the tolerance: the floor
    ])
    np.testing.assert_array_equal(assign_faces(P, PLANES, 5.0), [NO_FACE, NO_FACE, NO_FACE, NO_FACE, 0])


def test_extent_drops_points_on_a_planes_extension():
    P = np.array([[100.0, 100.0, 0.5], [2000.0, 100.0, 0.5]])
    np.testing.assert_array_equal(assign_faces(P, PLANES, 5.0), [0, 0])
    np.testing.assert_array_equal(assign_faces(P, PLANES, 5.0, center_mm=[0, 0, 0], radius_mm=700.0), [0, NO_FACE])


def test_non_unit_normals_are_the_same_planes():
    P = np.array([[100.0, 100.0, 3.0]])
    np.testing.assert_allclose(plane_distances(P, PLANES * 7.0), plane_distances(P, PLANES))
    assert assign_faces(P, PLANES * 7.0, 4.0)[0] == 0


@pytest.mark.parametrize(
    "args, words",
    [
        ((np.zeros((2, 2)), PLANES, 5.0), "points must be (K, 3)"),
        ((np.zeros((2, 3)), PLANES[:2], 5.0), "planes must be (3, 4)"),
        ((np.zeros((2, 3)), np.zeros((3, 4)), 5.0), "zero normal"),
        ((np.zeros((2, 3)), PLANES, 0.0), "max_distance_mm"),
        ((np.zeros((2, 3)), PLANES, float("nan")), "max_distance_mm"),
    ],
)
def test_bad_input_is_named(args, words):
    with pytest.raises(CalibrationError, match=words.replace("(", r"\(").replace(")", r"\)")):
        assign_faces(*args)


def test_extent_needs_both_values():
    with pytest.raises(CalibrationError, match="go together"):
        assign_faces(np.zeros((1, 3)), PLANES, 5.0, radius_mm=10.0)


def test_along_the_beam_the_edge_rule_ignores_the_points_own_noise():
    # Beams in the x = 100 plane, looking down at the floor near the x-z wall (y = 0): where a
    # beam meets the floor and the wall plane is noise-free, so the same beam gets the same
    # decision whatever its range error; the perpendicular rule's decision flips with it.
    rng = np.random.default_rng(4)
    origin = np.array([100.0, 300.0, 1000.0])
    for y_hit, on_edge in ((2.5, True), (30.0, False)):  # the wall plane 8.9 and 115 mm up the beam
        target = np.array([100.0, y_hit, 0.0])
        u = (target - origin) / np.linalg.norm(target - origin)
        noise = rng.uniform(-2.0, 2.0, 200)
        P = target + noise[:, None] * u
        face = assign_faces(P, PLANES, 5.0, rays=np.repeat(u[None], 200, axis=0))
        np.testing.assert_array_equal(face, NO_FACE if on_edge else 0)
    # The perpendicular rule near that edge: the decision depends on the noise drawn.
    target = np.array([100.0, 5.5, 0.0])
    u = (target - origin) / np.linalg.norm(target - origin)
    P = target + rng.uniform(-2.0, 2.0, 200)[:, None] * u
    assert len(set(assign_faces(P, PLANES, 5.0).tolist())) == 2


def test_rays_must_match_the_points():
    with pytest.raises(CalibrationError, match="rays must be"):
        assign_faces(np.zeros((2, 3)), PLANES, 5.0, rays=np.zeros((3, 3)))


def test_fixture_extent_is_the_vertex_and_the_farthest_point_with_margin():
    from cellcal.faces import EXTENT_FACTOR, EXTENT_MM, fixture_extent

    shifted = PLANES.copy()
    shifted[:, 3] = [10.0, 20.0, 30.0]  # floor z = 10, walls y = 20, x = 30: vertex (30, 20, 10)
    vertex, radius = fixture_extent(np.array([[30.0, 20.0, 110.0], [30.0, 70.0, 10.0]]), shifted)
    np.testing.assert_allclose(vertex, [30.0, 20.0, 10.0], atol=1e-12)
    assert radius == pytest.approx(EXTENT_FACTOR * 100.0 + EXTENT_MM)
    parallel = PLANES.copy()
    parallel[1] = [0.0, 0.0, 1.0, 50.0]
    with pytest.raises(CalibrationError, match="do not meet in one point"):
        fixture_extent(np.zeros((1, 3)), parallel)


def test_face_tolerance_is_five_robust_sd_and_at_least_1_mm():
    from cellcal.faces import face_tolerance_mm

    assert face_tolerance_mm(1.2) == pytest.approx(6.0)
    assert face_tolerance_mm(0.05) == 1.0
