"""A fake ABB IRC5 controller (RobotWare 6) on loopback as a process: RWS 1.0 over HTTP, the
CellCal RAPID module emulated, and an EGM sender. ``--rws-version 2`` makes it an OmniCore-style
RWS 2.0 server instead (Basic auth, versioned media types, actions as path segments; HTTPS when
given ``--cert``/``--key``).

The fake is drivers/sim/abb_controller.py (FakeIRC5: RAPID data, the CellCal program, faults,
EGM), reached over drivers/sim/abb_http.py (listener, digest / basic auth, sessions, content
negotiation) and drivers/sim/abb_routes.py (the RWS 1.0 and 2.0 resources), with the
representations of drivers/sim/abb_rws.py, the EGM messages of drivers/sim/abb_egm.py and the
RAPID literals of drivers/abb/rapid.py. This module is its command line.

Run it: ``python -m drivers.sim.abb --rws-port 0`` prints ``abb rws http://H:P egm H:Q control
H:C`` and then ``ready``; SIGTERM or SIGINT stops it.
"""

from __future__ import annotations

import argparse
import re
import sys

from drivers.sim.abb_controller import FakeIRC5
from drivers.sim.control import run_until_signalled
from drivers.sim.motion import MotionSettings

__all__ = ["add_arguments", "build_arg_parser", "fake_from_args", "main", "serve"]


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def _named_literal(text: str) -> tuple[str, str]:
    name, sep, lit = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z]\w*", name):
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=LITERAL")
    return name, lit


def build_arg_parser(prog: str = "python -m drivers.sim.abb") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="A fake ABB IRC5 (RWS 1.0 + EGM) or OmniCore (RWS 2.0) controller.")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--rws-port", type=int, default=8080, help="RWS port (default 8080; 0 = any free port)")
    p.add_argument("--rws-version", type=int, choices=(1, 2), default=1,
                   help="1: IRC5/RobotWare 6 (digest, ?json=1); 2: OmniCore/RobotWare 7 (basic, hal+json;v=2.0)")
    p.add_argument("--egm-host", default="127.0.0.1", help="where EGM datagrams go (the PC; default 127.0.0.1)")
    p.add_argument("--egm-port", type=int, default=6510, help="EGM UDP port on the PC (default 6510; -1 = no EGM)")
    p.add_argument("--egm-rate", type=float, default=250.0, help="EGM messages per second (default 250)")
    p.add_argument("--control-port", type=int, default=0, help="JSON fault-control port (default 0 = any free; -1 = none)")
    p.add_argument("--scanner-control", type=_host_port, default=None, metavar="HOST:PORT",
                   help="the scanner fake's control port: tell it the arm's trajectory")
    p.add_argument("--motion-log", metavar="FILE", default=None,
                   help="append one JSON line per motion segment as it ends: start_s / end_s (host wall clock), "
                        "start_mono / end_mono, T_start / T_end (flange, base frame, mm)")
    p.add_argument("--username", default="Default User")
    p.add_argument("--password", default="robotics")
    p.add_argument("--session-limit", type=int, default=70, help="RWS sessions before 503 (default 70)")
    p.add_argument("--cert", default=None, help="TLS certificate (PEM) for RWS 2.0 over HTTPS")
    p.add_argument("--key", default=None, help="TLS private key (PEM) for RWS 2.0 over HTTPS")
    p.add_argument("--rapid-running", action="store_true", help="start with RAPID executing the CellCal loop")
    p.add_argument("--noise-mm", type=float, default=0.0, help="sd of the reported pose noise, mm (default 0)")
    p.add_argument("--noise-deg", type=float, default=0.0, help="sd of the reported orientation noise, deg (default 0)")
    p.add_argument("--max-speed", type=float, default=1000.0, help="the arm's TCP speed limit, mm/s (default 1000)")
    p.add_argument("--accel", type=float, default=2000.0, help="the arm's acceleration, mm/s^2 (default 2000)")
    p.add_argument("--tooldata", type=_named_literal, action="append", default=[], metavar="NAME=LITERAL",
                   help='declare a tooldata, e.g. t1=[TRUE,[[0,0,100],[1,0,0,0]],[1,[0,0,1],[1,0,0,0],0,0,0]]')
    p.add_argument("--wobjdata", type=_named_literal, action="append", default=[], metavar="NAME=LITERAL",
                   help="declare a wobjdata literal")
    p.add_argument("--seed", type=int, default=0)


def fake_from_args(a) -> FakeIRC5:
    settings = MotionSettings(max_speed_mm_s=a.max_speed, accel_mm_s2=a.accel, pose_noise_mm=a.noise_mm,
                              pose_noise_deg=a.noise_deg)
    return FakeIRC5(a.host, a.rws_port, rws_version=a.rws_version, egm_host=a.egm_host,
                    egm_port=None if a.egm_port < 0 else a.egm_port, egm_rate_hz=a.egm_rate,
                    control_port=None if a.control_port < 0 else a.control_port,
                    scanner_control=a.scanner_control, username=a.username, password=a.password,
                    session_limit=a.session_limit, certfile=a.cert, keyfile=a.key, settings=settings,
                    rapid_running=a.rapid_running, tools=dict(a.tooldata), wobjs=dict(a.wobjdata), seed=a.seed,
                    motion_log=a.motion_log)


def serve(a, out=sys.stdout) -> int:
    """Run the fake until SIGTERM or SIGINT; prints the addresses, then ``ready``."""

    def line(fake) -> str:
        egm = f"{fake.egm_target[0]}:{fake.egm_target[1]}" if fake.egm_target else "none"
        ctl = fake.control_address
        return f"abb rws {fake.base_url} egm {egm} control " + (f"{ctl[0]}:{ctl[1]}" if ctl else "none")

    return run_until_signalled(fake_from_args(a), line, out)


def main(argv: list[str] | None = None) -> int:
    return serve(build_arg_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
