"""How close is the located nozzle to the truth, and how long does locating take? (a script, not a test)

    python benchmarks/bench_locate.py [--seeds 3] [--speeds 250 80] [--offset-ms 6] [--passes 2]

Simulated sweeps of the paper's nozzle (cellcal/simsweep.py: 120 mm, 2.5 m above the scanner,
the default 300 mm path, --passes passes (forward and back), U[-2, 2] mm range noise, a hidden clock offset of
--offset-ms with 50 us jitter) are built into clouds with the true calibration and

  true   the truth's clock offset,
  auto   cellcal.timeoffset.estimate_time_offset's estimate (when that module is present),
  none   no offset (0 ms),

and cellcal.nozzle.locate_nozzle finds the nozzle in each. Per speed and offset the table gives
the largest |error| of the bottom centre over the seeds per base axis (mm), the largest
|error| / sd (the sd's coverage: about 2 or less if the sd is honest), the axis error (deg), the
cloud's points and the CPU time of locate_nozzle (best of the seeds; this process's CPU, so
loaded cores do not inflate it). The load average is printed with the table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellcal.cloud import build_cloud
from cellcal.nozzle import locate_nozzle
from cellcal.simsweep import simulate_sweep

try:
    from cellcal.timeoffset import estimate_time_offset
except ImportError:  # the auto row needs cellcal/timeoffset.py
    estimate_time_offset = None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--speeds", type=float, nargs="+", default=[250.0, 80.0])
    ap.add_argument("--offset-ms", type=float, default=6.0)
    ap.add_argument("--passes", type=int, default=2)
    a = ap.parse_args()
    print(f"{a.passes} pass(es), hidden clock offset {a.offset_ms:g} ms; load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    print(f"{'speed':>6} {'offset':>7} {'used ms':>8} {'|err| x y z (mm)':>26} {'|err|/sd max':>12} "
          f"{'axis deg':>9} {'points':>9} {'locate CPU s':>12}")
    for speed in a.speeds:
        rows: dict[str, list] = {}
        for seed in range(1, a.seeds + 1):
            sim = simulate_sweep(np.random.default_rng(seed), target="nozzle", speed_mm_s=speed, passes=a.passes,
                                 time_offset_s=a.offset_ms / 1e3)
            sweep, X = sim.sweep(), sim.truth["T_tool_lidar"]
            offsets = {"true": sim.truth["time_offset_s"], "none": 0.0}
            if estimate_time_offset is not None:
                offsets["auto"] = estimate_time_offset(sweep, X).offset_s
            for name, offset_s in offsets.items():
                cloud = build_cloud(sweep, X, offset_s)
                t0 = time.process_time()
                fit = locate_nozzle(cloud.points_mm, 120.0)
                cpu = time.process_time() - t0
                err = fit.center_mm - np.array(sim.truth["center_mm"])
                ang = float(np.degrees(np.arccos(np.clip(fit.axis @ np.array(sim.truth["axis"]), -1, 1))))
                rows.setdefault(name, []).append((offset_s, err, err / fit.center_sd_mm, ang, len(cloud), cpu))
        for name, r in rows.items():
            errs = np.abs(np.array([x[1] for x in r])).max(axis=0)
            z = np.abs(np.array([x[2] for x in r])).max()
            used = max((x[0] for x in r), key=lambda v: abs(v - a.offset_ms / 1e3)) * 1e3
            print(f"{speed:6.0f} {name:>7} {used:8.3f} {errs[0]:8.4f} {errs[1]:8.4f} {errs[2]:8.4f} {z:12.1f} "
                  f"{max(x[3] for x in r):9.4f} {max(x[4] for x in r):9d} {min(x[5] for x in r):12.2f}")


if __name__ == "__main__":
    main()
