"""Plane-based refinement of T_tool_lidar: the paper's three-stage iteration (section 4).

Every scan point lies on one of the fixture's planes. With the current estimate X = T_tool_lidar
a point of scan k becomes ``P^ = R_bt^k (R p + t) + t_bt^k`` in the base frame; since lidar
points have z = 0 only the first two columns tau1, tau2 of R enter. One iteration runs five
linear least-squares solves:

1. planes: X fixed, for each face j fit n_j with ``n_j . P^ = 1`` (the paper's formulation: no
   plane passes through the base origin), then normalise n_j (one solve per face);
2. rotation: unit normals fixed, solve Gamma = (tau11, tau12, tau21, tau22, tau31, tau32, t_x,
   t_y, t_z, d_1..d_F) from
   ``n_j^T R_bt^k [tau1 tau2] (px, py)^T + n_j^T R_bt^k t - d_j = -n_j^T t_bt^k``, normalise
   tau1 and tau2, tau3 = tau1 x tau2, project onto a rotation by SVD; keep d_j;
3. translation: R and the planes fixed, solve ``n_j^T R_bt^k t = d_j - n_j^T (R_bt^k R p + t_bt^k)``.

Each per-point design row is ``q^T W_g`` and each right-hand side ``q^T beta_g`` with
q = (px, py, 1), where W_g and beta_g depend only on the point's group g = (scan, face). With the
thin QR ``[q_i^T]_i = Q_g R_g`` of a group's points, that group's sum of squared residuals equals
``|R_g (W_g x - beta_g)|^2`` exactly. So each group's points are reduced once, to a 3 x 3
triangle, and every solve stacks three rows per group instead of one per point: the same least
squares minimiser as the per-point system, at a cost per iteration independent of the number of
points, and without forming normal equations (which would square the condition number).
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cellcal.errors import RefinementError
from cellcal.geometry import is_rigid, log_so3, make_T, orthonormalize
from cellcal.observations import PlaneObservations

__all__ = ["PaperIteration", "RefineResult", "check_iterations", "refine_paper", "point_plane_residuals", "fit_planes_paper"]

# Condition number (after scaling every column to unit norm) above which a least-squares system
# counts as rank deficient: beyond it, double precision leaves fewer than ~6 significant digits.
_MAX_COND = 1e10


@dataclass(frozen=True, eq=False)
class RefineResult:
    """Outcome of :func:`refine_paper`.

    T_tool_lidar: (4, 4) final estimate, mm.
    planes:       (F, 4) rows (n_x, n_y, n_z, d) in the base frame, unit normal, n . p = d (mm):
                  the planes the last translation solve was fitted to (normals from stage 1,
                  distances from stage 2 of the last iteration; with 0 iterations, stage 1 at
                  the start with d = 1 / |n|).
    iterations:   iterations actually run.
    converged:    True if it stopped because the change fell below both tolerances.
    history:      history[0] the start, history[k] the (4, 4) estimate after iteration k.
    rms_mm:       RMS signed point-to-plane distance of all points at the end, mm.
    """

    T_tool_lidar: np.ndarray
    planes: np.ndarray
    iterations: int
    converged: bool
    history: tuple[np.ndarray, ...]
    rms_mm: float


@dataclass(frozen=True, eq=False)
class _Groups:
    """Points reduced per (scan, face) group.

    scan, face: (G,) int, the group's scan index and face label.
    R:          (G, 3, 3) upper-triangular factor of the group's (n_g, 3) matrix of rows
                (px, py, 1), lidar frame, mm (last column dimensionless).
    n_faces:    F.
    """

    scan: np.ndarray
    face: np.ndarray
    R: np.ndarray
    n_faces: int


def refine_paper(
    obs: PlaneObservations,
    T_tool_lidar0: np.ndarray,
    *,
    iterations: int = 10,
    tol_rot_rad: float = 1e-12,
    tol_trans_mm: float = 1e-9,
    callback: Callable[[int, np.ndarray], object] | None = None,
) -> RefineResult:
    """Refine T_tool_lidar with the paper's three-stage plane iteration.

    obs:            labelled plane points of N >= 2 scans, every face with >= 3 points.
    T_tool_lidar0:  (4, 4) rigid start (the corner / AX = XB estimate), mm.
    iterations:     iteration limit (>= 0; 0 returns the start).
    tol_rot_rad, tol_trans_mm: stop once an iteration changes the rotation by less than
                    tol_rot_rad (geodesic, rad) and the translation by less than tol_trans_mm.
    callback:       called as callback(k, T_tool_lidar_k) after iteration k = 1, 2, ...

    Raises RefinementError on too few points or scans, non-finite input, or a rank-deficient
    stage (the message names the stage and the condition number).
    """
    n_iter = check_iterations(iterations)
    X = _check_start(T_tool_lidar0)
    groups = _reduce_groups(obs)

    history = [X.copy()]
    converged = False
    k = 0
    while k < n_iter and not converged:
        k += 1
        X_new, normals, d = _iterate_paper(obs, groups, X)
        d_rot, d_trans = _change(X, X_new)
        X = X_new
        history.append(X.copy())
        if callback is not None:
            callback(k, X.copy())
        converged = d_rot < tol_rot_rad and d_trans < tol_trans_mm
    if k == 0:
        normals, d = _stage_planes(obs, groups, X)

    planes = np.column_stack([normals, d])
    res = point_plane_residuals(obs, X, planes)
    return RefineResult(
        T_tool_lidar=X,
        planes=planes,
        iterations=k,
        converged=converged,
        history=tuple(history),
        rms_mm=float(np.sqrt(np.mean(res**2))),
    )


def _iterate_paper(obs: PlaneObservations, groups: _Groups, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One iteration of the three stages: (X' (4, 4) mm, normals (F, 3), distances (F,) mm)."""
    normals, _ = _stage_planes(obs, groups, X)
    R, d = _stage_rotation(obs, groups, X, normals)
    t = _stage_translation(obs, groups, R, normals, d)
    return make_T(R, t), normals, d


class PaperIteration:
    """refine_paper's iteration as a map X -> X' (4, 4, mm) on fixed observations, and on the same
    observations with their ranges changed: ``step(X, dr)`` moves reading i by dr[i] mm along
    its beam first ((P,), obs order). For cellcal.quality.fixed_point_uncertainty, which calls
    it ~140 times: the groups are reduced from their (x, y, 1) Gram matrices (bincounts) instead
    of a QR of the points, which gives the same least squares (only R^T R enters it)."""

    def __init__(self, obs: PlaneObservations):
        _check_observations(obs)
        self.obs = obs
        F = obs.n_faces
        ids, self._row = np.unique(obs.scan * F + obs.face, return_inverse=True)
        self._scan, self._face, self._n_faces = ids // F, ids % F, F
        self._base = self._reduce(obs.xy_mm)

    @property
    def n_readings(self) -> int:
        return int(self.obs.xy_mm.shape[0])

    def __call__(self, X: np.ndarray, dr: np.ndarray | None = None) -> np.ndarray:
        if dr is None:
            return self._iterate(self._base, X)
        return self._iterate(self._reduce(self.obs.xy_mm + np.asarray(dr, dtype=float)[:, None] * self.obs.ray_xy), X)

    def _groups(self, xy: np.ndarray) -> _Groups:
        G = self._scan.size
        x, y = xy[:, 0], xy[:, 1]
        s = [np.bincount(self._row, w, G) for w in (x * x, x * y, y * y, x, y)]
        n = np.bincount(self._row, minlength=G).astype(float)
        gram = np.stack([np.stack([s[0], s[1], s[3]], -1), np.stack([s[1], s[2], s[4]], -1), np.stack([s[3], s[4], n], -1)], 1)
        lam, V = np.linalg.eigh(gram)
        R = np.sqrt(np.clip(lam, 0.0, None))[:, :, None] * np.swapaxes(V, 1, 2)  # R^T R = gram
        return _Groups(scan=self._scan, face=self._face, R=R, n_faces=self._n_faces)

    def _reduce(self, xy: np.ndarray):
        return self._groups(xy)

    def _iterate(self, data, X: np.ndarray) -> np.ndarray:
        return _iterate_paper(self.obs, data, X)[0]


def point_plane_residuals(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(P,) signed distance n . P - d (mm) of every point to the plane of its face.

    T_tool_lidar: (4, 4) mm. planes: (F, 4) rows (n_x, n_y, n_z, d) in the base frame, unit n, mm.
    """
    planes = np.asarray(planes, dtype=float)
    if planes.ndim != 2 or planes.shape[1] != 4 or planes.shape[0] < obs.n_faces:
        raise RefinementError(f"planes must be (F >= {obs.n_faces}, 4), got {planes.shape}")
    P = obs.points_base(np.asarray(T_tool_lidar, dtype=float))
    plane = planes[obs.face]
    return np.einsum("pi,pi->p", plane[:, :3], P) - plane[:, 3]


def fit_planes_paper(points_base: np.ndarray, face: np.ndarray, n_faces: int) -> np.ndarray:
    """Stage 1 on explicit points: (F, 3) unit normals n_j from ``n_j . P = 1`` per face.

    points_base: (P, 3) points in the base frame, mm. face: (P,) int labels 0..n_faces-1.
    The distance of plane j is 1 / |n_j| before normalisation; the unit normal points from the
    base origin towards the plane.
    """
    pts = np.asarray(points_base, dtype=float)
    face = np.asarray(face).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3 or face.shape[0] != pts.shape[0]:
        raise RefinementError(f"points_base must be (P, 3) with face (P,), got {pts.shape} and {face.shape}")
    if not np.all(np.isfinite(pts)):
        raise RefinementError(f"points_base: {int(np.sum(~np.isfinite(pts).all(axis=1)))} non-finite points")
    _check_face_counts(face, n_faces)
    normals = np.empty((n_faces, 3))
    for j in range(n_faces):
        on_j = pts[face == j]
        n = _lstsq(on_j, np.ones(on_j.shape[0]), f"stage 1 (plane of face {j})")
        normals[j] = n / np.linalg.norm(n)
    return normals


# --- input checks ---------------------------------------------------------------------------


def check_iterations(iterations) -> int:
    """The iteration limit of an estimator (refine_paper, refine_carlson, solve_joint) as an
    int; RefinementError naming ``iterations`` unless it is an integer >= 0."""
    try:
        n = operator.index(iterations)
    except TypeError:
        raise RefinementError(f"iterations must be an integer >= 0, got {iterations!r}") from None
    if n < 0:
        raise RefinementError(f"iterations must be >= 0, got {n}")
    return n


def _check_start(T_tool_lidar0) -> np.ndarray:
    X = np.asarray(T_tool_lidar0, dtype=float)
    if X.shape != (4, 4):
        raise RefinementError(f"T_tool_lidar0 must be (4, 4), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise RefinementError("T_tool_lidar0 holds non-finite values")
    if not is_rigid(X):
        raise RefinementError("T_tool_lidar0 is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return X.copy()


def _check_face_counts(face: np.ndarray, n_faces: int) -> None:
    if n_faces < 1:
        raise RefinementError("no plane points")
    if face.size and (face.min() < 0 or face.max() >= n_faces):
        raise RefinementError(f"face labels must lie in 0..{n_faces - 1}, got {face.min()}..{face.max()}")
    counts = np.bincount(face, minlength=n_faces)
    few = np.flatnonzero(counts < 3)
    if few.size:
        raise RefinementError(f"face {few[0]}: only {counts[few[0]]} points (need at least 3)")


def _check_observations(obs: PlaneObservations) -> None:
    if not np.all(np.isfinite(obs.T_base_tool)):
        bad = np.flatnonzero(~np.isfinite(obs.T_base_tool).all(axis=(1, 2)))
        raise RefinementError(f"scan {bad[0]}: T_base_tool holds non-finite values")
    bad = np.flatnonzero(~np.isfinite(obs.xy_mm).all(axis=1))
    if bad.size:
        raise RefinementError(f"scan {obs.scan[bad[0]]}: {bad.size} non-finite points in xy_mm")
    _check_face_counts(obs.face, obs.n_faces)
    n_seen = np.unique(obs.scan).size
    if n_seen < 2:
        raise RefinementError(f"only {n_seen} scan with plane points (need at least 2)")


# --- the reduction and the three stages ------------------------------------------------------


def _reduce_groups(obs: PlaneObservations) -> _Groups:
    """Validate obs and reduce each (scan, face) group of points to its 3 x 3 QR triangle."""
    _check_observations(obs)
    F = obs.n_faces
    gid = obs.scan * F + obs.face
    ids, inv, counts = np.unique(gid, return_inverse=True, return_counts=True)
    # Zero rows leave R unchanged, so padding every group to the largest one lets a single
    # batched QR reduce them all.
    order = np.argsort(inv, kind="stable")
    slot = np.arange(order.size) - np.repeat(np.cumsum(counts) - counts, counts)
    padded = np.zeros((ids.size, max(int(counts.max()), 3), 3))
    padded[inv[order], slot, :2] = obs.xy_mm[order]
    padded[inv[order], slot, 2] = 1.0
    R = np.linalg.qr(padded, mode="r")
    return _Groups(scan=ids // F, face=ids % F, R=R, n_faces=F)


def _stacked(groups: _Groups, W: np.ndarray, beta: np.ndarray, select=slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Reduced system (3G', U), (3G',) of per-point rows q^T W_g, right sides q^T beta_g.

    W: (G, 3, U), beta: (G, 3); select picks the groups that take part.
    """
    R = groups.R[select]
    A = np.einsum("gij,gju->giu", R, W[select]).reshape(-1, W.shape[2])
    b = np.einsum("gij,gj->gi", R, beta[select]).reshape(-1)
    return A, b


def _stage_planes(obs: PlaneObservations, groups: _Groups, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1: (F, 3) unit normals and (F,) distances 1 / |n| (mm) from n_j . P^ = 1, X fixed."""
    T_base_lidar = obs.T_base_tool[groups.scan] @ X
    # P^ = [tau1_b tau2_b t_b] q with the base-frame columns of T_base_lidar, so W_g = M_g^T.
    W = np.swapaxes(T_base_lidar[:, :3][:, :, [0, 1, 3]], 1, 2)
    beta = np.zeros((W.shape[0], 3))
    beta[:, 2] = 1.0
    normals = np.empty((groups.n_faces, 3))
    dist = np.empty(groups.n_faces)
    for j in range(groups.n_faces):
        A, b = _stacked(groups, W, beta, groups.face == j)
        n = _lstsq(A, b, f"stage 1 (plane of face {j})")
        norm = np.linalg.norm(n)
        normals[j] = n / norm
        dist[j] = 1.0 / norm
    return normals, dist


def _normals_in_tool(obs: PlaneObservations, groups: _Groups, normals: np.ndarray) -> np.ndarray:
    """(G, 3) m_g = R_bt^k^T n_j: each group's plane normal in the tool frame of its scan."""
    return np.einsum("gji,gj->gi", obs.T_base_tool[groups.scan, :3, :3], normals[groups.face])


def _stage_rotation(
    obs: PlaneObservations, groups: _Groups, X: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Stage 2: (3, 3) rotation R_tool_lidar and (F,) plane distances d_j (mm), normals fixed."""
    G, F = groups.scan.size, groups.n_faces
    m = _normals_in_tool(obs, groups, normals)
    W = np.zeros((G, 3, 9 + F))
    W[:, 0, 0:6:2] = m  # px multiplies tau_a1
    W[:, 1, 1:6:2] = m  # py multiplies tau_a2
    W[:, 2, 6:9] = m
    W[np.arange(G), 2, 9 + groups.face] = -1.0
    beta = np.zeros((G, 3))
    beta[:, 2] = -np.einsum("gi,gi->g", normals[groups.face], obs.T_base_tool[groups.scan, :3, 3])
    A, b = _stacked(groups, W, beta)
    gamma = _lstsq(A, b, "stage 2 (rotation)")
    tau1 = gamma[0:6:2] / np.linalg.norm(gamma[0:6:2])
    tau2 = gamma[1:6:2] / np.linalg.norm(gamma[1:6:2])
    R = orthonormalize(np.column_stack([tau1, tau2, np.cross(tau1, tau2)]))
    return R, gamma[9:]


def _stage_translation(
    obs: PlaneObservations, groups: _Groups, R: np.ndarray, normals: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Stage 3: (3,) translation t_tool_lidar (mm), rotation and planes (n_j, d_j) fixed."""
    G = groups.scan.size
    m = _normals_in_tool(obs, groups, normals)
    W = np.zeros((G, 3, 3))
    W[:, 2, :] = m
    beta = np.empty((G, 3))
    beta[:, :2] = -m @ R[:, :2]
    beta[:, 2] = d[groups.face] - np.einsum("gi,gi->g", normals[groups.face], obs.T_base_tool[groups.scan, :3, 3])
    A, b = _stacked(groups, W, beta)
    return _lstsq(A, b, "stage 3 (translation)")


def _lstsq(A: np.ndarray, b: np.ndarray, stage: str) -> np.ndarray:
    """Least-squares solution of A x = b, with columns scaled to unit norm for the rank test.

    A: (M, U), b: (M,). Raises RefinementError naming the stage if the scaled system's
    condition number exceeds _MAX_COND.
    """
    scale = np.linalg.norm(A, axis=0)
    if A.shape[0] < A.shape[1] or np.any(scale == 0.0):
        raise RefinementError(f"{stage}: rank-deficient system (condition number inf)")
    U, s, Vt = np.linalg.svd(A / scale, full_matrices=False)
    cond = s[0] / s[-1] if s[-1] > 0 else np.inf
    if not cond <= _MAX_COND:
        raise RefinementError(f"{stage}: rank-deficient system (condition number {cond:.3g})")
    return (Vt.T @ ((U.T @ b) / s)) / scale


def _change(X_old: np.ndarray, X_new: np.ndarray) -> tuple[float, float]:
    """(rotation change rad, translation change mm) between two (4, 4) estimates."""
    rot = float(np.linalg.norm(log_so3(X_new[:3, :3] @ X_old[:3, :3].T)))
    return rot, float(np.linalg.norm(X_new[:3, 3] - X_old[:3, 3]))
