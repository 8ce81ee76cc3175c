"""Transforms and pose conversions: round trips and conventions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.geometry import (
    T_from_abb,
    T_from_ur_pose,
    T_from_xyz_quat,
    T_to_abb,
    T_to_ur_pose,
    T_to_xyz_quat,
    euler_sum_error_deg,
    exp_so3,
    inv_T,
    is_rigid,
    log_so3,
    make_T,
    orthonormalize,
    rotation_error_deg,
    skew,
    translation_error_mm,
)

RNG = np.random.default_rng(7)


def random_T(rng=RNG, scale=1000.0):
    return make_T(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.uniform(-scale, scale, 3))


@pytest.mark.parametrize("k", range(20))
def test_xyz_quat_round_trip(k):
    T = random_T()
    xyz, q = T_to_xyz_quat(T)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(T_from_xyz_quat(xyz, q), T, atol=1e-12)
    # -q is the same rotation
    np.testing.assert_allclose(T_from_xyz_quat(xyz, -q), T, atol=1e-12)


def test_quat_order_is_wxyz():
    # 90 deg about z: w = cos 45, z = sin 45
    T = T_from_xyz_quat([0, 0, 0], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_quat_rejects_zero():
    with pytest.raises(ValueError, match="not a rotation"):
        T_from_xyz_quat([0, 0, 0], [0, 0, 0, 0])


@pytest.mark.parametrize("k", range(10))
def test_ur_round_trip_metres_and_rotvec(k):
    T = random_T()
    pose = T_to_ur_pose(T)
    np.testing.assert_allclose(pose[:3], T[:3, 3] / 1000.0, atol=1e-15)
    assert np.linalg.norm(pose[3:]) <= np.pi + 1e-12
    np.testing.assert_allclose(T_from_ur_pose(pose), T, atol=1e-9)


def test_ur_pose_known_value():
    # UR: [x, y, z] in m, rotation vector; 180 deg about x
    T = T_from_ur_pose([0.1, -0.2, 0.3, np.pi, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [100, -200, 300], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.diag([1, -1, -1]), atol=1e-12)


@pytest.mark.parametrize("k", range(10))
def test_abb_round_trip_q1_scalar(k):
    T = random_T()
    trans, rot = T_to_abb(T)
    assert rot[0] >= 0
    np.testing.assert_allclose(T_from_abb(trans, rot), T, atol=1e-12)


def test_abb_identity_quaternion():
    T = T_from_abb([1, 2, 3], [1, 0, 0, 0])
    np.testing.assert_allclose(T, make_T(np.eye(3), [1, 2, 3]))


def test_inverse_and_stack():
    Ts = np.array([random_T() for _ in range(5)])
    np.testing.assert_allclose(inv_T(Ts) @ Ts, np.tile(np.eye(4), (5, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(inv_T(Ts[0]), np.linalg.inv(Ts[0]), atol=1e-9)


def test_orthonormalize_projects_to_proper_rotation():
    R = Rotation.random(random_state=3).as_matrix()
    M = R + 1e-3 * RNG.normal(size=(3, 3))
    Q = orthonormalize(M)
    assert is_rigid(make_T(Q, [0, 0, 0]))
    assert rotation_error_deg(Q, R) < 0.2
    # a reflection is mapped to a proper rotation, never det -1
    assert np.linalg.det(orthonormalize(np.diag([1.0, 1.0, -1.0]))) > 0


def test_so3_exp_log_and_skew():
    w = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(log_so3(exp_so3(w)), w, atol=1e-12)
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-12)


def test_log_so3_is_scipys_rotation_vector_written_out():
    """The closed form equals Rotation.from_matrix(R).as_rotvec() on random rotations and at the
    edges of its branches (identity, tiny angles on the series, angles at and near pi), and a
    matrix that is not orthonormal still goes through scipy (the nearest rotation)."""
    Rs = list(Rotation.random(2000, random_state=3).as_matrix())
    Rs += [np.eye(3)] + [Rotation.from_rotvec(w).as_matrix() for w in (
        [1e-9, 0, 0], [0, 2e-4, -3e-4], [0, 0, 9.9e-4], [np.pi, 0, 0], [0, np.pi - 1e-7, 0], [1.2, -1.5, 1.9])]
    worst = max(np.abs(log_so3(R) - Rotation.from_matrix(R).as_rotvec()).max() for R in Rs)
    assert worst < 1e-14  # rad; measured 8.9e-16
    skewed = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix() * 1.001
    np.testing.assert_allclose(log_so3(skewed), Rotation.from_matrix(skewed).as_rotvec(), atol=1e-15)


def test_error_metrics():
    R = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    R2 = Rotation.from_euler("xyz", [10.01, 19.98, 30.005], degrees=True).as_matrix()
    assert euler_sum_error_deg(R2, R) == pytest.approx(0.035, abs=1e-9)
    assert rotation_error_deg(R, R) < 1e-6
    assert rotation_error_deg(exp_so3([0, 0, np.radians(2)]), np.eye(3)) == pytest.approx(2.0, abs=1e-9)
    # Euler differences wrap: 179.99 vs -179.99 is 0.02 deg apart
    Ra = Rotation.from_euler("xyz", [179.99, 0, 0], degrees=True).as_matrix()
    Rb = Rotation.from_euler("xyz", [-179.99, 0, 0], degrees=True).as_matrix()
    assert euler_sum_error_deg(Ra, Rb) == pytest.approx(0.02, abs=1e-6)
    assert translation_error_mm(make_T(np.eye(3), [3, 4, 0]), np.eye(4)) == pytest.approx(5.0)


def test_is_rigid_rejects():
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))
    assert not is_rigid(np.full((4, 4), np.nan))
    assert not is_rigid(np.eye(3))


def test_fast_rotvecs_match_scipy_everywhere():
    from cellcal.geometry import rotvecs

    R = Rotation.random(2000, random_state=5).as_matrix()
    edge = [np.eye(3), exp_so3([np.pi - 1e-6, 0, 0]), exp_so3([0, 1e-10, 0]),
            exp_so3(np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5]) * (np.pi - 1e-4))]
    R = np.concatenate([R, np.array(edge)])
    ours = rotvecs(R)
    np.testing.assert_allclose(ours, Rotation.from_matrix(R).as_rotvec(), atol=1e-10)
    # exactly 180 deg: the axis sign is a convention, the rotation must be the same
    half = exp_so3([0, 0, np.pi])[None]
    np.testing.assert_allclose(Rotation.from_rotvec(rotvecs(half)).as_matrix(), half, atol=1e-12)


def test_exp_so3_matches_scipy_including_tiny_angles():
    rng = np.random.default_rng(11)
    for w in [*rng.normal(size=(200, 3)) * 2.0, *rng.normal(size=(20, 3)) * 1e-9, np.zeros(3), [np.pi, 0, 0]]:
        np.testing.assert_allclose(exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
