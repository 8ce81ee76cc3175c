"""The UR driver: drivers.base.Robot on ur_rtde's RTDEControlInterface / RTDEReceiveInterface.

Why the ur_rtde objects live in a child process (:func:`_worker_main`), not in this one:

* their pybind11 constructors hold the GIL while they block (docs/protocols/robots.md D.3), and
  they block forever when a server accepts but never streams: a worker *thread* cannot be timed
  out, because the waiting thread never gets the GIL back. A child process can be killed.
* RTDEControlInterface's own receive thread calls ``reconnect()`` whenever its link fails. On
  PolyScope X (major >= 10) that dereferences a null dashboard client and segfaults
  (docs/protocols/robots.md D.3); on 5.x a reset link that comes straight back makes it
  reconnect twice concurrently, which crashes too. In the child, such a crash is just a lost
  link.

So this driver never calls ``reconnect()`` on any version: ``connect()`` reads the controller
version with a raw RTDE ``v`` request of its own (RTDEReceiveInterface has no version getter),
then always builds new interface objects in a new child. The child is spawned per connect
(~0.3 s) and killed by ``close()``.

Units at the boundary: UR poses are metres and rotation vectors of the controller's TCP; this
driver returns and accepts flange poses T_base_tool (4, 4, mm): T_base_flange = T_base_tcp @
inv(T_flange_tcp), targets converted back the same way.

A dead link is noticed, never papered over: ur_rtde keeps returning the last pose after the
stream stops (isConnected() turns False only after its 2.5 s read deadline), so every pose is
checked for a controller timestamp that advanced within ``stale_after_s``.
"""

from __future__ import annotations

import math
import multiprocessing
import socket
import threading
import time

import numpy as np

from cellcal.geometry import T_from_ur_pose, T_to_ur_pose, inv_T, rotation_error_deg
from drivers.base import Robot, RobotState, StampedPose
from drivers.clock import ControllerClock
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
    ProtocolError,
)
from drivers.ur import rtde
from drivers.ur.rtde import DASHBOARD_PORT, ROBOT_MODE_NAMES, ROBOT_MODE_RUNNING, RTDE_PORT, SAFETY_NORMAL
from drivers.ur.stream import RtdePoseStream

__all__ = ["UrRobot", "read_controller_version", "STREAM_WARMUP_S"]

#: Controller time (s) of the pose stream's first packages held back until the clock map has
#: seen them all (see UrRobot.start_stream): 50 packages at 500 Hz.
STREAM_WARMUP_S = 0.1

SAFETY_FAULTS = {3: "protective stop", 4: "safety recovery mode", 5: "safeguard stop",
                 6: "system emergency stop", 7: "robot emergency stop", 8: "safety violation", 9: "safety fault",
                 12: "automatic mode safeguard stop", 13: "three-position enabling stop"}
# Settled: TCP speed below these for SETTLE_SAMPLES consecutive controller cycles.
SETTLE_SPEED_M_S = 1e-5
SETTLE_ROT_RAD_S = 1e-5
SETTLE_SAMPLES = 3
# A settled move farther than this from its target was stopped on the way (UR repeatability
# is 0.05 mm).
ARRIVAL_TOL_MM = 0.5
ARRIVAL_TOL_DEG = 0.05
# A sample request the child does not answer within this is a dead link (s).
REQUEST_TIMEOUT_S = 0.5
# Bound on connect() (s). A connect is the raw version request, a process spawn that imports
# ur_rtde, numpy and this package (0.3 s on an idle PC, 2-6 s on a loaded 2-core one), ur_rtde's
# receive and control setup and the control script's upload and start (1-2 s on a real
# controller): 5 s is too short on a busy cell PC. An unreachable controller is still reported at
# once (refused) or after VERSION_TIMEOUT_S (no answer): the version request comes first.
CONNECT_TIMEOUT_S = 20.0
# Bound on the raw RTDE version request that opens every connect (s).
VERSION_TIMEOUT_S = 5.0
# How long the child keeps retrying input registers the controller says are in use, from its
# first refusal (s): a just-closed connection of ours is freed within this; a register a
# fieldbus adapter holds is not, and then the controller's reason is reported.
IN_USE_RETRY_S = 3.0


def read_controller_version(host: str, timeout_s: float = 2.0, port: int = RTDE_PORT) -> tuple[int, int, int, int]:
    """(major, minor, bugfix, build) from the controller's RTDE server: ``V`` (protocol 2) then
    ``v``, on a connection of its own. DriverConnectionError if nothing listens, DriverTimeout
    if it does not answer, ProtocolError for a malformed reply."""

    decoder = rtde.MessageDecoder()

    def recv_msg(sock, want: str) -> bytes:
        data = b""  # first the messages already buffered
        while True:
            try:
                for typ, payload in decoder.feed(data):
                    if typ == want:
                        return payload
            except ProtocolError as e:
                raise ProtocolError(f"UR {host}: {e}") from e
            data = sock.recv(4096)
            if not data:
                raise DriverConnectionError(f"UR {host}: RTDE server closed the connection")

    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            s.sendall(rtde.encode_message(rtde.REQUEST_PROTOCOL_VERSION, rtde.encode_protocol_version(2)))
            recv_msg(s, rtde.REQUEST_PROTOCOL_VERSION)
            s.sendall(rtde.encode_message(rtde.GET_URCONTROL_VERSION))
            body = recv_msg(s, rtde.GET_URCONTROL_VERSION)
    except TimeoutError as e:
        raise DriverTimeout(f"UR {host}: no RTDE version reply within {timeout_s:g} s") from e
    except OSError as e:
        raise DriverConnectionError(f"UR {host}:{port}: cannot reach the RTDE server: {e}") from e
    try:
        return rtde.decode_controller_version(body)
    except ProtocolError as e:
        raise ProtocolError(f"UR {host}: {e}") from e


# --- the child process ------------------------------------------------------------------------


def _sample(r, c) -> dict:
    return {
        "ts": r.getTimestamp(),
        "host_t": time.time(),
        "pose": list(r.getActualTCPPose()),
        "speed": list(r.getActualTCPSpeed()),
        "robot_mode": int(r.getRobotMode()),
        "safety_mode": int(r.getSafetyMode()),
        "runtime_state": int(r.getRuntimeState()),
        "r_connected": bool(r.isConnected()),
        "c_connected": c is not None and bool(c.isConnected()),
        "program_running": c is not None and bool(c.isProgramRunning()),
    }


def _worker_main(host: str, frequency_hz: float, conn, with_control: bool,
                 in_use_until: float = 0.0) -> None:
    """The child: builds the ur_rtde objects, then answers ``(op, *args)`` requests on ``conn``
    with ``("ok", result)`` or ``("err", text)`` until the pipe closes.

    While the controller says the input registers are in use, the child retries for
    IN_USE_RETRY_S from the first refusal (right after the previous connection was closed the
    controller may not have freed them yet), but not past ``in_use_until`` (time.monotonic(),
    one clock for every process on the host: the parent's deadline less a margin), so that a
    register held by a fieldbus adapter is reported with the controller's reason in time. The
    window starts at the refusal, not at the spawn, so a slow child start does not eat it."""
    try:
        import rtde_control
        import rtde_receive

        r = rtde_receive.RTDEReceiveInterface(host, frequency_hz)
        c = None
        give_up = None
        while with_control and c is None:
            try:
                c = rtde_control.RTDEControlInterface(host, frequency_hz)
            except RuntimeError as e:
                if "already in use" not in str(e):
                    raise
                now = time.monotonic()
                if give_up is None:
                    give_up = min(now + IN_USE_RETRY_S, in_use_until)
                if now >= give_up:
                    raise
                time.sleep(0.1)
    except Exception as e:  # noqa: BLE001 - ur_rtde raises RuntimeError, logic_error...: report any as text
        conn.send(("err", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ok", None))
    while True:
        try:
            op, *args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "sample":
                res = _sample(r, c)
            elif op == "moveL":
                res = bool(c.moveL(args[0], args[1], args[2], True))
            elif op == "stopL":
                c.stopL(args[0], False)
                res = None
            elif op == "tcp_offset":
                res = list(c.getTCPOffset())
            else:
                raise ValueError(f"unknown request {op!r}")
            conn.send(("ok", res))
        except Exception as e:  # noqa: BLE001 - every failure goes back to the parent as text
            conn.send(("err", f"{type(e).__name__}: {e}"))


# --- the driver -----------------------------------------------------------------------------


class UrRobot(Robot):
    """A UR e-Series / CB3 arm over RTDE.

    ``host``: controller address. ``limits``: cellcal.limits.MotionLimits. ``tcp_offset_T``:
    (4, 4) flange->TCP, mm, the TCP the controller is configured with (None: read it from the
    controller at connect). ``frequency_hz``: RTDE output rate asked for. ``stale_after_s``: a
    pose whose controller timestamp has not advanced for this long is stale (pose() raises);
    0.5 s keeps a lost link inside the 1 s bound without failing a campaign over a scheduling
    pause of the cell PC (0.1 s does, on a loaded 2-core machine).
    ``connect_timeout_s``: bound on connect(), s (see CONNECT_TIMEOUT_S). ``accel_mm_s2``:
    moveL acceleration.
    """

    def __init__(self, host: str, limits, *, tcp_offset_T=None, frequency_hz: float = 500.0,
                 stale_after_s: float = 0.5, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 accel_mm_s2: float = 1200.0,
                 stream_capacity: int = 4096):
        super().__init__(limits, stream_capacity)
        self.host = host
        self.frequency_hz = float(frequency_hz)
        self.stale_after_s = float(stale_after_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.accel_mm_s2 = float(accel_mm_s2)
        self._configured_tcp = None if tcp_offset_T is None else np.array(tcp_offset_T, dtype=float).reshape(4, 4)
        #: flange->TCP (4, 4) mm in use (configured, or read from the controller at connect).
        self.T_flange_tcp: np.ndarray | None = self._configured_tcp
        #: (major, minor, bugfix, build) read at connect.
        self.controller_version: tuple[int, int, int, int] | None = None
        self._proc = None
        self._conn = None
        self._req_lock = threading.Lock()
        self._lost: str | None = "not connected"
        self._last_ts: float | None = None
        self._last_adv_host = 0.0
        self._stream: RtdePoseStream | None = None
        self._stops = 0  # stop() calls so far: a move stopped before it began still ends

    # ------------------------------------------------------------------ link

    def connect(self, timeout_s: float | None = None) -> None:
        """Read the version, start a child with fresh ur_rtde objects, read the TCP offset."""
        timeout_s = self.connect_timeout_s if timeout_s is None else float(timeout_s)
        self.close()
        deadline = time.monotonic() + timeout_s
        self.controller_version = read_controller_version(self.host, timeout_s=min(timeout_s, VERSION_TIMEOUT_S))
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        # the child stops retrying busy registers a little before our deadline, to say why
        in_use_until = deadline - min(1.0, 0.25 * timeout_s)
        proc = ctx.Process(target=_worker_main, args=(self.host, self.frequency_hz, child, True, in_use_until),
                           name=f"ur-rtde-{self.host}", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        try:
            left = deadline - time.monotonic()
            if not parent.poll(max(0.0, left)):
                raise DriverTimeout(f"UR {self.host}: ur_rtde did not connect within {timeout_s:g} s")
            try:
                status, detail = parent.recv()
            except (EOFError, OSError) as e:
                raise DriverConnectionError(f"UR {self.host}: the ur_rtde process ended while connecting "
                                            f"(exit code {proc.exitcode})") from e
            if status != "ok":
                raise DriverConnectionError(f"UR {self.host}: ur_rtde could not connect: {detail}")
            self._lost = None
            self._last_ts = None
            if self._configured_tcp is None:
                off = self._request("tcp_offset", timeout_s=max(0.5, deadline - time.monotonic()))
                if len(off) != 6:
                    raise DeviceStateError(f"UR {self.host}: could not read the TCP offset (is the control "
                                           "script running?); pass tcp_offset_T")
                self.T_flange_tcp = T_from_ur_pose(off)
            else:
                self.T_flange_tcp = self._configured_tcp
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop streaming and end the child, which closes its RTDE, dashboard and script
        connections. Idempotent. (The child is terminated rather than asked to call ur_rtde's
        disconnect(), which sleeps 0.5 s and could block on a dead link; the controller sees
        the same closed sockets either way, and the control script keeps running as it does
        after disconnect().)"""
        self.stop_stream()
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if proc is not None:
            proc.terminate()
            proc.join(timeout=1.0)
            if proc.is_alive():
                proc.kill()  # a child stuck inside ur_rtde ignores nothing this way
                proc.join(timeout=2.0)
        if conn is not None:
            conn.close()
        self._lost = "not connected"

    def _link_lost(self, reason: str) -> DriverConnectionError:
        self._lost = reason
        if self._proc is not None:
            # End the child now (close() reaps it): left alone, ur_rtde's own thread would
            # reconnect when the controller is back and hold the input registers (and that
            # reconnect is what crashes on PolyScope X).
            self._proc.terminate()
        return DriverConnectionError(f"UR {self.host}: {reason}")

    def _request(self, op: str, *args, timeout_s: float = REQUEST_TIMEOUT_S):
        if self._conn is None or self._lost is not None:
            raise DriverConnectionError(f"UR {self.host}: {self._lost or 'not connected'}")
        with self._req_lock:
            try:
                self._conn.send((op, *args))
                if not self._conn.poll(timeout_s):
                    raise self._link_lost(f"ur_rtde did not answer {op!r} within {timeout_s:g} s")
                status, res = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError) as e:
                raise self._link_lost("the ur_rtde process ended (link lost or crashed)") from e
        if status != "ok":
            raise DriverError(f"UR {self.host}: {op} failed: {res}")
        return res

    # ------------------------------------------------------------------ reading

    def _fresh_sample(self, window_s: float) -> dict:
        """A sample whose controller timestamp is known to be live: newer than the last one
        seen, with an advance observed less than ``stale_after_s`` ago; otherwise it waits up to
        ``window_s`` to see the timestamp advance. Raises if the link is down or the stamp stands
        still (ur_rtde would hand back its last, stale values)."""
        s = self._request("sample")
        now = time.monotonic()
        if not s["r_connected"]:
            raise self._link_lost("RTDE receive link lost (isConnected() is False)")
        if self._last_ts is not None and s["ts"] > self._last_ts and now - self._last_adv_host <= self.stale_after_s:
            self._last_ts, self._last_adv_host = s["ts"], now
            return s
        ref, t_call = s["ts"], now
        while True:
            time.sleep(0.001)
            s = self._request("sample")
            now = time.monotonic()
            if not s["r_connected"]:
                raise self._link_lost("RTDE receive link lost (isConnected() is False)")
            if s["ts"] > ref:
                self._last_ts, self._last_adv_host = s["ts"], now
                return s
            if now - t_call > window_s:
                raise DriverTimeout(f"UR {self.host}: controller timestamp {s['ts']:.3f} s has not advanced for "
                                    f"{now - t_call:.2f} s (stale stream, link stalled?)")

    def _flange(self, tcp_pose) -> np.ndarray:
        return T_from_ur_pose(tcp_pose) @ inv_T(self.T_flange_tcp)

    def pose(self, timeout_s: float | None = None) -> StampedPose:
        """The current flange pose (4, 4, mm) with host and RTDE stamps; never a stale one."""
        s = self._fresh_sample(self.stale_after_s if timeout_s is None else float(timeout_s))
        return StampedPose(self._flange(s["pose"]), s["host_t"], s["ts"])

    def state(self) -> RobotState:
        if self._lost is not None:
            return RobotState(False, False, False, fault=None if self._lost == "not connected" else self._lost,
                              mode="DISCONNECTED")
        try:
            s = self._fresh_sample(self.stale_after_s)
        except DriverError as e:
            return RobotState(False, False, False, fault=str(e), mode="DISCONNECTED")
        return self._state_of(s)

    @staticmethod
    def _state_of(s: dict) -> RobotState:
        fault = SAFETY_FAULTS.get(s["safety_mode"])
        if fault is None and s["safety_mode"] != SAFETY_NORMAL:
            fault = f"safety mode {s['safety_mode']}"
        armed = (s["robot_mode"] == ROBOT_MODE_RUNNING and s["safety_mode"] == SAFETY_NORMAL
                 and s["program_running"] and s["c_connected"])
        v = np.asarray(s["speed"])
        moving = bool(np.linalg.norm(v[:3]) > SETTLE_SPEED_M_S or np.linalg.norm(v[3:]) > SETTLE_ROT_RAD_S)
        return RobotState(True, bool(armed), moving, fault=fault, mode=ROBOT_MODE_NAMES.get(s["robot_mode"], str(s["robot_mode"])))

    # ------------------------------------------------------------------ arming

    def dashboard(self, command: str, timeout_s: float = 2.5) -> str:
        """One dashboard-server command (port 29999, a line each way); the reply line."""
        try:
            with socket.create_connection((self.host, DASHBOARD_PORT), timeout=timeout_s) as sock:
                f = sock.makefile("rwb")
                f.readline()  # the welcome line
                f.write((command + "\n").encode())
                f.flush()
                reply = f.readline()
        except OSError as e:
            raise DriverConnectionError(f"UR {self.host}: dashboard {command!r}: {e}") from e
        if not reply:
            raise DriverConnectionError(f"UR {self.host}: dashboard closed the connection on {command!r}")
        return reply.decode(errors="replace").strip()

    def arm(self, timeout_s: float = 15.0) -> RobotState:
        """Power on and release the brakes over the dashboard if the arm is off, and (re)start
        the ur_rtde control script by connecting again if it is not running. A protective or
        emergency stop is not cleared here: that is the operator's decision, at the pendant."""
        if self._lost is not None:
            self.connect()
        st = self.state()
        if st.armed:
            return st
        if st.fault:
            raise DeviceStateError(f"UR {self.host}: {st.fault}: clear it at the pendant, then arm again")
        deadline = time.monotonic() + timeout_s
        s = self._request("sample")
        if s["robot_mode"] != ROBOT_MODE_RUNNING:
            for command in ("power on", "brake release"):
                self.dashboard(command)
            while self._request("sample")["robot_mode"] != ROBOT_MODE_RUNNING:
                if time.monotonic() > deadline:
                    raise DriverTimeout(f"UR {self.host}: the arm did not reach RUNNING within {timeout_s:g} s "
                                        f"after power on and brake release")
                time.sleep(0.05)
        if not self._request("sample")["program_running"]:
            # ur_rtde uploads its control script when it connects; a fresh connection restarts it.
            self.connect(max(1.0, deadline - time.monotonic()))
        return self.state()

    # ------------------------------------------------------------------ motion

    def stop(self) -> None:
        """stopL at 2 m/s^2 (waits until the controller has stopped)."""
        self._stops += 1
        self._request("stopL", 2.0, timeout_s=3.0)

    def _move_to(self, T_base_tool, speed_mm_s: float, timeout_s: float) -> StampedPose:
        T_target = np.asarray(T_base_tool, dtype=float)
        target = T_to_ur_pose(T_target @ self.T_flange_tcp)
        deadline = time.monotonic() + timeout_s
        stops = self._stops
        ok = self._request("moveL", target, speed_mm_s / 1000.0, self.accel_mm_s2 / 1000.0,
                           timeout_s=min(max(timeout_s, 0.2), 1.0))
        if not ok:
            raise self._refusal()
        seen_moving = False
        still = 0
        while True:
            try:
                s = self._fresh_sample(self.stale_after_s)
            except DriverTimeout as e:
                # Without a live stream the move cannot be supervised: that is a lost link.
                raise self._link_lost(f"RTDE stream went silent during a move ({e})") from e
            st = self._state_of(s)
            if st.fault:
                raise DeviceFault(f"UR {self.host}: move aborted: {st.fault}", code=s["safety_mode"])
            if not s["program_running"]:
                # The script stops at a protective stop too, and the fields of one sample are
                # read by separate ur_rtde calls: look again before blaming the target.
                fault = self._safety_fault_soon()
                if fault is not None:
                    raise DeviceFault(f"UR {self.host}: move aborted: {fault[0]}", code=fault[1])
                raise DeviceFault(f"UR {self.host}: move aborted: the control script stopped "
                                  f"(runtime state {s['runtime_state']}; unreachable target?)")
            T_now = self._flange(s["pose"])
            at_target = (np.linalg.norm(T_now[:3, 3] - T_target[:3, 3]) < 1e-3
                         and np.linalg.norm(T_now[:3, :3] - T_target[:3, :3]) < 1e-6)
            seen_moving |= st.moving
            still = still + 1 if not st.moving else 0
            # A still arm has settled once it moved, or is on target, or was stopped (a stop can
            # come before the controller began the move: then it never moves at all).
            if still >= SETTLE_SAMPLES and (seen_moving or at_target or self._stops != stops):
                miss_mm = float(np.linalg.norm(T_now[:3, 3] - T_target[:3, 3]))
                miss_deg = rotation_error_deg(T_now, T_target)
                if miss_mm > ARRIVAL_TOL_MM or miss_deg > ARRIVAL_TOL_DEG:
                    # Stopped on the way (stop(), stopL from elsewhere): not a landed move.
                    raise DeviceFault(f"UR {self.host}: move stopped {miss_mm:.2f} mm / {miss_deg:.3f} deg "
                                      "short of its target")
                return StampedPose(T_now, s["host_t"], s["ts"])
            if time.monotonic() > deadline:
                try:
                    self.stop()
                except DriverError:
                    pass  # the timeout is the error to report; a failed stop shows in state()
                raise DriverTimeout(f"UR {self.host}: move did not settle within {timeout_s:g} s")
            time.sleep(0.002)

    def _safety_fault_soon(self, window_s: float = 0.5) -> tuple[str, int] | None:
        """(fault text, safety mode) if a safety fault shows within ``window_s`` (generous: it only
        delays the report of a stopped script, and a busy host delays the sample that shows it)."""
        end = time.monotonic() + window_s
        while True:
            try:
                s = self._fresh_sample(self.stale_after_s)
            except DriverError:
                return None
            st = self._state_of(s)
            if st.fault:
                return st.fault, s["safety_mode"]
            if time.monotonic() > end:
                return None
            time.sleep(0.005)

    def _refusal(self) -> DriverError:
        try:
            s = self._fresh_sample(self.stale_after_s)
        except DriverError as e:
            return e
        st = self._state_of(s)
        if st.fault:
            return DeviceFault(f"UR {self.host}: moveL refused: {st.fault}", code=s["safety_mode"])
        if not s["program_running"]:
            # A protective stop during the call stops the script too, and may show a sample later.
            fault = self._safety_fault_soon()
            if fault is not None:
                return DeviceFault(f"UR {self.host}: moveL refused: {fault[0]}", code=fault[1])
            return DeviceFault(f"UR {self.host}: moveL failed: the control script is not running "
                               f"(runtime state {s['runtime_state']}; unreachable target?)")
        return DeviceFault(f"UR {self.host}: moveL returned False")

    # ------------------------------------------------------------------ stream

    def start_stream(self, timeout_s: float | None = None) -> None:
        """Every RTDE package of the controller goes into :attr:`poses` as a StampedPose of the
        flange, in order, until stop_stream(): read on an RTDE connection of the stream's own
        (drivers/ur/stream.py: ur_rtde's receive interface keeps only the latest package, which
        a busy PC loses). Raises what the controller refused, within ``timeout_s`` (2 s)."""
        if self._stream is not None:
            return
        if self._conn is None or self._lost is not None:
            raise DriverConnectionError(f"UR {self.host}: {self._lost or 'not connected'}")
        T_inv = inv_T(self.T_flange_tcp)
        clock = ControllerClock()  # RTDE timestamp: s since controller start, no wrap
        wall_minus_mono = time.time() - time.monotonic()
        last = [-math.inf]
        held: list | None = []  # the first STREAM_WARMUP_S of packages, until the map has seen them

        def emit(ts: float, host_mono: float, pose: list) -> None:
            self.poses.put(StampedPose(T_from_ur_pose(pose) @ T_inv, host_mono + wall_minus_mono, ts,
                                       clock.to_host(ts)))

        def on_package(ts: float, host_mono: float, pose: list) -> None:
            nonlocal held
            if not ts > last[0]:
                return
            last[0] = ts
            clock.update(ts, host_mono)
            if held is None:
                emit(ts, host_mono, pose)
                return
            held.append((ts, host_mono, pose))
            if ts - held[0][0] >= STREAM_WARMUP_S:
                # The first packages come in one late chunk (those sent while the reader
                # started), so their arrival times overstate the delay until a prompt one is
                # seen: mapped before it, they would be stamped late, and later poses earlier.
                for item in held:
                    emit(*item)
                held = None

        stream = RtdePoseStream(self.host, on_package, port=RTDE_PORT, frequency_hz=self.frequency_hz)
        stream.start(2.0 if timeout_s is None else float(timeout_s))
        self._stream = stream

    def stop_stream(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.stop()
