"""Does cloud building keep up with the scanner? (a script, not a test)

    python benchmarks/bench_cloud.py [--seconds 10] [--repeat 3] [--seed 7]

A synthetic sweep of --seconds at the LMS4121R's 600 scans/s of 841 beams (beam i 1/864 kHz
after beam 0, docs/protocols/sick.md), RSSI on every beam, the flange moving at 250 mm/s along a
line while turning at 0.2 rad/s, its poses streamed at 250 Hz (EGM) or 500 Hz (RTDE). Ranges
are drawn in [1000, 2500] mm with the given fraction of returns (the rest 0): 100 % is the worst
case for the cloud, a nozzle 2.5 m away returns far fewer.

Rows:
  build      cellcal.cloud.build_cloud of the whole sweep in memory (best of --repeat): scans
             per second and times real time (600 scans/s; issue 12 asks 20x), by the wall
             clock and by this process's CPU time (what one core would do alone; on a loaded
             machine the wall figure is that divided by the process's share of a core), and
             CPU ns per point.
  plan       the same at 250 Hz, 100 %, with the poses from a planned MoveL (cellcal.trajectory.
             PlannedTrack, one segment over the sweep, 0.25 ms ramps) instead of the stream, as
             a sweep without a pose stream (an ABB without EGM) is mapped: cruising scans by the
             fan path, the ramps beam by beam.
  write      cellcal.sweep.SweepWriter writing the sweep (scans.jsonl + poses.jsonl), once.
  read       cellcal.sweep.read_sweep of that directory (best of --repeat; the files are in
             the page cache after the write): issue 12 asks a 10 s sweep in under 2 s.
  ply / npz  api.cloudio.write_cloud of the built cloud (best of --repeat).
The load average is printed with the table: on a shared machine the figures move with it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from api.cloudio import write_cloud
from cellcal.cloud import build_cloud
from cellcal.geometry import make_T
from cellcal.scan import Scan
from cellcal.scanner_model import LMS4121R
from cellcal.sweep import Sweep, SweepScan, SweepWriter, read_sweep
from cellcal.trajectory import PlannedSegment, PlannedTrack

SCAN_RATE_HZ = 600.0
BEAM_DT_S = 1.0 / 864_000  # the LMS4000's measurement frequency (docs/protocols/sick.md)
SPEED_MM_S = 250.0
YAW_RATE = 0.2  # rad/s
X = make_T(Rotation.from_euler("xyz", [1.5, -2.0, 3.0], degrees=True).as_matrix(), [40.0, -25.0, 120.0])


def make_sweep(seconds: float, pose_rate_hz: float, returns: float, rng) -> Sweep:
    """The synthetic sweep of the module docstring, built in memory."""
    stamps = 100.0 + np.arange(round(seconds * pose_rate_hz) + 1) / pose_rate_hz
    u = stamps - stamps[0]
    T = np.zeros((stamps.size, 4, 4))
    T[:, :3, :3] = Rotation.from_euler("z", YAW_RATE * u[:, None]).as_matrix()
    T[:, 0, 3], T[:, 2, 3], T[:, 3, 3] = SPEED_MM_S * u, 1500.0, 1.0
    n = LMS4121R.n_beams
    t_scan = stamps[0] + 0.005 + np.arange(int((seconds - 0.01) * SCAN_RATE_HZ)) / SCAN_RATE_HZ
    ranges = rng.uniform(1000.0, 2500.0, (t_scan.size, n))
    ranges[rng.random(ranges.shape) >= returns] = 0.0
    rssi = rng.integers(0, 256, (t_scan.size, n)).astype(float)
    scans = tuple(
        SweepScan(j, float(t), Scan(ranges[j], LMS4121R.start_angle_rad, LMS4121R.step_rad, rssi=rssi[j]), BEAM_DT_S)
        for j, t in enumerate(t_scan)
    )
    return Sweep({"format": "cellcal.sweep/1", "target": {"kind": "none"}}, scans, stamps, T)


def best_of(repeat: int, fn) -> tuple[float, float, object]:
    """(best wall time s, best CPU time s of this process, fn's last result) of repeat calls."""
    wall, cpu, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
    return min(wall), min(cpu), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="sweep length, s (default 10)")
    ap.add_argument("--repeat", type=int, default=3, help="timings per row, best kept (default 3)")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} "
          f"on {os.cpu_count()} cores; {a.seconds:g} s sweeps, best of {a.repeat}")
    print(f"{'row':6} {'poses Hz':>8} {'returns':>7} {'scans':>6} {'points':>9} {'wall s':>7} {'scans/s':>8} "
          f"{'x real':>7} {'cpu s':>7} {'scans/cpu-s':>11} {'x real':>7} {'ns/point':>8}")
    for pose_rate in (250.0, 500.0):
        for returns in (1.0, 0.3):
            sweep = make_sweep(a.seconds, pose_rate, returns, rng)
            dt, cpu, cloud = best_of(a.repeat, lambda sweep=sweep: build_cloud(sweep, X))
            rate, cpu_rate = len(sweep.scans) / dt, len(sweep.scans) / cpu
            print(f"{'build':6} {pose_rate:8.0f} {returns:7.0%} {len(sweep.scans):6d} {len(cloud):9d} {dt:7.3f} "
                  f"{rate:8.0f} {rate / SCAN_RATE_HZ:7.1f} {cpu:7.3f} {cpu_rate:11.0f} {cpu_rate / SCAN_RATE_HZ:7.1f} "
                  f"{cpu / max(len(cloud), 1) * 1e9:8.0f}")
    sweep = make_sweep(a.seconds, 250.0, 1.0, rng)
    plan = PlannedTrack([PlannedSegment(sweep.T_base_tool[0], sweep.T_base_tool[-1], float(sweep.pose_stamps_s[0]),
                                        SPEED_MM_S, 1e6)])
    dt, cpu, cloud = best_of(a.repeat, lambda: build_cloud(sweep, X, track=plan))
    rate, cpu_rate = len(sweep.scans) / dt, len(sweep.scans) / cpu
    print(f"{'plan':6} {'':>8} {1.0:7.0%} {len(sweep.scans):6d} {len(cloud):9d} {dt:7.3f} "
          f"{rate:8.0f} {rate / SCAN_RATE_HZ:7.1f} {cpu:7.3f} {cpu_rate:11.0f} {cpu_rate / SCAN_RATE_HZ:7.1f} "
          f"{cpu / max(len(cloud), 1) * 1e9:8.0f}")
    with tempfile.TemporaryDirectory(prefix="bench-cloud-") as tmp:
        d = Path(tmp) / "sweep"
        t = time.perf_counter()
        with SweepWriter.create(d, {"target": {"kind": "none"}}) as w:
            for s in sweep.scans:
                w.add_scan(s.index, s.scan_stamp_s, s.scan, s.beam_dt_s)
            for stamp, pose in zip(sweep.pose_stamps_s, sweep.T_base_tool):
                w.add_pose(float(stamp), pose)
        t_write = time.perf_counter() - t
        size_mb = sum(f.stat().st_size for f in d.iterdir()) / 1e6
        t_read, cpu_read, back = best_of(a.repeat, lambda: read_sweep(d))
        assert len(back.scans) == len(sweep.scans)
        print(f"{'write':6} {250:8d} {1.0:7.0%} {len(sweep.scans):6d} {'':>9} {t_write:7.3f}   ({size_mb:.0f} MB on disk)")
        print(f"{'read':6} {250:8d} {1.0:7.0%} {len(sweep.scans):6d} {'':>9} {t_read:7.3f} {'':8} {'':7} {cpu_read:7.3f}"
              f"   ({len(sweep.scans) / SCAN_RATE_HZ:.1f} s of scanning)")
        cloud = build_cloud(back, X)
        for suffix in ("ply", "npz"):
            t_out, cpu_out, path = best_of(a.repeat, lambda suffix=suffix: write_cloud(Path(tmp) / f"c.{suffix}", cloud))
            print(f"{suffix:6} {'':8} {'':7} {'':6} {len(cloud):9d} {t_out:7.3f} {'':8} {'':7} {cpu_out:7.3f}"
                  f"   ({path.stat().st_size / 1e6:.0f} MB)")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
