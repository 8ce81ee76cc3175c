"""Tests for cellcal.handeye: AX = XB and AX = ZB solvers, motion checks, screw invariants.

Synthetic cell: a random T_tool_lidar X (|t| <= 200 mm), the paper's fixture pose T_base_corner,
flange poses = a nominal pose times random deltas (up to 40 deg about random axes, +-300 mm), and
T_lidar_corner = inv(T_base_tool @ X) @ T_base_corner. Corner-pose noise is applied in the corner
frame (T_lidar_corner @ dT: the vertex moves by the translation noise, the axes turn about the
vertex), which is how the corner solution errs: it estimates the vertex and the axes.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellcal.errors import HandEyeError
from cellcal.geometry import inv_T, make_T, rotation_error_deg, translation_error_mm
from cellcal.handeye import (
    ALL_PAIRS_MAX_POSES,
    AXXB_METHODS,
    PAIR_PARTNERS,
    check_motion,
    motion_pairs,
    pair_indices,
    screw_invariants,
    solve_axxb,
    solve_axzb,
)

T_BASE_CORNER = make_T(np.diag([-1.0, -1.0, 1.0]), [2540.0, 1590.0, -930.0])
T_BASE_TOOL_NOMINAL = make_T(
    Rotation.from_euler("xyz", [180.0, 0.0, 30.0], degrees=True).as_matrix(), [1500.0, 900.0, 700.0]
)
# Bounds on the error against the truth at 0.05 deg / 0.5 mm corner noise with N = 20, from
# 300 random cells: the 99th percentiles were 0.14 deg / 4.0 mm (tsai, park) and 0.14 deg /
# 5.2 mm (daniilidis); OpenCV's own Tsai reached 0.86 deg once. The lever arm (lidar ~2 m from
# the vertex) turns rotation error into mm.
NEAR_TRUTH = (0.3, 6.0)  # deg, mm
CV_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


# --------------------------------------------------------------------------------------------
# Synthetic data


def random_X(rng: np.random.Generator) -> np.ndarray:
    """Random T_tool_lidar: uniform rotation, translation anywhere in a 200 mm ball."""
    d = rng.normal(size=3)
    t = d / np.linalg.norm(d) * 200.0 * rng.uniform() ** (1 / 3)
    return make_T(Rotation.random(random_state=rng).as_matrix(), t)


def rigid_stack(rotvecs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 4, 4) transforms from (n, 3) rotation vectors (rad) and (n, 3) translations (mm)."""
    T = np.tile(np.eye(4), (len(rotvecs), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    T[:, :3, 3] = t
    return T


def flange_poses(rng: np.random.Generator, n: int, single_axis=None, max_deg=40.0) -> np.ndarray:
    """(n, 4, 4) T_base_tool: nominal times random tool-frame deltas (<= max_deg, +-300 mm)."""
    if single_axis is None:
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    else:
        axes = np.tile(np.asarray(single_axis, float) / np.linalg.norm(single_axis), (n, 1))
    angles = np.radians(rng.uniform(-max_deg, max_deg, size=n))
    return T_BASE_TOOL_NOMINAL @ rigid_stack(axes * angles[:, None], rng.uniform(-300, 300, (n, 3)))


def corners_seen(T_base_tool: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(n, 4, 4) noise-free T_lidar_corner for flange poses and T_tool_lidar X."""
    return inv_T(T_base_tool @ X) @ T_BASE_CORNER


def corner_noise(rng, T_lidar_corner, rot_deg: float, t_mm: float) -> np.ndarray:
    """T_lidar_corner @ dT with per-axis Gaussian noise: rot_deg on the axes, t_mm on the vertex."""
    n = len(T_lidar_corner)
    dT = rigid_stack(rng.normal(scale=np.radians(rot_deg), size=(n, 3)), rng.normal(scale=t_mm, size=(n, 3)))
    return T_lidar_corner @ dT


def make_case(seed: int, n: int, X=None):
    rng = np.random.default_rng(seed)
    X = random_X(rng) if X is None else X
    G = flange_poses(rng, n)
    return rng, G, corners_seen(G, X), X


def cv_hand_eye(G, C, method: str) -> np.ndarray:
    """OpenCV's T_tool_lidar (cam2gripper) from gripper2base = G, target2cam = C."""
    R, t = cv2.calibrateHandEye(
        list(G[:, :3, :3]),
        [v.reshape(3, 1) for v in G[:, :3, 3]],
        list(C[:, :3, :3]),
        [v.reshape(3, 1) for v in C[:, :3, 3]],
        method=CV_METHODS[method],  # by keyword: positionally it is taken as an output and ignored
    )
    return make_T(R, t.ravel())


def cv_robot_world(G, C) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SHAH's (T_tool_lidar, T_base_corner): world = corner, base2gripper = inv(G)."""
    Gi = inv_T(G)
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        list(C[:, :3, :3]),
        [v.reshape(3, 1) for v in C[:, :3, 3]],
        list(Gi[:, :3, :3]),
        [v.reshape(3, 1) for v in Gi[:, :3, 3]],
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    )
    # Outputs are base2world = T_corner_base and gripper2cam = T_lidar_tool.
    return inv_T(make_T(R_gc, t_gc.ravel())), inv_T(make_T(R_bw, t_bw.ravel()))


def errors(T_est, T_true) -> tuple[float, float]:
    return rotation_error_deg(T_est, T_true), translation_error_mm(T_est, T_true)


# --------------------------------------------------------------------------------------------
# 1. Noise-free recovery


@pytest.mark.parametrize("method", AXXB_METHODS)
@pytest.mark.parametrize("seed, n", [(0, 10), (1, 20), (2, 30)])
def test_axxb_noise_free_recovers_X(method, seed, n):
    _, G, C, X = make_case(seed, n)
    rot_deg, t_mm = errors(solve_axxb(G, C, method=method), X)
    assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm


@pytest.mark.parametrize("method", AXXB_METHODS)
def test_axxb_noise_free_with_motions_beyond_90_deg(method):
    # Deltas up to 85 deg give pair rotations up to 170 deg, where a rotation's quaternion may
    # come out with either sign; the solvers must not depend on it.
    rng = np.random.default_rng(28)
    X = random_X(rng)
    G = flange_poses(rng, 15, max_deg=85.0)
    A, _ = motion_pairs(G, corners_seen(G, X))
    assert np.max(screw_invariants(A)[0]) > np.radians(120.0)  # the case is what it claims
    rot_deg, t_mm = errors(solve_axxb(G, corners_seen(G, X), method=method), X)
    assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm


@pytest.mark.parametrize("seed, n", [(3, 10), (4, 30)])
def test_axzb_noise_free_recovers_X_and_Z(seed, n):
    _, G, C, X = make_case(seed, n)
    X_est, Z_est = solve_axzb(G, C)
    for est, true in ((X_est, X), (Z_est, T_BASE_CORNER)):
        rot_deg, t_mm = errors(est, true)
        assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm


def test_default_axxb_method_is_daniilidis():
    _, G, C, _ = make_case(5, 12)
    C_noisy = corner_noise(np.random.default_rng(50), C, 0.05, 0.5)
    np.testing.assert_array_equal(solve_axxb(G, C_noisy), solve_axxb(G, C_noisy, method="daniilidis"))


@pytest.mark.parametrize("method", [*AXXB_METHODS, "shah"])
def test_half_turn_mount(method):
    # A LiDAR mounted upside down: X rotates 180 deg, where Tsai's Gibbs vector is infinite.
    X = make_T(np.diag([1.0, -1.0, -1.0]), [100.0, -50.0, 80.0])
    rng, G, C, _ = make_case(6, 15, X=X)
    solve = (
        (lambda G, C: solve_axzb(G, C)[0]) if method == "shah" else (lambda G, C: solve_axxb(G, C, method))
    )
    rot_deg, t_mm = errors(solve(G, C), X)
    assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm
    rot_deg, t_mm = errors(solve(G, corner_noise(rng, C, 0.05, 0.5)), X)
    assert rot_deg < NEAR_TRUTH[0] and t_mm < NEAR_TRUTH[1], (rot_deg, t_mm)


# --------------------------------------------------------------------------------------------
# 2. Cross-check against OpenCV


@pytest.mark.parametrize("method", AXXB_METHODS)
def test_matches_opencv_noise_free(method):
    _, G, C, _ = make_case(7, 15)
    rot_deg, t_mm = errors(solve_axxb(G, C, method=method), cv_hand_eye(G, C, method))
    assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm


def daniilidis_scale(G: np.ndarray) -> float:
    """The 1/mm factor solve_axxb applies before Daniilidis: robot motions to an RMS of 0.1."""
    i, j = np.triu_indices(len(G), k=1)
    t = (np.linalg.inv(G[j]) @ G[i])[:, :3, 3]
    return 0.1 / np.sqrt(np.mean(np.sum(t**2, axis=1)))


def with_scaled_translations(T: np.ndarray, s: float) -> np.ndarray:
    T = T.copy()
    T[..., :3, 3] *= s
    return T


@pytest.mark.parametrize("method", AXXB_METHODS)
@pytest.mark.parametrize("seed", [8, 9, 10])
def test_matches_opencv_with_noise(method, seed):
    rng, G, C, X = make_case(seed, 20)
    C = corner_noise(rng, C, 0.05, 0.5)
    ours = solve_axxb(G, C, method=method)
    if method == "daniilidis":
        # Same inputs for OpenCV as our solver builds its system from: translations rescaled.
        s = daniilidis_scale(G)
        theirs = with_scaled_translations(
            cv_hand_eye(with_scaled_translations(G, s), with_scaled_translations(C, s), method), 1 / s
        )
    else:
        theirs = cv_hand_eye(G, C, method)
    rot_deg, t_mm = errors(ours, theirs)
    if method == "tsai":
        # OpenCV 5.1's Tsai drops pairs rotating by less than 17.25 deg, ours keeps all of them;
        # over 300 cells the 99th percentile of the difference was 0.093 deg / 0.61 mm.
        assert rot_deg < 0.15 and t_mm < 1.0, (rot_deg, t_mm)  # deg, mm
    else:
        # The same arithmetic as OpenCV's: equal up to rounding.
        assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm
    for est in (ours, theirs):
        rot_deg, t_mm = errors(est, X)
        assert rot_deg < NEAR_TRUTH[0] and t_mm < NEAR_TRUTH[1], (rot_deg, t_mm)


def test_daniilidis_does_not_depend_on_the_length_unit():
    rng, G, C, _ = make_case(27, 15)
    C = corner_noise(rng, C, 0.05, 0.5)
    in_mm = solve_axxb(G, C, method="daniilidis")
    in_m = solve_axxb(
        with_scaled_translations(G, 1e-3), with_scaled_translations(C, 1e-3), method="daniilidis"
    )
    np.testing.assert_allclose(in_m[:3, :3], in_mm[:3, :3], atol=1e-12)
    np.testing.assert_allclose(in_m[:3, 3] * 1e3, in_mm[:3, 3], atol=1e-9)  # mm


def test_daniilidis_scaling_beats_the_system_in_mm():
    # Why translations are rescaled: OpenCV's Daniilidis fed mm is the unscaled system.
    ours, unscaled = [], []
    for seed in range(100, 130):
        rng, G, C, X = make_case(seed, 20)
        C = corner_noise(rng, C, 0.05, 0.5)
        ours.append(rotation_error_deg(solve_axxb(G, C, method="daniilidis"), X))
        unscaled.append(rotation_error_deg(cv_hand_eye(G, C, "daniilidis"), X))
    # Measured medians over 300 cells: 0.065 deg against 0.143 deg.
    assert np.median(ours) < 0.7 * np.median(unscaled), (np.median(ours), np.median(unscaled))


def test_axzb_matches_opencv_shah_noise_free():
    _, G, C, _ = make_case(11, 15)
    ours, theirs = solve_axzb(G, C), cv_robot_world(G, C)
    for a, b in zip(ours, theirs):
        rot_deg, t_mm = errors(a, b)
        assert rot_deg < 1e-6 and t_mm < 1e-6, (rot_deg, t_mm)  # deg, mm


@pytest.mark.parametrize("seed", [12, 13])
def test_axzb_matches_opencv_shah_with_noise(seed):
    rng, G, C, X = make_case(seed, 20)
    C = corner_noise(rng, C, 0.05, 0.5)
    ours, theirs = solve_axzb(G, C), cv_robot_world(G, C)
    for a, b, true in zip(ours, theirs, (X, T_BASE_CORNER)):
        # Same Kronecker rotation step: equal to rounding. OpenCV writes the translation
        # equations in the lidar frame, where the corner's axis error multiplies the metres of
        # T_corner_base; ours in the base frame, where the vertex error enters directly. So the
        # translations differ by mm (300 cells, 99th percentile of the error: ours 2.5 / 3.2 mm
        # for X / Z, OpenCV's 6.4 / 6.1 mm).
        assert rotation_error_deg(a, b) < 1e-6  # deg
        for est, bound_mm in ((a, 5.0), (b, 10.0)):
            rot_deg, t_mm = errors(est, true)
            assert rot_deg < 0.3 and t_mm < bound_mm, (rot_deg, t_mm)  # deg, mm


def test_axzb_translation_beats_opencv_under_corner_noise():
    ours, theirs = [], []
    for seed in range(200, 230):
        rng, G, C, X = make_case(seed, 20)
        C = corner_noise(rng, C, 0.05, 0.5)
        ours.append(translation_error_mm(solve_axzb(G, C)[0], X))
        theirs.append(translation_error_mm(cv_robot_world(G, C)[0], X))
    # Measured medians over 300 cells: 0.95 mm against 2.29 mm.
    assert np.median(ours) < 0.7 * np.median(theirs), (np.median(ours), np.median(theirs))


# --------------------------------------------------------------------------------------------
# 3. Degenerate motion and bad input


def _solvers():
    return [(m, lambda G, C, m=m: solve_axxb(G, C, method=m)) for m in AXXB_METHODS] + [
        ("shah", lambda G, C: solve_axzb(G, C))
    ]


@pytest.mark.parametrize("name, solve", _solvers())
def test_single_rotation_axis_is_refused(name, solve):
    rng = np.random.default_rng(14)
    X = random_X(rng)
    G = flange_poses(rng, 12, single_axis=[0.3, -0.5, 0.8])
    with pytest.raises(HandEyeError, match="fewer than two non-parallel rotation axes among 66 motions"):
        solve(G, corners_seen(G, X))


@pytest.mark.parametrize("name, solve", _solvers())
def test_tiny_rotations_are_refused(name, solve):
    rng = np.random.default_rng(15)
    X = random_X(rng)
    G = flange_poses(rng, 10, max_deg=0.4)  # every pair rotates by < 0.8 deg
    with pytest.raises(HandEyeError, match="non-parallel rotation axes"):
        solve(G, corners_seen(G, X))


@pytest.mark.parametrize("name, solve", _solvers())
def test_fewer_than_three_poses_are_refused(name, solve):
    _, G, C, _ = make_case(16, 2)
    with pytest.raises(HandEyeError, match="only 2 poses"):
        solve(G, C)


@pytest.mark.parametrize("name, solve", _solvers())
def test_non_finite_input_names_argument_and_pose(name, solve):
    _, G, C, _ = make_case(17, 8)
    C[5, 1, 3] = np.nan
    with pytest.raises(HandEyeError, match=r"T_lidar_corner\[5\].*non-finite"):
        solve(G, C)
    _, G, C, _ = make_case(17, 8)
    G[2, 0, 0] = np.inf
    with pytest.raises(HandEyeError, match=r"T_base_tool\[2\].*non-finite"):
        solve(G, C)


@pytest.mark.parametrize("name, solve", _solvers())
def test_wrong_shape_names_argument(name, solve):
    _, G, C, _ = make_case(18, 8)
    with pytest.raises(HandEyeError, match=r"T_lidar_corner: expected shape \(N, 4, 4\), got \(8, 3, 4\)"):
        solve(G, C[:, :3, :])
    with pytest.raises(HandEyeError, match=r"T_base_tool: expected shape \(N, 4, 4\), got \(4, 4\)"):
        solve(G[0], C)
    with pytest.raises(HandEyeError, match="T_base_tool has 8 poses but T_lidar_corner has 7"):
        solve(G, C[:7])


@pytest.mark.parametrize("name, solve", _solvers())
def test_non_rigid_input_is_refused(name, solve):
    _, G, C, _ = make_case(19, 8)
    C[3, :3, :3] *= 1.001  # a scaled rotation block
    with pytest.raises(HandEyeError, match=r"T_lidar_corner\[3\]: not a proper rigid transform"):
        solve(G, C)


def test_unknown_method_names_the_allowed_ones():
    _, G, C, _ = make_case(20, 8)
    with pytest.raises(ValueError, match="'andreff'.*tsai, park, daniilidis"):
        solve_axxb(G, C, method="andreff")
    with pytest.raises(ValueError, match="'li'.*shah"):
        solve_axzb(G, C, method="li")


def test_check_motion_thresholds():
    # Two motions of 10 deg about axes 5 deg apart pass; 1 deg apart they count as parallel.
    def rotations(sep_deg):
        a = np.array([1.0, 0.0, 0.0])
        b = Rotation.from_rotvec([0.0, 0.0, np.radians(sep_deg)]).apply(a)
        return Rotation.from_rotvec(np.radians(10.0) * np.array([a, b])).as_matrix()

    check_motion(rotations(5.0))
    with pytest.raises(HandEyeError, match="among 2 motions"):
        check_motion(rotations(1.0))
    # An axis and its opposite are the same line: still degenerate.
    opposite = Rotation.from_rotvec(np.radians(10.0) * np.array([[0, 0, 1.0], [0, 0, -1.0]])).as_matrix()
    with pytest.raises(HandEyeError, match="non-parallel"):
        check_motion(opposite)
    # A motion below min_angle_deg has no usable axis.
    small = Rotation.from_rotvec(np.radians([[10.0, 0, 0], [0, 0.5, 0]])).as_matrix()
    with pytest.raises(HandEyeError, match="1 of 2 rotate by more than 1 deg"):
        check_motion(small)
    check_motion(small, min_angle_deg=0.1)
    with pytest.raises(HandEyeError, match=r"expected shape \(M, 3, 3\) or \(M, 4, 4\)"):
        check_motion(np.eye(3))


# --------------------------------------------------------------------------------------------
# 4. Proper rotations under heavy noise


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_results_are_proper_rotations_under_heavy_noise(seed):
    rng, G, C, _ = make_case(seed, 10)
    C = corner_noise(rng, C, 5.0, 50.0)
    results = [solve_axxb(G, C, method=m) for m in AXXB_METHODS] + list(solve_axzb(G, C))
    for T in results:
        R = T[:3, :3]
        assert np.all(np.isfinite(T))
        assert abs(np.linalg.det(R) - 1.0) < 1e-9
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------
# 5. Motion pairs and screw invariants


def test_motion_pairs_order_and_consistency():
    _, G, C, X = make_case(24, 7)
    A, B = motion_pairs(G, C)
    assert A.shape == B.shape == (21, 4, 4)
    # First pair is (i, j) = (0, 1), the last (5, 6).
    np.testing.assert_allclose(A[0], np.linalg.inv(G[1]) @ G[0], atol=1e-9)
    np.testing.assert_allclose(B[-1], C[6] @ np.linalg.inv(C[5]), atol=1e-9)
    np.testing.assert_allclose(A @ X, X @ B, atol=1e-8)  # mm (translations are ~1e3 mm)


def test_screw_invariants_of_a_known_screw():
    # Rotation of 70 deg about u with 42 mm along u plus a component perpendicular to u.
    u = np.array([1.0, 2.0, 2.0]) / 3.0
    perp = np.array([2.0, -1.0, 0.0])
    T = make_T(Rotation.from_rotvec(np.radians(70.0) * u).as_matrix(), 42.0 * u + 15.0 * perp)
    angle, pitch = screw_invariants(np.stack([T, np.eye(4)]))
    np.testing.assert_allclose(angle, [np.radians(70.0), 0.0], atol=1e-12)  # rad
    np.testing.assert_allclose(pitch, [42.0, 0.0], atol=1e-9)  # mm


def test_screw_invariants_agree_for_A_and_B():
    _, G, C, _ = make_case(25, 12)
    A, B = motion_pairs(G, C)
    angle_A, pitch_A = screw_invariants(A)
    angle_B, pitch_B = screw_invariants(B)
    assert angle_A.shape == (66,)
    np.testing.assert_allclose(angle_A, angle_B, atol=1e-9)  # rad
    np.testing.assert_allclose(pitch_A, pitch_B, atol=1e-6)  # mm


def test_screw_invariants_expose_a_mislabelled_corner():
    _, G, C, _ = make_case(26, 12)
    # Cyclic relabelling of the corner axes in scan 4: x -> y -> z -> x.
    relabel = make_T(
        Rotation.from_rotvec(np.radians(120.0) * np.ones(3) / np.sqrt(3)).as_matrix(), np.zeros(3)
    )
    C[4] = C[4] @ relabel
    A, B = motion_pairs(G, C)
    angle_A, pitch_A = screw_invariants(A)
    angle_B, pitch_B = screw_invariants(B)
    i, j = np.triu_indices(len(G), k=1)
    touched = (i == 4) | (j == 4)
    mismatch = np.maximum(np.degrees(np.abs(angle_A - angle_B)), np.abs(pitch_A - pitch_B))
    assert np.all(mismatch[~touched] < 1e-6)  # deg / mm: untouched pairs still agree
    assert np.all(mismatch[touched] > 1.0)  # deg / mm: every pair with scan 4 is off


# --------------------------------------------------------------------------------------------
# 6. Pose pairs that grow linearly with the poses


@pytest.mark.parametrize("n", [3, 17, ALL_PAIRS_MAX_POSES])
def test_pair_indices_are_all_pairs_for_small_campaigns(n):
    i, j = pair_indices(n)
    ti, tj = np.triu_indices(n, k=1)
    np.testing.assert_array_equal(i, ti)
    np.testing.assert_array_equal(j, tj)


@pytest.mark.parametrize("n", [ALL_PAIRS_MAX_POSES + 1, 1000, 10_000])
def test_pair_indices_grow_linearly(n):
    i, j = pair_indices(n)
    # At most one successor and PAIR_PARTNERS spread partners per pose: O(n), not n (n - 1) / 2.
    assert n <= i.size <= (PAIR_PARTNERS + 1) * n
    assert np.all(i < j) and np.all((0 <= i) & (j < n))
    assert np.unique(i * n + j).size == i.size  # no pair twice
    # Every pose is paired with its successor and with PAIR_PARTNERS others at least.
    assert np.all(np.bincount(np.r_[i, j], minlength=n) >= PAIR_PARTNERS)
    succ = set(zip(i.tolist(), j.tolist()))
    assert all((k, k + 1) in succ for k in range(n - 1))
    # Deterministic: the same pairs every call.
    i2, j2 = pair_indices(n)
    np.testing.assert_array_equal(i, i2)
    np.testing.assert_array_equal(j, j2)


def test_motion_pairs_follow_pair_indices_beyond_the_limit():
    _, G, C, X = make_case(27, 100)
    A, B = motion_pairs(G, C)
    i, j = pair_indices(100)
    assert A.shape == (i.size, 4, 4)
    k = 7
    np.testing.assert_allclose(A[k], np.linalg.inv(G[j[k]]) @ G[i[k]], atol=1e-9)
    np.testing.assert_allclose(B[k], C[j[k]] @ np.linalg.inv(C[i[k]]), atol=1e-9)
    np.testing.assert_allclose(A @ X, X @ B, atol=1e-8)  # mm
    assert motion_pairs(G, C, all_pairs=True)[0].shape == (100 * 99 // 2, 4, 4)


def test_spread_pairs_are_as_accurate_as_all_pairs():
    """300 poses, 0.05 deg / 0.5 mm corner noise, 5 cells x 3 methods: the mean error of the
    spread pairs was 1.05x that of all pairs in rotation and in translation (20 cells)."""
    err_all, err_spread = [], []
    for seed in range(5):
        rng, G, C, X = make_case(100 + seed, 300)
        Cn = corner_noise(rng, C, 0.05, 0.5)
        for method in AXXB_METHODS:
            err_all.append(errors(solve_axxb(G, Cn, method, all_pairs=True), X))
            err_spread.append(errors(solve_axxb(G, Cn, method), X))
    ratio = np.mean(err_spread, axis=0) / np.mean(err_all, axis=0)
    assert np.all(ratio < 1.25), ratio  # rotation, translation


@pytest.mark.parametrize("solver", ["tsai", "shah"])
def test_single_axis_motion_is_refused_with_spread_pairs(solver):
    rng = np.random.default_rng(28)
    X = random_X(rng)
    G = flange_poses(rng, 200, single_axis=[0.3, -0.5, 0.8])
    C = corners_seen(G, X)
    with pytest.raises(HandEyeError, match="non-parallel rotation axes"):
        solve_axzb(G, C) if solver == "shah" else solve_axxb(G, C, solver)
