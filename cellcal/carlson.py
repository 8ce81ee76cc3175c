"""The comparator of the paper's section 5.1.3: Carlson, Johansson, Robertsson, IROS 2015.

"Six DOF eye-to-hand calibration from 2D measurements using planar constraints" alternates two
steps from a start X = T_tool_lidar (as Robotlib.jl's calibNAXP does):

1. planes: X fixed, map every point into the base frame and fit each face by PCA: the unit
   normal n_j is the eigenvector of the smallest eigenvalue of the points' covariance, the
   offset d_j = n_j . mu_j with the face's centroid mu_j (n_j is turned so that d_j >= 0);
2. relaxed solve: planes fixed, since lidar points have p_z = 0,
   ``n_j^T R_bt^k [r1 r2] (px, py)^T + n_j^T R_bt^k t = d_j - n_j^T t_bt^k``
   is linear in the 9 unknowns (r1, r2, t); one least-squares solve over all points, then
   r3 = r1 x r2 and [r1 r2 r3] is projected onto the nearest rotation R (SVD);
3. translation: R and the planes fixed, t is solved again by least squares (the relaxed t
   belongs to the unprojected r1, r2).

Both solves work on the per (scan, face) group reduction of cellcal.refine (each group's points
become one 3 x 3 QR triangle, the same minimiser as the per-point system); the PCA of step 1
combines exact per-group centroids and scatter matrices, so no step of an iteration touches the
individual points. Unlike calibNAXP no extra rows are added at p + gamma * (laser line
direction): for a 2D scanner every group's points already span its line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cellcal.errors import RefinementError
from cellcal.geometry import make_T, orthonormalize
from cellcal.observations import PlaneObservations
from cellcal.refine import (
    PaperIteration,
    RefineResult,
    _change,
    _check_face_counts,
    _check_start,
    _Groups,
    _lstsq,
    _normals_in_tool,
    _reduce_groups,
    _stacked,
    _stage_translation,
    check_iterations,
    point_plane_residuals,
)

__all__ = ["CarlsonIteration", "fit_planes_pca", "refine_carlson"]

# A face's second principal spread sqrt(lambda_2) below this fraction of its first leaves the
# normal's tilt about the points' line undetermined. It is a spread (square root of an
# eigenvalue of the scatter), and eigh resolves eigenvalues only to ~eps * lambda_max, so
# exactly collinear points read as a ratio of ~1e8 at most: the bound must stay well below that.
_MAX_SPREAD_RATIO = 1e6


@dataclass(frozen=True, eq=False)
class _Moments:
    """First and second moments of each (scan, face) group's points, in the lidar frame.

    Rows follow the groups of cellcal.refine._reduce_groups (sorted by scan * F + face).
    count:   (G,) number of points.
    mean:    (G, 2) centroid (px, py), mm.
    scatter: (G, 2, 2) sum of (p - mean)(p - mean)^T over the group's points, mm^2.
    """

    count: np.ndarray
    mean: np.ndarray
    scatter: np.ndarray


def refine_carlson(
    obs: PlaneObservations,
    T_tool_lidar0: np.ndarray,
    *,
    iterations: int = 50,
    tol_rot_rad: float = 1e-12,
    tol_trans_mm: float = 1e-9,
    callback: Callable[[int, np.ndarray], object] | None = None,
) -> RefineResult:
    """Refine T_tool_lidar with Carlson et al.'s alternation (PCA planes, relaxed linear solve).

    obs:            labelled plane points of N >= 2 scans, every face with >= 3 points.
    T_tool_lidar0:  (4, 4) rigid start (the corner / AX = XB estimate), mm.
    iterations:     iteration limit (>= 0; 0 returns the start). calibNAXP runs a fixed count;
                    the tolerances below only let it stop once nothing changes any more.
    tol_rot_rad, tol_trans_mm: stop once an iteration changes the rotation by less than
                    tol_rot_rad (geodesic, rad) and the translation by less than tol_trans_mm.
    callback:       called as callback(k, T_tool_lidar_k) after iteration k = 1, 2, ...

    Returns a cellcal.refine.RefineResult whose planes (F, 4) are the PCA planes (unit n, d in
    mm, base frame) both solves of the last iteration used (with 0 iterations: fitted at the
    start). Raises RefinementError on too few points or scans, non-finite input, a face whose
    points do not span a plane, or a rank-deficient solve (the message names the stage and the
    condition number).
    """
    n_iter = check_iterations(iterations)
    X = _check_start(T_tool_lidar0)
    groups = _reduce_groups(obs)
    moments = _group_moments(obs, groups)

    history = [X.copy()]
    converged = False
    k = 0
    while k < n_iter and not converged:
        k += 1
        X_new, normals, d = _iterate_carlson(obs, groups, moments, X)
        d_rot, d_trans = _change(X, X_new)
        X = X_new
        history.append(X.copy())
        if callback is not None:
            callback(k, X.copy())
        converged = d_rot < tol_rot_rad and d_trans < tol_trans_mm
    if k == 0:
        normals, d = _stage_pca_planes(obs, groups, moments, X)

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


def fit_planes_pca(points_base: np.ndarray, face: np.ndarray, n_faces: int) -> np.ndarray:
    """Step 1 on explicit points: (F, 4) planes (n_x, n_y, n_z, d) by PCA per face.

    points_base: (P, 3) points in the base frame, mm. face: (P,) int labels 0..n_faces-1.
    n is the unit eigenvector of the smallest eigenvalue of the face's point covariance, turned
    so that d = n . centroid >= 0 (mm).
    """
    pts = np.asarray(points_base, dtype=float)
    face = np.asarray(face, dtype=np.int64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3 or face.shape[0] != pts.shape[0]:
        raise RefinementError(f"points_base must be (P, 3) with face (P,), got {pts.shape} and {face.shape}")
    if not np.all(np.isfinite(pts)):
        raise RefinementError(f"points_base: {int(np.sum(~np.isfinite(pts).all(axis=1)))} non-finite points")
    _check_face_counts(face, n_faces)
    count = np.bincount(face, minlength=n_faces).astype(float)
    mean = np.stack([np.bincount(face, weights=pts[:, i], minlength=n_faces) for i in range(3)], axis=1)
    mean /= count[:, None]
    dev = pts - mean[face]
    outer = dev[:, :, None] * dev[:, None, :]
    scatter = np.stack(
        [np.bincount(face, weights=outer[:, i, j], minlength=n_faces) for i in range(3) for j in range(3)], axis=1
    ).reshape(n_faces, 3, 3)
    normals, d = _pca_normals(mean, scatter, "PCA plane of face {j}")
    return np.column_stack([normals, d])


def _iterate_carlson(
    obs: PlaneObservations, groups: _Groups, moments: _Moments, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One iteration: (X' (4, 4) mm, PCA normals (F, 3), offsets (F,) mm)."""
    normals, d = _stage_pca_planes(obs, groups, moments, X)
    R = _stage_relaxed_rotation(obs, groups, normals, d)
    t = _stage_translation(obs, groups, R, normals, d)
    return make_T(R, t), normals, d


class CarlsonIteration(PaperIteration):
    """refine_carlson's iteration as ``step(X, dr)`` (see cellcal.refine.PaperIteration)."""

    def _reduce(self, xy: np.ndarray):
        groups = self._groups(xy)
        return groups, _group_moments(self.obs, groups, xy)

    def _iterate(self, data, X: np.ndarray) -> np.ndarray:
        return _iterate_carlson(self.obs, *data, X)[0]


# --- the steps ---------------------------------------------------------------------------------


def _group_moments(obs: PlaneObservations, groups: _Groups, xy: np.ndarray | None = None) -> _Moments:
    """Centroid and centred scatter of every group's lidar points (computed once per call);
    xy: (P, 2) the points to use instead of obs.xy_mm (the same readings moved), mm."""
    xy = obs.xy_mm if xy is None else xy
    F = groups.n_faces
    gid = obs.scan * F + obs.face
    # groups.scan * F + groups.face is sorted and unique, so searchsorted gives each point's row
    row = np.searchsorted(groups.scan * F + groups.face, gid)
    G = groups.scan.size
    count = np.bincount(row, minlength=G).astype(float)
    mean = np.column_stack([np.bincount(row, weights=xy[:, i], minlength=G) for i in range(2)])
    mean /= count[:, None]
    # centring before squaring keeps the small (noise-sized) eigenvalues accurate at 3 m ranges
    dev = xy - mean[row]
    sxx = np.bincount(row, weights=dev[:, 0] * dev[:, 0], minlength=G)
    sxy = np.bincount(row, weights=dev[:, 0] * dev[:, 1], minlength=G)
    syy = np.bincount(row, weights=dev[:, 1] * dev[:, 1], minlength=G)
    scatter = np.stack([np.stack([sxx, sxy], axis=1), np.stack([sxy, syy], axis=1)], axis=1)
    return _Moments(count=count, mean=mean, scatter=scatter)


def _stage_pca_planes(
    obs: PlaneObservations, groups: _Groups, moments: _Moments, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: (F, 3) unit normals and (F,) offsets d_j (mm) by PCA of the base-frame points.

    Each group's points map rigidly, P = A_g p + c_g, so its base-frame centroid is A_g mean_g
    + c_g and its scatter A_g S_g A_g^T; the face's scatter adds the spread of the group
    centroids about the face centroid (parallel-axis theorem): the same covariance as of the
    mapped points themselves.
    """
    F = groups.n_faces
    T_base_lidar = obs.T_base_tool[groups.scan] @ X
    A = T_base_lidar[:, :3, :2]
    mu_g = np.einsum("gij,gj->gi", A, moments.mean) + T_base_lidar[:, :3, 3]
    S_g = np.einsum("gij,gjk,glk->gil", A, moments.scatter, A)
    onehot = (groups.face[None, :] == np.arange(F)[:, None]).astype(float)  # (F, G)
    weight = onehot * moments.count[None, :]
    count = weight.sum(axis=1)
    mu = (weight @ mu_g) / count[:, None]
    dev = mu_g - mu[groups.face]
    S_g = S_g + moments.count[:, None, None] * dev[:, :, None] * dev[:, None, :]
    scatter = np.einsum("fg,gij->fij", onehot, S_g)
    return _pca_normals(mu, scatter, "stage 1 (PCA plane of face {j})")


def _pca_normals(mean: np.ndarray, scatter: np.ndarray, label: str) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) unit normals and (F,) offsets d >= 0 (mm) from centroids (F, 3, mm) and scatters
    (F, 3, 3, mm^2); label names the stage, with {j} for the face.

    A face whose points lie on a line (or at a point) has no normal: the middle spread
    sqrt(lambda_2) of its scatter vanishes against the largest sqrt(lambda_3); the ratio of the
    two is reported as the condition number.
    """
    lam, V = np.linalg.eigh(scatter)
    spread = np.sqrt(np.clip(lam, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(spread[:, 1] > 0, spread[:, 2] / spread[:, 1], np.inf)
    bad = np.flatnonzero(~(cond <= _MAX_SPREAD_RATIO))
    if bad.size:
        j = int(bad[0])
        raise RefinementError(
            f"{label.format(j=j)}: points on a line, rank-deficient (condition number {cond[j]:.3g})"
        )
    normals = V[:, :, 0]
    d = np.einsum("fi,fi->f", normals, mean)
    flip = np.where(d < 0, -1.0, 1.0)
    return normals * flip[:, None], d * flip


def _stage_relaxed_rotation(
    obs: PlaneObservations, groups: _Groups, normals: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """Step 2: (3, 3) rotation R_tool_lidar from the relaxed 9-unknown solve, planes fixed."""
    G = groups.scan.size
    m = _normals_in_tool(obs, groups, normals)
    W = np.zeros((G, 3, 9))
    W[:, 0, 0:3] = m  # px multiplies r1
    W[:, 1, 3:6] = m  # py multiplies r2
    W[:, 2, 6:9] = m
    beta = np.zeros((G, 3))
    beta[:, 2] = d[groups.face] - np.einsum("gi,gi->g", normals[groups.face], obs.T_base_tool[groups.scan, :3, 3])
    A, b = _stacked(groups, W, beta)
    w = _lstsq(A, b, "stage 2 (relaxed rotation and translation)")
    r1, r2 = w[0:3], w[3:6]
    return orthonormalize(np.column_stack([r1, r2, np.cross(r1, r2)]))
