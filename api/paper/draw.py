"""One draw of the seed paper's simulation (section 5.1) through the calibration methods.

The simulation is the paper's: its truth (eqs. 20-21, ``cellcal.sim.paper_cell``), range noise
U[-lambda, lambda] along each ray, points where the rays meet the plates, labelled with their
true faces (the paper runs no feature extractor in its simulation). Each scan's corner pose is
the closed form (``cellcal.corner``) on total-least-squares lines through each face's points,
read with the identity labelling; the start is the project's (robot-world AX = ZB, then the
fixture-aware re-solve of ``cellcal.calibrate``); then the paper's refinement, Carlson et al.'s
and the joint maximum-likelihood estimate (``cellcal.joint``) run from that one start. Errors
are the paper's: E_R = sum of |Euler angle differences| (deg), E_T = |t - t*| (mm).

The poses are sampled once (``make_scene``) and reused: every draw only adds fresh noise to the
noise-free ranges of the chosen scans, which consumes the generator exactly as
``cellcal.sim.simulate_campaign`` does, so a draw's points are those of
``SimCampaign.observations()`` for the same generator state, at a fraction of the cost.

Pure numpy: no clocks (a draw's timing comes in as a ``timer`` callable returning seconds), no
I/O, no global random state. The experiments built of draws are in api/paper/experiments.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.calibrate import fixture_aware_estimate, initial_estimate
from cellcal.carlson import refine_carlson
from cellcal.corner import corner_poses
from cellcal.errors import CalibrationError, DegenerateScanError
from cellcal.joint import solve_joint
from cellcal.observations import PlaneObservations
from cellcal.quality import bound, expected_paper_errors, sigma_from_uniform, uncertainty
from cellcal.refine import refine_paper
from cellcal.sim import SimCell, paper_cell, sample_tool_poses, simulate_campaign

__all__ = [
    "JOINT_ITERATIONS",
    "N_POSES",
    "PAPER_ITERATIONS",
    "REFUSE_SD_ROT_DEG",
    "REFUSE_SD_TRANS_MM",
    "BoundErrors",
    "DrawResult",
    "Scene",
    "corner_poses_true_labels",
    "draw",
    "make_scene",
    "observations",
    "paper_errors",
    "pose_bound",
    "project_start",
]

# The paper's simulation: M = 50 flange poses, 10 iterations of its refinement; the joint
# estimate runs to convergence, at most JOINT_ITERATIONS.
N_POSES = 50
PAPER_ITERATIONS = 10
JOINT_ITERATIONS = 50
# The joint estimate is reported as untrustworthy ("refused") when its own predicted standard
# deviation (norm over the three axes) exceeds the accuracy the paper claims at lambda = 2 mm
# (0.01 deg, 1 mm) by more than ~3x, i.e. when it cannot vouch for that accuracy, or when the
# uncertainty warns that the poses leave the parameters ill-determined.
REFUSE_SD_ROT_DEG = 0.03
REFUSE_SD_TRANS_MM = 3.0
# Monte Carlo samples of the bound's expected E_T: per draw (averaged over many draws) and for
# one pose set.
_BOUND_SAMPLES_PER_DRAW = 20_000
_BOUND_SAMPLES_SCENE = 200_000


# --- the scene: the cell and its fixed poses ---------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scene:
    """The paper's simulated cell with M fixed flange poses and their noise-free scans.

    cell:           the simulated cell (truth T_tool_lidar, T_base_corner, fixture, beam model).
    T_base_tool:    (M, 4, 4) flange poses, base frame, mm.
    true_ranges_mm: (M, n) noise-free range of every beam, mm (0 where it hits no plate).
    face:           (M, n) int, the face each beam hits (-1: none).
    directions:     (n, 2) unit beam directions in the lidar frame.
    planes:         (3, 4) the fixture's true planes (front normal, d; n . p = d), base frame, mm.
    """

    cell: SimCell
    T_base_tool: np.ndarray
    true_ranges_mm: np.ndarray
    face: np.ndarray
    directions: np.ndarray
    planes: np.ndarray

    @property
    def n_poses(self) -> int:
        return int(self.T_base_tool.shape[0])

    @property
    def truth(self) -> np.ndarray:
        """(4, 4) the true T_tool_lidar, mm."""
        return np.array(self.cell.T_tool_lidar)


def make_scene(rng: np.random.Generator, n_poses: int = N_POSES, cell: SimCell | None = None) -> Scene:
    """Sample n_poses flange poses of the paper's cell (``sample_tool_poses``) and cast their
    noise-free scans once. cell: default ``paper_cell()`` (inner corner, square fixture); a
    cell with clutter is refused (draws add noise to plate hits only)."""
    cell = paper_cell() if cell is None else cell
    if cell.clutter:
        raise CalibrationError("experiments: the paper's simulation has no clutter; use a cell without it")
    poses = sample_tool_poses(cell, n_poses, rng)
    clean = simulate_campaign(cell, n_poses, None, noise_mm=0.0, T_base_tool=poses)
    ranges = np.array([s.true_ranges_mm for s in clean.sim_scans])
    face = np.array([s.hit_face for s in clean.sim_scans])
    # Sampled poses keep every plate hit inside the working range, so "hits a plate" and
    # "has a noise-free return" coincide; draws rely on it.
    if not np.array_equal(face >= 0, ranges > 0):
        raise CalibrationError("experiments: a plate hit lies outside the scanner's working range")
    R, t = cell.T_base_corner[:3, :3], cell.T_base_corner[:3, 3]
    n = cell.fixture.normals() @ R.T
    return Scene(
        cell=cell,
        T_base_tool=poses,
        true_ranges_mm=ranges,
        face=face,
        directions=clean.scans[0].directions(),
        planes=np.column_stack([n, n @ t]),
    )


def observations(
    scene: Scene, lam_mm: float, rng: np.random.Generator | None, poses: np.ndarray | None = None
) -> PlaneObservations:
    """The true-labelled points of the given scans (indices into the scene, all by default) with
    U[-lam_mm, lam_mm] range noise along each ray, mm.

    The same points as ``simulate_campaign(scene.cell, .., rng, noise_mm=lam_mm,
    T_base_tool=scene.T_base_tool[poses]).observations()`` from the same generator state: one
    uniform draw per beam, scan after scan; a reading pushed out of the working range is lost.
    rng may be None when lam_mm is 0 (nothing is drawn then).
    """
    idx = np.arange(scene.n_poses) if poses is None else np.asarray(poses, dtype=np.int64)
    true = scene.true_ranges_mm[idx]
    face = scene.face[idx]
    reading = true.copy()
    if lam_mm > 0:
        if rng is None:
            raise CalibrationError("experiments: range noise needs a numpy.random.Generator")
        reading = true + rng.uniform(-lam_mm, lam_mm, true.shape)
    beam = scene.cell.beam
    keep = (face >= 0) & (reading >= beam.min_range_mm) & (reading <= beam.max_range_mm)
    scan, col = np.nonzero(keep)
    ray = scene.directions[col]
    return PlaneObservations(scene.T_base_tool[idx], scan, face[keep], ray * reading[keep][:, None], ray)


# --- one scan's corner pose from true labels, and the project's start --------------------------


def _fit_lines(obs: PlaneObservations) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """TLS line of every (scan, face) group: centroid (N, 3, 2) and unit direction (N, 3, 2),
    lidar frame, mm; and the group's points, in (scan, face) order (for the axis signs)."""
    F = 3
    gid = obs.scan * F + obs.face
    G = obs.n_scans * F
    count = np.bincount(gid, minlength=G).astype(float)
    if np.any(count < 2):
        k = int(np.flatnonzero(count < 2)[0])
        raise CalibrationError(f"scan {k // F}: face {k % F} has {int(count[k])} points (need 2 for its line)")
    x, y = obs.xy_mm[:, 0], obs.xy_mm[:, 1]
    mx = np.bincount(gid, weights=x, minlength=G) / count
    my = np.bincount(gid, weights=y, minlength=G) / count
    dx, dy = x - mx[gid], y - my[gid]
    sxx = np.bincount(gid, weights=dx * dx, minlength=G)
    sxy = np.bincount(gid, weights=dx * dy, minlength=G)
    syy = np.bincount(gid, weights=dy * dy, minlength=G)
    scatter = np.stack([np.stack([sxx, sxy], axis=1), np.stack([sxy, syy], axis=1)], axis=1)
    direction = np.linalg.eigh(scatter)[1][:, :, 1]  # largest spread: along the line
    order = np.argsort(gid, kind="stable")
    pieces = np.split(obs.xy_mm[order], np.cumsum(count.astype(np.int64))[:-1])
    return np.column_stack([mx, my]).reshape(-1, F, 2), direction.reshape(-1, F, 2), pieces


def corner_poses_true_labels(obs: PlaneObservations) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form corner pose of every scan with its faces read as labelled (the identity
    reading: line k is face k).

    Returns T_lidar_corner (N, 4, 4, mm) and lines_by_face (N, 3, 2, 2): per scan and face the
    line's point and unit direction, lidar frame, mm. This is the (0, 1, 2) candidate of
    ``corner.corner_candidates_many``, solved by the batched closed form it calls
    (``corner.corner_poses``) for that one reading only: building all six readings per scan
    would cost a third of a draw. Raises DegenerateScanError (a ValueError) naming the scan
    that gives no pose.
    """
    points, directions, pieces = _fit_lines(obs)
    sums = np.array([p.sum(axis=0) for p in pieces]).reshape(-1, 3, 2)
    counts = np.array([len(p) for p in pieces], dtype=float).reshape(-1, 3)
    T, reasons = corner_poses(points, directions, sums[:, 1:], counts[:, 1:])
    for k, why in enumerate(reasons):
        if why:
            raise DegenerateScanError(k, why)
    return T, np.stack([points, directions], axis=2)


def project_start(obs: PlaneObservations) -> tuple[np.ndarray, np.ndarray]:
    """(hand-eye estimate, the project's start), both T_tool_lidar (4, 4, mm): robot-world AX = ZB
    on the closed-form corner poses, then the fixture-aware re-solve (cellcal.calibrate)."""
    T_lc, lines_by_face = corner_poses_true_labels(obs)
    X0 = initial_estimate(obs.T_base_tool, T_lc, "shah")
    return X0, fixture_aware_estimate(obs, X0, T_lc, lines_by_face, "shah")


# --- errors and the bound ----------------------------------------------------------------------


def paper_errors(T_tool_lidar: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(K, 2) the paper's (E_R deg, E_T mm) of K estimates (K, 4, 4) against the truth (4, 4).

    E_R as cellcal.geometry.euler_sum_error_deg (extrinsic 'xyz' Euler angles, each difference
    wrapped into [-180, 180)), for a whole stack at once.
    """
    T = np.asarray(T_tool_lidar, dtype=float).reshape(-1, 4, 4)
    e = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz", degrees=True)
    e0 = Rotation.from_matrix(np.asarray(truth)[:3, :3]).as_euler("xyz", degrees=True)
    d = (e - e0 + 180.0) % 360.0 - 180.0
    return np.column_stack([np.abs(d).sum(axis=1), np.linalg.norm(T[:, :3, 3] - np.asarray(truth)[:3, 3], axis=1)])


@dataclass(frozen=True)
class BoundErrors:
    """What the best possible estimator achieves for one pose set and noise level: the expected
    paper metrics E_R (deg), E_T (mm) and the RMS geodesic rotation (deg) and translation (mm)
    errors of the Gauss-Markov / Cramer-Rao covariance (cellcal.quality.bound)."""

    E_R_deg: float
    E_T_mm: float
    rms_rot_deg: float
    rms_trans_mm: float


def pose_bound(
    scene: Scene,
    lam_mm: float,
    rng: np.random.Generator,
    poses: np.ndarray | None = None,
    n_samples: int = _BOUND_SAMPLES_SCENE,
) -> BoundErrors:
    """The bound for the given scans (indices, all by default) at U[-lam_mm, lam_mm] noise
    (sigma = lam / sqrt 3), taken at the truth on noise-free readings. lam_mm = 0: all zero.
    rng drives the Monte Carlo of the expected E_T (n_samples draws)."""
    if lam_mm == 0:
        return BoundErrors(0.0, 0.0, 0.0, 0.0)
    clean = observations(scene, 0.0, None, poses)
    cov = bound(clean, scene.truth, scene.planes, sigma_from_uniform(lam_mm)).covariance
    if not np.all(np.isfinite(cov)):  # the poses leave a parameter undetermined
        return BoundErrors(np.inf, np.inf, np.inf, np.inf)
    E_R, E_T = expected_paper_errors(cov, scene.truth, rng, n_samples=n_samples)
    return BoundErrors(
        E_R, E_T, float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))), float(np.sqrt(np.trace(cov[3:, 3:])))
    )


# --- one draw ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DrawResult:
    """One simulated draw through the methods. Errors are (E_R deg, E_T mm) rows; a method that
    raised has NaN rows and its message in ``errors``.

    poses:          (N,) scene indices of the scans used.
    handeye:        (2,) the AX = ZB estimate on the corner poses alone.
    paper:          (I + 1, 2) the paper's refinement per iteration (row 0 = the start).
    carlson:        (C + 1, 2) Carlson et al. per iteration (C = 0 rows if not run: shape (0, 2)).
    joint:          (J + 1, 2) the joint estimate per iteration (row 0 = the start; last = result).
    joint_sd:       (2,) norms of the joint estimate's predicted sd: rotation (deg), translation (mm).
    joint_warnings: the uncertainty's observability warnings.
    bound:          (2,) the bound's expected (E_R, E_T) for these scans, NaN if not asked for.
    ms_per_iteration: {"paper", "carlson", "joint", "start" (whole)} in ms, given a timer.
    errors:         {"start" | "paper" | "carlson" | "joint" | "bound": message} for what raised.
    """

    poses: np.ndarray
    handeye: np.ndarray
    paper: np.ndarray
    carlson: np.ndarray
    joint: np.ndarray
    joint_sd: np.ndarray
    joint_warnings: tuple[str, ...]
    bound: np.ndarray
    ms_per_iteration: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)

    @property
    def refused(self) -> bool:
        """The joint estimate vouches for no accuracy: it ran, but its predicted sd exceeds
        REFUSE_SD_ROT_DEG / REFUSE_SD_TRANS_MM or its uncertainty warns about the poses."""
        if "joint" in self.errors or "start" in self.errors:
            return False
        sd_rot, sd_trans = self.joint_sd
        return bool(self.joint_warnings) or not (sd_rot <= REFUSE_SD_ROT_DEG and sd_trans <= REFUSE_SD_TRANS_MM)



def _nan_rows(k: int) -> np.ndarray:
    return np.full((k, 2), np.nan)


def draw(
    scene: Scene,
    lam_mm: float,
    rng: np.random.Generator | None,
    *,
    n_poses: int | None = None,
    paper_iterations: int = PAPER_ITERATIONS,
    carlson_iterations: int = 0,
    joint_iterations: int = JOINT_ITERATIONS,
    with_bound: bool = False,
    timer: Callable[[], float] | None = None,
) -> DrawResult:
    """One draw: n_poses scans drawn at random from the scene's (all of them, in order, if None),
    fresh U[-lam_mm, lam_mm] noise, the project's start, then the paper's refinement
    (paper_iterations, run in full), Carlson's (carlson_iterations, in full, if > 0) and the
    joint estimate (to convergence, at most joint_iterations), all from that start.

    A method that raises a ValueError (every cellcal error is one) is recorded in
    DrawResult.errors with its message; the others still run. timer: a clock in seconds (e.g.
    time.perf_counter) to measure each method's time per iteration; the draw keeps none.
    """
    M = scene.n_poses
    if n_poses is None or n_poses == M:
        idx = np.arange(M)
    else:
        if not 3 <= n_poses <= M:
            raise CalibrationError(f"experiments: n_poses {n_poses} must lie in 3..{M}")
        idx = np.sort(rng.choice(M, size=int(n_poses), replace=False))
    obs = observations(scene, lam_mm, rng, idx)
    truth = scene.truth
    errors: dict[str, str] = {}
    ms: dict[str, float] = {}
    clock = timer if timer is not None else (lambda: np.nan)

    t0 = clock()
    try:
        X_he, X0 = project_start(obs)
    except ValueError as e:
        errors["start"] = str(e)
        X_he = X0 = None
    ms["start"] = 1e3 * (clock() - t0)

    def refined(name, fn, iterations):
        if iterations <= 0:
            return _nan_rows(0)
        if X0 is None:
            return _nan_rows(iterations + 1)
        t = clock()
        try:
            r = fn(obs, X0, iterations=iterations, tol_rot_rad=0.0, tol_trans_mm=0.0)
        except ValueError as e:
            errors[name] = str(e)
            return _nan_rows(iterations + 1)
        ms[name] = 1e3 * (clock() - t) / max(r.iterations, 1)
        return paper_errors(np.array(r.history), truth)

    paper = refined("paper", refine_paper, paper_iterations)
    carlson = refined("carlson", refine_carlson, carlson_iterations)

    joint, sd, warnings = _nan_rows(1), np.full(2, np.nan), ()
    if X0 is not None:
        t = clock()
        try:
            r = solve_joint(obs, X0, iterations=joint_iterations)
            ms["joint"] = 1e3 * (clock() - t) / max(r.iterations, 1)
            joint = paper_errors(np.array(r.history), truth)
            u = uncertainty(r)
            sd = np.array([np.linalg.norm(u.sd_rot_deg), np.linalg.norm(u.sd_trans_mm)])
            warnings = u.warnings
        except ValueError as e:
            errors["joint"] = str(e)

    b = np.full(2, np.nan)
    if with_bound:
        try:
            be = pose_bound(scene, lam_mm, rng, idx, n_samples=_BOUND_SAMPLES_PER_DRAW)
            b = np.array([be.E_R_deg, be.E_T_mm])
        except ValueError as e:
            errors["bound"] = str(e)

    return DrawResult(
        poses=idx,
        handeye=paper_errors(X_he, truth)[0] if X_he is not None else np.full(2, np.nan),
        paper=paper,
        carlson=carlson,
        joint=joint,
        joint_sd=sd,
        joint_warnings=tuple(warnings),
        bound=b,
        ms_per_iteration=ms if timer is not None else {},
        errors=errors,
    )
