"""Rigid transforms and pose conversions.

Conventions (docs/DESIGN.md, "Conventions"): ``T_a_b`` is a (4, 4) float64 homogeneous matrix that maps
coordinates in frame b into frame a, ``p_a = T_a_b @ p_b``. Lengths in millimetres, angles in
radians; degrees only in names ending ``_deg``. Quaternions name their order: ``quat_wxyz``.
scipy's Rotation uses (x, y, z, w) order, so every conversion here is explicit.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T",
    "inv_T",
    "is_rigid",
    "rigid_mask",
    "orthonormalize",
    "skew",
    "exp_so3",
    "log_so3",
    "T_from_xyz_quat",
    "T_to_xyz_quat",
    "T_from_ur_pose",
    "T_to_ur_pose",
    "T_from_abb",
    "T_to_abb",
    "rotation_angle_deg",
    "rotation_angles_deg",
    "consensus_pose",
    "rotation_error_deg",
    "euler_sum_error_deg",
    "translation_error_mm",
]


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a (4, 4) transform from a (3, 3) rotation and a (3,) translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (..., 4, 4) of them), without a general inverse."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True if T is a (4, 4) proper rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        return False
    return bool(rigid_mask(T, tol))


def rigid_mask(T: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(...,) bool: which transforms of a (..., 4, 4) stack are proper rigid transforms: finite,
    R^T R = I and the last row 0 0 0 1 within np.isclose(atol=tol) (rtol 1e-5), det R within tol
    of +1. Written out row by row (no batched 3 x 3 products): a scan on the move checks a pose
    per beam."""
    T = np.asarray(T, dtype=float)
    finite = np.isfinite(T.reshape(*T.shape[:-2], 16)).all(axis=-1)
    r0, r1, r2 = T[..., 0, :3], T[..., 1, :3], T[..., 2, :3]  # rows of R
    eye = np.eye(3)
    with np.errstate(invalid="ignore", over="ignore"):
        gram = r0[..., :, None] * r0[..., None, :] + r1[..., :, None] * r1[..., None, :]
        gram += r2[..., :, None] * r2[..., None, :]  # R^T R
        err = np.abs(gram - eye) <= tol + 1e-5 * eye
        orthonormal = err.reshape(*err.shape[:-2], 9).all(axis=-1)
        det = (r0[..., 0] * (r1[..., 1] * r2[..., 2] - r1[..., 2] * r2[..., 1])
               + r0[..., 1] * (r1[..., 2] * r2[..., 0] - r1[..., 0] * r2[..., 2])
               + r0[..., 2] * (r1[..., 0] * r2[..., 1] - r1[..., 1] * r2[..., 0]))
        det_one = np.abs(det - 1.0) < tol
        last = np.array([0.0, 0.0, 0.0, 1.0])
        last_row = np.all(np.abs(T[..., 3, :] - last) <= tol + 1e-5 * last, axis=-1)
    return finite & orthonormal & det_one & last_row


def orthonormalize(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotation (Frobenius norm) to a (3, 3) matrix, by SVD with det forced to +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of a (3,) vector: skew(a) @ b == cross(a, b)."""
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (3,) rotation vector (axis * angle, rad), by Rodrigues' formula.

    Written out rather than through scipy's Rotation (~30 us a call), because the joint
    estimator retracts with it every iteration."""
    w = np.asarray(w, dtype=float).reshape(3)
    theta2 = float(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta2 < 1e-16:
        return np.eye(3) + K + 0.5 * K @ K
    theta = np.sqrt(theta2)
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta2) * K @ K


def _quat_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation: scipy's Rotation.from_matrix
    written out for an orthonormal R (to 1e-12; the largest of the trace and the diagonal picks
    the column, then normalise), equal to it within 1e-15 and ~20x faster than the call, which
    costs up to 0.5 ms on a busy host (the sweep recorder and the UR fake convert hundreds of
    poses a second); any other R goes through scipy, which takes the nearest rotation first."""
    R = np.asarray(R, dtype=float)
    if np.abs(R.T @ R - _I3).max() > 1e-12:
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return (-w, -x, -y, -z) if w < 0 else (w, x, y, z)
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    k = max(range(4), key=(m00, m11, m22, tr).__getitem__)
    if k == 3:
        w, x, y, z = 1.0 + tr, m21 - m12, m02 - m20, m10 - m01
    elif k == 0:
        w, x, y, z = m21 - m12, 1.0 - tr + 2.0 * m00, m01 + m10, m02 + m20
    elif k == 1:
        w, x, y, z = m02 - m20, m01 + m10, 1.0 - tr + 2.0 * m11, m12 + m21
    else:
        w, x, y, z = m10 - m01, m02 + m20, m12 + m21, 1.0 - tr + 2.0 * m22
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    return w / n, x / n, y / n, z / n


_I3 = np.eye(3)


def log_so3(R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis * angle, rad, angle in [0, pi]) of a (3, 3) rotation: scipy's
    as_rotvec formula on :func:`_quat_wxyz`'s quaternion."""
    w, x, y, z = _quat_wxyz(R)
    s = math.sqrt(x * x + y * y + z * z)
    angle = 2.0 * math.atan2(s, w)
    if angle <= 1e-3:  # as scipy: the series of angle / sin(angle / 2)
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return np.array([scale * x, scale * y, scale * z])


def T_from_xyz_quat(xyz_mm, quat_wxyz) -> np.ndarray:
    """Transform from a position (3,) in mm and a unit quaternion in (w, x, y, z) order.

    The quaternion is normalised; a zero or non-finite one raises ValueError.
    """
    q = np.asarray(quat_wxyz, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {list(q)} is not a rotation (norm {n})")
    w, x, y, z = q / n
    return make_T(Rotation.from_quat([x, y, z, w]).as_matrix(), xyz_mm)


def T_to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz_mm (3,), quat_wxyz (4,)) of a transform; the quaternion has w >= 0 (:func:`_quat_wxyz`)."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3].copy(), np.array(_quat_wxyz(T[:3, :3]))


def T_from_ur_pose(pose) -> np.ndarray:
    """Transform (mm) from a UR pose ``[x, y, z, rx, ry, rz]``: metres and a rotation vector (rad)."""
    p = np.asarray(pose, dtype=float).reshape(6)
    return make_T(exp_so3(p[3:]), p[:3] * 1000.0)


def T_to_ur_pose(T: np.ndarray) -> list[float]:
    """UR pose ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in rad) of a transform in mm."""
    T = np.asarray(T, dtype=float)
    return [*(T[:3, 3] / 1000.0).tolist(), *log_so3(T[:3, :3]).tolist()]


def T_from_abb(trans_mm, rot_q1234) -> np.ndarray:
    """Transform from an ABB robtarget's ``trans`` (mm) and ``rot`` [q1, q2, q3, q4] (q1 is the scalar)."""
    return T_from_xyz_quat(trans_mm, rot_q1234)


def T_to_abb(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(trans [x, y, z] mm, rot [q1, q2, q3, q4] with q1 the scalar part >= 0) of a transform."""
    xyz, q = T_to_xyz_quat(T)
    return xyz.tolist(), q.tolist()


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle (deg, in [0, 180]) of a (3, 3) rotation matrix."""
    return float(rotation_angles_deg(np.asarray(R)[None, :3, :3])[0])


def rotation_angles_deg(R: np.ndarray) -> np.ndarray:
    """(M,) rotation angle (deg, in [0, 180]) of each of a (M, 3, 3) stack of rotations."""
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def consensus_pose(T: np.ndarray) -> np.ndarray:
    """A robust mean (4, 4) of a (M, 4, 4) stack of poses (mm): the median translation, and the
    chordal mean rotation of the poses nearest it (at least 3, else the nearer half)."""
    t = np.median(T[:, :3, 3], axis=0)
    near = np.argsort(np.linalg.norm(T[:, :3, 3] - t, axis=1))[: max(3, len(T) // 2)]
    U, _, Vt = np.linalg.svd(T[near, :3, :3].sum(axis=0))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Geodesic angle (deg) between two rotations (3, 3) or transforms (4, 4)."""
    R_est = np.asarray(R_est)[:3, :3]
    R_true = np.asarray(R_true)[:3, :3]
    return float(np.degrees(np.linalg.norm(log_so3(R_est @ R_true.T))))


def euler_sum_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """The paper's E_R (deg): sum over x, y, z of |Euler angle difference|.

    Euler angles are scipy's extrinsic 'xyz' (roll about x, then pitch about y, then yaw about z,
    all about fixed axes); each difference is wrapped into [-180, 180) before its absolute value.
    """
    e1 = Rotation.from_matrix(np.asarray(R_est)[:3, :3]).as_euler("xyz", degrees=True)
    e2 = Rotation.from_matrix(np.asarray(R_true)[:3, :3]).as_euler("xyz", degrees=True)
    d = (e1 - e2 + 180.0) % 360.0 - 180.0
    return float(np.sum(np.abs(d)))


def translation_error_mm(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """The paper's E_T (mm): Euclidean distance between the translations of two transforms."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_true)[:3, 3]))


def rotvecs(R: np.ndarray) -> np.ndarray:
    """(M, 3) rotation vectors (axis * angle, angle in [0, pi]) of a (M, 3, 3) stack of rotations.

    The same as scipy's Rotation.from_matrix(R).as_rotvec() to ~1e-12 rad, several times faster
    on large stacks (the labelling and hand-eye solvers call it on thousands of motions): the
    angle is atan2(|v| / 2, (trace - 1) / 2) with v the antisymmetric part, the axis v / |v|,
    and near 180 deg (where v vanishes) the axis comes from the symmetric part instead.
    """
    R = np.asarray(R, dtype=float)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s2 = np.linalg.norm(v, axis=1)  # 2 sin(angle)
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    angle = np.arctan2(s2 / 2.0, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = v * np.where(s2 > 1e-300, angle / s2, 0.5)[:, None]
    near_pi = angle > np.pi - 1e-3
    if np.any(near_pi):
        Rn = R[near_pi]
        cn = c[near_pi]
        B = (Rn + np.swapaxes(Rn, 1, 2)) / 2.0 - cn[:, None, None] * np.eye(3)  # (1 - c) a a^T
        k = np.argmax(np.diagonal(B, axis1=1, axis2=2), axis=1)
        a = B[np.arange(k.size), :, k]
        a /= np.linalg.norm(a, axis=1)[:, None]
        # The antisymmetric part still fixes the sign while the angle is short of pi.
        sign = np.where(np.einsum("ij,ij->i", a, v[near_pi]) < 0, -1.0, 1.0)
        out[near_pi] = a * (sign * angle[near_pi])[:, None]
    return out
