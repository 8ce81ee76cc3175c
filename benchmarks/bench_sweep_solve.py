"""Calibration on the move against stop-and-scan: accuracy, coverage, robot time and solve time.

    python benchmarks/bench_sweep_solve.py [--seeds 8] [--first-seed 1000] [--max-points N] [--passes 2]
                                           [--campaign-poses 20,50,100,200] [--scale-passes 4]

Sweeps (issue 12's figure): the corner fixture of the simulated paper cell, eight 120 mm MoveL
segments with 10 deg turns (cellcal.sweepplan.corner_segments), 120 mm/s, 1000 mm/s^2 at the
stops, 600 Hz scans, 250 Hz poses, uniform range noise lambda = 2 mm, a hidden clock offset of
5 ms with 50 us jitter, run --passes times (forward, back, ...). Seeds 1000.. are held out from
the tests' seeds. Rows per seed: scans, robot time (cellcal.simsweep.Motion.duration_s), the
errors of T_tool_lidar (rotation deg, translation mm) and of the offset (ms), the largest
|error| / sd over the 7 axes (3 rotations, 3 translations, the offset), the solve's wall and
CPU time. Coverage: the share of the per-axis errors within 2 sd (95 % for an honest sd).

Stop-and-scan (cellcal.sim.simulate_campaign + cellcal.calibrate.solve, joint) on the same
cell and noise, for each --campaign-poses N: the median errors over the seeds, and its robot
time estimated as the MoveL time through the poses in nearest-neighbour order at the same speed
and acceleration (cellcal.simsweep.Motion; turns taken as free, so this underestimates it) plus,
per pose, api/runner.py's defaults: settle_s 0.05 s and scans_per_pose 5 scans at 600 Hz.

Scale: one sweep of --scale-passes passes (20,000+ scans) solved with the default point budget
(cellcal.sweepcal.MAX_POINTS) and with 400,000 points; the process's peak memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from cellcal.calibrate import solve
from cellcal.geometry import log_so3
from cellcal.sim import paper_cell, simulate_campaign
from cellcal.simdata import sim_to_campaign
from cellcal.simsweep import CornerScene, Motion, simulate_sweep
from cellcal.sweepcal import MAX_POINTS, solve_sweep
from cellcal.sweepplan import corner_segments

SPEED_MM_S = 120.0
ACCEL_MM_S2 = 1000.0
OFFSET_S = 0.005
SETTLE_S = 0.05
SCANS_PER_POSE = 5
RATE_HZ = 600.0


def errors(X, X_true) -> tuple[np.ndarray, np.ndarray]:
    """(3,) rotation error (rad, about tool axes, left perturbation as cellcal.joint) and (3,)
    translation error (mm, tool frame)."""
    return log_so3(X[:3, :3] @ X_true[:3, :3].T), X[:3, 3] - X_true[:3, 3]


def sweep_of(seed: int, passes: int):
    cell = paper_cell("inner-corner")
    rng = np.random.default_rng(seed)
    W = corner_segments(cell, rng)
    sim = simulate_sweep(rng, target="inner-corner", scene=CornerScene(cell), waypoints=W, speed_mm_s=SPEED_MM_S,
                         accel_mm_s2=ACCEL_MM_S2, passes=passes, time_offset_s=OFFSET_S, noise_mm=2.0,
                         rate_hz=RATE_HZ)
    return sim


def solve_timed(sweep, **kw):
    w0, c0 = time.perf_counter(), time.process_time()
    r = solve_sweep(sweep, trust=None, **kw)
    return r, time.perf_counter() - w0, time.process_time() - c0


def nearest_order(T: np.ndarray) -> np.ndarray:
    left = list(range(1, len(T)))
    order = [0]
    while left:
        d = [np.linalg.norm(T[j, :3, 3] - T[order[-1], :3, 3]) for j in left]
        order.append(left.pop(int(np.argmin(d))))
    return np.array(order)


def campaign_robot_s(T: np.ndarray) -> float:
    T = T[nearest_order(T)]
    motion = Motion(T, SPEED_MM_S, ACCEL_MM_S2, passes=1, dwell_s=0.0)
    return motion.duration_s + len(T) * (SETTLE_S + SCANS_PER_POSE / RATE_HZ)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--first-seed", type=int, default=1000, help="the first held-out seed (default 1000)")
    ap.add_argument("--max-points", type=int, default=MAX_POINTS, help=f"the solve's point budget (default {MAX_POINTS})")
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--campaign-poses", default="20,50,100,200")
    ap.add_argument("--campaign-seeds", type=int, default=8)
    ap.add_argument("--scale-passes", type=int, default=4)
    a = ap.parse_args()
    print(f"load average at start: {os.getloadavg()}")

    print(f"\nSweeps: 8 x 120 mm segments, 10 deg turns, {SPEED_MM_S:g} mm/s, {RATE_HZ:g} Hz, lambda 2 mm, "
          f"offset {OFFSET_S * 1e3:g} ms, {a.passes} passes, at most {a.max_points} points")
    head = ("seed", "scans", "robot s", "rot err deg", "trans err mm", "offset err ms", "offset sd ms",
            "max |err|/sd", "solve s", "cpu s")
    print(" | ".join(f"{h:>13}" for h in head))
    z_all, rot, trans, off = [], [], [], []
    robot = []
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        sim = sweep_of(seed, a.passes)
        sweep = sim.sweep()
        r, wall, cpu = solve_timed(sweep, max_points=a.max_points)
        dw, dt = errors(r.T_tool_lidar, sim.truth["T_tool_lidar"])
        u = r.uncertainty
        sd = np.r_[np.sqrt(np.diag(u.covariance)), r.time_offset_sd_s]
        err = np.r_[dw, dt, r.time_offset_s - OFFSET_S]
        z = np.abs(err) / sd
        z_all.append(z)
        rot.append(np.degrees(np.linalg.norm(dw)))
        trans.append(np.linalg.norm(dt))
        off.append(abs(err[6]) * 1e3)
        robot.append(sim.motion.duration_s)
        row = (seed, len(sweep.scans), f"{sim.motion.duration_s:.2f}", f"{rot[-1]:.4f}", f"{trans[-1]:.3f}",
               f"{err[6] * 1e3:+.3f}", f"{r.time_offset_sd_s * 1e3:.3f}", f"{z.max():.2f}", f"{wall:.2f}", f"{cpu:.2f}")
        print(" | ".join(f"{v!s:>13}" for v in row), flush=True)
    z_all = np.array(z_all).reshape(-1, 7)
    if a.seeds > 0:
        print(f"max over seeds: rot {max(rot):.4f} deg, trans {max(trans):.3f} mm, offset {max(off):.3f} ms; "
              f"median: rot {np.median(rot):.4f} deg, trans {np.median(trans):.3f} mm, offset {np.median(off):.3f} ms")
        print(f"coverage |err| <= 2 sd: {np.mean(z_all <= 2.0) * 100:.1f} % of {z_all.size} axis errors "
              f"(rotations {np.mean(z_all[:, :3] <= 2) * 100:.0f} %, translations {np.mean(z_all[:, 3:6] <= 2) * 100:.0f} %, "
              f"offset {np.mean(z_all[:, 6] <= 2) * 100:.0f} %); |err| <= 1 sd: {np.mean(z_all <= 1.0) * 100:.1f} %")

    print("\nStop-and-scan (joint), same cell and noise: median errors over seeds")
    print(" | ".join(f"{h:>13}" for h in ("poses", "rot err deg", "trans err mm", "robot s")))
    for n in [int(v) for v in a.campaign_poses.split(",") if v]:
        rr, tt, rs = [], [], []
        for seed in range(2000, 2000 + a.campaign_seeds):
            rng = np.random.default_rng(seed)
            sim = simulate_campaign(paper_cell("inner-corner"), n, rng, noise_mm=2.0)
            res = solve(sim_to_campaign(sim), trust=None)
            dw, dt = errors(res.T_tool_lidar, sim.cell.T_tool_lidar)
            rr.append(np.degrees(np.linalg.norm(dw)))
            tt.append(np.linalg.norm(dt))
            rs.append(campaign_robot_s(sim.T_base_tool))
        print(" | ".join(f"{v:>13}" for v in (n, f"{np.median(rr):.4f}", f"{np.median(tt):.3f}", f"{np.median(rs):.1f}")),
              flush=True)
    if robot:
        print(f"sweep: median robot time {np.median(robot):.2f} s")

    if a.scale_passes:
        sim = sweep_of(999, a.scale_passes)
        sweep = sim.sweep()
        print(f"\nScale: one sweep of {a.scale_passes} passes, {len(sweep.scans)} scans, "
              f"{sim.motion.duration_s:.1f} s of robot time")
        for label, kw in (("default point budget", {}), ("400,000 points", {"max_points": 400_000})):
            r, wall, cpu = solve_timed(sweep, **kw)
            dw, dt = errors(r.T_tool_lidar, sim.truth["T_tool_lidar"])
            print(f"  {label}: {r.extras['points_used']} points, wall {wall:.2f} s, cpu {cpu:.2f} s, "
                  f"rot err {np.degrees(np.linalg.norm(dw)):.4f} deg, trans err {np.linalg.norm(dt):.3f} mm, "
                  f"offset err {(r.time_offset_s - OFFSET_S) * 1e3:+.3f} ms", flush=True)
        print(f"  peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
