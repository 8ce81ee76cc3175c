"""What partial scans add to a stop-and-scan solve (cellcal.partial). Prints a table.

    python benchmarks/bench_partial.py [--seeds 16] [--full 15] [--partial 30] [--faces 2]

Simulated campaigns of the paper's cell (inner corner, U[-2, 2] mm range noise, square fixture
and the paper's fixture errors, optionally clutter): --full poses that show all three faces and
--partial poses that show exactly --faces faces (cellcal.sim.sample_tool_poses(faces=...)), which
the corner extraction rejects. Each campaign is solved with the joint method twice: from its
full scans alone (the same as the whole campaign without the partial step, where rejected
scans carry nothing) and whole (their face points enter). Per case the table gives the mean over
the seeds of the rotation error (deg, norm of log(R_est R_true^T)), the translation error (mm),
the largest reported sd on a rotation and a translation axis, the mean Mahalanobis d^2 of the
6-DoF error under the reported covariance (6 if it is right), the share of the 6 axes whose
|error| <= sd (68.3 % for a covariance that covers at its rate), the scans and points that
entered as partial, and the solve time (BLAS threads as the CLI and the service set them,
api/blas.py).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from api.blas import limit_blas_threads
from cellcal.calibrate import solve
from cellcal.dataset import Campaign
from cellcal.geometry import log_so3
from cellcal.sim import PAPER_FIXTURE_ERRORS_DEG, paper_cell, sample_tool_poses, simulate_campaign
from cellcal.simdata import sim_to_campaign

NOISE_MM = 2.0


def true_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(6,) rotation about tool x, y, z (rad) and translation along them (mm) of T_est - T_true."""
    return np.r_[log_so3(T_est[:3, :3] @ T_true[:3, :3].T), T_est[:3, 3] - T_true[:3, 3]]


def campaign(seed: int, n_full: int, n_partial: int, faces: int, fixture_errors, clutter: bool) -> Campaign:
    cell = paper_cell(plane_error_deg=fixture_errors, clutter=clutter)
    rng = np.random.default_rng(seed)
    poses = np.concatenate([sample_tool_poses(cell, n_full, rng), sample_tool_poses(cell, n_partial, rng, faces=faces)])
    return sim_to_campaign(simulate_campaign(cell, 0, rng, noise_mm=NOISE_MM, T_base_tool=poses))


def row(c: Campaign) -> tuple:
    t0 = time.perf_counter()
    r = solve(c, trust=None)
    dt = time.perf_counter() - t0
    e = true_error(r.T_tool_lidar, c.truth_T_tool_lidar)
    C = r.uncertainty.covariance
    sd = np.sqrt(np.diag(C))
    return (np.degrees(np.linalg.norm(e[:3])), np.linalg.norm(e[3:]), np.degrees(sd[:3]).max(), sd[3:].max(),
            float(e @ np.linalg.solve(C, e)), float(np.mean(np.abs(e) <= sd)), len(r.scans_partial), r.partial_points,
            dt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--full", type=int, default=15)
    ap.add_argument("--partial", type=int, default=30)
    ap.add_argument("--faces", type=int, default=2, choices=(1, 2))
    ap.add_argument("--clutter", action="store_true")
    a = ap.parse_args()
    limit_blas_threads()
    print(f"# {a.seeds} seeds x 2 fixtures, {a.full} full + {a.partial} {a.faces}-face scans, lambda = {NOISE_MM} mm"
          f"{', clutter' if a.clutter else ''}; load {os.getloadavg()[0]:.1f}")
    print(f"{'fixture':14s} {'scans':8s} {'rot deg':>8s} {'trans mm':>8s} {'sd rot':>8s} {'sd mm':>7s} {'d^2':>6s} "
          f"{'<=1sd':>6s} {'partial':>7s} {'points':>7s} {'solve s':>7s}")
    for name, pe in (("square", (0.0, 0.0, 0.0)), ("paper fixture", PAPER_FIXTURE_ERRORS_DEG)):
        rows = {"full only": [], "+ partial": []}
        for s in range(a.seeds):
            c = campaign(1000 + s, a.full, a.partial, a.faces, pe, a.clutter)
            rows["full only"].append(row(Campaign(None, c.meta, c.samples[:a.full], c.truth_T_tool_lidar)))
            rows["+ partial"].append(row(c))
        for label, rs in rows.items():
            m = np.array(rs).mean(axis=0)
            print(f"{name:14s} {label:8s} {m[0]:8.5f} {m[1]:8.4f} {m[2]:8.5f} {m[3]:7.4f} {m[4]:6.2f} "
                  f"{100 * m[5]:5.1f}% {m[6]:7.1f} {m[7]:7.0f} {m[8]:7.3f}")


if __name__ == "__main__":
    main()
