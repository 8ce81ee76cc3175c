"""The whole calibration of one campaign: features, corner poses, AX = XB, refinement.

``solve(campaign)`` is what the CLI, the service and scripts call. Scans that do not show the
feature, or whose corner pose disagrees with the rest, are skipped and reported, never fatal
unless too few remain.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .carlson import CarlsonIteration, refine_carlson
from .corner import FLOOR, WALL_XZ, WALL_YZ, corner_poses_planes, corner_readings, reading_parity
from .dataset import Campaign, read_campaign
from .errors import CalibrationError, FeatureError, UntrustedResultError
from .features import CornerFeature, FeatureParams
from .features.batch import extract_corners
from .features.fast import beam_trig
from .geometry import T_to_xyz_quat, consensus_pose, rotation_angles_deg
from .handeye import AXXB_METHODS, solve_axxb, solve_axzb
from .joint import fit_planes_tls, jacobian, range_residuals, robust_tail, solve_joint
from .labelling import resolve_labelling_arrays
from .observations import PlaneObservations
from .partial import INCONSISTENT, add_partial_scans, is_partial_candidate
from .quality import Uncertainty, fixed_point_uncertainty, uncertainty
from .refine import PaperIteration, check_iterations, refine_paper
from .validation import Validation, holdout_indices, validate

__all__ = [
    "CalibrationResult", "Extraction", "RejectedScan", "METHODS", "DEFAULT_ITERATIONS", "HANDEYE_METHODS", "solve", "extract",
    "start_estimate", "initial_estimate", "fixture_aware_estimate", "TrustLimits", "check_trust",
]

METHODS = ("joint", "paper", "carlson", "handeye")
# Iteration limit of each method when none is given: joint converges in 3-5; the paper's
# refinement uses 10 (its own setting) and is within a third of a sd of its fixed point by then;
# Carlson's alternation contracts by only ~0.85-0.9 per iteration and needs 60-120.
DEFAULT_ITERATIONS = {"joint": 10, "paper": 10, "carlson": 200, "handeye": 0}
LOSSES = ("auto", "linear", "huber")
# loss="auto": the joint solve is redone with the Huber loss when more than this fraction of the
# linear solve's range residuals lie beyond AUTO_TAIL_SD robust sd (cellcal.joint.robust_tail).
# Gaussian noise puts 6.3e-5 there (0.6 of 10,000 points), uniform noise none: 1e-3 is 16 times
# the Gaussian share, so clean data stay linear, while 5 % of returns read 5-8 mm long (multipath
# under 2 mm noise) put ~2 % there.
AUTO_TAIL_SD = 4.0
AUTO_TAIL_FRACTION = 1e-3
MIN_SCANS = 3
# A scan whose corner pose, mapped to the base with the AX = XB estimate, is this far from the
# consensus fixture pose is not the same fixture reading as the others (wrong segments, a
# reading the labelling could not settle, a bumped fixture).
OUTLIER_ROT_DEG = 10.0
OUTLIER_TRANS_MM = 100.0
# An iterated estimate this many of its standard deviations (on some axis) short of its
# iteration's fixed point carries an error from the start that its covariance does not
# describe; a bias of 1/3 sd lowers the 1-sd coverage of a Gaussian error from 68.3 to 65.6 %,
# less than the binomial sd (3.3 %) of a 200-campaign coverage check.
MAX_REMAINDER_SD = 1.0 / 3.0
# (6,) rad, mm: what double precision resolves of a remainder; noise-free data have sd ~0 too.
_RESOLUTION = np.r_[np.full(3, 1e-9), np.full(3, 1e-6)]
# Why the hand-eye-only estimate carries no uncertainty: its error comes from the per-scan
# corner poses (line fits, the fixture's true angles, errors in the variables of AX = XB), which
# the range-noise information does not describe; on simulated 30-pose campaigns its error was a
# median 7-10 times that information's sd on each axis, whatever the start (mean Mahalanobis
# d^2 1,500-7,700 instead of 6; benchmarks/bench_coverage.py).
HANDEYE_NOTE = (
    "the hand-eye-only estimate has no honest uncertainty: its error comes from the corner poses' "
    "biases, which no range-noise covariance describes (measured 7-10x larger than one); "
    "use method joint, paper or carlson"
)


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
    uncertainty: the covariance of T_tool_lidar (cellcal.quality.Uncertainty): for joint from
    its range information, for paper and carlson by the delta method at their iteration's fixed
    point; None for handeye, with uncertainty_note saying why (such a result is never trusted).
    loss: the loss solved with, and for loss="auto" why, e.g. "huber (auto: 2.1 % of points
    beyond 4 sd)".
    scans_used: the scans whose corner entered (the start, the consistency check, validation).
    scans_partial: sample indices of scans rejected as corner readings (two faces, nearly
    parallel lines, too few lines: they stay in scans_rejected with that reason) whose face
    points entered the joint solve (cellcal.partial); partial_points: how many points they gave.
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
    validation: Validation | None = None
    uncertainty: Uncertainty | None = None
    sigma_hat_mm: float | None = None
    extras: dict = field(default_factory=dict)
    uncertainty_note: str | None = None
    loss: str = "linear"
    scans_partial: tuple[int, ...] = ()
    partial_points: int = 0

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
            "loss": self.loss,
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "scans_used": len(self.scans_used),
            "scans_used_indices": list(self.scans_used),
            "scans_rejected": [{"index": r.index, "reason": r.reason} for r in self.scans_rejected],
            "scans_partial": list(self.scans_partial),
            "partial_points": int(self.partial_points),
            "T_tool_lidar_initial": {"xyz_mm": xyz0.tolist(), "quat_wxyz": q0.tolist()},
            "rms_mm": self.rms_mm,
            "plane_angles_deg": self.plane_angles_deg(),
        }
        if self.validation is not None:
            out["validation"] = self.validation.to_json()
        if self.sigma_hat_mm is not None:
            out["sigma_hat_mm"] = float(self.sigma_hat_mm)
        if self.uncertainty is None and self.uncertainty_note is not None:
            out["uncertainty"] = None
            out["uncertainty_note"] = self.uncertainty_note
        if self.uncertainty is not None:
            u = self.uncertainty
            out["uncertainty"] = {
                "sd_rot_deg": u.sd_rot_deg.tolist(),
                "sd_trans_mm": u.sd_trans_mm.tolist(),
                "covariance": _finite_or_none(u.covariance),
                "correlation": _finite_or_none(u.correlation),
                "condition_number": float(u.condition_number) if np.isfinite(u.condition_number) else None,
                "warnings": list(u.warnings),
                "basis": u.basis,
                **({} if u.remainder is None else {
                    "fixed_point_remainder": _finite_or_none(u.remainder[None])[0],
                    "contraction": float(u.contraction),
                }),
                "frame": "rotation about tool x, y, z (rad), translation along tool x, y, z (mm)",
            }
        out.update(self.extras)
        return out


def _finite_or_none(a: np.ndarray) -> list:
    return [[float(v) if np.isfinite(v) else None for v in row] for row in np.asarray(a)]


@dataclass(frozen=True)
class TrustLimits:
    """A result is returned only if its standard deviations are within these limits (every
    axis) and the data determine every parameter; otherwise solve raises UntrustedResultError.
    The defaults are an order of magnitude above what 20 or more good poses give."""

    max_sd_rot_deg: float = 0.05
    max_sd_trans_mm: float = 0.5


@dataclass(frozen=True, eq=False)
class Extraction:
    """Everything the scans of a campaign give before any fitting of T_tool_lidar.

    obs:            labelled points of every usable scan, faces read consistently (N scans).
    sample_index:   (N,) the campaign sample index of each scan.
    T_lidar_corner: (N, 4, 4) closed-form corner pose of each scan under the chosen reading, mm.
    lines_by_face:  (N, 3, 2, 2) per scan and face: line point and unit direction, lidar frame.
    rejected:       scans left out, with the reason.
    T_tool_lidar_handeye: (4, 4) the hand-eye estimate from all N scans (the consistency
                    check's last one), mm.
    """

    obs: PlaneObservations
    sample_index: np.ndarray
    T_lidar_corner: np.ndarray
    lines_by_face: np.ndarray
    rejected: tuple[RejectedScan, ...]
    T_tool_lidar_handeye: np.ndarray | None = None


# Scans whose features are extracted together between two progress reports.
_FEATURE_BATCH = 512


def extract(
    campaign: Campaign,
    feature_params: FeatureParams | None = None,
    handeye_method: str = "shah",
    progress: Callable[[str, int, int], None] | None = None,
) -> Extraction:
    """Features, per-scan corner poses, one consistent face reading, and the consistency check
    (every scan must see the fixture at one place in the base frame)."""
    kind = campaign.fixture_kind
    rejected: list[RejectedScan] = []
    kept: list[int] = []
    feats: list[CornerFeature] = []
    samples = campaign.samples
    for a in range(0, len(samples), _FEATURE_BATCH):
        part = samples[a : a + _FEATURE_BATCH]
        got = extract_corners([s.scan for s in part], kind, [s.index for s in part], feature_params)
        for n, s, f in zip(range(a, a + len(part)), part, got):
            if isinstance(f, FeatureError):
                rejected.append(RejectedScan(s.index, f.reason))
                continue
            kept.append(n)
            feats.append(f)
            if progress:
                progress("features", n + 1, len(samples))
    beams = _Beams.of(feats, [samples[n].scan for n in kept])
    sums, counts = beams.line_sums()
    line_pd = np.array([[(l.point_mm, l.direction) for l in f.lines] for f in feats]).reshape(-1, 3, 2, 2)
    readings, T_cand, reasons = corner_readings(line_pd[:, :, 0], line_pd[:, :, 1], sums, counts, kind)
    rejected += [RejectedScan(samples[kept[k]].index, why) for k, why in enumerate(reasons) if why]
    ok = [k for k, why in enumerate(reasons) if not why]
    kept = [kept[k] for k in ok]
    if len(kept) < MIN_SCANS:
        raise CalibrationError(
            f"only {len(kept)} of {len(samples)} scans show the corner (need {MIN_SCANS}): "
            + "; ".join(f"scan {r.index}: {r.reason}" for r in sorted(rejected, key=lambda r: r.index)[:5])
        )
    T_base_tool = np.array([samples[n].T_base_tool for n in kept])
    labels = resolve_labelling_arrays(T_base_tool, T_cand[ok], [reading_parity(f) for f in readings])
    chosen_faces = np.array(readings, dtype=np.int64)[labels.choice]  # (K, 3): face of each line
    T_lidar_corner = T_cand[ok, labels.choice]

    good = _consistent_scans(T_base_tool, T_lidar_corner, handeye_method)
    for k in np.flatnonzero(~good.mask):
        rejected.append(
            RejectedScan(
                samples[kept[k]].index,
                f"{INCONSISTENT} with the other scans by {good.d_rot[k]:.2f} deg / {good.d_t[k]:.1f} mm",
            )
        )
    use = np.flatnonzero(good.mask)

    face_of_line = chosen_faces[use]
    obs = beams.observations(T_base_tool[use], [ok[k] for k in use], face_of_line)
    lines_by_face = np.zeros((use.size, 3, 2, 2))
    lines_by_face[np.arange(use.size)[:, None], face_of_line] = line_pd[[ok[k] for k in use]]
    return Extraction(
        obs=obs,
        sample_index=np.array([samples[kept[k]].index for k in use]),
        T_lidar_corner=T_lidar_corner[use],
        lines_by_face=lines_by_face,
        rejected=tuple(sorted(rejected, key=lambda r: r.index)),
        T_tool_lidar_handeye=good.X,
    )


@dataclass(frozen=True, eq=False)
class _Beams:
    """The labelled beams of many scans, concatenated so that per-line sums and the
    observations are a few array operations instead of several per scan.

    scan: (B,) position of each beam's scan in the feature list; line: (B,) its line (0..2);
    xy: (B, 2) its point and ray: (B, 2) its unit direction, lidar frame (mm)."""

    n_scans: int
    scan: np.ndarray
    line: np.ndarray
    xy: np.ndarray
    ray: np.ndarray

    @classmethod
    def of(cls, feats: list[CornerFeature], scans: list) -> _Beams:
        if not feats:
            return cls(0, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2)))
        # Per scan its labelled beams only (take() with indices is several times faster than a
        # mask): the arrays are as long as the points, not as all the beams of all the scans.
        ons = [(f.labels >= 0).nonzero()[0] for f in feats]
        scan = np.repeat(np.arange(len(feats)), [o.size for o in ons])
        line = np.concatenate([f.labels.take(o) for f, o in zip(feats, ons)])
        geometry = {(float(s.start_angle_rad), float(s.step_rad), s.n_beams) for s in scans}
        if len(geometry) == 1:
            # One beam table for all scans, with the values Scan.points_xy and Scan.directions give.
            cos, sin = beam_trig(*geometry.pop())
            beam = np.concatenate(ons)
            ray = np.stack([cos.take(beam), sin.take(beam)], axis=1)
            r = np.concatenate([s.ranges_mm.take(o) for s, o in zip(scans, ons)])
            return cls(len(feats), scan, line, ray * r[:, None], ray)
        return cls(
            len(feats),
            scan,
            line,
            np.concatenate([s.points_xy().take(o, axis=0) for s, o in zip(scans, ons)]),
            np.concatenate([s.directions().take(o, axis=0) for s, o in zip(scans, ons)]),
        )

    def line_sums(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_scans, 3, 2) sum (mm) and (n_scans, 3) number of the points on each scan's lines."""
        bins = 3 * self.scan + self.line
        size = 3 * self.n_scans
        sums = np.stack([np.bincount(bins, self.xy[:, j], size) for j in range(2)], axis=1)
        return sums.reshape(-1, 3, 2), np.bincount(bins, minlength=size).astype(float).reshape(-1, 3)

    def observations(self, T_base_tool: np.ndarray, scans: list[int], face_of_line: np.ndarray) -> PlaneObservations:
        """The PlaneObservations of the given scans (positions into the feature list, in order),
        renumbered 0..len(scans)-1, each line labelled with its face (face_of_line (len, 3))."""
        new = np.full(self.n_scans, -1, dtype=np.int64)
        new[np.asarray(scans, dtype=np.int64)] = np.arange(len(scans))
        k = new[self.scan]
        if np.all(k >= 0):
            return PlaneObservations(T_base_tool, k, face_of_line[k, self.line], self.xy, self.ray)
        keep = np.flatnonzero(k >= 0)
        k = k.take(keep)
        return PlaneObservations(
            T_base_tool, k, face_of_line[k, self.line.take(keep)], self.xy.take(keep, axis=0), self.ray.take(keep, axis=0)
        )


@dataclass(frozen=True)
class _Consistency:
    mask: np.ndarray
    d_rot: np.ndarray
    d_t: np.ndarray
    X: np.ndarray  # the hand-eye estimate from the scans in mask


def _consistent_scans(T_base_tool, T_lidar_corner, handeye_method) -> _Consistency:
    """Scans whose fixture pose in the base frame agrees with the consensus (iterated: the
    hand-eye estimate is redone without the outliers)."""
    good = np.ones(len(T_base_tool), dtype=bool)
    for _ in range(3):
        X = initial_estimate(T_base_tool[good], T_lidar_corner[good], handeye_method)
        T_base_corner = T_base_tool @ X @ T_lidar_corner
        ref = consensus_pose(T_base_corner[good])
        d_rot = rotation_angles_deg(ref[:3, :3].T @ T_base_corner[:, :3, :3])
        d_t = np.linalg.norm(T_base_corner[:, :3, 3] - ref[:3, 3], axis=1)
        new_good = (d_rot < OUTLIER_ROT_DEG) & (d_t < OUTLIER_TRANS_MM)
        if new_good.sum() < MIN_SCANS:
            raise CalibrationError(
                f"the corner poses of the {len(T_base_tool)} scans do not agree on one fixture pose "
                f"(only {int(new_good.sum())} within {OUTLIER_ROT_DEG} deg / {OUTLIER_TRANS_MM} mm)"
            )
        if np.array_equal(new_good, good):
            break
        good = new_good
        X = None
    if X is None:
        X = initial_estimate(T_base_tool[good], T_lidar_corner[good], handeye_method)
    return _Consistency(good, d_rot, d_t, X)


def start_estimate(ex: Extraction, scans=None, handeye_method: str = "shah", fixture_aware: bool = True) -> np.ndarray:
    """The refinement's start T_tool_lidar (4, 4, mm) from the given scans (positions into ex;
    all by default): the hand-eye solve of their corner poses, then (fixture_aware) the same
    redone with corner poses re-solved against the fitted face normals."""
    scans = np.arange(ex.obs.n_scans) if scans is None else np.asarray(scans)
    obs = _subset(ex.obs, scans)
    if ex.T_tool_lidar_handeye is not None and scans.size == ex.obs.n_scans:
        X = ex.T_tool_lidar_handeye  # the consistency check solved exactly this already
    else:
        X = initial_estimate(obs.T_base_tool, ex.T_lidar_corner[scans], handeye_method)
    if fixture_aware:
        X = fixture_aware_estimate(
            obs, X, ex.T_lidar_corner[scans], ex.lines_by_face[scans], handeye_method,
            scan_ids=[int(i) for i in ex.sample_index[scans]],
        )
    return X


def _subset(obs: PlaneObservations, scans: np.ndarray) -> PlaneObservations:
    """obs.subset(scans), without the copy when scans are all of obs's scans in order."""
    if np.array_equal(scans, np.arange(obs.n_scans)):
        return obs
    return obs.subset(scans)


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
        T_base_corner = consensus_pose(T_base_tool @ X @ T_lc)
        m = fixture_normals_corner(obs, X, T_base_corner)
        T_lc = corner_poses_planes(lines_by_face, m, T_lc, scans=ids)
        # The same poses' motion was checked by the first estimate.
        X = initial_estimate(T_base_tool, T_lc, handeye_method, check=False)
    return X


HANDEYE_METHODS = (*AXXB_METHODS, "shah")


def initial_estimate(
    T_base_tool: np.ndarray, T_lidar_corner: np.ndarray, method: str = "shah", *, check: bool = True
) -> np.ndarray:
    """T_tool_lidar (4, 4, mm) from flange poses and per-scan corner poses (both (N, 4, 4)).

    "tsai", "park", "daniilidis": AX = XB over all pose pairs; "shah": robot-world AX = ZB from
    the absolute poses, which also estimates the fixture pose and, with the vertex error
    entering directly, gives the best translation of the four in the simulated cell. check:
    test the motion for degeneracy (shah only may skip it, for poses just checked).
    """
    if method == "shah":
        return solve_axzb(T_base_tool, T_lidar_corner, method="shah", check=check)[0]
    if method in AXXB_METHODS:
        return solve_axxb(T_base_tool, T_lidar_corner, method=method)
    raise ValueError(f"unknown hand-eye method {method!r}: choose one of {', '.join(HANDEYE_METHODS)}")


def solve(
    source: str | Path | Campaign,
    method: str = "joint",
    iterations: int | None = None,
    *,
    loss: str = "auto",
    trust: TrustLimits | None = TrustLimits(),
    handeye_method: str = "shah",
    holdout: int = 0,
    fixture_aware: bool | None = None,
    tol_rot_rad: float = 1e-12,
    tol_trans_mm: float = 1e-9,
    feature_params: FeatureParams | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> CalibrationResult:
    """Calibrate T_tool_lidar from a campaign directory (or an already read Campaign).

    method: "joint" (default: corner + hand-eye start, then one Gauss-Newton / Levenberg-Marquardt
    over T_tool_lidar and the three planes with range residuals, cellcal.joint), "paper"
    (the same start, then the paper's three-stage refinement), "carlson" (the same
    start, then Carlson et al.'s alternation of PCA planes and a relaxed linear pose solve, the
    paper's comparator) or "handeye" (corner + hand-eye only). iterations: refinement iteration limit (None: the method's DEFAULT_ITERATIONS); the refinement stops
    earlier once an iteration changes the rotation by less than tol_rot_rad and the translation
    by less than tol_trans_mm. holdout: number of usable scans, spread over the campaign, kept
    out of the solve and used to validate it (result.validation). fixture_aware: redo the start
    against the fitted face normals (see fixture_aware_estimate); by default on for the
    alternating methods, whose result after a few iterations depends on the start, and off for
    joint, whose optimum does not (measured identical to 1e-8 deg / 3e-7 mm; it takes ~0.4 more
    iterations). progress(stage, done, total)
    is called as work proceeds. loss: "auto" (default: joint solves linear, then again with
    Huber when more than AUTO_TAIL_FRACTION of its residuals lie beyond AUTO_TAIL_SD robust sd;
    the other methods have no robust loss and solve linear), "linear" or "huber" (joint only:
    robust to outlier points); result.loss says which was used and, for auto, why. trust: limits on the result's standard deviations; None returns any result.
    Joint only: scans rejected for want of a corner (two faces, nearly parallel lines) give
    their face points to a second joint solve from the full scans' one (cellcal.partial; result
    .scans_partial, .partial_points), and loss="auto" judges all points; holdout scans are full.
    Every result carries its validation and, except handeye's, its uncertainty (the covariance of
    that method's estimator, scaled by the residual variance, with observability warnings);
    a result without an honest uncertainty is never trusted.
    Raises CalibrationError (a ValueError) when the campaign cannot be calibrated, naming why,
    and UntrustedResultError (a CalibrationError) when the result is not to be trusted.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")
    if iterations is None:
        iterations = DEFAULT_ITERATIONS[method]
    iterations = check_iterations(iterations)
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}: choose one of {', '.join(LOSSES)}")
    if loss == "huber" and method != "joint":
        raise ValueError(f"loss {loss!r} is the joint estimator's; method {method!r} has no robust loss")
    if handeye_method not in HANDEYE_METHODS:
        raise ValueError(f"unknown hand-eye method {handeye_method!r}: choose one of {', '.join(HANDEYE_METHODS)}")
    campaign = source if isinstance(source, Campaign) else read_campaign(source)
    ex = extract(campaign, feature_params, handeye_method, progress)
    n = ex.obs.n_scans
    test = holdout_indices(n, holdout)
    train = np.setdiff1d(np.arange(n), test)
    used = tuple(int(i) for i in ex.sample_index[train])
    if fixture_aware is None:
        fixture_aware = method != "joint"
    X0 = start_estimate(ex, train, handeye_method, fixture_aware)
    common = dict(
        method=method, scans_used=used, scans_rejected=ex.rejected, T_tool_lidar_initial=X0,
        handeye_method=handeye_method,
    )
    obs = _subset(ex.obs, train)
    cb = (lambda k, T: progress("refine", k, iterations)) if progress else None
    used_loss = "linear" if loss == "auto" else loss
    partial = None
    if method == "joint":
        j = solve_joint(obs, X0, loss=used_loss, iterations=iterations, callback=cb)
        solved = obs
        if iterations > 0:
            j, partial = add_partial_scans(obs, _partial_candidates(campaign, ex), j, loss=used_loss,
                                           iterations=iterations)
            solved = partial.obs
        if loss == "auto":
            j, used_loss = _auto_loss(solved, j, iterations)
        X, planes, n_it, conv, hist = j.T_tool_lidar, j.planes, j.iterations, j.converged, j.history
        unc, sigma = uncertainty(j), j.sigma_hat_mm
    else:
        if method == "handeye":
            X, planes, n_it, conv, hist = X0, fit_planes_tls(obs, X0), 0, True, (X0,)
        else:
            refine = refine_carlson if method == "carlson" else refine_paper
            r = refine(obs, X0, iterations=iterations, tol_rot_rad=tol_rot_rad, tol_trans_mm=tol_trans_mm, callback=cb)
            X, planes, n_it, conv, hist = r.T_tool_lidar, r.planes, r.iterations, r.converged, r.history
        res = range_residuals(obs, X, planes)
        sigma = float(np.sqrt(np.sum(res**2) / max(1, res.size - 15)))
        unc = None
        if method != "handeye":
            # The range information's covariance is the joint least squares', not this
            # iteration's: its own comes from the delta method at its fixed point.
            J = jacobian(obs, X, planes)
            step = (CarlsonIteration if method == "carlson" else PaperIteration)(obs)
            unc = fixed_point_uncertainty(step, step.n_readings, X, J.T @ J, sigma)
    val = validate(ex.obs, ex.sample_index, test, X, planes)
    result = CalibrationResult(
        T_tool_lidar=X, iterations=n_it, converged=conv, planes=planes, rms_mm=_rms(obs, val, used), history=hist,
        validation=val, uncertainty=unc, sigma_hat_mm=sigma, uncertainty_note=HANDEYE_NOTE if unc is None else None,
        loss=used_loss, **common,
        **({} if partial is None else {"scans_partial": partial.sample_index, "partial_points": partial.n_points}),
    )
    if trust is not None:
        check_trust(result, trust)
    return result


def _partial_candidates(campaign: Campaign, ex: Extraction) -> list:
    """The samples rejected for want of a corner (two faces, nearly parallel lines, too few
    lines...), not those whose corner pose disagrees with the others (their flange pose is
    suspect) nor those with too few returns (cellcal.partial.is_partial_candidate)."""
    why = {r.index: r.reason for r in ex.rejected}
    return [s for s in campaign.samples if s.index in why and is_partial_candidate(s.scan, why[s.index])]


def _auto_loss(obs: PlaneObservations, linear, iterations: int):
    """(JointResult, loss text) for loss="auto" from the linear joint solve: that one when its
    residuals have no heavy tail, else the Huber solve started from it (history and iteration
    count then run on from the linear solve's)."""
    tail, _ = robust_tail(linear.residuals_mm, AUTO_TAIL_SD)
    why = f"auto: {100.0 * tail:.2g} % of points beyond {AUTO_TAIL_SD:g} sd"
    if not tail > AUTO_TAIL_FRACTION:
        return linear, f"linear ({why})"
    h = solve_joint(obs, linear.T_tool_lidar, linear.planes, loss="huber", iterations=iterations)
    h = replace(h, iterations=linear.iterations + h.iterations, history=linear.history + h.history[1:])
    return h, f"huber ({why})"


def check_trust(result: CalibrationResult, trust: TrustLimits) -> None:
    """Raise UntrustedResultError (holding result) naming every reason result is not to be
    trusted under trust's limits (sd per axis, undetermined parameters, no uncertainty, an
    iteration that does not contract or stopped short of its fixed point)."""
    u = result.uncertainty
    problems = []
    if u is None:
        problems.append(f"no uncertainty was computed: {result.uncertainty_note or 'none given'}")
    elif u.contraction is not None and not u.contraction < 1.0:
        problems.append(
            f"the {result.method} iteration does not converge at its result (contraction {u.contraction:.3g} >= 1), "
            "so its uncertainty cannot be computed"
        )
    elif np.any(~np.isfinite(u.sd_rot_deg)) or np.any(~np.isfinite(u.sd_trans_mm)):
        problems.append("the scans do not determine every parameter")
    elif u.remainder is not None and np.any(np.abs(u.remainder) > MAX_REMAINDER_SD * np.sqrt(np.diag(u.covariance)) + _RESOLUTION):
        far = float(np.max(np.abs(u.remainder) / np.sqrt(np.diag(u.covariance))))
        problems.append(
            f"the {result.method} iteration stopped after {result.iterations} iterations {far:.2g} sd short of its "
            f"fixed point (more than {MAX_REMAINDER_SD:.2g} sd): the result still depends on the hand-eye start, whose "
            "error the uncertainty does not cover; allow more iterations or use method joint"
        )
    else:
        if u.sd_rot_deg.max() > trust.max_sd_rot_deg:
            problems.append(f"rotation sd {u.sd_rot_deg.max():.3f} deg > {trust.max_sd_rot_deg:g} deg")
        if u.sd_trans_mm.max() > trust.max_sd_trans_mm:
            problems.append(f"translation sd {u.sd_trans_mm.max():.3f} mm > {trust.max_sd_trans_mm:g} mm")
    if problems:
        advice = f" ({u.warnings[0]})" if u is not None and u.warnings else ""
        raise UntrustedResultError(
            f"calibration not trusted from {len(result.scans_used)} scans: " + "; ".join(problems) + advice, result
        )


def _rms(obs: PlaneObservations, val: Validation, used: tuple[int, ...]) -> float:
    """RMS point-to-plane distance (mm) over the solved scans' points, from the per-scan RMS."""
    counts = np.bincount(obs.scan, minlength=obs.n_scans)
    r = np.array([val.scan_rms_mm[i] for i in used])
    return float(np.sqrt(np.sum(r**2 * counts) / counts.sum()))