"""The sweep commands of ``cellcal``: ``simulate-sweep`` (a simulated sweep dataset with its
truth, cellcal/simsweep.py) and ``cloud`` (a sweep's points in the base frame, cellcal/cloud.py,
api/cloudio.py). Exit statuses as in api/cli.py."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from api.cli import UsageError


def add_sweep_parsers(sub) -> None:
    """Add the sweep subcommands to the ``cellcal`` subparsers."""
    _add_simulate_sweep_parser(sub)
    _add_cloud_parser(sub)


# --- simulate-sweep: a simulated sweep dataset with its truth (cellcal/simsweep.py) ----------


def _add_simulate_sweep_parser(sub) -> None:
    w = sub.add_parser("simulate-sweep", help="write a simulated sweep directory (cellcal.sweep/1, with truth.json): "
                       "the scanner streaming while the robot moves forward and back over the nozzle or the corner")
    w.add_argument("out_dir", metavar="OUT_DIR")
    w.add_argument("--target", choices=("nozzle", "corner"), default="nozzle",
                   help="nozzle: the paper's ladle nozzle (120 mm) 2.5 m above the scanner, a 300 mm sweep under "
                        "it; corner: the inner corner fixture, a 120 mm sweep across it (default nozzle)")
    w.add_argument("--speed", type=float, default=80.0, metavar="MM_S", help="flange speed, mm/s (default 80)")
    w.add_argument("--passes", type=int, default=2, help="passes, alternately forward and back (default 2)")
    w.add_argument("--offset-ms", type=float, default=4.0, metavar="X",
                   help="hidden scanner clock offset, ms: true time = scan stamp + X (default 4)")
    w.add_argument("--noise-mm", type=float, default=2.0, help="range noise lambda of U[-l, l], mm (default 2.0)")
    w.add_argument("--seed", type=int, default=1)
    w.add_argument("--poses", choices=("stream", "planned"), default="stream",
                   help="stream: the controller's poses at 250 Hz in poses.jsonl; planned: no pose stream (an ABB "
                        "without EGM), the planned MoveL segments in sweep.json's motion instead (default stream)")
    w.add_argument("--force", action="store_true", help="overwrite a sweep already in OUT_DIR")
    w.set_defaults(handler=_cmd_simulate_sweep)


def _cmd_simulate_sweep(a) -> int:
    import math

    from cellcal.dataset import DatasetError
    from cellcal.simsweep import simulate_sweep, write_sim_sweep

    if not (math.isfinite(a.speed) and a.speed > 0):
        raise UsageError(f"--speed {a.speed:g}: must be a speed > 0 mm/s")
    if a.passes < 1:
        raise UsageError(f"--passes {a.passes}: at least 1")
    if not math.isfinite(a.offset_ms):
        raise UsageError(f"--offset-ms {a.offset_ms:g}: must be finite")
    if not (math.isfinite(a.noise_mm) and a.noise_mm >= 0):
        raise UsageError(f"--noise-mm {a.noise_mm:g}: must be a finite number >= 0")
    if a.seed < 0:
        raise UsageError(f"--seed {a.seed}: must be >= 0")
    sim = simulate_sweep(np.random.default_rng(a.seed), target=a.target, speed_mm_s=a.speed, passes=a.passes,
                         time_offset_s=a.offset_ms / 1000.0, noise_mm=a.noise_mm)
    try:
        path = write_sim_sweep(a.out_dir, sim, poses=a.poses, exist_ok=a.force, seed=a.seed)
    except DatasetError as e:
        if a.force or "already holds a sweep" not in str(e):
            raise
        raise UsageError(f"{a.out_dir} already holds a sweep; pass --force to overwrite it") from None
    m = sim.motion
    passes = f"{m.passes} pass" + ("es" if m.passes > 1 else "")
    poses = f"{sim.pose_stamps_s.size} poses" if a.poses == "stream" else f"the plan of {m.segments} MoveL segments"
    print(f"wrote {len(sim.scans)} scans and {poses} ({passes} at {m.speed_mm_s:g} mm/s, "
          f"{sim.meta['target']['kind']}, {m.duration_s:.2f} s, clock offset {a.offset_ms:g} ms) to {path}")
    return 0


# --- cloud: a sweep's points in the base frame (cellcal/cloud.py, api/cloudio.py) ---------


def _add_cloud_parser(sub) -> None:
    c = sub.add_parser("cloud", help="build a sweep's point cloud in the robot's base frame, as binary PLY or .npz")
    c.add_argument("sweep_dir", metavar="SWEEP_DIR", help="a cellcal.sweep/1 directory")
    c.add_argument("--calibration", required=True, metavar="FILE",
                   help="JSON holding T_tool_lidar as `cellcal solve --json` prints it (matrix, or xyz_mm and "
                        "quat_wxyz), e.g. a calibration's JSON export")
    c.add_argument("--time-offset-ms", default="0", metavar="auto|X",
                   help="scan clock to pose clock offset, ms (default 0): a beam measured at scan time t is at "
                        "t + X on the pose clock. auto estimates it from the sweep (cellcal/timeoffset.py): it "
                        "needs surfaces seen while moving in two directions (a pass forward and one back); a "
                        "sweep in one direction only says so and uses 0")
    c.add_argument("--out", required=True, metavar="FILE.ply|FILE.npz", help="output file; replaced if it exists")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("--png", default=None, metavar="FILE|none",
                   help="picture of the cloud (top and side views coloured by height); default: beside the cloud "
                        "with .png; none: no picture")
    c.set_defaults(handler=_cmd_cloud)


def _cmd_cloud(a) -> int:

    from api.cloudio import read_calibration, write_cloud
    from cellcal.cloud import build_cloud
    from cellcal.sweep import read_sweep
    from cellcal.timeoffset import OffsetEstimate, estimate_time_offset
    from cellcal.trajectory import track_of

    offset_s = parse_time_offset_ms(a.time_offset_ms)
    auto = offset_s == "auto"
    out = Path(a.out)
    if out.suffix.lower() not in (".ply", ".npz"):
        raise UsageError(f"--out {a.out}: a cloud file ends in .ply or .npz")
    if not out.parent.is_dir():
        raise UsageError(f"--out {a.out}: directory {out.parent} does not exist")
    png = None if (a.png or "").lower() == "none" else Path(a.png) if a.png else out.with_suffix(".png")
    if png is not None and not png.parent.is_dir():
        raise UsageError(f"--png {a.png}: directory {png.parent} does not exist")
    T = read_calibration(a.calibration)
    sweep = read_sweep(a.sweep_dir)
    if not sweep.scans:
        raise UsageError(f"{a.sweep_dir}: the sweep holds no scans")
    track = track_of(sweep)
    offset = estimate_time_offset(sweep, T, track=track) if auto else OffsetEstimate.given(offset_s)
    cloud = build_cloud(sweep, T, offset.offset_s, track=track)
    if cloud.scans_used == 0:
        p = np.asarray(sweep.pose_stamps_s)
        span = f"{p[0]:.3f}..{p[-1]:.3f} s" if p.size else "empty"
        raise UsageError(f"{a.sweep_dir}: no scan lies inside the pose stream ({span}): "
                         + ", ".join(f"{n} {r}" for r, n in cloud.scans_dropped.items()) + " dropped")
    write_cloud(out, cloud)
    if png is not None:
        from api.cloudplot import write_cloud_png

        write_cloud_png(png, cloud.points_mm, title=f"{Path(a.sweep_dir).name}: {len(cloud)} points, "
                        f"{_offset_text(offset)}, poses from the {cloud.pose_source} motion")
    dropped = sum(cloud.scans_dropped.values())
    if a.json:
        print(json.dumps({"points": len(cloud), "scans_used": cloud.scans_used, "scans_dropped": cloud.scans_dropped,
                          "pose_source": cloud.pose_source, **offset.to_json(), "out": str(out),
                          "png": None if png is None else str(png)}))
    else:
        why = ", ".join(f"{n} {r}" for r, n in cloud.scans_dropped.items())
        print(f"wrote {len(cloud)} points of {cloud.scans_used} scans to {out}"
              + (f" (picture {png})" if png is not None else "")
              + (f"; {dropped} scans dropped ({why})" if dropped else "") + f"; {_offset_text(offset)}"
              + ("; poses from the planned motion" if cloud.pose_source == "planned" else ""))
    return 0


def parse_time_offset_ms(text: str) -> str | float:
    """``--time-offset-ms`` of `cellcal cloud` and `cellcal solve SWEEP`: "auto", or the offset
    given in ms, returned in s; UsageError for anything else or a value that is not finite."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        offset_ms = float(text)
    except ValueError:
        raise UsageError(f"--time-offset-ms {text}: needs a number of ms or auto") from None
    if not math.isfinite(offset_ms):
        raise UsageError(f"--time-offset-ms {text}: must be finite")
    return offset_ms / 1000.0


def _offset_text(offset) -> str:
    """The text line's account of the time offset (a cellcal.timeoffset.OffsetEstimate)."""
    ms = offset.offset_s * 1e3
    if offset.source == "given":
        return f"time offset {ms:g} ms (given)"
    if offset.source == "auto":
        return f"time offset {ms:.2f} ms (auto, sd {offset.sd_s * 1e3:.2f} ms, {offset.points} points)"
    return f"time offset {ms:g} ms (auto-unresolved: {offset.message})"
