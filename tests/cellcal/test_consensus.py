"""Tests of the pose statistics of cellcal.geometry the consistency checks rest on:
rotation_angles_deg (a stack) and consensus_pose (a robust mean pose)."""

from __future__ import annotations

import numpy as np

from cellcal.geometry import (
    consensus_pose,
    exp_so3,
    make_T,
    rotation_angle_deg,
    rotation_angles_deg,
    rotation_error_deg,
)


def _poses(rng, n, T0, rot_sd_rad, trans_sd_mm):
    return np.array([T0 @ make_T(exp_so3(rng.normal(0, rot_sd_rad, 3)), rng.normal(0, trans_sd_mm, 3)) for _ in range(n)])


def test_rotation_angles_of_a_stack_are_each_rotations_angle():
    rng = np.random.default_rng(3)
    R = np.array([exp_so3(w) for w in rng.normal(0, 1.5, (50, 3))])
    got = rotation_angles_deg(R)
    assert got.shape == (50,)
    assert np.array_equal(got, [rotation_angle_deg(r) for r in R])
    # against the geodesic angle of log_so3; arccos near 0 and 180 deg keeps ~1e-6 deg
    np.testing.assert_allclose(got, [rotation_error_deg(r, np.eye(3)) for r in R], atol=1e-5)  # deg


def test_consensus_pose_ignores_a_minority_of_far_poses():
    rng = np.random.default_rng(7)
    T0 = make_T(exp_so3([0.3, -0.2, 1.1]), [1200.0, -300.0, 150.0])
    good = _poses(rng, 12, T0, np.radians(0.2), 1.0)
    bad = _poses(rng, 7, T0 @ make_T(exp_so3([0.0, 0.0, 0.6]), [400.0, 0.0, 0.0]), np.radians(5), 50.0)
    T = consensus_pose(np.concatenate([good, bad])[rng.permutation(19)])
    # 12 poses of 0.2 deg / 1 mm scatter among 7 far ones: measured 0.13 deg / 0.18 mm off T0
    # (a plain mean would be ~150 mm off); limits about 3x that.
    assert rotation_error_deg(T[:3, :3], T0[:3, :3]) < 0.4  # deg
    assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) < 0.6  # mm
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12) and np.linalg.det(T[:3, :3]) > 0
