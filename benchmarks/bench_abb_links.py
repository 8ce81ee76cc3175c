"""How fast does the ABB driver talk, and how soon does it see a lost link? AbbRobot
(drivers/abb/robot.py) against the ABB controller fake (``python -m drivers.sim.abb``) as its own
process on loopback.

Rows: the RWS 1.0 round trip (one ``GET rw/rapid/execution`` on the kept session; p50 / p95 /
max in ms over ``--requests``), the EGM stream during a 150 mm move at 200 mm/s (datagrams per
second received, sequence gaps), and the time from the fault command to the error that ends a
move in flight for a ``down`` (listener closed) and a ``stall`` (requests held) of the fake, each
``--faults`` times (p50 / max in ms; the driver's bound is request_timeout_s 0.5 s and
link_timeout_s). The load average is printed with the table. The tests
(tests/drivers/test_abb_robot.py) check the same behaviours without timing them.

Run: ``python benchmarks/bench_abb_links.py [--requests 200] [--faults 3]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tree this script is in

from cellcal.geometry import make_T
from cellcal.limits import MotionLimits
from drivers.abb.robot import AbbRobot
from drivers.errors import DriverError

ROOT = Path(__file__).resolve().parents[1]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Fake:
    """The fake as a process: its RWS port, control address and EGM target port."""

    def __init__(self):
        self.egm_port = _free_udp_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.sim.abb", "--host", "127.0.0.1", "--rws-port", "0", "--egm-host",
             "127.0.0.1", "--egm-port", str(self.egm_port), "--control-port", "0"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        text = ""
        while "ready" not in text:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError("the ABB fake exited before it was ready")
            text += line
        self.rws_port = int(re.search(r"rws http://[\d.]+:(\d+)", text).group(1))
        m = re.search(r"control ([\d.]+):(\d+)", text)
        self.control = (m.group(1), int(m.group(2)))

    def cmd(self, **kw) -> dict:
        with socket.create_connection(self.control, timeout=30.0) as s:
            s.sendall((json.dumps(kw) + "\n").encode())
            return json.loads(s.makefile("r").readline())

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _robot(fake: Fake) -> AbbRobot:
    r = AbbRobot("127.0.0.1", MotionLimits(np.full(3, -5000.0), np.full(3, 5000.0), 500.0), rws_port=fake.rws_port,
                 egm_port=fake.egm_port, egm_host="127.0.0.1")
    r.connect()
    if not r.state().armed:
        r.arm()
    return r


def round_trips(r: AbbRobot, n: int) -> np.ndarray:
    """ms of each of ``n`` execution-state requests on the robot's session."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r.rws.execution_state()
        out.append((time.perf_counter() - t0) * 1000.0)
    return np.array(out)


def egm_during_move(r: AbbRobot) -> tuple[float, int]:
    """(datagrams per second received during a 150 mm move, sequence gaps in it)."""
    home = r.pose().T_base_tool
    r.start_stream(timeout_s=30.0)
    r.poses.take()
    n0, g0, t0 = r.egm.received, r.egm.gaps, time.perf_counter()
    r.move_to(make_T(home[:3, :3], home[:3, 3] + [150.0, 0.0, 0.0]), 200.0, 60.0)
    rate = (r.egm.received - n0) / (time.perf_counter() - t0)
    gaps = r.egm.gaps - g0
    r.move_to(home, 300.0, 60.0)
    r.stop_stream()
    return rate, gaps


def fault_latency_ms(fake: Fake, r: AbbRobot, fault: str) -> float:
    """ms from the fault command to the error that ends a move in flight; the fault is then
    ended and the robot reconnected and sent home."""
    home = r.pose().T_base_tool
    out: dict = {}

    def move():
        try:
            r.move_to(make_T(home[:3, :3], home[:3, 3] + [150.0, 0.0, 0.0]), 100.0, 60.0)
        except DriverError as exc:
            out["exc"] = exc
        out["t"] = time.monotonic()

    th = threading.Thread(target=move, daemon=True)
    th.start()
    deadline = time.monotonic() + 30.0
    while not fake.cmd(cmd="status")["moving"]:
        if time.monotonic() > deadline:
            raise RuntimeError("the fake did not start moving")
        time.sleep(0.01)
    t_fault = time.monotonic()
    fake.cmd(cmd=fault, seconds=3600.0)
    th.join(60.0)
    fake.cmd(cmd=fault, seconds=0.0)
    if "exc" not in out:
        raise RuntimeError(f"the move outlived the {fault}")
    latency = (out["t"] - t_fault) * 1000.0
    deadline = time.monotonic() + 60.0
    while True:
        try:
            r.connect(timeout_s=30.0)
            break
        except DriverError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    while r.rws.controller_state() != "motoron" and time.monotonic() < deadline:
        time.sleep(0.05)
    if r.state().fault:
        r.clear_fault()
    r.arm()
    while r.pending() and time.monotonic() < deadline:
        time.sleep(0.05)
    r.move_to(home, 300.0, 60.0)
    return latency


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--faults", type=int, default=3)
    a = p.parse_args(argv)
    fake = Fake()
    try:
        fake.cmd(cmd="noise", pose_mm=0.0, pose_deg=0.0)
        r = _robot(fake)
        try:
            rt = round_trips(r, a.requests)
            rate, gaps = egm_during_move(r)
            lat = {f: np.array([fault_latency_ms(fake, r, f) for _ in range(a.faults)]) for f in ("down", "stall")}
        finally:
            r.close()
    finally:
        fake.close()
    print(f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"{'what':<34} {'p50':>9} {'p95/max':>9}")
    print(f"{'RWS 1.0 round trip, ms':<34} {np.median(rt):9.2f} {np.percentile(rt, 95):9.2f}")
    print(f"{'EGM received during a move, Hz':<34} {rate:9.0f} {'gaps ' + str(gaps):>9}")
    for f, v in lat.items():
        print(f"{f + ' mid-move to error, ms':<34} {np.median(v):9.0f} {v.max():9.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
