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
from .geometry import inv_T
from .handeye import screw_invariants

__all__ = ["LabellingResult", "resolve_labelling"]

# The pitch is compared in mm, the angle in rad; 1 deg of angle mismatch weighs like 5 mm of
# pitch, roughly the ratio of their single-scan noise levels.
PITCH_MM_PER_RAD = 5.0 / np.radians(1.0)
MIN_ANGLE_FOR_PITCH_RAD = np.radians(3.0)


def _pair_cost(angle_A, pitch_A, angle_B, pitch_B) -> np.ndarray:
    """Mismatch of screw invariants, in rad-equivalent units (broadcasts)."""
    use_pitch = np.minimum(angle_A, angle_B) > MIN_ANGLE_FOR_PITCH_RAD
    return np.abs(angle_A - angle_B) + np.where(use_pitch, np.abs(pitch_A - pitch_B) / PITCH_MM_PER_RAD, 0.0)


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
        for c, cand in enumerate(cands):
            T[k, c] = cand.T_lidar_corner
            present[k, c] = True
            parity[k, c] = cand.parity
    refs = np.unique(np.linspace(0, N - 1, min(N, max_references)).round().astype(int))
    M = refs.size

    # A_kr = inv(T_base_tool_r) T_base_tool_k: invariants (N, M).
    A = np.einsum("rab,kbc->krac", inv_T(T_base_tool[refs]), T_base_tool)
    angle_A, pitch_A = screw_invariants(A)
    # B_kr(c, d) = T_r[d] inv(T_k[c]): invariants (N, C, M, C).
    B = np.einsum("rdab,kcbe->kcrdae", T[refs], inv_T(T))
    angle_B, pitch_B = screw_invariants(B)
    cost = _pair_cost(angle_A[:, None, :, None], pitch_A[:, None, :, None], angle_B, pitch_B)
    cost = np.where(present[:, :, None, None] & present[refs][None, None, :, :], cost, np.inf)
    not_self = refs[None, :] != np.arange(N)[:, None]  # (N, M)

    ref_rows = np.flatnonzero(~not_self.all(axis=1))  # scans that are references themselves

    def medians(choice):
        """(N, C): median cost of each reading of each scan against the references as chosen
        (a reference is not compared with itself)."""
        chosen = cost[:, :, np.arange(M), choice[refs]]  # (N, C, M)
        med = np.median(chosen, axis=2)
        for k in ref_rows:
            med[k] = np.median(chosen[k][:, not_self[k]], axis=1)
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
