"""Does one sample agree with its pose and with the rest of its campaign?

A stop-and-scan sample pairs a flange pose T_base_tool with a scan. If the scan was really taken
at that pose, its corner pose T_lidar_corner (the closed form of cellcal.corner) maps, through
the mount T_tool_lidar, to the one place where the fixture stands:

    T_base_corner = T_base_tool @ T_tool_lidar @ T_lidar_corner    (base frame, mm)

A scan of another pose (a stale view: the previous target's scan paired with this pose) implies
the fixture somewhere else, by about the motion between the two poses at the corner.
:class:`FixtureConsistency` keeps the samples accepted so far and checks each new one against
them, before it is stored:

- the mount is the plan's CAD one (``T_tool_lidar_mount``) until ``min_fit`` samples are
  accepted, then the hand-eye estimate (cellcal.calibrate.initial_estimate, Shah's AX = ZB) of
  the accepted samples, redone after each one;
- the campaign's fixture pose is the robust consensus of the accepted samples' implied poses
  once there are ``min_reference`` of them; before that the configured (nominal) fixture pose
  with a loose bound, or nothing (the first samples are then accepted unchecked);
- the bound depends on what the comparison rests on (:data:`CAD_BOUND`, :data:`FITTED_BOUND`,
  :data:`NOMINAL_BOUND`); a sample whose implied fixture pose is further off is refused, with
  the distance in mm and deg.

Without a CAD mount the first ``min_fit`` samples are accepted unchecked and their face readings
are settled together (cellcal.labelling) when the mount is first fitted.

A second, more direct test, :func:`repeated_view`: a scan that repeats an earlier pose's scan
beam by beam although the robot has moved since is that pose's view, whatever it implies. It
catches the stale views that the fixture-pose bound lets through (a neighbouring target of a
travel-ordered plan whose view implies a fixture pose within the bound). On 20 plans of the
simulated cell (cellcal.plan, 30 targets ordered for short travel, the settings of api.simcell,
the paper's fixture errors, 2 mm noise, median of 5 scans): the fixture-pose check alone let
26 of 580 previous-target views through, both checks none; neither refused any of the 600
good samples.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .calibrate import initial_estimate
from .corner import corner_readings, labellings, reading_parity
from .errors import CalibrationError, DegenerateScanError
from .features import CornerFeature
from .fixture import FixtureKind
from .geometry import consensus_pose, is_rigid, rotation_angles_deg, rotation_error_deg
from .labelling import resolve_labelling_arrays
from .scan import Scan

__all__ = ["Bound", "CAD_BOUND", "FITTED_BOUND", "NOMINAL_BOUND", "FixtureConsistency", "Verdict",
           "corner_pose_candidates", "repeated_view", "same_view_fraction"]


@dataclass(frozen=True)
class Bound:
    """How far an implied fixture pose may be from the campaign's: rot_deg (deg), trans_mm (mm)."""

    rot_deg: float
    trans_mm: float

    def __post_init__(self):
        if not (self.rot_deg > 0 and self.trans_mm > 0):
            raise ValueError(f"consistency bound {self.rot_deg} deg / {self.trans_mm} mm must be positive")

    def holds(self, d_rot_deg: float, d_trans_mm: float) -> bool:
        return d_rot_deg <= self.rot_deg and d_trans_mm <= self.trans_mm


# Measured with cellcal.sim over 40 campaigns of 30 poses (tests/cellcal/test_consistency.py):
# the paper's fixture errors, 2 mm uniform range noise, one scan or the median of five, the CAD
# mount off by 1.5 deg and 5 mm (the plan's mount margin). The closed-form pose of one scan is
# noisy in rotation (good samples up to 10.7 deg off, 99 % within 7.5 deg) and, through the CAD
# mount, in translation (up to 85 mm; 20 mm p99 / 31 mm max once the mount is fitted). No good
# sample was refused with these bounds; of the stale views (the previous pose's scan with this
# pose, median 34 deg / 560 mm off) 0.3 % (CAD) and 0.14 % (fitted) passed: consecutive poses
# so alike that their views nearly agree.
CAD_BOUND = Bound(rot_deg=12.0, trans_mm=100.0)
FITTED_BOUND = Bound(rot_deg=12.0, trans_mm=40.0)
# Against the configured fixture pose alone (a taught pose may be off by some centimetres).
NOMINAL_BOUND = Bound(rot_deg=12.0, trans_mm=100.0)


def corner_pose_candidates(scan: Scan, feature: CornerFeature, scan_id="?") -> np.ndarray:
    """(C, 4, 4) the corner pose T_lidar_corner (lidar frame, mm) of every admissible reading of
    the faces of one scan whose corner ``feature`` (cellcal.features.extract_corner) was found.
    Raises DegenerateScanError (naming ``scan_id``) when the lines give no pose."""
    points = np.array([[l.point_mm for l in feature.lines]], dtype=float)
    dirs = np.array([[l.direction for l in feature.lines]], dtype=float)
    pts = [feature.points(scan, k) for k in range(3)]
    sums = np.array([[p.sum(axis=0) if len(p) else np.zeros(2) for p in pts]], dtype=float)
    counts = np.array([[len(p) for p in pts]], dtype=float)
    _, T, reasons = corner_readings(points, dirs, sums, counts, feature.kind)
    if reasons[0]:
        raise DegenerateScanError(scan_id, reasons[0])
    return T[0]


@dataclass(frozen=True, eq=False)
class Verdict:
    """The check of one sample. ok: it may be stored. basis: what it was compared with
    ("unchecked", "nominal fixture", "CAD mount", "fitted mount"). d_rot_deg / d_trans_mm: its
    implied fixture pose's distance from the campaign's (deg, mm; None when unchecked). bound:
    the Bound applied. reading: index of the face reading chosen (nearest the campaign's).
    reason: why it was refused (None when ok)."""

    ok: bool
    basis: str
    d_rot_deg: float | None
    d_trans_mm: float | None
    bound: Bound | None
    reading: int
    reason: str | None = None

    def to_json(self) -> dict:
        out = {"basis": self.basis, "reading": self.reading}
        if self.d_rot_deg is not None:
            out.update(d_rot_deg=round(self.d_rot_deg, 4), d_trans_mm=round(self.d_trans_mm, 3))
        if self.bound is not None:
            out.update(bound_deg=self.bound.rot_deg, bound_mm=self.bound.trans_mm)
        return out


def _rigid(T, name: str) -> np.ndarray | None:
    if T is None:
        return None
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not is_rigid(T):
        raise CalibrationError(f"consistency: {name} is not a (4, 4) rigid transform")
    return T


class FixtureConsistency:
    """The per-sample check of one campaign (module docstring).

    kind: the FixtureKind (or its name, FixtureKind.parse). T_tool_lidar_mount: the CAD mount (4, 4, mm) or None.
    T_base_corner_nominal: the configured fixture pose (4, 4, base frame, mm) or None.
    min_reference: accepted samples before their consensus is the campaign's fixture pose.
    min_fit: accepted samples before the mount is fitted by hand-eye (needs >= 3).
    """

    def __init__(self, kind: FixtureKind | str, T_tool_lidar_mount=None, T_base_corner_nominal=None, *,
                 min_reference: int = 3, min_fit: int = 12, cad_bound: Bound = CAD_BOUND,
                 fitted_bound: Bound = FITTED_BOUND, nominal_bound: Bound = NOMINAL_BOUND):
        if int(min_reference) < 1 or int(min_fit) < 3:
            raise ValueError(f"consistency: min_reference {min_reference} must be >= 1 and min_fit {min_fit} >= 3")
        self.kind = FixtureKind.parse(kind)
        self.mount = _rigid(T_tool_lidar_mount, "the CAD mount T_tool_lidar")
        self.nominal = _rigid(T_base_corner_nominal, "the nominal fixture pose T_base_corner")
        self.min_reference = int(min_reference)
        self.min_fit = int(min_fit)
        self.cad_bound, self.fitted_bound, self.nominal_bound = cad_bound, fitted_bound, nominal_bound
        self._poses: list[np.ndarray] = []  # accepted T_base_tool
        self._candidates: list[np.ndarray] = []  # accepted (C, 4, 4) candidate corner poses
        self._reading: list[int | None] = []  # chosen reading per accepted sample (None: not yet)
        self._parity: np.ndarray | None = None
        self.X: np.ndarray | None = self.mount  # the mount the check uses now
        self.fitted = False
        self._reference: np.ndarray | None = None

    @property
    def accepted(self) -> int:
        return len(self._poses)

    @property
    def reference(self) -> np.ndarray | None:
        """The campaign's fixture pose T_base_corner (4, 4, mm) the next sample is compared with."""
        return self._reference

    def check(self, T_base_tool, candidates) -> Verdict:
        """Check a sample: T_base_tool (4, 4, base frame, mm) and its scan's corner pose
        candidates (C, 4, 4, lidar frame, mm; corner_pose_candidates). Does not accept it."""
        T = np.asarray(T_base_tool, dtype=float)
        cand = np.asarray(candidates, dtype=float).reshape(-1, 4, 4)
        if self.X is None:
            return Verdict(True, "unchecked", None, None, None, 0)
        if self._reference is not None:
            ref, bound, basis = self._reference, (self.fitted_bound if self.fitted else self.cad_bound), \
                ("fitted mount" if self.fitted else "CAD mount")
        elif self.nominal is not None:
            ref, bound, basis = self.nominal, self.nominal_bound, "nominal fixture"
        else:
            return Verdict(True, "unchecked", None, None, None, self._nearest_first(T, cand))
        implied = T @ self.X @ cand  # (C, 4, 4)
        d_rot = rotation_angles_deg(ref[:3, :3].T @ implied[:, :3, :3])
        d_t = np.linalg.norm(implied[:, :3, 3] - ref[:3, 3], axis=1)
        # One reading is the right one; judge by the one nearest the campaign's pose, each
        # distance in units of its bound.
        c = int(np.argmin(np.maximum(d_rot / bound.rot_deg, d_t / bound.trans_mm)))
        r, t = float(d_rot[c]), float(d_t[c])
        if bound.holds(r, t):
            return Verdict(True, basis, r, t, bound, c)
        reason = (f"the scan does not agree with its pose and the campaign: the fixture pose it implies is "
                  f"{r:.2f} deg / {t:.1f} mm from the campaign's ({basis}; bound {bound.rot_deg:g} deg / "
                  f"{bound.trans_mm:g} mm)")
        return Verdict(False, basis, r, t, bound, c, reason)

    def _nearest_first(self, T: np.ndarray, cand: np.ndarray) -> int:
        """Without a reference yet: the reading nearest the first accepted sample's (0 for the first)."""
        if not self._poses or self.X is None:
            return 0
        first = self._poses[0] @ self.X @ self._candidates[0][self._reading[0] or 0]
        implied = T @ self.X @ cand
        d_rot = rotation_angles_deg(first[:3, :3].T @ implied[:, :3, :3])
        d_t = np.linalg.norm(implied[:, :3, 3] - first[:3, 3], axis=1)
        return int(np.argmin(d_rot / self.cad_bound.rot_deg + d_t / self.cad_bound.trans_mm))

    def accept(self, T_base_tool, candidates, verdict: Verdict) -> None:
        """Take the sample (checked by :meth:`check`, ok) into the campaign's reference."""
        if not verdict.ok:
            raise ValueError("consistency: a refused sample cannot be accepted")
        cand = np.asarray(candidates, dtype=float).reshape(-1, 4, 4)
        if self._parity is None:
            self._parity = np.array([reading_parity(f) for f in _readings(self.kind, cand.shape[0])])
        self._poses.append(np.asarray(T_base_tool, dtype=float))
        self._candidates.append(cand)
        self._reading.append(verdict.reading if self.X is not None else None)
        self._update()

    def _update(self) -> None:
        n = len(self._poses)
        if n >= self.min_fit:
            self._fit()
        if self.X is not None and n >= self.min_reference:
            T_lc = np.array([c[r] for c, r in zip(self._candidates, self._reading)])
            self._reference = consensus_pose(np.array(self._poses) @ self.X @ T_lc)

    def _fit(self) -> None:
        """The hand-eye mount of the accepted samples (readings settled first if there was no
        mount to choose them by); a degenerate set of motions keeps the mount used so far."""
        poses = np.array(self._poses)
        cands = np.array(self._candidates)
        try:
            if any(r is None for r in self._reading):
                labels = resolve_labelling_arrays(poses, cands, self._parity)
                self._reading = [int(c) for c in labels.choice]
            T_lc = cands[np.arange(len(poses)), self._reading]
            self.X = initial_estimate(poses, T_lc, "shah")
            self.fitted = True
        except CalibrationError:
            if self.X is None:
                self._reading = [None] * len(poses)


def _readings(kind: FixtureKind, n: int) -> list[tuple[int, int, int]]:
    out = labellings(kind)
    if len(out) != n:
        raise ValueError(f"consistency: {n} corner pose candidates for a {kind.short} corner with {len(out)} readings")
    return out


# Same view: of the beams with a return in both scans, at least SAME_VIEW_FRACTION agree within
# SAME_VIEW_TOL_MM. Measured with cellcal.sim on travel-ordered plans (5 plans x 29 neighbour
# pairs, 2 mm uniform noise, one scan or the median of five): two scans of one pose agree on
# 100 % of their beams, scans of neighbouring targets (median 200 mm apart) on at most 16 %.
# A move parallel to one face leaves that face's ranges alone (up to two thirds of the beams),
# hence 0.9. Only poses further apart than MIN_VIEW_MOVE are compared: closer ones may
# legitimately look alike, and a stale view of them barely moves the result.
SAME_VIEW_TOL_MM = 5.0
SAME_VIEW_FRACTION = 0.9
MIN_SAME_VIEW_BEAMS = 50
MIN_VIEW_MOVE = Bound(rot_deg=2.0, trans_mm=20.0)


def same_view_fraction(a: Scan, b: Scan, tol_mm: float = SAME_VIEW_TOL_MM) -> tuple[float, int]:
    """(fraction, n): of the n beams with a return in both scans (same fan), the fraction whose
    ranges agree within tol_mm. (0.0, 0) when no beam has a return in both."""
    ra, rb = np.asarray(a.ranges_mm, dtype=float), np.asarray(b.ranges_mm, dtype=float)
    if ra.shape != rb.shape:
        raise ValueError(f"same view: the scans have {ra.size} and {rb.size} beams; compare scans of one fan")
    both = (ra > 0) & (rb > 0)
    n = int(both.sum())
    if n == 0:
        return 0.0, 0
    return float(np.mean(np.abs(ra[both] - rb[both]) <= tol_mm)), n


def repeated_view(scan: Scan, T_base_tool, earlier: list) -> str | None:
    """Why ``scan`` taken at T_base_tool (4, 4, base frame, mm) is an earlier pose's view, or None.

    earlier: (name, T_base_tool, Scan) of the poses taken before (e.g. the last few targets).
    A scan repeats one of them when the robot moved at least MIN_VIEW_MOVE between the two poses
    and SAME_VIEW_FRACTION of their common beams (at least MIN_SAME_VIEW_BEAMS) agree within
    SAME_VIEW_TOL_MM."""
    T = np.asarray(T_base_tool, dtype=float)
    for name, T_before, before in earlier:
        T_before = np.asarray(T_before, dtype=float)
        moved_mm = float(np.linalg.norm(T[:3, 3] - T_before[:3, 3]))
        moved_deg = rotation_error_deg(T[:3, :3], T_before[:3, :3])
        if moved_mm < MIN_VIEW_MOVE.trans_mm and moved_deg < MIN_VIEW_MOVE.rot_deg:
            continue
        frac, n = same_view_fraction(scan, before)
        if n >= MIN_SAME_VIEW_BEAMS and frac >= SAME_VIEW_FRACTION:
            return (f"the scan repeats the view of {name} ({100 * frac:.0f} % of {n} beams within "
                    f"{SAME_VIEW_TOL_MM:g} mm) although the robot moved {moved_mm:.1f} mm / {moved_deg:.2f} deg "
                    f"since: a stale view")
    return None
