"""How well, and how fast, is a sweep's clock offset told from its own points? (a script, not a test)

    python benchmarks/bench_time_offset.py [--seeds 20] [--cases nozzle-250,corner] [--first-seed 1]

Each case simulates --seeds sweeps (cellcal.simsweep.simulate_sweep, forward and back, range
noise U[-2, 2] mm, 50 us of stamp jitter, a hidden clock offset) and runs
cellcal.timeoffset.estimate_time_offset with the calibration named. Cases:

  nozzle-250        the paper's nozzle, two passes at 250 mm/s, offset 4 ms and 8 ms (alternating)
  nozzle-80         the same at the paper's 80 mm/s (a 7.8 s recording)
  nozzle-neg        250 mm/s, offset -5 ms
  corner            the inner corner fixture, 120 mm forward and back at 120 mm/s, offset 6 ms
  nozzle-80-bursts  nozzle-80 with the scans kept in bursts as a loaded recorder delivers them
                    (runs of 20-60 kept, 30-90 dropped: about 40 % kept)
  nozzle-200hz      250 mm/s, the scanner at 200 Hz (scans 1.25 mm apart), offset 6 ms
  nozzle-100hz      the same at 100 Hz (2.5 mm apart: expected unresolved)
  nozzle-wrongcal   250 mm/s, 8 ms, the calibration 0.05 deg and 0.5 mm off the truth
  corner-wrongcal   corner, 6 ms, the calibration 0.05 deg and 0.5 mm off the truth

Columns: ok, the seeds resolved ("auto"; the others are printed with the reason); the sweep's recording length (s), CPU and wall seconds per estimate (mean), the error
against truth.json's time_offset_s (mean and max |error|, ms), the median sd (ms), and the
coverage: the share of seeds with |error| <= 2 sd (a 95 % interval should hold about 95 %).
The load average is printed with the table: on a shared machine the wall figures move with it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellcal.geometry import make_T
from cellcal.simsweep import simulate_sweep
from cellcal.sweep import Sweep
from cellcal.timeoffset import estimate_time_offset

CASES = {
    "nozzle-250": dict(target="nozzle", speed_mm_s=250.0, offsets=(0.004, 0.008)),
    "nozzle-80": dict(target="nozzle", speed_mm_s=80.0, offsets=(0.004, 0.008)),
    "nozzle-80-bursts": dict(target="nozzle", speed_mm_s=80.0, offsets=(0.006,), bursts=True),
    "nozzle-200hz": dict(target="nozzle", speed_mm_s=250.0, offsets=(0.006,), rate_hz=200.0),
    "nozzle-100hz": dict(target="nozzle", speed_mm_s=250.0, offsets=(0.006,), rate_hz=100.0),
    "nozzle-neg": dict(target="nozzle", speed_mm_s=250.0, offsets=(-0.005,)),
    "corner": dict(target="inner-corner", speed_mm_s=120.0, offsets=(0.006,)),
    "nozzle-wrongcal": dict(target="nozzle", speed_mm_s=250.0, offsets=(0.008,), wrong=True),
    "corner-wrongcal": dict(target="inner-corner", speed_mm_s=120.0, offsets=(0.006,), wrong=True),
}


def perturbed(T: np.ndarray, rng: np.random.Generator, deg: float = 0.05, mm: float = 0.5) -> np.ndarray:
    """T composed with a rotation of ``deg`` about a random axis and a shift of ``mm`` along a random direction."""
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    return T @ make_T(R, mm * shift / np.linalg.norm(shift))


def in_bursts(sweep: Sweep, rng: np.random.Generator) -> Sweep:
    """``sweep`` with runs of 20-60 scans kept and 30-90 dropped, the poses all kept."""
    keep = np.zeros(len(sweep.scans), dtype=bool)
    i = 0
    while i < keep.size:
        k = int(rng.integers(20, 60))
        keep[i:i + k] = True
        i += k + int(rng.integers(30, 90))
    return Sweep(sweep.meta, tuple(s for s, k in zip(sweep.scans, keep, strict=True) if k), sweep.pose_stamps_s,
                 sweep.T_base_tool)


def run_case(name: str, seeds: list[int]) -> dict:
    spec = CASES[name]
    cpu, wall, err, sd, length = [], [], [], [], []
    for k, seed in enumerate(seeds):
        offset = spec["offsets"][k % len(spec["offsets"])]
        rng = np.random.default_rng(seed)
        sim = simulate_sweep(rng, target=spec["target"], speed_mm_s=spec["speed_mm_s"], passes=2,
                             time_offset_s=offset, rate_hz=spec.get("rate_hz", 600.0))
        sweep = sim.sweep()
        if spec.get("bursts"):
            sweep = in_bursts(sweep, np.random.default_rng(500 + seed))
        X = sim.truth["T_tool_lidar"]
        if spec.get("wrong"):
            X = perturbed(X, np.random.default_rng(1000 + seed))
        c0, w0 = time.process_time(), time.perf_counter()
        est = estimate_time_offset(sweep, X)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        length.append(sim.motion.duration_s)
        if est.source != "auto":
            print(f"  {name} seed {seed}: {est.source}: {est.message}", file=sys.stderr)
            continue
        err.append((est.offset_s - offset) * 1e3)
        sd.append(est.sd_s * 1e3)
    err_a, sd_a = np.array(err), np.array(sd)
    return {
        "case": name, "seeds": len(seeds), "resolved": len(err), "length_s": float(np.mean(length)),
        "cpu_s": float(np.mean(cpu)), "wall_s": float(np.mean(wall)),
        "mean_err_ms": float(err_a.mean()) if err else float("nan"),
        "max_err_ms": float(np.abs(err_a).max()) if err else float("nan"),
        "sd_ms": float(np.median(sd_a)) if err else float("nan"),
        "coverage": float(np.mean(np.abs(err_a) <= 2.0 * sd_a)) if err else float("nan"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--cases", default=",".join(CASES))
    a = ap.parse_args(argv)
    names = [c.strip() for c in a.cases.split(",") if c.strip()]
    for c in names:
        if c not in CASES:
            ap.error(f"--cases: {c!r} is not one of {', '.join(CASES)}")
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}, "
          f"{os.cpu_count()} cores; seeds {seeds[0]}..{seeds[-1]}")
    head = (f"{'case':16} {'seeds':>5} {'ok':>3} {'length s':>8} {'cpu s':>6} {'wall s':>6} {'mean err ms':>11} "
            f"{'max |err| ms':>12} {'median sd ms':>12} {'|err|<=2sd':>10}")
    print(head)
    print("-" * len(head))
    for c in names:
        r = run_case(c, seeds)
        print(f"{r['case']:16} {r['seeds']:5d} {r['resolved']:3d} {r['length_s']:8.2f} {r['cpu_s']:6.2f} "
              f"{r['wall_s']:6.2f} {r['mean_err_ms']:+11.4f} {r['max_err_ms']:12.4f} {r['sd_ms']:12.4f} "
              f"{r['coverage']:10.0%}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
