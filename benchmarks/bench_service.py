"""The service's own speed (issue 6): per-pose overhead of the campaign runner, and the latency
of the REST read endpoints under 50 concurrent clients.

1. Per-pose overhead: a campaign on the simulated cell as processes (fake scanner + ABB or UR
   fake, the real drivers). For each pose the runner records the move, the wait for the scans,
   the pose read after them, and the rest: combining the scans, the feature check, the fsynced
   append, the store update and the events. Target: rest <= 20 ms per pose (median and p95
   printed).
2. Read latency: the service as its own process (``cellcal serve``) with a store holding
   campaigns and calibrations; 50 concurrent clients, each on its own keep-alive connection
   (opened before the clock starts, as a polling PLC or dashboard keeps it), send GETs back to
   back to the read endpoints on loopback: a closed loop with no think time, the hardest case.
   Target: p99 <= 50 ms.

Run: python benchmarks/bench_service.py [--robot abb|ur] [--poses N] [--requests N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OVERHEAD_TARGET_MS = 20.0
P99_TARGET_MS = 50.0
CLIENTS = 50
PATHS = None  # override to measure single endpoints


def _pct(a, q) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q))


def per_pose_overhead(robot: str, poses: int) -> dict:
    from api.devices import Devices
    from api.planning import plan_request
    from api.runner import CampaignRunner, RunOptions, create_campaign
    from api.settings import settings_from_dict
    from api.simcell import SimCellProcesses
    from api.store import Store
    from cellcal.plan import generate_plan

    with tempfile.TemporaryDirectory() as tmp, SimCellProcesses(robot) as cell:
        raw = cell.settings_dict()
        raw["plan"]["n_poses"] = poses
        settings = settings_from_dict(raw)
        plan = generate_plan(plan_request(settings))
        store = Store(Path(tmp) / "db.sqlite3")
        devices = Devices(settings)
        devices.robot().arm()
        runner = CampaignRunner(store, devices)
        cid = create_campaign(store, Path(tmp), plan.targets, RunOptions(speed_mm_s=800.0, scans_per_pose=5, settle_s=0.02),
                              {"fixture": {"kind": "inner-corner"}})
        t0 = time.perf_counter()
        runner.start(cid)
        runner.wait(600)
        wall = time.perf_counter() - t0
        job = runner.job
        devices.close()
        store.close()
    if job.state != "done":
        raise SystemExit(f"campaign ended {job.state}: {job.error}")
    t = job.timings
    col = {k: [x[k] * 1000 for x in t] for k in ("move_s", "scan_s", "pose_s", "overhead_s")}
    return {"robot": robot, "poses": len(t), "wall_s": wall, **{k: (_pct(v, 50), _pct(v, 95)) for k, v in col.items()}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(tmp: Path) -> tuple[subprocess.Popen, str, str]:
    from api.security import hash_key

    key = "bench-admin-key"
    keyfile = tmp / "keys.json"
    keyfile.write_text(json.dumps({"keys": {hash_key(key): {"role": "admin", "name": "bench"}}}))
    cfg = tmp / "cell.toml"
    cfg.write_text(f'[service]\ndata_dir = "{tmp / "data"}"\napi_key_file = "{keyfile}"\n')
    port = _free_port()
    p = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--config", str(cfg), "--port", str(port)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    return p, f"http://127.0.0.1:{port}", key


def read_latency(requests_per_client: int, interval_s: float = 0.0) -> dict:
    import httpx

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        proc, url, key = _serve(tmp)
        try:
            h = {"X-API-Key": key}
            with httpx.Client(base_url=url, headers=h, timeout=60) as c:
                end = time.monotonic() + 30
                while True:
                    try:
                        if c.get("/v1/health").status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    if time.monotonic() > end:
                        raise SystemExit("the service did not start: " + proc.stderr.read().decode()[-2000:])
                    time.sleep(0.1)
                ids = []
                for seed in range(3):
                    cid = c.post("/v1/campaigns/simulate", json={"poses": 20, "seed": seed + 1}).json()["id"]
                    cal = c.post(f"/v1/campaigns/{cid}/calibrate", json={}).json()["id"]
                    ids.append((cid, cal))
                c.post(f"/v1/calibrations/{ids[0][1]}/activate")
            paths = PATHS or ["/v1/health", "/v1/campaigns", f"/v1/campaigns/{ids[0][0]}", "/v1/calibrations",
                     "/v1/calibrations/active", f"/v1/calibrations/{ids[1][1]}", f"/v1/campaigns/{ids[2][0]}/progress",
                     "/v1/devices"]
            lat: dict[str, list] = {p: [] for p in paths}
            errors = 0
            host, port = url.rsplit("//", 1)[1].split(":")

            async def client(k: int, ready: asyncio.Event, go: asyncio.Event):
                # A keep-alive HTTP/1.1 connection driven by hand: httpx costs the client more CPU
                # per request than the service spends answering, which would measure the client.
                nonlocal errors
                reader, writer = await asyncio.open_connection(host, int(port))

                async def get(path: str) -> int:
                    writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nX-API-Key: {key}\r\n\r\n".encode())
                    head = await reader.readuntil(b"\r\n\r\n")
                    status = int(head[9:12])
                    length = int(head.lower().split(b"content-length:", 1)[1].split(b"\r\n", 1)[0])
                    await reader.readexactly(length)
                    return status

                await get("/v1/health")  # connected and warm before the clock starts
                ready.set()
                await go.wait()
                if interval_s > 0:  # spread the pollers' phases over one interval
                    await asyncio.sleep(interval_s * k / CLIENTS)
                next_t = time.perf_counter()
                for j in range(requests_per_client):
                    path = paths[(k + j) % len(paths)]
                    if interval_s > 0:
                        next_t += interval_s
                        await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
                    t = time.perf_counter()
                    status = await get(path)
                    lat[path].append((time.perf_counter() - t) * 1000)
                    errors += status != 200
                writer.close()

            async def all_clients():
                go = asyncio.Event()
                readies = [asyncio.Event() for _ in range(CLIENTS)]
                tasks = [asyncio.create_task(client(k, readies[k], go)) for k in range(CLIENTS)]
                for r in readies:
                    await r.wait()
                go.set()
                t0 = time.perf_counter()
                await asyncio.gather(*tasks)
                return time.perf_counter() - t0

            wall = asyncio.run(all_clients())
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(20)
    every = [x for v in lat.values() for x in v]
    return {"requests": len(every), "errors": errors, "wall_s": wall, "rps": len(every) / wall,
            "p50": _pct(every, 50), "p95": _pct(every, 95), "p99": _pct(every, 99),
            "per_path_p99": {p: _pct(v, 99) for p, v in lat.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", choices=("abb", "ur", "both"), default="both")
    ap.add_argument("--poses", type=int, default=30)
    ap.add_argument("--requests", type=int, default=100, help="requests per client (50 clients)")
    ap.add_argument("--poll-ms", type=float, default=100.0,
                    help="the polling run's interval per client, ms (default 100: 50 clients x 10 Hz = 500 requests/s)")
    ap.add_argument("--skip-overhead", action="store_true")
    ap.add_argument("--skip-reads", action="store_true")
    a = ap.parse_args(argv)
    ok = True
    if not a.skip_overhead:
        print("per-pose times, ms (median / p95)")
        print(f"{'robot':6} {'poses':>5} {'move':>15} {'scans':>13} {'pose read':>11} {'overhead':>13} {'wall s':>7}")
        for robot in (("abb", "ur") if a.robot == "both" else (a.robot,)):
            r = per_pose_overhead(robot, a.poses)
            f = lambda v: f"{v[0]:6.1f} /{v[1]:6.1f}"  # noqa: E731
            print(f"{robot:6} {r['poses']:5d} {f(r['move_s']):>15} {f(r['scan_s']):>13} {f(r['pose_s']):>11} "
                  f"{f(r['overhead_s']):>13} {r['wall_s']:7.1f}")
            ok &= r["overhead_s"][0] <= OVERHEAD_TARGET_MS
        print(f"target: overhead median <= {OVERHEAD_TARGET_MS:g} ms per pose")
    if not a.skip_reads:
        for label, interval in ((f"polling, each client every {a.poll_ms:g} ms", a.poll_ms / 1000.0),
                                ("closed loop, no think time (saturation)", 0.0)):
            r = read_latency(a.requests, interval)
            print(f"\nREST reads, {CLIENTS} concurrent clients, {label}: {r['requests']} requests in {r['wall_s']:.1f} s "
                  f"({r['rps']:.0f}/s), {r['errors']} errors")
            print(f"latency ms: p50 {r['p50']:.1f}  p95 {r['p95']:.1f}  p99 {r['p99']:.1f}  (target p99 <= {P99_TARGET_MS:g})")
            for p, v in r["per_path_p99"].items():
                print(f"  p99 {v:7.1f}  {p}")
            if interval > 0:
                ok &= r["p99"] <= P99_TARGET_MS and r["errors"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
