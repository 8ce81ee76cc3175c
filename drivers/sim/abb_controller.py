"""The fake ABB controller itself: RAPID data, signals, the emulated CellCal program, the arm,
the faults and the EGM stream. RWS reaches it through drivers/sim/abb_http.py (listener,
authentication, sessions) and drivers/sim/abb_routes.py (which request calls which ``op_*``);
``python -m drivers.sim.abb`` (drivers/sim/abb.py) runs it as a process.

Mastership as on RobotWare 6 (docs/protocols/robots.md A.1): symbol writes take mastership
implicitly in AUTO (refused with 403 while another session holds it through
``rw/mastership?action=request``); in MANR every write, RAPID start and mastership request needs
RMMP (``users/rmmp``, granted at once unless ``rmmp_auto_grant`` is off). Error replies: 400 (bad
argument or literal), 403 (mastership, operating mode, controller state), 404 (unknown
resource, symbol, signal).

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

EGM (docs/protocols/robots.md B.2, B.3; drivers/sim/abb_egm.py): ``abb.egm.EgmRobot``
datagrams at ``egm_rate`` Hz to ``egm_target`` whenever the controller is up (as if
EGMStreamStart ran; the fake streams regardless of the RAPID state): seqno +1 per message, tm =
controller ms (u32), feedBack / planned joints (deg), flange pose in base (mm, u0..u3 =
w,x,y,z) and time (Unix s/us), motor, MCI and RAPID states, moveIndex (moves started),
utilizationRate (% of the speed limit). EgmSensor replies on the same socket are counted, not
acted on.

Faults over the JSON-lines control port (or the methods of the same names): ``status``,
``drop`` (RWS connections reset; EGM silent for ``egm_silence_s``, default 0.3), ``stall``
(seconds: requests held unanswered, EGM silent; 0 ends a stall), ``refuse_moves`` (on),
``protective_stop``, ``clear_protective_stop``, ``down`` (seconds: listener closed, sessions
lost, EGM silent; the RAPID program keeps its state; 0 ends a down), ``noise`` (pose_mm,
pose_deg), ``opmode`` (AUTO | MANR), ``motors`` (on | off). The status reply counts what reached
the controller: ``commands_received`` per kind (``move`` = commands the RAPID loop picked up,
``move_refused``, ``symbol_write``, ``exec_start``, ``exec_stop``, ``exec_resetpp``,
``ctrlstate``, ``mastership``, ``rmmp``, ``io_write``, ``speedratio``), ``symbol_writes`` per
symbol, ``moves_started`` (arm motions), ``auth_challenges``, ``sessions``, ``connections``,
``egm_sent`` / ``egm_received``.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import socket
import ssl
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from cellcal.geometry import T_to_abb, inv_T
from drivers.abb.rapid import (
    EXTAX_UNDEFINED,
    RAPID_TYPES,
    STRING_MAX,
    LiteralError,
    format_literal,
    format_num,
    parse_literal,
    pose_T,
    tooldata_T,
    wobjdata_T,
)
from drivers.sim.abb_egm import EgmSender, build_egm_robot
from drivers.sim.abb_http import RwsHttp, Session
from drivers.sim.abb_routes import ROUTES
from drivers.sim.abb_rws import (
    E_BAD_ARG,
    E_IO_ACCESS,
    E_MASTERSHIP,
    E_NOT_FOUND,
    E_STATE,
    RwsError,
    field,
    robtarget_item,
)
from drivers.sim.control import serve_control_port
from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion, pseudo_joints_deg

__all__ = ["CC_MSG", "CELLCAL_SYMBOLS", "ERRNO_STANDIN", "FakeIRC5", "robtarget_value"]

TASK = "T_ROB1"
MECHUNIT = "ROB_1"
MODULE = "CellCal"
MANUAL_SPEED_CAP_MM_S = 250.0  # manual reduced speed

# tool0 and wobj0: the flange and the base frame.
_TOOL0 = "[TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]]"
_WOBJ0 = '[FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]'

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
    ("cc_tooldata", "tooldata", _TOOL0),
    ("cc_wobjdata", "wobjdata", _WOBJ0),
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
    return [list(map(float, trans)), list(map(float, q)), conf, [EXTAX_UNDEFINED] * 6]


def _spawn(fn, name: str) -> threading.Thread:
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t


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
    segment log (drivers/sim/motion.py MotionLog). ``clock``: the arm's clock (s, SimMotion's;
    tests pass one they advance by hand, so a move is exactly as far along as they say).
    """

    def __init__(self, host: str = "127.0.0.1", rws_port: int = 8080, *, rws_version: int = 1,
                 egm_host: str = "127.0.0.1", egm_port: int | None = 6510, egm_rate_hz: float = 250.0,
                 control_port: int | None = None, scanner_control: tuple[str, int] | None = None,
                 username: str = "Default User", password: str = "robotics", session_limit: int = 70,
                 certfile: str | None = None, keyfile: str | None = None, T_home=None,
                 settings: MotionSettings | None = None, rapid_running: bool = False,
                 tools: dict[str, str] | None = None, wobjs: dict[str, str] | None = None,
                 symbols: dict[str, tuple[str, str]] | None = None, rmmp_auto_grant: bool = True,
                 seed: int = 0, motion_log: str | None = None, clock=time.monotonic):
        if rws_version not in (1, 2):
            raise ValueError(f"fake ABB: rws_version {rws_version} must be 1 or 2")
        if not (math.isfinite(egm_rate_hz) and 0 < egm_rate_hz <= 1000):
            raise ValueError(f"fake ABB: egm_rate_hz {egm_rate_hz} must be in (0, 1000]")
        self.host = host
        self.rws_version = rws_version
        self._control_port = control_port
        self.egm_target = None if egm_port is None else (egm_host, int(egm_port))
        self.egm_rate_hz = float(egm_rate_hz)
        self.rmmp_auto_grant = rmmp_auto_grant
        tls = None
        if certfile or keyfile:
            if rws_version != 2:
                raise ValueError("fake ABB: --cert/--key are for RWS 2.0 (HTTPS); RWS 1.0 is plain HTTP")
            tls = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            tls.load_cert_chain(certfile, keyfile)
        if T_home is None:
            from cellcal.sim import paper_cell, sample_tool_poses

            T_home = sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]
        self._scanner = None if scanner_control is None else ScannerLink(*scanner_control)
        self.motion = SimMotion(np.asarray(T_home, dtype=float), settings or MotionSettings(), clock=clock,
                                seed=seed, link=self._scanner, motion_log=motion_log)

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
        self._subscriptions = 0

        # counters
        self.counters: collections.Counter = collections.Counter()
        self.symbol_writes: collections.Counter = collections.Counter()

        # servers and faults
        self._stop = threading.Event()
        self._stall_until = 0.0
        self._down_until = 0.0
        self._egm_silent_until = 0.0
        # The lambda looks the hold up at each request (tests spy on _wait_while_stalled).
        self.http = RwsHttp(host, rws_port, version=rws_version, username=username, password=password,
                            session_limit=session_limit, tls=tls, lock=self._lock,
                            route=functools.partial(ROUTES[rws_version], self),
                            hold=lambda: self._wait_while_stalled())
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
        self.http.listen()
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

    def stop(self) -> None:
        """Close every connection and socket; joins the server threads."""
        self._stop.set()
        if self._relisten is not None:
            self._relisten.cancel()
        self.http.close()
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
        return self.host, self.http.port

    @property
    def base_url(self) -> str:
        return self.http.base_url

    @property
    def control_address(self) -> tuple[str, int] | None:
        return None if self._control is None else (self.host, self._control.getsockname()[1])

    @property
    def egm_address(self) -> tuple[str, int] | None:
        """The controller's own EGM socket (where EgmSensor replies go)."""
        return None if self._egm is None else self._egm.address

    # ------------------------------------------------------------------ faults

    def drop(self, egm_silence_s: float = 0.3) -> None:
        """Reset every RWS connection now (requests in flight fail; sessions survive) and send
        no EGM for ``egm_silence_s`` (UDP has no connection to reset: a short gap stands in)."""
        self._egm_silent_until = time.monotonic() + float(egm_silence_s)
        self.http.reset_connections()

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
        ``seconds``, then listen again on the same port (``down(0)`` during a down: back now)."""
        self._down_until = time.monotonic() + float(seconds)
        self.http.close()
        with self._lock:
            self.http.sessions.clear()
            self._mastership_holder = None
        if self._relisten is not None:
            self._relisten.cancel()
        self._relisten = threading.Timer(float(seconds), self._come_back)
        self._relisten.daemon = True
        self._relisten.start()

    def _come_back(self) -> None:
        if not self._stop.is_set():
            self.http.listen()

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
                for s in self.http.sessions.values():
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
                "connections": self.http.connections,
                "open_connections": self.http.open_connections,
                "sessions": len(self.http.sessions),
                "auth_challenges": self.http.auth_challenges,
                "requests": self.http.requests,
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
            robhold, T_flange_tcp = tooldata_T(sym.value)
            if not robhold:
                raise ValueError(f"tool {name} is a stationary tool (robhold FALSE), not supported")
            return T_flange_tcp
        return wobjdata_T(sym.value)[1]

    def _fail_command_locked(self, seq: float, code: int, msg: str) -> None:
        self._set("cc_status", float(code))
        self._set("cc_msg", msg[:STRING_MAX])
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
            T_wobj_tcp = pose_T(self._sym("cc_target").value, "cc_target")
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
                        t_send = time.monotonic()  # read before the checks: see _send_egm
                        if not (self.stalled or self.is_down or t_send < self._egm_silent_until):
                            self._send_egm(t_send)
            except Exception as e:  # noqa: BLE001 - the controller loop must outlive any one step's bug
                print(f"fake ABB: controller loop: {type(e).__name__}: {e}", file=sys.stderr)
            wait = min(period, max(0.0, next_egm - time.monotonic())) if self._egm else period
            self._stop.wait(max(wait, 0.0005))

    def _send_egm(self, t_mono: float) -> None:
        """One EgmRobot, its header.tm taken at ``t_mono`` (monotonic s): the instant the loop
        found the controller streaming, so no datagram sent after a stall began carries a later tm.
        Its poses and speed are the arm's at the tick tm names (EgmSender.sample), the time the
        driver stamps them with (drivers/abb/egm.py), however late the loop or the lock runs."""
        egm = self._egm
        tm, t_sample = egm.sample(t_mono)
        with self._lock:
            T_fb = self.motion.reported_pose(t_sample)
            T_pl = self.motion.pose(t_sample)
            v, _ = self.motion.tcp_speed(t_sample)
            motors_on = self.ctrlstate == "motoron"
            running = self.exec_running
            moves = self.motion.moves_started
        msg = build_egm_robot(egm.next_seqno(), tm, T_fb, pseudo_joints_deg(T_fb), T_pl,
                              pseudo_joints_deg(T_pl), unix_s=time.time(), motors_on=motors_on,
                              rapid_running=running, move_index=moves,
                              utilization=min(100.0, 100.0 * float(np.linalg.norm(v)) / self.motion.settings.max_speed_mm_s))
        egm.send(msg)

    def _wait_while_stalled(self) -> bool:
        """Hold a request while the controller stalls; False once the fake stops."""
        while self.stalled and not self._stop.is_set():
            self._stop.wait(0.02)
        return not self._stop.is_set()

    # ------------------------------------------------------------------ operations (self._lock held)

    def op_robtarget(self, mu: str, query: dict, fmt: str) -> list[dict]:
        if mu != MECHUNIT:
            raise RwsError(404, E_NOT_FOUND, f"Mechanical unit {mu} not found")
        tool = field(query, "tool", "tool0")
        wobj = field(query, "wobj", "wobj0")
        coord = field(query, "coordinate", "Wobj")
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
        return [robtarget_item("ms-robtargets", mu, robtarget_value(T), fmt)]

    def op_task_robtarget(self, task: str, query: dict, fmt: str) -> list[dict]:
        """``rw/rapid/tasks/{task}/motion?resource=robtarget``: the robtarget of the task's unit."""
        if task != TASK:
            raise RwsError(404, E_NOT_FOUND, f"Task {task} not found")
        item = self.op_robtarget(MECHUNIT, query, fmt)[0]
        item["_type"] = "rapid-robtarget"
        return [item]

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

    def _check_write_access(self, session: Session, what: str) -> None:
        if self.opmode != "AUTO":
            if session.rmmp != "GRANTED":
                raise RwsError(403, E_MASTERSHIP, f"{what}: operating mode {self.opmode} needs RMMP (users/rmmp)")
        elif self._mastership_holder not in (None, session.sid):
            raise RwsError(403, E_MASTERSHIP, f"{what}: mastership is held by another client")

    def op_symbol_set(self, spec: str, form: dict, session: Session) -> None:
        sym = self._find_symbol(spec)
        value = field(form, "value")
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

    def op_exec_start(self, form: dict, session: Session) -> None:
        self.counters["exec_start"] += 1
        for name, allowed in _EXEC_START_FIELDS.items():
            v = field(form, name)
            if v is None:
                raise RwsError(400, E_BAD_ARG, f"Missing parameter {name!r}")
            if v not in allowed:
                raise RwsError(400, E_BAD_ARG, f"Invalid {name} {v!r}: one of {sorted(allowed)}")
        if self.opmode != "AUTO" and session.rmmp != "GRANTED":
            raise RwsError(403, E_MASTERSHIP, f"start: operating mode {self.opmode} needs RMMP")
        if self.ctrlstate != "motoron":
            raise RwsError(403, E_STATE, f"start: controller state is {self.ctrlstate}, motors must be on")
        self._start_execution_locked(field(form, "cycle"))

    def op_exec_stop(self, form: dict) -> None:
        self.counters["exec_stop"] += 1
        mode = field(form, "stopmode")
        if mode is None:
            raise RwsError(400, E_BAD_ARG, "Missing parameter 'stopmode'")
        if mode not in ("cycle", "instr", "stop", "qstop"):
            raise RwsError(400, E_BAD_ARG, f"Invalid stopmode {mode!r}")
        if field(form, "usetsp", "normal") not in ("normal", "alltsk"):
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
        want = field(form, "ctrl-state")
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
        v = field(form, "speed-ratio")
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

    def op_mastership_action(self, action: str | None, session: Session) -> None:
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

    def op_rmmp_request(self, form: dict, session: Session) -> None:
        self.counters["rmmp"] += 1
        priv = field(form, "privilege")
        if priv not in ("modify", "exec"):
            raise RwsError(400, E_BAD_ARG, f"Invalid privilege {priv!r}: modify or exec")
        session.rmmp = "GRANTED" if self.rmmp_auto_grant else "PENDING"

    def op_rmmp_poll(self, session: Session) -> list[dict]:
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
        v = field(form, "lvalue")
        try:
            x = float(v)
        except (TypeError, ValueError):
            raise RwsError(400, E_BAD_ARG, f"Invalid lvalue {v!r}") from None
        if sig.kind == "DO" and x not in (0.0, 1.0):
            raise RwsError(400, E_BAD_ARG, f"Invalid lvalue {v!r} for a digital signal: 0 or 1")
        sig.value = x

    def subscription_body(self, form: dict) -> tuple[bytes, str]:
        n = field(form, "resources")
        if not form.get("resources") and n is None:
            raise RwsError(400, E_BAD_ARG, "Missing parameter 'resources'")
        self._subscriptions += 1
        link = f"ws://{self.host}:{self.http.port}/poll/{self._subscriptions}"
        body = ('<?xml version="1.0" encoding="utf-8"?>\n<html xmlns="http://www.w3.org/1999/xhtml"><head>'
                f'<base href="{self.base_url}/"/></head><body><div class="state">'
                f'<a href="{link}" rel="self"></a><ul><li class="poll" title="poll">'
                f'<a href="{link}" rel="self"></a></li></ul></div></body></html>').encode()
        return body, link

    def op_logout(self, session: Session) -> None:
        self.http.sessions.pop(session.sid, None)
        if self._mastership_holder == session.sid:
            self._mastership_holder = None

