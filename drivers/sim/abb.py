"""A fake ABB IRC5 controller (RobotWare 6) on loopback: RWS 1.0 over HTTP, the CellCal RAPID
module emulated, and an EGM sender. ``--rws-version 2`` makes it an OmniCore-style RWS 2.0
server instead (Basic auth, versioned media types, actions as path segments; HTTPS when given
``--cert``/``--key``).

RWS 1.0 (shared/reference/robots.md A.1, B.1): HTTP Digest MD5 qop=auth ("Default User" /
"robotics" by default); the first request gets 401 + ``WWW-Authenticate: Digest``; the 2xx reply
that authenticates sets the cookies ``-http-session-`` and ``ABBCX``; a request carrying a live
session cookie needs no Authorization. At most ``session_limit`` sessions (503 beyond);
``GET /logout`` ends one. ``?json=1`` (repeated is fine) answers ``application/json`` with
``_embedded._state[]`` items whose values are strings; without it XHTML (``li``/``span``
classes). Errors: ``{"_embedded": {"status": {"code", "msg"}}}`` with 400 (bad argument or
literal), 403 (mastership, operating mode, controller state), 404 (unknown resource, symbol,
signal), 406 (RWS 2.0 without a versioned Accept), 415 (RWS 2.0 POST without the versioned
Content-Type), 503 (session limit). The error ``code`` numbers are this fake's own negative
stand-ins, not RobotWare's.

Endpoints (RWS 1.0 form; 2.0 in :func:`_route_v2`): ``rw/motionsystem/mechunits/ROB_1/robtarget``
(``tool``, ``wobj``, ``coordinate`` = Base | Word | World | Wobj | Tool, default Wobj),
``.../jointtarget`` (deg), ``rw/rapid/symbol/data/RAPID/T_ROB1[/module]/{symbol}`` (GET; POST
``?action=set`` ``value=``), ``rw/rapid/tasks[/T_ROB1?action=activate|deactivate]``,
``rw/rapid/tasks/T_ROB1/motion?resource=robtarget``, ``rw/rapid/execution`` (GET; POST
``?action=start|stop|resetpp``), ``rw/panel/ctrlstate`` (GET; ``?action=setctrlstate``),
``rw/panel/opmode``, ``rw/panel/speedratio`` (GET; ``?action=setspeedratio``),
``rw/mastership[/cfg|motion|rapid]?action=request|release``, ``users/rmmp``,
``users/rmmp/poll``, ``rw/iosystem/signals/Local/DRV_1/{DRV1K1|DO_SCAN|AO_SPEED}``,
``POST /subscription`` (201 + the ``ws://.../poll/N`` link and a Location header; there is NO
WebSocket server behind it), ``GET /logout``, ``GET /``.

Mastership as on RobotWare 6: symbol writes take mastership implicitly in AUTO (refused with
403 while another session holds it through ``rw/mastership?action=request``); in MANR every
write, RAPID start and mastership request needs RMMP (``users/rmmp``, granted at once unless
``rmmp_auto_grant`` is off).

The RAPID program (deploy/abb/CellCal.mod, task T_ROB1) is emulated by the controller loop:
while execution runs, the motors are on and ``cc_seq <> cc_done``, it reads cc_target, resolves
cc_tool / cc_wobj (tooldata / wobjdata symbols; tool0 and wobj0 exist), moves the simulated arm
(drivers.sim.motion.SimMotion) linearly at cc_speed (x speedratio; capped at 250 mm/s outside
AUTO) and once the arm stands still sets ``cc_done := seq``, ``cc_status := 0``. A command it
cannot run (unknown tool/wobj, speed <= 0, ``refuse_moves``) ends with ``cc_status`` = an
ERRNO stand-in (:data:`ERRNO_STANDIN`; RobotWare's numbers are not known here), ``cc_msg``
naming the ERR_ constant, ``cc_done := seq``, and no motion. Stopping execution mid-move stops
the arm with the ramp; starting again finishes the interrupted MoveL (``resetpp`` abandons it:
main's first line marks whatever is pending as done). Motors off and a protective stop stop the
arm and the program; after ``clear_protective_stop`` the controller is in ``motoroff``.

EGM (robots.md B.2, B.3): ``abb.egm.EgmRobot`` datagrams at ``egm_rate`` Hz to ``egm_target``
whenever the controller is up (as if EGMStreamStart ran; the fake streams regardless of the
RAPID state): seqno +1 per message, tm = controller ms (u32), feedBack / planned joints (deg),
flange pose in base (mm, u0..u3 = w,x,y,z) and time (Unix s/us), motor, MCI and RAPID states,
moveIndex (moves started), utilizationRate (% of the speed limit). EgmSensor replies on the same
socket are counted, not acted on.

Faults over the JSON-lines control port (or the methods of the same names): ``status``,
``drop`` (RWS connections reset; EGM silent for ``egm_silence_s``, default 0.3), ``stall`` (seconds: requests held
unanswered, EGM silent), ``refuse_moves`` (on), ``protective_stop``,
``clear_protective_stop``, ``down`` (seconds: listener closed, sessions lost, EGM silent; the
RAPID program keeps its state), ``noise`` (pose_mm, pose_deg), ``opmode`` (AUTO | MANR),
``motors`` (on | off). The status reply counts what reached the controller:
``commands_received`` per kind (``move`` = commands the RAPID loop picked up, ``move_refused``,
``symbol_write``, ``exec_start``, ``exec_stop``, ``exec_resetpp``, ``ctrlstate``, ``mastership``,
``rmmp``, ``io_write``, ``speedratio``), ``symbol_writes`` per symbol, ``moves_started`` (arm
motions), ``auth_challenges``, ``sessions``, ``connections``, ``egm_sent`` / ``egm_received``.

Run it: ``python -m drivers.sim.abb --rws-port 0`` prints ``abb rws http://H:P egm H:Q control
H:C`` and then ``ready``; SIGTERM or SIGINT stops it.
"""

from __future__ import annotations

import argparse
import base64
import collections
import dataclasses
import functools
import http.server
import json
import math
import re
import secrets
import socket
import socketserver
import ssl
import sys
import threading
import time
from dataclasses import dataclass
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np

from cellcal.geometry import T_from_abb, T_to_abb, inv_T
from drivers.sim.abb_egm import EgmSender, build_egm_robot
from drivers.sim.abb_rws import (
    RAPID_TYPES,
    DigestChallenger,
    LiteralError,
    RwsError,
    format_literal,
    format_num,
    parse_literal,
    render_error,
    render_json_v1,
    render_json_v2,
    render_xhtml,
)
from drivers.sim.control import run_until_signalled, serve_control_port
from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion, pseudo_joints_deg

__all__ = ["CELLCAL_SYMBOLS", "ERRNO_STANDIN", "FakeIRC5", "add_arguments", "build_arg_parser", "main", "serve"]

TASK = "T_ROB1"
MECHUNIT = "ROB_1"
MODULE = "CellCal"
EAX_UNUSED = 9e9
MANUAL_SPEED_CAP_MM_S = 250.0  # manual reduced speed

# The PERS data of deploy/abb/CellCal.mod: (name, RAPID type, initial literal; None = the home pose).
CELLCAL_SYMBOLS: tuple[tuple[str, str, str | None], ...] = (
    ("cc_target", "robtarget", None),
    ("cc_speed", "num", "100"),
    ("cc_tool", "string", '"tool0"'),
    ("cc_wobj", "string", '"wobj0"'),
    ("cc_seq", "num", "0"),
    ("cc_done", "num", "0"),
    ("cc_status", "num", "0"),
    ("cc_msg", "string", '""'),
    # LOCAL PERS in the module: the tool and work object GetDataVal resolved for the current command.
    ("cc_tooldata", "tooldata", "[TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]]"),
    ("cc_wobjdata", "wobjdata", '[FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]'),
)

# RAPID's ERRNO values are RobotWare constants whose numbers this fake does not know; it reports
# these stand-ins in cc_status (and the constant's name in cc_msg, as CellCal.mod does).
ERRNO_STANDIN = {"ERR_ROBLIMIT": 41001, "ERR_OUTSIDE_REACH": 41002, "ERR_SYM_ACCESS": 41003,
                 "ERR_SYMBOL_TYPE": 41004, "ERR_ARGVALERR": 41005}
# cc_msg texts, as CellCal.mod writes them.
CC_MSG = {"ERR_ROBLIMIT": "ERR_ROBLIMIT: target outside joint limits",
          "ERR_OUTSIDE_REACH": "ERR_OUTSIDE_REACH: target out of reach",
          "ERR_SYM_ACCESS": "ERR_SYM_ACCESS: unknown cc_tool or cc_wobj",
          "ERR_SYMBOL_TYPE": "ERR_SYMBOL_TYPE: cc_tool/cc_wobj has the wrong type"}
CC_BAD_SPEED = -1  # CellCal.mod's own code for cc_speed <= 0 (checked before the MoveL)

# The fake's own RWS error codes (negative like the controller's HRESULT-style codes).
E_NOT_FOUND = -1073445859
E_BAD_ARG = -1073445865
E_MASTERSHIP = -1073445860
E_STATE = -1073442812
E_IO_ACCESS = -1073445881  # the code of "IO write rejected by access level" (abb_robot_client#11)
E_SESSIONS = -1073445880
E_AUTH = -1073445876

_TOOL0 = "[TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]]"
_WOBJ0 = '[FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]'

_EXEC_START_FIELDS = {
    "regain": {"continue", "regain", "clear"},
    "execmode": {"continue", "stepin", "stepover", "stepout", "stepback", "steplast", "stepmotion"},
    "cycle": {"forever", "asis", "once", "oncedone"},
    "condition": {"none", "callchain"},
    "stopatbp": {"disabled", "enabled"},
    "alltaskbytsp": {"true", "false"},
}


@dataclass
class Symbol:
    name: str
    module: str
    rapid_type: str
    value: object
    readonly: bool = False

    @property
    def literal(self) -> str:
        return format_literal(self.value)


@dataclass
class Signal:
    path: str  # network/device/name
    kind: str  # DI, DO, AI, AO
    value: float = 0.0


@dataclass
class _Session:
    sid: str
    abbcx: int
    rmmp: str = "NONE"  # NONE, PENDING, GRANTED


@dataclass
class _Move:
    seq: float
    T_flange: np.ndarray
    speed_mm_s: float
    started: bool = False
    interrupted: bool = False


def robtarget_value(T_wobj_tcp: np.ndarray) -> list:
    """A robtarget value (nested lists) for a TCP pose (4, 4, mm) in its work object."""
    trans, q = T_to_abb(T_wobj_tcp)
    j = pseudo_joints_deg(T_wobj_tcp)
    conf = [float(math.floor(j[0] / 90.0)), float(math.floor(j[3] / 90.0)), float(math.floor(j[5] / 90.0)), 0.0]
    return [list(map(float, trans)), list(map(float, q)), conf, [EAX_UNUSED] * 6]


def _pose_T(pose_value) -> np.ndarray:
    """(4, 4) transform of a RAPID pose value [[x,y,z],[q1..q4]] (mm); the quaternion is normalised."""
    q = np.asarray(pose_value[1], dtype=float)
    n = float(np.linalg.norm(q))
    if not n > 1e-6:
        raise ValueError("orientation quaternion is zero")
    return T_from_abb(pose_value[0], q / n)


# ---------------------------------------------------------------------- the HTTP side


class _Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False

    def __init__(self, addr, handler, fake: FakeIRC5, tls: ssl.SSLContext | None):
        self.fake = fake
        self.tls = tls
        super().__init__(addr, handler)

    def handle_error(self, request, client_address):
        # A reset or timed-out client connection is routine here (drop, down, stalls); anything
        # else is a bug of the fake and is printed.
        if not isinstance(sys.exc_info()[1], (OSError, ssl.SSLError)):
            super().handle_error(request, client_address)

    def get_request(self):
        conn, addr = self.socket.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.tls is not None:
            conn = self.tls.wrap_socket(conn, server_side=True, do_handshake_on_connect=False)
        self.fake._register_conn(conn)
        return conn, addr


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "Appweb/4"  # what an IRC5 calls itself
    timeout = 30.0

    def setup(self):
        super().setup()
        if isinstance(self.connection, ssl.SSLSocket):
            self.connection.do_handshake()

    def finish(self):
        try:
            super().finish()
        finally:
            self.server.fake._unregister_conn(self.connection)

    def log_message(self, fmt, *args):  # quiet: tests read stdout for "ready"
        pass

    def do_GET(self):
        self._handle("GET")

    def do_POST(self):
        self._handle("POST")

    def do_PUT(self):
        self._handle("PUT")

    def do_DELETE(self):
        self._handle("DELETE")

    def _reply(self, status: int, body: bytes = b"", ctype: str | None = None, headers=()) -> None:
        self.send_response(status)
        for k, v in headers:
            self.send_header(k, v)
        if status != 204:
            self.send_header("Content-Type", ctype or "text/plain")
            self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if status != 204 and body:
            self.wfile.write(body)

    def _handle(self, method: str) -> None:
        fake: FakeIRC5 = self.server.fake
        n = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(n) if n > 0 else b""
        if not fake._wait_while_stalled():
            self.close_connection = True
            return
        try:
            reply = fake._http_request(method, self.path, self.headers, raw)
        except Exception as e:  # noqa: BLE001 - a bug of the fake answers 500 instead of hanging the client
            err = RwsError(500, E_STATE, f"fake ABB internal error: {type(e).__name__}: {e}")
            reply = (500, render_error(err, "json1", "/"), "application/json")
            print(f"fake ABB: {method} {self.path}: {type(e).__name__}: {e}", file=sys.stderr)
        try:
            self._reply(*reply)
        except OSError:
            self.close_connection = True


# ---------------------------------------------------------------------- the controller


class FakeIRC5:
    """The fake controller. Ports 0 pick free ports (see :attr:`rws_address`,
    :attr:`control_address`); ``control_port`` None opens no control channel; ``egm_port``
    None sends no EGM. ``rws_version`` 1 (IRC5) or 2 (OmniCore; TLS if ``certfile`` and
    ``keyfile`` are given). ``T_home``: initial flange pose (4, 4, base, mm; default the scanner
    fake's home pose). ``rapid_running``: start with RAPID executing (default: stopped, program
    pointer at main, motors on, AUTO). ``tools`` / ``wobjs``: extra tooldata / wobjdata literals
    by name (module ``user``). ``symbols``: extra test variables {name: (type, literal)} in
    module ``user``. ``scanner_control``: (host, port) of the scanner fake's control port to
    tell the arm's trajectory (drivers/sim/motion.py ScannerLink); ``motion_log``: path of the
    segment log (drivers/sim/motion.py MotionLog).
    """

    def __init__(self, host: str = "127.0.0.1", rws_port: int = 8080, *, rws_version: int = 1,
                 egm_host: str = "127.0.0.1", egm_port: int | None = 6510, egm_rate_hz: float = 250.0,
                 control_port: int | None = None, scanner_control: tuple[str, int] | None = None,
                 username: str = "Default User", password: str = "robotics", session_limit: int = 70,
                 certfile: str | None = None, keyfile: str | None = None, T_home=None,
                 settings: MotionSettings | None = None, rapid_running: bool = False,
                 tools: dict[str, str] | None = None, wobjs: dict[str, str] | None = None,
                 symbols: dict[str, tuple[str, str]] | None = None, rmmp_auto_grant: bool = True,
                 seed: int = 0, motion_log: str | None = None):
        if rws_version not in (1, 2):
            raise ValueError(f"fake ABB: rws_version {rws_version} must be 1 or 2")
        if not (math.isfinite(egm_rate_hz) and 0 < egm_rate_hz <= 1000):
            raise ValueError(f"fake ABB: egm_rate_hz {egm_rate_hz} must be in (0, 1000]")
        self.host = host
        self.rws_version = rws_version
        self._rws_port = int(rws_port)
        self._control_port = control_port
        self.egm_target = None if egm_port is None else (egm_host, int(egm_port))
        self.egm_rate_hz = float(egm_rate_hz)
        self.session_limit = int(session_limit)
        self.rmmp_auto_grant = rmmp_auto_grant
        self._auth_user, self._auth_password = username, password
        self._digest = DigestChallenger(username, password)
        self._tls = None
        if certfile or keyfile:
            if rws_version != 2:
                raise ValueError("fake ABB: --cert/--key are for RWS 2.0 (HTTPS); RWS 1.0 is plain HTTP")
            self._tls = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            self._tls.load_cert_chain(certfile, keyfile)
        if T_home is None:
            from cellcal.sim import paper_cell, sample_tool_poses

            T_home = sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]
        self._scanner = None if scanner_control is None else ScannerLink(*scanner_control)
        self.motion = SimMotion(np.asarray(T_home, dtype=float), settings or MotionSettings(), seed=seed,
                                link=self._scanner, motion_log=motion_log)

        self._lock = threading.RLock()
        self.symbols: dict[str, Symbol] = {}
        self._add("tool0", "BASE", "tooldata", _TOOL0, readonly=True)
        self._add("wobj0", "BASE", "wobjdata", _WOBJ0, readonly=True)
        for name, rtype, lit in CELLCAL_SYMBOLS:
            if lit is None:
                self.symbols[name] = Symbol(name, MODULE, rtype, robtarget_value(self.motion.pose()))
            else:
                self._add(name, MODULE, rtype, lit)
        for name, lit in (tools or {}).items():
            self._add(name, "user", "tooldata", lit)
        for name, lit in (wobjs or {}).items():
            self._add(name, "user", "wobjdata", lit)
        for name, (rtype, lit) in (symbols or {}).items():
            self._add(name, "user", rtype, lit)
        self.signals = {s.path: s for s in (Signal("Local/DRV_1/DRV1K1", "DI", 1.0), Signal("Local/DRV_1/DO_SCAN", "DO"),
                                            Signal("Local/DRV_1/AO_SPEED", "AO"))}

        # controller state
        self.ctrlstate = "motoron"
        self.opmode = "AUTO"
        self.speedratio = 100
        self.exec_running = False
        self.cycle = "forever"
        self._pp_at_main = True
        self.task_active = True
        self._move: _Move | None = None
        self.refuse_moves = False
        self._mastership_holder: str | None = None
        self._sessions: dict[str, _Session] = {}
        self._abbcx = 0
        self._subscriptions = 0

        # counters
        self.counters: collections.Counter = collections.Counter()
        self.symbol_writes: collections.Counter = collections.Counter()
        self.auth_challenges = 0
        self.connections = 0
        self.requests = 0

        # servers and faults
        self._stop = threading.Event()
        self._stall_until = 0.0
        self._down_until = 0.0
        self._egm_silent_until = 0.0
        self._srv_lock = threading.Lock()
        self._server: _Server | None = None
        self._server_thread: threading.Thread | None = None
        self._conns: set = set()
        self._conns_lock = threading.Lock()
        self._control: socket.socket | None = None
        self._egm: EgmSender | None = None
        self._threads: list[threading.Thread] = []
        self._relisten: threading.Timer | None = None
        if rapid_running:
            self._start_execution_locked("forever")

    def _add(self, name, module, rtype, literal, readonly=False):
        self.symbols[name] = Symbol(name, module, rtype, parse_literal(rtype, literal), readonly)

    def add_symbol(self, name: str, rapid_type: str, literal: str, module: str = "user") -> None:
        """Declare a RAPID variable (tests; tooldata / wobjdata become usable as cc_tool / cc_wobj)."""
        if rapid_type not in RAPID_TYPES:
            raise ValueError(f"fake ABB: unknown RAPID type {rapid_type!r}")
        with self._lock:
            self._add(name, module, rapid_type, literal)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> FakeIRC5:
        self._listen()
        if self._control_port is not None:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.host, int(self._control_port)))
            s.listen(8)
            s.settimeout(0.2)
            self._control = s
            self._threads.append(_spawn(self._control_loop, "fake-abb-control"))
        if self.egm_target is not None:
            self._egm = EgmSender(*self.egm_target, bind_host=self.host)
        self._threads.append(_spawn(self._controller_loop, "fake-abb-controller"))
        return self

    def _listen(self) -> None:
        with self._srv_lock:
            srv = _Server((self.host, self._rws_port), _Handler, self, self._tls)
            self._rws_port = srv.server_address[1]  # keep the port across a "down"
            self._server = srv
            self._server_thread = _spawn(functools.partial(srv.serve_forever, poll_interval=0.05), "fake-abb-rws")

    def _close_listener(self) -> None:
        with self._srv_lock:
            srv, self._server = self._server, None
            if srv is not None:
                srv.shutdown()
                srv.server_close()
        self._reset_connections()

    def stop(self) -> None:
        """Close every connection and socket; joins the server threads."""
        self._stop.set()
        if self._relisten is not None:
            self._relisten.cancel()
        self._close_listener()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._control is not None:
            self._control.close()
        if self._egm is not None:
            self._egm.close()
        if self._scanner is not None:
            self._scanner.close()
        self.motion.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def rws_address(self) -> tuple[str, int]:
        return self.host, self._rws_port

    @property
    def base_url(self) -> str:
        return f"{'https' if self._tls else 'http'}://{self.host}:{self._rws_port}"

    @property
    def control_address(self) -> tuple[str, int] | None:
        return None if self._control is None else (self.host, self._control.getsockname()[1])

    @property
    def egm_address(self) -> tuple[str, int] | None:
        """The controller's own EGM socket (where EgmSensor replies go)."""
        return None if self._egm is None else self._egm.address

    # ------------------------------------------------------------------ connections

    def _register_conn(self, conn) -> None:
        with self._conns_lock:
            self._conns.add(conn)
            self.connections += 1

    def _unregister_conn(self, conn) -> None:
        with self._conns_lock:
            self._conns.discard(conn)

    def _reset_connections(self) -> None:
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # ------------------------------------------------------------------ faults

    def drop(self, egm_silence_s: float = 0.3) -> None:
        """Reset every RWS connection now (requests in flight fail; sessions survive) and send
        no EGM for ``egm_silence_s`` (UDP has no connection to reset: a short gap stands in)."""
        self._egm_silent_until = time.monotonic() + float(egm_silence_s)
        self._reset_connections()

    def stall(self, seconds: float) -> None:
        """Answer no request and send no EGM for ``seconds`` (requests are held, then answered)."""
        self._stall_until = time.monotonic() + float(seconds)

    @property
    def stalled(self) -> bool:
        return time.monotonic() < self._stall_until

    @property
    def is_down(self) -> bool:
        return time.monotonic() < self._down_until

    def down(self, seconds: float) -> None:
        """Close the RWS listener and every connection, forget the sessions, silence EGM for
        ``seconds``, then listen again on the same port."""
        self._down_until = time.monotonic() + float(seconds)
        self._close_listener()
        with self._lock:
            self._sessions.clear()
            self._mastership_holder = None
        if self._relisten is not None:
            self._relisten.cancel()
        self._relisten = threading.Timer(float(seconds), self._come_back)
        self._relisten.daemon = True
        self._relisten.start()

    def _come_back(self) -> None:
        if not self._stop.is_set():
            self._listen()

    def set_refuse_moves(self, on: bool = True) -> None:
        self.refuse_moves = bool(on)

    def protective_stop(self) -> None:
        """Guard stop: the arm ramps down, RAPID stops, ctrlstate ``guardstop`` until cleared."""
        with self._lock:
            self.motion.trigger_protective_stop()
            self.ctrlstate = "guardstop"
            self._stop_execution_locked()

    def clear_protective_stop(self) -> None:
        """Reset the guard stop; the controller is then in ``motoroff``."""
        with self._lock:
            self.motion.clear_protective_stop()
            if self.ctrlstate == "guardstop":
                self.ctrlstate = "motoroff"

    def set_noise(self, pose_mm: float = 0.0, pose_deg: float = 0.0) -> None:
        self.motion.settings = dataclasses.replace(self.motion.settings, pose_noise_mm=float(pose_mm),
                                                   pose_noise_deg=float(pose_deg))

    def set_opmode(self, mode: str) -> None:
        """AUTO or MANR (the key switch). Changing the mode stops RAPID and drops RMMP grants."""
        mode = mode.upper()
        if mode not in ("AUTO", "MANR"):
            raise ValueError(f"opmode {mode!r} must be AUTO or MANR")
        with self._lock:
            if mode != self.opmode:
                self._stop_execution_locked()
                for s in self._sessions.values():
                    s.rmmp = "NONE"
                if mode == "MANR" and self.ctrlstate == "motoron":
                    self.ctrlstate = "motoroff"
            self.opmode = mode

    def set_motors(self, on: bool) -> None:
        """Motors on / off as from the panel (no AUTO check; a guard stop still blocks motors on)."""
        with self._lock:
            if on:
                if self.ctrlstate == "guardstop":
                    raise ValueError("guard stop active: clear it first")
                self.ctrlstate = "motoron"
            else:
                self._motors_off_locked()

    def _motors_off_locked(self) -> None:
        self.ctrlstate = "motoroff"
        self._stop_execution_locked()

    def status(self) -> dict:
        with self._lock:
            return {
                "ok": True,
                "moves_started": self.motion.moves_started,
                "moving": self.motion.moving(),
                "pose": self.motion.pose().tolist(),
                "connections": self.connections,
                "open_connections": len(self._conns),
                "sessions": len(self._sessions),
                "auth_challenges": self.auth_challenges,
                "requests": self.requests,
                "commands_received": dict(self.counters),
                "symbol_writes": dict(self.symbol_writes),
                "egm_sent": 0 if self._egm is None else self._egm.sent,
                "egm_received": 0 if self._egm is None else self._egm.received,
                "ctrlstate": self.ctrlstate,
                "opmode": self.opmode,
                "execution": "running" if self.exec_running else "stopped",
                "refuse_moves": self.refuse_moves,
                "protective_stop": self.motion.protective_stop,
                "cc": {name: self.symbols[name].literal for name, _, _ in CELLCAL_SYMBOLS},
            }

    def control(self, line: bytes | str | dict) -> dict:
        """Run one control command (a JSON object, see the module docstring); returns the reply."""
        try:
            msg = line if isinstance(line, dict) else json.loads(line)
            cmd = msg["cmd"]
            if cmd == "drop":
                self.drop(float(msg.get("egm_silence_s", 0.3)))
            elif cmd == "stall":
                self.stall(float(msg["seconds"]))
            elif cmd == "refuse_moves":
                self.set_refuse_moves(bool(msg.get("on", True)))
            elif cmd == "protective_stop":
                self.protective_stop()
            elif cmd == "clear_protective_stop":
                self.clear_protective_stop()
            elif cmd == "down":
                self.down(float(msg["seconds"]))
            elif cmd == "noise":
                self.set_noise(float(msg.get("pose_mm", 0.0)), float(msg.get("pose_deg", 0.0)))
            elif cmd == "opmode":
                self.set_opmode(str(msg["mode"]))
            elif cmd == "motors":
                on = msg.get("on", True)
                self.set_motors(on in (True, "on", "ON", 1))
            elif cmd != "status":
                return {"ok": False, "error": f"unknown command {cmd!r}"}
            return self.status()
        except (ValueError, KeyError, TypeError) as e:
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}

    def _control_loop(self) -> None:
        serve_control_port(self._control, self.control, self._stop, "fake-abb-control")

    # ------------------------------------------------------------------ the RAPID program

    def _sym(self, name: str) -> Symbol:
        return self.symbols[name]

    def _set(self, name: str, value) -> None:
        self.symbols[name].value = value

    def _start_execution_locked(self, cycle: str) -> None:
        if self._pp_at_main:
            # main: cc_done := cc_seq (nothing pending), then the loop.
            self._set("cc_done", self._sym("cc_seq").value)
            self._pp_at_main = False
        self.exec_running = True
        self.cycle = cycle

    def _stop_execution_locked(self) -> None:
        self.exec_running = False
        if self._move is not None and not self._move.interrupted:
            self._move.interrupted = True
            self.motion.stop()

    def _resolve(self, kind: str, name: str) -> np.ndarray:
        sym = self.symbols.get(name)
        if sym is None:
            raise KeyError("ERR_SYM_ACCESS")
        if sym.rapid_type != kind:
            raise KeyError("ERR_SYMBOL_TYPE")
        if kind == "tooldata":
            if not sym.value[0]:
                raise ValueError(f"tool {name} is a stationary tool (robhold FALSE), not supported")
            return _pose_T(sym.value[1])
        return _pose_T(sym.value[3]) @ _pose_T(sym.value[4])

    def _fail_command_locked(self, seq: float, code: int, msg: str) -> None:
        self._set("cc_status", float(code))
        self._set("cc_msg", msg[:80])
        self._set("cc_done", seq)
        self.counters["move_refused"] += 1

    def _begin_command_locked(self, seq: float) -> None:
        self.counters["move"] += 1
        tool_name, wobj_name = self._sym("cc_tool").value, self._sym("cc_wobj").value
        speed = float(self._sym("cc_speed").value)
        if not speed > 0:
            self._fail_command_locked(seq, CC_BAD_SPEED, "cc_speed must be > 0")
            return
        try:
            T_flange_tcp = self._resolve("tooldata", tool_name)
            T_base_wobj = self._resolve("wobjdata", wobj_name)
            T_wobj_tcp = _pose_T(self._sym("cc_target").value)
        except KeyError as e:
            err = e.args[0]
            self._fail_command_locked(seq, ERRNO_STANDIN[err], CC_MSG[err])
            return
        except ValueError:  # a stationary tool or a zero quaternion: the module's DEFAULT case
            code = ERRNO_STANDIN["ERR_ARGVALERR"]
            self._fail_command_locked(seq, code, f"ERRNO {code}")
            return
        self._set("cc_tooldata", self.symbols[tool_name].value)
        self._set("cc_wobjdata", self.symbols[wobj_name].value)
        if self.refuse_moves:
            # What CalcJointT raises for an unreachable target.
            self._fail_command_locked(seq, ERRNO_STANDIN["ERR_ROBLIMIT"], CC_MSG["ERR_ROBLIMIT"])
            return
        T_flange = T_base_wobj @ T_wobj_tcp @ inv_T(T_flange_tcp)
        if self.opmode != "AUTO":
            speed = min(speed, MANUAL_SPEED_CAP_MM_S)
        speed *= self.speedratio / 100.0
        self._move = _Move(seq, T_flange, max(speed, 1e-3))
        self._start_move_locked()

    def _start_move_locked(self) -> None:
        mv = self._move
        try:
            self.motion.start_move(mv.T_flange, mv.speed_mm_s)
        except RuntimeError:  # protective stop latched: the program is stopped by it anyway
            mv.interrupted = True
            return
        mv.started, mv.interrupted = True, False

    def _program_step(self) -> None:
        """One scan of the RAPID loop (the controller loop calls it every few ms)."""
        with self._lock:
            moving = self.motion.moving()
            run = self.exec_running and self.ctrlstate == "motoron" and self.task_active
            mv = self._move
            if mv is not None:
                if mv.interrupted:
                    if run and not moving:
                        self._start_move_locked()
                elif not moving and mv.started:
                    # MoveL ... fine + WaitRob \InPos: standing still (the scanner fake knew the segment before it began).
                    self._set("cc_done", mv.seq)
                    self._set("cc_status", 0.0)
                    self._set("cc_msg", "")
                    self._move = None
            elif run:
                seq = self._sym("cc_seq").value
                if seq != self._sym("cc_done").value:
                    self._begin_command_locked(seq)
            # DRV1K1: the drive module's motors-on contactor feedback.
            self.signals["Local/DRV_1/DRV1K1"].value = 1.0 if self.ctrlstate == "motoron" else 0.0

    def _controller_loop(self) -> None:
        period = 0.004
        egm_period = 1.0 / self.egm_rate_hz
        next_egm = time.monotonic()
        while not self._stop.is_set():
            t = time.monotonic()
            try:
                self._program_step()
                self.motion.heartbeat()  # the horizon promised to the scanner fake
                if self._egm is not None:
                    self._egm.drain_replies()
                    if t >= next_egm:
                        next_egm = max(next_egm + egm_period, t - egm_period)
                        if not (self.stalled or self.is_down or t < self._egm_silent_until):
                            self._send_egm()
            except Exception as e:  # noqa: BLE001 - the controller loop must outlive any one step's bug
                print(f"fake ABB: controller loop: {type(e).__name__}: {e}", file=sys.stderr)
            wait = min(period, max(0.0, next_egm - time.monotonic())) if self._egm else period
            self._stop.wait(max(wait, 0.0005))

    def _send_egm(self) -> None:
        with self._lock:
            T_fb = self.motion.reported_pose()
            T_pl = self.motion.pose()
            v, _ = self.motion.tcp_speed()
            motors_on = self.ctrlstate == "motoron"
            running = self.exec_running
            moves = self.motion.moves_started
        egm = self._egm
        msg = build_egm_robot(egm.next_seqno(), egm.tm_ms(), T_fb, pseudo_joints_deg(T_fb), T_pl,
                              pseudo_joints_deg(T_pl), unix_s=time.time(), motors_on=motors_on,
                              rapid_running=running, move_index=moves,
                              utilization=min(100.0, 100.0 * float(np.linalg.norm(v)) / self.motion.settings.max_speed_mm_s))
        egm.send(msg)

    # ------------------------------------------------------------------ HTTP plumbing

    def _wait_while_stalled(self) -> bool:
        while self.stalled:
            if self._stop.is_set():
                return False
            time.sleep(0.02)
        return not self._stop.is_set()

    def _session_from_cookie(self, cookie_header: str | None) -> _Session | None:
        if not cookie_header:
            return None
        for part in cookie_header.split(";"):
            k, _, v = part.strip().partition("=")
            if k == "-http-session-":
                return self._sessions.get(v)
        return None

    def _check_basic(self, header: str | None) -> bool:
        if not header or not header.lower().startswith("basic "):
            return False
        try:
            user, _, pw = base64.b64decode(header[6:].strip()).decode().partition(":")
        except (ValueError, UnicodeDecodeError):
            return False
        return secrets.compare_digest(user, self._auth_user) and secrets.compare_digest(pw, self._auth_password)

    def _http_request(self, method: str, target: str, headers, raw: bytes) -> tuple:
        """(status, body, content type, headers) for one request."""
        self.requests += 1
        url = urlsplit(target)
        path = unquote(url.path).rstrip("/") or "/"
        # abb_robot_client 0.4.0's poll_rmmp joins its base URL twice (GET /http://H:P/users/...):
        # tolerated here; what a real controller answers to that is not known.
        path = re.sub(r"^/https?://[^/]+", "", path) or "/"
        query = parse_qs(url.query, keep_blank_values=True)
        base = f"{self.base_url}/"
        v2 = self.rws_version == 2
        if v2:
            accept = (headers.get("Accept") or "").replace(" ", "").lower()
            if "application/hal+json;v=2.0" in accept:
                fmt, ctype = "json2", "application/hal+json;v=2.0"
            elif "application/xhtml+xml;v=2.0" in accept:
                fmt, ctype = "xhtml", "application/xhtml+xml;v=2.0"
            else:
                err = RwsError(406, E_BAD_ARG, "Not Acceptable: use Accept application/hal+json;v=2.0 "
                                               "or application/xhtml+xml;v=2.0")
                return 406, render_error(err, "json2", base), "application/hal+json;v=2.0"
            if raw and (headers.get("Content-Type") or "").replace(" ", "").lower() != "application/x-www-form-urlencoded;v=2.0":
                err = RwsError(415, E_BAD_ARG, "Unsupported Media Type: POST needs "
                                               "Content-Type application/x-www-form-urlencoded;v=2.0")
                return 415, render_error(err, fmt, base), ctype
        else:
            if "1" in query.get("json", []):
                fmt, ctype = "json1", "application/json"
            else:
                fmt, ctype = "xhtml", "application/xhtml+xml;charset=utf-8"
        form = parse_qs(raw.decode("utf-8", "replace"), keep_blank_values=True) if raw else {}

        out_headers = []
        with self._lock:
            session = self._session_from_cookie(headers.get("Cookie"))
            if session is None:
                auth = headers.get("Authorization")
                if v2:
                    verdict = "ok" if self._check_basic(auth) else "bad"
                else:
                    verdict = self._digest.check(auth, method) if auth else "bad"
                if verdict != "ok":
                    self.auth_challenges += 1
                    chal = (f'Basic realm="{self._digest.realm}"' if v2
                            else self._digest.challenge(stale=verdict == "stale"))
                    err = RwsError(401, E_AUTH, "Unauthorized")
                    return 401, render_error(err, fmt, base), ctype, [("WWW-Authenticate", chal)]
                if len(self._sessions) >= self.session_limit:
                    err = RwsError(503, E_SESSIONS, f"Too many sessions (limit {self.session_limit})")
                    return 503, render_error(err, fmt, base), ctype, [("Retry-After", "1")]
                self._abbcx += 1
                session = _Session(secrets.token_hex(12), self._abbcx)
                self._sessions[session.sid] = session
                out_headers += [("Set-Cookie", f"-http-session-={session.sid}; path=/; httponly"),
                                ("Set-Cookie", f"ABBCX={session.abbcx}; path=/")]
            try:
                route = _route_v2 if v2 else _route_v1
                status, items, extra = route(self, method, path, query, form, session, fmt)
            except RwsError as err:
                return err.status, render_error(err, fmt, base), ctype, out_headers
        if isinstance(items, bytes):  # a ready-made body (subscription)
            return status, items, extra.pop("ctype", "application/xhtml+xml"), out_headers + list(extra.items())
        out_headers += list(extra.items())
        if status == 204 or items is None:
            return 204, b"", None, out_headers
        if fmt == "json1":
            body = render_json_v1(items, base)
        elif fmt == "json2":
            body = render_json_v2(items, base, as_list=path == "/rw/rapid/tasks")
        else:
            body = render_xhtml(items, base)
        return status, body, ctype, out_headers

    # ------------------------------------------------------------------ operations (self._lock held)

    def op_robtarget(self, mu: str, query: dict, fmt: str) -> list[dict]:
        if mu != MECHUNIT:
            raise RwsError(404, E_NOT_FOUND, f"Mechanical unit {mu} not found")
        tool = _q(query, "tool", "tool0")
        wobj = _q(query, "wobj", "wobj0")
        coord = _q(query, "coordinate", "Wobj")
        if coord not in ("Base", "Word", "World", "Wobj", "Tool"):
            raise RwsError(400, E_BAD_ARG, f"Invalid coordinate {coord!r}: Base, Word, Wobj or Tool")
        try:
            T_flange_tcp = self._resolve("tooldata", tool)
        except (KeyError, ValueError):
            raise RwsError(400, E_BAD_ARG, f"Tool {tool!r} not found (no tooldata of that name)") from None
        try:
            T_base_wobj = self._resolve("wobjdata", wobj)
        except (KeyError, ValueError):
            raise RwsError(400, E_BAD_ARG, f"Work object {wobj!r} not found (no wobjdata of that name)") from None
        T_base_tcp = self.motion.reported_pose() @ T_flange_tcp
        if coord == "Wobj":
            T = inv_T(T_base_wobj) @ T_base_tcp
        elif coord == "Tool":
            T = np.eye(4)
        else:  # Base, World (this cell's world frame is the base frame)
            T = T_base_tcp
        return [_robtarget_item("ms-robtargets", mu, robtarget_value(T), fmt)]

    def op_jointtarget(self, mu: str) -> list[dict]:
        if mu != MECHUNIT:
            raise RwsError(404, E_NOT_FOUND, f"Mechanical unit {mu} not found")
        j = pseudo_joints_deg(self.motion.reported_pose())
        item = {"_type": "ms-jointtarget", "_title": mu}
        item.update({f"rax_{i + 1}": format_num(float(v)) for i, v in enumerate(j)})
        item.update({f"eax_{c}": "9E+09" for c in "abcdef"})
        return [item]

    def _find_symbol(self, spec: str) -> Symbol:
        parts = [p for p in spec.split("/") if p]
        if len(parts) not in (2, 3) or parts[0] != TASK:
            raise RwsError(404, E_NOT_FOUND, f"Symbol RAPID/{spec} not found (task {TASK})")
        sym = self.symbols.get(parts[-1])
        if sym is None or (len(parts) == 3 and parts[1] != sym.module):
            raise RwsError(404, E_NOT_FOUND, f"Symbol RAPID/{spec} not found")
        return sym

    def op_symbol_get(self, spec: str) -> list[dict]:
        sym = self._find_symbol(spec)
        return [{"_type": "rap-data", "_title": f"RAPID/{TASK}/{sym.module}/{sym.name}", "value": sym.literal}]

    def _check_write_access(self, session: _Session, what: str) -> None:
        if self.opmode != "AUTO":
            if session.rmmp != "GRANTED":
                raise RwsError(403, E_MASTERSHIP, f"{what}: operating mode {self.opmode} needs RMMP (users/rmmp)")
        elif self._mastership_holder not in (None, session.sid):
            raise RwsError(403, E_MASTERSHIP, f"{what}: mastership is held by another client")

    def op_symbol_set(self, spec: str, form: dict, session: _Session) -> None:
        sym = self._find_symbol(spec)
        value = _f(form, "value")
        if value is None:
            raise RwsError(400, E_BAD_ARG, "Missing parameter 'value'")
        self._check_write_access(session, f"write {sym.name}")
        if sym.readonly:
            raise RwsError(403, E_STATE, f"Symbol {sym.name} is read only")
        try:
            parsed = parse_literal(sym.rapid_type, value)
        except LiteralError as e:
            raise RwsError(400, E_BAD_ARG, f"Value error: {value[:60]!r} is not a {sym.rapid_type} ({e})") from None
        sym.value = parsed
        self.counters["symbol_write"] += 1
        self.symbol_writes[sym.name] += 1

    def op_tasks(self) -> list[dict]:
        excstate = "started" if self.exec_running else ("ready" if self._pp_at_main else "stopped")
        return [{"_type": "rap-task-li", "_title": TASK, "name": TASK, "type": "normal", "taskstate": "linked",
                 "excstate": excstate, "active": "On" if self.task_active else "Off", "motiontask": "TRUE"}]

    def op_task_action(self, task: str, action: str | None) -> None:
        if task != TASK:
            raise RwsError(404, E_NOT_FOUND, f"Task {task} not found")
        if action not in ("activate", "deactivate"):
            raise RwsError(400, E_BAD_ARG, f"Unknown action {action!r}")
        if self.exec_running:
            raise RwsError(403, E_STATE, "RAPID is running: stop it before (de)activating tasks")
        self.task_active = action == "activate"

    def op_execution(self) -> list[dict]:
        return [{"_type": "rap-execution", "_title": "execution",
                 "ctrlexecstate": "running" if self.exec_running else "stopped", "cycle": self.cycle}]

    def op_exec_start(self, form: dict, session: _Session) -> None:
        self.counters["exec_start"] += 1
        for name, allowed in _EXEC_START_FIELDS.items():
            v = _f(form, name)
            if v is None:
                raise RwsError(400, E_BAD_ARG, f"Missing parameter {name!r}")
            if v not in allowed:
                raise RwsError(400, E_BAD_ARG, f"Invalid {name} {v!r}: one of {sorted(allowed)}")
        if self.opmode != "AUTO" and session.rmmp != "GRANTED":
            raise RwsError(403, E_MASTERSHIP, f"start: operating mode {self.opmode} needs RMMP")
        if self.ctrlstate != "motoron":
            raise RwsError(403, E_STATE, f"start: controller state is {self.ctrlstate}, motors must be on")
        self._start_execution_locked(_f(form, "cycle"))

    def op_exec_stop(self, form: dict) -> None:
        self.counters["exec_stop"] += 1
        mode = _f(form, "stopmode")
        if mode is None:
            raise RwsError(400, E_BAD_ARG, "Missing parameter 'stopmode'")
        if mode not in ("cycle", "instr", "stop", "qstop"):
            raise RwsError(400, E_BAD_ARG, f"Invalid stopmode {mode!r}")
        if _f(form, "usetsp", "normal") not in ("normal", "alltsk"):
            raise RwsError(400, E_BAD_ARG, "Invalid usetsp: normal or alltsk")
        self._stop_execution_locked()

    def op_exec_resetpp(self) -> None:
        self.counters["exec_resetpp"] += 1
        if self.exec_running:
            raise RwsError(403, E_STATE, "resetpp: RAPID is running, stop it first")
        self._pp_at_main = True
        if self._move is not None:
            self.motion.stop()
            self._move = None

    def op_ctrlstate(self) -> list[dict]:
        return [{"_type": "pnl-ctrlstate", "_title": "ctrlstate", "ctrlstate": self.ctrlstate}]

    def op_set_ctrlstate(self, form: dict) -> None:
        self.counters["ctrlstate"] += 1
        want = _f(form, "ctrl-state")
        if want not in ("motoron", "motoroff"):
            raise RwsError(400, E_BAD_ARG, f"Invalid ctrl-state {want!r}: motoron or motoroff")
        if want == "motoroff":
            self._motors_off_locked()
            return
        if self.ctrlstate == "guardstop":
            raise RwsError(403, E_STATE, "motoron: guard stop active")
        if self.opmode != "AUTO":
            raise RwsError(403, E_STATE, f"motoron: not allowed remotely in {self.opmode} (enabling device)")
        self.ctrlstate = "motoron"

    def op_opmode(self) -> list[dict]:
        return [{"_type": "pnl-opmode", "_title": "opmode", "opmode": self.opmode}]

    def op_speedratio(self) -> list[dict]:
        return [{"_type": "pnl-speedratio", "_title": "speedratio", "speedratio": str(self.speedratio)}]

    def op_set_speedratio(self, form: dict) -> None:
        self.counters["speedratio"] += 1
        v = _f(form, "speed-ratio")
        try:
            r = int(float(v))
        except (TypeError, ValueError):
            raise RwsError(400, E_BAD_ARG, f"Invalid speed-ratio {v!r}") from None
        if not 0 <= r <= 100:
            raise RwsError(400, E_BAD_ARG, f"speed-ratio {r} outside 0..100")
        self.speedratio = r

    def op_mastership(self) -> list[dict]:
        held = "remote" if self._mastership_holder else "nomaster"
        return [{"_type": "msh-resource-li", "_title": d, "mastership": held} for d in ("cfg", "motion", "rapid")]

    def op_mastership_action(self, action: str | None, session: _Session) -> None:
        self.counters["mastership"] += 1
        if action == "request":
            if self.opmode != "AUTO" and session.rmmp != "GRANTED":
                raise RwsError(403, E_MASTERSHIP, f"mastership: operating mode {self.opmode} needs RMMP")
            if self._mastership_holder not in (None, session.sid):
                raise RwsError(403, E_MASTERSHIP, "mastership is held by another client")
            self._mastership_holder = session.sid
        elif action == "release":
            if self._mastership_holder == session.sid:
                self._mastership_holder = None
        else:
            raise RwsError(400, E_BAD_ARG, f"Unknown mastership action {action!r}")

    def op_rmmp_request(self, form: dict, session: _Session) -> None:
        self.counters["rmmp"] += 1
        priv = _f(form, "privilege")
        if priv not in ("modify", "exec"):
            raise RwsError(400, E_BAD_ARG, f"Invalid privilege {priv!r}: modify or exec")
        session.rmmp = "GRANTED" if self.rmmp_auto_grant else "PENDING"

    def op_rmmp_poll(self, session: _Session) -> list[dict]:
        return [{"_type": "user-rmmp-poll", "_title": "poll", "status": session.rmmp}]

    def _signal(self, spec: str) -> Signal:
        sig = self.signals.get(spec.strip("/"))
        if sig is None:
            raise RwsError(404, E_NOT_FOUND, f"Signal {spec} not found")
        return sig

    def op_signal(self, spec: str) -> list[dict]:
        sig = self._signal(spec)
        _net, dev, name = sig.path.split("/")
        lv = format_num(sig.value)
        return [{"_type": "ios-signal", "_title": sig.path, "name": name, "type": sig.kind, "category": "",
                 "lvalue": lv, "lstate": "not simulated", "unitnm": dev}]

    def op_set_signal(self, spec: str, form: dict) -> None:
        self.counters["io_write"] += 1
        sig = self._signal(spec)
        if sig.kind in ("DI", "AI"):
            raise RwsError(403, E_IO_ACCESS, f"Signal {sig.path} is an input: write access denied")
        v = _f(form, "lvalue")
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise RwsError(400, E_BAD_ARG, f"Invalid lvalue {v!r}") from None
        if sig.kind == "DO" and x not in (0.0, 1.0):
            raise RwsError(400, E_BAD_ARG, f"Invalid lvalue {v!r} for a digital signal: 0 or 1")
        sig.value = x

    def subscription_body(self, form: dict) -> tuple[bytes, str]:
        n = _f(form, "resources")
        if not form.get("resources") and n is None:
            raise RwsError(400, E_BAD_ARG, "Missing parameter 'resources'")
        self._subscriptions += 1
        link = f"ws://{self.host}:{self._rws_port}/poll/{self._subscriptions}"
        body = ('<?xml version="1.0" encoding="utf-8"?>\n<html xmlns="http://www.w3.org/1999/xhtml"><head>'
                f'<base href="{self.base_url}/"/></head><body><div class="state">'
                f'<a href="{link}" rel="self"></a><ul><li class="poll" title="poll">'
                f'<a href="{link}" rel="self"></a></li></ul></div></body></html>').encode()
        return body, link

    def op_logout(self, session: _Session) -> None:
        self._sessions.pop(session.sid, None)
        if self._mastership_holder == session.sid:
            self._mastership_holder = None


def _q(query: dict, k: str, default=None):
    v = query.get(k)
    return v[0] if v else default


_f = _q  # form fields are parsed the same way


def _robtarget_item(rtype: str, title: str, value: list, fmt: str) -> dict:
    (x, y, z), q, cf, ex = value
    item = {"_type": rtype, "_title": title}
    item.update({"x": format_num(x), "y": format_num(y), "z": format_num(z)})
    item.update({f"q{i + 1}": format_num(v) for i, v in enumerate(q)})
    item.update({k: format_num(v) for k, v in zip(("cf1", "cf4", "cf6", "cfx"), cf)})
    # abb_robot_client reads eaxa..eaxf from the JSON; ABB's XHTML sample spells eax_a.
    sep = "_" if fmt == "xhtml" else ""
    item.update({f"eax{sep}{c}": format_num(v) for c, v in zip("abcdef", ex)})
    return item


# ---------------------------------------------------------------------- routing

_RE_ROBT = re.compile(r"^/rw/motionsystem/mechunits/([^/]+)/robtarget$")
_RE_JOINT = re.compile(r"^/rw/motionsystem/mechunits/([^/]+)/jointtarget$")
_RE_SIG = re.compile(r"^/rw/iosystem/signals/(.+?)$")


def _common_get(fake: FakeIRC5, path: str, query: dict, fmt: str):
    m = _RE_ROBT.match(path)
    if m:
        return fake.op_robtarget(m.group(1), query, fmt)
    m = _RE_JOINT.match(path)
    if m:
        return fake.op_jointtarget(m.group(1))
    if path == "/rw/rapid/execution":
        return fake.op_execution()
    if path == "/rw/rapid/tasks":
        return fake.op_tasks()
    if path == "/rw/panel/opmode":
        return fake.op_opmode()
    if path == "/rw/panel/speedratio":
        return fake.op_speedratio()
    if path == "/rw/mastership":
        return fake.op_mastership()
    if path == "/":
        return [{"_type": "rws-root", "_title": "root", "rws-version": str(fake.rws_version)}]
    return None


def _route_v1(fake: FakeIRC5, method: str, path: str, query: dict, form: dict, session: _Session, fmt: str):
    action = _q(query, "action")
    if method == "GET":
        if path == "/logout":
            fake.op_logout(session)
            return 204, None, {}
        if path == "/rw/panel/ctrlstate":
            return 200, fake.op_ctrlstate(), {}
        if path.startswith("/rw/rapid/symbol/data/RAPID/"):
            return 200, fake.op_symbol_get(path[len("/rw/rapid/symbol/data/RAPID/"):]), {}
        m = re.match(r"^/rw/rapid/tasks/([^/]+)/motion$", path)
        if m and _q(query, "resource") == "robtarget":
            if m.group(1) != TASK:
                raise RwsError(404, E_NOT_FOUND, f"Task {m.group(1)} not found")
            item = fake.op_robtarget(MECHUNIT, query, fmt)[0]
            item["_type"] = "rapid-robtarget"
            return 200, [item], {}
        if path == "/users/rmmp/poll":
            return 200, fake.op_rmmp_poll(session), {}
        m = _RE_SIG.match(path)
        if m:
            return 200, fake.op_signal(m.group(1)), {}
        items = _common_get(fake, path, query, fmt)
        if items is not None:
            return 200, items, {}
    elif method == "POST":
        if path.startswith("/rw/rapid/symbol/data/RAPID/") and action == "set":
            fake.op_symbol_set(path[len("/rw/rapid/symbol/data/RAPID/"):], form, session)
            return 204, None, {}
        if path == "/rw/rapid/execution":
            if action == "start":
                fake.op_exec_start(form, session)
            elif action == "stop":
                fake.op_exec_stop(form)
            elif action == "resetpp":
                fake.op_exec_resetpp()
            else:
                raise RwsError(400, E_BAD_ARG, f"Unknown execution action {action!r}")
            return 204, None, {}
        m = re.match(r"^/rw/rapid/tasks/([^/]+)$", path)
        if m:
            fake.op_task_action(m.group(1), action)
            return 204, None, {}
        if path == "/rw/panel/ctrlstate" and action == "setctrlstate":
            fake.op_set_ctrlstate(form)
            return 204, None, {}
        if path == "/rw/panel/speedratio" and action == "setspeedratio":
            fake.op_set_speedratio(form)
            return 204, None, {}
        if re.match(r"^/rw/mastership(/(cfg|motion|rapid))?$", path):
            fake.op_mastership_action(action, session)
            return 204, None, {}
        if path == "/users/rmmp":
            fake.op_rmmp_request(form, session)
            return 202, None, {}
        m = _RE_SIG.match(path)
        if m and action == "set":
            fake.op_set_signal(m.group(1), form)
            return 204, None, {}
        if path == "/subscription":
            body, link = fake.subscription_body(form)
            return 201, body, {"Location": link, "ctype": "application/xhtml+xml"}
    raise RwsError(404, E_NOT_FOUND, f"Resource {method} {path} not found")


def _route_v2(fake: FakeIRC5, method: str, path: str, query: dict, form: dict, session: _Session, fmt: str):
    """RWS 2.0: actions are path segments (robots.md A.2)."""
    if method == "GET":
        if path == "/logout":
            fake.op_logout(session)
            return 204, None, {}
        if path == "/rw/panel/ctrl-state":
            return 200, fake.op_ctrlstate(), {}
        m = re.match(r"^/rw/rapid/symbol/RAPID/(.+)/data$", path)
        if m:
            return 200, fake.op_symbol_get(m.group(1)), {}
        if path == "/users/rmmp":
            return 200, fake.op_rmmp_poll(session), {}
        m = _RE_SIG.match(path)
        if m:
            return 200, fake.op_signal(m.group(1)), {}
        items = _common_get(fake, path, query, fmt)
        if items is not None:
            return 200, items, {}
    elif method == "POST":
        m = re.match(r"^/rw/rapid/symbol/RAPID/(.+)/data$", path)
        if m:
            fake.op_symbol_set(m.group(1), form, session)
            return 204, None, {}
        m = re.match(r"^/rw/rapid/execution/(start|stop|resetpp)$", path)
        if m:
            {"start": lambda: fake.op_exec_start(form, session), "stop": lambda: fake.op_exec_stop(form),
             "resetpp": fake.op_exec_resetpp}[m.group(1)]()
            return 204, None, {}
        if path == "/rw/panel/ctrl-state":
            fake.op_set_ctrlstate(form)
            return 204, None, {}
        m = re.match(r"^/rw/mastership/(edit|motion)/(request|release)$", path)
        if m:
            fake.op_mastership_action(m.group(2), session)
            return 204, None, {}
        if path == "/users/rmmp":
            fake.op_rmmp_request(form, session)
            return 202, None, {}
        m = re.match(r"^/rw/iosystem/signals/(.+)/set-value$", path)
        if m:
            fake.op_set_signal(m.group(1), form)
            return 204, None, {}
    raise RwsError(404, E_NOT_FOUND, f"Resource {method} {path} not found")


def _spawn(fn, name: str) -> threading.Thread:
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t


# ---------------------------------------------------------------------- process entry point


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
