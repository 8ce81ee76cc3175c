"""Pose plans: the flange targets an automated campaign visits, chosen for the estimator.

A plan is data. ``generate_plan`` proposes many flange poses around a taught reference pose
(turning the lidar about the point the reference looks at, changing the stand-off, rolling the
scan plane about the centre beam and turning it about the lidar's own z axis), keeps those
inside the motion limits whose noise-free scan in the nominal cell shows the corner by the
rules of ``cellcal.sim.sample_tool_poses`` (``cellcal.sim.view_report``), also with the real
mount a margin off the CAD one, and picks N of them greedily from the information each adds on
T_tool_lidar (the 6 x 6 Schur complement with the planes marginalised out, cellcal.joint's
Jacobian at the nominal parameters): the first picks maximise its log-determinant (D-optimal),
the rest lower the largest standard deviation most. ``cellcal.quality.bound`` of the chosen
scans is the plan's figure of merit. ``check_plan`` says, in plain words, everything wrong with
a user-supplied or edited plan.

The limits are cellcal.limits.MotionLimits, the class the drivers enforce at motion time: one
check, so a target the plan keeps is a move the driver allows.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from itertools import pairwise
from math import radians, sqrt

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import CalibrationError
from .fixture import FixtureKind
from .geometry import (
    T_to_xyz_quat,
    inv_T,
    is_rigid,
    make_T,
    rotvecs,
)
from .joint import jacobian
from .limits import MotionLimits
from .observations import PlaneObservations
from .quality import CONDITION_LIMIT, LENGTH_MM, Uncertainty, bound
from .scanner_model import LMS4121R, BeamModel
from .sim import Fixture, SimCell, view_report

__all__ = [
    "FORMAT",
    "MIN_AXIS_SPREAD_DEG",
    "Plan",
    "PlanRequest",
    "TargetProblem",
    "candidate_targets",
    "check_plan",
    "generate_plan",
    "plan_from_json",
    "planned_observations",
]

FORMAT = "cellcal.plan/1"
# Uniform range noise of +-2 mm (the scanner's data sheet) has this standard deviation.
DEFAULT_SIGMA_MM = 2.0 / sqrt(3.0)
# A plan turns about an axis when its targets' orientations spread by more than this (rms, deg)
# along it; AX = XB and the joint estimator need turns about at least two independent axes.
MIN_AXIS_SPREAD_DEG = 2.0
MIN_TARGETS = 3
# Nearest-neighbour ordering weighs a turn of 1 rad like a move of this many mm (a wrist turns
# about as fast, in time, as the arm moves half a metre).
ORDER_LEVER_MM_PER_RAD = 500.0
# Greedy selection starts from this small prior (a fraction of a mean candidate's information,
# per parameter) so the log-determinant is finite while the first targets leave parameters free.
_PRIOR = 1e-6
# Picks made D-optimally before the greedy choice turns to the worst standard deviation.
D_OPTIMAL_PICKS = 10
_VARIANCE_SCALE = np.r_[np.full(3, LENGTH_MM**2), np.ones(3)]
_JACOBIAN_CHUNK = 64
_STANDOFF_SCALE = (0.8, 1.25)
_MAX_YAW_DEG = 25.0
# Share of the plate length by which the turning point wanders about the reference's aim point.
_PIVOT_SPREAD = 0.1
# Rounds of proposals around the feasible poses found so far (after the first round around the
# reference).
_ROUNDS = 2


def _err(msg: str) -> CalibrationError:
    return CalibrationError(f"plan request: {msg}")


def _pose(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rigid(T):
        raise _err(f"{name} must be a finite (4, 4) rigid transform (shape {T.shape})")
    return T


def _positive(v, name: str) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise _err(f"{name} {v!r} must be a number") from None
    if not (np.isfinite(v) and v > 0):
        raise _err(f"{name} {v} must be a finite number > 0")
    return v


def _count(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
        raise _err(f"{name} {v!r} must be a whole number in [{lo}, {hi}]")
    return int(v)


# --- request ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """What a plan is built from.

    T_base_corner:        (4, 4) nominal fixture pose, base frame, mm.
    fixture_kind:         the FixtureKind (or its name, FixtureKind.parse; to_json writes the
                          short one, "inner" or "outer").
    T_tool_lidar_nominal: (4, 4) CAD mount of the lidar on the flange, mm.
    T_base_tool_ref:      (4, 4) taught reference flange pose (base frame, mm) from which the
                          scanner sees the corner; the targets are found around it.
    limits:               MotionLimits (workspace box, orientation limit, speed cap).
    n_poses:              number of targets.
    speed_mm_s:           TCP speed of the moves, mm/s (at most the cap).
    plate_mm, base_plate_mm: fixture plate sizes (see cellcal.sim.Fixture), mm.
    beam:                 the scanner's beam fan and working range.
    min_points_per_face, min_cos_incidence, min_corner_angle_deg: the visibility rules of
                          cellcal.sim.sample_tool_poses.
    max_turn_deg:         the largest turn away from the reference the planner proposes
                          (the orientation limit, if smaller, caps it).
    mount_margin_deg, mount_margin_mm: every target must also see the corner when the real
                          mount is off the CAD one by this much about / along each lidar axis
                          (0 and 0: no margin).
    sigma_mm:             range noise sigma for the predicted uncertainty, mm.
    n_proposals:          candidate poses proposed before choosing.
    seed:                 seeds the proposals: the same request gives the same plan.
    """

    T_base_corner: np.ndarray
    fixture_kind: FixtureKind
    T_tool_lidar_nominal: np.ndarray
    T_base_tool_ref: np.ndarray
    limits: MotionLimits
    n_poses: int = 30
    speed_mm_s: float = 100.0
    plate_mm: float = 420.0
    base_plate_mm: float = 900.0
    beam: BeamModel = LMS4121R
    min_points_per_face: int = 40
    min_cos_incidence: float = 0.25
    min_corner_angle_deg: float = 10.0
    max_turn_deg: float = 35.0
    mount_margin_deg: float = 1.5
    mount_margin_mm: float = 5.0
    sigma_mm: float = DEFAULT_SIGMA_MM
    n_proposals: int = 2000
    seed: int = 0

    def __post_init__(self):
        for name in ("T_base_corner", "T_tool_lidar_nominal", "T_base_tool_ref"):
            object.__setattr__(self, name, _pose(getattr(self, name), name))
        try:
            object.__setattr__(self, "fixture_kind", FixtureKind.parse(self.fixture_kind, "fixture_kind"))
        except ValueError as e:
            raise _err(str(e)) from None
        if not isinstance(self.limits, MotionLimits):
            raise _err(f"limits must be cellcal.limits.MotionLimits, got {type(self.limits).__name__}")
        if not isinstance(self.beam, BeamModel):
            raise _err(f"beam must be a cellcal.scanner_model.BeamModel, got {type(self.beam).__name__}")
        _count(self.n_poses, "n_poses", 1, 1000)
        _count(self.min_points_per_face, "min_points_per_face", 2, int(self.beam.n_beams))
        _count(self.n_proposals, "n_proposals", 1, 1_000_000)
        _count(self.seed, "seed", 0, 2**63 - 1)
        for name in ("speed_mm_s", "plate_mm", "base_plate_mm", "max_turn_deg", "sigma_mm"):
            object.__setattr__(self, name, _positive(getattr(self, name), name))
        for name in ("min_cos_incidence", "min_corner_angle_deg", "mount_margin_deg", "mount_margin_mm"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError):
                raise _err(f"{name} {getattr(self, name)!r} must be a number") from None
        if not 0.0 <= float(self.min_cos_incidence) < 1.0:
            raise _err(f"min_cos_incidence {self.min_cos_incidence} must be in [0, 1)")
        if not 0.0 <= float(self.min_corner_angle_deg) < 60.0:
            raise _err(f"min_corner_angle_deg {self.min_corner_angle_deg} must be in [0, 60) (a triangle's smallest angle)")
        if not 0.0 <= float(self.mount_margin_deg) <= 10.0 or not 0.0 <= float(self.mount_margin_mm) <= 100.0:
            raise _err(
                f"mount margin {self.mount_margin_deg} deg / {self.mount_margin_mm} mm must be in [0, 10] deg and [0, 100] mm"
            )
        if self.max_turn_deg > 180.0:
            raise _err(f"max_turn_deg {self.max_turn_deg} must be at most 180")
        if self.fixture_kind is FixtureKind.OUTER and not self.base_plate_mm > self.plate_mm:
            raise _err(f"base_plate_mm {self.base_plate_mm} must exceed plate_mm {self.plate_mm} for an outer corner")

    def cell(self, T_tool_lidar: np.ndarray | None = None) -> SimCell:
        """The nominal cell (no clutter), optionally with another mount (4, 4, mm)."""
        fixture = Fixture(kind=self.fixture_kind, plate_mm=self.plate_mm, base_plate_mm=self.base_plate_mm)
        X = self.T_tool_lidar_nominal if T_tool_lidar is None else T_tool_lidar
        return SimCell(fixture=fixture, beam=self.beam, T_base_corner=self.T_base_corner, T_tool_lidar=X)

    def planes_base(self) -> np.ndarray:
        """(3, 4) nominal fixture planes (n, d), base frame, mm, faces 0, 1, 2."""
        n = self.cell().fixture.normals() @ self.T_base_corner[:3, :3].T
        return np.column_stack([n, n @ self.T_base_corner[:3, 3]])

    def to_json(self) -> dict:
        b = self.beam
        return {
            "T_base_corner": self.T_base_corner.tolist(),
            "fixture_kind": self.fixture_kind.short,
            "T_tool_lidar_nominal": self.T_tool_lidar_nominal.tolist(),
            "T_base_tool_ref": self.T_base_tool_ref.tolist(),
            "limits": self.limits.to_json(),
            "n_poses": self.n_poses,
            "speed_mm_s": self.speed_mm_s,
            "plate_mm": self.plate_mm,
            "base_plate_mm": self.base_plate_mm,
            "beam": {
                "start_angle_rad": b.start_angle_rad,
                "step_rad": b.step_rad,
                "n_beams": int(b.n_beams),
                "min_range_mm": b.min_range_mm,
                "max_range_mm": b.max_range_mm,
            },
            "min_points_per_face": self.min_points_per_face,
            "min_cos_incidence": float(self.min_cos_incidence),
            "min_corner_angle_deg": float(self.min_corner_angle_deg),
            "max_turn_deg": self.max_turn_deg,
            "mount_margin_deg": float(self.mount_margin_deg),
            "mount_margin_mm": float(self.mount_margin_mm),
            "sigma_mm": self.sigma_mm,
            "n_proposals": self.n_proposals,
            "seed": self.seed,
        }

    @classmethod
    def from_json(cls, d: dict) -> PlanRequest:
        """The request from its to_json form; missing optional keys take their defaults."""
        if not isinstance(d, dict):
            raise _err(f"must be a JSON object, got {type(d).__name__}")
        missing = [k for k in ("T_base_corner", "fixture_kind", "T_tool_lidar_nominal", "T_base_tool_ref", "limits") if k not in d]
        if missing:
            raise _err(f"missing field(s) {', '.join(missing)}")
        kw = dict(d)
        try:
            kw["limits"] = MotionLimits.from_json(d["limits"])
            if "beam" in d:
                kw["beam"] = BeamModel(**d["beam"])
            return cls(**kw)
        except (KeyError, TypeError) as e:
            raise _err(f"bad field: {e}") from None


# --- problems ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetProblem:
    """One reason a plan is rejected: ``index`` the target (None: the plan as a whole)."""

    index: int | None
    reason: str

    @property
    def message(self) -> str:
        return f"plan: {self.reason}" if self.index is None else f"target {self.index}: {self.reason}"

    def __str__(self) -> str:
        return self.message

    def to_json(self) -> dict:
        return {"index": self.index, "reason": self.reason, "message": self.message}


# --- geometry of one target -------------------------------------------------------------------


def _corner_lidar(req: PlanRequest, T_base_tool: np.ndarray, T_tool_lidar: np.ndarray | None = None) -> np.ndarray:
    """T_corner_lidar (..., 4, 4) of flange poses (..., 4, 4) with a mount (default nominal)."""
    X = req.T_tool_lidar_nominal if T_tool_lidar is None else T_tool_lidar
    return inv_T(req.T_base_corner) @ T_base_tool @ X


def _mount_offsets(req: PlanRequest) -> list[tuple[str, np.ndarray]]:
    """(words, delta (4, 4)) per mount error the plan must survive: a turn of mount_margin_deg
    about, and a shift of mount_margin_mm along, each lidar axis, both signs (lidar frame)."""
    a, m = radians(float(req.mount_margin_deg)), float(req.mount_margin_mm)
    if a == 0 and m == 0:
        return []
    out = []
    for k, axis in enumerate("xyz"):
        for s in (1.0, -1.0):
            e = np.zeros(3)
            e[k] = s
            words = f"with the mount off by {s * req.mount_margin_deg:+g} deg about and {s * m:+g} mm along lidar {axis}"
            out.append((words, make_T(Rotation.from_rotvec(a * e).as_matrix(), m * e)))
    return out


def _rules(req: PlanRequest) -> dict:
    return {
        "min_points_per_face": req.min_points_per_face,
        "min_cos_incidence": float(req.min_cos_incidence),
        "min_corner_angle_rad": radians(float(req.min_corner_angle_deg)),
    }


def _margin_problem(req: PlanRequest, cells, T_base_tool: np.ndarray) -> str | None:
    """Why the target loses the corner under one of the mount errors (the first), or None."""
    for words, cell in cells:
        rep = view_report(cell, _corner_lidar(req, T_base_tool, cell.T_tool_lidar), **_rules(req))
        if not rep.ok:
            return f"{words}: " + "; ".join(rep.problems)
    return None


def _margin_cells(req: PlanRequest) -> list[tuple[str, SimCell]]:
    return [(w, req.cell(req.T_tool_lidar_nominal @ d)) for w, d in _mount_offsets(req)]


def planned_observations(req: PlanRequest, targets: np.ndarray) -> PlaneObservations:
    """Noise-free face-labelled points of every target's scan in the nominal cell.

    targets: (N, 4, 4) flange poses, base frame, mm. Scans indexed as the targets (a target
    that sees nothing contributes no points)."""
    T = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    cell = req.cell()
    reports = [view_report(cell, _corner_lidar(req, t), **_rules(req)) for t in T]
    return _observations(req, T, reports)


def _observations(req: PlanRequest, T: np.ndarray, reports) -> PlaneObservations:
    dirs = req.beam.directions()[:, :2]
    scan, face, xy, ray = [], [], [], []
    for k, rep in enumerate(reports):
        keep = np.flatnonzero(rep.face >= 0)
        scan.append(np.full(keep.size, k))
        face.append(rep.face[keep])
        xy.append(rep.range_mm_per_beam[keep, None] * dirs[keep])
        ray.append(dirs[keep])
    return PlaneObservations(T, np.concatenate(scan), np.concatenate(face), np.vstack(xy), np.vstack(ray))


def _information(req: PlanRequest, T: np.ndarray, reports) -> np.ndarray:
    """(M, 15, 15) information J_k^T J_k per unit range variance of each target's noise-free scan
    (cellcal.joint parameter order), at the nominal mount and planes. Jacobians are taken in
    chunks: a row depends only on its point, and one (P, 15) array for thousands of scans would
    not fit comfortably."""
    M = len(reports)
    out = np.zeros((M, 15, 15))
    X, planes = req.T_tool_lidar_nominal, req.planes_base()
    bounds = list(range(0, M, _JACOBIAN_CHUNK)) + [M]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] < 2:
        bounds.pop(-2)  # the solver's checks want every face in two scans
    for lo, hi in pairwise(bounds):
        obs = _observations(req, T[lo:hi], reports[lo:hi])
        J = jacobian(obs, X, planes)
        starts = np.searchsorted(obs.scan, np.arange(hi - lo + 1))
        for k in range(hi - lo):
            Jk = J[starts[k] : starts[k + 1]]
            out[lo + k] = Jk.T @ Jk
    return out


# --- candidates -------------------------------------------------------------------------------


def _turn_deg(req: PlanRequest) -> float:
    if req.limits.reference_R is None:
        return req.max_turn_deg
    return min(req.max_turn_deg, req.limits.max_rotation_deg)


def _aim_point(req: PlanRequest, T_corner_lidar: np.ndarray, rep) -> np.ndarray:
    """(3,) where a lidar pose (4, 4, corner frame, mm) with view report ``rep`` looks, corner
    frame, mm: the fixture point hit by the beam nearest the fan's centre, else the point of the
    centre beam nearest the vertex. Turning about it keeps the scanned region (and so the size
    of the corner triangle the scan plane cuts) about that pose's."""
    c = np.array([np.cos(req.beam.centre_angle_rad), np.sin(req.beam.centre_angle_rad), 0.0])
    u = T_corner_lidar[:3, :3] @ c
    o = T_corner_lidar[:3, 3]
    hit = rep.face >= 0
    if hit.any():
        ang = req.beam.angles_rad()
        k = np.flatnonzero(hit)[np.argmin(np.abs(ang[hit] - req.beam.centre_angle_rad))]
        d = T_corner_lidar[:3, :3] @ np.array([np.cos(ang[k]), np.sin(ang[k]), 0.0])
        return o + rep.range_mm_per_beam[k] * d
    return o - (o @ u) * u


def _propose(req: PlanRequest, rng: np.random.Generator, seeds: np.ndarray, aims: np.ndarray, m: int,
             turn: float) -> np.ndarray:
    """(m, 4, 4) candidate lidar poses T_corner_lidar (mm), each around a random one of the
    seed poses (S, 4, 4, corner frame) with its aim point (S, 3).

    The seed is turned about a point near its aim by a random rotation (uniform axis, angle up
    to ``turn`` rad), moved along its line to that point (stand-off x 0.8-1.25), rolled about
    its centre beam (up to ``turn``) and turned about its own z axis (so the fixture sits off the
    fan's centre): every turn varies the tool's axes, as AX = XB needs."""
    pick = rng.integers(0, len(seeds), m)
    L0, aim = seeds[pick], aims[pick]
    pivot = rng.normal(size=(m, 3))
    pivot *= (_PIVOT_SPREAD * float(req.plate_mm) * rng.random(m) ** (1 / 3) / np.linalg.norm(pivot, axis=1))[:, None]
    pivot += aim
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R1 = Rotation.from_rotvec(axis * rng.uniform(0.0, turn, m)[:, None]).as_matrix()
    origin = pivot + np.einsum("mij,mj->mi", R1, L0[:, :3, 3] - pivot)
    origin = pivot + rng.uniform(*_STANDOFF_SCALE, m)[:, None] * (origin - pivot)
    c = np.array([np.cos(req.beam.centre_angle_rad), np.sin(req.beam.centre_angle_rad), 0.0])
    roll = Rotation.from_rotvec(c[None] * rng.uniform(-turn, turn, m)[:, None]).as_matrix()
    yaw_max = min(turn, radians(_MAX_YAW_DEG))
    yaw = Rotation.from_rotvec(np.array([0.0, 0.0, 1.0])[None] * rng.uniform(-yaw_max, yaw_max, m)[:, None]).as_matrix()
    T = np.zeros((m, 4, 4))
    T[:, :3, :3] = R1 @ L0[:, :3, :3] @ roll @ yaw
    T[:, :3, 3] = origin
    T[:, 3, 3] = 1.0
    return T


_CATEGORIES = (
    ("beams on face", "too few beams on a face"),
    ("sees only", "a face not seen"),
    ("misses the fixture", "the fixture missed"),
    ("range", "plates outside the working range"),
    ("incidence", "grazing incidence"),
    ("sliver", "a sliver of a corner triangle"),
    ("order", "faces out of order"),
    ("clutter", "clutter"),
)


def _category(problem: str) -> str:
    return next((words for key, words in _CATEGORIES if key in problem), problem)


@dataclass(frozen=True, eq=False)
class _Pool:
    """Feasible candidates: T_base_tool (K, 4, 4), their view reports, information (K, 15, 15),
    and the tally of why the others were dropped."""

    T_base_tool: np.ndarray
    reports: list
    information: np.ndarray
    n_proposed: int
    n_box: int
    n_orientation: int
    visibility: Counter


def _pool(req: PlanRequest) -> _Pool:
    """Propose, filter by the limits, then by the view. Half the proposals turn the reference by
    up to the full turn limit; the rest, in ROUNDS rounds, turn feasible poses found so far by
    half as much: a reference at the edge of what sees the corner well (a pose taught by eye)
    then still leads to the region of good views, and the limits always refer to the reference."""
    rng = np.random.default_rng(req.seed)
    turn = radians(_turn_deg(req))
    cell = req.cell()
    rules = _rules(req)
    X_inv = inv_T(req.T_tool_lidar_nominal)
    L_ref = _corner_lidar(req, req.T_base_tool_ref)
    seeds, aims = L_ref[None], _aim_point(req, L_ref, view_report(cell, L_ref, **rules))[None]
    sizes = [req.n_proposals - req.n_proposals // 2] + _split(req.n_proposals // 2, _ROUNDS)
    T_keep, reports = [], []
    tally: Counter = Counter()
    n_box = n_orient = 0
    for r, m in enumerate(sizes):
        if m == 0:
            continue
        L = _propose(req, rng, seeds, aims, m, turn if r == 0 else 0.5 * turn)
        if r == 0:
            L[0] = L_ref
        T = req.T_base_corner @ L @ X_inv
        box, orient = req.limits.allowed(T)
        n_box += int((~box).sum())
        n_orient += int((box & ~orient).sum())
        found_L, found_aim = [], []
        for k in np.flatnonzero(box & orient):
            rep = view_report(cell, L[k], **rules)
            if rep.ok:
                T_keep.append(T[k])
                reports.append(rep)
                found_L.append(L[k])
                found_aim.append(_aim_point(req, L[k], rep))
            else:
                tally[_category(rep.problems[0])] += 1
        if found_L:
            seeds = np.concatenate([seeds, found_L]) if r else np.array(found_L)
            aims = np.concatenate([aims, found_aim]) if r else np.array(found_aim)
    T = np.array(T_keep).reshape(-1, 4, 4)
    info = _information(req, T, reports) if len(T) >= 2 else np.zeros((len(T), 15, 15))
    return _Pool(T, reports, info, req.n_proposals, n_box, n_orient, tally)


def _split(n: int, k: int) -> list[int]:
    return [n // k + (1 if i < n % k else 0) for i in range(k)]


def candidate_targets(req: PlanRequest) -> np.ndarray:
    """(K, 4, 4) every proposed flange pose (base frame, mm) inside the limits whose scan sees
    the corner, also with the mount off by the request's margin: the pool generate_plan
    chooses from (it tests the margin only on the poses it picks)."""
    T = _pool(req).T_base_tool
    cells = _margin_cells(req)
    keep = [k for k, t in enumerate(T) if not cells or _margin_problem(req, cells, t) is None]
    return T[keep].copy()


def _shortfall(req: PlanRequest, pool: _Pool, found: int, n_margin: int) -> CalibrationError:
    vis = sum(pool.visibility.values())
    why = ", ".join(f"{w} ({n})" for w, n in pool.visibility.most_common(3))
    limit = f"{req.limits.max_rotation_deg:g} deg" if req.limits.reference_R is not None else "none"
    parts = [
        f"{pool.n_box} outside the workspace box",
        f"{pool.n_orientation} beyond the orientation limit ({limit})",
        f"{vis} whose scan does not show the corner" + (f" (most often: {why})" if why else ""),
    ]
    if n_margin:
        parts.append(
            f"{n_margin} that lose the corner with the mount {req.mount_margin_deg:g} deg / {req.mount_margin_mm:g} mm off"
        )
    return CalibrationError(
        f"plan: found only {found} of {req.n_poses} feasible targets among {pool.n_proposed} proposals around the "
        f"reference pose: " + "; ".join(parts) + ". Widen the workspace box or the orientation limit, check the "
        "reference pose sees the corner, or ask for fewer poses"
    )


# --- choosing ---------------------------------------------------------------------------------


def _marginal_logdet(A: np.ndarray) -> np.ndarray:
    """log det of the 6 x 6 marginal information (Schur complement) of (M, 15, 15) stacks:
    log det A - log det A_pp."""
    return np.linalg.slogdet(A)[1] - np.linalg.slogdet(A[:, 6:, 6:])[1]


def _worst_variance(A: np.ndarray) -> np.ndarray:
    """(M,) the largest variance of the six parameters of T_tool_lidar (rotations turned into
    lengths by LENGTH_MM: mm^2) for (M, 15, 15) information stacks (cellcal.joint order, mm)."""
    C = np.linalg.inv(A)
    var = np.diagonal(C, axis1=1, axis2=2)[:, :6]
    return np.max(var * _VARIANCE_SCALE, axis=1)


def _greedy(req: PlanRequest, pool: _Pool) -> tuple[list[int], list[float]]:
    """Indices into the pool of the chosen targets, in the order chosen, and each one's gain in
    log det of the 6 x 6 marginal information.

    The first D_OPTIMAL_PICKS maximise the log det (the volume of the confidence region: it
    needs no units and makes the first picks turn about different axes); the rest each lower
    the largest standard deviation most (rotations at LENGTH_MM), which is what the solver's
    trust limits test. A pick that loses the corner under the mount margin is dropped and the
    next best taken."""
    info = pool.information
    K = len(info)
    scale = np.maximum(info.diagonal(axis1=1, axis2=2).mean(axis=0), 1e-300)
    S = _PRIOR * np.diag(scale)
    current = float(_marginal_logdet(S[None])[0])
    free = np.ones(K, dtype=bool)
    cells = _margin_cells(req)
    chosen, gains, n_margin = [], [], 0
    while len(chosen) < req.n_poses:
        idx = np.flatnonzero(free)
        if idx.size == 0:
            raise _shortfall(req, pool, len(chosen), n_margin)
        A = S[None] + info[idx]
        logdet = _marginal_logdet(A)
        score = logdet if len(chosen) < D_OPTIMAL_PICKS else -_worst_variance(A)
        # A pick dropped for the mount margin leaves the others' scores as they were.
        for pos in np.argsort(-score, kind="stable"):
            k = int(idx[pos])
            free[k] = False
            if not cells or _margin_problem(req, cells, pool.T_base_tool[k]) is None:
                break
            n_margin += 1
        else:
            raise _shortfall(req, pool, len(chosen), n_margin)
        new = float(logdet[pos])
        chosen.append(k)
        gains.append(new - current)
        S = S + info[k]
        current = new
    return chosen, gains


def _order(ref: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Visiting order (N,) by nearest neighbour from the reference flange pose (4, 4): distance
    |dt| + ORDER_LEVER_MM_PER_RAD * turn angle."""
    left = list(range(len(T)))
    out = []
    cur = ref
    while left:
        dt = np.linalg.norm(T[left, :3, 3] - cur[:3, 3], axis=1)
        ang = np.linalg.norm(rotvecs(T[left, :3, :3] @ cur[:3, :3].T), axis=1)
        j = left.pop(int(np.argmin(dt + ORDER_LEVER_MM_PER_RAD * ang)))
        out.append(j)
        cur = T[j]
    return np.array(out, dtype=np.int64)


def _travel(ref: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """(flange travel mm, total turn deg) from the reference through every target in order."""
    path = np.concatenate([ref[None], T])
    dt = np.linalg.norm(np.diff(path[:, :3, 3], axis=0), axis=1)
    ang = np.linalg.norm(rotvecs(path[1:, :3, :3] @ np.swapaxes(path[:-1, :3, :3], 1, 2)), axis=1)
    return float(dt.sum()), float(np.degrees(ang.sum()))


# --- the plan ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Plan:
    """A pose plan.

    targets:           (N, 4, 4) flange poses T_base_tool, base frame, mm, in visiting order.
    points_per_face:   (N, 3) predicted beams on faces 0, 1, 2 of each target's scan.
    min_cos_incidence: (N,) smallest |cos incidence| of each target's plate beams.
    logdet_gain:       (N,) why each target was chosen: the gain in log det of the 6 x 6
                       information on T_tool_lidar it brought when the greedy choice took it.
    sd_rot_deg, sd_trans_mm: (3,) predicted standard deviations of T_tool_lidar (about / along
                       tool x, y, z) for the request's sigma_mm: the bound of cellcal.quality.
    condition_number:  of that bound's information (cellcal.quality.Uncertainty).
    warnings:          the bound's observability warnings (empty for a good plan).
    travel_mm, turn_deg: flange path length and summed turns from the reference through
                       every target in order (not back).
    duration_s:        travel_mm / speed_mm_s: motion time only (no settling, no scans).
    n_proposed, n_feasible: candidates proposed, and those inside the limits seeing the corner.
    request:           the PlanRequest it was made from.
    """

    targets: np.ndarray
    points_per_face: np.ndarray
    min_cos_incidence: np.ndarray
    logdet_gain: np.ndarray
    sd_rot_deg: np.ndarray
    sd_trans_mm: np.ndarray
    condition_number: float
    warnings: tuple[str, ...]
    travel_mm: float
    turn_deg: float
    duration_s: float
    n_proposed: int
    n_feasible: int
    request: PlanRequest = field(repr=False)

    def to_json(self) -> dict:
        cond = self.condition_number
        return {
            "format": FORMAT,
            "targets": [_pose_json(T) for T in self.targets],
            "points_per_face": self.points_per_face.tolist(),
            "min_cos_incidence": self.min_cos_incidence.tolist(),
            "logdet_gain": self.logdet_gain.tolist(),
            "sd_rot_deg": self.sd_rot_deg.tolist(),
            "sd_trans_mm": self.sd_trans_mm.tolist(),
            "condition_number": float(cond) if np.isfinite(cond) else None,
            "warnings": list(self.warnings),
            "travel_mm": self.travel_mm,
            "turn_deg": self.turn_deg,
            "duration_s": self.duration_s,
            "n_proposed": self.n_proposed,
            "n_feasible": self.n_feasible,
            "request": self.request.to_json(),
        }


def _pose_json(T: np.ndarray) -> dict:
    """A target as the matrix (what is read back) and, for people and PLCs, xyz_mm + quat_wxyz."""
    xyz, q = T_to_xyz_quat(T)
    return {"matrix": T.tolist(), "xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


def plan_from_json(d: dict | str) -> Plan:
    """A Plan from Plan.to_json() (a dict, or its JSON text)."""
    if isinstance(d, str):
        try:
            d = json.loads(d)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"plan: not JSON: {e}") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CalibrationError(f"plan: not a {FORMAT} object")
    try:
        cond = d["condition_number"]
        targets = np.array([t["matrix"] for t in d["targets"]], dtype=float).reshape(-1, 4, 4)
        return Plan(
            targets=targets,
            points_per_face=np.array(d["points_per_face"], dtype=np.int64).reshape(-1, 3),
            min_cos_incidence=np.array(d["min_cos_incidence"], dtype=float),
            logdet_gain=np.array(d["logdet_gain"], dtype=float),
            sd_rot_deg=np.array(d["sd_rot_deg"], dtype=float),
            sd_trans_mm=np.array(d["sd_trans_mm"], dtype=float),
            condition_number=float("inf") if cond is None else float(cond),
            warnings=tuple(d["warnings"]),
            travel_mm=float(d["travel_mm"]),
            turn_deg=float(d["turn_deg"]),
            duration_s=float(d["duration_s"]),
            n_proposed=int(d["n_proposed"]),
            n_feasible=int(d["n_feasible"]),
            request=PlanRequest.from_json(d["request"]),
        )
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, CalibrationError):
            raise
        raise CalibrationError(f"plan: bad field: {e}") from None


def _predicted(req: PlanRequest, obs: PlaneObservations) -> Uncertainty:
    return bound(obs, req.T_tool_lidar_nominal, req.planes_base(), req.sigma_mm)


def generate_plan(req: PlanRequest) -> Plan:
    """N = req.n_poses flange targets inside the limits, each seeing the corner (also with the
    mount off by the request's margin), chosen to maximise the log det of the information on
    T_tool_lidar and ordered for short travel. Deterministic for req.seed.

    Raises CalibrationError naming how many feasible targets were found and what limited them
    (box, orientation limit, visibility, mount margin), or a speed above the cap."""
    speed = req.limits.speed_problems(req.speed_mm_s)
    if speed:
        raise CalibrationError(f"plan: {speed[0]}")
    if req.n_poses < MIN_TARGETS:
        raise CalibrationError(f"plan: n_poses {req.n_poses} is below {MIN_TARGETS}: the estimator needs turns between poses")
    pool = _pool(req)
    if len(pool.T_base_tool) < req.n_poses:
        raise _shortfall(req, pool, len(pool.T_base_tool), 0)
    chosen, gains = _greedy(req, pool)
    order = _order(req.T_base_tool_ref, pool.T_base_tool[chosen])
    idx = np.array(chosen)[order]
    T = pool.T_base_tool[idx]
    reports = [pool.reports[k] for k in idx]
    bad = _plan_problems(req, T, list(range(len(T))))
    if bad:
        cap = (
            f"the orientation limit of {req.limits.max_rotation_deg:g} deg"
            if req.limits.reference_R is not None and req.limits.max_rotation_deg <= req.max_turn_deg
            else f"max_turn_deg {req.max_turn_deg:g}"
        )
        raise CalibrationError(
            f"plan: the best {len(T)} feasible targets do not make a usable plan: "
            + "; ".join(p.reason for p in bad)
            + f". The turns away from the reference are capped at {_turn_deg(req):g} deg by {cap}; "
            "allow larger turns or a larger workspace box"
        )
    unc = _predicted(req, _observations(req, T, reports))
    travel, turn = _travel(req.T_base_tool_ref, T)
    return Plan(
        targets=T,
        points_per_face=np.array([r.points_per_face for r in reports], dtype=np.int64),
        min_cos_incidence=np.array([r.min_cos_incidence for r in reports]),
        logdet_gain=np.array(gains)[order],
        sd_rot_deg=unc.sd_rot_deg,
        sd_trans_mm=unc.sd_trans_mm,
        condition_number=float(unc.condition_number),
        warnings=unc.warnings,
        travel_mm=travel,
        turn_deg=turn,
        duration_s=travel / req.speed_mm_s,
        n_proposed=pool.n_proposed,
        n_feasible=len(pool.T_base_tool),
        request=req,
    )


# --- checking ---------------------------------------------------------------------------------


def _axis_spread(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rms spread (3,) deg, descending, principal axes (3, 3) rows, base frame) of the targets'
    orientations about their chordal mean."""
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    R_mean = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    v = rotvecs(T[:, :3, :3] @ R_mean.T)
    _, s, axes = np.linalg.svd(v, full_matrices=False)
    s = np.r_[s, np.zeros(3 - s.size)]
    axes = np.vstack([axes, np.zeros((3 - axes.shape[0], 3))])
    # An axis has no sign: show each with its largest component positive.
    axes *= np.where(axes[np.arange(3), np.argmax(np.abs(axes), axis=1)] < 0, -1.0, 1.0)[:, None]
    return np.degrees(s / np.sqrt(len(T))), axes


def _plan_problems(req: PlanRequest, T: np.ndarray, seen: list[int]) -> list[TargetProblem]:
    out = []
    n = len(T)
    if n < MIN_TARGETS:
        out.append(TargetProblem(None, f"{n} targets: the estimator needs at least {MIN_TARGETS}"))
    if n >= 2:
        spread, axes = _axis_spread(T)
        k = int(np.sum(spread > MIN_AXIS_SPREAD_DEG))
        if k < 2:
            about = (
                "no axis"
                if k == 0
                else "one axis only, base ({:.2f}, {:.2f}, {:.2f}),".format(*(np.round(axes[0], 2) + 0.0))
            )
            out.append(
                TargetProblem(
                    None,
                    f"the targets turn about {about} by more than {MIN_AXIS_SPREAD_DEG:g} deg (rms spread "
                    f"{', '.join(f'{s:.1f}' for s in spread)} deg about the principal axes, need at least 2 axes): "
                    "the estimator is ill-conditioned; turn the tool about "
                    + ("at least two axes" if k == 0 else "a second axis"),
                )
            )
    if len(seen) >= 2:
        try:
            unc = _predicted(req, planned_observations(req, T[seen]))
        except CalibrationError as e:  # e.g. a face seen in one scan only
            out.append(TargetProblem(None, f"the targets that see the corner do not determine the calibration: {e}"))
        else:
            if not unc.condition_number <= CONDITION_LIMIT:
                advice = f": {unc.warnings[0]}" if unc.warnings else ""
                out.append(
                    TargetProblem(
                        None,
                        f"the estimator is ill-conditioned: condition number {unc.condition_number:.3g} "
                        f"(limit {CONDITION_LIMIT:g}){advice}",
                    )
                )
    return out


def check_plan(targets, req: PlanRequest) -> list[TargetProblem]:
    """Every reason the plan ``targets`` ((N, 4, 4) flange poses, base frame, mm) is rejected
    under ``req`` (its limits, speed, fixture and mount margin); empty: the plan may run.

    Per target: the limits it breaks (in the drivers' words), and what its nominal scan fails
    to show (missing faces, too few beams on a face, range, incidence), also with the mount off
    by the request's margin. For the plan: the speed, fewer than 3 targets, turns about fewer
    than 2 independent axes, an ill-conditioned estimator."""
    try:
        T = np.asarray(targets, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError("plan: targets must be an (N, 4, 4) array of numbers") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"plan: targets must be (N, 4, 4), got shape {T.shape}")
    out = [TargetProblem(None, p) for p in req.limits.speed_problems(req.speed_mm_s)]
    cell = req.cell()
    cells = _margin_cells(req)
    seen, rigid = [], []
    for k, t in enumerate(T):
        if not (np.all(np.isfinite(t)) and is_rigid(t)):
            out.append(TargetProblem(k, "is not a finite rigid 4 x 4 pose"))
            continue
        rigid.append(k)
        out += [TargetProblem(k, p) for p in req.limits.pose_problems(t)]
        rep = view_report(cell, _corner_lidar(req, t), **_rules(req))
        out += [TargetProblem(k, p) for p in rep.problems]
        if rep.ok:
            seen.append(k)
            margin = _margin_problem(req, cells, t) if cells else None
            if margin:
                out.append(TargetProblem(k, margin))
    return out + _plan_problems(req, T[rigid], [rigid.index(k) for k in seen])
