"""``cellcal locate``: find a target in a point cloud written by ``cellcal cloud`` (the nozzle,
cellcal/nozzle.py) and draw the cloud with it (api/cloudplot.py). Exit statuses as in api/cli.py:
a cloud without the target, or a file that is not a cloud, exits 2 with one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

from api.cli import UsageError


def add_locate_parser(sub) -> None:
    """Add the ``locate`` subcommand to the ``cellcal`` subparsers."""
    p = sub.add_parser("locate", help="find the nozzle in a cloud from `cellcal cloud` and report the centre of its "
                       "bottom face in the base frame, with a PNG picture of the cloud")
    p.add_argument("cloud", metavar="CLOUD", help="a .ply or .npz cloud written by `cellcal cloud` (base frame, mm)")
    p.add_argument("--target", choices=("nozzle",), default="nozzle",
                   help="what to find: nozzle, a vertical cylinder hanging from a plate, seen from below (default)")
    p.add_argument("--diameter-mm", type=float, required=True, metavar="D", help="the nozzle's outer diameter, mm")
    p.add_argument("--png", metavar="FILE",
                   help="where to draw the picture (default: CLOUD with .png); 'none' draws none")
    p.add_argument("--json", action="store_true", help="print one JSON object: the fit (center_mm, axis, center_sd_mm, "
                   "axis_sd_deg, radius_mm, bottom_points, side_points, rms_mm), cloud, points, cloud_time_offset_ms, png")
    p.set_defaults(handler=_cmd_locate)


def _cmd_locate(a) -> int:
    from api.cloudio import read_cloud
    from api.cloudplot import NOZZLE_WINDOW_DIAMETERS, write_cloud_png
    from cellcal.nozzle import TargetNotFound, locate_nozzle

    D = a.diameter_mm
    if not (math.isfinite(D) and D > 0):
        raise UsageError(f"--diameter-mm {D:g}: must be a diameter > 0 mm")
    cloud_path = Path(a.cloud)
    png = None if (a.png or "").lower() == "none" else Path(a.png) if a.png else cloud_path.with_suffix(".png")
    if png is not None and not png.parent.is_dir():
        raise UsageError(f"--png {png}: directory {png.parent} does not exist")
    cloud = read_cloud(cloud_path)
    title = f"{cloud_path.name}: nozzle {D:g} mm"
    try:
        fit = locate_nozzle(cloud.points_mm, D)
    except TargetNotFound as e:
        if png is not None:
            write_cloud_png(png, cloud.points_mm, title=f"{title} not found")
        raise UsageError(f"{cloud_path}: {e}" + (f" (picture: {png})" if png is not None else "")) from None
    if png is not None:
        write_cloud_png(png, cloud.points_mm, center_mm=fit.center_mm, axis=fit.axis, title=title,
                        window_mm=NOZZLE_WINDOW_DIAMETERS * D)
    if a.json:
        print(json.dumps({**fit.to_json(), "cloud": str(cloud_path), "points": len(cloud),
                          "cloud_time_offset_ms": cloud.time_offset_s * 1e3, "png": None if png is None else str(png)}))
    else:
        c, s, ax = fit.center_mm, fit.center_sd_mm, fit.axis
        print(f"nozzle bottom centre {c[0]:.2f} {c[1]:.2f} {c[2]:.2f} mm (sd {s[0]:.3f} {s[1]:.3f} {s[2]:.3f}), "
              f"axis {ax[0]:.4f} {ax[1]:.4f} {ax[2]:.4f} (sd {fit.axis_sd_deg:.3f} deg), "
              f"diameter {2 * fit.radius_mm:.1f} mm; {fit.bottom_points} bottom and {fit.side_points} side points, "
              f"rms {fit.rms_mm:.2f} mm; cloud built with a clock offset of {cloud.time_offset_s * 1e3:g} ms"
              + (f"; picture {png}" if png is not None else ""))
    return 0
