"""Joint maximum-likelihood estimate of T_tool_lidar and the three fixture planes.

The paper's refinement (cellcal.refine) alternates linear solves and relaxes the rotation. Here
one Levenberg-Marquardt over all 15 unknowns minimises the range residuals directly, which is
the least-squares (Gauss-Markov, and for Gaussian noise maximum-likelihood) estimate under the
scanner's noise model: each reading is a range along a known beam with independent errors.

Parameters (15, in this order; ``jacobian`` columns follow it):

* 0-2  ``dw``: rotation of X = T_tool_lidar as a left perturbation in the tool frame,
  R = exp(dw) R0 (rad);
* 3-5  ``dt``: translation t = t0 + dt in the tool frame (mm);
* 6 + 3 j .. 8 + 3 j for face j = 0, 1, 2: the plane n_j . P = d_j in the base frame, unit normal
  n_j = normalise(n0_j + a e1_j + b e2_j) with (e1_j, e2_j) = ``tangent_basis(n0_j)``
  (dimensionless), then d_j = d0_j + dd (mm).

Residual of a point P (base frame) on face j seen along beam u (base frame): the range error
that would put the reading on the plane, r = (n_j . P - d_j) / |n_j . u| (mm). With planes
whose normals point along the beams (away from the scanner, as the PCA start is oriented),
r = measured range - range to the plane.

The Jacobian is exact, including the incidence factor: differentiating r = s / |c| (s = n . P - d,
c = n . u) gives dr = (ds - (s / c) dc) / |c|, and since s and c are affine in the point with the
same coefficients (c is s of the direction u, without the plane's offset), that is ds / |c|
evaluated at the point moved along its beam onto the plane, P - (s / c) u. So the 1/|c| weight
is in effect recomputed at every iteration and its own derivative costs nothing extra; the
Levenberg-Marquardt then descends the very objective it tests steps against (holding the weight
fixed instead makes Gauss-Newton aim at a slightly different point than the least-squares one,
and the damping rejects its last steps).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from cellcal.errors import RefinementError
from cellcal.geometry import exp_so3, is_rigid
from cellcal.observations import PlaneObservations
from cellcal.refine import check_iterations

__all__ = [
    "LOSSES", "N_PARAMS", "JointResult", "fit_planes_tls", "jacobian", "range_residuals", "retract", "robust_objective",
    "robust_tail", "robust_weights", "solve_joint", "tangent_basis",
]

N_FACES = 3
N_PARAMS = 6 + 3 * N_FACES
LOSSES = ("linear", "huber")
MIN_POINTS_PER_FACE = 3
MIN_SCANS_PER_FACE = 2
# Lever (mm) that turns a rotation (rad) into a length for the step-size test: about the
# scanner-to-fixture distance, so 1 unit of either moves the points by about as much.
STEP_LENGTH_MM = 1000.0
# Condition number of the column-scaled normal equations above which the 15 parameters are not
# all determined: the normal equations square cond(J), so 1e12 leaves ~4 significant digits.
MAX_CONDITION = 1e12
# A beam this close to parallel to its plane gives no usable range residual.
MIN_ABS_COS = 1e-9
_LAMBDA0 = 1e-6
# The median of |z| for standard normal z (scipy.special.ndtri(0.75)).
_NORMAL_MAD = 0.6744897501960817
_LAMBDA_MAX = 1e10
_LAMBDA_MIN = 1e-12


@dataclass(frozen=True, eq=False)
class JointResult:
    """Outcome of :func:`solve_joint`.

    T_tool_lidar: (4, 4) estimate, mm.
    planes:       (3, 4) rows (n_x, n_y, n_z, d), base frame, unit n, n . P = d (mm).
    iterations:   iterations run (each one Jacobian and one accepted or finally rejected step).
    converged:    True if it stopped on the relative-cost or step-size test, not the limit.
    history:      history[0] the start, then the (4, 4) estimate after each iteration.
    cost:         final sum of w_i (r_i / sigma)^2, sigma = sigma_mm if given, else sigma_hat_mm.
    sigma_hat_mm: range noise estimated from the final residuals, sqrt(sum w r^2 / (m - 15)), mm.
    residuals_mm: (P,) final signed range residuals r (mm), in the order of obs.
    weights:      (P,) final robust weights w (all 1 for loss="linear").
    information:  (15, 15) J^T W J of the range residuals at the solution, per unit range
                  variance (residuals whitened with sigma = 1 mm): the covariance for noise sigma
                  is sigma^2 times its inverse (see cellcal.quality.uncertainty). Parameter order
                  as in this module's docstring.
    """

    T_tool_lidar: np.ndarray
    planes: np.ndarray
    iterations: int
    converged: bool
    history: tuple[np.ndarray, ...]
    cost: float
    sigma_hat_mm: float
    residuals_mm: np.ndarray
    weights: np.ndarray
    information: np.ndarray


# --- the problem, prepared once ---------------------------------------------------------------
#
# Within one (scan, face) group every quantity is an affine function of the point's lidar
# coordinates: with the group's plane normal in the lidar frame (alpha, beta) and offset gamma,
# s = alpha x + beta y + gamma and the incidence cosine c = alpha u_x + beta u_y; the Jacobian row
# of r is (x', y', 1) W_g / |c| with one (3, 15) W_g per group and (x', y') the point moved along
# its beam onto the plane. So the normal equations need only each group's weighted moments of
# (x', y', 1), and every per-point operation is a handful of vector multiplies.


@dataclass(frozen=True, eq=False)
class _Problem:
    """Observations sorted by (scan, face) group, with what every evaluation needs.

    order:   (P,) index into obs of each sorted point (sorted[i] = obs[order[i]]).
    x, y:    (P,) lidar-frame coordinates, mm; ux, uy: (P,) unit beam direction, lidar frame.
    g_scan, g_face: (G,) scan index and face of each non-empty group; starts, counts: (G,) its
             first sorted point and its size.
    R_bt:    (N, 3, 3), t_bt: (N, 3) flange poses, base frame, mm.
    """

    order: np.ndarray
    x: np.ndarray
    y: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    g_scan: np.ndarray
    g_face: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    R_bt: np.ndarray
    t_bt: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.x.size)

    def spread(self, per_group: np.ndarray) -> np.ndarray:
        """(P, ...) each point's copy of a (G, ...) per-group value."""
        return np.repeat(per_group, self.counts, axis=0)

    def group_sums(self, per_point: np.ndarray) -> np.ndarray:
        """(K, G) sums over each group of a (K, P) per-point value (points along the fast axis,
        so every group's sum runs over contiguous memory)."""
        return np.add.reduceat(per_point, self.starts, axis=1)


def _prepare(obs: PlaneObservations) -> _Problem:
    _check_observations(obs)
    gid = obs.scan * N_FACES + obs.face
    order = np.argsort(gid, kind="stable")
    sorted_gid = gid[order]
    # Groups of the sorted ids (np.unique would sort them again).
    starts = np.flatnonzero(np.r_[True, sorted_gid[1:] != sorted_gid[:-1]]) if gid.size else np.zeros(0, dtype=np.int64)
    ids = sorted_gid[starts]
    counts = np.diff(np.r_[starts, gid.size])
    # One column at a time: a (P, 2) copy of the sorted points would double the peak.
    ux, uy = obs.ray_xy[:, 0].take(order), obs.ray_xy[:, 1].take(order)
    norm = np.sqrt(ux * ux + uy * uy)  # _norms of the sorted rays
    ux /= norm
    uy /= norm
    return _Problem(
        order=order,
        x=obs.xy_mm[:, 0].take(order),
        y=obs.xy_mm[:, 1].take(order),
        ux=ux,
        uy=uy,
        g_scan=ids // N_FACES,
        g_face=ids % N_FACES,
        starts=starts,
        counts=counts,
        R_bt=obs.T_base_tool[:, :3, :3].copy(),
        t_bt=obs.T_base_tool[:, :3, 3].copy(),
    )


def _norms(v: np.ndarray) -> np.ndarray:
    """(P,) Euclidean norms of the rows of v (P, 2): np.linalg.norm(v, axis=1) to the bit (the
    same squares summed in the same order), without its generic reduction."""
    x, y = v[:, 0], v[:, 1]
    return np.sqrt(x * x + y * y)


def _check_observations(obs: PlaneObservations) -> None:
    if not isinstance(obs, PlaneObservations):
        raise RefinementError(f"obs must be PlaneObservations, got {type(obs).__name__}")
    bad = np.flatnonzero(~np.isfinite(obs.T_base_tool).all(axis=(1, 2)))
    if bad.size:
        raise RefinementError(f"scan {bad[0]}: T_base_tool holds non-finite values")
    if obs.face.size and (obs.face.min() < 0 or obs.face.max() >= N_FACES):
        raise RefinementError(f"face labels must lie in 0..{N_FACES - 1}, got {obs.face.min()}..{obs.face.max()}")
    norm = _norms(obs.ray_xy)
    bad = np.flatnonzero(~(np.isfinite(norm) & (norm > 0.5)))
    if bad.size:
        raise RefinementError(f"scan {obs.scan[bad[0]]}: {bad.size} beam directions in ray_xy are not unit vectors")
    counts = np.bincount(obs.face, minlength=N_FACES)
    seen = np.bincount(obs.scan * N_FACES + obs.face, minlength=obs.n_scans * N_FACES).reshape(-1, N_FACES) > 0
    for j in range(N_FACES):
        if counts[j] < MIN_POINTS_PER_FACE:
            raise RefinementError(f"face {j}: only {counts[j]} points (need at least {MIN_POINTS_PER_FACE})")
        n_scans = int(seen[:, j].sum())
        if n_scans < MIN_SCANS_PER_FACE:
            raise RefinementError(
                f"face {j}: seen in only {n_scans} scan (need at least {MIN_SCANS_PER_FACE}: one scan line "
                "leaves the plane free to turn about it)"
            )
    if obs.scan.size <= N_PARAMS:
        raise RefinementError(f"only {obs.scan.size} points for {N_PARAMS} unknowns")


def _check_transform(T, name: str) -> np.ndarray:
    X = np.asarray(T, dtype=float)
    if X.shape != (4, 4):
        raise RefinementError(f"{name} must be (4, 4), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise RefinementError(f"{name} holds non-finite values")
    if not is_rigid(X):
        raise RefinementError(f"{name} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return X.copy()


def _check_planes(planes, name: str = "planes") -> np.ndarray:
    p = np.asarray(planes, dtype=float)
    if p.shape != (N_FACES, 4):
        raise RefinementError(f"{name} must be ({N_FACES}, 4) rows (n_x, n_y, n_z, d), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise RefinementError(f"{name} holds non-finite values")
    norm = np.linalg.norm(p[:, :3], axis=1)
    if np.any(norm < 1e-12):
        raise RefinementError(f"{name}: face {int(np.argmin(norm))} has a zero normal")
    # n . P = d is unchanged by scaling the row, so a non-unit normal is taken as that plane.
    return p / norm[:, None]


# --- model and Jacobian -----------------------------------------------------------------------


def tangent_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane perpendicular to the unit normal n (3,).

    Deterministic: e1 is the unit cross product of n with the coordinate axis least aligned with
    it, e2 = n x e1. These are the directions of the normal's two parameters in ``jacobian``.
    """
    n = np.asarray(n, dtype=float).reshape(3)
    axis = np.zeros(3)
    axis[int(np.argmin(np.abs(n)))] = 1.0
    e1 = _cross3(n, axis)
    e1 /= np.sqrt(e1 @ e1)
    return np.vstack([e1, _cross3(n, e1)])


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays (np.cross spends most of its time on axis handling)."""
    out = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


@dataclass(frozen=True, eq=False)
class _Groups:
    """Per-group model at one parameter point: s = alpha x + beta y + gamma, c = alpha u_x +
    beta u_y (alpha, beta, gamma: (G,)), and, if asked for, W: (G, 3, 15): the derivative of s
    is (x, y, 1) W and that of c is (u_x, u_y, 0) W."""

    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    W: np.ndarray | None


def _groups(prob: _Problem, X: np.ndarray, planes: np.ndarray, with_jacobian: bool) -> _Groups:
    R0, t0 = X[:3, :3], X[:3, 3]
    n, d = planes[:, :3], planes[:, 3]
    R_g = prob.R_bt[prob.g_scan]
    t_g = prob.t_bt[prob.g_scan]
    n_g = n[prob.g_face]
    m = np.einsum("gji,gj->gi", R_g, n_g)  # the plane normal in the scan's tool frame
    ab = m @ R0[:, :2]  # ... and in its lidar frame (scan-plane part)
    gamma = m @ t0 + np.einsum("gi,gi->g", n_g, t_g) - d[prob.g_face]
    if not with_jacobian:
        return _Groups(ab[:, 0], ab[:, 1], gamma, None)
    G = prob.g_scan.size
    W = np.zeros((G, 3, N_PARAMS))
    # s = m . (exp(dw) R0 p + t0 + dt) + ...: d s / d dw = (R0 p) x m, d s / d dt = m.
    W[:, 0, 0:3] = _cross3(R0[:, 0], m)
    W[:, 1, 0:3] = _cross3(R0[:, 1], m)
    W[:, 2, 3:6] = m
    # Normal tilts: d s / d a_k = e_k . P_base = (R_bt^T e_k) . (R0 p + t0) + e_k . t_bt.
    E = np.stack([tangent_basis(nj) for nj in n])[prob.g_face]  # (G, 2, 3), base frame
    e_tool = np.einsum("gji,gkj->gki", R_g, E)
    rows = np.arange(G)[:, None]
    cols = 6 + 3 * prob.g_face[:, None] + np.arange(2)
    W[rows, 0, cols] = e_tool @ R0[:, 0]
    W[rows, 1, cols] = e_tool @ R0[:, 1]
    W[rows, 2, cols] = e_tool @ t0 + np.einsum("gkj,gj->gk", E, t_g)
    W[np.arange(G), 2, 8 + 3 * prob.g_face] = -1.0
    return _Groups(ab[:, 0], ab[:, 1], gamma, W)


@dataclass(frozen=True, eq=False)
class _Eval:
    """Point-level model at one parameter point, sorted order: s (P,) signed point-to-plane
    distance (mm), c (P,) n . u (signed incidence cosine), r (P,) = s / |c| (mm), and xp, yp
    (P,) the point moved along its beam onto the plane, lidar frame (mm), made when first
    asked for (a trial step the solve rejects never needs them)."""

    groups: _Groups
    s: np.ndarray
    c: np.ndarray
    r: np.ndarray
    prob: _Problem

    @cached_property
    def _projected(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.prob
        with np.errstate(divide="ignore", invalid="ignore"):
            along = self.s / self.c
        return p.x - along * p.ux, p.y - along * p.uy

    @property
    def xp(self) -> np.ndarray:
        return self._projected[0]

    @property
    def yp(self) -> np.ndarray:
        return self._projected[1]


def _evaluate(prob: _Problem, X: np.ndarray, planes: np.ndarray, with_jacobian: bool) -> _Eval:
    gr = _groups(prob, X, planes, with_jacobian)
    # s = a x + b y + gamma and c = a u_x + b u_y with few (P,) temporaries: at millions of
    # points each is tens of MB, and the solve holds two evaluations at once.
    a, b = prob.spread(gr.alpha), prob.spread(gr.beta)
    s = a * prob.x
    tmp = b * prob.y
    s += tmp
    s += prob.spread(gr.gamma)
    c = np.multiply(a, prob.ux, out=a)
    c += np.multiply(b, prob.uy, out=b)
    del b
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.divide(s, np.abs(c, out=tmp), out=tmp)
    return _Eval(gr, s, c, r, prob)


def _normal_equations(prob: _Problem, ev: _Eval, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(15, 15) J^T W J and (15,) J^T W z of the whitened residuals z = r / sigma.

    omega: (P,) robust weight / (c^2 sigma^2), so that with the row (x', y', 1) W_g of
    ds at the projected point, J^T W J = sum omega W^T q' q'^T W and J^T W z = sum omega s W^T q'.
    """
    xo, yo = omega * ev.xp, omega * ev.yp
    # One per-point row at a time into the (G, 9) group sums: a (9, P) block of them would be
    # the solve's largest allocation (250 MB at 3.5 million points).
    S = np.empty((prob.starts.size, 9))
    tmp = np.empty(prob.n_points)
    for k, (a, b) in enumerate(((xo, ev.xp), (xo, ev.yp), (yo, ev.yp), (xo, None), (yo, None), (omega, None),
                                (xo, ev.s), (yo, ev.s), (omega, ev.s))):
        S[:, k] = np.add.reduceat(a if b is None else np.multiply(a, b, out=tmp), prob.starts)
    M = S[:, [0, 1, 3, 1, 2, 4, 3, 4, 5]].reshape(-1, 3, 3)
    W = ev.groups.W
    G = W.shape[0]
    WtM = np.einsum("gki,gkl->gil", W, M)
    H = WtM.transpose(1, 0, 2).reshape(N_PARAMS, 3 * G) @ W.reshape(3 * G, N_PARAMS)
    g = np.einsum("gki,gk->i", W, S[:, 6:9])
    return 0.5 * (H + H.T), g


def _unsort(prob: _Problem, a: np.ndarray) -> np.ndarray:
    out = np.empty_like(a)
    out[prob.order] = a
    return out


def _check_incidence(prob: _Problem, ev: _Eval, obs: PlaneObservations) -> None:
    bad = np.flatnonzero(~(np.abs(ev.c) > MIN_ABS_COS))
    if bad.size:
        i = prob.order[bad[0]]
        raise RefinementError(
            f"scan {obs.scan[i]}: {bad.size} beams run parallel to their face's plane (face {obs.face[i]}): "
            "no range residual"
        )


def range_residuals(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(P,) signed range residuals r = (n . P - d) / |n . u| (mm) of every point, in obs order.

    T_tool_lidar: (4, 4) mm. planes: (3, 4) rows (n, d), base frame (normals are normalised).
    P is the point and u its beam direction, both mapped to the base frame with T_tool_lidar.
    """
    prob = _prepare(obs)
    X = _check_transform(T_tool_lidar, "T_tool_lidar")
    pl = _check_planes(planes)
    ev = _evaluate(prob, X, pl, with_jacobian=False)
    _check_incidence(prob, ev, obs)
    return _unsort(prob, ev.r)


def jacobian(obs: PlaneObservations, T_tool_lidar: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(P, 15) analytic Jacobian of ``range_residuals`` (mm per parameter unit), rows in obs order.

    Columns: dw (3, rad, left perturbation in the tool frame), dt (3, mm, tool frame), then per
    face j: the normal's two tangent parameters along ``tangent_basis(n_j)`` (dimensionless) and
    dd_j (mm); see the module docstring. Exact, the incidence factor's derivative included.
    """
    prob = _prepare(obs)
    X = _check_transform(T_tool_lidar, "T_tool_lidar")
    pl = _check_planes(planes)
    ev = _evaluate(prob, X, pl, with_jacobian=True)
    _check_incidence(prob, ev, obs)
    Wp = prob.spread(ev.groups.W)
    J = ev.xp[:, None] * Wp[:, 0] + ev.yp[:, None] * Wp[:, 1] + Wp[:, 2]
    return _unsort(prob, J / np.abs(ev.c)[:, None])


def fit_planes_tls(obs: PlaneObservations, T_tool_lidar: np.ndarray) -> np.ndarray:
    """(3, 4) total-least-squares (PCA) planes (n, d) of each face's points, base frame, mm.

    Points and beams are mapped with T_tool_lidar (4, 4); each normal is signed to point along
    the face's beams (away from the scanner), so that range residuals read measured - predicted.
    """
    prob = _prepare(obs)
    X = _check_transform(T_tool_lidar, "T_tool_lidar")
    return _fit_planes_tls(prob, X)


def _fit_planes_tls(prob: _Problem, X: np.ndarray) -> np.ndarray:
    # A group's points are origin + x a0 + y a1 (base frame), so each face's scatter matrix
    # follows from the groups' moments of (x, y, 1): no per-point 3-vectors needed.
    R_g = prob.R_bt[prob.g_scan]
    A = np.concatenate([R_g @ X[:3, :2], (R_g @ X[:3, 3] + prob.t_bt[prob.g_scan])[:, :, None]], axis=2)
    x, y = prob.x, prob.y
    S = prob.group_sums(np.vstack([x * x, x * y, y * y, x, y, np.ones_like(x), prob.ux, prob.uy])).T
    M = S[:, [0, 1, 3, 1, 2, 4, 3, 4, 5]].reshape(-1, 3, 3)
    first = np.einsum("gij,gj->gi", A, S[:, 3:6])  # sum of the group's points
    second = np.einsum("gij,gjk,glk->gil", A, M, A)  # sum of P P^T
    beams = np.einsum("gij,gj->gi", A[:, :, :2], S[:, 6:8])  # sum of the beam directions
    planes = np.empty((N_FACES, 4))
    for j in range(N_FACES):
        on = prob.g_face == j
        count = S[on, 5].sum()
        centre = first[on].sum(axis=0) / count
        scatter = second[on].sum(axis=0) - count * np.outer(centre, centre)
        n = np.linalg.eigh(scatter)[1][:, 0]
        if beams[on].sum(axis=0) @ n < 0:
            n = -n
        planes[j] = (*n, n @ centre)
    return planes


# --- the solver -------------------------------------------------------------------------------


def robust_weights(z: np.ndarray, loss: str, k: float) -> np.ndarray:
    """(P,) IRLS weights of whitened residuals z for the loss."""
    if loss == "linear":
        return np.ones_like(z)
    a = np.abs(z)
    return np.where(a <= k, 1.0, k / np.maximum(a, k))


def robust_objective(z: np.ndarray, loss: str, k: float) -> float:
    """2 sum rho(z): sum z^2 for linear; Huber's rho (quadratic within k, linear beyond) otherwise."""
    if not np.all(np.isfinite(z)):
        return np.inf
    if loss == "linear":
        return float(z @ z)
    a = np.abs(z)
    return float(np.sum(np.where(a <= k, a * a, 2.0 * k * a - k * k)))


def _scale(r: np.ndarray, sigma_mm: float | None, loss: str) -> float:
    """The residual scale (mm) the whitening uses for one iteration."""
    if sigma_mm is not None:
        return sigma_mm
    if loss == "linear":
        return 1.0  # least squares does not depend on it
    # The normal-consistent median absolute deviation about zero (where a fit puts residuals),
    # as scipy.stats.median_abs_deviation(r, center=0, scale="normal") computes it.
    mad = float(np.median(np.abs(r))) / _NORMAL_MAD
    # A fit so good that half the residuals vanish would make every other point an outlier.
    return mad if mad > 0 else max(float(np.sqrt(np.mean(r * r))), 1e-12)


def robust_tail(residuals_mm: np.ndarray, k_sd: float = 4.0) -> tuple[float, float]:
    """(fraction of the residuals beyond k_sd robust sd, that robust sd in mm).

    residuals_mm: (P,) range residuals of a fit, mm. The sd is the normal-consistent MAD about
    zero (the scale the Huber loss whitens by), so outliers do not inflate it; Gaussian noise
    puts 6.3e-5 of its residuals beyond 4 sd, uniform noise none.
    """
    r = np.asarray(residuals_mm, dtype=float)
    sd = _scale(r, None, "huber")
    return float(np.count_nonzero(np.abs(r) > k_sd * sd)) / max(r.size, 1), sd


def retract(X: np.ndarray, planes: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_tool_lidar, planes) moved by delta (N_PARAMS,): rotation (rad, left-multiplied on X's
    rotation), translation (mm), then per plane a step of its normal in its tangent plane (two
    components, rad to first order; renormalised) and of its offset (mm)."""
    Xn = X.copy()
    Xn[:3, :3] = exp_so3(delta[0:3]) @ X[:3, :3]
    Xn[:3, 3] = X[:3, 3] + delta[3:6]
    pn = planes.copy()
    for j in range(N_FACES):
        a, b, dd = delta[6 + 3 * j : 9 + 3 * j]
        n = planes[j, :3] + tangent_basis(planes[j, :3]).T @ np.array([a, b])
        pn[j, :3] = n / np.linalg.norm(n)
        pn[j, 3] = planes[j, 3] + dd
    return Xn, pn


def _step_size_mm(delta: np.ndarray) -> float:
    """Size of a step in mm-equivalents: angles (rotation, normal tilts) times STEP_LENGTH_MM."""
    scale = np.ones(N_PARAMS)
    scale[0:3] = STEP_LENGTH_MM
    for j in range(N_FACES):
        scale[6 + 3 * j : 8 + 3 * j] = STEP_LENGTH_MM
    return float(np.linalg.norm(delta * scale))


def _scaled_condition(H: np.ndarray) -> float:
    """Condition number of H after scaling its rows and columns to a unit diagonal."""
    dg = np.diag(H)
    if not np.all(np.isfinite(H)) or np.any(dg <= 0):
        return np.inf
    s = 1.0 / np.sqrt(dg)
    ev = np.linalg.eigvalsh(H * s[:, None] * s[None, :])
    return float(ev[-1] / ev[0]) if ev[0] > 0 else np.inf


def _check_options(sigma_mm, loss, huber_k, iterations, tol) -> tuple[float | None, int]:
    if loss not in LOSSES:
        raise RefinementError(f"loss {loss!r} is not one of {', '.join(LOSSES)}")
    if sigma_mm is not None:
        sigma_mm = float(sigma_mm)
        if not (np.isfinite(sigma_mm) and sigma_mm > 0):
            raise RefinementError(f"sigma_mm must be a finite number > 0 (or None to estimate it), got {sigma_mm}")
    if not (np.isfinite(huber_k) and huber_k > 0):
        raise RefinementError(f"huber_k must be a finite number > 0, got {huber_k}")
    n_iter = check_iterations(iterations)
    if not (np.isfinite(tol) and tol > 0):
        raise RefinementError(f"tol must be a finite number > 0, got {tol}")
    return sigma_mm, n_iter


def solve_joint(
    obs: PlaneObservations,
    T_tool_lidar0: np.ndarray,
    planes0: np.ndarray | None = None,
    *,
    sigma_mm: float | None = None,
    loss: str = "linear",
    huber_k: float = 1.345,
    iterations: int = 20,
    tol: float = 1e-10,
    callback: Callable[[int, np.ndarray], object] | None = None,
) -> JointResult:
    """Levenberg-Marquardt over T_tool_lidar and the three planes on whitened range residuals.

    obs:           labelled points of faces 0, 1, 2, each with >= 3 points from >= 2 scans.
    T_tool_lidar0: (4, 4) rigid start, mm (e.g. the corner / AX = XB estimate).
    planes0:       (3, 4) start planes (n, d), base frame, mm; None: a TLS fit of each face's
                   points mapped with T_tool_lidar0 (``fit_planes_tls``).
    sigma_mm:      range noise sigma (mm) the residuals are whitened by; None: estimated
                   (Huber then scales its threshold by the normal-consistent MAD of each iteration's
                   residuals about zero).
    loss:          "linear" (least squares) or "huber" (IRLS weights min(1, k / |r / sigma|)).
    huber_k:       Huber threshold in units of sigma.
    iterations, tol: stop after ``iterations`` (the limit, >= 0; 0 returns the start), or once an accepted step lowers the
                   objective by less than tol relative to it, or the step is shorter than
                   sqrt(tol) mm-equivalents (angles times STEP_LENGTH_MM = 1000 mm).
    callback:      called as callback(k, T_tool_lidar_k) after iteration k = 1, 2, ...

    Each residual's 1/|n . u| weight is recomputed at every iteration, with its derivative (see
    the module docstring); a step is accepted only if the objective goes down.
    Raises RefinementError on too few points or scans per face, non-finite input, or normal
    equations too ill-conditioned to determine all 15 parameters (condition number named).
    """
    sigma_mm, n_iter = _check_options(sigma_mm, loss, huber_k, iterations, tol)
    prob = _prepare(obs)
    X = _check_transform(T_tool_lidar0, "T_tool_lidar0")
    planes = _fit_planes_tls(prob, X) if planes0 is None else _check_planes(planes0, "planes0")
    ev = _evaluate(prob, X, planes, with_jacobian=True)
    _check_incidence(prob, ev, obs)

    history = [X.copy()]
    lam = _LAMBDA0
    step_tol = np.sqrt(tol)
    converged = False
    k = 0
    while k < n_iter and not converged:
        k += 1
        sigma = _scale(ev.r, sigma_mm, loss)
        z = ev.r / sigma
        w = robust_weights(z, loss, huber_k)
        H, g = _normal_equations(prob, ev, w / (ev.c * ev.c * sigma * sigma))
        cond = _scaled_condition(H)
        if not cond <= MAX_CONDITION:
            raise RefinementError(
                f"joint solve, iteration {k}: the normal equations are singular (condition number {cond:.3g} "
                f"after scaling, limit {MAX_CONDITION:.0e}): the poses do not determine all 15 parameters"
            )
        obj = robust_objective(z, loss, huber_k)
        D = np.diag(np.diag(H))
        while True:
            delta = np.linalg.solve(H + lam * D, -g)
            X_try, planes_try = retract(X, planes, delta)
            ev_try = _evaluate(prob, X_try, planes_try, with_jacobian=True)
            obj_try = robust_objective(ev_try.r / sigma, loss, huber_k)
            small = _step_size_mm(delta) <= step_tol
            if obj_try <= obj:
                X, planes, ev = X_try, planes_try, ev_try
                converged = small or (obj - obj_try) <= tol * obj_try
                lam = max(lam / 10.0, _LAMBDA_MIN)
                break
            if small or lam >= _LAMBDA_MAX:
                # No decrease even for a vanishing step: the objective is at its floor here.
                converged = small
                break
            lam *= 10.0
        history.append(X.copy())
        if callback is not None:
            callback(k, X.copy())
        if lam >= _LAMBDA_MAX and not converged:
            break

    _check_incidence(prob, ev, obs)
    return _result(prob, X, planes, ev, sigma_mm, loss, huber_k, k, converged, history)


def _result(prob, X, planes, ev, sigma_mm, loss, huber_k, k, converged, history) -> JointResult:
    r = ev.r
    sigma = _scale(r, sigma_mm, loss)
    w = robust_weights(r / sigma, loss, huber_k)
    m = prob.n_points
    sigma_hat = float(np.sqrt(np.sum(w * r * r) / (m - N_PARAMS)))
    info, _ = _normal_equations(prob, ev, w / (ev.c * ev.c))  # whitened with sigma = 1 mm
    sigma_cost = sigma_mm if sigma_mm is not None else sigma_hat
    cost = float(np.sum(w * r * r)) / sigma_cost**2 if sigma_cost > 0 else 0.0
    return JointResult(
        T_tool_lidar=X,
        planes=planes,
        iterations=k,
        converged=converged,
        history=tuple(history),
        cost=cost,
        sigma_hat_mm=sigma_hat,
        residuals_mm=_unsort(prob, r),
        weights=_unsort(prob, w),
        information=info,
    )
