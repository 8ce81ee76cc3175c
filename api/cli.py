"""The ``cellcal`` command line: simulate, solve, demo, reproduce, scanner, sim, serve, robot
(the cell commands are in api/cli_cell.py, the sweep commands in api/cli_sweep.py).

Exit status: 0 on success, 2 on bad input (one line on stderr saying what and where), 3 when
a calibration was computed but is too uncertain to trust (one line saying why and what pose to
add), 4 on a device or connection error or a refused move, 1 on an unexpected internal error.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cellcal.fixture import SHORT_SPELLINGS, FixtureKind

EXIT_BAD_INPUT = 2
EXIT_UNTRUSTED = 3


class UsageError(Exception):
    """Bad command-line input, reported as one line and exit status 2."""


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cellcal",
        description="Hand-eye calibration of a 2D LiDAR on a robot flange with an orthogonal-corner fixture.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="write a simulated campaign directory (with truth.json)")
    s.add_argument("out_dir", metavar="OUT_DIR")
    s.add_argument("--poses", type=int, default=50, help="number of robot poses (default 50)")
    s.add_argument("--noise-mm", type=float, default=2.0, help="range noise: lambda of U[-l, l] or sigma (default 2.0)")
    s.add_argument("--noise", choices=("uniform", "gauss"), default="uniform")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--fixture", choices=SHORT_SPELLINGS, default=FixtureKind.INNER.short)
    s.add_argument(
        "--plane-error-deg", type=float, nargs=3, metavar=("A", "B", "C"), default=(0.0, 0.0, 0.0),
        help="fixture dihedral angles minus 90 deg: (floor, x-z), (floor, y-z), (x-z, y-z); "
        "the paper's real fixture: -0.49 -1.30 -0.41",
    )
    s.add_argument("--clutter", action="store_true", help="background, posts, mixed edge points and spikes")
    s.add_argument("--force", action="store_true", help="overwrite an existing campaign in OUT_DIR")

    v = sub.add_parser("solve", help="calibrate a campaign directory")
    v.add_argument("dir", metavar="DIR")
    v.add_argument("--method", default="joint", help="joint (default), paper, carlson, or handeye (the start only)")
    v.add_argument("--loss", default="auto", help="auto (default: huber when the residuals show outliers, else linear), linear or huber (joint only)")
    v.add_argument("--no-trust-check", action="store_true", help="return the result even if its uncertainty is too large")
    v.add_argument("--holdout", type=int, default=0, metavar="K", help="keep K scans out of the solve to validate it")
    v.add_argument("--iterations", type=int, default=None,
                   help="iteration limit (default per method: joint and paper 10, carlson 200; joint converges in ~3-5)")
    v.add_argument("--handeye", default="shah", help="initial estimate: shah (robot-world AX = ZB, default), or AX = XB by tsai, park, daniilidis")
    v.add_argument("--time-offset-ms", default=None, metavar="auto|X",
                   help="a sweep only: scan clock to pose clock offset, ms. auto (default) estimates it with "
                        "T_tool_lidar and reports its sd; a number is held fixed")
    v.add_argument("--json", action="store_true", help="print one JSON object")

    d = sub.add_parser("demo", help="the simulated cell end to end: fakes, service, a 30-pose automated campaign over "
                       "CoLa-B and RWS/EGM or RTDE, calibration, the result against the hidden truth")
    d.add_argument("--robot", choices=("abb", "ur"), default="abb", help="the controller fake (default abb)")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.add_argument("--seed", type=int, default=None, help="seed (default 0; --offline: 1)")
    d.add_argument("--poses", type=int, default=None, help="poses (default 30; --offline: 50)")
    d.add_argument("--offline", action="store_true",
                   help="no devices, no service: simulate a campaign in memory and calibrate it (about 1 s)")
    d.add_argument("--keep", metavar="DIR", help="--offline: keep the simulated campaign in DIR")
    d.add_argument("--sweep", action="store_true",
                   help="then a two-pass sweep at 80 mm/s under the cell's nozzle: the clock offset (auto) and the "
                        "nozzle's bottom centre against the hidden truth, and the cloud's picture")
    d.add_argument("--out", metavar="DIR", default="cellcal-demo",
                   help="--sweep: the directory the sweep's picture goes to (default ./cellcal-demo)")

    r = sub.add_parser("reproduce", help="rerun the paper's simulation experiments (Fig. 6, Tables 1-2): report and plots")
    r.add_argument("--quick", action="store_true", help="fewer draws (about a minute) instead of the paper's counts")
    r.add_argument("--out", metavar="DIR", default="reproduce-out", help="output directory (default ./reproduce-out)")
    r.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    _add_scanner_parser(sub)
    _add_sim_parser(sub)
    _add_serve_parser(sub)
    from api.cli_sweep import add_sweep_parsers

    add_sweep_parsers(sub)
    from api.cli_locate import add_locate_parser

    add_locate_parser(sub)
    from api.cli_cell import add_robot_parser

    add_robot_parser(sub)
    return p


def _simulate(out_dir, poses, noise_mm, noise, seed, fixture, plane_error_deg, clutter, exist_ok=False) -> Path:
    from cellcal.sim import paper_cell, simulate_campaign
    from cellcal.simdata import write_sim_campaign

    if poses < 3:
        raise UsageError(f"--poses {poses}: a campaign needs at least 3 poses")
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise UsageError(f"--noise-mm {noise_mm}: must be a finite number >= 0")
    cell = paper_cell(kind=fixture, plane_error_deg=tuple(plane_error_deg), clutter=clutter)
    rng = np.random.default_rng(seed)
    sim = simulate_campaign(cell, poses, rng, noise_mm=noise_mm, noise=noise)
    return write_sim_campaign(out_dir, sim, exist_ok=exist_ok, seed=seed, noise_mm=noise_mm, noise=noise)


def _errors(T_est, T_true) -> dict:
    from cellcal.geometry import euler_sum_error_deg, rotation_error_deg, translation_error_mm

    return {
        "error_rot_deg": rotation_error_deg(T_est, T_true),
        "error_euler_sum_deg": euler_sum_error_deg(T_est, T_true),
        "error_trans_mm": translation_error_mm(T_est, T_true),
    }


def _summary(result, truth=None) -> str:
    from cellcal.geometry import T_to_xyz_quat

    xyz, q = T_to_xyz_quat(result.T_tool_lidar)
    lines = [
        f"method           {result.method} (start: {result.handeye_method}), {result.iterations} iterations"
        + ("" if result.converged else " (iteration limit reached)"),
        f"scans            {len(result.scans_used)} used, {len(result.scans_rejected)} rejected"
        + (f" ({len(result.scans_partial)} of them gave {result.partial_points} face points)" if result.scans_partial else ""),
    ]
    partial = set(result.scans_partial)
    for r in result.scans_rejected:
        lines.append(f"  rejected scan {r.index}: {r.reason}" + ("; its face points used" if r.index in partial else ""))
    lines.append("T_tool_lidar (mm)")
    for row in result.T_tool_lidar:
        lines.append("  [" + "  ".join(f"{v:12.6f}" for v in row) + "]")
    lines.append(f"xyz_mm           {xyz[0]:.3f} {xyz[1]:.3f} {xyz[2]:.3f}")
    lines.append(f"quat_wxyz        {q[0]:.7f} {q[1]:.7f} {q[2]:.7f} {q[3]:.7f}")
    if result.rms_mm is not None:
        lines.append(f"plane residual   {result.rms_mm:.3f} mm RMS, range noise sigma {result.sigma_hat_mm:.3f} mm")
    u = result.uncertainty
    if u is not None:
        lines.append("uncertainty (1 sd)  rotation about tool x y z " + " ".join(f"{v:.4f}" for v in u.sd_rot_deg) + " deg")
        lines.append("                    translation along tool x y z " + " ".join(f"{v:.3f}" for v in u.sd_trans_mm) + " mm")
        for w in u.warnings:
            lines.append(f"warning: {w}")
    elif result.uncertainty_note:
        lines.append(f"uncertainty      not computed: {result.uncertainty_note}")
    angles = result.plane_angles_deg()
    if angles:
        lines.append("fixture angles   " + " ".join(f"{a:.3f}" for a in angles) + " deg")
    v = result.validation
    if v is not None and v.faces:
        lines.append(f"held out         {len(v.held_out)} scans: " + " ".join(str(i) for i in v.held_out))
        lines.append("  face  points     E_d    sd_d  E_|d|  sd_|d|   (mm, point to fitted plane)")
        for f in v.faces:
            lines.append(f"  {f.face + 1:4d}  {f.points:6d}  {f.E_d:6.3f}  {f.sd_d:6.3f}  {f.E_abs_d:5.3f}  {f.sd_abs_d:6.3f}")
    if v is not None and v.outliers:
        lines.append("outlier scans    " + ", ".join(f"{i} ({v.scan_rms_mm[i]:.2f} mm RMS)" for i in v.outliers))
    if truth is not None:
        e = _errors(result.T_tool_lidar, truth)
        e0 = _errors(result.T_tool_lidar_initial, truth)
        lines.append(
            f"error vs truth   rotation {e['error_rot_deg']:.4f} deg (Euler sum {e['error_euler_sum_deg']:.4f} deg), "
            f"translation {e['error_trans_mm']:.3f} mm"
        )
        lines.append(
            f"  hand-eye start rotation {e0['error_rot_deg']:.4f} deg, translation {e0['error_trans_mm']:.3f} mm"
        )
    return "\n".join(lines)


def _cmd_simulate(a) -> int:
    from cellcal.dataset import DatasetError

    try:
        path = _simulate(a.out_dir, a.poses, a.noise_mm, a.noise, a.seed, a.fixture, a.plane_error_deg, a.clutter,
                         a.force)
    except DatasetError as e:
        if a.force or "already holds a campaign" not in str(e):
            raise
        raise UsageError(f"{a.out_dir} already holds a campaign; pass --force to overwrite it") from None
    print(f"wrote {a.poses} samples to {path}")
    return 0


def _cmd_solve(a) -> int:
    from cellcal.calibrate import TrustLimits, solve
    from cellcal.dataset import read_campaign

    if (Path(a.dir) / "sweep.json").is_file():
        return _solve_sweep(a)
    if a.time_offset_ms is not None:
        raise UsageError(f"--time-offset-ms {a.time_offset_ms}: {a.dir} is a stop-and-scan campaign, which has "
                         "no clock offset to solve; leave it out")
    campaign = read_campaign(a.dir)
    result = solve(
        campaign, method=a.method, iterations=a.iterations, handeye_method=a.handeye, holdout=a.holdout,
        loss=a.loss, trust=None if a.no_trust_check else TrustLimits(),
    )
    truth = campaign.truth_T_tool_lidar
    if a.json:
        out = result.to_json()
        if truth is not None:
            out.update(_errors(result.T_tool_lidar, truth))
        print(json.dumps(out))
    else:
        print(_summary(result, truth))
    return 0


def _solve_sweep(a) -> int:
    """solve on a sweep directory: cellcal.sweepcal.solve_sweep (joint; the clock offset estimated, or held
    at --time-offset-ms)."""

    from api.cli_sweep import parse_time_offset_ms
    from cellcal.calibrate import TrustLimits
    from cellcal.sweep import read_sweep
    from cellcal.sweepcal import solve_sweep

    for flag, value, default in (("--method", a.method, "joint"), ("--holdout", a.holdout, 0),
                                 ("--iterations", a.iterations, None), ("--handeye", a.handeye, "shah")):
        if value != default:
            raise UsageError(f"{flag} {value}: a sweep is solved by the joint estimator only, "
                             f"with its own start; leave {flag} out")
    offset = "auto" if a.time_offset_ms is None else parse_time_offset_ms(a.time_offset_ms)
    sweep = read_sweep(a.dir)
    result = solve_sweep(sweep, time_offset=offset, loss=a.loss, trust=None if a.no_trust_check else TrustLimits())
    truth = sweep.truth or {}
    errors = {}
    if "T_tool_lidar" in truth:
        errors = _errors(result.T_tool_lidar, truth["T_tool_lidar"])
        if "time_offset_s" in truth:
            errors["error_time_offset_ms"] = 1e3 * (result.time_offset_s - float(truth["time_offset_s"]))
    if a.json:
        print(json.dumps({**result.to_json(), **errors}))
    else:
        print(_summary(result, truth.get("T_tool_lidar")))
        sd = result.time_offset_sd_s
        print(f"clock offset     {1e3 * result.time_offset_s:.3f} ms" + ("" if sd is None else f" (sd {1e3 * sd:.3f} ms)")
              + f", {result.extras['points_used']} points on the faces used, loss {result.loss}")
        if "error_time_offset_ms" in errors:
            print(f"offset vs truth  {errors['error_time_offset_ms']:+.3f} ms")
    return 0


def _cmd_demo(a) -> int:
    if not a.offline:
        from api.cli_cell import cmd_demo

        if a.keep:
            raise UsageError("--keep works with --offline only")
        a.poses = 30 if a.poses is None else a.poses
        a.seed = 0 if a.seed is None else a.seed
        if a.poses < 6:
            raise UsageError(f"--poses {a.poses}: at least 6 are needed")
        return cmd_demo(a)
    if a.sweep:
        raise UsageError("--sweep needs the simulated cell's devices and service: it does not work with --offline")
    a.poses = 50 if a.poses is None else a.poses
    a.seed = 1 if a.seed is None else a.seed
    from cellcal.calibrate import solve
    from cellcal.dataset import read_campaign

    with tempfile.TemporaryDirectory(prefix="cellcal-demo-") as tmp:
        out = Path(a.keep) if a.keep else Path(tmp) / "campaign"
        if not a.json:
            print(f"simulating {a.poses} poses on the paper's cell (lambda = 2 mm uniform range noise) ...", flush=True)
        _simulate(out, a.poses, 2.0, "uniform", a.seed, "inner", (0.0, 0.0, 0.0), False, exist_ok=bool(a.keep))
        campaign = read_campaign(out)
        result = solve(campaign, method="joint", iterations=10)
        truth = campaign.truth_T_tool_lidar
    if a.json:
        obj = result.to_json()
        obj.update(_errors(result.T_tool_lidar, truth))
        print(json.dumps(obj))
    else:
        print(_summary(result, truth))
    return 0


def _cmd_reproduce(a) -> int:
    from api.paper.run import run

    if a.workers < 1:
        raise UsageError(f"--workers {a.workers}: must be >= 1")
    paths = run(a.out, quick=a.quick, workers=a.workers, progress=lambda line: print(line, flush=True))
    print(f"report: {paths['report']}")
    return 0


# --- scanner: the SICK LMS4000 over CoLa-B (drivers/sick) ----------------------------------


def _add_scanner_parser(sub) -> None:
    sc = sub.add_parser("scanner", help="SICK LMS4121R tools: info and capture over CoLa-B, decode a raw byte stream")
    scs = sc.add_subparsers(dest="scanner_command", required=True, metavar="SUBCOMMAND")
    d = scs.add_parser("decode", help="decode a raw CoLa-B byte stream (as `nc HOST 2112 > FILE` saves it) into scans")
    d.add_argument("file", metavar="FILE|-", help="the byte stream; - reads standard input")
    d.add_argument("--jsonl", action="store_true", help="one JSON object per LMDscandata telegram (else one summary line per scan)")
    _add_scanner_device_parsers(scs)


def _read_chunks(f, size: int = 1 << 16):
    while chunk := f.read(size):
        yield chunk


def _scan_line(rec: dict) -> str:
    s, dev = rec["scan"], rec["device"]
    r = np.asarray(s["ranges_mm"])
    return (
        f"scan {dev['scan_counter']:5d}  telegram {dev['telegram_counter']:5d}  t {dev['time_since_startup_us']:10d} us  "
        f"{r.size} beams from {s['start_angle_deg']:.4f} deg step {s['step_deg']:.6f} deg  {int((r > 0).sum())} returns"
    )


def _cmd_scanner(a) -> int:
    import os

    from drivers.errors import ProtocolError
    from drivers.sick import FrameDecoder, decode_records

    dec = FrameDecoder()
    try:
        f = sys.stdin.buffer if a.file == "-" else open(a.file, "rb")
    except OSError as e:
        raise UsageError(f"{a.file}: {e.strerror or e}") from e
    try:
        for rec in decode_records(_read_chunks(f), dec):
            sys.stdout.write((json.dumps(rec) if a.jsonl else _scan_line(rec)) + "\n")
    except ProtocolError as e:
        raise UsageError(f"decode {a.file}: {e}") from e
    except BrokenPipeError:
        # The reader (e.g. `| head`) has had enough: stop quietly, as Unix filters do.
        sys.stdout = open(os.devnull, "w")
        return 0
    except OSError as e:
        raise UsageError(f"decode {a.file}: {e.strerror or e}") from e
    finally:
        if f is not sys.stdin.buffer:
            f.close()
    if dec.garbage_bytes:
        print(
            f"cellcal scanner: decode {a.file}: skipped {dec.garbage_bytes} bytes outside good frames "
            f"({dec.bad_checksum} bad checksum, {dec.bad_length} bad length, {dec.truncated} truncated)",
            file=sys.stderr,
        )
    return 0


# --- scanner info / capture and sim scanner: the LMS4000 device and its fake ---------------
# (drivers/sick/device.py, drivers/sim/scanner.py). Device errors (drivers.errors.DriverError:
# no connection, timeout, sFA, ...) exit with status 4 and one line on stderr.

EXIT_DEVICE = 4


def _add_scanner_device_parsers(scs) -> None:
    i = scs.add_parser("info", help="connect to a scanner, log in, print firmware, identity and serial (exit 4 on device errors)")
    c = scs.add_parser("capture", help="stream scans from a scanner into a JSON-lines file (exit 4 on device errors)")
    for q in (i, c):
        q.add_argument("--host", required=True, help="scanner address")
        q.add_argument("--port", type=int, default=2112, help="CoLa-B port (default 2112)")
        q.add_argument("--timeout-s", type=float, default=5.0, help="reply timeout, s (default 5)")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(handler=_cmd_scanner_info)
    c.add_argument("--count", type=int, required=True, metavar="N", help="number of scans to capture")
    c.add_argument("--jsonl", required=True, metavar="FILE", help="output file, one JSON object per scan; - for stdout")
    c.add_argument("--read-stamps", action="store_true",
                   help="time arrivals by when the bytes are read, not by the socket's kernel receive stamps "
                        "(the portable path; for comparison)")
    c.add_argument("--timing-only", action="store_true",
                   help="write each scan's stamps and device counters without its ranges (checking timing)")
    c.set_defaults(handler=_cmd_scanner_capture)


def _add_sim_parser(sub) -> None:
    from drivers.sim.scanner import add_arguments

    sm = sub.add_parser("sim", help="run a protocol-level fake of a cell device on loopback")
    sms = sm.add_subparsers(dest="sim_command", required=True, metavar="DEVICE")
    fs = sms.add_parser("scanner", help="a fake SICK LMS4121R speaking CoLa-B; prints `ready` once it listens")
    add_arguments(fs)
    fs.set_defaults(handler=_cmd_sim_scanner)
    from api.cli_cell import add_sim_robot_parser

    add_sim_robot_parser(sms)


def _device_errors(fn):
    def run(a) -> int:
        from drivers.errors import DriverError

        try:
            return fn(a)
        except DriverError as e:
            print(f"cellcal scanner {a.scanner_command}: {e}", file=sys.stderr)
            return EXIT_DEVICE

    return run


@_device_errors
def _cmd_scanner_info(a) -> int:
    from drivers.sick.device import SickLMS4000

    with SickLMS4000(a.host, a.port, timeout_s=a.timeout_s, reconnect=False) as dev:
        info = dev.info()
    if a.json:
        print(json.dumps({"firmware": info.firmware, "identity": info.identity, "serial": info.serial, **info.extra}))
    else:
        print(f"identity  {info.identity}\nfirmware  {info.firmware}\nserial    {info.serial}")
    return 0


def _await_recovery(dev) -> None:
    """Wait while ``dev`` (a SickLMS4000) restores a lost link; raise its error if it gives up."""
    from drivers.base import ScannerState
    from drivers.errors import DriverConnectionError

    deadline = time.monotonic() + dev.reconnect_timeout_s + 2 * dev.timeout_s + 5.0
    while dev.state is ScannerState.RECOVERING and time.monotonic() < deadline:
        time.sleep(0.05)
    if dev.state is not ScannerState.STREAMING:
        raise DriverConnectionError(f"{dev.where}: the link was not restored (state {dev.state.value}): "
                                    f"{dev.link_error}") from dev.link_error


@_device_errors
def _cmd_scanner_capture(a) -> int:
    from drivers.errors import DriverConnectionError
    from drivers.sick.device import SickLMS4000

    if a.count < 1:
        raise UsageError(f"--count {a.count}: must be >= 1")
    try:
        out = sys.stdout if a.jsonl == "-" else open(a.jsonl, "w", encoding="utf-8")
    except OSError as e:
        raise UsageError(f"--jsonl {a.jsonl}: {e.strerror or e}") from e
    dev = SickLMS4000(a.host, a.port, timeout_s=a.timeout_s, buffer_size=min(max(1024, a.count), 1 << 16),
                      kernel_stamps=not a.read_stamps)
    try:
        dev.connect()
        dev.start()
        n = 0
        while n < a.count:
            try:
                s = dev.next_scan(a.timeout_s)
            except DriverConnectionError:
                _await_recovery(dev)  # the driver restores the link; a link it gives up on raises here
                continue
            out.write(json.dumps(s.to_record(with_scan=not a.timing_only)) + "\n")
            n += 1
    finally:
        dev.close()
        if out is not sys.stdout:
            out.close()
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(dev.unstamped_reasons.items()))
    print(f"cellcal scanner capture: {a.count} scans, {dev.dropped_total} dropped by a full buffer, "
          f"{dev.scans_unstamped} dropped as unstamped ({reasons or 'none'}), {dev.link_drops} link drops, "
          f"{dev.bad_frames} bad frames, {dev.backlog_reads} reads behind the stream, "
          f"arrivals timed by {dev.stamp_source or 'nothing'}", file=sys.stderr)
    return 0


def _cmd_sim_scanner(a) -> int:
    from drivers.sim.scanner import serve

    return serve(a)


# --- serve: the calibration service (api/app.py), FastAPI on uvicorn -------------------------
# A bad config file (api.settings.ConfigError, a ValueError) exits with status 2 via main().


def _add_serve_parser(sub) -> None:
    sv = sub.add_parser("serve", help="run the calibration service (REST API, OpenAPI docs at /docs)")
    sv.add_argument("--config", metavar="CELL_TOML", help="TOML config (deploy/cell.example.toml); default: embedded defaults")
    sv.add_argument("--data-dir", metavar="DIR", help="data directory (store, campaigns, generated key); overrides service.data_dir of the config")
    sv.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1)")
    sv.add_argument("--port", type=int, default=8080, help="listen port (default 8080)")
    sv.add_argument("--access-log", action="store_true", help="log every request (off by default: PLCs poll often)")
    sv.add_argument("--sim", action="store_true",
                    help="start the simulated cell's fakes (scanner and robot) and connect the real drivers to them")
    sv.add_argument("--robot", choices=("abb", "ur"), help="--sim: the controller fake (default: [robot].kind, else abb)")
    sv.set_defaults(handler=_cmd_serve)


def _run_uvicorn(app, a) -> None:
    """uvicorn.run, and return normally on SIGTERM / SIGINT: uvicorn shuts down gracefully and
    then raises the signal again, which would kill the process before the caller's cleanup
    (the simulated cell's fakes) runs. A no-op handler installed first takes that signal."""
    import signal

    import uvicorn

    previous = {sig: signal.signal(sig, lambda s, f: None) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        uvicorn.run(app, host=a.host, port=a.port, access_log=a.access_log)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _cmd_serve(a) -> int:

    from api.app import create_app
    from api.settings import load_settings

    if not 0 < a.port < 65536:
        raise UsageError(f"--port {a.port}: must be 1..65535")
    settings = load_settings(a.config)
    if a.data_dir:
        settings = settings.with_data_dir(Path(a.data_dir))
    if not a.sim:
        if a.robot:
            raise UsageError("--robot works with --sim only (a real cell's robot is [robot].kind of the config)")
        _run_uvicorn(create_app(settings), a)
        return 0
    from api.settings import settings_from_dict
    from api.simcell import SimCellProcesses

    kind = a.robot or (settings.robot.kind if settings.robot else "abb")
    with SimCellProcesses(kind) as cell:
        raw = settings.model_dump(mode="json", exclude_none=True)
        raw.update(cell.settings_dict())
        settings = settings_from_dict(raw, "<serve --sim>")
        print(f"cellcal serve --sim: scanner fake {cell.scanner[0]}:{cell.scanner[1]}, {kind} fake at {cell.robot_host}"
              f" (control {cell.robot_control[0]}:{cell.robot_control[1]})", file=sys.stderr, flush=True)
        _run_uvicorn(create_app(settings), a)
    return 0


def main(argv: list[str] | None = None) -> int:
    from api.cli_cell import sim_robot_argv

    code = sim_robot_argv(list(sys.argv[1:] if argv is None else argv))
    if code is not None:
        return code
    parser = _build_parser()
    args = parser.parse_args(argv)
    from api.blas import limit_blas_threads
    from cellcal.errors import CalibrationError, UntrustedResultError

    try:
        limit_blas_threads()
    except ValueError as e:
        print(f"cellcal {args.command}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT

    handlers = {"simulate": _cmd_simulate, "solve": _cmd_solve, "demo": _cmd_demo, "reproduce": _cmd_reproduce}
    handlers["scanner"] = _cmd_scanner
    try:
        return (getattr(args, "handler", None) or handlers[args.command])(args)
    except UntrustedResultError as e:
        print(f"cellcal {args.command}: {e}", file=sys.stderr)
        return EXIT_UNTRUSTED
    except (UsageError, CalibrationError, ValueError, FileNotFoundError, NotADirectoryError, FileExistsError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"cellcal {args.command}: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
