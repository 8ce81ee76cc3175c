"""The whole calibration of one campaign: features, corner poses, AX = XB, refinement.

``solve(campaign)`` is what the CLI, the service and scripts call. Scans that do not show the
feature, or whose corner pose disagrees with the rest, are skipped and reported, never fatal
unless too few remain.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .corner import FLOOR, WALL_XZ, WALL_YZ, CornerLines, corner_candidates_many, corner_poses_planes
from .dataset import Campaign, read_campaign
from .errors import CalibrationError, FeatureError
from .features import CornerFeature, FeatureParams, extract_corner
from .geometry import T_to_xyz_quat, rotation_angle_deg
from .handeye import AXXB_METHODS, solve_axxb, solve_axzb
from .labelling import resolve_labelling
from .observations import PlaneObservations
from .refine import refine_paper

__all__ = ["CalibrationResult", "RejectedScan", "METHODS", "HANDEYE_METHODS", "solve", "extract_observations", "initial_estimate"]

METHODS = ("paper", "handeye")
MIN_SCANS = 3
# A scan whose corner pose, mapped to the base with the AX = XB estimate, is this far from the
# consensus fixture pose is not the same fixture reading as the others (wrong segments, a
# reading the labelling could not settle, a bumped fixture).
OUTLIER_ROT_DEG = 10.0
OUTLIER_TRANS_MM = 100.0


@dataclass(frozen=True)
class RejectedScan:
    index: int
    reason: str


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """The outcome of one solve.

    T_tool_lidar: (4, 4) final estimate, mm. T_tool_lidar_initial: the AX = XB estimate the
    refinement started from. planes: (3, 4) fixture planes in the base frame (unit normal,
    distance; n . p = d, mm). history: estimates per refinement iteration (history[0] = initial).
    """

    T_tool_lidar: np.ndarray
    method: str
    iterations: int
    converged: bool
    scans_used: tuple[int, ...]
    scans_rejected: tuple[RejectedScan, ...]
    T_tool_lidar_initial: np.ndarray
    planes: np.ndarray | None
    rms_mm: float | None
    history: tuple[np.ndarray, ...] = ()
    handeye_method: str = "shah"
    extras: dict = field(default_factory=dict)

    def plane_angles_deg(self) -> list[float] | None:
        """Dihedral angles (deg) between the fitted faces: (floor, x-z), (floor, y-z), (x-z, y-z).

        The faces are numbered by one consistent reading of the fixture, which may be a cyclic
        relabelling of the physical one (see cellcal.labelling)."""
        if self.planes is None:
            return None
        n = self.planes[:, :3]
        return [float(np.degrees(np.arccos(np.clip(abs(n[i] @ n[j]), -1, 1)))) for i, j in ((0, 1), (0, 2), (1, 2))]

    def to_json(self) -> dict:
        xyz, q = T_to_xyz_quat(self.T_tool_lidar)
        xyz0, q0 = T_to_xyz_quat(self.T_tool_lidar_initial)
        out = {
            "T_tool_lidar": {"matrix": self.T_tool_lidar.tolist(), "xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()},
            "method": self.method,
            "handeye_method": self.handeye_method,
            "iterations": self.iterations,
            "converged": self.converged,
            "scans_used": len(self.scans_used),
            "scans_used_indices": list(self.scans_used),
            "scans_rejected": [{"index": r.index, "reason": r.reason} for r in self.scans_rejected],
            "T_tool_lidar_initial": {"xyz_mm": xyz0.tolist(), "quat_wxyz": q0.tolist()},
            "rms_mm": self.rms_mm,
            "plane_angles_deg": self.plane_angles_deg(),
        }
        out.update(self.extras)
        return out


def _feature_kind(campaign: Campaign) -> str:
    return "outer" if campaign.fixture_kind == "outer-corner" else "inner"


def _corner_lines(feature: CornerFeature, scan) -> CornerLines:
    return CornerLines(
        points=np.array([l.point_mm for l in feature.lines]),
        directions=np.array([l.direction for l in feature.lines]),
        face_points=tuple(feature.points(scan, k) for k in range(3)),
    )


def extract_observations(
    campaign: Campaign,
    feature_params: FeatureParams | None = None,
    handeye_method: str = "shah",
    progress: Callable[[str, int, int], None] | None = None,
    fixture_aware: bool = True,
):
    """Features, per-scan corner poses, one consistent face reading, and the AX = XB estimate.

    Returns (T_tool_lidar_initial (4, 4), PlaneObservations with consistent face labels,
    used sample indices, rejected scans).
    """
    kind = _feature_kind(campaign)
    rejected: list[RejectedScan] = []
    kept: list[int] = []
    feats: list[CornerFeature] = []
    cands = []
    samples = campaign.samples
    lines = []
    for n, s in enumerate(samples):
        try:
            f = extract_corner(s.scan, kind=kind, scan_id=s.index, params=feature_params)
        except FeatureError as e:
            rejected.append(RejectedScan(s.index, e.reason))
            continue
        kept.append(n)
        feats.append(f)
        lines.append(_corner_lines(f, s.scan))
        if progress:
            progress("features", n + 1, len(samples))
    poses = corner_candidates_many(lines, kind, [samples[n].index for n in kept])
    bad = [k for k, c in enumerate(poses) if isinstance(c, FeatureError)]
    for k in bad:
        rejected.append(RejectedScan(samples[kept[k]].index, poses[k].reason))
    kept = [n for k, n in enumerate(kept) if k not in bad]
    feats = [f for k, f in enumerate(feats) if k not in bad]
    cands = [c for k, c in enumerate(poses) if k not in bad]
    if len(kept) < MIN_SCANS:
        raise CalibrationError(
            f"only {len(kept)} of {len(samples)} scans show the corner (need {MIN_SCANS}): "
            + "; ".join(f"scan {r.index}: {r.reason}" for r in rejected[:5])
        )
    T_base_tool = np.array([samples[n].T_base_tool for n in kept])

    labels = resolve_labelling(T_base_tool, cands)
    T_lidar_corner = np.array([cands[k][labels.choice[k]].T_lidar_corner for k in range(len(kept))])
    X0 = initial_estimate(T_base_tool, T_lidar_corner, handeye_method)

    # Consistency: every scan should see the same fixture pose in the base frame.
    T_base_corner = T_base_tool @ X0 @ T_lidar_corner
    good = np.ones(len(kept), dtype=bool)
    for _ in range(3):
        ref = _consensus(T_base_corner[good])
        d_rot = np.array([rotation_angle_deg(ref[:3, :3].T @ T[:3, :3]) for T in T_base_corner])
        d_t = np.linalg.norm(T_base_corner[:, :3, 3] - ref[:3, 3], axis=1)
        new_good = (d_rot < OUTLIER_ROT_DEG) & (d_t < OUTLIER_TRANS_MM)
        if new_good.sum() < MIN_SCANS:
            raise CalibrationError(
                f"the corner poses of the {len(kept)} scans do not agree on one fixture pose "
                f"(only {int(new_good.sum())} within {OUTLIER_ROT_DEG} deg / {OUTLIER_TRANS_MM} mm)"
            )
        if np.array_equal(new_good, good):
            break
        good = new_good
        X0 = initial_estimate(T_base_tool[good], T_lidar_corner[good], handeye_method)
        T_base_corner = T_base_tool @ X0 @ T_lidar_corner
    for k in np.flatnonzero(~good):
        rejected.append(
            RejectedScan(
                samples[kept[k]].index,
                f"corner pose disagrees with the other scans by {d_rot[k]:.2f} deg / {d_t[k]:.1f} mm",
            )
        )
    use = np.flatnonzero(good)

    scan_ids, faces, xy, rays = [], [], [], []
    for new_k, k in enumerate(use):
        f, s = feats[k], samples[kept[k]].scan
        face_of_line = np.array(cands[k][labels.choice[k]].faces)
        on = f.labels >= 0
        beams = np.flatnonzero(on)
        scan_ids.append(np.full(beams.size, new_k))
        faces.append(face_of_line[f.labels[on]])
        xy.append(s.points_xy()[beams])
        rays.append(s.directions()[beams])
    obs = PlaneObservations(
        T_base_tool[use], np.concatenate(scan_ids), np.concatenate(faces), np.concatenate(xy), np.concatenate(rays)
    )
    if fixture_aware:
        lines_by_face = np.zeros((use.size, 3, 2, 2))
        for new_k, k in enumerate(use):
            for line, face in enumerate(cands[k][labels.choice[k]].faces):
                lines_by_face[new_k, face] = (feats[k].lines[line].point_mm, feats[k].lines[line].direction)
        X0 = fixture_aware_estimate(
            obs, X0, T_lidar_corner[use], lines_by_face, handeye_method, scan_ids=[samples[kept[k]].index for k in use]
        )
    used_indices = tuple(samples[kept[k]].index for k in use)
    rejected.sort(key=lambda r: r.index)
    return X0, obs, used_indices, tuple(rejected)


def fixture_normals_corner(obs: PlaneObservations, T_tool_lidar: np.ndarray, T_base_corner: np.ndarray) -> np.ndarray:
    """(3, 3) unit face normals in the corner frame, fitted to the points of all scans.

    Each face's points, mapped to the base with T_tool_lidar, get a total-least-squares plane;
    its normal, turned into the corner frame, is signed to point along the corner axis it
    replaces (floor ~ z, x-z face ~ y, y-z face ~ x).
    """
    P = obs.points_base(T_tool_lidar)
    R_corner_base = T_base_corner[:3, :3].T
    out = np.zeros((3, 3))
    for face, axis in ((FLOOR, 2), (WALL_XZ, 1), (WALL_YZ, 0)):
        q = P[obs.face == face]
        n = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)[2][2]
        m = R_corner_base @ n
        out[face] = m if m[axis] >= 0 else -m
    return out


def fixture_aware_estimate(
    obs: PlaneObservations,
    T_tool_lidar0: np.ndarray,
    T_lidar_corner: np.ndarray,
    lines_by_face: np.ndarray,
    handeye_method: str = "shah",
    passes: int = 2,
    scan_ids=None,
) -> np.ndarray:
    """A better initial T_tool_lidar (4, 4, mm) for a fixture that is not exactly square.

    The closed-form corner pose assumes perpendicular faces; a fixture off by ~1 deg biases every
    scan's pose by about as much, and AX = XB with it. Here the faces' actual normals are fitted
    to all scans' points with the first estimate, each scan's pose is re-solved exactly against
    those normals (cellcal.corner.corner_pose_planes), and the hand-eye solve is repeated.
    obs: the campaign's labelled points; T_lidar_corner: (N, 4, 4) orthogonal closed-form poses;
    lines_by_face: (N, 3, 2, 2) line point and direction per scan and face, lidar frame, mm.
    """
    X = T_tool_lidar0
    T_base_tool = obs.T_base_tool
    ids = list(range(len(T_lidar_corner))) if scan_ids is None else scan_ids
    T_lc = np.asarray(T_lidar_corner, dtype=float)
    for _ in range(passes):
        T_base_corner = _consensus(T_base_tool @ X @ T_lc)
        m = fixture_normals_corner(obs, X, T_base_corner)
        T_lc = corner_poses_planes(lines_by_face, m, T_lc, scans=ids)
        X = initial_estimate(T_base_tool, T_lc, handeye_method)
    return X


HANDEYE_METHODS = (*AXXB_METHODS, "shah")


def initial_estimate(T_base_tool: np.ndarray, T_lidar_corner: np.ndarray, method: str = "shah") -> np.ndarray:
    """T_tool_lidar (4, 4, mm) from flange poses and per-scan corner poses (both (N, 4, 4)).

    "tsai", "park", "daniilidis": AX = XB over all pose pairs; "shah": robot-world AX = ZB from
    the absolute poses, which also estimates the fixture pose and, with the vertex error
    entering directly, gives the best translation of the four in the simulated cell.
    """
    if method == "shah":
        return solve_axzb(T_base_tool, T_lidar_corner, method="shah")[0]
    if method in AXXB_METHODS:
        return solve_axxb(T_base_tool, T_lidar_corner, method=method)
    raise ValueError(f"unknown hand-eye method {method!r}: choose one of {', '.join(HANDEYE_METHODS)}")


def _consensus(T: np.ndarray) -> np.ndarray:
    """A robust mean pose of a (M, 4, 4) stack: chordal mean rotation of the scans nearest the
    median translation, and that median translation."""
    t = np.median(T[:, :3, 3], axis=0)
    near = np.argsort(np.linalg.norm(T[:, :3, 3] - t, axis=1))[: max(3, len(T) // 2)]
    U, _, Vt = np.linalg.svd(T[near, :3, :3].sum(axis=0))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out


def solve(
    source: str | Path | Campaign,
    method: str = "paper",
    iterations: int = 10,
    *,
    handeye_method: str = "shah",
    tol_rot_rad: float = 1e-12,
    tol_trans_mm: float = 1e-9,
    feature_params: FeatureParams | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> CalibrationResult:
    """Calibrate T_tool_lidar from a campaign directory (or an already read Campaign).

    method: "paper" (corner + AX = XB + the paper's three-stage refinement) or "handeye" (corner
    + AX = XB only). iterations: refinement iteration limit; the refinement stops earlier once
    an iteration changes the rotation by less than tol_rot_rad and the translation by less than
    tol_trans_mm. progress(stage, done, total) is called as work proceeds.
    Raises CalibrationError (a ValueError) when the campaign cannot be calibrated, naming why.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")
    if not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise ValueError(f"iterations must be a whole number >= 0, got {iterations!r}")
    campaign = source if isinstance(source, Campaign) else read_campaign(source)
    X0, obs, used, rejected = extract_observations(campaign, feature_params, handeye_method, progress)
    if method == "handeye":
        return CalibrationResult(
            T_tool_lidar=X0, method=method, iterations=0, converged=True, scans_used=used,
            scans_rejected=rejected, T_tool_lidar_initial=X0, planes=None, rms_mm=None,
            history=(X0,), handeye_method=handeye_method,
        )
    cb = (lambda k, T: progress("refine", k, iterations)) if progress else None
    r = refine_paper(obs, X0, iterations=iterations, tol_rot_rad=tol_rot_rad, tol_trans_mm=tol_trans_mm, callback=cb)
    return CalibrationResult(
        T_tool_lidar=r.T_tool_lidar, method=method, iterations=r.iterations, converged=r.converged,
        scans_used=used, scans_rejected=rejected, T_tool_lidar_initial=X0, planes=r.planes,
        rms_mm=r.rms_mm, history=r.history, handeye_method=handeye_method,
    )
