"""Closed-form hand-eye solvers for the eye-in-hand LiDAR: AX = XB and AX = ZB.

Inputs are the flange poses ``T_base_tool`` (N, 4, 4) and the per-scan fixture poses
``T_lidar_corner`` (N, 4, 4) from the corner solution; the fixture stays put in the base frame,
so ``T_base_corner = T_base_tool[k] @ X @ T_lidar_corner[k]`` for every k, with the unknown
``X = T_tool_lidar``. For every pose pair i < j that gives

    A_ij = inv(T_base_tool[j]) @ T_base_tool[i],   B_ij = T_lidar_corner[j] @ inv(T_lidar_corner[i]),
    A_ij @ X = X @ B_ij.

``solve_axxb`` solves that with Tsai-Lenz (1989), Park-Martin (1994) or Daniilidis (1998);
``solve_axzb`` solves the robot-world form ``T_base_tool[k] @ X = Z @ inv(T_lidar_corner[k])``
from the absolute poses (Shah 2013, Kronecker product) and returns ``Z = T_base_corner`` too.
All pairs are used, unweighted, as in OpenCV's ``calibrateHandEye``; the pairs are not
independent, so none of these is a maximum-likelihood estimate: they initialise the refinement.

Lengths in mm, angles in rad; quaternions are (w, x, y, z).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import HandEyeError
from .geometry import inv_T, make_T, orthonormalize, rotvecs

__all__ = [
    "AXXB_METHODS",
    "AXZB_METHODS",
    "check_motion",
    "motion_pairs",
    "pair_indices",
    "screw_invariants",
    "solve_axxb",
    "solve_axzb",
]

AXXB_METHODS = ("tsai", "park", "daniilidis")
AXZB_METHODS = ("shah",)

# Largest deviation of a rotation block from orthonormality accepted as input. The corner
# solution and the robot's quaternions are orthonormal to ~1e-12; anything near 1e-6 is a bug
# upstream (a scaled or sheared matrix), not noise.
_RIGID_TOL = 1e-6

# Tsai-Lenz parametrises X by its Gibbs vector tan(angle/2) * axis, which is singular at
# 180 deg; beyond this angle it is solved about a first estimate (see _solve_rotation_tsai).
_TSAI_RECENTRE_RAD = np.pi / 2


# Up to this many poses every pair i < j is used (2,016 pairs at 64). Beyond, each pose is paired
# with its successor and PAIR_PARTNERS partners spread evenly over the campaign: all pairs of
# 1,000 poses are 499,500 motions (0.8 s and 0.5 GB of 4 x 4 blocks, 10,000 poses 50 GB), while
# the spread pairs keep the wide motions AX = XB needs and lose nothing measurable in accuracy
# (benchmarks/bench_solve_scale.py compares both).
ALL_PAIRS_MAX_POSES = 64
PAIR_PARTNERS = 15

# Daniilidis: RMS length (dimensionless) the robot motions' translations are scaled to before
# the dual quaternion system is built; 0.03 to 0.3 did about equally well (_daniilidis_length_scale).
_DANIILIDIS_RMS_LENGTH = 0.1


# --------------------------------------------------------------------------------------------
# Input checks


def _as_pose_stack(T, name: str) -> np.ndarray:
    """(N, 4, 4) float array of rigid transforms, or HandEyeError naming ``name`` and the reason."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise HandEyeError(f"{name}: not a numeric array ({exc})") from exc
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise HandEyeError(f"{name}: expected shape (N, 4, 4), got {T.shape}")
    bad = ~np.all(np.isfinite(T), axis=(1, 2))
    if np.any(bad):
        raise HandEyeError(f"{name}[{int(np.flatnonzero(bad)[0])}]: holds non-finite values")
    R = T[:, :3, :3]
    ortho_err = np.max(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)), axis=(1, 2))
    det = np.linalg.det(R)
    row_err = np.max(np.abs(T[:, 3, :] - [0.0, 0.0, 0.0, 1.0]), axis=1)
    bad = (ortho_err > _RIGID_TOL) | (det < 0) | (row_err > _RIGID_TOL)
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise HandEyeError(
            f"{name}[{k}]: not a proper rigid transform (|R^T R - I| = {ortho_err[k]:.2e}, "
            f"det R = {det[k]:.6f}, last row {T[k, 3].tolist()})"
        )
    return T


def _validated(T_base_tool, T_lidar_corner, min_poses: int) -> tuple[np.ndarray, np.ndarray]:
    G = _as_pose_stack(T_base_tool, "T_base_tool")
    C = _as_pose_stack(T_lidar_corner, "T_lidar_corner")
    if G.shape[0] != C.shape[0]:
        raise HandEyeError(
            f"T_base_tool has {G.shape[0]} poses but T_lidar_corner has {C.shape[0]}: "
            "they must pair up scan by scan"
        )
    if G.shape[0] < min_poses:
        raise HandEyeError(
            f"only {G.shape[0]} poses: hand-eye calibration needs at least {min_poses} "
            "(two motions with non-parallel rotation axes)"
        )
    return G, C


def _check_method(method: str, allowed: tuple[str, ...]) -> str:
    if method not in allowed:
        raise HandEyeError(f"unknown method {method!r}: allowed are {', '.join(allowed)}")
    return method


# --------------------------------------------------------------------------------------------
# Motions and their invariants


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The pose pairs (i, j), i < j, each (M,) int, that the solvers and the motion check use.

    n <= ALL_PAIRS_MAX_POSES: every pair, in the row-major order of ``np.triu_indices``.
    Otherwise each pose k with (k + 1) mod n and with (k + round(m n / (PAIR_PARTNERS + 1))) mod n
    for m = 1..PAIR_PARTNERS, duplicates removed, sorted by (i, j): M <= (PAIR_PARTNERS + 1) n,
    deterministic, every pose in several pairs, and partners from all over the campaign (wide
    relative rotations whatever order the poses were taken in).
    """
    if n <= ALL_PAIRS_MAX_POSES:
        return np.triu_indices(n, k=1)
    offsets = np.unique(np.r_[1, np.rint(np.arange(1, PAIR_PARTNERS + 1) * n / (PAIR_PARTNERS + 1))].astype(np.int64))
    k = np.repeat(np.arange(n, dtype=np.int64), offsets.size)
    other = (k + np.tile(offsets, n)) % n
    lo, hi = np.minimum(k, other), np.maximum(k, other)
    code = np.unique(lo * n + hi)
    return code // n, code % n


def motion_pairs(T_base_tool, T_lidar_corner, *, all_pairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Relative motions over the pose pairs of ``pair_indices`` (every pair i < j if all_pairs).

    T_base_tool:    (N, 4, 4) flange poses in the base frame, mm.
    T_lidar_corner: (N, 4, 4) fixture poses in the lidar frame, mm.
    Returns (A, B), each (M, 4, 4), pair m = (i, j) in the order of ``pair_indices`` (or
    ``np.triu_indices``):
    A[m] = inv(T_base_tool[j]) @ T_base_tool[i] (tool motion, in the tool frame, mm) and
    B[m] = T_lidar_corner[j] @ inv(T_lidar_corner[i]) (the same motion seen by the lidar, mm),
    so that A[m] @ T_tool_lidar = T_tool_lidar @ B[m].
    """
    G, C = _validated(T_base_tool, T_lidar_corner, min_poses=2)
    i, j = np.triu_indices(G.shape[0], k=1) if all_pairs else pair_indices(G.shape[0])
    A = inv_T(G)[j] @ G[i]
    B = C[j] @ inv_T(C)[i]
    return A, B


def screw_invariants(T) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle and pitch of each rigid motion in a stack.

    T: (..., 4, 4) rigid motions, mm.
    Returns (angle_rad (...), pitch_mm (...)): the rotation angle in [0, pi] and the
    translation component along the rotation axis, t . axis. For A X = X B both are the same
    for A and B (X conjugates the screw, it does not change it), so a mismatch exposes a wrong
    pairing or a mislabelled corner. The axis, and so the pitch's sign, is undefined for a
    rotation of exactly 0 (pitch is then reported as 0) and ambiguous at exactly pi.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise HandEyeError(f"screw_invariants: expected shape (..., 4, 4), got {T.shape}")
    lead = T.shape[:-2]
    flat = T.reshape(-1, 4, 4)
    if not np.all(np.isfinite(flat)):
        raise HandEyeError("screw_invariants: input holds non-finite values")
    rotvec = _rotvecs(flat[:, :3, :3])
    angle = np.linalg.norm(rotvec, axis=1)
    axis = np.divide(rotvec, angle[:, None], out=np.zeros_like(rotvec), where=angle[:, None] > 0)
    pitch = np.einsum("mi,mi->m", flat[:, :3, 3], axis)
    return angle.reshape(lead), pitch.reshape(lead)


def check_motion(
    R_motions, *, min_angle_deg: float = 1.0, max_parallel_deg: float = 2.0, what: str = "motions"
) -> None:
    """Raise HandEyeError unless the motions rotate about at least two non-parallel axes.

    R_motions: (M, 3, 3) rotations or (M, 4, 4) transforms of relative motions (A_ij or B_ij).
    Motions that rotate by less than ``min_angle_deg`` carry no axis and are ignored. The rest
    count as parallel when every axis lies within ``max_parallel_deg`` of their common principal
    direction (axes are lines: a and -a are the same axis). Rotation about a single axis leaves
    X's rotation about that axis and its translation along it unobservable.
    """
    R = np.asarray(R_motions, dtype=float)
    if R.ndim != 3 or R.shape[1:] not in ((3, 3), (4, 4)):
        raise HandEyeError(f"check_motion: expected shape (M, 3, 3) or (M, 4, 4), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise HandEyeError(f"check_motion: {what} hold non-finite values")
    M = R.shape[0]
    rotvec = _rotvecs(R[:, :3, :3]) if M else np.zeros((0, 3))
    angle = np.linalg.norm(rotvec, axis=1)
    moving = angle > np.radians(min_angle_deg)
    n_moving = int(np.count_nonzero(moving))
    spread_deg = 0.0
    if n_moving >= 2:
        axes = rotvec[moving] / angle[moving, None]
        # Principal line of the axes: sign-free, so a and -a agree.
        _, vecs = np.linalg.eigh(axes.T @ axes)
        principal = vecs[:, -1]
        cos = np.clip(np.abs(axes @ principal), 0.0, 1.0)
        spread_deg = float(np.degrees(np.arccos(cos.min())))
    if n_moving < 2 or spread_deg <= max_parallel_deg:
        raise HandEyeError(
            f"fewer than two non-parallel rotation axes among {M} motions: add poses that "
            f"rotate about another axis ({what}: {n_moving} of {M} rotate by more than "
            f"{min_angle_deg:g} deg; their axes lie within {spread_deg:.3g} deg of one line, "
            f"at least {max_parallel_deg:g} deg needed)"
        )


# --------------------------------------------------------------------------------------------
# Solvers


def solve_axxb(T_base_tool, T_lidar_corner, method: str = "daniilidis", *, all_pairs: bool = False) -> np.ndarray:
    """T_tool_lidar (4, 4, mm) from A X = X B over the pose pairs of ``pair_indices``.

    T_base_tool:    (N, 4, 4) flange poses in the base frame, mm, N >= 3.
    T_lidar_corner: (N, 4, 4) fixture poses in the lidar frame, mm (fixture fixed in base).
    method: "tsai" (Tsai-Lenz: modified Rodrigues vectors, two linear least squares),
            "park" (Park-Martin: log map, R = (M^T M)^(-1/2) M^T, then least squares translation),
            "daniilidis" (dual quaternions: SVD of the 6M x 8 system, unit-norm quadratic;
            translations scaled to an RMS of 0.1 first, so the result does not depend on the
            length unit and the rotation rows are not swamped by the translation rows).
    all_pairs: use every pose pair even beyond ALL_PAIRS_MAX_POSES (quadratic; for comparison).
    Raises HandEyeError for bad input, degenerate motion or a non-finite result.
    """
    _check_method(method, AXXB_METHODS)
    G, C = _validated(T_base_tool, T_lidar_corner, min_poses=3)
    A, B = motion_pairs(G, C, all_pairs=all_pairs)
    check_motion(A, what="robot motions (T_base_tool)")
    check_motion(B, what="lidar motions (T_lidar_corner)")
    if method == "daniilidis":
        R, t = _solve_daniilidis(A, B)
    else:
        R = _solve_rotation_tsai(A, B) if method == "tsai" else _solve_rotation_park(A, B)
        R = _proper_rotation(R, method)
        t = _solve_translation_axxb(A, B, R)
    return _finish(R, t, method)


def solve_axzb(T_base_tool, T_lidar_corner, method: str = "shah", *, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(T_tool_lidar, T_base_corner), each (4, 4, mm), from T_base_tool[k] @ X = Z @ inv(T_lidar_corner[k]).

    T_base_tool:    (N, 4, 4) flange poses in the base frame, mm, N >= 3.
    T_lidar_corner: (N, 4, 4) fixture poses in the lidar frame, mm.
    method: "shah" (Kronecker product: null vector of the 9N x 18 rotation system, scaled by
            the cube root of its determinant and projected onto SO(3), then one linear least
            squares for both translations).
    check: test the motion for degeneracy (skip only when these poses were just checked).
    Raises HandEyeError for bad input, degenerate motion or a non-finite result.
    """
    _check_method(method, AXZB_METHODS)
    G, C = _validated(T_base_tool, T_lidar_corner, min_poses=3)
    if check:
        A, B = motion_pairs(G, C)
        check_motion(A, what="robot motions (T_base_tool)")
        check_motion(B, what="lidar motions (T_lidar_corner)")
    # Rotation part of T_base_tool[k] R_X = R_Z inv(R_lidar_corner[k]).
    R_X, R_Z = _solve_rotations_shah(G[:, :3, :3], np.swapaxes(C[:, :3, :3], 1, 2))
    t_X, t_Z = _solve_translations_axzb(G, C, R_X)
    return _finish(R_X, t_X, method), _finish(R_Z, t_Z, method)


# --------------------------------------------------------------------------------------------
# Tsai-Lenz and Park-Martin rotations; their shared translation step


def _solve_rotation_tsai(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """R_X (3, 3) from pair motions A, B (M, 4, 4) by Tsai-Lenz.

    With P = 2 sin(angle/2) axis, P_A = R_X P_B, and for two equal-length vectors related by a
    rotation P_A - P_B = g x (P_A + P_B) with g = tan(angle_X/2) axis_X (Gibbs vector), so
    skew(P_A + P_B) g = P_B - P_A is linear in g. g blows up as angle_X -> 180 deg (a LiDAR
    mounted upside down is a common case), so when the homogeneous form of the same equation,
    which has no singularity, puts X beyond 90 deg, Tsai's solve is done for R' = R_X R0^T
    about that estimate R0 (B' = R0 B R0^T, whose angle is then near 0).
    """
    P_A = _modified_rodrigues(A[:, :3, :3])
    P_B = _modified_rodrigues(B[:, :3, :3])
    R0 = _rotation_homogeneous(P_A, P_B)
    if _angle(R0) <= _TSAI_RECENTRE_RAD:
        return _tsai_rotation_from_vectors(P_A, P_B)
    return _tsai_rotation_from_vectors(P_A, P_B @ R0.T) @ R0


def _rotation_homogeneous(P_A: np.ndarray, P_B: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) with P_A ~ R P_B, from the null vector q of [P_A - P_B, skew(P_A + P_B)].

    That is Tsai's equation multiplied by cos(angle_X/2): q = (cos, sin * axis) of X, valid at
    any angle. P_A, P_B: (M, 3) modified Rodrigues vectors.
    """
    S = np.concatenate([(P_A - P_B)[:, :, None], _skew_stack(P_A + P_B)], axis=2).reshape(-1, 4)
    q = np.linalg.svd(S, full_matrices=False)[2][-1]
    return _quat_to_matrix(q[None])[0]


def _tsai_rotation_from_vectors(P_A: np.ndarray, P_B: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) with P_A ~ R P_B for stacks (M, 3) of modified Rodrigues vectors."""
    S = _skew_stack(P_A + P_B).reshape(-1, 3)
    d = (P_B - P_A).reshape(-1)
    g = np.linalg.lstsq(S, d, rcond=None)[0]
    q = np.concatenate([[1.0], g]) / np.sqrt(1.0 + g @ g)
    return _quat_to_matrix(q[None])[0]


def _solve_rotation_park(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """R_X (3, 3) from pair motions by Park-Martin: alpha = log R_A = R_X log R_B = R_X beta.

    R = (M^T M)^(-1/2) M^T with M = sum beta alpha^T. With M = U S V^T that is V U^T, the
    orthogonal Procrustes solution; computed through the SVD because the eigen form divides by
    the square roots of M^T M's eigenvalues, which are ~0 for nearly single-axis motion.
    """
    alpha = _rotvecs(A[:, :3, :3])
    beta = _rotvecs(B[:, :3, :3])
    M = beta.T @ alpha
    U, _, Vt = np.linalg.svd(M)
    return Vt.T @ U.T


def _solve_translation_axxb(A: np.ndarray, B: np.ndarray, R_X: np.ndarray) -> np.ndarray:
    """t_X (3,) mm from (R_A - I) t_X = R_X t_B - t_A, stacked over the M pairs."""
    lhs = (A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (B[:, :3, 3] @ R_X.T - A[:, :3, 3]).reshape(-1)
    return np.linalg.lstsq(lhs, rhs, rcond=None)[0]


# --------------------------------------------------------------------------------------------
# Daniilidis


def _solve_daniilidis(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_X (3, 3), t_X (3,) mm) from pair motions A, B (M, 4, 4) by dual quaternions.

    Per motion, with a, b the vector parts of the real quaternions and a', b' of the dual ones,
    [[a - b, [a + b]x, 0, 0], [a' - b', [a' + b']x, a - b, [a + b]x]] (q; q') = 0 (6 x 8).
    The scalar parts cancel only if A's and B's quaternions carry the same sign, so each is
    taken with real part >= 0 (the real parts are cos(angle/2), equal for A and B).
    The solution lies in the span of the two last right singular vectors; the two unit dual
    quaternion constraints q.q = 1 and q.q' = 0 fix the combination. Translations are first
    scaled to a unit-free size (_daniilidis_length_scale), which balances the two row blocks.
    """
    scale = _daniilidis_length_scale(A)
    qa, qa_d = _dual_quaternions(_scale_translations(A, scale))
    qb, qb_d = _dual_quaternions(_scale_translations(B, scale))
    a, b, ad, bd = qa[:, 1:], qb[:, 1:], qa_d[:, 1:], qb_d[:, 1:]
    M = A.shape[0]
    S = np.zeros((M, 6, 8))
    S[:, :3, 0] = a - b
    S[:, :3, 1:4] = _skew_stack(a + b)
    S[:, 3:, 0] = ad - bd
    S[:, 3:, 1:4] = _skew_stack(ad + bd)
    S[:, 3:, 4] = a - b
    S[:, 3:, 5:8] = _skew_stack(a + b)
    _, _, Vt = np.linalg.svd(S.reshape(-1, 8), full_matrices=False)
    v1, v2 = Vt[-2], Vt[-1]
    lam1, lam2 = _daniilidis_combination(v1, v2)
    dq = lam1 * v1 + lam2 * v2
    q, q_d = dq[:4], dq[4:]
    q_norm = np.linalg.norm(q)
    if not np.isfinite(q_norm) or q_norm < 1e-12:
        raise HandEyeError("daniilidis: the null space holds no unit dual quaternion")
    R = _quat_to_matrix((q / q_norm)[None])[0]
    t = 2.0 * _quat_mul(q_d[None], _quat_conj(q[None]))[0, 1:] / q_norm**2
    return R, t / scale


def _daniilidis_length_scale(A: np.ndarray) -> float:
    """Factor (1/mm) applied to every translation before the dual quaternion system is built.

    The dual rows of the system grow with the translations while the real rows are ~sin(angle/2),
    so in mm the SVD all but ignores the rotation rows and the rotation error comes out 2-7 times
    Park-Martin's (simulation, noise on the corner pose of 0.02-0.2 deg and 0.5-2 mm). Scaling the
    robot's motions to an RMS translation of _DANIILIDIS_RMS_LENGTH brought it within ~10 % of
    Park-Martin's and makes the result independent of the length unit.
    """
    rms = float(np.sqrt(np.mean(np.sum(A[:, :3, 3] ** 2, axis=1))))
    return _DANIILIDIS_RMS_LENGTH / rms if rms > 0.0 else 1.0


def _scale_translations(T: np.ndarray, scale: float) -> np.ndarray:
    T = T.copy()
    T[:, :3, 3] *= scale
    return T


def _daniilidis_combination(v1: np.ndarray, v2: np.ndarray) -> tuple[float, float]:
    """(lam1, lam2) with q = lam1 u1 + lam2 u2 of unit norm and q . q' = 0.

    v1, v2: (8,) null vectors (u, v) = (real, dual). q . q' = 0 is the quadratic form
    K = [[u1.v1, (u1.v2 + u2.v1)/2], [., u2.v2]] in (lam1, lam2). Its zero directions are found
    from K's eigen decomposition rather than by dividing by u1.v1, which vanishes for some
    motion sets; of the two, the one giving the larger |q| for a unit (lam1, lam2) is kept (the
    other is the spurious root), then scaled to |q| = 1. Under noise K may be definite (no
    exact root); the direction of its smaller-magnitude eigenvalue is then the least violation.
    """
    u1, d1, u2, d2 = v1[:4], v1[4:], v2[:4], v2[4:]
    off = 0.5 * (u1 @ d2 + u2 @ d1)
    K = np.array([[u1 @ d1, off], [off, u2 @ d2]])
    evals, evecs = np.linalg.eigh(K)
    c = np.sqrt(np.abs(evals[::-1]))  # e0 c0^2 + e1 c1^2 = 0 when e0 <= 0 <= e1
    if evals[0] * evals[1] <= 0.0 and np.any(c > 0):
        dirs = [evecs @ np.array([c[0], c[1]]), evecs @ np.array([c[0], -c[1]])]
    else:
        dirs = [evecs[:, int(np.argmin(np.abs(evals)))]]
    U = np.column_stack([u1, u2])
    best = max(dirs, key=lambda d: np.linalg.norm(U @ (d / np.linalg.norm(d))))
    best = best / np.linalg.norm(U @ best)
    return float(best[0]), float(best[1])


# --------------------------------------------------------------------------------------------
# Shah (AX = ZB)


def _solve_rotations_shah(R_A: np.ndarray, R_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_X, R_Z) from R_A[k] R_X = R_Z R_B[k], stacks (N, 3, 3), by Shah's Kronecker method.

    Row-major vec: vec(R_A R_X) = (R_A kron I) vec(R_X), vec(R_Z R_B) = (I kron R_B^T) vec(R_Z),
    so (vec R_X; vec R_Z) spans the null space of the stacked 9N x 18 system, up to one scale
    fixed by det = +1.
    """
    I3 = np.eye(3)
    N = R_A.shape[0]
    left = np.einsum("kij,ab->kiajb", R_A, I3).reshape(N, 9, 9)
    right = np.einsum("ij,kba->kiajb", I3, R_B).reshape(N, 9, 9)
    K = np.concatenate([left, -right], axis=2).reshape(-1, 18)
    v = np.linalg.svd(K, full_matrices=False)[2][-1]
    V_X, V_Z = v[:9].reshape(3, 3), v[9:].reshape(3, 3)
    det = np.linalg.det(V_X)
    if not np.isfinite(det) or abs(det) < 1e-12:
        raise HandEyeError("shah: the rotation null vector is singular (degenerate motion)")
    scale = np.cbrt(np.sign(det) / abs(det))
    return _proper_rotation(scale * V_X, "shah"), _proper_rotation(scale * V_Z, "shah")


def _solve_translations_axzb(G: np.ndarray, C: np.ndarray, R_X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_X, t_Z) mm from T_base_tool[k] X T_lidar_corner[k] = Z, G = T_base_tool, C = T_lidar_corner.

    Translation part: R_G t_X - t_Z = -t_G - R_G R_X t_C. Written this way the corner's vertex
    position t_C enters directly. The equivalent form through inv(T_lidar_corner) multiplies the
    corner's axis error by the lidar-to-vertex distance (metres): in simulation with noise on the
    corner pose (0.05 deg, 0.5 mm, vertex ~2 m away) both translations came out ~1.7 times worse,
    and OpenCV's SHAH (equations in the lidar frame) ~2.3 times worse.
    """
    N = G.shape[0]
    R_G = G[:, :3, :3]
    lhs = np.concatenate([R_G, np.broadcast_to(-np.eye(3), (N, 3, 3))], axis=2).reshape(-1, 6)
    rhs = (-G[:, :3, 3] - np.einsum("kij,kj->ki", R_G @ R_X, C[:, :3, 3])).reshape(-1)
    sol = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return sol[:3], sol[3:]


# --------------------------------------------------------------------------------------------
# Small helpers


def _finish(R: np.ndarray, t: np.ndarray, method: str) -> np.ndarray:
    """Proper rigid (4, 4) transform from a solver's rotation and translation (mm)."""
    if not np.all(np.isfinite(t)):
        raise HandEyeError(f"{method}: translation is not finite ({np.asarray(t).tolist()})")
    return make_T(_proper_rotation(R, method), t)


def _proper_rotation(R: np.ndarray, method: str) -> np.ndarray:
    """Nearest proper rotation to R (3, 3); HandEyeError if R is non-finite."""
    if not np.all(np.isfinite(R)):
        raise HandEyeError(f"{method}: rotation is not finite")
    R = orthonormalize(R)
    det = np.linalg.det(R)
    if not (np.all(np.isfinite(R)) and abs(det - 1.0) < 1e-9):
        raise HandEyeError(f"{method}: rotation could not be made proper (det {det})")
    return R


def _angle(R: np.ndarray) -> float:
    return float(np.linalg.norm(_rotvecs(np.asarray(R)[None])[0]))


def _rotvecs(R: np.ndarray) -> np.ndarray:
    """(M, 3) rotation vectors (axis * angle, angle in [0, pi]) of (M, 3, 3) rotations."""
    return rotvecs(R)


def _quats_wxyz(R: np.ndarray) -> np.ndarray:
    """(M, 4) unit quaternions (w, x, y, z) with w >= 0 of (M, 3, 3) rotations."""
    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    return np.where(q[:, :1] < 0, -q, q)


def _quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotations of (M, 4) quaternions (w, x, y, z), normalised first."""
    return Rotation.from_quat(np.concatenate([q_wxyz[:, 1:], q_wxyz[:, :1]], axis=1)).as_matrix()


def _modified_rodrigues(R: np.ndarray) -> np.ndarray:
    """(M, 3) Tsai's P = 2 sin(angle/2) axis of (M, 3, 3) rotations."""
    return 2.0 * _quats_wxyz(R)[:, 1:]


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(M, 4) Hamilton products p q of (M, 4) quaternions (w, x, y, z)."""
    pw, pv = p[:, :1], p[:, 1:]
    qw, qv = q[:, :1], q[:, 1:]
    w = pw * qw - np.sum(pv * qv, axis=1, keepdims=True)
    v = pw * qv + qw * pv + np.cross(pv, qv)
    return np.concatenate([w, v], axis=1)


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _dual_quaternions(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(real (M, 4), dual (M, 4)) unit dual quaternions (w, x, y, z) of (M, 4, 4) motions, mm.

    real = rotation with w >= 0, dual = 0.5 (0, t) real.
    """
    q = _quats_wxyz(T[:, :3, :3])
    t = np.concatenate([np.zeros((T.shape[0], 1)), T[:, :3, 3]], axis=1)
    return q, 0.5 * _quat_mul(t, q)


def _skew_stack(v: np.ndarray) -> np.ndarray:
    """(M, 3, 3) cross-product matrices of (M, 3) vectors."""
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S
