"""The simulated cell: a 2D LiDAR on a robot flange scanning a three-plate corner fixture.

Everything is computed in the corner frame (vertex at the origin, floor z = 0, x along the
floor's edge with pi2, see ``Fixture``), by casting every beam of a scan against every plate
(and, with clutter, against a simple cell behind the fixture) at once; the nearest positive hit
wins, so plates occlude each other and the background. Truth comes from the paper's simulation
(eqs. 20-21): ``PAPER_T_TOOL_LIDAR`` and ``PAPER_T_BASE_CORNER``.

Pure numpy: no I/O, no global random state (every random draw takes a numpy.random.Generator).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from math import radians

import numpy as np

from .errors import CalibrationError
from .fixture import FixtureKind
from .geometry import inv_T, is_rigid, make_T, rigid_mask
from .observations import PlaneObservations
from .scan import Scan
from .scanner_model import LMS4121R, BeamModel

__all__ = [
    "OUTER_T_BASE_CORNER",
    "PAPER_FIXTURE_ERRORS_DEG",
    "PAPER_T_BASE_CORNER",
    "PAPER_T_TOOL_LIDAR",
    "Background",
    "Fixture",
    "SimCampaign",
    "SimCell",
    "SimScan",
    "cast_background",
    "check_noise",
    "lidar_corner_pose",
    "paper_cell",
    "plates_of",
    "range_noise",
    "sample_tool_poses",
    "simulate_campaign",
    "simulate_scan",
]


def _ro(a) -> np.ndarray:
    """A read-only float copy: shared truth must not be changed in place by a caller."""
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


# Paper eqs. (20)-(21), mm.
PAPER_T_TOOL_LIDAR = _ro(make_T(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), [110.0, -160.0, 130.0]))
PAPER_T_BASE_CORNER = _ro(make_T(np.diag([-1.0, -1.0, 1.0]), [2540.0, 1590.0, -930.0]))
# The exterior corner is viewed from its (-x, -y, +z) side; turning the paper's fixture by 180 deg
# about the vertical puts that side towards the robot (at the same place), so the sampled
# flange poses stay about as far from the base as the paper's inner-corner ones.
OUTER_T_BASE_CORNER = _ro(make_T(np.eye(3), [2540.0, 1590.0, -930.0]))
# Dihedral errors (e01, e02, e12) of the paper's real fixture: 89.51, 88.70, 89.59 deg.
PAPER_FIXTURE_ERRORS_DEG = (-0.49, -1.30, -0.41)

# Clutter (corner frame, mm): a cell floor under the fixture's table, one back wall behind the
# fixture, two posts beside it, and a low rate of stray spikes.
CELL_FLOOR_Z_MM = -800.0
BACK_WALL_GAP_MM = 700.0
POST_RADIUS_MM = 50.0
POST_Z_RANGE_MM = (CELL_FLOOR_Z_MM, 1500.0)
POST_OFFSET_MM = (300.0, 250.0)  # (along the plate's edge beyond its end, sideways out of the fixture)
CLUTTER_SPIKE_PROB = 0.002
# Neighbouring beams whose true ranges differ by more than this straddle a silhouette edge.
EDGE_JUMP_MM = 50.0

_PLATE_EPS = 1e-9  # oblique plate coordinates are in [0, 1]; tolerance for hits on an edge
_MIN_T_MM = 1e-6  # a hit must lie in front of the optical centre


def _cross(a, b) -> np.ndarray:
    """Cross product of two (3,) vectors (np.cross costs ~10 us per call in its axis handling)."""
    a1, a2, a3 = a
    b1, b2, b3 = b
    return np.array([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1])


@dataclass(frozen=True, eq=False)
class _Plates:
    """Parallelogram plates: point o + a e1 + b e2 with a, b in [0, 1]; all arrays in the corner
    frame, mm. origin, e1, e2, normal: (K, 3); dual: (K, 2, 3) maps p - o to (a, b); face: (K,)."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray
    dual: np.ndarray
    face: np.ndarray


@dataclass(frozen=True)
class Fixture:
    """The three-plate corner fixture, in the corner frame.

    Faces: 0 = floor pi1 (x-y), 1 = pi2 (x-z), 2 = pi3 (y-z). ``plane_error_deg`` = (e01, e02,
    e12): the dihedral angle between faces i and j, i.e. the angle between the two plates as
    half-planes leaving their common edge, is 90 + e_ij deg (positive = wider than square).
    With front normals n (pointing to the side the lidar sees) that angle is arccos(-n_i . n_j),
    for the inner corner (concave edges) and the outer one (two concave, one convex edge) alike.

    Corner frame for a non-square fixture: the floor is exactly z = 0, x runs exactly along the
    floor's edge with pi2; y completes the frame (the floor's edge with pi3 and the vertical edge
    tilt by the errors). Each plate is a parallelogram whose two edges from the vertex run along
    its intersection lines with the other two planes, each plate_mm long.

    kind (a FixtureKind, or its name as FixtureKind.parse reads it):
    INNER: three plate_mm plates seen from inside the octant x, y, z > 0.
    OUTER: two plate_mm uprights (pi2, pi3) standing on a base plate that spans
    [-(base_plate_mm - plate_mm), plate_mm] along both floor edges minus the quadrant under the
    block; seen from the side x < 0, y < 0, z > 0.
    For square fixtures, points on pi2 have x > 0, z > 0 and points on pi3 y > 0, z > 0; with
    errors this holds except within plate_mm * sin|e| of the vertical edge.
    """

    kind: FixtureKind = FixtureKind.INNER
    plate_mm: float = 420.0
    plane_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_plate_mm: float = 900.0

    def __post_init__(self):
        try:
            object.__setattr__(self, "kind", FixtureKind.parse(self.kind))
        except ValueError as e:
            raise CalibrationError(f"fixture: {e}") from None
        if not self.plate_mm > 0:
            raise CalibrationError(f"fixture: plate_mm {self.plate_mm} must be > 0")
        e = tuple(float(v) for v in self.plane_error_deg)
        if len(e) != 3 or not all(np.isfinite(e)) or max(abs(v) for v in e) >= 20.0:
            raise CalibrationError(
                f"fixture: plane_error_deg {self.plane_error_deg} must be 3 finite values under 20 deg"
            )
        object.__setattr__(self, "plane_error_deg", e)
        if self.kind is FixtureKind.OUTER and not self.base_plate_mm > self.plate_mm:
            raise CalibrationError(
                f"fixture: base_plate_mm {self.base_plate_mm} must exceed plate_mm {self.plate_mm} for an outer corner"
            )

    @property
    def _side(self) -> float:
        # The walls' front normals point to +y / +x inside the inner corner, -y / -x outside the outer one.
        return 1.0 if self.kind is FixtureKind.INNER else -1.0

    def normals(self) -> np.ndarray:
        """(3, 3) unit front normals of faces 0, 1, 2 (rows), corner frame."""
        e01, e02, e12 = np.radians(self.plane_error_deg)
        s = self._side
        n0 = np.array([0.0, 0.0, 1.0])
        # n_i . n_j = sin(e_ij) makes arccos(-n_i . n_j) = 90 deg + e_ij.
        n1 = np.array([0.0, s * np.cos(e01), np.sin(e01)])
        r = np.sin(e02)
        q = s * (np.sin(e12) - r * np.sin(e01)) / np.cos(e01)
        p = s * np.sqrt(1.0 - q * q - r * r)
        n2 = np.array([p, q, r])
        return np.vstack([n0, n1, n2])

    def planes(self) -> np.ndarray:
        """(3, 4) rows (n_x, n_y, n_z, d): unit front normal and offset, n . p = d (d = 0: every
        plane passes through the vertex), corner frame, mm."""
        return np.column_stack([self.normals(), np.zeros(3)])

    def edges(self) -> np.ndarray:
        """(3, 3) unit directions (rows) of the fixture's edges from the vertex: the floor/pi2
        line (+x), the floor/pi3 line (about +y), the pi2/pi3 line (about +z)."""
        n0, n1, n2 = self.normals()
        dirs = np.vstack([_cross(n0, n1), _cross(n0, n2), _cross(n1, n2)])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        # Point each edge along the axis it approximates.
        return dirs * np.sign(np.diag(dirs))[:, None]


@lru_cache(maxsize=64)
def plates_of(fixture: Fixture) -> _Plates:
    """The fixture's plates (built once per fixture: fixtures are frozen and hashable)."""
    L = float(fixture.plate_mm)
    ux, uy, uz = fixture.edges()
    zero = np.zeros(3)
    rows = [(zero, L * ux, L * uy, 0), (zero, L * ux, L * uz, 1), (zero, L * uy, L * uz, 2)]
    if fixture.kind is FixtureKind.OUTER:
        D = float(fixture.base_plate_mm - fixture.plate_mm)
        # The base plate is [-D, L]^2 in floor coordinates along (ux, uy) minus (0, L]^2,
        # split into three parallelograms.
        rows[0:1] = [
            (-D * ux - D * uy, D * ux, D * uy, 0),
            (-D * uy, L * ux, D * uy, 0),
            (-D * ux, D * ux, L * uy, 0),
        ]
    normals = fixture.normals()
    origin = np.array([r[0] for r in rows])
    e1 = np.array([r[1] for r in rows])
    e2 = np.array([r[2] for r in rows])
    face = np.array([r[3] for r in rows], dtype=np.int64)
    dual = np.linalg.pinv(np.stack([e1, e2], axis=2))  # (K, 2, 3)
    return _Plates(origin, e1, e2, normals[face], dual, face)


@dataclass(frozen=True, eq=False)
class SimCell:
    """A simulated cell: fixture, scanner, where the fixture stands (T_base_corner (4, 4), mm)
    and the hidden hand-eye transform T_tool_lidar (4, 4), mm. ``clutter`` adds a realistic
    background (cell floor, back wall, posts), mixed returns at silhouette edges and a few spikes."""

    fixture: Fixture = Fixture()
    beam: BeamModel = LMS4121R
    T_base_corner: np.ndarray = field(default_factory=lambda: PAPER_T_BASE_CORNER.copy())
    T_tool_lidar: np.ndarray = field(default_factory=lambda: PAPER_T_TOOL_LIDAR.copy())
    clutter: bool = False

    def __post_init__(self):
        for name in ("T_base_corner", "T_tool_lidar"):
            T = np.asarray(getattr(self, name), dtype=float)
            if not is_rigid(T):
                raise CalibrationError(f"sim cell: {name} is not a (4, 4) rigid transform")
            object.__setattr__(self, name, _ro(T))


def paper_cell(
    kind: FixtureKind | str = FixtureKind.INNER, plane_error_deg=(0.0, 0.0, 0.0), clutter: bool = False
) -> SimCell:
    """The paper's simulated cell (LMS4121R, 420 mm plates, eqs. 20-21). The outer corner uses
    OUTER_T_BASE_CORNER so that its viewing side faces the robot."""
    fixture = Fixture(kind=kind, plane_error_deg=tuple(plane_error_deg))
    T_base_corner = PAPER_T_BASE_CORNER if fixture.kind is FixtureKind.INNER else OUTER_T_BASE_CORNER
    return SimCell(fixture=fixture, T_base_corner=T_base_corner.copy(), clutter=clutter)


def lidar_corner_pose(cell: SimCell, T_base_tool: np.ndarray) -> np.ndarray:
    """True T_lidar_corner (4, 4, mm) at flange pose T_base_tool (4, 4, base frame, mm)."""
    return inv_T(_corner_lidar(cell, T_base_tool))


def _corner_lidar(cell: SimCell, T_base_tool: np.ndarray) -> np.ndarray:
    return inv_T(cell.T_base_corner) @ np.asarray(T_base_tool, dtype=float) @ cell.T_tool_lidar


# ----------------------------------------------------------------------------- ray casting


@dataclass(frozen=True, eq=False)
class Background:
    """Clutter in the corner frame: infinite planes n . p = d (normal (B, 3), d (B,)) and vertical
    cylinders (centre_xy (C, 2), radius, z range), mm."""

    normal: np.ndarray
    d: np.ndarray
    centre_xy: np.ndarray
    radius: float
    z_range: tuple[float, float]


@lru_cache(maxsize=64)
def _background(fixture: Fixture) -> Background:
    L = float(fixture.plate_mm)
    a, b = POST_OFFSET_MM
    h = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    if fixture.kind is FixtureKind.INNER:
        # Viewed from +x+y: the wall stands on the -x-y side; posts stand on the far side of the
        # walls' planes (y < 0, x < 0), which no sight line into the octant crosses.
        wall = (h, -BACK_WALL_GAP_MM)
        posts = [(L + a, -b), (-b, L + a)]
    else:
        # Viewed from -x-y: the wall stands beyond the block's far corner (L, L); posts stand past
        # the plates' far ends (x > L or y > L), which no sight line from x, y < 0 crosses.
        wall = (h, L * np.sqrt(2.0) + BACK_WALL_GAP_MM)
        posts = [(L + b, -a), (-a, L + b)]
    normal = np.vstack([[0.0, 0.0, 1.0], wall[0]])
    d = np.array([CELL_FLOOR_Z_MM, wall[1]])
    return Background(normal, d, np.array(posts, dtype=float), POST_RADIUS_MM, POST_Z_RANGE_MM)


def _cast_plates(origin: np.ndarray, dirs: np.ndarray, plates: _Plates) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (n, K) to each plate (inf where the beam misses it) and |cos incidence| (n, K).

    origin: (3,) optical centre, or (n, 3) one per beam (a scan taken on the move); dirs: (n, 3)
    unit beam directions; both in the corner frame (mm).
    """
    K = plates.face.size
    denom = dirs @ plates.normal.T  # (n, K)
    rel = plates.origin - origin[..., None, :]  # (K, 3), or (n, K, 3) per beam
    num = np.einsum("kj,...kj->...k", plates.normal, rel)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / denom
    # Plate coordinates of origin + t d, split so that only matrix products touch (n, ...) arrays.
    ab0 = np.einsum("kij,...kj->...ki", plates.dual, -rel)  # (K, 2), or (n, K, 2) per beam
    ab_d = (dirs @ plates.dual.reshape(2 * K, 3).T).reshape(-1, K, 2)
    with np.errstate(invalid="ignore"):
        ab = ab0 + t[..., None] * ab_d
        inside = np.all((ab >= -_PLATE_EPS) & (ab <= 1.0 + _PLATE_EPS), axis=2)
        hit = inside & (t > _MIN_T_MM) & np.isfinite(t)
    return np.where(hit, t, np.inf), np.abs(denom)


def cast_background(origin: np.ndarray, dirs: np.ndarray, bg: Background) -> np.ndarray:
    """Ranges (n,) to the nearest clutter surface (inf for none); origin (3,), or (n, 3) one per
    beam; dirs (n, 3); corner frame, mm."""
    denom = dirs @ bg.normal.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t_planes = (bg.d - origin @ bg.normal.T) / denom
    t_planes = np.where(np.isfinite(t_planes) & (t_planes > _MIN_T_MM), t_planes, np.inf)

    # Vertical cylinders: |o_xy + t d_xy - c|^2 = r^2, nearest root from outside.
    rel = origin[..., None, :2] - bg.centre_xy  # (C, 2), or (n, C, 2) per beam
    a = np.sum(dirs[:, :2] ** 2, axis=1)[:, None]  # (n, 1)
    b = 2.0 * (dirs[:, :2] @ rel.T if rel.ndim == 2 else np.einsum("nj,ncj->nc", dirs[:, :2], rel))  # (n, C)
    c = np.sum(rel**2, axis=-1) - bg.radius**2
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cyl = (-b - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2.0 * a)
    z = origin[..., 2, None] + t_cyl * dirs[:, 2:3]
    ok = np.isfinite(t_cyl) & (t_cyl > _MIN_T_MM) & (z >= bg.z_range[0]) & (z <= bg.z_range[1])
    t_cyl = np.where(ok, t_cyl, np.inf)
    return np.min(np.column_stack([t_planes, t_cyl]), axis=1)


@dataclass(frozen=True, eq=False)
class _Cast:
    """Noise-free geometry of one scan: range (n,) to the nearest surface (inf = none), plate
    face (n,) hit by each beam (-1 = clutter or nothing), |cos incidence| (n,) (NaN off the
    plates), and plate_range (n,) to the nearest plate ignoring clutter (inf = none), mm."""

    range_mm: np.ndarray
    face: np.ndarray
    cos_incidence: np.ndarray
    plate_range_mm: np.ndarray


def _cast(cell: SimCell, T_corner_lidar: np.ndarray, with_background: bool) -> _Cast:
    """The scan from T_corner_lidar (4, 4), or (n, 4, 4) one lidar pose per beam; corner frame, mm."""
    if T_corner_lidar.ndim == 3:
        dirs = np.einsum("nij,nj->ni", T_corner_lidar[:, :3, :3], cell.beam.directions())
    else:
        dirs = cell.beam.directions() @ T_corner_lidar[:3, :3].T
    origin = T_corner_lidar[..., :3, 3]
    plates = plates_of(cell.fixture)
    t, cos = _cast_plates(origin, dirs, plates)
    k = np.argmin(t, axis=1)
    rows = np.arange(t.shape[0])
    t_plate = t[rows, k]
    on_plate = np.isfinite(t_plate)
    t_all = t_plate
    if with_background:
        t_bg = cast_background(origin, dirs, _background(cell.fixture))
        on_plate &= t_plate <= t_bg
        t_all = np.minimum(t_plate, t_bg)
    face = np.where(on_plate, plates.face[k], -1)
    cos_inc = np.where(on_plate, cos[rows, k], np.nan)
    return _Cast(t_all, face, cos_inc, t_plate)


# ----------------------------------------------------------------------------- scans


@dataclass(frozen=True, eq=False)
class SimScan:
    """One simulated scan and its truth, all (n,) over the beams.

    scan: the reading (start/step from the beam model). face: the face (0, 1, 2) whose surface
    the reading measures, -1 for none, background, and readings that are not a face measurement
    (dropped, mixed, spike). hit_face: the face the beam's centre ray hits, regardless of what
    the device reads (-1 = clutter or nothing). true_ranges_mm: noise-free range to the nearest
    surface (0 = none or outside the working range), mm. cos_incidence: |n . ray| where the beam
    hits a plate, NaN elsewhere. mixed, spike: bool masks of corrupted readings.
    """

    scan: Scan
    face: np.ndarray
    true_ranges_mm: np.ndarray
    cos_incidence: np.ndarray
    hit_face: np.ndarray
    mixed: np.ndarray
    spike: np.ndarray


def _check_prob(name: str, p: float) -> float:
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise CalibrationError(f"simulate_scan: {name} {p} is not a probability in [0, 1]")
    return p


def check_noise(noise_mm: float, noise: str) -> float:
    """The range-noise half-width (uniform) or sd (gauss), mm, checked; CalibrationError naming
    a bad kind or value."""
    if noise not in ("uniform", "gauss"):
        raise CalibrationError(f"simulate_scan: noise {noise!r} is not 'uniform' or 'gauss'")
    noise_mm = float(noise_mm)
    if not (np.isfinite(noise_mm) and noise_mm >= 0):
        raise CalibrationError(f"simulate_scan: noise_mm {noise_mm} must be finite and >= 0")
    return noise_mm


def range_noise(rng, n: int, noise_mm: float, noise: str) -> np.ndarray:
    """(n,) range errors along the rays, mm."""
    if noise_mm == 0:
        return np.zeros(n)
    if noise == "uniform":
        return rng.uniform(-noise_mm, noise_mm, n)
    return rng.normal(0.0, noise_mm, n)


def _mix_edges(rng, true_range: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mixed returns at silhouette edges: (beam indices (m,), mixed ranges (m,), mm).

    Where two neighbouring beams both hit something and their ranges jump by more than
    EDGE_JUMP_MM, the spot of one of them (either, at random) straddles the edge and the device
    reads a range between the foreground and the background.
    """
    r0, r1 = true_range[:-1], true_range[1:]
    both = np.isfinite(r0) & np.isfinite(r1)
    with np.errstate(invalid="ignore"):
        edge = np.flatnonzero(both & (np.abs(r1 - r0) > EDGE_JUMP_MM))
    pick_next = rng.random(edge.size) < 0.5
    beams = edge + pick_next
    near = np.minimum(r0[edge], r1[edge])
    far = np.maximum(r0[edge], r1[edge])
    w = rng.uniform(0.1, 0.9, edge.size)
    return beams, near + w * (far - near)


def simulate_scan(
    cell: SimCell,
    T_base_tool: np.ndarray,
    rng: np.random.Generator | None,
    noise_mm: float = 0.0,
    noise: str = "uniform",
    dropout: float = 0.0,
    spikes: float = 0.0,
    mixed_edges: bool | None = None,
) -> SimScan:
    """Simulate one scan of ``cell`` with the flange at T_base_tool (4, 4, base frame, mm), or
    at (n_beams, 4, 4) poses, one per beam: a scan taken on the move, each beam cast from where
    the flange was when the beam was measured (cellcal/simsweep.py).

    noise_mm: range noise along each ray, mm: "uniform" U[-noise_mm, noise_mm] (the paper's
    lambda) or "gauss" N(0, noise_mm^2). dropout: probability a beam with a return reads 0.
    spikes: probability a beam reads a random range in the working range. mixed_edges: mixed
    returns at silhouette edges (default cell.clutter); either it or cell.clutter puts the
    background in. ``rng`` may be None only when nothing random is asked for.
    """
    T = np.asarray(T_base_tool, dtype=float)
    if T.ndim == 3:
        if T.shape != (cell.beam.n_beams, 4, 4) or not rigid_mask(T).all():
            raise CalibrationError(
                f"simulate_scan: T_base_tool per beam must be ({cell.beam.n_beams}, 4, 4) rigid transforms, "
                f"got shape {T.shape}"
            )
    elif not is_rigid(T):
        raise CalibrationError("simulate_scan: T_base_tool is not a (4, 4) rigid transform")
    noise_mm = check_noise(noise_mm, noise)
    dropout = _check_prob("dropout", dropout)
    spikes = _check_prob("spikes", spikes)
    mixed_edges = cell.clutter if mixed_edges is None else bool(mixed_edges)
    spike_p = 1.0 - (1.0 - spikes) * (1.0 - (CLUTTER_SPIKE_PROB if cell.clutter else 0.0))
    random_needed = noise_mm != 0 or dropout > 0 or spike_p > 0 or mixed_edges
    if rng is None and random_needed:
        raise CalibrationError("simulate_scan: noise, dropout, spikes or clutter need a numpy.random.Generator")

    beam = cell.beam
    n = int(beam.n_beams)
    cast = _cast(cell, _corner_lidar(cell, T), with_background=cell.clutter or mixed_edges)
    lo, hi = beam.min_range_mm, beam.max_range_mm

    reading = cast.range_mm + range_noise(rng, n, noise_mm, noise)
    mixed = np.zeros(n, dtype=bool)
    if mixed_edges:
        idx, r_mixed = _mix_edges(rng, cast.range_mm)
        reading[idx] = r_mixed + range_noise(rng, idx.size, noise_mm, noise)
        mixed[idx] = True
    spike = np.zeros(n, dtype=bool)
    if spike_p > 0:
        spike = rng.random(n) < spike_p
        reading[spike] = rng.uniform(lo, hi, int(spike.sum()))
    if dropout > 0:
        reading[rng.random(n) < dropout] = np.inf
    ok = np.isfinite(reading) & (reading >= lo) & (reading <= hi)
    reading = np.where(ok, reading, 0.0)

    true_ok = np.isfinite(cast.range_mm) & (cast.range_mm >= lo) & (cast.range_mm <= hi)
    true_ranges = np.where(true_ok, cast.range_mm, 0.0)
    face = np.where(ok & ~mixed & ~spike, cast.face, -1)
    scan = Scan(reading, float(beam.start_angle_rad), float(beam.step_rad))
    return SimScan(scan, face, true_ranges, cast.cos_incidence, cast.face, mixed, spike)


# ----------------------------------------------------------------------------- poses


def _segments(face: np.ndarray) -> list[tuple[int, int]]:
    """(face, beam count) of each run of one face in beam order; beams labelled -1 in between
    do not split a run."""
    labels = face[face >= 0]
    if labels.size == 0:
        return []
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    counts = np.diff(np.r_[starts, labels.size])
    return list(zip(labels[starts].tolist(), counts.tolist()))


def _expected_pattern(kind: FixtureKind, faces: tuple[int, ...]) -> bool:
    if kind is FixtureKind.INNER:
        return sorted(faces) == [0, 1, 2]
    return len(faces) == 4 and faces[0] == 0 and faces[3] == 0 and sorted(faces[1:3]) == [1, 2]


def _corner_triangle_angles(fixture: Fixture, T_corner_lidar: np.ndarray) -> np.ndarray:
    """(3,) angles (rad) of the triangle P1 P2 P3 where the scan plane cuts the fixture's three
    edge lines (NaN if it is parallel to one)."""
    m = T_corner_lidar[:3, 2]
    c = T_corner_lidar[:3, 3]
    u = fixture.edges()
    mu = u @ m
    if np.any(np.abs(mu) < 1e-9):
        return np.full(3, np.nan)
    P = (m @ c / mu)[:, None] * u
    ang = np.empty(3)
    for k in range(3):
        a, b = P[(k + 1) % 3] - P[k], P[(k + 2) % 3] - P[k]
        ang[k] = np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))
    return ang


@dataclass(frozen=True)
class _PoseRules:
    min_points_per_face: int
    min_cos_incidence: float
    min_corner_angle_rad: float
    faces: int = 3


def _pose_ok(cell: SimCell, T_corner_lidar: np.ndarray, rules: _PoseRules) -> bool:
    """Whether a noise-free scan from this lidar pose shows the corner as the solver needs it."""
    cast = _cast(cell, T_corner_lidar, with_background=cell.clutter)
    on_plate = np.isfinite(cast.plate_range_mm)
    r = cast.plate_range_mm[on_plate]
    if r.size == 0 or r.min() < cell.beam.min_range_mm or r.max() > cell.beam.max_range_mm:
        return False
    if np.any(cast.face[on_plate] < 0):  # a post or wall in front of a plate
        return False
    if np.nanmin(cast.cos_incidence) <= rules.min_cos_incidence:
        return False
    segs = _segments(cast.face)
    if rules.faces < 3:
        # A partial view: exactly that many faces, one run each; it has no corner triangle.
        shown = [f for f, _ in segs]
        return len(shown) == len(set(shown)) == rules.faces and min(c for _, c in segs) >= rules.min_points_per_face
    if not _expected_pattern(cell.fixture.kind, tuple(f for f, _ in segs)):
        return False
    if min(c for _, c in segs) < rules.min_points_per_face:
        return False
    angles = _corner_triangle_angles(cell.fixture, T_corner_lidar)
    return bool(np.all(angles >= rules.min_corner_angle_rad))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _cone_origin(
    rng: np.random.Generator, axis: np.ndarray, standoff_mm: tuple[float, float], cone_half_angle_rad: float
) -> np.ndarray:
    """(3,) a point uniform in direction on the spherical cap about ``axis`` (unit), at a
    uniform distance in standoff_mm from the vertex (corner frame, mm)."""
    cos_t = rng.uniform(np.cos(cone_half_angle_rad), 1.0)
    phi = rng.uniform(-np.pi, np.pi)
    a1 = _unit(_cross(axis, [0.0, 0.0, 1.0]))
    a2 = _cross(axis, a1)
    sin_t = np.sqrt(1.0 - cos_t * cos_t)
    return rng.uniform(*standoff_mm) * (cos_t * axis + sin_t * (np.cos(phi) * a1 + np.sin(phi) * a2))


def _lidar_frame(beam: BeamModel, origin: np.ndarray, w: np.ndarray, f2: np.ndarray) -> np.ndarray:
    """T_corner_lidar (4, 4) with the centre of the fan along w and the in-plane direction
    90 deg on from it along f2 (both unit, orthogonal, corner frame); origin (3,) mm."""
    F = np.column_stack([w, f2, _cross(w, f2)])
    ca, sa = np.cos(beam.centre_angle_rad), np.sin(beam.centre_angle_rad)
    Rz_c = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    return make_T(F @ Rz_c.T, origin)


def _propose_inner(cell: SimCell, rng, standoff_mm, cone_half_angle_rad) -> np.ndarray:
    # Fan aimed at a point near the vertex, any roll: the scan plane then crosses the z, x or y
    # axis line on the far side of the corner, each for about a third of the rolls.
    L = float(cell.fixture.plate_mm)
    origin = _cone_origin(rng, _unit(np.array([1.0, 1.0, 1.0])), standoff_mm, cone_half_angle_rad)
    w = _unit(rng.uniform(0.0, 0.5 * L, 3) - origin)
    roll = rng.uniform(-np.pi, np.pi)
    f0 = _unit(_cross(w, [0.0, 0.0, 1.0]))
    return _lidar_frame(cell.beam, origin, w, np.cos(roll) * f0 + np.sin(roll) * _cross(w, f0))


def _propose_outer(cell: SimCell, rng, standoff_mm, cone_half_angle_rad) -> np.ndarray:
    # Four segments need a scan plane that cuts both floor edges and the vertical edge on the
    # plates, which a free roll almost never gives: take the plane through the lidar and a point
    # on each floor edge (it then meets the vertical edge below both), aim inside the triangle it
    # cuts, and take either side up (a 180 deg roll).
    L = float(cell.fixture.plate_mm)
    ux, uy, uz = cell.fixture.edges()
    origin = _cone_origin(rng, _unit(np.array([-1.0, -1.0, 1.0])), standoff_mm, cone_half_angle_rad)
    P1 = rng.uniform(0.1, 0.9) * L * ux
    P2 = rng.uniform(0.1, 0.9) * L * uy
    m = _unit(_cross(P1 - origin, P2 - origin))
    # Never parallel to uz: a vertical plane through P1, P2 would need the lidar above that line.
    P3 = (m @ origin / (m @ uz)) * uz
    target = rng.dirichlet([2.0, 2.0, 2.0]) @ np.vstack([P1, P2, P3])
    w = _unit(target - origin)
    side = 1.0 if rng.random() < 0.5 else -1.0
    return _lidar_frame(cell.beam, origin, w, side * _unit(_cross(m, w)))


def _propose_lidar_pose(
    cell: SimCell,
    rng: np.random.Generator,
    standoff_mm: tuple[float, float],
    cone_half_angle_rad: float,
    yaw_rad: float = 0.0,
) -> np.ndarray:
    """A random T_corner_lidar (4, 4, mm): origin in a cone about the viewing diagonal, the
    centre of the fan aimed near the vertex, then turned about the lidar's own z axis by up to
    +-yaw_rad, so the fixture is seen off the fan's centre: the scan plane stays, the beam
    directions in the base frame change, which is what decouples the rotation about the centre
    beam from the plane tilts in the refinement."""
    propose = _propose_inner if cell.fixture.kind is FixtureKind.INNER else _propose_outer
    T = propose(cell, rng, standoff_mm, cone_half_angle_rad)
    if yaw_rad > 0.0:
        a = rng.uniform(-yaw_rad, yaw_rad)
        c, s = np.cos(a), np.sin(a)
        T = T.copy()
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return T


def sample_tool_poses(
    cell: SimCell,
    n: int,
    rng: np.random.Generator,
    min_points_per_face: int = 40,
    max_tries: int | None = None,
    *,
    standoff_mm: tuple[float, float] = (900.0, 2000.0),
    cone_half_angle_rad: float = radians(40.0),
    yaw_rad: float = radians(25.0),
    min_cos_incidence: float = 0.25,
    min_corner_angle_rad: float = radians(10.0),
    faces: int = 3,
) -> np.ndarray:
    """(n, 4, 4) flange poses T_base_tool (base frame, mm) from which the corner scans well.

    Rejection sampling of the lidar pose in the corner frame: the lidar 0.9-2.0 m (standoff_mm)
    from the vertex in a cone (cone_half_angle_rad) about the viewing diagonal, the fan aimed
    near the vertex. Inner corner: any roll about the centre beam, so the scan plane crosses the
    z, x or y axis line behind the corner (each for about a third of the poses). Outer corner:
    the scan plane through the lidar and random points of both floor edges, either side up (a
    free roll almost never shows floor, wall, wall, floor). Then the lidar turns about its own
    z axis by up to +-yaw_rad (the fixture off the fan's centre). Either way the poses turn about
    several axes, as AX = XB needs. A pose is kept when its noise-free scan shows the expected segments
    (inner: one per face; outer: floor, wall, wall, floor) with at least min_points_per_face
    beams each, every plate hit inside the working range, no plate hidden by clutter,
    |cos incidence| > min_cos_incidence on every plate beam and every angle of the corner
    triangle P1 P2 P3 at least min_corner_angle_rad. faces = 1 or 2 asks for partial views
    instead: exactly that many faces, one run each with at least min_points_per_face beams (the
    range, clutter and incidence rules as before; no corner triangle), the scans a corner
    extraction rejects and cellcal.partial still uses. Raises CalibrationError (a ValueError)
    if max_tries proposals (default 400 n + 1000) do not give n poses.
    """
    n = int(n)
    if n < 0:
        raise CalibrationError(f"sample_tool_poses: n {n} must be >= 0")
    if faces not in (1, 2, 3):
        raise CalibrationError(f"sample_tool_poses: faces {faces!r} must be 1, 2 or 3")
    if max_tries is None:
        max_tries = 400 * n + 1000
    rules = _PoseRules(int(min_points_per_face), float(min_cos_incidence), float(min_corner_angle_rad), int(faces))
    T_lidar_tool = inv_T(cell.T_tool_lidar)
    out = []
    tries = 0
    while len(out) < n and tries < max_tries:
        tries += 1
        T_cl = _propose_lidar_pose(cell, rng, standoff_mm, cone_half_angle_rad, yaw_rad)
        if _pose_ok(cell, T_cl, rules):
            out.append(cell.T_base_corner @ T_cl @ T_lidar_tool)
    if len(out) < n:
        which = "all three" if faces == 3 else f"exactly {faces}"
        raise CalibrationError(
            f"sample_tool_poses: found only {len(out)} of {n} poses in {max_tries} tries that show {which} "
            f"faces with >= {min_points_per_face} beams each for a {cell.fixture.kind.short} corner and a "
            f"{cell.beam.n_beams}-beam scanner; lower min_points_per_face or widen the stand-off"
        )
    return np.array(out).reshape(n, 4, 4)


# ----------------------------------------------------------------------------- campaigns


@dataclass(frozen=True, eq=False)
class SimCampaign:
    """A simulated campaign: T_base_tool (N, 4, 4, base frame, mm), the N scans, their true face
    labels (each (n,), as SimScan.face), the cell, and the full SimScan records."""

    T_base_tool: np.ndarray
    scans: tuple
    faces: tuple
    cell: SimCell
    sim_scans: tuple = ()

    def observations(self) -> PlaneObservations:
        """The face-labelled readings of every scan, labelled with the true faces."""
        scan_idx, face, xy, ray = [], [], [], []
        for k, (s, f) in enumerate(zip(self.scans, self.faces)):
            keep = (f >= 0) & s.valid()
            scan_idx.append(np.full(int(keep.sum()), k))
            face.append(f[keep])
            xy.append(s.points_xy()[keep])
            ray.append(s.directions()[keep])
        return PlaneObservations(
            self.T_base_tool, np.concatenate(scan_idx), np.concatenate(face), np.vstack(xy), np.vstack(ray)
        )


def simulate_campaign(
    cell: SimCell,
    n_poses: int,
    rng: np.random.Generator,
    noise_mm: float = 0.0,
    noise: str = "uniform",
    dropout: float = 0.0,
    spikes: float = 0.0,
    T_base_tool: np.ndarray | None = None,
) -> SimCampaign:
    """Sample n_poses flange poses with ``sample_tool_poses`` and simulate one scan at each.

    Given T_base_tool (N, 4, 4, base frame, mm), those poses are used instead and n_poses is
    ignored (the paper reuses its 50 poses with fresh noise draws). Scans take the keyword
    arguments of ``simulate_scan``; mixed edges follow cell.clutter.
    """
    if T_base_tool is None:
        T_base_tool = sample_tool_poses(cell, n_poses, rng)
    T_base_tool = np.asarray(T_base_tool, dtype=float)
    if T_base_tool.ndim != 3 or T_base_tool.shape[1:] != (4, 4):
        raise CalibrationError(f"simulate_campaign: T_base_tool must be (N, 4, 4), got {T_base_tool.shape}")
    sims = tuple(
        simulate_scan(cell, T, rng, noise_mm=noise_mm, noise=noise, dropout=dropout, spikes=spikes) for T in T_base_tool
    )
    return SimCampaign(
        T_base_tool=T_base_tool,
        scans=tuple(s.scan for s in sims),
        faces=tuple(s.face for s in sims),
        cell=cell,
        sim_scans=sims,
    )


# ----------------------------------------------------------------------------- view report
#
# The same rules as ``_pose_ok`` (and so ``sample_tool_poses``), with the reasons kept: a
# planner that previews a pose list needs to say why a pose fails, not only that it does.

__all__ += ["ViewReport", "view_report"]


@dataclass(frozen=True, eq=False)
class ViewReport:
    """What a noise-free scan from one lidar pose shows of the fixture, and every rule it breaks.

    points_per_face: (3,) beams hitting each face (within the working range or not).
    segments:        (face, beam count) of each run of one face in beam order.
    min_cos_incidence: smallest |cos incidence| over the plate beams (nan: no plate hit).
    range_mm:        (min, max) plate range over the plate beams, mm (nan: no plate hit).
    corner_angles_rad: (3,) angles of the triangle the scan plane cuts from the edge lines.
    face, range_mm_per_beam: (n,) the face each beam measures (-1 = none or outside the
                     working range) and its noise-free range, mm (0 where face is -1).
    problems:        plain-words reasons the pose fails; empty when it passes.
    """

    points_per_face: np.ndarray
    segments: tuple
    min_cos_incidence: float
    range_mm: tuple[float, float]
    corner_angles_rad: np.ndarray
    face: np.ndarray
    range_mm_per_beam: np.ndarray
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def view_report(
    cell: SimCell,
    T_corner_lidar: np.ndarray,
    min_points_per_face: int = 40,
    min_cos_incidence: float = 0.25,
    min_corner_angle_rad: float = radians(10.0),
) -> ViewReport:
    """The rules of ``sample_tool_poses`` (see there) applied to the lidar pose T_corner_lidar
    (4, 4, corner frame, mm), with the reasons: ``report.ok`` equals what sample_tool_poses
    decides for that pose."""
    T = np.asarray(T_corner_lidar, dtype=float)
    cast = _cast(cell, T, with_background=cell.clutter)
    lo, hi = cell.beam.min_range_mm, cell.beam.max_range_mm
    on_plate = np.isfinite(cast.plate_range_mm)
    r = cast.plate_range_mm[on_plate]
    counts = np.bincount(cast.face[cast.face >= 0], minlength=3)[:3]
    segs = tuple(_segments(cast.face))
    problems: list[str] = []
    if r.size == 0:
        problems.append("the scan misses the fixture")
        r_lo = r_hi = cos_min = float("nan")
    else:
        r_lo, r_hi = float(r.min()), float(r.max())
        cos_min = float(np.nanmin(cast.cos_incidence)) if np.any(np.isfinite(cast.cos_incidence)) else float("nan")
        if r_lo < lo:
            problems.append(f"the nearest plate point is {r_lo:.0f} mm away, inside the scanner's minimum range {lo:.0f} mm")
        if r_hi > hi:
            problems.append(f"the farthest plate point is {r_hi:.0f} mm away, beyond the scanner's maximum range {hi:.0f} mm")
        if np.any(cast.face[on_plate] < 0):
            problems.append("clutter hides part of a plate")
        if not cos_min > min_cos_incidence:
            problems.append(
                f"a beam meets a plate at {np.degrees(np.arccos(min(cos_min, 1.0))):.1f} deg incidence "
                f"(|cos| {cos_min:.2f}, need > {min_cos_incidence:g})"
            )
    missing = [j for j in range(3) if counts[j] == 0]
    if missing:
        seen = [j for j in range(3) if counts[j] > 0]
        problems.append(
            f"the scan sees only faces {', '.join(map(str, seen)) or 'none'} ("
            + ", ".join(f"face {j}: 0 beams" for j in missing)
            + ")"
        )
    elif not _expected_pattern(cell.fixture.kind, tuple(f for f, _ in segs)):
        want = "one run per face" if cell.fixture.kind is FixtureKind.INNER else "floor, wall, wall, floor"
        order = [f for f, _ in segs]
        shown = ", ".join(map(str, order[:8])) + (", ..." if len(order) > 8 else "")
        problems.append(f"the faces appear in beam order as {len(order)} runs ({shown}), need {want}")
    else:
        for f, c in segs:
            if c < min_points_per_face:
                problems.append(f"{c} beams on face {f}, need {min_points_per_face}")
    angles = _triangle_angles(cell.fixture, T)
    if not np.all(np.isfinite(angles)):
        problems.append("the scan plane is parallel to an edge of the fixture (no corner triangle)")
    elif not np.all(angles >= min_corner_angle_rad):
        problems.append(
            f"the scan plane cuts the corner at a sliver: smallest corner-triangle angle "
            f"{np.degrees(angles.min()):.1f} deg, need {np.degrees(min_corner_angle_rad):.1f}"
        )
    in_window = np.isfinite(cast.range_mm) & (cast.range_mm >= lo) & (cast.range_mm <= hi)
    face = np.where(in_window, cast.face, -1)
    return ViewReport(
        points_per_face=counts,
        segments=segs,
        min_cos_incidence=cos_min,
        range_mm=(r_lo, r_hi),
        corner_angles_rad=angles,
        face=face,
        range_mm_per_beam=np.where(face >= 0, cast.range_mm, 0.0),
        problems=tuple(problems),
    )


@lru_cache(maxsize=64)
def _edges_of(fixture: Fixture) -> np.ndarray:
    return fixture.edges()


def _triangle_angles(fixture: Fixture, T_corner_lidar: np.ndarray) -> np.ndarray:
    """``_corner_triangle_angles`` with the fixture's edges cached and the three angles at once
    (a planner calls it for thousands of poses)."""
    m = T_corner_lidar[:3, 2]
    c = T_corner_lidar[:3, 3]
    u = _edges_of(fixture)
    mu = u @ m
    if np.any(np.abs(mu) < 1e-9):
        return np.full(3, np.nan)
    P = (m @ c / mu)[:, None] * u
    a = P[[1, 2, 0]] - P
    b = P[[2, 0, 1]] - P
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.arccos(np.clip(cos, -1.0, 1.0))
