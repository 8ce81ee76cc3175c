"""Does a solve's reported 1-sigma cover its true error at the rate it claims? Prints a table.

    python benchmarks/bench_coverage.py [--campaigns 200] [--poses 30] [--workers 2] [--seed 0]

Simulated campaigns of the paper's cell (cellcal.sim.paper_cell, inner corner, U[-2, 2] mm range
noise, --poses flange poses from sample_tool_poses like the service's 30-pose plans), half with
the paper's fixture errors (-0.49, -1.30, -0.41 deg) and half with a square fixture. Every
campaign is solved by every method (joint, paper, carlson; handeye with each start shah, tsai,
park, daniilidis; carlson also with 200 iterations, enough to reach its fixed point) with the
service's default trust limits, and the true error of T_tool_lidar is
taken in the uncertainty's own parametrisation (cellcal.quality): e_w = log(R_est R_true^T),
a rotation about the tool axes (rad), and e_t = t_est - t_true along them (mm).

Per method and fixture the table gives: per-axis coverage of |e_i| <= sd_i (6 axes; a Gaussian
error covered at its claimed rate gives 68.3 %, binomial sd ~3.3 % for 200 campaigns), the
share of the 6-DoF Mahalanobis distance d^2 = e^T C^-1 e within the chi-square(6) 68.3 % and
95 % quantiles (7.04 and 12.59), the mean d^2 (6 if the covariance is right), the median of
(true error / reported sd) over the axes, how many results were trusted, and how many of the
trusted had an error beyond 3 sd on some axis or beyond the chi2_6 99.9 % quantile (22.46).
"No covariance" counts results whose uncertainty is reported as not computed (inf sd).
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import get_context

import numpy as np
from scipy.stats import chi2

from cellcal.calibrate import solve
from cellcal.errors import CalibrationError, UntrustedResultError
from cellcal.geometry import log_so3
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign

# (method, hand-eye start, iteration limit): the service's default limit is 10; Carlson's
# alternation contracts slowly (rate ~0.85-0.9) and needs ~100 to reach its fixed point.
METHODS = (
    ("joint", "shah", 10),
    ("paper", "shah", 10),
    ("carlson", "shah", 10),
    ("carlson", "shah", 200),
    ("handeye", "shah", 0),
    ("handeye", "tsai", 0),
    ("handeye", "park", 0),
    ("handeye", "daniilidis", 0),
)
FIXTURES = (("paper fixture", PAPER_FIXTURE_ERRORS_DEG), ("square", (0.0, 0.0, 0.0)))
NOISE_MM = 2.0
Q68, Q95, Q999 = chi2.ppf(0.6827, 6), chi2.ppf(0.95, 6), chi2.ppf(0.999, 6)


def true_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(6,) (rotation about tool x, y, z rad, translation along tool x, y, z mm) of T_est - T_true."""
    return np.r_[log_so3(T_est[:3, :3] @ T_true[:3, :3].T), T_est[:3, 3] - T_true[:3, 3]]


def one_campaign(job: tuple[int, int, int]) -> list[tuple]:
    """Solve one simulated campaign by every method: [(method, handeye, err (6,), cov (6, 6) or
    None, trusted, message)]."""
    seed, fixture, n_poses = job
    cell = paper_cell(plane_error_deg=FIXTURES[fixture][1])
    rng = np.random.default_rng([seed, fixture])
    campaign = sim_to_campaign(simulate_campaign(cell, n_poses, rng, noise_mm=NOISE_MM))
    truth = np.array(cell.T_tool_lidar)
    out = []
    for method, he, its in METHODS:
        trusted, msg = True, ""
        try:
            r = solve(campaign, method, its, handeye_method=he)
        except UntrustedResultError as e:
            r, trusted, msg = e.result, False, str(e)
        except CalibrationError as e:
            out.append((method, he, None, None, False, f"failed: {e}"))
            continue
        cov = r.uncertainty.covariance if r.uncertainty is not None else None
        out.append((method, he, true_error(r.T_tool_lidar, truth), cov, trusted, msg))
    return out


def summarise(rows: list[tuple]) -> dict:
    err = np.array([r[2] for r in rows if r[2] is not None])
    covs = [r[3] for r in rows if r[2] is not None]
    trusted = np.array([r[4] for r in rows if r[2] is not None], dtype=bool)
    has_cov = np.array([c is not None and np.all(np.isfinite(np.diag(c))) for c in covs])
    s = {"n": len(rows), "failed": sum(r[2] is None for r in rows), "no_cov": int((~has_cov).sum()),
         "trusted": int(trusted.sum())}
    if not has_cov.any():
        return s
    e = err[has_cov]
    C = np.array([c for c, h in zip(covs, has_cov) if h])
    sd = np.sqrt(np.einsum("kii->ki", C))
    z = np.abs(e) / sd
    d2 = np.einsum("ki,ki->k", e, np.linalg.solve(C, e[:, :, None])[:, :, 0])
    t = trusted[has_cov]
    s.update(
        axis_cover=np.mean(z <= 1.0, axis=0),
        d2_68=float(np.mean(d2 <= Q68)),
        d2_95=float(np.mean(d2 <= Q95)),
        d2_mean=float(np.mean(d2)),
        ratio=float(np.median(z)),
        sd_rot_deg=float(np.degrees(np.median(sd[:, :3]))),
        sd_trans_mm=float(np.median(sd[:, 3:])),
        err_rot_deg=float(np.degrees(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))),
        err_trans_mm=float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, axis=1)))),
        trusted_wild=int(np.sum(t & ((z.max(axis=1) > 3.0) | (d2 > Q999)))),
    )
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaigns", type=int, default=200, help="campaigns per fixture")
    ap.add_argument("--poses", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    jobs = [(a.seed + k, f, a.poses) for f in range(len(FIXTURES)) for k in range(a.campaigns)]
    t0 = time.perf_counter()
    with get_context("spawn").Pool(a.workers) as pool:
        results = pool.map(one_campaign, jobs, chunksize=4)
    wall = time.perf_counter() - t0

    print(f"{a.campaigns} campaigns per fixture, {a.poses} poses, U[-{NOISE_MM:g}, {NOISE_MM:g}] mm noise, "
          f"{wall:.0f} s on {a.workers} workers")
    print("per-axis coverage of |error| <= 1 sd: rot x, y, z, trans x, y, z (claimed 68.3 %); "
          f"d2 within chi2_6 68.3 % ({Q68:.2f}) and 95 % ({Q95:.2f}); mean d2 (claimed 6)")
    head = (f"{'fixture':14s} {'method':19s} {'axis coverage %':>29s} {'d2<=68':>6s} {'d2<=95':>6s} {'mean d2':>8s} "
            f"{'err/sd':>6s} {'sd deg':>7s} {'sd mm':>6s} {'rms deg':>7s} {'rms mm':>6s} {'trusted':>7s} {'wild':>4s} "
            f"{'no cov':>6s} {'fail':>4s}")
    print(head)
    for f, (fname, _) in enumerate(FIXTURES):
        for m, (method, he, its) in enumerate(METHODS):
            rows = [results[j][m] for j, job in enumerate(jobs) if job[1] == f]
            s = summarise(rows)
            name = f"{method} ({its} it)" if method != "handeye" else f"handeye ({he})"
            if "axis_cover" in s:
                cov = " ".join(f"{100 * c:4.0f}" for c in s["axis_cover"])
                stats = (f"{cov:>29s} {100 * s['d2_68']:6.1f} {100 * s['d2_95']:6.1f} {s['d2_mean']:8.3g} "
                         f"{s['ratio']:6.2f} {s['sd_rot_deg']:7.4f} {s['sd_trans_mm']:6.3f} {s['err_rot_deg']:7.4f} "
                         f"{s['err_trans_mm']:6.3f}")
                wild = s["trusted_wild"]
            else:
                stats = f"{'(no covariance computed)':>29s} {'':>6s} {'':>6s} {'':>8s} {'':>6s} {'':>7s} {'':>6s} {'':>7s} {'':>6s}"
                wild = 0
            print(f"{fname:14s} {name:19s} {stats} {s['trusted']:3d}/{s['n']:<3d} {wild:4d} {s['no_cov']:6d} {s['failed']:4d}")


if __name__ == "__main__":
    main()
