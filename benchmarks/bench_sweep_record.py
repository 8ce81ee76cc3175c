"""Does the service's sweep recorder keep up with the scanner? (a script, not a test)

    python benchmarks/bench_sweep_record.py [--seconds 10] [--repeat 3] [--poll-ms 20]

api/sweeps.py's recorder drains the scanner's buffer and the pose stream every poll into one
cellcal.sweep.SweepWriter. Here it is fed --seconds of the LMS4121R at 600 scans/s (841 beams,
every beam a return, RSSI on each, the SICK driver's device counters in each scan's meta) and
poses at 250 Hz (EGM) or 500 Hz (RTDE), in the batches one poll of --poll-ms would find, from
stand-ins of the drivers (no sockets: the recorder's own cost). The real recorder shares its
process with the drivers' receive threads and the service.

Rows: per pose rate, the recording's scans per second and times real time (600 scans/s), by the
wall clock and by this process's CPU time (best of --repeat), and CPU us per scan; the load
average is printed with the table.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from api.sweeps import SweepOptions, _Job, _Recorder
from cellcal.scan import Scan
from cellcal.scanner_model import LMS4121R
from cellcal.sweep import SweepWriter
from drivers.base import ScanBatch, StampedPose, StampedScan

SCAN_RATE_HZ = 600.0


class _Feed:
    """Scanner and robot stand-ins: each drain takes the next poll's batch of scans and poses."""

    def __init__(self, scan_batches, pose_batches):
        self.scan_batches, self.pose_batches = scan_batches, pose_batches
        self.poses = self
        self.k = self.j = 0

    def latest(self):
        b = self.scan_batches[self.k]
        self.k += 1
        return b

    def take(self):
        b = self.pose_batches[self.j]
        self.j += 1
        return b


def feed(seconds: float, pose_hz: float, poll_s: float, rng) -> tuple[list, list]:
    n = LMS4121R.n_beams
    period_us = round(1e6 / SCAN_RATE_HZ)
    scans = []
    for k in range(int(seconds * SCAN_RATE_HZ)):
        t = 100.0 + k / SCAN_RATE_HZ
        meta = {"scan_counter": k % 65536, "telegram_counter": k % 65536, "time_since_startup_us": k * period_us,
                "time_of_transmission_us": k * period_us + 300, "serial": 1234567, "device_status": 0}
        scan = Scan(np.round(rng.uniform(1000.0, 2500.0, n)), LMS4121R.start_angle_rad, LMS4121R.step_rad,
                    rssi=np.round(rng.uniform(20.0, 250.0, n)), meta=meta)
        scans.append(StampedScan(scan, t, t + 0.002, k % 65536, k % 65536, k * period_us, k * period_us + 300))
    T = np.eye(4)
    poses = [StampedPose(T, 100.0 + i / pose_hz + 0.001, None, 100.0 + i / pose_hz)
             for i in range(int(seconds * pose_hz))]
    polls = int(seconds / poll_s) + 1
    per_scan, per_pose = SCAN_RATE_HZ * poll_s, pose_hz * poll_s
    sb = [ScanBatch(scans[round(i * per_scan):round((i + 1) * per_scan)], 0) for i in range(polls)]
    pb = [ScanBatch(poses[round(i * per_pose):round((i + 1) * per_pose)], 0) for i in range(polls)]
    return sb, pb


def record(scan_batches, pose_batches) -> tuple[float, float, int]:
    """(wall s, CPU s, scans written) of one recording into a fresh directory."""
    with tempfile.TemporaryDirectory(prefix="bench-sweep-record-") as tmp:
        writer = SweepWriter.create(Path(tmp) / "s", {"target": {"kind": "none"}})
        T = np.eye(4)
        job = _Job("swp-bench", Path(tmp) / "s", T, T, SweepOptions(), writer, runner=None)
        src = _Feed(scan_batches, pose_batches)
        rec = _Recorder(job, src, src, on_error=None)
        t, c = time.perf_counter(), time.process_time()
        for _ in scan_batches:
            rec.drain()
        writer.close()
        return time.perf_counter() - t, time.process_time() - c, job.counts.scans


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--poll-ms", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=7)
    a = p.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    print(f"sweep recorder, {a.seconds:g} s at {SCAN_RATE_HZ:g} scans/s of {LMS4121R.n_beams} beams, "
          f"poll {a.poll_ms:g} ms; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'poses':>8} {'scans':>6} {'wall s':>7} {'x real':>7} {'CPU s':>6} {'x real':>7} {'CPU us/scan':>12}")
    for pose_hz in (250.0, 500.0):
        sb, pb = feed(a.seconds, pose_hz, a.poll_ms / 1000.0, rng)
        runs = [record(sb, pb) for _ in range(a.repeat)]
        wall = min(r[0] for r in runs)
        cpu = min(r[1] for r in runs)
        n = runs[0][2]
        print(f"{pose_hz:>6g}Hz {n:>6d} {wall:>7.2f} {a.seconds / wall:>7.1f} {cpu:>6.2f} {a.seconds / cpu:>7.1f} "
              f"{1e6 * cpu / n:>12.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
