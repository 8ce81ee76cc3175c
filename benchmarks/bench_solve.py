"""Speed of the calibration on a 50-scan simulated campaign: prints a table.

    python benchmarks/bench_solve.py [--repeats 15] [--blas-threads N|default]

Rows: the whole solve (extraction + corner poses + reading + hand-eye start + refinement) per
method (with the default loss "auto"; joint also with loss "linear"), and the extraction's share of it; one refinement iteration per method; and the joint objective solved by
scipy.optimize.least_squares (finite-difference Jacobian, the generic baseline) against
cellcal.joint.solve_joint on the same data and start, as a ratio. Medians over repeats, on
whatever machine runs it (the targets are for 2 cores: whole solve <= 30 ms, one joint
iteration <= 2 ms, joint >= 5x faster than the baseline). BLAS threads as the CLI and the
service set them (api/blas.py: 1 unless CELLCAL_BLAS_THREADS says otherwise); --blas-threads
default measures OpenBLAS's own thread count.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_info

from api.blas import BLAS_THREADS_ENV, limit_blas_threads
from cellcal.calibrate import extract, solve, start_estimate
from cellcal.carlson import refine_carlson
from cellcal.features import extract_corner
from cellcal.features.batch import extract_corners
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.joint import fit_planes_tls, range_residuals, retract, solve_joint
from cellcal.refine import refine_paper
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median, p90) wall time of fn() in ms, after one warm-up call."""
    fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    t = np.array(t) * 1e3
    return float(np.median(t)), float(np.percentile(t, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--blas-threads", default=None, help="N or 'default' (default: as the CLI, api/blas.py)")
    a = ap.parse_args()
    env = dict(os.environ) if a.blas_threads is None else {BLAS_THREADS_ENV: a.blas_threads}
    limit_blas_threads(env)
    blas = sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
    print(f"BLAS threads: {blas} ({env.get(BLAS_THREADS_ENV) or 'CLI default'}); load {os.getloadavg()[0]:.2f}\n")

    cell = paper_cell()
    campaign = sim_to_campaign(simulate_campaign(cell, 50, np.random.default_rng(a.seed), noise_mm=2.0))
    ex = extract(campaign)
    obs = ex.obs
    X0 = start_estimate(ex)
    rows = []

    for method, its in (("joint", 10), ("paper", 10), ("carlson", 10), ("handeye", 0)):
        med, p90 = timed(lambda method=method, its=its: solve(campaign, method, its, trust=None), a.repeats)
        rows.append((f"whole 50-scan solve, {method}" + (f" ({its} it)" if its else ""), med, p90))
    # loss="auto" (the default) adds the residuals' tail test to the linear solve.
    rows.append(("whole 50-scan solve, joint, loss linear", *timed(lambda: solve(campaign, loss="linear", trust=None), a.repeats)))
    rows.append(("  of which extraction + reading + start", *timed(lambda: start_estimate(extract(campaign)), a.repeats)))
    rows.append(("  of which extract (features, corner, reading, check)", *timed(lambda: extract(campaign), a.repeats)))
    kind = campaign.fixture_kind
    scans = [s.scan for s in campaign.samples]
    rows.append(("  of which feature extraction (batched, as solve)", *timed(lambda: extract_corners(scans, kind), a.repeats)))
    rows.append(("  the same scan by scan (extract_corner)", *timed(lambda: [extract_corner(s, kind) for s in scans], a.repeats)))

    def per_iteration(fn, n=20):
        one = timed(lambda: fn(1), a.repeats)[0]
        many = timed(lambda: fn(n + 1), a.repeats)[0]
        return (many - one) / n

    rows.append(("one iteration, joint", per_iteration(lambda k: solve_joint(obs, X0, iterations=k, tol=1e-300)), None))
    rows.append(("one iteration, paper", per_iteration(lambda k: refine_paper(obs, X0, iterations=k, tol_rot_rad=0, tol_trans_mm=0)), None))
    rows.append(("one iteration, carlson", per_iteration(lambda k: refine_carlson(obs, X0, iterations=k, tol_rot_rad=0, tol_trans_mm=0)), None))

    planes0 = fit_planes_tls(obs, X0)
    j = solve_joint(obs, X0, planes0)
    t_joint = timed(lambda: solve_joint(obs, X0, planes0), a.repeats)[0]

    def residual(delta):
        X, planes = retract(X0, planes0, delta)
        return range_residuals(obs, X, planes)

    def baseline():
        return least_squares(residual, np.zeros(15), method="trf", jac="2-point", x_scale="jac", xtol=1e-12, ftol=1e-12)

    t_base = timed(baseline, max(3, a.repeats // 3))[0]
    b = baseline()
    Xb, _ = retract(X0, planes0, b.x)
    rows.append(("joint solve (solve_joint)", t_joint, None))
    rows.append(("same objective, scipy least_squares", t_base, None))

    print(f"{'what':52s} {'median ms':>10s} {'p90 ms':>8s}")
    for name, med, p90 in rows:
        print(f"{name:52s} {med:10.2f} {'' if p90 is None else f'{p90:8.2f}'}")
    print(f"\nleast_squares / solve_joint time ratio: {t_base / t_joint:.1f}x "
          f"({b.nfev} residual evaluations vs {j.iterations} joint iterations)")
    print(f"agreement: {rotation_error_deg(Xb, j.T_tool_lidar):.2e} deg, {translation_error_mm(Xb, j.T_tool_lidar):.2e} mm")
    print(f"points: {obs.scan.size} on {obs.n_scans} scans")


if __name__ == "__main__":
    main()
