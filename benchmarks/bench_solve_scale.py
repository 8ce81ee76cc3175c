"""How the stop-and-scan solve grows with the number of scans: prints two tables.

    python benchmarks/bench_solve_scale.py [--sizes 100 1000 3000 10000] [--seed 0] [--noise-mm 2]
                                           [--blas-threads N|default]

Table 1, per size: a simulated campaign of the paper's cell (cellcal.sim.simulate_campaign,
inner corner, U[-noise, noise] mm range noise) written to a temporary campaign directory by one
subprocess, then read and solved with the defaults of cellcal.calibrate.solve (joint, shah
start, loss auto) by a fresh one, so that its peak memory is the solve's alone. Columns: the time
to simulate the campaign (its pose sampler's rejection sampling: not part of a solve), the
solve's wall time, its extraction part (features, corner poses, reading, consistency check),
the features alone (cellcal.features.batch.extract_corners over every scan), how many scans the
careful pass decided (the fast pass, batched or not, does not answer them: counted per scan
with cellcal.features.fast.fast_extract, untimed), the solving process's peak resident memory (ru_maxrss: interpreter, campaign read, solve), the
peak of the solve's own allocations (tracemalloc, in a second, untimed solve), and the rotation
(deg) and translation (mm) error of the result against the simulation's truth.

Table 2: the AX = XB hand-eye starts (cellcal.handeye.solve_axxb, tsai / park / daniilidis)
from every pose pair against the spread pairs of cellcal.handeye.pair_indices, on the same
corner poses of campaigns of 300 and 1,000 scans: error against the truth and wall time.
The solve's own result does not depend on the pairs (the default shah start is per pose and the
joint optimum does not depend on its start), so this is where accuracy could be lost.

The solving process limits BLAS threads as the CLI and the service do (api/blas.py: 1 unless
CELLCAL_BLAS_THREADS or --blas-threads says otherwise; "default" leaves OpenBLAS's own count).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from api.blas import BLAS_THREADS_ENV, limit_blas_threads
from cellcal.calibrate import extract, solve
from cellcal.dataset import read_campaign
from cellcal.features.batch import extract_corners
from cellcal.features.fast import fast_extract
from cellcal.features.feature import DEFAULT_PARAMS
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.handeye import AXXB_METHODS, pair_indices, solve_axxb
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign, write_sim_campaign


def campaign_of(n: int, seed: int, noise_mm: float):
    return sim_to_campaign(simulate_campaign(paper_cell(), n, np.random.default_rng(seed), noise_mm=noise_mm))


def simulate_to(directory: str, n: int, seed: int, noise_mm: float) -> dict:
    """Simulate one size's campaign into directory; returns the simulation's wall time."""
    t0 = time.perf_counter()
    sim = simulate_campaign(paper_cell(), n, np.random.default_rng(seed), noise_mm=noise_mm)
    t_sim = time.perf_counter() - t0
    write_sim_campaign(directory, sim, exist_ok=True)
    return {"sim_s": t_sim}


def solve_dir(directory: str) -> dict:
    """Read and solve the campaign in directory in this process; returns the row as a dict."""
    campaign = read_campaign(directory)
    n = len(campaign.samples)
    t0 = time.perf_counter()
    r = solve(campaign, trust=None)
    t_solve = time.perf_counter() - t0
    t0 = time.perf_counter()
    extract(campaign)
    t_extract = time.perf_counter() - t0
    scans = [s.scan for s in campaign.samples]
    t0 = time.perf_counter()
    extract_corners(scans, campaign.fixture_kind)
    t_features = time.perf_counter() - t0
    kind = campaign.fixture_kind
    fallback = sum(fast_extract(s, kind, DEFAULT_PARAMS) is None for s in scans)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB
    tracemalloc.start()
    solve(campaign, trust=None)
    traced_mb = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    truth = campaign.truth_T_tool_lidar
    return {
        "scans": n, "used": len(r.scans_used), "solve_s": t_solve, "extract_s": t_extract,
        "features_s": t_features, "careful": fallback,
        "rss_mb": rss_mb, "traced_mb": traced_mb,
        "rot_deg": rotation_error_deg(r.T_tool_lidar, truth), "trans_mm": translation_error_mm(r.T_tool_lidar, truth),
    }


def pairs_table(seed: int, noise_mm: float) -> None:
    print(f"\n{'scans':>6s} {'method':>11s} {'pairs':>8s} {'rot err deg':>12s} {'trans err mm':>13s} {'s':>7s}")
    for n in (300, 1000):
        campaign = campaign_of(n, seed, noise_mm)
        ex = extract(campaign)
        G, C, truth = ex.obs.T_base_tool, ex.T_lidar_corner, campaign.truth_T_tool_lidar
        k = ex.obs.n_scans
        for method in AXXB_METHODS:
            for all_pairs in (True, False):
                t0 = time.perf_counter()
                X = solve_axxb(G, C, method, all_pairs=all_pairs)
                dt = time.perf_counter() - t0
                m = k * (k - 1) // 2 if all_pairs else pair_indices(k)[0].size
                print(f"{k:6d} {method:>11s} {m:8d} {rotation_error_deg(X, truth):12.4f} "
                      f"{translation_error_mm(X, truth):13.3f} {dt:7.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 3000, 10000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-mm", type=float, default=2.0)
    ap.add_argument("--simulate", nargs=2, metavar=("N", "DIR"), help=argparse.SUPPRESS)  # a subprocess's task
    ap.add_argument("--solve", metavar="DIR", help=argparse.SUPPRESS)  # another's
    ap.add_argument("--no-pairs", action="store_true", help="skip table 2")
    ap.add_argument("--blas-threads", default=None, help="N or 'default' (default: as the CLI, api/blas.py)")
    a = ap.parse_args()
    limit_blas_threads(dict(os.environ) if a.blas_threads is None else {BLAS_THREADS_ENV: a.blas_threads})
    if a.simulate is not None:
        print(json.dumps(simulate_to(a.simulate[1], int(a.simulate[0]), a.seed, a.noise_mm)))
        return
    if a.solve is not None:
        print(json.dumps(solve_dir(a.solve)))
        return
    print(f"load {os.getloadavg()[0]:.2f}; BLAS threads {a.blas_threads or os.environ.get(BLAS_THREADS_ENV) or 1}")
    print(f"{'scans':>6s} {'used':>6s} {'sim s':>7s} {'solve s':>8s} {'extract s':>10s} {'features s':>11s} "
          f"{'careful':>8s} {'peak RSS MB':>12s} "
          f"{'solve alloc MB':>15s} {'rot err deg':>12s} {'trans err mm':>13s}")
    def run(*args) -> dict:
        out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    for n in a.sizes:
        with tempfile.TemporaryDirectory() as tmp:
            directory = str(Path(tmp) / "campaign")
            r = run("--simulate", str(n), directory, "--seed", str(a.seed), "--noise-mm", str(a.noise_mm))
            r.update(run("--solve", directory, *([] if a.blas_threads is None else ["--blas-threads", a.blas_threads])))
        print(f"{r['scans']:6d} {r['used']:6d} {r['sim_s']:7.1f} {r['solve_s']:8.2f} {r['extract_s']:10.2f} "
              f"{r['features_s']:11.2f} {r['careful']:8d} "
              f"{r['rss_mb']:12.0f} {r['traced_mb']:15.0f} {r['rot_deg']:12.5f} {r['trans_mm']:13.4f}", flush=True)
    if not a.no_pairs:
        pairs_table(a.seed, a.noise_mm)


if __name__ == "__main__":
    main()
