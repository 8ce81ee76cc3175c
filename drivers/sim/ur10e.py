"""UR10e kinematics for the UR fake (drivers/sim/ur_controller.py): forward kinematics from the
standard DH parameters Universal Robots publishes, and a numeric inverse that follows the previous
joint values (so consecutive poses give consecutive solutions). Poses T_base_tool (4, 4) in mm,
joint angles (6,) in rad."""

from __future__ import annotations

import math

import numpy as np

from cellcal.geometry import log_so3

__all__ = ["UR10E_DH", "Q_READY", "ur10e_fk", "ur10e_ik"]

#: UR10e standard DH parameters (Universal Robots' published table): d, a (m), alpha (rad).
UR10E_DH = {
    "d": np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655]),
    "a": np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0]),
    "alpha": np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]),
}


def _fk_chain(q: np.ndarray) -> list[np.ndarray]:
    """Cumulative transforms base->frame i (i = 0..6), metres."""
    d, a, al = UR10E_DH["d"], UR10E_DH["a"], UR10E_DH["alpha"]
    T = np.eye(4)
    chain = [T]
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(al[i]), math.sin(al[i])
        A = np.array([[ct, -st * ca, st * sa, a[i] * ct],
                      [st, ct * ca, -ct * sa, a[i] * st],
                      [0.0, sa, ca, d[i]],
                      [0.0, 0.0, 0.0, 1.0]])
        T = T @ A
        chain.append(T)
    return chain


def ur10e_fk(q_rad) -> np.ndarray:
    """Flange pose T_base_tool (4, 4, mm) of the UR10e at joint angles q_rad (6,), rad."""
    T = _fk_chain(np.asarray(q_rad, dtype=float).reshape(6))[-1].copy()
    T[:3, 3] *= 1000.0
    return T


def ur10e_ik(T_base_tool, q_seed, *, iterations: int = 12, tol_mm: float = 1e-7, tol_rad: float = 1e-9):
    """Joint angles (6,) rad that put the UR10e flange at T_base_tool (4, 4, mm), by damped
    least squares from q_seed (6,) rad (so consecutive poses give consecutive solutions); None
    if it does not converge (e.g. out of reach)."""
    T_goal = np.asarray(T_base_tool, dtype=float)
    p_goal = T_goal[:3, 3] / 1000.0
    # Out of reach: the wrist centre is farther from the shoulder than the arm can stretch.
    d, a = UR10E_DH["d"], UR10E_DH["a"]
    wrist = p_goal - d[5] * T_goal[:3, 2]
    if np.linalg.norm(wrist - [0.0, 0.0, d[0]]) > abs(a[1]) + abs(a[2]) + d[3] + d[4]:
        return None
    q = np.asarray(q_seed, dtype=float).reshape(6).copy()
    for _ in range(iterations):
        chain = _fk_chain(q)
        Te = chain[-1]
        e_p = p_goal - Te[:3, 3]
        e_w = log_so3(T_goal[:3, :3] @ Te[:3, :3].T)
        if np.linalg.norm(e_p) * 1000.0 < tol_mm and np.linalg.norm(e_w) < tol_rad:
            return q
        J = np.empty((6, 6))
        for i in range(6):
            z, p = chain[i][:3, 2], chain[i][:3, 3]
            J[:3, i] = np.cross(z, Te[:3, 3] - p)
            J[3:, i] = z
        e = np.concatenate([e_p, e_w])
        lam = 1e-6 if np.linalg.norm(e) < 1e-2 else 1e-3
        q = q + J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
    return None


#: The joint angles (6,) rad of UR's "ready" pose: the solver's first seed.
Q_READY = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
