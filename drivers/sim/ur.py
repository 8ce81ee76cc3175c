"""A fake UR e-Series controller on loopback, complete enough for ur_rtde 1.6.5: the process,
its command line and :class:`FakeURProcess`, which runs it for tests.

The fake is split by concern: the controller's state machine is drivers/sim/ur_controller.py
(FakeUR), its connections drivers/sim/ur_sessions.py, the UR10e kinematics drivers/sim/ur10e.py,
and the RTDE bytes drivers/ur/rtde.py, the codec the UR driver uses too. Three servers on one
host address with the controller's FIXED ports (parallel fakes therefore use distinct 127.0.0.x
addresses):

* RTDE on 30004 (docs/protocols/robots.md D.1): ``V`` (protocol version, accepted), ``v``
  (controller version), ``O`` (output recipe: the reply lists the types ur_rtde's built-in table
  assumes, ``NOT_FOUND`` for unknown names and recipe id 0), ``I`` (input recipe: ``IN_USE`` for
  a register another connection holds, ``NOT_FOUND`` for unknown names), ``S`` (refused without
  an output recipe), ``P``, and ``U`` both ways: inputs write the controller's registers,
  outputs stream at the requested frequency, on the 2 ms (CB3: 8 ms) control cycle.
* Dashboard on 29999: a line protocol (see FakeUR.dashboard).
* Script on 30003: a sink that recognises the uploaded ``def rtde_control():`` program and then
  plays it (see drivers/sim/ur_controller.py). The real port also streams the realtime
  interface; this one does not (ur_rtde never reads it).

Faults over the JSON-lines control port (drivers/sim/control.py; commands in FakeUR.control):
``status``, ``drop``, ``stall``, ``refuse_moves``, ``protective_stop`` /
``clear_protective_stop``, ``down``, ``noise``, ``set_tcp``.

Run it as a process: ``python -m drivers.sim.ur --host 127.0.0.20`` prints ``ur rtde H:30004
dashboard H:29999 script H:30003 control H:P`` and then ``ready``; stops on SIGTERM/SIGINT.
:class:`FakeURProcess` does that for tests (ur_rtde clients need the fake in another process).
Options: ``--version``, ``--tcp-offset x,y,z,rx,ry,rz`` (m, rad), ``--scanner-control H:P``,
``--motion-log FILE``, ``--noise-mm``, ``--noise-deg``.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import sys
import time

from cellcal.geometry import T_from_ur_pose
from drivers.sim.control import run_until_signalled
from drivers.sim.motion import MotionSettings
from drivers.sim.ur_controller import FakeUR

__all__ = ["FakeURProcess", "add_arguments", "build_arg_parser", "main", "serve"]


# ---------------------------------------------------------------------- as a subprocess


class FakeURProcess:
    """The fake in its own process (``python -m drivers.sim.ur``), for tests with ur_rtde, whose
    constructors hold the GIL (docs/protocols/robots.md D.3): an in-process fake would deadlock.
    ``args``: extra command line options. Starts on construction, waits for ``ready``
    (``start_timeout_s``); :meth:`control` sends one JSON control command; :meth:`stop`
    terminates it (idempotent)."""

    def __init__(self, host: str, *args: str, start_timeout_s: float = 60.0):
        import subprocess
        import tempfile

        self.host = host
        # stderr to a file, not a pipe nobody drains: read back only to say why a start failed
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.sim.ur", "--host", host, "--control-port", "0", *args],
            stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        self.control_address: tuple[str, int] | None = None
        deadline = time.monotonic() + start_timeout_s
        lines = []
        try:
            while time.monotonic() < deadline:
                line = self.proc.stdout.readline()
                if not line:
                    break
                lines.append(line.strip())
                m = re.search(r"control (\S+):(\d+)", line)
                if m:
                    self.control_address = (m.group(1), int(m.group(2)))
                if line.strip() == "ready":
                    return
            self.proc.kill()  # its stderr is complete once it is gone
            self.proc.wait(timeout=5.0)
            self._stderr.seek(0)
            err = self._stderr.read().strip().splitlines()[-3:]
            raise RuntimeError(f"fake UR on {host} did not get ready: {lines}; stderr: {err}")
        except BaseException:
            self.stop()
            raise

    def control(self, cmd: str, **fields) -> dict:
        with socket.create_connection(self.control_address, timeout=5.0) as s:
            s.sendall((json.dumps({"cmd": cmd, **fields}) + "\n").encode())
            return json.loads(s.makefile("rb").readline())

    def status(self) -> dict:
        return self.control("status")

    def stop(self) -> None:
        import subprocess

        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._stderr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


# ---------------------------------------------------------------------- process entry point


def build_arg_parser(prog: str = "python -m drivers.sim.ur") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="A fake UR e-Series controller (RTDE, dashboard, script port).")
    add_arguments(p)
    return p


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} must be HOST:PORT")
    return host, int(port)


def _ur_pose(text: str) -> list[float]:
    vals = [float(v) for v in text.split(",")]
    if len(vals) != 6:
        raise argparse.ArgumentTypeError(f"{text!r} must be six comma-separated numbers x,y,z,rx,ry,rz")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1); ports 30004, 29999, 30003 are fixed")
    p.add_argument("--control-port", type=int, default=0,
                   help="JSON fault-control port (default 0 = any free port; -1 = none)")
    p.add_argument("--scanner-control", type=_host_port, default=None, metavar="HOST:PORT",
                   help="tell the scanner fake's control port the arm's trajectory")
    p.add_argument("--motion-log", metavar="FILE", default=None,
                   help="append one JSON line per motion segment as it ends: start_s / end_s (host wall clock), "
                        "start_mono / end_mono, T_start / T_end (flange, base frame, mm)")
    p.add_argument("--version", default="5.11.0", help="controller version to report (default 5.11.0)")
    p.add_argument("--tcp-offset", type=_ur_pose, default=None, metavar="X,Y,Z,RX,RY,RZ",
                   help="the controller's TCP relative to the flange, m and rotation vector (default 0)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="sd of reported position noise, mm (default 0)")
    p.add_argument("--noise-deg", type=float, default=0.0, help="sd of reported rotation noise, deg (default 0)")
    p.add_argument("--seed", type=int, default=0)


def serve(a, out=sys.stdout) -> int:
    """Run the fake until SIGTERM or SIGINT; prints the addresses, then ``ready``."""
    tcp = None if a.tcp_offset is None else T_from_ur_pose(a.tcp_offset)
    fake = FakeUR(a.host, control_port=None if a.control_port < 0 else a.control_port, version=a.version,
                  T_flange_tcp=tcp, scanner_control=a.scanner_control, seed=a.seed, motion_log=a.motion_log,
                  settings=MotionSettings(pose_noise_mm=a.noise_mm, pose_noise_deg=a.noise_deg))

    def line(f) -> str:
        ad = f.addresses()
        return "ur " + " ".join(f"{k} {h}:{p}" for k, (h, p) in ad.items()) + ("" if "control" in ad else " control none")

    return run_until_signalled(fake, line, out)


def main(argv: list[str] | None = None) -> int:
    return serve(build_arg_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
