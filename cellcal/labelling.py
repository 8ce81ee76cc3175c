"""One consistent reading of the corner's faces over a whole campaign.

A single scan fixes the corner pose only up to a relabelling of the faces (see cellcal.corner).
A relabelling applied to every scan alike is harmless: it right-multiplies every T_lidar_corner
by one fixed transform, which cancels in B_ij = T_lidar_corner_j inv(T_lidar_corner_i), so
AX = XB gives the same X. Only readings that differ between scans matter, and those break the
screw invariants of hand-eye calibration: for A X = X B, A and B have the same rotation angle and
the same pitch (translation along the rotation axis). A mirrored reading keeps every angle but
flips the sign of the pitch, so both invariants are needed.

The algorithm: fix one reference scan's reading (one of each parity: the two classes that are
not related by a global relabelling), give every other scan the reading whose invariants best
match the robot's motion against the reference, then polish each scan's choice against all
others (robust median cost), and keep the parity class with the lower total cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .corner import CornerCandidate
from .errors import HandEyeError
from .geometry import inv_T, rotvecs

__all__ = ["LabellingResult", "resolve_labelling", "resolve_labelling_arrays"]

# The pitch is compared in mm, the angle in rad; 1 deg of angle mismatch weighs like 5 mm of
# pitch, roughly the ratio of their single-scan noise levels.
PITCH_MM_PER_RAD = 5.0 / np.radians(1.0)
MIN_ANGLE_FOR_PITCH_RAD = np.radians(3.0)


def _pair_cost(angle_A, pitch_A, angle_B, pitch_B) -> np.ndarray:
    """Mismatch of screw invariants, in rad-equivalent units (broadcasts)."""
    use_pitch = np.minimum(angle_A, angle_B) > MIN_ANGLE_FOR_PITCH_RAD
    return np.abs(angle_A - angle_B) + np.where(use_pitch, np.abs(pitch_A - pitch_B) / PITCH_MM_PER_RAD, 0.0)


def _median_last(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=-1) for finite or +inf values, without its generic overhead."""
    m = a.shape[-1]
    srt = np.sort(a, axis=-1)
    h = m // 2
    if m % 2:
        return srt[..., h]
    # np.median averages the two middle values as their mean: (a + b) / 2.
    return (srt[..., h - 1] + srt[..., h]) / 2.0


# Scans per block of _motion_invariants: its temporaries take about 40 kB a scan for the inner
# corner's six readings and eight references, so a block stays near 20 MB at any campaign size.
_INVARIANT_BLOCK_SCANS = 512


def _motion_invariants(R: np.ndarray, t: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """handeye.screw_invariants of B_kr(c, d) = T_r[d] inv(T_k[c]) for every scan k, reading c,
    reference r, reading d: (angle_rad, pitch_mm), each (N, C, M, C).

    R: (N, C, 3, 3), t: (N, C, 3) candidate corner poses (lidar frame, mm); refs: (M,) scans.
    Computed in blocks of scans (every entry depends on its own scan k and the references only).
    """
    N, C = R.shape[:2]
    M = refs.size
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise HandEyeError("screw_invariants: input holds non-finite values")
    angle = np.empty((N, C, M, C))
    pitch = np.empty((N, C, M, C))
    Rr = R[refs].transpose(2, 0, 1, 3).reshape(3 * M * C, 3)  # rows (a, r, d): row a of R_r[d]
    tr = t[refs].reshape(M * C, 3).T[:, None, :]
    for a in range(0, N, _INVARIANT_BLOCK_SCANS):
        b = min(a + _INVARIANT_BLOCK_SCANS, N)
        angle[a:b], pitch[a:b] = _invariants_block(R[a:b], t[a:b], Rr, tr, M)
    return angle, pitch


def _invariants_block(R: np.ndarray, t: np.ndarray, Rr: np.ndarray, tr: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """_motion_invariants for the scans of R (N, C, 3, 3), t (N, C, 3) against the references'
    stacked rotation rows Rr (3 M C, 3) and translations tr (3, 1, M C).

    The rotations R_r[d] R_k[c]^T of all pairs are one matrix product of the stacked 3 x 3
    blocks, and the translations t_r[d] - R_r[d] (R_k[c]^T t_k[c]) another; the invariants
    follow as geometry.rotvecs computes them, from the antisymmetric part and the trace.
    """
    N, C = R.shape[:2]
    Rk = R.transpose(2, 0, 1, 3).reshape(3 * N * C, 3)  # rows (b, k, c)
    # X[b, (k, c), a, (r, d)] = (R_r[d] R_k[c]^T)[a, b]: every block (N C, M C) is in cost order.
    X = (Rk @ Rr.T).reshape(3, N * C, 3, M * C)
    u = np.einsum("kcba,kcb->kca", R, t).reshape(N * C, 3)  # R_k[c]^T t_k[c]
    tB = tr - (u @ Rr.T).reshape(N * C, 3, M * C).transpose(1, 0, 2)
    vx = X[1, :, 2] - X[2, :, 1]
    vy = X[2, :, 0] - X[0, :, 2]
    vz = X[0, :, 1] - X[1, :, 0]
    s2 = np.sqrt(vx * vx + vy * vy + vz * vz)  # 2 sin(angle)
    c = (X[0, :, 0] + X[1, :, 1] + X[2, :, 2] - 1.0) / 2.0
    angle = np.arctan2(s2 / 2.0, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        pitch = np.where(s2 > 1e-300, (tB[0] * vx + tB[1] * vy + tB[2] * vz) / s2, 0.0)
    near_pi = np.nonzero(angle > np.pi - 1e-3)
    if near_pi[0].size:
        # There the antisymmetric part vanishes: rotvecs takes the axis from the symmetric part.
        i, j = near_pi
        rotvec = rotvecs(np.swapaxes(X[:, i, :, j], 1, 2))
        a = np.linalg.norm(rotvec, axis=1)
        angle[near_pi] = a
        pitch[near_pi] = np.einsum("mi,mi->m", tB[:, i, j].T, rotvec) / a
    return angle.reshape(N, C, M, C), pitch.reshape(N, C, M, C)


@dataclass(frozen=True, eq=False)
class LabellingResult:
    """choice[k]: index into candidates[k] of the reading kept for scan k.
    cost[k]: median screw-invariant mismatch of that reading against the other scans (rad-eq)."""

    choice: np.ndarray
    cost: np.ndarray
    total_cost: float


def resolve_labelling(
    T_base_tool: np.ndarray,
    candidates: list[list[CornerCandidate]],
    polish_rounds: int = 3,
    max_references: int = 8,
) -> LabellingResult:
    """Pick one reading per scan so that all scans agree.

    T_base_tool: (N, 4, 4) flange poses in the base frame, mm. candidates: for each scan, its
    admissible readings (cellcal.corner.corner_candidates), non-empty. Needs N >= 3. Each scan is
    compared with up to max_references scans spread over the campaign (all of them if fewer).
    """
    T_base_tool = np.asarray(T_base_tool, dtype=float)
    N = len(candidates)
    if N != T_base_tool.shape[0]:
        raise ValueError(f"{N} candidate lists for {T_base_tool.shape[0]} poses")
    if N < 3:
        raise HandEyeError(f"{N} usable scans: hand-eye calibration needs at least 3")
    C = max(len(c) for c in candidates)
    # Candidate poses padded to C per scan; a missing candidate gets an infinite cost.
    T = np.broadcast_to(np.eye(4), (N, C, 4, 4)).copy()
    present = np.zeros((N, C), dtype=bool)
    parity = np.zeros((N, C), dtype=int)
    for k, cands in enumerate(candidates):
        if cands:
            T[k, : len(cands)] = [cand.T_lidar_corner for cand in cands]
            present[k, : len(cands)] = True
            parity[k, : len(cands)] = [cand.parity for cand in cands]
    return resolve_labelling_arrays(T_base_tool, T, parity, present, polish_rounds, max_references)


def resolve_labelling_arrays(
    T_base_tool: np.ndarray,
    T_candidates: np.ndarray,
    parity: np.ndarray,
    present: np.ndarray | None = None,
    polish_rounds: int = 3,
    max_references: int = 8,
) -> LabellingResult:
    """resolve_labelling on arrays: T_candidates (N, C, 4, 4) every scan's candidate corner
    poses (lidar frame, mm), parity (N, C) or (C,) their parities (+1, -1), present (N, C)
    which of them exist (all by default; the others may hold anything finite).
    """
    T_base_tool = np.asarray(T_base_tool, dtype=float)
    T_candidates = np.asarray(T_candidates, dtype=float)
    N, C = T_candidates.shape[:2]
    if N != T_base_tool.shape[0]:
        raise ValueError(f"{N} candidate lists for {T_base_tool.shape[0]} poses")
    if N < 3:
        raise HandEyeError(f"{N} usable scans: hand-eye calibration needs at least 3")
    parity = np.broadcast_to(np.asarray(parity, dtype=int), (N, C))
    present = np.ones((N, C), dtype=bool) if present is None else np.asarray(present, dtype=bool)
    R, t = T_candidates[:, :, :3, :3], T_candidates[:, :, :3, 3]
    refs = np.unique(np.linspace(0, N - 1, min(N, max_references)).round().astype(int))
    M = refs.size

    # A_kr = inv(T_base_tool_r) T_base_tool_k = H_r inv(H_k) with H = inv(T_base_tool): the
    # form of B below with one candidate per scan. Invariants (N, M).
    H = inv_T(T_base_tool)
    angle_A, pitch_A = (a[:, 0, :, 0] for a in _motion_invariants(H[:, None, :3, :3], H[:, None, :3, 3], refs))
    # B_kr(c, d) = T_r[d] inv(T_k[c]): invariants (N, C, M, C).
    angle_B, pitch_B = _motion_invariants(R, t, refs)
    cost = _pair_cost(angle_A[:, None, :, None], pitch_A[:, None, :, None], angle_B, pitch_B)
    cost = np.where(present[:, :, None, None] & present[refs][None, None, :, :], cost, np.inf)
    not_self = refs[None, :] != np.arange(N)[:, None]  # (N, M)

    ref_rows = np.flatnonzero(~not_self.all(axis=1))  # scans that are references themselves
    ref_keep = not_self[ref_rows]  # (len(ref_rows), M): each drops exactly its own column

    def medians(choice):
        """(N, C): median cost of each reading of each scan against the references as chosen
        (a reference is not compared with itself)."""
        chosen = cost[:, :, np.arange(M), choice[refs]]  # (N, C, M)
        med = _median_last(chosen)
        if ref_rows.size:
            own = np.swapaxes(chosen[ref_rows], 1, 2)[ref_keep].reshape(ref_rows.size, M - 1, C)
            med[ref_rows] = _median_last(np.swapaxes(own, 1, 2))
        return med

    best: LabellingResult | None = None
    ref = int(refs[0])
    for ref_parity in (1, -1):
        ref_choices = [c for c in range(C) if present[ref, c] and parity[ref, c] == ref_parity]
        if not ref_choices:
            continue
        choice = np.argmin(cost[:, :, 0, ref_choices[0]], axis=1)
        choice[ref] = ref_choices[0]
        for _ in range(polish_rounds):
            new = np.argmin(medians(choice), axis=1)
            # Keep the reference's parity class: the reference itself may move within it.
            if parity[ref, new[ref]] != ref_parity:
                new[ref] = choice[ref]
            if np.array_equal(new, choice):
                break
            choice = new
        per_scan = medians(choice)[np.arange(N), choice]
        total = float(np.sum(per_scan))
        if best is None or total < best.total_cost:
            best = LabellingResult(choice=choice, cost=per_scan, total_cost=total)
    if best is None:
        raise HandEyeError("no reading of the reference scan is available")
    return best
