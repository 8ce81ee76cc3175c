"""A fake UR e-Series controller on loopback, complete enough for ur_rtde 1.6.5.

Three servers on one host address with the controller's FIXED ports (parallel fakes therefore
use distinct 127.0.0.x addresses):

* RTDE on 30004 (shared/reference/robots.md D.1): ``V`` (protocol version, accepted),
  ``v`` (controller version), ``O`` (output recipe: the reply lists the types ur_rtde's built-in
  table assumes, ``NOT_FOUND`` for unknown names and recipe id 0), ``I`` (input recipe:
  ``IN_USE`` for a register another connection holds, ``NOT_FOUND`` for unknown names),
  ``S`` (refused without an output recipe), ``P``, and ``U`` both ways: inputs write the
  controller's registers, outputs stream at the requested frequency. Output and input recipe ids
  count 1, 2, 3... separately per connection, as ur_rtde hard-codes them.
* Dashboard on 29999: a line protocol (welcome line, ``PolyscopeVersion``, ``get serial
  number``, ``is in remote control``, ``stop`` -> ``Stopped``, ``power on/off``, ``brake
  release``, ``unlock protective stop``, ``robotmode``, ``safetystatus``, ``programState``,
  ``close safety popup``; anything else gets ``could not understand: '...'``).
* Script on 30003: a sink that recognises the uploaded ``def rtde_control():`` program and then
  plays it: runtime_state PLAYING and the register handshake of ur_rtde's rtde_control.script
  (``output_int_register_0`` 1 = ready for a command, 2 = done with it; the command in
  ``input_int_register_0``): moveJ 1, moveJ_IK 2, moveL 3, moveL_FK 4, setTcp 29, stopL 33,
  stopJ 34, getTCPOffset 40 (pose in ``output_double_register_0..5``), stopScript 255; other
  commands are acknowledged without effect. The real port also streams the realtime interface;
  this one does not (ur_rtde never reads it).

The arm is drivers.sim.motion.SimMotion (flange pose, mm). ``actual_TCP_pose`` is the flange
pose composed with the controller's TCP offset, in m and a rotation vector; ``timestamp`` is s
since the fake started. Joint readings come from UR10e forward kinematics (public DH parameters)
solved numerically from the previous joint values, falling back to
drivers.sim.motion.pseudo_joints_deg where the pose is beyond the UR10e's reach (the default
home pose of the simulated cell is: it was laid out for a larger arm). moveJ moves in a straight
line to the forward kinematics of its target (a simplification: a real moveJ interpolates joints).

Faults over the JSON-lines control port (robots.md "Fault control"): ``status``, ``drop``,
``stall``, ``refuse_moves`` (the next move commands stop the script as an unreachable target
does: runtime_state STOPPED), ``protective_stop`` / ``clear_protective_stop``, ``down``,
``noise``, plus ``set_tcp`` (``T_flange_tcp`` 4x4 mm) for tests.

A stopped program (stopScript, dashboard ``stop``, power off, a refused move, protective stop,
``down``) also stops the arm with its deceleration ramp.

Run it as a process: ``python -m drivers.sim.ur --host 127.0.0.20`` prints ``ur rtde H:30004
dashboard H:29999 script H:30003 control H:P`` and then ``ready``; stops on SIGTERM/SIGINT.
:class:`FakeURProcess` does that for tests (ur_rtde clients need the fake in another process).
Options: ``--version``, ``--tcp-offset x,y,z,rx,ry,rz`` (m, rad), ``--scanner-control H:P``,
``--motion-log FILE``, ``--noise-mm``, ``--noise-deg``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import socket
import struct
import sys
import threading
import time

import numpy as np

from cellcal.geometry import T_from_ur_pose, T_to_ur_pose, inv_T, log_so3
from drivers.sim.control import run_until_signalled, serve_control_port
from drivers.sim.motion import MotionSettings, ScannerLink, SimMotion, pseudo_joints_deg

__all__ = [
    "UR10E_DH",
    "FakeUR",
    "FakeURProcess",
    "add_arguments",
    "build_arg_parser",
    "input_type",
    "main",
    "output_type",
    "serve",
    "ur10e_fk",
    "ur10e_ik",
]

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

# Robot mode, safety mode and runtime state numbers (UR RTDE guide / ur_rtde robot_state.h).
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
ROBOT_MODE_NAMES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
                    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP = 1, 3
SAFETY_MODE_NAMES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                     6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT"}
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
RUNTIME_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
# safety_status_bits: 0 normal mode, 2 protective stopped; robot_status_bits: 0 power on, 1 program running.
SAFETY_BIT_NORMAL, SAFETY_BIT_PROTECTIVE = 1 << 0, 1 << 2
STATUS_BIT_POWER_ON, STATUS_BIT_PROGRAM_RUNNING = 1 << 0, 1 << 1

# rtde_control.script command numbers (ur_rtde 1.6.5 scripts/rtde_control.script, process_cmd).
CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK = 1, 2, 3, 4
CMD_SET_TCP, CMD_STOPL, CMD_STOPJ, CMD_GET_TCP_OFFSET, CMD_STOP_SCRIPT = 29, 33, 34, 40, 255
_CMD_KIND = {CMD_MOVEJ: "movej", CMD_MOVEJ_IK: "movej_ik", CMD_MOVEL: "movel", CMD_MOVEL_FK: "movel_fk",
             CMD_SET_TCP: "set_tcp", CMD_STOPL: "stopl", CMD_STOPJ: "stopj", CMD_GET_TCP_OFFSET: "get_tcp_offset",
             CMD_STOP_SCRIPT: "stop_script"}
_MOTION_KINDS = ("movej", "movej_ik", "movel", "movel_fk")

# --- RTDE types ----------------------------------------------------------------------------

_FMT = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
        "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}
_WIDTH = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}

# Output types as ur_rtde 1.6.5 decodes them (src/robot_state.cpp, rtde.cpp L582-627); names it
# has no entry for carry the controller's documented types.
_OUT_FIXED = {
    **{n: "DOUBLE" for n in (
        "timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
        "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
        "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "payload",
        "io_current", "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature")},
    **{n: "VECTOR6D" for n in (
        "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
        "actual_qdd", "actual_current", "actual_current_as_torque", "actual_moment", "joint_control_output",
        "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
        "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench", "payload_inertia",
        "actual_current_window", "tcp_force_scalar")},
    **{n: "VECTOR3D" for n in ("actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity")},
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "robot_mode": "INT32", "safety_mode": "INT32", "tool_output_voltage": "INT32",
    "joint_mode": "VECTOR6INT32",
    **{n: "UINT32" for n in (
        "runtime_state", "robot_status_bits", "safety_status_bits", "output_bit_registers0_to_31",
        "output_bit_registers32_to_63", "input_bit_registers0_to_31", "input_bit_registers32_to_63",
        "tool_mode", "analog_io_types", "tool_analog_input_types", "script_control_line")},
}
_IN_FIXED = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}
_REG = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
_REG_TYPE = {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}


def _register(name: str):
    """(direction, kind, index) of a general purpose register name, or None."""
    m = _REG.match(name)
    if not m:
        return None
    idx = int(m.group(3))
    top = 127 if m.group(2) == "bit" else 47
    lo = 64 if m.group(2) == "bit" else 0
    if not lo <= idx <= top:
        return None
    return m.group(1), m.group(2), idx


def output_type(name: str) -> str | None:
    """The RTDE type of output ``name`` as ur_rtde decodes it, or None if the controller has no
    such output."""
    if name in _OUT_FIXED:
        return _OUT_FIXED[name]
    reg = _register(name)
    return None if reg is None else _REG_TYPE[reg[1]]


def input_type(name: str) -> str | None:
    """The RTDE type of input ``name``, or None if the controller has no such input."""
    if name in _IN_FIXED:
        return _IN_FIXED[name]
    reg = _register(name)
    return None if reg is None or reg[0] != "input" else _REG_TYPE[reg[1]]


def _recipe_struct(types: list[str]) -> struct.Struct:
    return struct.Struct(">B" + "".join(_FMT[t] for t in types))


def _flatten(types: list[str], values: list) -> list:
    out = []
    for t, v in zip(types, values):
        if t in _WIDTH:
            out.extend(v)
        else:
            out.append(v)
    return out


def _unflatten(types: list[str], flat: tuple) -> list:
    out, i = [], 0
    for t in types:
        n = _WIDTH.get(t, 1)
        out.append(list(flat[i : i + n]) if t in _WIDTH else flat[i])
        i += n
    return out


# --- UR10e kinematics ------------------------------------------------------------------------

#: UR10e standard DH parameters (Universal Robots' published table): d, a (m), alpha (rad).
UR10E_DH = {
    "d": np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655]),
    "a": np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0]),
    "alpha": np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]),
}


def _fk_chain(q: np.ndarray) -> list[np.ndarray]:
    """Cumulative transforms base->frame i (i = 0..6), metres."""
    d, a, al = UR10E_DH["d"], UR10E_DH["a"], UR10E_DH["alpha"]
    T = np.eye(4)
    chain = [T]
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(al[i]), math.sin(al[i])
        A = np.array([[ct, -st * ca, st * sa, a[i] * ct],
                      [st, ct * ca, -ct * sa, a[i] * st],
                      [0.0, sa, ca, d[i]],
                      [0.0, 0.0, 0.0, 1.0]])
        T = T @ A
        chain.append(T)
    return chain


def ur10e_fk(q_rad) -> np.ndarray:
    """Flange pose T_base_tool (4, 4, mm) of the UR10e at joint angles q_rad (6,), rad."""
    T = _fk_chain(np.asarray(q_rad, dtype=float).reshape(6))[-1].copy()
    T[:3, 3] *= 1000.0
    return T


def ur10e_ik(T_base_tool, q_seed, *, iterations: int = 12, tol_mm: float = 1e-7, tol_rad: float = 1e-9):
    """Joint angles (6,) rad that put the UR10e flange at T_base_tool (4, 4, mm), by damped
    least squares from q_seed (6,) rad (so consecutive poses give consecutive solutions); None
    if it does not converge (e.g. out of reach)."""
    T_goal = np.asarray(T_base_tool, dtype=float)
    p_goal = T_goal[:3, 3] / 1000.0
    # Out of reach: the wrist centre is farther from the shoulder than the arm can stretch.
    d, a = UR10E_DH["d"], UR10E_DH["a"]
    wrist = p_goal - d[5] * T_goal[:3, 2]
    if np.linalg.norm(wrist - [0.0, 0.0, d[0]]) > abs(a[1]) + abs(a[2]) + d[3] + d[4]:
        return None
    q = np.asarray(q_seed, dtype=float).reshape(6).copy()
    for _ in range(iterations):
        chain = _fk_chain(q)
        Te = chain[-1]
        e_p = p_goal - Te[:3, 3]
        e_w = log_so3(T_goal[:3, :3] @ Te[:3, :3].T)
        if np.linalg.norm(e_p) * 1000.0 < tol_mm and np.linalg.norm(e_w) < tol_rad:
            return q
        J = np.empty((6, 6))
        for i in range(6):
            z, p = chain[i][:3, 2], chain[i][:3, 3]
            J[:3, i] = np.cross(z, Te[:3, 3] - p)
            J[3:, i] = z
        e = np.concatenate([e_p, e_w])
        lam = 1e-6 if np.linalg.norm(e) < 1e-2 else 1e-3
        q = q + J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
    return None


_Q_READY = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])


# --- the controller --------------------------------------------------------------------------


def _parse_version(text: str) -> tuple[int, int, int, int]:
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
    of the segment log (drivers/sim/motion.py MotionLog)."""

    def __init__(self, host: str = "127.0.0.1", *, rtde_port: int = RTDE_PORT, dashboard_port: int = DASHBOARD_PORT,
                 script_port: int = SCRIPT_PORT, control_port: int | None = 0, version: str = "5.11.0",
                 T_home=None, T_flange_tcp=None, settings: MotionSettings | None = None,
                 scanner_control: tuple[str, int] | None = None, serial: str = "20195500123", seed: int = 0,
                 motion_log: str | None = None):
        self.host = host
        self._ports = {"rtde": int(rtde_port), "dashboard": int(dashboard_port), "script": int(script_port)}
        self._control_port = control_port
        self.version = _parse_version(version)
        self.serial = serial
        if T_home is None:
            from cellcal.sim import paper_cell, sample_tool_poses

            T_home = sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]
        settings = MotionSettings() if settings is None else settings
        self._link = None if scanner_control is None else ScannerLink(*scanner_control)
        self.motion = SimMotion(T_home, settings, seed=seed, link=self._link, motion_log=motion_log)
        self._base_settings = settings
        self.T_flange_tcp = np.eye(4) if T_flange_tcp is None else np.array(T_flange_tcp, dtype=float)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.t0 = time.monotonic()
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
        self._q = np.array(_Q_READY)
        self._q_pose: np.ndarray | None = None
        self._q_out = np.array(_Q_READY)
        self._q_goal: np.ndarray | None = None
        self._q_t = -math.inf
        self._q_last = np.array(_Q_READY)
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
            self._control = _listen(self.host, int(self._control_port))
            self._threads.append(_spawn(self._control_loop, "fake-ur-control"))
        self._threads.append(_spawn(self._tick_loop, "fake-ur-tick"))
        with self._lock:
            self._update_joints()
        return self

    def _open_listeners(self) -> None:
        for kind, port in self._ports.items():
            sock = _listen(self.host, port)
            self._listeners[kind] = sock
            # A restarted listener keeps the port it had, also when the first one was "any free".
            self._ports[kind] = sock.getsockname()[1]
            _spawn(lambda k=kind, s=sock: self._accept_loop(k, s), f"fake-ur-{kind}")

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
        return time.monotonic() < self._stall_until

    def drop(self) -> None:
        """Reset every client connection now."""
        for s in list(self._sessions):
            s.close()

    def stall(self, seconds: float) -> None:
        self._stall_until = time.monotonic() + float(seconds)

    def down(self, seconds: float) -> None:
        """Close the listeners and every connection; listen again after ``seconds`` (a reboot:
        the program stops)."""
        self._down = True
        self._close_listeners()
        self.drop()
        with self._lock:
            # After the links are gone, so that no client sees the program stop: a pulled cable
            # looks like silence, not like a stopped program.
            self._stop_program()

        def back():
            if not self._stop.wait(float(seconds)):
                self._open_listeners()
                self._down = False

        _spawn(back, "fake-ur-down")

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
        if self._q_pose is not None and np.allclose(T, self._q_pose, atol=1e-12, rtol=0):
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
            t = time.monotonic() if t is None else float(t)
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
            v_tcp = (v_lin + np.cross(w, r)) / 1000.0
            tcp_pose = T_to_ur_pose(T_tcp)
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
        reg = _register(name)
        if reg is not None:
            direction, kind, idx = reg
            if direction == "output" and kind == "int":
                return snap["out_int"][idx]
            if direction == "output" and kind == "double":
                return snap["out_double"][idx]
            if direction == "input":
                return snap["in_regs"].get(name, False if kind == "bit" else 0)
            return False
        if typ in _WIDTH:
            return [0] * _WIDTH[typ]
        return False if typ == "BOOL" else 0

    def write_inputs(self, names: list[str], values: list) -> None:
        with self._lock:
            for n, v in zip(names, values):
                self.in_regs[n] = v

    def claim(self, session, names: list[str]) -> list[str | None]:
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

    def release(self, session) -> None:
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
            cls = {"rtde": _RtdeSession, "dashboard": _DashboardSession, "script": _ScriptSession}[kind]
            s = cls(self, conn)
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
                "timestamp": time.monotonic() - self.t0,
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


def _listen(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.listen(8)
    s.settimeout(0.2)
    return s


def _spawn(fn, name: str) -> threading.Thread:
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t


class _Session:
    def __init__(self, dev: FakeUR, conn: socket.socket):
        self.dev = dev
        self.conn = conn
        try:
            self.peer = "%s:%d" % conn.getpeername()[:2]
        except OSError:
            self.peer = "?"
        self.closed = threading.Event()
        self._send_lock = threading.Lock()

    def start(self) -> None:
        _spawn(self._read_loop, f"fake-ur-{type(self).__name__}")

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        try:
            self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.conn.close()
        self.dev._sessions.discard(self)
        self.dev.release(self)

    def send(self, data: bytes) -> None:
        with self._send_lock:
            try:
                self.conn.sendall(data)
            except OSError:
                self.close()

    def _recv_chunks(self):
        self.conn.settimeout(0.2)
        while not self.closed.is_set() and not self.dev._stop.is_set():
            try:
                data = self.conn.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            while self.dev.stalled and not self.closed.is_set():
                time.sleep(0.01)  # a stalled controller answers nothing until it recovers
            yield data
        self.close()


class _RtdeSession(_Session):
    """One RTDE client: requests answered on the reader thread, outputs from a streamer."""

    def __init__(self, dev, conn):
        super().__init__(dev, conn)
        self.outputs: dict[int, tuple[list[str], list[str], struct.Struct]] = {}
        self.inputs: dict[int, tuple[list[str], list[str], struct.Struct]] = {}
        self.frequency = 125.0
        self.streaming = threading.Event()
        self._streamer: threading.Thread | None = None

    def reply(self, kind: bytes, payload: bytes = b"") -> None:
        self.send(struct.pack(">HB", len(payload) + 3, kind[0]) + payload)

    def _read_loop(self) -> None:
        buf = bytearray()
        for data in self._recv_chunks():
            buf += data
            while len(buf) >= 3:
                size, typ = struct.unpack_from(">HB", buf)
                if size < 3:
                    self.close()
                    return
                if len(buf) < size:
                    break
                payload = bytes(buf[3:size])
                del buf[:size]
                self._handle(chr(typ), payload)

    @staticmethod
    def _names(payload: bytes) -> list[str]:
        # ur_rtde ends its name lists with a comma: the empty last name is not a variable.
        return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]

    def _handle(self, typ: str, payload: bytes) -> None:
        dev = self.dev
        if typ == "V":
            self.reply(b"V", struct.pack(">B", 1))
        elif typ == "v":
            self.reply(b"v", struct.pack(">IIII", *dev.version))
        elif typ == "O":
            if len(payload) < 8:
                self.reply(b"O", struct.pack(">B", 0) + b"NOT_FOUND")
                return
            freq = struct.unpack_from(">d", payload)[0]
            names = self._names(payload[8:])
            types = [output_type(n) or "NOT_FOUND" for n in names]
            if not names or "NOT_FOUND" in types:
                self.reply(b"O", struct.pack(">B", 0) + ",".join(types).encode())
                return
            rid = len(self.outputs) + 1
            self.outputs[rid] = (names, types, _recipe_struct(types))
            if freq > 0:
                self.frequency = min(float(freq), 500.0 if dev.version[0] >= 5 else 125.0)
            self.reply(b"O", struct.pack(">B", rid) + ",".join(types).encode())
        elif typ == "I":
            names = self._names(payload)
            types = dev.claim(self, names)
            if not names or any(t in ("IN_USE", "NOT_FOUND") for t in types):
                self.reply(b"I", struct.pack(">B", 0) + ",".join(types).encode())
                return
            rid = len(self.inputs) + 1
            self.inputs[rid] = (names, types, _recipe_struct(types))
            self.reply(b"I", struct.pack(">B", rid) + ",".join(types).encode())
        elif typ == "S":
            if not self.outputs:
                self.reply(b"S", struct.pack(">B", 0))  # RTDE refuses to start without outputs
                return
            self.reply(b"S", struct.pack(">B", 1))
            self.streaming.set()
            if self._streamer is None:
                self._streamer = _spawn(self._stream_loop, "fake-ur-rtde-stream")
        elif typ == "P":
            self.streaming.clear()
            self.reply(b"P", struct.pack(">B", 1))
        elif typ == "U":
            if not payload:
                return
            rec = self.inputs.get(payload[0])
            if rec is None:
                return
            names, types, st = rec
            if len(payload) != st.size:
                return
            flat = st.unpack(payload)[1:]
            dev.write_inputs(names, _unflatten(types, flat))
        # "M" text messages and anything else need no answer.

    def _stream_loop(self) -> None:
        """As a controller: the state is sampled on the control cycle (2 ms on e-Series, 8 ms on
        CB3) and every n-th cycle (n from the recipe's frequency) is sent, stamped with that
        cycle's time. A send that is late (a busy host) carries the latest due cycle, sampled at
        that cycle's time (the arm's state is a function of time); cycles missed meanwhile are
        skipped, never sent with a made-up stamp."""
        dev = self.dev
        cycle = 1.0 / (500.0 if dev.version[0] >= 5 else 125.0)
        last = -math.inf  # s on the controller clock: the latest cycle handled
        while not self.closed.is_set() and not dev._stop.is_set():
            step = cycle * max(1, round(1.0 / (self.frequency * cycle)))
            now = time.monotonic() - dev.t0
            due = (now // step) * step
            if due <= last:
                time.sleep(due + step - now + 1e-5)
                continue
            last = due
            if not self.streaming.is_set() or dev.stalled:
                continue
            snap = dev.snapshot(dev.t0 + due)
            for rid, (names, types, st) in list(self.outputs.items()):
                vals = [FakeUR.value(n, t, snap) for n, t in zip(names, types)]
                body = st.pack(rid, *_flatten(types, vals))
                self.send(struct.pack(">HB", len(body) + 3, ord("U")) + body)


class _DashboardSession(_Session):
    def _read_loop(self) -> None:
        if not self.dev.stalled:
            self.send(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        for data in self._recv_chunks():
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reply = self.dev.dashboard(line.decode("utf-8", "replace"))
                if reply is None:
                    self.send(b"Disconnected\n")
                    self.close()
                    return
                self.send(reply.encode() + b"\n")


class _ScriptSession(_Session):
    """The script port: collects program text; a complete ``def rtde_control():`` program
    starts playing."""

    def _read_loop(self) -> None:
        buf = ""
        for data in self._recv_chunks():
            buf += data.decode("utf-8", "replace")
            start = buf.find("def rtde_control():")
            if start < 0:
                buf = buf[-64:]  # keep a tail in case the header is split across reads
                continue
            lines = [ln.strip() for ln in buf[start:].splitlines() if ln.strip()]
            if lines and lines[-1] == "end" and buf.endswith("\n"):
                with self.dev._lock:
                    self.dev.scripts_received += 1
                self.dev.start_program()
                buf = ""


# ---------------------------------------------------------------------- as a subprocess


class FakeURProcess:
    """The fake in its own process (``python -m drivers.sim.ur``), for tests with ur_rtde, whose
    constructors hold the GIL (robots.md D.3): an in-process fake would deadlock. ``args``: extra
    command line options. Starts on construction, waits for ``ready`` (``start_timeout_s``);
    :meth:`control` sends one JSON control command; :meth:`stop` terminates it (idempotent)."""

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
