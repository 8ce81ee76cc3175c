"""Synthetic sweeps whose truth is known exactly, for the cloud tests (tests/cellcal/test_cloud.py,
tests/api/test_cloud_cli.py).

The lidar moves over a tilted plane along an analytic trajectory (position linear in time, a
constant yaw rate), pose samples included at the turnaround, so a pose track's interpolation is
exact and every point of a correctly timed cloud lies on the plane to rounding. The ranges are
ray-plane intersections at each beam's true time.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.geometry import make_T
from cellcal.scan import Scan
from cellcal.scanner_model import LMS4121R
from cellcal.sweep import Sweep, SweepScan

SIN30 = 0.5
NORMAL = np.array([SIN30, 0.0, np.sqrt(1 - SIN30**2)])  # the plane n . p = 0, tilted 30 deg about y
X_TRUE = make_T(Rotation.from_euler("xyz", [1.5, -2.0, 3.0], degrees=True).as_matrix(), [40.0, -25.0, 120.0])
# Lidar x -> base y, lidar y (the fan's centre) -> base -z: the fan looks down across y.
R_BASE_LIDAR0 = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
R_BASE_TOOL0 = R_BASE_LIDAR0 @ X_TRUE[:3, :3].T
POSE_RATE_HZ = 250.0
SCAN_RATE_HZ = 600.0
T0 = 1000.0  # host seconds at the first pose


def _tool_pose(t, speed_mm_s, pass_s, passes, yaw_rate):
    """(len(t), 4, 4) T_base_tool at pose-clock times t: x goes forward then back at speed_mm_s
    (one pass lasts pass_s), z = 1500 mm, yaw about base z at yaw_rate rad/s."""
    t = np.asarray(t, dtype=float)
    u = np.clip(t - T0, 0.0, pass_s * passes)
    k = np.minimum(np.floor(u / pass_s), passes - 1)
    s = u - k * pass_s
    x = np.where(k % 2 == 0, s, pass_s - s) * speed_mm_s - 0.5 * pass_s * speed_mm_s
    R = Rotation.from_euler("z", (yaw_rate * (t - T0))[:, None]).as_matrix() @ R_BASE_TOOL0
    T = np.zeros((t.size, 4, 4))
    T[:, :3, :3] = R
    T[:, 0, 3], T[:, 2, 3] = x, 1500.0
    T[:, 3, 3] = 1.0
    return T


def plane_sweep(rng, *, offset_s=0.004, speed_mm_s=250.0, passes=2, pass_s=0.4, yaw_rate=0.0, beam_dt_s=4e-7,
                noise_mm=0.0, recorded_beam_dt_s=None, scan_span=None, pose_keep=None):
    """A Sweep over the tilted plane; the scanner clock lags the pose clock by offset_s (a beam
    recorded at t was measured at t + offset_s on the pose clock). scan_span: (first, last) scan
    times on the pose clock relative to T0 (default: inside the stream). pose_keep: bool mask
    over the pose samples (to cut gaps)."""
    duration = pass_s * passes
    stamps = T0 + np.arange(round(duration * POSE_RATE_HZ) + 1) / POSE_RATE_HZ
    T_tool = _tool_pose(stamps, speed_mm_s, pass_s, passes, yaw_rate)
    if pose_keep is not None:
        stamps, T_tool = stamps[pose_keep], T_tool[pose_keep]
    first, last = scan_span or (0.005, duration - 0.005)
    t_scan = T0 + np.arange(first, last, 1.0 / SCAN_RATE_HZ)  # true beam-0 times, pose clock
    n = LMS4121R.n_beams
    t_beam = t_scan[:, None] + beam_dt_s * np.arange(n)  # (S, n)
    T_lidar = _tool_pose(t_beam.ravel(), speed_mm_s, pass_s, passes, yaw_rate) @ X_TRUE
    o = T_lidar[:, :3, 3]
    d = np.einsum("kij,kj->ki", T_lidar[:, :3, :3], np.tile(LMS4121R.directions(), (t_scan.size, 1)))
    r = (-(o @ NORMAL) / (d @ NORMAL)).reshape(t_scan.size, n)
    r = r + rng.uniform(-noise_mm, noise_mm, r.shape) if noise_mm else r
    r[(r < LMS4121R.min_range_mm) | (r > LMS4121R.max_range_mm)] = 0.0
    dt_rec = beam_dt_s if recorded_beam_dt_s is None else recorded_beam_dt_s
    scans = tuple(
        SweepScan(index=10 + j, scan_stamp_s=float(t - offset_s),
                  scan=Scan(r[j], LMS4121R.start_angle_rad, LMS4121R.step_rad, rssi=np.full(n, 100.0 + j)),
                  beam_dt_s=dt_rec)
        for j, t in enumerate(t_scan)
    )
    meta = {"format": "cellcal.sweep/1", "target": {"kind": "none"}}
    return Sweep(meta=meta, scans=scans, pose_stamps_s=stamps, T_base_tool=T_tool)


def plane_distance(cloud):
    return cloud.points_mm @ NORMAL


def pass_masks(cloud, turn_s=0.4):
    """(forward, backward) masks of a two-pass cloud's points, leaving out 5 ms around the
    turnaround (there a timing error does not move the point by the velocity times it)."""
    t = cloud.stamp_s - T0
    return t < turn_s - 0.005, t > turn_s + 0.005
