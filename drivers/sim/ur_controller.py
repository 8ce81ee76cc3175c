"""The fake UR e-Series controller's state machine (drivers/sim/ur.py is its process and CLI).

:class:`FakeUR` holds what a controller holds: the arm (drivers/sim/motion.py SimMotion, flange
pose in mm), robot mode, safety mode, the control program of ur_rtde's rtde_control.script and
its registers, the input-register claims of RTDE connections, and the faults tests inject over
the JSON-lines control port (drivers/sim/control.py). It serves three ports on one host address
through the sessions of drivers/sim/ur_sessions.py: RTDE (30004), dashboard (29999), script
(30003).

* RTDE outputs (:meth:`FakeUR.snapshot`): ``actual_TCP_pose`` is the flange pose composed with
  the controller's TCP offset, in m and a rotation vector; ``timestamp`` is s since the fake
  started, on its clock. Joint readings come from UR10e forward kinematics
  (drivers/sim/ur10e.py) solved numerically from the previous joint values, falling back to
  drivers.sim.motion.pseudo_joints_deg where the pose is beyond the UR10e's reach (the default
  home pose of the simulated cell is: the cell is laid out for a larger arm). moveJ moves in a
  straight line to the forward kinematics of its target (a simplification: a real moveJ
  interpolates joints).
* The script (docs/protocols/robots.md D.3): a complete uploaded ``def rtde_control():``
  program plays: runtime_state PLAYING and the register handshake of rtde_control.script
  (``output_int_register_0`` 1 = ready for a command, 2 = done with it; the command in
  ``input_int_register_0``): moveJ 1, moveJ_IK 2, moveL 3, moveL_FK 4, setTcp 29, stopL 33,
  stopJ 34, getTCPOffset 40 (pose in ``output_double_register_0..5``), stopScript 255; other
  commands are acknowledged without effect.
* Dashboard (:meth:`FakeUR.dashboard`): ``PolyscopeVersion``, ``get serial number``, ``is in
  remote control``, ``stop`` -> ``Stopped``, ``power on/off``, ``brake release``, ``unlock
  protective stop``, ``robotmode``, ``safetystatus``, ``programState``, ``close safety popup``;
  anything else gets ``could not understand: '...'``.
* Faults (:meth:`FakeUR.control`): ``status``, ``drop``, ``stall``, ``refuse_moves`` (the next
  move commands stop the script as an unreachable target does: runtime_state STOPPED),
  ``protective_stop`` / ``clear_protective_stop``, ``down``, ``noise``, plus ``set_tcp``
  (``T_flange_tcp`` 4x4 mm) for tests.

A stopped program (stopScript, dashboard ``stop``, power off, a refused move, protective stop,
``down``) also stops the arm with its deceleration ramp.
"""

from __future__ import annotations

import dataclasses
import json
import math
import socket
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from cellcal.geometry import T_from_ur_pose, T_to_ur_pose, inv_T
from drivers.sim.control import serve_control_port
from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion, pseudo_joints_deg
from drivers.sim.ur10e import Q_READY, ur10e_fk, ur10e_ik
from drivers.sim.ur_sessions import DashboardSession, RtdeSession, ScriptSession, listen, spawn
from drivers.ur.rtde import (
    DASHBOARD_PORT,
    ROBOT_MODE_IDLE,
    ROBOT_MODE_NAMES,
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_RUNNING,
    RTDE_PORT,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    SAFETY_BIT_NORMAL,
    SAFETY_BIT_PROTECTIVE,
    SAFETY_MODE_NAMES,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
    SCRIPT_PORT,
    STATUS_BIT_POWER_ON,
    STATUS_BIT_PROGRAM_RUNNING,
    TYPE_WIDTHS,
    input_type,
    register,
)

__all__ = ["FakeUR", "parse_version"]

# rtde_control.script command numbers (ur_rtde 1.6.5 scripts/rtde_control.script, process_cmd).
CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK = 1, 2, 3, 4
CMD_SET_TCP, CMD_STOPL, CMD_STOPJ, CMD_GET_TCP_OFFSET, CMD_STOP_SCRIPT = 29, 33, 34, 40, 255
_CMD_KIND = {CMD_MOVEJ: "movej", CMD_MOVEJ_IK: "movej_ik", CMD_MOVEL: "movel", CMD_MOVEL_FK: "movel_fk",
             CMD_SET_TCP: "set_tcp", CMD_STOPL: "stopl", CMD_STOPJ: "stopj", CMD_GET_TCP_OFFSET: "get_tcp_offset",
             CMD_STOP_SCRIPT: "stop_script"}
_MOTION_KINDS = ("movej", "movej_ik", "movel", "movel_fk")
_SESSIONS = {"rtde": RtdeSession, "dashboard": DashboardSession, "script": ScriptSession}


def parse_version(text: str) -> tuple[int, int, int, int]:
    """(major, minor, bugfix, build) of "MAJOR.MINOR.BUGFIX[.BUILD]"; a missing build is 108249
    on 5.x (a released build number), 0 otherwise."""
    parts = [int(p) for p in str(text).split(".")]
    if not 1 <= len(parts) <= 4:
        raise ValueError(f"controller version {text!r} must be MAJOR.MINOR.BUGFIX[.BUILD]")
    parts += [0] * (3 - len(parts)) if len(parts) < 3 else []
    if len(parts) == 3:
        parts.append(108249 if parts[0] == 5 else 0)
    return tuple(parts)  # type: ignore[return-value]


class FakeUR:
    """The fake controller. ``host``: the loopback address for all three servers; the ports
    default to the controller's fixed ones (tests may pass 0 = any free port for in-process use
    with pure-Python clients). ``control_port``: JSON fault control (0 any free, None none).
    ``version``: "MAJOR.MINOR.BUGFIX[.BUILD]". ``T_home``: (4, 4) initial flange pose, base frame,
    mm (default: the simulated cell's home, as the scanner fake). ``T_flange_tcp``: (4, 4) mm,
    the controller's TCP offset. ``scanner_control``: (host, port) of the scanner fake's control
    port to tell the arm's trajectory (drivers/sim/motion.py ScannerLink). ``motion_log``: path
    of the segment log (drivers/sim/motion.py MotionLog). ``clock``: the controller's clock, s,
    monotonic (default time.monotonic): RTDE stamps, stalls, the ``down`` window and the arm's
    motion all read it, so a test can step a manual clock; the scanner link and the motion log
    speak CLOCK_MONOTONIC, so they want the default."""

    def __init__(self, host: str = "127.0.0.1", *, rtde_port: int = RTDE_PORT, dashboard_port: int = DASHBOARD_PORT,
                 script_port: int = SCRIPT_PORT, control_port: int | None = 0, version: str = "5.11.0",
                 T_home=None, T_flange_tcp=None, settings: MotionSettings | None = None,
                 scanner_control: tuple[str, int] | None = None, serial: str = "20195500123", seed: int = 0,
                 motion_log: str | None = None, clock: Callable[[], float] = time.monotonic):
        self.host = host
        self.clock = clock
        self._ports = {"rtde": int(rtde_port), "dashboard": int(dashboard_port), "script": int(script_port)}
        self._control_port = control_port
        self.version = parse_version(version)
        self.serial = serial
        if T_home is None:
            from cellcal.sim import paper_cell, sample_tool_poses

            T_home = sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]
        settings = MotionSettings() if settings is None else settings
        self._link = None if scanner_control is None else ScannerLink(*scanner_control)
        self.motion = SimMotion(T_home, settings, clock=clock, seed=seed, link=self._link, motion_log=motion_log)
        self._base_settings = settings
        self.T_flange_tcp = np.eye(4) if T_flange_tcp is None else np.array(T_flange_tcp, dtype=float)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.t0 = clock()
        # controller state
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.program_running = False
        self.in_regs: dict[str, object] = {}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self._executing = False
        self._pending: str | None = None  # "move" or "stop": a synchronous command in progress
        self._claims: dict[str, object] = {}  # input name -> the session holding it
        self._q = np.array(Q_READY)
        self._q_pose: np.ndarray | None = None
        self._q_out = np.array(Q_READY)
        self._q_goal: np.ndarray | None = None
        self._q_t = -math.inf
        self._tcp_pose_of: tuple[bytes, list[float]] = (b"", [])
        self._q_last = np.array(Q_READY)
        # counters and faults
        self.commands_received = {k: 0 for k in (*_CMD_KIND.values(), "other")}
        self.connections = {"rtde": 0, "dashboard": 0, "script": 0}
        self.scripts_received = 0
        self.refuse_moves = False
        self._stall_until = 0.0
        self._down = False
        self._sessions: set = set()
        self._listeners: dict[str, socket.socket] = {}
        self._control: socket.socket | None = None
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> FakeUR:
        self._open_listeners()
        if self._control_port is not None:
            self._control = listen(self.host, int(self._control_port))
            self._threads.append(spawn(self._control_loop, "fake-ur-control"))
        self._threads.append(spawn(self._tick_loop, "fake-ur-tick"))
        with self._lock:
            self._update_joints()
        return self

    def _open_listeners(self) -> None:
        for kind, port in self._ports.items():
            sock = listen(self.host, port)
            self._listeners[kind] = sock
            # A restarted listener keeps the port it had, also when the first one was "any free".
            self._ports[kind] = sock.getsockname()[1]
            spawn(lambda k=kind, s=sock: self._accept_loop(k, s), f"fake-ur-{kind}")

    def _close_listeners(self) -> None:
        for sock in self._listeners.values():
            # close() alone leaves the socket listening while the accept thread still waits in
            # poll() on it (the kernel holds the file until that call returns), so a client
            # could still connect during a "down"; shutdown() stops listening at once.
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            try:
                sock.close()
            except OSError:
                pass
        self._listeners = {}

    def addresses(self) -> dict[str, tuple[str, int]]:
        """{"rtde", "dashboard", "script", "control"} -> (host, port)."""
        out = {k: (self.host, p) for k, p in self._ports.items()}
        if self._control is not None:
            out["control"] = (self.host, self._control.getsockname()[1])
        return out

    def stop(self) -> None:
        self._stop.set()
        self.drop()
        self._close_listeners()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._control is not None:
            self._control.close()
        if self._link is not None:
            self._link.close()
        self.motion.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ faults

    @property
    def stalled(self) -> bool:
        return self.clock() < self._stall_until

    @property
    def running(self) -> bool:
        """False once :meth:`stop` was called: sessions and their threads end."""
        return not self._stop.is_set()

    @property
    def cycle_hz(self) -> float:
        """The control cycle's rate, Hz: 500 on e-Series (major >= 5), 125 on CB3."""
        return 500.0 if self.version[0] >= 5 else 125.0

    def drop(self) -> None:
        """Reset every client connection now."""
        for s in list(self._sessions):
            s.close()

    def stall(self, seconds: float) -> None:
        self._stall_until = self.clock() + float(seconds)

    def down(self, seconds: float) -> None:
        """Close the listeners and every connection; listen again once ``seconds`` have passed on
        the controller's clock (a reboot: the program stops)."""
        until = self.clock() + float(seconds)
        self._down = True
        self._close_listeners()
        self.drop()
        with self._lock:
            # After the links are gone, so that no client sees the program stop: a pulled cable
            # looks like silence, not like a stopped program.
            self._stop_program()

        def back():
            # In slices of at most 50 ms, so that a manual clock stepped past ``until`` is seen.
            while not self._stop.wait(max(0.0, min(0.05, until - self.clock()))):
                if self.clock() >= until:
                    self._open_listeners()
                    self._down = False
                    return

        spawn(back, "fake-ur-down")

    def trigger_protective_stop(self) -> None:
        with self._lock:
            self.motion.trigger_protective_stop()
            self.safety_mode = SAFETY_PROTECTIVE_STOP
            self._stop_program()

    def clear_protective_stop(self) -> None:
        with self._lock:
            self.motion.clear_protective_stop()
            self.safety_mode = SAFETY_NORMAL

    def set_noise(self, pose_mm: float, pose_deg: float) -> None:
        with self._lock:
            self._base_settings = dataclasses.replace(self._base_settings, pose_noise_mm=float(pose_mm),
                                                      pose_noise_deg=float(pose_deg))
            self.motion.settings = dataclasses.replace(self.motion.settings, pose_noise_mm=float(pose_mm),
                                                       pose_noise_deg=float(pose_deg))

    # ------------------------------------------------------------------ the program

    def _stop_program(self) -> None:
        self.motion.stop()  # a stopped program stops the arm (with the ramp)
        self.program_running = False
        self._pending = None
        self._executing = False
        self.out_int[0] = 0

    def start_program(self) -> None:
        """The uploaded control script starts: PLAYING, ready for a command."""
        with self._lock:
            if self.robot_mode != ROBOT_MODE_RUNNING or self.safety_mode != SAFETY_NORMAL:
                return  # a real controller refuses to play while off or stopped
            self.program_running = True
            self._pending = None
            self._executing = False
            self.out_int[0] = 1

    def program_uploaded(self) -> None:
        """The script port received a complete ``def rtde_control():`` program: count it, play it."""
        with self._lock:
            self.scripts_received += 1
        self.start_program()

    def _tick_loop(self) -> None:
        while not self._stop.wait(0.002):
            try:
                with self._lock:
                    self._script_step()
                self.motion.heartbeat()  # the horizon promised to the scanner fake
            except Exception as e:  # noqa: BLE001 - keep the controller alive whatever one step does
                print(f"fake ur: tick error {type(e).__name__}: {e}", file=sys.stderr)

    def _script_step(self) -> None:
        """One cycle of rtde_control.script's control loop (under the lock)."""
        if not self.program_running:
            return
        if self._pending is not None:
            if self.motion.moving():
                return
            self._pending = None
            self.out_int[0] = 2
            return
        cmd = int(self.in_regs.get("input_int_register_0", 0))
        if cmd == 0:
            self._executing = False
            self.out_int[0] = 1
            return
        if self._executing:
            return
        self._executing = True
        self._process(cmd)
        if self.program_running and self._pending is None:
            self.out_int[0] = 2

    def _fdreg(self, i: int) -> float:
        return float(self.in_regs.get(f"input_double_register_{i}", 0.0))

    def _pose_regs(self) -> list[float]:
        return [self._fdreg(i) for i in range(6)]

    def _process(self, cmd: int) -> None:
        kind = _CMD_KIND.get(cmd, "other")
        self.commands_received[kind] += 1
        if kind in _MOTION_KINDS:
            self._process_move(cmd)
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            self.motion.stop()
            if not int(self.in_regs.get("input_int_register_1", 0)):
                self._pending = "stop"
        elif cmd == CMD_SET_TCP:
            self.T_flange_tcp = T_from_ur_pose(self._pose_regs())
        elif cmd == CMD_GET_TCP_OFFSET:
            for i, v in enumerate(T_to_ur_pose(self.T_flange_tcp)):
                self.out_double[i] = v
        elif cmd == CMD_STOP_SCRIPT:
            self.motion.stop()
            self._stop_program()

    def _process_move(self, cmd: int) -> None:
        regs = self._pose_regs()
        speed, acc = self._fdreg(6), self._fdreg(7)
        sync = not int(self.in_regs.get("input_int_register_1", 0))
        q_target = None
        if cmd in (CMD_MOVEJ, CMD_MOVEL_FK):
            q_target = np.array(regs)
            T_flange = ur10e_fk(q_target)
        else:
            T_flange = T_from_ur_pose(regs) @ inv_T(self.T_flange_tcp)
        if self.refuse_moves or not np.all(np.isfinite(T_flange)) or self.safety_mode != SAFETY_NORMAL:
            # An unreachable target stops the program with a popup; nothing moves.
            self.motion.stop()
            self._stop_program()
            return
        if cmd in (CMD_MOVEJ, CMD_MOVEJ_IK):
            speed_mm_s = max(speed, 1e-3) * 1000.0  # joint rad/s over a ~1 m lever
            acc_mm_s2 = max(acc, 1e-3) * 1000.0
        else:
            speed_mm_s, acc_mm_s2 = max(speed, 1e-4) * 1000.0, max(acc, 1e-3) * 1000.0
        self.motion.settings = dataclasses.replace(self._base_settings, accel_mm_s2=acc_mm_s2)
        try:
            self.motion.start_move(T_flange, speed_mm_s)
        except (RuntimeError, ValueError):
            self._stop_program()
            return
        self._q_goal = q_target
        if q_target is not None:
            self._q = q_target  # seeds the joint solver with the commanded configuration
        if sync:
            self._pending = "move"

    # ------------------------------------------------------------------ state for RTDE

    def _update_joints(self) -> np.ndarray:
        """Joint angles (6,) rad consistent with the current flange pose (under the lock): the
        moveJ target once it is reached, else the solution nearest the previous joints, else
        (out of the UR10e's reach) the pseudo joints."""
        T = self.motion.pose()
        if self._q_pose is not None and float(np.max(np.abs(T - self._q_pose))) <= 1e-12:
            return self._q_out
        q = None
        if self._q_goal is not None and np.allclose(ur10e_fk(self._q_goal), T, atol=1e-9, rtol=0):
            q = self._q_goal
        else:
            sol = ur10e_ik(T, self._q)
            # A jump to another branch of the inverse kinematics is no arm motion: refuse it.
            if sol is not None and np.max(np.abs(sol - self._q)) < 0.5:
                q = sol
        if q is None:
            out = np.radians(pseudo_joints_deg(T))
        else:
            self._q = out = np.array(q)
        self._q_pose, self._q_out = T, out
        return out

    def snapshot(self, t: float | None = None) -> dict:
        """Every output value by name (the register ones are looked up separately), at host
        monotonic time ``t`` (default now; ``timestamp`` is ``t`` on the controller clock)."""
        with self._lock:
            t = self.clock() if t is None else float(t)
            T_flange = self.motion.reported_pose(t)
            v_lin, w = self.motion.tcp_speed(t)
            moving = self.motion.moving(t)
            # The joint solver costs ~1 ms, so while moving it runs at most every 10 ms.
            if not moving or t - self._q_t > 0.01:
                q = self._update_joints()
                self._q_t = t
                self._q_last = q
            q = self._q_last
            T_tcp = T_flange @ self.T_flange_tcp
            r = T_flange[:3, :3] @ self.T_flange_tcp[:3, 3]
            w_x_r = [w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2], w[0] * r[1] - w[1] * r[0]]
            v_tcp = (v_lin + np.array(w_x_r)) / 1000.0  # (np.cross costs ~0.3 ms on 3-vectors)
            # The rotation vector costs ~0.3 ms; every RTDE connection samples the same control
            # cycles and an arm at rest the same pose, so the last one is reused for equal poses.
            key = T_tcp.tobytes()
            if key != self._tcp_pose_of[0]:
                self._tcp_pose_of = (key, T_to_ur_pose(T_tcp))
            tcp_pose = list(self._tcp_pose_of[1])
            status = 0
            if self.robot_mode in (4, 5, 7):
                status |= STATUS_BIT_POWER_ON
            if self.program_running:
                status |= STATUS_BIT_PROGRAM_RUNNING
            safety_bits = SAFETY_BIT_NORMAL if self.safety_mode == SAFETY_NORMAL else 0
            if self.safety_mode == SAFETY_PROTECTIVE_STOP:
                safety_bits |= SAFETY_BIT_PROTECTIVE
            return {
                "timestamp": t - self.t0,
                "actual_q": list(q), "target_q": list(q),
                "actual_TCP_pose": tcp_pose, "target_TCP_pose": tcp_pose,
                "actual_TCP_speed": [*v_tcp, *w], "target_TCP_speed": [*v_tcp, *w],
                "robot_mode": int(self.robot_mode), "safety_mode": int(self.safety_mode),
                "runtime_state": RUNTIME_PLAYING if self.program_running else RUNTIME_STOPPED,
                "robot_status_bits": status, "safety_status_bits": safety_bits,
                "speed_scaling": 1.0, "target_speed_fraction": 1.0,
                "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
                "joint_mode": [253] * 6, "joint_temperatures": [30.0] * 6,
                "actual_tool_accelerometer": [0.0, 0.0, 9.81], "payload": 0.0,
                "out_int": list(self.out_int), "out_double": list(self.out_double),
                "in_regs": dict(self.in_regs),
            }

    @staticmethod
    def value(name: str, typ: str, snap: dict):
        if name in snap:
            return snap[name]
        reg = register(name)
        if reg is not None:
            direction, kind, idx = reg
            if direction == "output" and kind == "int":
                return snap["out_int"][idx]
            if direction == "output" and kind == "double":
                return snap["out_double"][idx]
            if direction == "input":
                return snap["in_regs"].get(name, False if kind == "bit" else 0)
            return False
        if typ in TYPE_WIDTHS:
            return [0] * TYPE_WIDTHS[typ]
        return False if typ == "BOOL" else 0

    def write_inputs(self, names: list[str], values: list) -> None:
        with self._lock:
            for n, v in zip(names, values):
                self.in_regs[n] = v

    def claim(self, session, names: list[str]) -> list[str]:
        """Register ``names`` as inputs of ``session``; per name its type, "IN_USE" or
        "NOT_FOUND"."""
        with self._lock:
            out = []
            for n in names:
                t = input_type(n)
                if t is None:
                    out.append("NOT_FOUND")
                elif self._claims.get(n, session) is not session:
                    out.append("IN_USE")
                else:
                    out.append(t)
            if all(t not in ("IN_USE", "NOT_FOUND") for t in out):
                for n in names:
                    self._claims[n] = session
            return out

    def session_closed(self, session) -> None:
        """A client connection ended: forget it and free the input registers it held."""
        self._sessions.discard(session)
        with self._lock:
            for n in [n for n, s in self._claims.items() if s is session]:
                del self._claims[n]

    # ------------------------------------------------------------------ servers

    def _accept_loop(self, kind: str, sock: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.connections[kind] += 1
            s = _SESSIONS[kind](self, conn)
            self._sessions.add(s)
            s.start()

    def _control_loop(self) -> None:
        serve_control_port(self._control, self.control, self._stop, "fake-ur-control")

    def status(self) -> dict:
        with self._lock:
            return {
                "moves_started": self.motion.moves_started,
                "moving": self.motion.moving(),
                "pose": self.motion.pose().tolist(),
                "T_flange_tcp": self.T_flange_tcp.tolist(),
                "q": self._update_joints().tolist(),
                "connections": dict(self.connections),
                "clients": len(self._sessions),
                # input registers held, per holder (peer address of its connection, "closed" if
                # the holder's connection is gone: that would be a leak)
                "input_claims": {n: s.peer for n, s in sorted(self._claims.items())},
                "commands_received": dict(self.commands_received),
                "motion_commands": sum(self.commands_received[k] for k in _MOTION_KINDS),
                "scripts_received": self.scripts_received,
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "runtime_state": RUNTIME_PLAYING if self.program_running else RUNTIME_STOPPED,
                "program_running": self.program_running,
                "protective_stop": self.safety_mode == SAFETY_PROTECTIVE_STOP,
                "refuse_moves": self.refuse_moves,
                "stalled": self.stalled,
                "down": self._down,
                "timestamp": self.clock() - self.t0,
                "version": ".".join(map(str, self.version)),
            }

    def control(self, line: bytes | str | dict) -> dict:
        """Run one control command (a JSON object, see the module docstring); returns the reply."""
        try:
            msg = line if isinstance(line, dict) else json.loads(line)
            cmd = msg["cmd"]
            if cmd == "drop":
                self.drop()
            elif cmd == "stall":
                self.stall(float(msg["seconds"]))
            elif cmd == "refuse_moves":
                self.refuse_moves = bool(msg.get("on", True))
            elif cmd == "protective_stop":
                self.trigger_protective_stop()
            elif cmd == "clear_protective_stop":
                self.clear_protective_stop()
            elif cmd == "down":
                self.down(float(msg["seconds"]))
            elif cmd == "noise":
                self.set_noise(float(msg.get("pose_mm", 0.0)), float(msg.get("pose_deg", 0.0)))
            elif cmd == "set_tcp":
                with self._lock:
                    self.T_flange_tcp = np.array(msg["T_flange_tcp"], dtype=float).reshape(4, 4)
            elif cmd != "status":
                return {"ok": False, "error": f"unknown command {cmd!r}"}
            return {"ok": True, **self.status()}
        except (ValueError, KeyError, TypeError) as e:
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}

    # ------------------------------------------------------------------ dashboard

    def dashboard(self, line: str) -> str | None:
        """The dashboard server's reply to one command line (None: close the connection)."""
        cmd = line.strip()
        low = cmd.lower()
        v = self.version
        with self._lock:
            if low == "polyscopeversion":
                return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Nov 24 2021)"
            if low == "get serial number":
                return self.serial
            if low == "is in remote control":
                return "true"
            if low == "stop":
                self.motion.stop()
                self._stop_program()
                return "Stopped"
            if low == "power on":
                if self.robot_mode == ROBOT_MODE_POWER_OFF:
                    self.robot_mode = ROBOT_MODE_IDLE
                return "Powering on"
            if low == "power off":
                self.motion.stop()
                self._stop_program()
                self.robot_mode = ROBOT_MODE_POWER_OFF
                return "Powering off"
            if low == "brake release":
                if self.robot_mode == ROBOT_MODE_POWER_OFF:
                    return "Brake release failed: robot is powered off"
                self.robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing"
            if low == "unlock protective stop":
                if self.safety_mode != SAFETY_PROTECTIVE_STOP:
                    return "Protective stop releasing"
                self.clear_protective_stop()
                return "Protective stop releasing"
            if low == "robotmode":
                return f"Robotmode: {ROBOT_MODE_NAMES.get(self.robot_mode, 'UNKNOWN')}"
            if low == "safetystatus":
                return f"Safetystatus: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}"
            if low == "safetymode":
                return f"Safetymode: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}"
            if low == "programstate":
                return ("PLAYING" if self.program_running else "STOPPED") + " rtde_control"
            if low == "running":
                return f"Program running: {'true' if self.program_running else 'false'}"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("popup "):
                return "showing popup"
            if low == "quit":
                return None
            return f"could not understand: '{cmd}'"
