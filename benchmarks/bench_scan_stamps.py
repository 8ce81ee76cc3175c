"""Do scan stamps stay true on a busy host? `cellcal scanner capture` against the fake LMS4121R
(drivers/sim/scanner.py) with its send log, each delivered stamp compared with the time the fake
measured that scan (matched by the device clock reading ``time_since_startup_us``).

Scenarios: ``idle``; ``hogs`` (busy loops beside it, 2 per core by default); ``hogs+stop``
(the same, and the capture process SIGSTOPped for 2 s and, later, 1 s: its reader is behind by
seconds of telegrams when it resumes). Each prints one row: scans delivered, dropped as
unstamped (by reason), link drops (the fake closes a connection whose writes block for 0.2 s),
reads that left a backlog, p50 / p99 / max of |stamp - measured| in ms,
and the load average. Run: ``python benchmarks/bench_scan_stamps.py [--seconds 20] [--hogs N]
[--read-stamps] [--full]`` (``--read-stamps``: the portable path, arrivals timed by reads;
``--full``: write the ranges too, so the capture's consumer competes with its reader).

tests/drivers/test_sick_device.py runs the ``hogs+stop`` scenario through :func:`run_scenario`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 600.0
STOPS = ((2.0, 4.0), (1.0, 4.0))  # (seconds stopped, seconds of stream before the stop)
_HOG = "import time\nt = time.monotonic() + {limit}\nwhile time.monotonic() < t: pass"


def start_hogs(n: int, limit_s: float = 900.0) -> list[subprocess.Popen]:
    """``n`` busy-loop processes (each ends by itself after ``limit_s`` at the latest)."""
    return [subprocess.Popen([sys.executable, "-c", _HOG.format(limit=limit_s)]) for _ in range(n)]


def stop_all(procs) -> None:
    """SIGCONT (in case), then SIGTERM, every process in ``procs`` that still runs, and reap it."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10.0)


def start_fake(send_log: Path) -> tuple[subprocess.Popen, int]:
    """The fake scanner as its own process, logging every telegram it sends; (process, port)."""
    p = subprocess.Popen([sys.executable, "-m", "drivers.sim.scanner", "--host", "127.0.0.1", "--port", "0",
                          "--control-port", "-1", "--send-log", str(send_log)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    head = p.stdout.readline().split()  # scanner H:P control ...
    if p.stdout.readline().strip() != "ready":
        stop_all([p])
        raise RuntimeError(f"the fake scanner did not start: {head}")
    return p, int(head[1].rsplit(":", 1)[1])


def _lines(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return f.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _wait_lines(path: Path, n: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while _lines(path) < n:
        if proc.poll() is not None:
            return  # ended (its exit status says why)
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path}: fewer than {n} records within {timeout_s:g} s")
        time.sleep(0.05)


def run_capture(port: int, out: Path, seconds: float, stops=(), read_stamps: bool = False,
                full: bool = False, timeout_s: float = 300.0) -> dict:
    """`cellcal scanner capture` of ``seconds`` of scans into ``out``; ``stops``: (stopped s,
    stream s before it) pairs, each a SIGSTOP of the capture once it has written that much more.
    Returns {"rc", "stderr", "stopped": [[from, to] wall s]}."""
    count = round(seconds * RATE_HZ)
    argv = [sys.executable, "-m", "api.cli", "scanner", "capture", "--host", "127.0.0.1", "--port", str(port),
            "--count", str(count), "--jsonl", str(out), "--timeout-s", "30"]
    argv += ["--read-stamps"] * read_stamps + ["--timing-only"] * (not full)
    cap = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stopped = []
    try:
        written = 0
        for dur, before in stops:
            written += round(before * RATE_HZ)
            _wait_lines(out, written, cap, timeout_s)
            if cap.poll() is not None:
                break
            t0 = time.time()
            cap.send_signal(signal.SIGSTOP)
            time.sleep(dur)  # the fault itself: the reader is stopped this long
            cap.send_signal(signal.SIGCONT)
            stopped.append([t0, time.time()])
        _, err = cap.communicate(timeout=timeout_s)
    finally:
        stop_all([cap])
    return {"rc": cap.returncode, "stderr": err, "stopped": stopped}


def stamp_errors(out: Path, send_log: Path) -> tuple[np.ndarray, int]:
    """(scan_stamp_s - measured_s for every captured scan found in the send log (s), how many
    captured scans were not in the log)."""
    measured = {}
    for line in send_log.read_text().splitlines():
        r = json.loads(line)
        measured[r["time_since_startup_us"]] = r["measured_s"]
    err, missing = [], 0
    for line in out.read_text().splitlines():
        r = json.loads(line)
        m = measured.get(r["device"]["time_since_startup_us"])
        if m is None:
            missing += 1
        else:
            err.append(r["scan_stamp_s"] - m)
    return np.array(err), missing


def parse_counts(stderr: str) -> dict:
    """The capture's closing counts: unstamped (and reasons), link drops, reads behind, stamp source."""
    m = re.search(r"(\d+) dropped as unstamped \(([^)]*)\), (\d+) link drops, .*?(\d+) reads behind the stream, "
                  r"arrivals timed by (\w+)", stderr)
    if not m:
        return {"unstamped": None, "reasons": "", "link_drops": None, "behind": None, "source": "?"}
    return {"unstamped": int(m[1]), "reasons": m[2], "link_drops": int(m[3]), "behind": int(m[4]), "source": m[5]}


def run_scenario(name: str, workdir: Path, seconds: float = 20.0, hogs: int = 0, stops=(),
                 read_stamps: bool = False, full: bool = False) -> dict:
    """One row of the table (module docstring); the raw errors (s) under "errors"."""
    send_log, out = workdir / f"{name}.sent.jsonl", workdir / f"{name}.scans.jsonl"
    for p in (send_log, out):
        p.unlink(missing_ok=True)
    fake, port = start_fake(send_log)
    hog_procs = start_hogs(hogs)
    try:
        cap = run_capture(port, out, seconds, stops, read_stamps=read_stamps, full=full)
        load = os.getloadavg()[0]
    finally:
        stop_all(hog_procs)
        stop_all([fake])
    err, missing = stamp_errors(out, send_log)
    a = np.abs(err) * 1e3
    return {"scenario": name, "rc": cap["rc"], "stderr": cap["stderr"], "delivered": len(err) + missing,
            "missing": missing, "errors": err, "stopped": cap["stopped"],
            "p50_ms": float(np.percentile(a, 50)) if a.size else float("nan"),
            "p99_ms": float(np.percentile(a, 99)) if a.size else float("nan"),
            "max_ms": float(a.max()) if a.size else float("nan"), "load1": load, **parse_counts(cap["stderr"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="capture length, s of scans (default 20)")
    ap.add_argument("--hogs", type=int, default=2 * (os.cpu_count() or 1), help="busy loops (default 2 per core)")
    ap.add_argument("--read-stamps", action="store_true", help="the portable path: arrivals timed by reads")
    ap.add_argument("--full", action="store_true", help="write the ranges too (a busy consumer in the capture)")
    a = ap.parse_args()
    print(f"{os.cpu_count()} cores, {a.seconds:g} s captures at {RATE_HZ:g} Hz, {a.hogs} hogs, "
          f"arrivals by {'reads' if a.read_stamps else 'kernel stamps'}, {'full' if a.full else 'timing-only'} records")
    head = f"{'scenario':<10} {'delivered':>9} {'unstamped':>9} {'drops':>5} {'behind':>7} {'p50 ms':>7} " \
           f"{'p99 ms':>7} {'max ms':>7} {'load1':>6}  reasons"
    print(head + "\n" + "-" * len(head))
    with tempfile.TemporaryDirectory() as d:
        for name, hogs, stops in (("idle", 0, ()), ("hogs", a.hogs, ()), ("hogs+stop", a.hogs, STOPS)):
            r = run_scenario(name, Path(d), a.seconds, hogs, stops, a.read_stamps, a.full)
            print(f"{name:<10} {r['delivered']:>9} {r['unstamped']!s:>9} {r['link_drops']!s:>5} {r['behind']!s:>7} "
                  f"{r['p50_ms']:>7.3f} "
                  f"{r['p99_ms']:>7.3f} {r['max_ms']:>7.3f} {r['load1']:>6.2f}  {r['reasons']}"
                  + ("" if r["rc"] == 0 else f"  (capture exit {r['rc']}: {r['stderr'].strip()[-200:]})"))


if __name__ == "__main__":
    main()
