"""`cellcal demo`: the whole system on the simulated cell, over the real protocols.

1. start the simulated cell as processes: the fake SICK LMS4121R (CoLa-B) and a fake ABB
   (RWS + EGM) or UR (RTDE) controller, the arm telling the scanner each motion segment;
2. start the service (FastAPI on uvicorn, loopback, a fresh data directory) with the real
   drivers pointed at the fakes;
3. over REST: generate a 30-pose plan, start the automated stop-and-scan campaign, follow its
   server-sent events with a progress bar, calibrate the campaign (joint method);
4. print the result against the cell's hidden truth;
5. with ``--sweep``: a two-pass sweep under the cell's nozzle with that calibration, the clock
   offset estimated and the nozzle located, against the truth (api/demo_sweep.py).

``--json`` prints the same object as the core's demo (the result with ``T_tool_lidar``,
``error_rot_deg``, ``error_trans_mm``) plus ``robot``, ``campaign_id``, ``timing_s``; with
``--sweep`` also ``sweep_id``, ``time_offset_ms`` (and ``_sd_ms``, ``_source``,
``_error_ms``), ``nozzle_center_mm`` (and ``_sd_mm``, ``_error_mm``), ``nozzle_axis_error_deg``,
``truth``, ``sweep``, ``nozzle`` and ``picture_png`` (api.demo_sweep.run_sweep).
"""

from __future__ import annotations

import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from cellcal.geometry import euler_sum_error_deg, rotation_error_deg, translation_error_mm

from .events import SampleStored, StateChanged, TargetRejected, event_from_dict
from .runner import CampaignState
from .simcell import TRUE_T_TOOL_LIDAR, SimCellProcesses
from .sse import read_events

__all__ = ["run_demo", "ServiceThread", "DemoError", "check_response"]


class DemoError(RuntimeError):
    """A step of the demo failed; the message says which and why."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceThread:
    """The service on uvicorn in a thread of this process, on a free loopback port."""

    def __init__(self, app):
        import uvicorn

        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, name="cellcal-service", daemon=True)

    def start(self, timeout_s: float = 60.0) -> ServiceThread:
        self.thread.start()
        end = time.monotonic() + timeout_s
        while not self.server.started:
            if time.monotonic() > end or not self.thread.is_alive():
                raise DemoError(f"the service did not start on {self.url} within {timeout_s:g} s")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)


def _bar(done: int, total: int, width: int = 30) -> str:
    k = 0 if total <= 0 else int(round(width * done / total))
    return "[" + "#" * k + "." * (width - k) + f"] {done}/{total}"


def check_response(r: httpx.Response, what: str) -> dict:
    """The JSON body of ``r``, or DemoError naming ``what`` and the service's detail."""
    if r.status_code >= 400:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise DemoError(f"{what}: HTTP {r.status_code}: {detail}")
    return r.json()


def _follow(client: httpx.Client, campaign_id: str, total: int, progress) -> dict:
    """Read the campaign's SSE stream until it ends; returns the last state event's dict."""
    last = {}
    accepted = rejected = 0
    with client.stream("GET", f"/v1/campaigns/{campaign_id}/events", timeout=httpx.Timeout(30.0, read=120.0)) as r:
        if r.status_code >= 400:
            r.read()
            check_response(r, "events")
        for published in read_events(r):
            ev = event_from_dict(published)
            if isinstance(ev, SampleStored):
                accepted = ev.samples
            elif isinstance(ev, TargetRejected):
                rejected += 1
            if isinstance(ev, (SampleStored, TargetRejected)):
                progress(f"\r  {_bar(ev.target + 1, total)} targets, {accepted} samples"
                         + (f", {rejected} rejected" if rejected else ""))
            if isinstance(ev, StateChanged):
                last = published
                if ev.state in CampaignState.ENDED:
                    break
    progress("\n")
    return last


def run_demo(robot: str = "abb", *, n_poses: int = 30, seed: int = 0, quiet: bool = False,
             data_dir: str | None = None, sweep: bool = False, out_dir: str | Path = "cellcal-demo") -> dict:
    """Run the demo; returns the result object (see the module docstring). ``sweep``: step 5,
    its picture written into ``out_dir``."""
    from .app import create_app
    from .settings import settings_from_dict

    def say(text: str) -> None:
        if not quiet:
            print(text, file=sys.stderr, flush=True)

    def progress(text: str) -> None:
        if not quiet:
            sys.stderr.write(text)
            sys.stderr.flush()

    t0 = time.monotonic()
    timing = {}
    with tempfile.TemporaryDirectory(prefix="cellcal-demo-") as tmp:
        data = Path(data_dir) if data_dir else Path(tmp)
        say(f"starting the simulated cell: fake SICK LMS4121R (CoLa-B) and a fake {robot.upper()} controller "
            + ("(RWS + EGM)" if robot == "abb" else "(RTDE, dashboard, script)") + " ...")
        # A sweep's true clock offset is told from the fakes' truth logs (drivers/sim/truth.py).
        with SimCellProcesses(robot, seed=seed, log_dir=Path(tmp) / "truth" if sweep else None) as cell:
            raw = cell.settings_dict()
            raw["service"] = {"data_dir": str(data)}
            raw["plan"]["n_poses"] = n_poses
            raw["plan"]["seed"] = seed
            settings = settings_from_dict(raw, "<demo>")
            keys = []
            app = create_app(settings, on_new_key=lambda key, s: keys.append(key))
            service = ServiceThread(app).start()
            timing["start_s"] = time.monotonic() - t0
            try:
                result = _drive(service.url, keys[0], n_poses, robot, say, progress, timing, t0,
                                Path(out_dir) if sweep else None, cell)
            except httpx.HTTPError as e:
                raise DemoError(f"the service at {service.url} did not answer: {type(e).__name__}: {e}") from e
            finally:
                service.stop()
    err = {"error_rot_deg": rotation_error_deg(result["T"], TRUE_T_TOOL_LIDAR),
           "error_euler_sum_deg": euler_sum_error_deg(result["T"], TRUE_T_TOOL_LIDAR),
           "error_trans_mm": translation_error_mm(result["T"], TRUE_T_TOOL_LIDAR)}
    timing["total_s"] = time.monotonic() - t0
    out = {**result["doc"], **err, "robot": robot, "campaign_id": result["campaign_id"],
           "calibration_id": result["calibration_id"], "samples": result["samples"], "timing_s": timing,
           **result.get("sweep", {})}
    return out


# Planning and solving are seconds of CPU on an idle PC and can take minutes on a loaded one.
LONG_WORK_TIMEOUT = httpx.Timeout(30.0, read=600.0)


def _drive(url: str, key: str, n_poses: int, robot: str, say, progress, timing: dict, t0: float,
           sweep_dir: Path | None, cell) -> dict:
    with httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=60.0) as c:
        dev = check_response(c.get("/v1/devices", params={"connect": "true"}), "device status")
        for name in ("robot", "scanner"):
            if not dev[name]["connected"]:
                raise DemoError(f"the {name} did not connect: {dev[name].get('error')}")
        say(f"service up; robot {dev['robot']['kind']} at {dev['robot']['address']} "
            f"(armed: {dev['robot']['armed']}), scanner at {dev['scanner']['address']}")
        if not dev["robot"]["armed"]:
            st = check_response(c.post("/v1/devices/robot/arm"), "arm the robot")
            say(f"robot armed remotely (mode {st['mode']})")
        say(f"planning {n_poses} poses around the taught reference ...")
        plan = check_response(c.post("/v1/plans", json={"n_poses": n_poses}, timeout=LONG_WORK_TIMEOUT), "plan")
        p = plan["plan"]
        say(f"plan {plan['id']}: predicted sd {max(p['sd_rot_deg']):.4f} deg / {max(p['sd_trans_mm']):.3f} mm, "
            f"condition {p['condition_number']:.1f}, travel {p['travel_mm'] / 1000:.1f} m")
        timing["plan_s"] = time.monotonic() - t0
        camp = check_response(c.post("/v1/campaigns/run", json={"plan_id": plan["id"]}), "start campaign")
        cid = camp["id"]
        say(f"campaign {cid}: move, settle, scan, persist ...")
        last = _follow(c, cid, n_poses, progress)
        prog = check_response(c.get(f"/v1/campaigns/{cid}/progress"), "progress")
        end = time.monotonic() + 120.0
        while prog["status"] not in CampaignState.ENDED and time.monotonic() < end:  # a stream cut short: ask
            time.sleep(0.2)
            prog = check_response(c.get(f"/v1/campaigns/{cid}/progress"), "progress")
        timing["campaign_s"] = time.monotonic() - t0
        if prog["status"] != CampaignState.DONE:
            raise DemoError(f"campaign {cid} ended {prog['status']}: {prog.get('error')}")
        last = {**last, "samples": prog["samples"]}
        say("calibrating (joint estimator) ...")
        cal = check_response(c.post(f"/v1/campaigns/{cid}/calibrate", json={}, timeout=LONG_WORK_TIMEOUT), "calibrate")
        timing["calibrate_s"] = time.monotonic() - t0
        T = np.asarray(cal["T_tool_lidar"]["matrix"], dtype=float)
        out = {"T": T, "doc": cal["result"], "campaign_id": cid, "calibration_id": cal["id"],
               "samples": last.get("samples")}
        if sweep_dir is not None:
            from .demo_sweep import run_sweep

            out["sweep"] = run_sweep(c, cal["id"], sweep_dir, say, progress, truth_logs=(cell.send_log, cell.motion_log))
            timing["sweep_s"] = time.monotonic() - t0
        return out


def summary(out: dict) -> str:
    """The human-readable demo result."""
    T = np.asarray(out["T_tool_lidar"]["matrix"])
    u = out.get("uncertainty") or {}
    lines = [
        f"robot {out['robot'].upper()}: {out['samples']} samples, calibration {out['calibration_id']}",
        "T_tool_lidar (mm):",
        *("  " + " ".join(f"{v:10.4f}" for v in row) for row in T[:3]),
        f"error vs the hidden truth: {out['error_rot_deg']:.4f} deg (Euler sum {out['error_euler_sum_deg']:.4f} deg), "
        f"{out['error_trans_mm']:.3f} mm",
    ]
    if u:
        lines.append(f"reported sd: {max(u['sd_rot_deg']):.4f} deg, {max(u['sd_trans_mm']):.3f} mm (largest axis)")
    if "sweep_id" in out:
        from .demo_sweep import sweep_summary

        lines.append(sweep_summary(out))
    lines.append(f"took {out['timing_s']['total_s']:.1f} s")
    return "\n".join(lines)
