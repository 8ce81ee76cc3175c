"""A stop-and-scan campaign on the simulated cell under load, judged by the cell's own truth.

:func:`run_campaign_under_load` starts the simulated cell (api.simcell, its fakes logging what
really happened), the service in this process (as ``cellcal demo`` does), CPU hogs (busy
processes, as an HMI, a historian and a virus scan on a cell PC) and a reader process (REST
pollers of the campaign's progress and SSE followers of its events, loopback only, bounded in
time); runs one campaign, calibrates it, and checks every stored sample against the fakes'
send and motion logs (drivers/sim/truth.py). benchmarks/bench_campaign_load.py prints its
figures; tests/e2e/test_truth_e2e.py asserts on them.

The reader process: ``python -m api.simtruth readers --url U --key K --campaign ID --pollers N
--followers M --seconds S`` reads until its stdin closes or S seconds pass, then prints one JSON
line of counts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from cellcal.geometry import rotation_error_deg, translation_error_mm

from .runner import CampaignState
from .simcell import TRUE_T_TOOL_LIDAR, SimCellProcesses
from .sse import aread_events

__all__ = ["Hogs", "control_command", "run_campaign_under_load", "main"]

class Hogs:
    """``n`` busy-loop processes (each ends by itself after ``max_s`` at the latest); stopped
    by their process ids."""

    def __init__(self, n: int, max_s: float = 1800.0):
        self.n = int(n)
        self.max_s = float(max_s)
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Hogs:
        code = f"import time\nt = time.time() + {self.max_s}\nwhile time.time() < t: pass\n"
        self.procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(self.n)]
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait(10)
        self.procs = []


class _Readers:
    """The reader process (module docstring) for one campaign."""

    def __init__(self, url: str, key: str, campaign_id: str, pollers: int, followers: int, max_s: float):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "api.simtruth", "readers", "--url", url, f"--key={key}", "--campaign", campaign_id,
             "--pollers", str(pollers), "--followers", str(followers), "--seconds", str(max_s)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def stop(self, timeout_s: float = 60.0) -> dict:
        try:
            out, err = self.proc.communicate("", timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return {"error": (err or "")[-500:], "returncode": self.proc.returncode}


def _check(r: httpx.Response, what: str) -> dict:
    if r.status_code >= 400:
        raise RuntimeError(f"{what}: HTTP {r.status_code}: {r.text[:500]}")
    return r.json()


def control_command(address: tuple[str, int], msg: dict, timeout_s: float = 10.0) -> dict:
    """One JSON command to a fake's control port (drivers/sim/control.py) and its JSON reply."""
    with socket.create_connection(address, timeout=timeout_s) as s:
        s.sendall((json.dumps(msg) + "\n").encode())
        return json.loads(s.makefile("rb").readline() or b"{}")


def run_campaign_under_load(robot: str = "abb", *, hogs: int = 4, pollers: int = 50, followers: int = 100,
                            n_poses: int = 30, seed: int = 0, work_dir=None, campaign_timeout_s: float = 900.0,
                            say=lambda text: None) -> dict:
    """Run one campaign as the module docstring says; returns its figures: ``samples``,
    ``rejected`` (targets), ``stale`` / ``unverified`` (by the truth checker), ``stale_reasons``,
    ``trusted``, ``error_rot_deg`` / ``error_trans_mm`` (vs the hidden truth; None if no result),
    ``sd_rot_deg`` / ``sd_trans_mm`` (max reported), ``load_max`` (1-min load average, max seen),
    ``campaign_s``, ``scanner`` (the scanner fake's status), ``readers`` (their counts),
    ``state`` and ``error`` of the campaign."""
    from drivers.sim.truth import check_campaign

    from .app import create_app
    from .demo import ServiceThread
    from .settings import settings_from_dict

    tmp = tempfile.TemporaryDirectory(prefix="cellcal-load-") if work_dir is None else None
    work = Path(work_dir if work_dir is not None else tmp.name)
    out: dict = {"robot": robot, "hogs": hogs, "pollers": pollers, "followers": followers, "n_poses": n_poses}
    loads: list[float] = []
    stop_sampling = threading.Event()

    def sample_load():
        while not stop_sampling.wait(1.0):
            loads.append(os.getloadavg()[0])

    try:
        with SimCellProcesses(robot, seed=seed, log_dir=work / "truth") as cell, Hogs(hogs):
            raw = cell.settings_dict()
            raw["service"] = {"data_dir": str(work / "data")}
            raw["plan"]["n_poses"] = n_poses
            raw["plan"]["seed"] = seed
            keys: list[str] = []
            app = create_app(settings_from_dict(raw, "<load>"), on_new_key=lambda key, s: keys.append(key))
            service = ServiceThread(app).start(timeout_s=120.0)
            sampler = threading.Thread(target=sample_load, daemon=True)
            sampler.start()
            readers = None
            try:
                with httpx.Client(base_url=service.url, headers={"X-API-Key": keys[0]}, timeout=120.0) as c:
                    dev = _check(c.get("/v1/devices", params={"connect": "true"}), "device status")
                    if not dev["robot"].get("armed"):
                        _check(c.post("/v1/devices/robot/arm"), "arm the robot")
                    plan = _check(c.post("/v1/plans", json={"n_poses": n_poses}), "plan")
                    cid = _check(c.post("/v1/campaigns/run", json={"plan_id": plan["id"]}), "start campaign")["id"]
                    out["campaign_id"] = cid
                    say(f"campaign {cid} running beside {hogs} hogs, {pollers} pollers, {followers} followers")
                    t0 = time.monotonic()
                    readers = _Readers(service.url, keys[0], cid, pollers, followers, campaign_timeout_s + 60.0)
                    prog = _check(c.get(f"/v1/campaigns/{cid}/progress"), "progress")
                    deadline = t0 + campaign_timeout_s
                    while prog["status"] not in CampaignState.ENDED and time.monotonic() < deadline:
                        time.sleep(0.5)
                        prog = _check(c.get(f"/v1/campaigns/{cid}/progress"), "progress")
                    out["campaign_s"] = time.monotonic() - t0
                    out["readers"] = readers.stop()
                    readers = None
                    out["state"], out["error"] = prog["status"], prog.get("error")
                    out["samples"] = prog.get("samples")
                    out["rejected"] = prog.get("rejected")
                    out["scanner"] = control_command(cell.scanner_control, {"cmd": "status"})
                    out["devices"] = c.get("/v1/devices").json()
                    directory = _check(c.get(f"/v1/campaigns/{cid}"), "campaign")["directory"]
                    out["directory"] = directory
                    out.update(_calibrate(c, cid))
            finally:
                if readers is not None:
                    readers.stop()
                stop_sampling.set()
                service.stop()
        # the fakes are stopped: their logs are complete
        rep = check_campaign(directory, cell.send_log, cell.motion_log)
        out["samples_checked"] = len(rep.samples)
        out["stale"], out["unverified"] = rep.stale, rep.unverified
        out["stale_reasons"] = [f"sample {s.index}: {'; '.join(s.reasons)}" for s in rep.samples if s.stale or not s.verified]
        lags = [x.lag_after_settle_s for s in rep.samples for x in s.scans if x.lag_after_settle_s is not None]
        out["scan_after_settle_s"] = [min(lags), float(np.median(lags)), max(lags)] if lags else None
        offs = [s.pose_offset_mm for s in rep.samples if s.pose_offset_mm is not None]
        out["pose_offset_mm_max"] = max(offs) if offs else None
        errs = [s.settle_error_s for s in rep.samples if s.settle_error_s is not None]
        out["settle_error_s"] = [min(errs), max(errs)] if errs else None
        out["load_max"] = max(loads) if loads else os.getloadavg()[0]
        out["truth_dir"] = str(work / "truth")
        return out
    finally:
        if tmp is not None:
            tmp.cleanup()


def _calibrate(c: httpx.Client, cid: str) -> dict:
    r = c.post(f"/v1/campaigns/{cid}/calibrate", json={})
    body = r.json()
    if r.status_code == 201:
        cal = body
    elif r.status_code == 422 and body.get("calibration_id"):
        cal = _check(c.get(f"/v1/calibrations/{body['calibration_id']}"), "untrusted calibration")
    else:
        return {"trusted": None, "calibrate_error": body.get("detail", r.text)[:300], "error_rot_deg": None,
                "error_trans_mm": None, "sd_rot_deg": None, "sd_trans_mm": None}
    T = np.asarray(cal["T_tool_lidar"]["matrix"], dtype=float)
    u = (cal.get("result") or {}).get("uncertainty") or {}
    return {"trusted": r.status_code == 201, "untrusted_reason": None if r.status_code == 201 else body.get("detail"),
            "error_rot_deg": rotation_error_deg(T, TRUE_T_TOOL_LIDAR),
            "error_trans_mm": translation_error_mm(T, TRUE_T_TOOL_LIDAR),
            "sd_rot_deg": max(u["sd_rot_deg"]) if u.get("sd_rot_deg") else None,
            "sd_trans_mm": max(u["sd_trans_mm"]) if u.get("sd_trans_mm") else None}


# ---------------------------------------------------------------------- the reader process


async def _readers(url: str, key: str, cid: str, pollers: int, followers: int, seconds: float) -> dict:
    counts = {"polls": 0, "poll_errors": 0, "events": 0, "streams": 0, "stream_errors": 0}
    end = time.monotonic() + seconds
    stop = asyncio.Event()
    limits = httpx.Limits(max_connections=pollers + followers + 10, max_keepalive_connections=pollers + followers + 10)
    async with httpx.AsyncClient(base_url=url, headers={"X-API-Key": key}, limits=limits,
                                 timeout=httpx.Timeout(30.0, read=120.0)) as client:
        async def poll():
            while not stop.is_set() and time.monotonic() < end:
                try:
                    r = await client.get(f"/v1/campaigns/{cid}/progress")
                    counts["polls" if r.status_code == 200 else "poll_errors"] += 1
                except httpx.HTTPError:
                    counts["poll_errors"] += 1
                    await asyncio.sleep(0.1)

        async def follow():
            while not stop.is_set() and time.monotonic() < end:
                try:
                    async with client.stream("GET", f"/v1/campaigns/{cid}/events") as r:
                        counts["streams"] += 1
                        async for _ in aread_events(r):
                            counts["events"] += 1
                            if stop.is_set():
                                return
                except httpx.HTTPError:
                    counts["stream_errors"] += 1
                await asyncio.sleep(0.2)  # a stream that ended (campaign over): follow again

        async def watch_stdin():
            loop = asyncio.get_running_loop()
            await loop.run_in_executor(None, sys.stdin.read)
            stop.set()

        tasks = [asyncio.create_task(poll()) for _ in range(pollers)]
        tasks += [asyncio.create_task(follow()) for _ in range(followers)]
        watcher = asyncio.create_task(watch_stdin())
        try:
            await asyncio.wait_for(stop.wait(), timeout=max(0.0, end - time.monotonic()))
        except TimeoutError:
            pass
        stop.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        watcher.cancel()
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m api.simtruth")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("readers", help="REST pollers and SSE followers of one campaign (module docstring)")
    r.add_argument("--url", required=True)
    r.add_argument("--key", required=True)
    r.add_argument("--campaign", required=True)
    r.add_argument("--pollers", type=int, default=50)
    r.add_argument("--followers", type=int, default=100)
    r.add_argument("--seconds", type=float, default=600.0)
    a = p.parse_args(argv)
    counts = asyncio.run(_readers(a.url, a.key, a.campaign, a.pollers, a.followers, a.seconds))
    print(json.dumps(counts), flush=True)
    os._exit(0)  # the stdin watcher's executor thread is blocked in read(): do not wait for it


if __name__ == "__main__":
    sys.exit(main())
