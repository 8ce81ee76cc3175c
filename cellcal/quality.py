"""How well a pose set and a solve determine T_tool_lidar: covariance, best-achievable bound,
and plain-words observability warnings.

The six parameters are those of cellcal.joint: a rotation dw about the tool axes x, y, z (rad;
R = exp(dw) R_est, so dw is the rotation error expressed in the tool frame) and a translation
along the tool axes x, y, z (mm). The fixture planes are nuisance parameters: every covariance
here is the marginal over them (the Schur complement of their block in the information).
That covariance, sigma^2 times the inverse range information, is the joint least squares' own
(cellcal.joint); an estimator that iterates something else (the paper's and Carlson's
refinements) gets the covariance of its own fixed point from ``fixed_point_uncertainty``
(the delta method), and an estimate without either has none.

To compare rotations with translations (condition number, weakest direction) a rotation is
turned into a length by a characteristic lever, ``length_mm`` (default 1000 mm, about the
scanner-to-fixture distance): 1 mrad counts as 1 mm. The condition number and the warnings
refer translations to the tool-fixed point the data determine best (``reference_point_mm``,
near the scanned region), not to the lidar's origin: see the comment before
``reference_point_mm`` for why.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.errors import CalibrationError
from cellcal.geometry import exp_so3, log_so3
from cellcal.joint import JointResult, jacobian
from cellcal.observations import PlaneObservations

__all__ = [
    "CONDITION_LIMIT",
    "CORRELATION_LIMIT",
    "FIXED_POINT_PROBES",
    "LENGTH_MM",
    "PARAMETER_NAMES",
    "Uncertainty",
    "bound",
    "expected_paper_errors",
    "fixed_point_uncertainty",
    "marginal_information",
    "observability_warnings",
    "reference_point_mm",
    "scalar_errors",
    "sigma_from_uniform",
    "uncertainty",
]

# The six parameters of every (6, 6) matrix here, in order.
PARAMETER_NAMES = (
    "rotation about tool x",
    "rotation about tool y",
    "rotation about tool z",
    "translation along tool x",
    "translation along tool y",
    "translation along tool z",
)
LENGTH_MM = 1000.0
# Two parameters this correlated cannot be told apart well by the data (the threshold
# ROS-Industrial's calibration tools flag, too).
CORRELATION_LIMIT = 0.8
# Condition number of the scaled 6 x 6 information (translations referred to the best-fixed
# point) above which the pose set is called poor. In the simulated paper cell varied sets of
# 10-50 poses give 20-40 and 5 poses ~200; 20 poses turning about one tool axis with a 0.3 deg
# wobble about the others give ~3000.
CONDITION_LIMIT = 1000.0
# Eigenvalues below this fraction of the largest count as zero: the direction is not determined.
_SINGULAR = 1e-10
_N_X = 6
_AXES = "xyz"
_LIDAR_AXIS_NAMES = ("the lidar's 0 deg beam", "the lidar's 90 deg beam", "the scan plane's normal")


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """Uncertainty of T_tool_lidar (eq=False: it holds arrays).

    covariance:       (6, 6) of (rotation about tool x, y, z [rad], translation along tool
                      x, y, z [mm]), marginal over the planes, scaled by sigma^2. Parameters
                      the poses do not determine have variance inf, and nan covariances.
    sd_rot_deg:       (3,) standard deviations of the rotations, deg.
    sd_trans_mm:      (3,) standard deviations of the translations, mm.
    correlation:      (6, 6) correlation matrix (nan where a variance is inf).
    condition_number: of the 6 x 6 information with rotations scaled by length_mm (so units are
                      comparable: 1 mrad ~ 1 mm) and translations referred to
                      reference_point_mm (see observability_warnings); inf if singular.
    reference_point_mm: (3,) tool-frame point (mm) whose position the data determine best.
    warnings:         plain-words observability warnings (see observability_warnings).
    sigma_mm:         the range noise sigma the covariance is scaled by, mm.
    length_mm:        the lever used for the scaling, mm.
    basis:            how the covariance was computed: "information" (sigma^2 times the inverse
                      range information: the joint least squares' own covariance) or
                      "fixed point" (delta method of an iterated estimator, see
                      fixed_point_uncertainty).
    remainder:        (6,) for basis "fixed point": the estimated step (rad, mm) still separating
                      the estimate from its iteration's fixed point; None otherwise.
    contraction:      for basis "fixed point": spectral radius of the iteration's Jacobian at
                      the estimate (< 1: it converges there); None otherwise.
    """

    covariance: np.ndarray
    sd_rot_deg: np.ndarray
    sd_trans_mm: np.ndarray
    correlation: np.ndarray
    condition_number: float
    reference_point_mm: np.ndarray
    warnings: tuple[str, ...]
    sigma_mm: float
    length_mm: float
    basis: str = "information"
    remainder: np.ndarray | None = None
    contraction: float | None = None


# --- information and covariance ---------------------------------------------------------------


def _check_square(M, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or M.shape[0] < _N_X:
        raise CalibrationError(f"{name} must be a square (n, n) matrix with n >= {_N_X}, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise CalibrationError(f"{name} holds non-finite values")
    if not np.allclose(M, M.T, rtol=1e-8, atol=1e-12 * np.abs(M).max()):
        raise CalibrationError(f"{name} is not symmetric")
    return 0.5 * (M + M.T)


def marginal_information(information: np.ndarray) -> np.ndarray:
    """(6, 6) information of the first 6 parameters (X) with the rest (planes) marginalised out.

    information: (n, n), n >= 6, parameters ordered as cellcal.joint (X first). The Schur
    complement I_xx - I_xp I_pp^-1 I_px: the inverse of the X block of the covariance (with the
    pseudo-inverse of I_pp when the poses leave part of a plane undetermined).
    """
    I = _check_square(information, "information")
    if I.shape[0] == _N_X:
        return I
    Ixx, Ixp, Ipp = I[:_N_X, :_N_X], I[:_N_X, _N_X:], I[_N_X:, _N_X:]
    s, lam, V, regular = _nuisance_eig(Ipp)
    # A direction the planes' block leaves undetermined carries no information on X either (in
    # a positive semi-definite matrix, I_pp v = 0 implies I_xp v = 0), so the pseudo-inverse
    # gives the marginal exactly.
    W = (Ixp * s[None, :]) @ V[:, regular]
    M = Ixx - (W / lam[regular]) @ W.T
    return 0.5 * (M + M.T)


def _nuisance_eig(Ipp: np.ndarray):
    """Eigen-decomposition of the plane block scaled to a unit diagonal (plane offsets in mm and
    tilts in rad at a few metres differ in scale by ~1e6): (scale (k,), eigenvalues (k,),
    eigenvectors (k, k), bool (k,) which are determined)."""
    dg = np.diag(Ipp)
    s = 1.0 / np.sqrt(np.where(dg > 0, dg, 1.0))
    lam, V = np.linalg.eigh(Ipp * s[:, None] * s[None, :])
    regular = lam > _SINGULAR * max(lam[-1], 0.0)
    return s, lam, V, regular


def _undetermined_faces(information: np.ndarray) -> list[int]:
    """Faces (0, 1, 2, in cellcal.joint's order) whose plane the information leaves partly free."""
    I = _check_square(information, "information")
    if I.shape[0] == _N_X:
        return []
    _, _, V, regular = _nuisance_eig(I[_N_X:, _N_X:])
    if np.all(regular):
        return []
    weight = np.sum(V[:, ~regular] ** 2, axis=1)
    return sorted({int(i) // 3 for i in np.flatnonzero(weight > 1e-6)})


def _scaling(length_mm: float) -> np.ndarray:
    """(6,) factors turning (rad, mm) parameters into (mm-equivalent, mm)."""
    return np.r_[np.full(3, length_mm), np.ones(3)]


def _scaled_eig(info6: np.ndarray, length_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending, (6,)) and eigenvectors ((6, 6) columns) of the information of the
    scaled parameters (L dw, dt): 1 / mm^2 for each."""
    S = _scaling(length_mm)
    M = info6 / S[:, None] / S[None, :]
    return np.linalg.eigh(0.5 * (M + M.T))


def _condition(lam: np.ndarray) -> float:
    return float(lam[-1] / lam[0]) if lam[0] > _SINGULAR * lam[-1] and lam[0] > 0 else np.inf


def _regular_inverse(info6: np.ndarray, length_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pseudo-inverse (6, 6) in rad and mm over the determined directions, bool (6,) which
    scaled eigen-directions are determined, their eigenvectors (6, 6))."""
    lam, V = _scaled_eig(info6, length_mm)
    regular = lam > _SINGULAR * max(lam[-1], 0.0)
    Vr = V[:, regular]
    S = _scaling(length_mm)
    return ((Vr / lam[regular]) @ Vr.T) / S[:, None] / S[None, :], regular, V


def _covariance(info6: np.ndarray, sigma_mm: float, length_mm: float) -> np.ndarray:
    """(6, 6) sigma^2 info6^-1 (rad, mm), with inf variance (nan covariance) on parameters
    touched by directions the information does not determine."""
    inv, regular, V = _regular_inverse(info6, length_mm)
    cov = sigma_mm**2 * inv
    if not np.all(regular):
        touched = np.sum(V[:, ~regular] ** 2, axis=1) > 1e-6
        cov[touched, :] = np.nan
        cov[:, touched] = np.nan
        cov[touched, touched] = np.inf
    return cov


def _from_information(info, sigma_mm: float, length_mm: float, R_tool_lidar=None) -> Uncertainty:
    sigma_mm = _check_sigma(sigma_mm)
    length_mm = _check_length(length_mm)
    cov = _covariance(marginal_information(info), sigma_mm, length_mm)
    return _with_covariance(cov, info, sigma_mm, length_mm, R_tool_lidar)


def _with_covariance(cov, info, sigma_mm: float, length_mm: float, R_tool_lidar, **fields) -> Uncertainty:
    """The Uncertainty of covariance cov (6, 6; rad, mm), with the condition number, reference
    point and warnings of the pose set taken from the information info ((n, n), X first)."""
    info6 = marginal_information(info)
    var = np.diag(cov)
    sd = np.sqrt(var)
    with np.errstate(invalid="ignore"):
        corr = cov / np.outer(sd, sd)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, np.where(np.isfinite(var), 1.0, np.nan))
    c = _reference_point(info6)
    lam, _ = _scaled_eig(_referred(info6, c), length_mm)
    return Uncertainty(
        covariance=cov,
        sd_rot_deg=np.degrees(sd[:3]),
        sd_trans_mm=sd[3:].copy(),
        correlation=corr,
        condition_number=_condition(lam),
        reference_point_mm=c,
        warnings=tuple(observability_warnings(info, length_mm=length_mm, R_tool_lidar=R_tool_lidar)),
        sigma_mm=sigma_mm,
        length_mm=length_mm,
        **fields,
    )


def _check_sigma(sigma_mm) -> float:
    sigma_mm = float(sigma_mm)
    if not (np.isfinite(sigma_mm) and sigma_mm > 0):
        raise CalibrationError(f"sigma_mm must be a finite number > 0, got {sigma_mm}")
    return sigma_mm


def _check_length(length_mm) -> float:
    length_mm = float(length_mm)
    if not (np.isfinite(length_mm) and length_mm > 0):
        raise CalibrationError(f"length_mm must be a finite number > 0, got {length_mm}")
    return length_mm


def uncertainty(
    source: JointResult | np.ndarray,
    sigma_mm: float | None = None,
    *,
    length_mm: float = LENGTH_MM,
    R_tool_lidar: np.ndarray | None = None,
) -> Uncertainty:
    """Covariance of T_tool_lidar from a solve's information.

    source:   a JointResult (its information, its sigma_hat_mm unless sigma_mm is given, and its
              rotation for the warnings' wording), or an (n, n) information matrix per unit range
              variance (X first, as JointResult.information), then sigma_mm is required.
    sigma_mm: range noise sigma, mm; the covariance is sigma^2 times the inverse information.
    length_mm: lever turning rotations into lengths for the condition number and warnings.
    R_tool_lidar: (3, 3) or (4, 4), optional: lets warnings also name tool axes by lidar axis.
    """
    if isinstance(source, JointResult):
        sigma = source.sigma_hat_mm if sigma_mm is None else sigma_mm
        R = source.T_tool_lidar if R_tool_lidar is None else R_tool_lidar
        return _from_information(source.information, sigma, length_mm, R)
    if sigma_mm is None:
        raise CalibrationError("uncertainty: sigma_mm is required with an information matrix")
    return _from_information(source, sigma_mm, length_mm, R_tool_lidar)


def bound(
    obs: PlaneObservations,
    T_tool_lidar: np.ndarray,
    planes: np.ndarray,
    sigma_mm: float,
    *,
    length_mm: float = LENGTH_MM,
) -> Uncertainty:
    """The best achievable covariance of T_tool_lidar for this pose set and noise level.

    sigma^2 (J^T J)^-1 of the range-residual Jacobian (cellcal.joint.jacobian) at the given
    parameters, marginal over the planes: the Cramer-Rao bound for Gaussian range noise of
    standard deviation sigma_mm, and the Gauss-Markov bound (best linear(ised) unbiased
    estimator) for any zero-mean noise of that variance, e.g. uniform U[-lam, lam] with
    sigma = lam / sqrt(3) (``sigma_from_uniform``).
    obs: labelled points (their beams and the poses set the geometry). T_tool_lidar: (4, 4) mm,
    e.g. the truth; planes: (3, 4) rows (n, d), base frame, mm. Because the Jacobian is taken at
    each reading moved along its beam onto its plane, noisy readings give the same bound as
    noise-free ones when the parameters are the true ones.
    """
    J = jacobian(obs, T_tool_lidar, planes)
    R = np.asarray(T_tool_lidar, dtype=float)[:3, :3]
    return _from_information(J.T @ J, sigma_mm, length_mm, R)


def sigma_from_uniform(lam_mm: float) -> float:
    """Standard deviation (mm) of uniform noise U[-lam_mm, lam_mm]: lam / sqrt(3)."""
    lam_mm = float(lam_mm)
    if not (np.isfinite(lam_mm) and lam_mm >= 0):
        raise CalibrationError(f"lam_mm must be a finite number >= 0, got {lam_mm}")
    return lam_mm / np.sqrt(3.0)


# --- the covariance of an iterated estimator ----------------------------------------------------
#
# The paper's and Carlson's refinements are not the least squares the range information
# describes: each iteration X -> F(X, r) fits planes to the points, then solves a relaxed linear
# problem for the pose, so their fixed point X* = F(X*, r) is another estimator, with its own
# (larger) scatter. Differentiating the fixed-point equation gives dX* = (I - M)^-1 G dr, with
# M = dF/dX (6 x 6) and G = dF/dr (6 x P, P readings): Cov X* = sigma^2 A G G^T A^T, A = (I - M)^-1.
# M takes 12 evaluations of F (central differences); G G^T = E[(G z)(G z)^T] for random signs z
# (Rademacher: E[z z^T] = I exactly), so FIXED_POINT_PROBES evaluations of F at readings moved by
# eps z along their beams (one-sided: F is linear over eps) estimate it with a relative error of about sqrt(2 / probes) per
# variance (12 % for 128). The same linearisation estimates how far an estimate stopped by its
# iteration limit still is from X*: (I - M)^-1 (F(X) - X).

FIXED_POINT_PROBES = 128
# Finite-difference steps: small enough that F is linear over them (it curves on the scale of
# the plate sizes and degrees), large against its rounding (~1e-11 mm at ~100 mm).
_H_ROT_RAD = 1e-6
_H_TRANS_MM = 1e-3
_EPS_RANGE_MM = 1e-2


def _moved(X: np.ndarray, d: np.ndarray) -> np.ndarray:
    """X (4, 4) moved by d (6,): R = exp(d[:3]) R_X, t = t_X + d[3:] (this module's parameters)."""
    out = np.array(X, dtype=float)
    out[:3, :3] = exp_so3(d[:3]) @ out[:3, :3]
    out[:3, 3] += d[3:]
    return out


def _difference(Xa: np.ndarray, Xb: np.ndarray) -> np.ndarray:
    """(6,) the d with Xa = _moved(Xb, d): (log(R_a R_b^T) rad, t_a - t_b mm)."""
    return np.r_[log_so3(Xa[:3, :3] @ Xb[:3, :3].T), Xa[:3, 3] - Xb[:3, 3]]


def fixed_point_uncertainty(
    step: Callable[..., np.ndarray],
    n_readings: int,
    T_tool_lidar: np.ndarray,
    information: np.ndarray,
    sigma_mm: float,
    *,
    probes: int = FIXED_POINT_PROBES,
    seed: int = 0,
    length_mm: float = LENGTH_MM,
) -> Uncertainty:
    """Covariance of the fixed point of an iteration, by the delta method (see the comment above).

    step(X) -> X': one iteration of the estimator ((4, 4) -> (4, 4), mm) on its observations;
    step(X, dr) the same with reading i moved by dr[i] mm along its beam (dr (n_readings,)),
    e.g. cellcal.refine.PaperIteration. T_tool_lidar: (4, 4) the estimate (at or near the fixed
    point). information: (n, n) range information at the estimate (X first), for the pose set's
    condition number and warnings only. sigma_mm: range noise sigma (mm); readings are taken as
    independent with that variance. probes, seed: the random-sign probes of G G^T (a fixed seed:
    the same data give the same covariance).
    Returns basis "fixed point" with ``remainder`` (6,), the estimated step (rad, mm) still to the
    fixed point, and ``contraction``, the spectral radius of dF/dX: the iteration converges at the
    estimate only if it is < 1; if not, there is no fixed point to describe and the variances
    are inf (covariances nan).
    """
    sigma_mm = _check_sigma(sigma_mm)
    length_mm = _check_length(length_mm)
    if int(probes) != probes or probes < 12:
        raise CalibrationError(f"probes must be a whole number >= 12, got {probes!r}")
    X = np.asarray(T_tool_lidar, dtype=float)
    F0 = step(X)
    h = np.r_[np.full(3, _H_ROT_RAD), np.full(3, _H_TRANS_MM)]
    M = np.empty((6, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = h[i]
        M[:, i] = (_difference(step(_moved(X, d)), F0) - _difference(step(_moved(X, -d)), F0)) / (2 * h[i])
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    if not rho < 1.0:
        cov = np.full((6, 6), np.nan)
        np.fill_diagonal(cov, np.inf)
        return _with_covariance(
            cov, information, sigma_mm, length_mm, X, basis="fixed point", remainder=np.full(6, np.nan), contraction=rho
        )
    rng = np.random.default_rng(seed)
    GZ = np.empty((int(probes), 6))
    for k in range(int(probes)):
        z = rng.choice((-1.0, 1.0), int(n_readings))
        GZ[k] = _difference(step(X, _EPS_RANGE_MM * z), F0) / _EPS_RANGE_MM
    A = np.linalg.inv(np.eye(6) - M)
    cov = sigma_mm**2 * A @ (GZ.T @ GZ / probes) @ A.T
    return _with_covariance(
        0.5 * (cov + cov.T), information, sigma_mm, length_mm, X, basis="fixed point",
        remainder=A @ _difference(F0, X), contraction=rho,
    )


# --- expected errors ---------------------------------------------------------------------------


def _check_cov6(cov6) -> np.ndarray:
    C = np.asarray(cov6, dtype=float)
    if C.shape != (6, 6):
        raise CalibrationError(f"cov6 must be (6, 6), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise CalibrationError("cov6 holds non-finite values (a parameter the poses do not determine)")
    return 0.5 * (C + C.T)


def scalar_errors(cov6: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm): the RMS errors sqrt(E|dw|^2), sqrt(E|dt|^2) an estimator
    with covariance cov6 (6, 6; rad, mm) has, i.e. the root of the trace of each 3 x 3 block.

    Compare with a Monte Carlo's root mean square of the geodesic rotation error and of |t - t*|.
    (The mean error, not squared, is smaller: for isotropic errors by sqrt(8 / (3 pi)) ~ 0.92.)
    """
    C = _check_cov6(cov6)
    return float(np.degrees(np.sqrt(np.trace(C[:3, :3])))), float(np.sqrt(np.trace(C[3:, 3:])))


def _euler_jacobian(R_true: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(3, 3) d(Euler 'xyz' angles of exp(dw) R_true) / d dw at dw = 0 (rad per rad), central
    differences: the Euler angles the paper's E_R differences (geometry.euler_sum_error_deg)."""
    J = np.empty((3, 3))
    base = Rotation.from_matrix(R_true)
    for i in range(3):
        dw = np.zeros(3)
        dw[i] = h
        plus = (Rotation.from_rotvec(dw) * base).as_euler("xyz")
        minus = (Rotation.from_rotvec(-dw) * base).as_euler("xyz")
        J[:, i] = (np.angle(np.exp(1j * (plus - minus)))) / (2.0 * h)
    return J


def expected_paper_errors(
    cov6: np.ndarray, R_true: np.ndarray, rng: np.random.Generator, n_samples: int = 200_000
) -> tuple[float, float]:
    """(E_R deg, E_T mm): the expected values of the paper's metrics for an unbiased estimator
    with Gaussian errors of covariance cov6 (6, 6; rotation dw about the tool axes in rad, then
    translation in mm) around the truth R_true ((3, 3) or (4, 4) R_tool_lidar).

    E_R = E sum_k |Euler angle difference k| (geometry.euler_sum_error_deg): for small errors the
    Euler angle differences are the linear map D dw, D the Jacobian of the 'xyz' Euler angles at
    R_true (numerical), so each is zero-mean Gaussian and E_R = sum_k sqrt(2 / pi) sd_k exactly
    (to first order). E_T = E |dt|, by Monte Carlo of n_samples draws from rng (relative
    standard error ~ 0.5 / sqrt(n_samples)).
    """
    C = _check_cov6(cov6)
    R = np.asarray(R_true, dtype=float)[:3, :3]
    if not isinstance(rng, np.random.Generator):
        raise CalibrationError("expected_paper_errors: rng must be a numpy.random.Generator")
    D = _euler_jacobian(R)
    sd_euler = np.sqrt(np.maximum(np.diag(D @ C[:3, :3] @ D.T), 0.0))
    E_R = float(np.degrees(np.sqrt(2.0 / np.pi) * sd_euler.sum()))
    dt = rng.multivariate_normal(np.zeros(3), C[3:, 3:], size=int(n_samples), method="eigh")
    E_T = float(np.mean(np.linalg.norm(dt, axis=1)))
    return E_R, E_T


# --- observability warnings ------------------------------------------------------------------
#
# Referred to the lidar's origin, a small turn of the lidar and a shift perpendicular to it move
# points 1-2 m away almost alike, so (rotation about tool x, translation along tool y)-style
# correlations of 0.95 and more appear for every pose set that looks at a small fixture from
# afar: the lever arm, not a flaw of the poses. The checks below therefore refer translations to
# the tool-fixed point whose position the data determine best (it lies near the scanned region):
# what stays correlated or ill-conditioned there is a real weakness of the pose set.


def reference_point_mm(information: np.ndarray) -> np.ndarray:
    """(3,) the tool-frame point (mm) whose position the information determines best.

    information: (n, n) as JointResult.information (or its (6, 6) marginal). With covariance
    blocks C_ww, C_wt, C_tt of (dw, dt), the point c moves by dt_c = dt - c x dw, and
    tr Var(dt_c) = tr C_tt - 2 c . b + c^T (tr(C_ww) I - C_ww) c with b the axial vector of
    C_wt^T - C_wt, minimised in closed form. Directions the information does not determine are
    left out (pseudo-inverse).
    """
    info6 = marginal_information(information)
    return _reference_point(info6)


def _reference_point(info6: np.ndarray) -> np.ndarray:
    C = _regular_inverse(info6, LENGTH_MM)[0]
    Cww, Cwt = C[:3, :3], C[:3, 3:]
    B = Cwt.T - Cwt
    b = np.array([B[2, 1], B[0, 2], B[1, 0]])
    A = np.trace(Cww) * np.eye(3) - Cww
    c, *_ = np.linalg.lstsq(A, b, rcond=1e-12)
    return c


def _referred(info6: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(6, 6) information of (dw, dt_c) with dt_c = dt - c x dw the shift of tool point c (mm)."""
    A = np.eye(6)
    A[3:, :3] = np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])  # dt = dt_c + c x dw
    return A.T @ info6 @ A


def _axis_words(k: int, R_tool_lidar) -> str:
    """'tool x' and, when it lies within ~25 deg of a lidar axis, which one that is."""
    name = f"tool {_AXES[k]}"
    if R_tool_lidar is None:
        return name
    R = np.asarray(R_tool_lidar, dtype=float)[:3, :3]
    along = R[k, :]  # tool axis k in lidar coordinates
    i = int(np.argmax(np.abs(along)))
    if abs(along[i]) > 0.9:
        return f"{name} ({_LIDAR_AXIS_NAMES[i]})"
    return name


def _param_words(i: int, R_tool_lidar) -> str:
    kind = "rotation about" if i < 3 else "translation along"
    return f"{kind} {_axis_words(i % 3, R_tool_lidar)}"


def _others(k: int) -> str:
    return " and ".join(f"tool {_AXES[o]}" for o in range(3) if o != k)


def _advice(i: int) -> str:
    """What kind of pose adds information on parameter i (0-2 rotations, 3-5 translations).

    Poses that all turn about one tool axis a leave both the rotation about a and the shift
    along a undetermined (the whole scene may turn about, or slide along, that line), so either
    needs turns about the other two axes."""
    k = i % 3
    what = "a shift along" if i >= 3 else "a turn about"
    return (
        f"{what} tool {_AXES[k]} only shows when tool {_AXES[k]} points in different directions, so add poses "
        f"that turn the tool about {_others(k)} (by 20 deg or more between poses)"
    )


def _pair_advice(i: int, j: int) -> str:
    """What separates parameters i < j."""
    if i < 3 <= j:
        if i == j - 3:
            return _advice(i)
        return "add poses at clearly different stand-offs (nearer to and farther from the corner)"
    a, b = i % 3, j % 3
    c = 3 - a - b
    return f"add poses that turn the tool about tool {_AXES[c]}, and view the corner from more varied directions"


def _share_words(v: np.ndarray, R_tool_lidar) -> tuple[int, str]:
    share = v**2 / np.sum(v**2)
    order = np.argsort(share)[::-1]
    parts = [f"{_param_words(int(i), R_tool_lidar)} ({100 * share[i]:.0f} %)" for i in order[:3] if share[i] >= 0.1]
    words = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return int(order[0]), words


def _where(c: np.ndarray) -> str:
    return f"translations of the tool-fixed point ({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}) mm the data fix best"


def _singular_warnings(info6: np.ndarray, length_mm: float, R_tool_lidar) -> list[str]:
    lam, V = _scaled_eig(info6, length_mm)
    null = ~(lam > _SINGULAR * max(lam[-1], 0.0))
    if not np.any(null):
        return []
    k = int(null.sum())
    out = [f"these poses leave {k} combination{'s' if k > 1 else ''} of the six parameters undetermined"]
    touched = np.sum(V[:, null] ** 2, axis=1) > 1e-6
    for i in np.flatnonzero(touched):
        out.append(f"{_param_words(int(i), R_tool_lidar)} is not determined by these poses: {_advice(int(i))}")
    return out


def _correlation_warnings(info6_c: np.ndarray, c: np.ndarray, R_tool_lidar) -> list[str]:
    cov = _covariance(info6_c, 1.0, 1.0)
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    out = []
    for i in range(6):
        for j in range(i + 1, 6):
            if abs(corr[i, j]) > CORRELATION_LIMIT:
                out.append(
                    f"{_param_words(i, R_tool_lidar)} and {_param_words(j, R_tool_lidar)} are {abs(corr[i, j]):.2f} "
                    f"correlated ({_where(c)}): the poses hardly tell them apart; {_pair_advice(i, j)}"
                )
    return out


def _condition_warning(info6_c: np.ndarray, c: np.ndarray, length_mm: float, R_tool_lidar) -> list[str]:
    lam, V = _scaled_eig(info6_c, length_mm)
    cond = _condition(lam)
    if cond <= CONDITION_LIMIT:
        return []
    main, words = _share_words(V[:, 0], R_tool_lidar)
    return [
        (f"the poses determine the parameters poorly (condition number {cond:.3g}, rotations scaled by "
        f"{length_mm:g} mm, {_where(c)}); the weakest direction is mostly {words}: {_advice(main)}")
    ]


def observability_warnings(
    information: np.ndarray | None = None,
    *,
    covariance: np.ndarray | None = None,
    length_mm: float = LENGTH_MM,
    R_tool_lidar: np.ndarray | None = None,
) -> list[str]:
    """Plain-words warnings about what the pose set fails to determine; [] for a good set.

    Give either information ((n, n), X first, e.g. JointResult.information, or its (6, 6)
    marginal) or covariance ((6, 6), rad and mm). Warned are: combinations of parameters not
    determined at all (and each parameter they involve); two parameters correlated beyond
    CORRELATION_LIMIT (|rho| > 0.8); and a condition number beyond CONDITION_LIMIT, with the
    weakest eigenvector described (which rotation axis or translation direction it is made of)
    and the kind of pose that would add information. Correlations and condition refer
    translations to ``reference_point_mm`` (see the comment above: at the lidar's own origin the
    lever arm correlates rotations with translations for every pose set). A small standard
    deviation is never a warning. R_tool_lidar ((3, 3) or (4, 4)), if given, lets the warnings
    say which lidar axis a tool axis is.
    """
    length_mm = _check_length(length_mm)
    if (information is None) == (covariance is None):
        raise CalibrationError("observability_warnings: give exactly one of information and covariance")
    faces: list[str] = []
    if information is not None:
        info6 = marginal_information(information)
        faces = [
            f"the plane of face {j} is not determined: its scan lines all lie in one plane; add poses that "
            "tilt the scan plane differently against that face"
            for j in _undetermined_faces(information)
        ]
    else:
        C = np.asarray(covariance, dtype=float)
        if C.shape != (6, 6) or not np.all(np.isfinite(C)):
            raise CalibrationError(f"covariance must be a finite (6, 6) matrix, got shape {C.shape}")
        info6 = np.linalg.pinv(0.5 * (C + C.T), hermitian=True)
    singular = _singular_warnings(info6, length_mm, R_tool_lidar)
    if singular:
        return singular + faces
    c = _reference_point(info6)
    info6_c = _referred(info6, c)
    return (
        _correlation_warnings(info6_c, c, R_tool_lidar) + _condition_warning(info6_c, c, length_mm, R_tool_lidar) + faces
    )
