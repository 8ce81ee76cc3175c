"""Simulated sweeps: the robot carries the scanner along straight lines while it streams.

The truth a sweep is built from, and what the files then say of it:

- Motion (``Motion``): the flange runs through waypoints (base frame, mm) along straight lines,
  each line a MoveL to a fine point: it accelerates at ``accel_mm_s2`` to ``speed_mm_s``,
  cruises, and decelerates to a stop at the next waypoint (a trapezoidal speed profile; a line
  too short to reach the speed is a triangle). The orientation turns with the distance
  travelled (slerp between the waypoints' orientations). Passes run the waypoints forward, then
  back, and so on; the robot stands still ``dwell_s`` before the first pass and after the last.
  A real controller blends and jerk-limits; this profile only keeps the speed finite at the
  turns, which is what the pose interpolation (cellcal/trajectory.py) assumes.
- Poses: the controller measures the flange at ``pose_rate_hz`` over the whole recording,
  stamped on the pose clock, which is the true time.
- Scans: the scanner streams at ``rate_hz`` over the recording (its first scan at a random phase);
  beam i of a scan is measured ``i * beam_dt_s`` after beam 0, and each beam is cast from the
  flange pose at its own true time (cellcal/sim.py casts a pose per beam). ``beam_dt_s`` is the
  fan's share of one mirror turn: step / 360 deg / rate_hz, 0.386 us for the LMS4121R at 600 Hz,
  0.32 ms over its 841 beams (docs/protocols/sick.md, section 7, item 5 "Per-point time": the
  maintainer's angle formula, not the 3x larger 1 / measurement frequency). Ranges get
  cellcal.sim's range noise, the working range window, and the DIST1 resolution of 0.1 mm
  (docs/protocols/sick.md, section 6, "DIST1 unit").
- Clocks: a scan's stamp is on the scanner clock as cellcal.timesync maps it to the host, which
  lags the pose clock by the hidden ``time_offset_s`` and jitters (independent normal errors of sd
  ``offset_jitter_s`` per scan): scan_stamp_s = true time - time_offset_s + jitter. The true time
  of a beam on the pose clock is therefore scan_stamp_s + i * beam_dt_s + time_offset_s, up to
  the jitter (docs/protocols/moving-scans.md, "Time").

Scenes: ``NozzleScene``, the ladle nozzle of the paper's application (a vertical cylinder of
known diameter hanging from a horizontal plate, seen from below at about 2.5 m;
docs/protocols/moving-scans.md), and ``CornerScene``, the simulated cell's corner fixture
(cellcal/sim.py). ``simulate_sweep`` returns a ``SimSweep`` (its ``sweep()`` is the
``cellcal.sweep.Sweep`` that reading the written directory gives); ``write_sim_sweep`` writes it
with cellcal.sweep.SweepWriter, truth.json included.

Pure numpy: no I/O but the writer's, no global random state (every draw takes the Generator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dataset import pose_to_json
from .errors import CalibrationError
from .fixture import FixtureKind
from .geometry import make_T, rigid_mask
from .scan import Scan
from .scanner_model import LMS4121R, BeamModel
from .sim import (
    PAPER_T_TOOL_LIDAR,
    Background,
    SimCell,
    cast_background,
    check_noise,
    paper_cell,
    plates_of,
    range_noise,
    sample_tool_poses,
    simulate_scan,
)
from .simdata import scanner_meta
from .sweep import FORMAT, Sweep, SweepScan, SweepWriter, planned_motion_to_json
from .trajectory import PlannedSegment, PlannedTrack, trapezoid

__all__ = [
    "MAX_DURATION_S",
    "RANGE_RESOLUTION_MM",
    "CornerScene",
    "Motion",
    "NozzleScene",
    "SimSweep",
    "beam_dt_s",
    "corner_waypoints",
    "paper_nozzle",
    "simulate_sweep",
    "write_sim_sweep",
]

#: The LMS4000's DIST1 channel counts tenths of a millimetre (docs/protocols/sick.md, section 6, "DIST1 unit").
RANGE_RESOLUTION_MM = 0.1
#: Longest recording simulate_sweep makes, s: 120 s at 600 Hz are 72,000 scans, 0.5 GB of ranges
#: in memory.
MAX_DURATION_S = 120.0
# A hit must lie in front of the optical centre, mm (as cellcal.sim).
_MIN_T_MM = 1e-6
# What simulate_sweep can look at (sweep.json's target kinds but "none").
_TARGETS = ("nozzle", *(k.value for k in FixtureKind))
# Scans simulated per batch of per-beam poses (bounds the (batch x n_beams, 4, 4) pose array).
_BATCH_SCANS = 64


def beam_dt_s(beam: BeamModel, rate_hz: float) -> float:
    """Time between neighbouring beams, s: the beam step's share of one mirror turn per scan
    (|step| / 2 pi / rate_hz; docs/protocols/sick.md, section 7, item 5 "Per-point time")."""
    return abs(float(beam.step_rad)) / (2.0 * math.pi) / float(rate_hz)


def _finite(name: str, value, *, low: float | None = None, strict: bool = True, what: str = "simulate_sweep") -> float:
    """value as a float, refused (naming ``what`` and ``name``) unless finite and (strictly) above low."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what}: {name} {value!r} is not a number") from None
    if not math.isfinite(v) or (low is not None and (v <= low if strict else v < low)):
        need = "a finite number" if low is None else f"a finite number {'>' if strict else '>='} {low:g}"
        raise CalibrationError(f"{what}: {name} {value!r} must be {need}")
    return v


# ----------------------------------------------------------------------------- motion


@dataclass(frozen=True, eq=False)
class Motion:
    """Flange motion through ``waypoints`` (W, 4, 4) T_base_tool (base frame, mm), W >= 2: see
    the module docstring. speed_mm_s, accel_mm_s2 > 0; passes >= 1 (an odd number ends at the
    last waypoint, an even one back at the first); dwell_s >= 0 standing still at either end. Time 0 is
    the start of the first dwell; ``duration_s`` the end of the last. ``plan`` is the motion as
    the robot would be told it: cellcal.trajectory.PlannedTrack of the segments back to back
    (its trapezoid profile is the one this simulation moves by)."""

    waypoints: np.ndarray
    speed_mm_s: float = 80.0
    accel_mm_s2: float = 1000.0
    passes: int = 2
    dwell_s: float = 0.1
    plan: PlannedTrack = field(init=False, repr=False)

    def __post_init__(self):
        W = np.array(self.waypoints, dtype=float)
        if W.ndim != 3 or W.shape[1:] != (4, 4) or W.shape[0] < 2:
            raise CalibrationError(f"simulate_sweep: waypoints must be (W, 4, 4) with W >= 2, got shape {W.shape}")
        bad = np.flatnonzero(~rigid_mask(W))
        if bad.size:
            raise CalibrationError(f"simulate_sweep: waypoint {int(bad[0])} is not a rigid transform")
        step = np.linalg.norm(np.diff(W[:, :3, 3], axis=0), axis=1)
        short = np.flatnonzero(step < 1e-6)
        if short.size:
            i = int(short[0])
            raise CalibrationError(f"simulate_sweep: waypoints {i} and {i + 1} are at the same place; "
                                   "every segment needs a length > 0")
        v = _finite("speed_mm_s", self.speed_mm_s, low=0.0)
        a = _finite("accel_mm_s2", self.accel_mm_s2, low=0.0)
        try:
            whole = int(self.passes) == self.passes and self.passes >= 1
        except (TypeError, ValueError):
            whole = False
        if not whole:
            raise CalibrationError(f"simulate_sweep: passes {self.passes!r} must be an integer >= 1")
        passes = int(self.passes)
        dwell = _finite("dwell_s", self.dwell_s, low=0.0, strict=False)
        W.flags.writeable = False
        order = [np.arange(W.shape[0]) if p % 2 == 0 else np.arange(W.shape[0])[::-1] for p in range(passes)]
        path = np.concatenate([order[0]] + [o[1:] for o in order[1:]])
        _, dur = trapezoid(np.linalg.norm(np.diff(W[path, :3, 3], axis=0), axis=1), v, a)
        start = dwell + np.concatenate([[0.0], np.cumsum(dur)[:-1]])
        plan = PlannedTrack(PlannedSegment(W[path[k]], W[path[k + 1]], float(start[k]), v, a)
                            for k in range(path.size - 1))
        for name, value in (("waypoints", W), ("speed_mm_s", v), ("accel_mm_s2", a), ("passes", passes),
                            ("dwell_s", dwell), ("plan", plan)):
            object.__setattr__(self, name, value)

    @property
    def segments(self) -> int:
        """Number of straight segments over all passes."""
        return len(self.plan.segments)

    @property
    def segments_per_pass(self) -> int:
        return self.segments // self.passes

    @property
    def duration_s(self) -> float:
        """Time from the start of the first dwell to the end of the last, s."""
        return self.plan.span_s[1] + self.dwell_s

    def pose_at(self, times_s) -> np.ndarray:
        """(N, 4, 4) T_base_tool (base frame, mm) at (N,) times, s (standing still outside the
        motion: the first waypoint before it, the last pose after it)."""
        return self.plan.at(np.clip(np.asarray(times_s, dtype=float).reshape(-1), *self.plan.span_s)).T_base_tool

    def pass_at(self, times_s) -> np.ndarray:
        """(N,) int: the pass (0-based) under way at each time, -1 while standing still at either end."""
        k = self.plan.segment_at(times_s)
        return np.where(k >= 0, k // self.segments_per_pass, -1)


# ----------------------------------------------------------------------------- scenes


def _device_ranges(reading: np.ndarray, beam: BeamModel) -> np.ndarray:
    """(n,) ranges as the device reports them: outside the working range (or non-finite) 0 (no
    return), the rest rounded to RANGE_RESOLUTION_MM, mm."""
    ok = np.isfinite(reading) & (reading >= beam.min_range_mm) & (reading <= beam.max_range_mm)
    r = np.where(ok, reading, 0.0)
    return np.rint(r / RANGE_RESOLUTION_MM) * RANGE_RESOLUTION_MM


@dataclass(frozen=True, eq=False)
class NozzleScene:
    """The nozzle: a vertical cylinder ``diameter_mm`` across and ``length_mm`` long hanging from a
    horizontal plate (the ladle's bottom, wider than the fan sees: a plane), seen from below.

    Nozzle frame: origin at the centre of the bottom face, z up the axis; T_base_nozzle (4, 4, mm)
    places it in the base frame. The scanner is T_tool_lidar (4, 4, mm) on the flange, its fan
    ``beam``. A beam from below meets the bottom face (a disc), the cylinder's side from
    outside, or the plate; nothing else (no floor: the scanner looks up).
    """

    T_base_nozzle: np.ndarray
    diameter_mm: float = 120.0
    length_mm: float = 300.0
    T_tool_lidar: np.ndarray = field(default_factory=lambda: PAPER_T_TOOL_LIDAR.copy())
    beam: BeamModel = LMS4121R
    _beams_in_tool: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        for name in ("T_base_nozzle", "T_tool_lidar"):
            T = np.array(getattr(self, name), dtype=float)
            if T.shape != (4, 4) or not rigid_mask(T):
                raise CalibrationError(f"nozzle scene: {name} is not a (4, 4) rigid transform")
            T.flags.writeable = False
            object.__setattr__(self, name, T)
        for name in ("diameter_mm", "length_mm"):
            object.__setattr__(self, name, _finite(name, getattr(self, name), low=0.0, what="nozzle scene"))
        # (n, 3) unit beam directions in the tool frame, computed once.
        object.__setattr__(self, "_beams_in_tool", self.beam.directions() @ self.T_tool_lidar[:3, :3].T)

    @property
    def radius_mm(self) -> float:
        return 0.5 * float(self.diameter_mm)

    @property
    def center_mm(self) -> np.ndarray:
        """(3,) centre of the bottom face, base frame, mm."""
        return self.T_base_nozzle[:3, 3].copy()

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit axis from the bottom face up into the nozzle, base frame."""
        return self.T_base_nozzle[:3, 2].copy()

    def target(self) -> dict:
        """sweep.json's target object."""
        return {"kind": "nozzle", "diameter_mm": float(self.diameter_mm)}

    def truth(self) -> dict:
        """truth.json's scene keys: center_mm and axis (base frame), as JSON lists."""
        return {"center_mm": self.center_mm.tolist(), "axis": self.axis.tolist(),
                "length_mm": float(self.length_mm)}

    def _background(self) -> Background:
        L = float(self.length_mm)
        return Background(np.array([[0.0, 0.0, 1.0]]), np.array([L]), np.zeros((1, 2)), self.radius_mm, (0.0, L))

    def true_ranges_mm(self, T_base_tool: np.ndarray) -> np.ndarray:
        """(..., n) noise-free range of each beam to the nearest surface (inf = none), mm, from
        T_base_tool (..., n, 4, 4): the flange pose when each beam was measured (base frame, mm),
        for one scan or several."""
        shape = T_base_tool.shape[:-2]
        # Beam i's direction and the optical centre in the base frame, then in the nozzle frame
        # (products with the fixed rotations as (N, 3) @ (3, 3): no batched 4 x 4 products).
        R_bt, t_bt = T_base_tool[..., :3, :3], T_base_tool[..., :3, 3]
        R_nb, t_nb = self.T_base_nozzle[:3, :3].T, self.T_base_nozzle[:3, 3]
        dirs = np.einsum("...nij,nj->...ni", R_bt, self._beams_in_tool).reshape(-1, 3) @ R_nb.T
        origin = (np.einsum("...ij,j->...i", R_bt, self.T_tool_lidar[:3, 3]) + t_bt - t_nb).reshape(-1, 3) @ R_nb.T
        # The plate and the side (from outside) as cellcal.sim casts its background ...
        t = cast_background(origin, dirs, self._background())
        # ... and the bottom face, a disc in z = 0.
        with np.errstate(divide="ignore", invalid="ignore"):
            t_disc = -origin[:, 2] / dirs[:, 2]
            hit = origin[:, :2] + t_disc[:, None] * dirs[:, :2]
            on_disc = (t_disc > _MIN_T_MM) & (np.einsum("ij,ij->i", hit, hit) <= self.radius_mm**2)
        return np.minimum(t, np.where(on_disc, t_disc, np.inf)).reshape(shape)

    def scans(self, T_base_tool: np.ndarray, rng: np.random.Generator, noise_mm: float, noise: str) -> list[Scan]:
        """Scans with a pose per beam, T_base_tool (S, n, 4, 4): cellcal.sim's range noise, drawn
        scan by scan, then as the device reports it (0 = no return, 0.1 mm steps). The rays of
        all S scans are cast at once (a beam's range depends on its own pose only)."""
        n = T_base_tool.shape[1]
        true = self.true_ranges_mm(T_base_tool)
        start, step = float(self.beam.start_angle_rad), float(self.beam.step_rad)
        return [Scan(_device_ranges(t + range_noise(rng, n, noise_mm, noise), self.beam), start, step) for t in true]

    def distance_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """(K,) distance of base-frame points (K, 3, mm) to the nearest surface of the scene."""
        p = (np.asarray(points_mm, dtype=float) - self.T_base_nozzle[:3, 3]) @ self.T_base_nozzle[:3, :3]
        r = np.hypot(p[:, 0], p[:, 1])
        z = p[:, 2]
        R, L = self.radius_mm, float(self.length_mm)
        bottom = np.where(r <= R, np.abs(z), np.hypot(r - R, z))
        side = np.where((z >= 0) & (z <= L), np.abs(r - R), np.hypot(r - R, np.minimum(np.abs(z), np.abs(z - L))))
        plate = np.abs(z - L)
        return np.minimum(np.minimum(bottom, side), plate)


@dataclass(frozen=True, eq=False)
class CornerScene:
    """The simulated cell's corner fixture (cellcal.sim.SimCell): its scanner, hand-eye
    transform and where the fixture stands; scans cast by cellcal.sim.simulate_scan."""

    cell: SimCell = field(default_factory=paper_cell)

    @property
    def T_tool_lidar(self) -> np.ndarray:
        return self.cell.T_tool_lidar

    @property
    def beam(self) -> BeamModel:
        return self.cell.beam

    def target(self) -> dict:
        return {"kind": self.cell.fixture.kind.value}

    def truth(self) -> dict:
        """truth.json's scene keys: the fixture's pose and planes in the base frame."""
        T = self.cell.T_base_corner
        planes = self.cell.fixture.planes()
        n = planes[:, :3] @ T[:3, :3].T
        d = planes[:, 3] + n @ T[:3, 3]
        return {"T_base_corner": pose_to_json(T, file="truth.json", line=None, field="T_base_corner"),
                "planes_base": np.column_stack([n, d]).tolist()}

    def scans(self, T_base_tool: np.ndarray, rng: np.random.Generator, noise_mm: float, noise: str) -> list[Scan]:
        """Scans with a pose per beam, T_base_tool (S, n, 4, 4), one cellcal.sim.simulate_scan each."""
        out = []
        for T in T_base_tool:
            sim = simulate_scan(self.cell, T, rng, noise_mm=noise_mm, noise=noise)
            out.append(Scan(_device_ranges(sim.scan.ranges_mm, self.beam), sim.scan.start_angle_rad, sim.scan.step_rad))
        return out

    def distance_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """(K,) distance of base-frame points (K, 3, mm) to the nearest plate of the fixture
        (to its plane where the point lies over the plate, within 5 mm of its edges; else inf)."""
        p = (np.asarray(points_mm, dtype=float) - self.cell.T_base_corner[:3, 3]) @ self.cell.T_base_corner[:3, :3]
        plates = plates_of(self.cell.fixture)
        rel = p[:, None, :] - plates.origin[None]  # (K, P, 3)
        ab = np.einsum("pij,kpj->kpi", plates.dual, rel)
        margin = 5.0 / float(self.cell.fixture.plate_mm)
        over = np.all((ab >= -margin) & (ab <= 1.0 + margin), axis=2)
        dist = np.abs(np.einsum("pj,kpj->kp", plates.normal, rel))
        return np.min(np.where(over, dist, np.inf), axis=1)


# ----------------------------------------------------------------------------- default paths


def paper_nozzle(
    *,
    diameter_mm: float = 120.0,
    length_mm: float = 300.0,
    standoff_mm: float = 2500.0,
    lateral_mm: float = 300.0,
    sweep_mm: float = 300.0,
    flange_mm=(1500.0, 0.0, 600.0),
    T_tool_lidar: np.ndarray = PAPER_T_TOOL_LIDAR,
    beam: BeamModel = LMS4121R,
) -> tuple[NozzleScene, np.ndarray]:
    """The paper's application (docs/protocols/moving-scans.md): the nozzle scene and the
    waypoints (2, 4, 4) T_base_tool of a straight sweep under it.

    The scanner looks straight up (the fan's centre along base +z) with its scan plane across
    base x, and the flange moves sweep_mm along base x centred on flange_mm (base frame, mm).
    The nozzle's bottom face is standoff_mm above the scanner at the sweep's middle and
    lateral_mm to its side along base y, so the fan sees the near side of the cylinder as well
    as the bottom face; its axis is base +z.
    """
    for name, v in (("diameter_mm", diameter_mm), ("length_mm", length_mm), ("standoff_mm", standoff_mm),
                    ("sweep_mm", sweep_mm)):
        _finite(name, v, low=0.0)
    _finite("lateral_mm", lateral_mm)
    # Lidar axes in the base frame: x along +y, y (the fan's centre) up, z (the scan plane's
    # normal) along +x, the direction of motion.
    R_base_lidar = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T_tl = np.asarray(T_tool_lidar, dtype=float)
    R_base_tool = R_base_lidar @ T_tl[:3, :3].T
    middle = make_T(R_base_tool, np.asarray(flange_mm, dtype=float).reshape(3))
    lidar = (middle @ T_tl)[:3, 3]
    scene = NozzleScene(make_T(np.eye(3), lidar + [0.0, float(lateral_mm), float(standoff_mm)]),
                        float(diameter_mm), float(length_mm), T_tl, beam)
    waypoints = np.repeat(middle[None], 2, axis=0)
    waypoints[:, 0, 3] += [-0.5 * sweep_mm, 0.5 * sweep_mm]
    return scene, waypoints


def corner_waypoints(cell: SimCell, rng: np.random.Generator, sweep_mm: float = 120.0) -> np.ndarray:
    """(2, 4, 4) waypoints T_base_tool (base frame, mm) of a straight sweep over the corner: a
    pose from cellcal.sim.sample_tool_poses (its scan shows all three faces well), moved
    sweep_mm along the scan plane's normal, centred on it. The plane slides over the fixture, so
    scans towards the ends may cut only two faces (issue 12: partial scans still count)."""
    sweep_mm = _finite("sweep_mm", sweep_mm, low=0.0)
    middle = sample_tool_poses(cell, 1, rng)[0]
    normal = (middle @ cell.T_tool_lidar)[:3, 2]
    waypoints = np.repeat(middle[None], 2, axis=0)
    waypoints[:, :3, 3] += np.outer([-0.5, 0.5], normal * sweep_mm)
    return waypoints


# ----------------------------------------------------------------------------- sweeps


@dataclass(frozen=True, eq=False)
class SimSweep:
    """A simulated sweep and its truth.

    meta:              sweep.json's content (without "format").
    scans:             the scans (index, scan_stamp_s on the scanner clock, scan, beam_dt_s).
    pose_stamps_s:     (M,) pose stamps on the pose clock (the true time), s.
    T_base_tool:       (M, 4, 4) flange poses at those times, base frame, mm.
    truth:             {"T_tool_lidar": (4, 4) ndarray, "time_offset_s": float, and JSON values:
                       "offset_jitter_s", the scene's keys (NozzleScene.truth, CornerScene.truth)}.
    true_scan_times_s: (N,) true time of beam 0 of each scan on the pose clock, s.
    scan_pass:         (N,) pass (0-based) under way at each scan's beam 0, -1 standing still.
    motion, scene:     what the sweep was made from.
    start_s:           the pose clock's time at the start of the recording (Motion's time 0), s.
    """

    meta: dict
    scans: tuple[SweepScan, ...]
    pose_stamps_s: np.ndarray
    T_base_tool: np.ndarray
    truth: dict
    true_scan_times_s: np.ndarray
    scan_pass: np.ndarray
    motion: Motion
    scene: NozzleScene | CornerScene
    start_s: float = 0.0

    def planned_motion(self) -> tuple[PlannedSegment, ...]:
        """The motion's plan (Motion.plan) on the pose clock: what a controller without a pose
        stream was told, its start times those of the true motion."""
        return tuple(PlannedSegment(g.T_from, g.T_to, self.start_s + g.start_s, g.speed_mm_s, g.accel_mm_s2)
                     for g in self.motion.plan.segments)

    def meta_with(self, poses: str) -> dict:
        """sweep.json's content (without "format") for ``poses`` "stream" (the recorded poses) or
        "planned" (no poses; "motion" holds the plan, cellcal/sweep.py's planned motion)."""
        if poses == "stream":
            return dict(self.meta)
        if poses != "planned":
            raise CalibrationError(f"simulated sweep: poses {poses!r} is not 'stream' or 'planned'")
        return {**self.meta, "motion": {**self.meta["motion"], **planned_motion_to_json(self.planned_motion())}}

    def sweep(self, poses: str = "stream") -> Sweep:
        """The sweep as cellcal.sweep.read_sweep gives it back from write_sim_sweep's directory
        (in memory: path None); ``poses`` as meta_with (planned: no pose stream)."""
        meta = {"format": FORMAT, **self.meta_with(poses)}
        if poses == "planned":
            return Sweep(meta, self.scans, np.zeros(0), np.zeros((0, 4, 4)), dict(self.truth))
        return Sweep(meta, self.scans, self.pose_stamps_s.copy(), self.T_base_tool.copy(), dict(self.truth))


def simulate_sweep(
    rng: np.random.Generator,
    *,
    target: str = "nozzle",
    speed_mm_s: float = 80.0,
    passes: int = 2,
    time_offset_s: float = 0.004,
    offset_jitter_s: float = 50e-6,
    noise_mm: float = 2.0,
    noise: str = "uniform",
    rate_hz: float = 600.0,
    pose_rate_hz: float = 250.0,
    accel_mm_s2: float = 1000.0,
    dwell_s: float = 0.1,
    sweep_mm: float | None = None,
    scene: NozzleScene | CornerScene | None = None,
    waypoints: np.ndarray | None = None,
    start_s: float = 0.0,
) -> SimSweep:
    """Simulate a sweep (module docstring): the flange through ``waypoints`` (W, 4, 4) at
    speed_mm_s (mm/s, accel_mm_s2 mm/s^2 at the stops), ``passes`` times forward and back, the
    scanner streaming at rate_hz (Hz) and the controller at pose_rate_hz (Hz).

    target "nozzle" (default scene and path: ``paper_nozzle(sweep_mm=300)``), "inner-corner" or
    "outer-corner" (``CornerScene(paper_cell(target))``, path ``corner_waypoints(sweep_mm=120)``;
    "corner" is read as "inner-corner"); a
    given scene or waypoints replace the defaults (sweep_mm sets a default path's length, mm).
    time_offset_s: the scanner clock's lag behind the pose clock, s; offset_jitter_s the sd of
    each scan stamp's error, s. noise_mm, noise: range noise as cellcal.sim.simulate_scan.
    start_s: the pose clock's time at the start of the recording, s. Raises CalibrationError (a
    ValueError) naming the parameter for bad input; draws from rng in a fixed order, so a seed
    gives the same sweep bit for bit.
    """
    if target == "corner":
        target = "inner-corner"
    if target not in _TARGETS:
        raise CalibrationError(f"simulate_sweep: target {target!r} is not one of {', '.join(map(repr, _TARGETS))}")
    rate_hz = _finite("rate_hz", rate_hz, low=0.0)
    pose_rate_hz = _finite("pose_rate_hz", pose_rate_hz, low=0.0)
    time_offset_s = _finite("time_offset_s", time_offset_s)
    offset_jitter_s = _finite("offset_jitter_s", offset_jitter_s, low=0.0, strict=False)
    start_s = _finite("start_s", start_s)
    try:
        noise_mm = check_noise(noise_mm, noise)
    except CalibrationError as e:  # cellcal.sim's rule, said of this call
        raise CalibrationError(str(e).replace("simulate_scan:", "simulate_sweep:", 1)) from None
    if sweep_mm is not None:
        sweep_mm = _finite("sweep_mm", sweep_mm, low=0.0)
    if scene is None:
        if target == "nozzle":
            scene, default_path = paper_nozzle(sweep_mm=300.0 if sweep_mm is None else sweep_mm)
        else:
            scene, default_path = CornerScene(paper_cell(target)), None
    elif not isinstance(scene, NozzleScene | CornerScene):
        raise CalibrationError(f"simulate_sweep: scene must be a NozzleScene or CornerScene, got {type(scene).__name__}")
    else:
        default_path = None
        if scene.target()["kind"] != target:
            raise CalibrationError(f"simulate_sweep: target {target!r} does not match the {type(scene).__name__} "
                                   f"given ({scene.target()['kind']})")
    if waypoints is None:
        if default_path is None:
            if isinstance(scene, NozzleScene):
                raise CalibrationError("simulate_sweep: a NozzleScene given without waypoints (paper_nozzle makes both)")
            default_path = corner_waypoints(scene.cell, rng, 120.0 if sweep_mm is None else sweep_mm)
        waypoints = default_path
    motion = Motion(waypoints, speed_mm_s, accel_mm_s2, passes, dwell_s)
    if motion.duration_s > MAX_DURATION_S:
        raise CalibrationError(f"simulate_sweep: the sweep would record {motion.duration_s:.1f} s, more than "
                               f"{MAX_DURATION_S:g} s; raise the speed or shorten the path")

    beam = scene.beam
    n = int(beam.n_beams)
    dt = beam_dt_s(beam, rate_hz)
    period = 1.0 / rate_hz
    # Every beam of every scan lies inside the recording, so each has a true pose.
    first = 0.5 * motion.dwell_s + rng.uniform(0.0, period)
    last = motion.duration_s - 0.5 * motion.dwell_s - (n - 1) * dt
    n_scans = max(0, int(np.floor((last - first) / period)) + 1)
    true_t = first + period * np.arange(n_scans)
    stamps = start_s + true_t - time_offset_s + rng.normal(0.0, 1.0, n_scans) * offset_jitter_s
    beam_offsets = dt * np.arange(n)

    scans = []
    for b0 in range(0, n_scans, _BATCH_SCANS):
        t_batch = true_t[b0:b0 + _BATCH_SCANS]
        poses = motion.pose_at((t_batch[:, None] + beam_offsets[None]).reshape(-1)).reshape(-1, n, 4, 4)
        for i, scan in enumerate(scene.scans(poses, rng, noise_mm, noise), start=b0):
            scans.append(SweepScan(i, float(stamps[i]), scan, dt))

    pose_t = np.arange(int(np.floor(motion.duration_s * pose_rate_hz)) + 1) / pose_rate_hz
    meta = {
        "scanner": {**scanner_meta(beam), "rate_hz": rate_hz, "beam_dt_s": dt,
                    "range_resolution_mm": RANGE_RESOLUTION_MM},
        "robot": {"model": "simulated", "pose_rate_hz": pose_rate_hz},
        "target": scene.target(),
        "motion": {"speed_mm_s": motion.speed_mm_s, "accel_mm_s2": motion.accel_mm_s2, "passes": motion.passes,
                   "dwell_s": motion.dwell_s, "waypoints": int(motion.waypoints.shape[0]),
                   "duration_s": motion.duration_s},
        "noise_mm": noise_mm,
        "noise": noise,
        "simulated": True,
    }
    truth = {"T_tool_lidar": np.array(scene.T_tool_lidar, dtype=float), "time_offset_s": time_offset_s,
             "offset_jitter_s": offset_jitter_s, **scene.truth()}
    return SimSweep(meta, tuple(scans), start_s + pose_t, motion.pose_at(pose_t), truth,
                    start_s + true_t, motion.pass_at(true_t), motion, scene, start_s)


def write_sim_sweep(directory: str | Path, sim: SimSweep, *, poses: str = "stream", exist_ok: bool = False,
                    **meta_extra) -> Path:
    """Write ``sim`` as a cellcal.sweep/1 directory (sweep.json with meta_extra added, scans and
    poses in stamp order as they would stream, truth.json); returns the path. ``poses``
    "planned" writes no poses and the plan in sweep.json's "motion" instead (SimSweep.meta_with),
    as a controller without a pose stream leaves it."""
    directory = Path(directory)
    meta = sim.meta_with(poses)
    truth = dict(sim.truth)
    T_tool_lidar = truth.pop("T_tool_lidar")
    time_offset_s = truth.pop("time_offset_s")
    scan_stamps = np.array([s.scan_stamp_s for s in sim.scans])
    pose_stamps = sim.pose_stamps_s if poses == "stream" else np.zeros(0)
    # Interleave the two streams by stamp (a scan first on a tie), as a recorder receives them.
    order = np.argsort(np.concatenate([scan_stamps, pose_stamps]), kind="stable")
    n_scans = len(sim.scans)
    with SweepWriter.create(directory, {**meta, **meta_extra}, exist_ok=exist_ok) as w:
        for j in order:
            if j < n_scans:
                s = sim.scans[j]
                w.add_scan(s.index, s.scan_stamp_s, s.scan, s.beam_dt_s)
            else:
                w.add_pose(sim.pose_stamps_s[j - n_scans], sim.T_base_tool[j - n_scans])
        w.write_truth(T_tool_lidar, time_offset_s, **truth)
    return directory
