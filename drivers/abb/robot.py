"""AbbRobot: the Robot interface on an ABB controller, over RWS (commands, state, poses) and EGM
(the pose stream).

Motion follows THE ABB MOTION CONTRACT (deploy/abb/CellCal.mod, docs/protocols/robots.md C): the RAPID
module ``CellCal`` in task ``T_ROB1`` loops ``WaitUntil cc_seq <> cc_done``, then ``MoveL
cc_target, v, fine, tool\\WObj; WaitRob \\InPos`` and sets ``cc_done := cc_seq`` with
``cc_status`` 0 or the RAPID ERRNO of a failed move (``cc_msg`` its text). The driver writes
``cc_target``, ``cc_speed``, then ``cc_seq := cc_done + 1`` and polls ``cc_done`` (with the
controller state and RAPID execution state) every ``poll_s``.

Frames: what enters and leaves the driver is always the FLANGE pose T_base_tool. Poses are
read with ``tool=tool0`` in the ``Base`` coordinate system: the flange, no conversion. Moves
are commanded with the configured ``tool`` and ``wobj`` (written to cc_tool / cc_wobj at
connect), so the controller's speed applies to its TCP: the driver reads the tooldata
(T_flange_tcp, its ``tframe``) and wobjdata (T_world_wobj = uframe @ oframe) over RWS before
each move and writes ``cc_target = inv(T_world_wobj) @ T_base_tool @ T_flange_tcp``; with
tool0 / wobj0 both are the identity and nothing is read. The driver assumes world = base (the
default of a single-robot cell). A stationary tool (robhold TRUE wobj / FALSE tool) is refused.
After each move the settled flange pose read back must be within ``landing_tolerance_mm/_deg``
of the target, which also checks the conversion against the controller end to end.

Link loss: every RWS request has ``request_timeout_s`` (0.5 s); during a move any failed request
or an EGM stream silent for ``link_timeout_s`` ends the move with DriverConnectionError, well
inside 1 s. :meth:`connect` again after the controller came back builds a fresh session.

Pose stream: with ``egm_port`` set, an :class:`EgmReceiver` on that UDP port (the controller's
EGM streaming target) feeds :attr:`poses`; without it, a thread polls the robtarget over RWS at
about 20 Hz (no controller stamp: ``controller_stamp_s`` is None).

Without EGM no pose carries the time the controller measured it; :meth:`bracketed_pose` gives
what RWS can say: the position read and the host times its request left and its reply came back
(the controller read it in between). A sweep times its planned MoveLs by them
(cellcal/motionfit.py).
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from cellcal.geometry import inv_T, rotation_error_deg, translation_error_mm
from drivers.abb.egm import EgmReceiver
from drivers.abb.rapid import (
    parse_num,
    parse_robtarget,
    parse_string,
    parse_tooldata,
    parse_wobjdata,
    quote_string,
    robtarget_literal,
)
from drivers.abb.rws import RwsClient
from drivers.base import Robot, RobotState, StampedPose
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
)

__all__ = ["FAULT_CTRLSTATES", "AbbRobot", "BracketedPose"]

#: Controller states that are a fault (motion impossible until someone acts).
FAULT_CTRLSTATES = {
    "guardstop": "protective stop (guard stop)",
    "emergencystop": "emergency stop",
    "emergencystopreset": "emergency stop released, motors off until reset",
    "sysfail": "system failure",
}

#: Variables of the motion contract the driver needs in the module.
CONTRACT_SYMBOLS = ("cc_target", "cc_speed", "cc_seq", "cc_done", "cc_status", "cc_msg", "cc_tool", "cc_wobj")

_RWS_POLL_STREAM_S = 0.05


@dataclass(frozen=True)
class BracketedPose:
    """A pose read over RWS and when it was read: T_base_tool (4, 4) flange in base, mm; the
    controller read it at some instant in [sent_s, received_s] (host wall clock, s: the
    monotonic clock read just before the request and just after the reply, plus the wall offset
    read when the driver was made, as the other drivers map their clocks)."""

    T_base_tool: np.ndarray
    sent_s: float
    received_s: float


class AbbRobot(Robot):
    """An ABB robot driven through the CellCal RAPID module.

    ``host``: controller address; ``limits``: cellcal.limits.MotionLimits; ``rws_port``,
    ``rws_version`` (1: IRC5 HTTP digest, 2: OmniCore HTTPS basic), ``scheme`` (default http for
    1, https for 2); ``username``/``password`` (RWS user); ``tool``/``wobj``: the tooldata and
    wobjdata the moves use (poses in and out stay the flange in base, see the module doc); ``task``/``module`` where CellCal.mod
    lives; ``egm_port``: local UDP port of the EGM stream (None: RWS polling); ``poll_s``: move
    handshake polling period, s; ``link_timeout_s``: EGM silence that counts as link loss, s;
    ``request_timeout_s``: limit of each RWS request, s; ``landing_tolerance_mm``/``_deg``: how far
    the settled pose may be from the target before the move counts as failed; ``verify``: TLS
    certificate check for RWS 2.0 (False: accept the controller's self-signed one, or a CA
    bundle path); ``transport``: an httpx transport for
    RWS instead of the network (tests).
    """

    def __init__(self, host: str, limits, *, rws_port: int = 80, rws_version: int = 1, scheme: str | None = None,
                 username: str = "Default User", password: str = "robotics", tool: str = "tool0",
                 wobj: str = "wobj0", task: str = "T_ROB1", module: str = "CellCal", egm_port: int | None = None,
                 egm_host: str = "0.0.0.0", poll_s: float = 0.02, link_timeout_s: float = 0.8,
                 request_timeout_s: float = 0.5, landing_tolerance_mm: float = 1.0,
                 landing_tolerance_deg: float = 0.1, verify=False, transport=None):
        super().__init__(limits)
        for what, name in (("tool", tool), ("wobj", wobj)):
            if not (isinstance(name, str) and re.fullmatch(r"[A-Za-z]\w{0,31}", name)):
                raise ValueError(f"ABB {what} name {name!r} is not a RAPID identifier")
        if rws_version not in (1, 2):
            raise ValueError(f"rws_version {rws_version!r} must be 1 or 2")
        self.host = host
        self.rws_version = rws_version
        scheme = scheme or ("http" if rws_version == 1 else "https")
        self.base_url = f"{scheme}://{host}:{int(rws_port)}"
        self.username, self.password = username, password
        self.tool, self.wobj, self.task, self.module = tool, wobj, task, module
        self.egm_port, self.egm_host = egm_port, egm_host
        self.poll_s = float(poll_s)
        self.link_timeout_s = float(link_timeout_s)
        self.request_timeout_s = float(request_timeout_s)
        self._transport = transport
        self._verify = verify
        self.landing_tolerance_mm = float(landing_tolerance_mm)
        self.landing_tolerance_deg = float(landing_tolerance_deg)
        self.rws: RwsClient | None = None
        self.egm: EgmReceiver | None = None
        self._connected = False
        self._moving = False
        self._wall_minus_mono = time.time() - time.monotonic()
        self._poller: threading.Thread | None = None
        self._poller_stop = threading.Event()
        #: Why the last state() said not armed (empty when armed).
        self.not_armed_reasons: list[str] = []

    # --- link --------------------------------------------------------------------------------

    def _client(self) -> RwsClient:
        if not self._connected or self.rws is None:
            raise DeviceStateError(f"ABB robot {self.base_url} is not connected (call connect())")
        return self.rws

    def _read(self, name: str) -> str:
        return self._client().read_symbol(self.task, self.module, name)

    def _write(self, name: str, literal: str) -> None:
        self._client().write_symbol(self.task, self.module, name, literal)

    def _read_num(self, name: str) -> float:
        return parse_num(self._read(name))

    def connect(self, timeout_s: float | None = None) -> None:
        """Log in over RWS (the first request answers the digest challenge), check that the
        CellCal module with every contract variable is loaded, and make it work on the flange.
        DeviceStateError "CellCal.mod not loaded in T_ROB1" if a variable is missing;
        DriverConnectionError/DriverTimeout if the controller does not answer (each request
        within request_timeout_s, the whole connect within ``timeout_s``, default 5 s). Calling it
        again (after a lost link) starts a fresh session."""
        self._close_links(logout=True)
        self.rws = RwsClient(self.base_url, version=self.rws_version, username=self.username,
                             password=self.password, timeout_s=self.request_timeout_s,
                             verify=self._verify, transport=self._transport)
        self._connected = True
        limit = 5.0 if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + limit
        try:
            for name in CONTRACT_SYMBOLS:
                if time.monotonic() > deadline:
                    raise DriverTimeout(f"ABB {self.base_url}: connect took longer than {limit:g} s")
                try:
                    self._read(name)
                except DeviceFault as exc:
                    raise DeviceStateError(
                        f"{self.module}.mod not loaded in {self.task} on {self.base_url}: "
                        f"RAPID variable {self.module}/{name} not found ({exc})"
                    ) from exc
            self._frames()  # the configured tool and wobj exist and are robot-held / fixed
            for name, want in (("cc_tool", self.tool), ("cc_wobj", self.wobj)):
                if parse_string(self._read(name)) != want:
                    self._write(name, quote_string(want))
        except BaseException:
            self._close_links()
            raise

    def _close_links(self, logout: bool = False) -> None:
        self._connected = False
        if self.rws is not None:
            if logout:
                # A session that outlived a stall would count against the controller's limit.
                try:
                    self.rws.request("GET", "/logout", timeout_s=0.2)
                except DriverError:
                    pass
            self.rws.close()
            self.rws = None

    def close(self) -> None:
        """Stop the stream, stop RAPID if a move is under way, log out, close. Idempotent."""
        self.stop_stream()
        if self.rws is not None and self._connected:
            try:
                if self._moving:
                    self.rws.stop_rapid()
                self.rws.logout()
            except DriverError:
                pass  # the link may already be gone; closing must still succeed
        self._close_links()

    # --- state -------------------------------------------------------------------------------

    def state(self) -> RobotState:
        """Connected; armed = motors on, opmode AUTO, RAPID running, no fault (the reasons when
        not armed are in :attr:`not_armed_reasons`); fault = a fault controller state or the
        last move's cc_status != 0 (cleared by :meth:`clear_fault`); mode = the opmode. A link
        that does not answer gives connected=False with fault "link lost: ..." (not raised)."""
        if not self._connected:
            self.not_armed_reasons = ["not connected"]
            return RobotState(False, False, False, None, "")
        rws = self._client()
        try:
            ctrl = rws.controller_state()
            mode = rws.operation_mode()
            execstate, _cycle = rws.execution_state()
            status = int(self._read_num("cc_status"))
            msg = parse_string(self._read("cc_msg")) if status != 0 else ""
        except (DriverConnectionError, DriverTimeout) as exc:
            # Reported, not raised: the caller asked what the robot is doing, and "unreachable" is
            # the answer. connect() again once it answers.
            self.not_armed_reasons = [f"link lost: {exc}"]
            return RobotState(False, False, self._moving, f"link lost: {exc}", "")
        faults = []
        if ctrl in FAULT_CTRLSTATES:
            faults.append(f"controller state {ctrl}: {FAULT_CTRLSTATES[ctrl]}")
        if status != 0:
            faults.append(f"last move failed with RAPID ERRNO {status}: {msg}")
        reasons = []
        if ctrl != "motoron":
            reasons.append(f"motors are not on (controller state {ctrl})")
        if mode != "AUTO":
            reasons.append(f"operating mode is {mode}, not AUTO")
        if execstate != "running":
            reasons.append(f"RAPID is {execstate} (startable with start_rapid())" if ctrl == "motoron" and mode == "AUTO"
                           else f"RAPID is {execstate}")
        reasons.extend(faults)
        self.not_armed_reasons = reasons
        return RobotState(True, not reasons, self._moving, "; ".join(faults) or None, mode)

    def clear_fault(self) -> None:
        """Acknowledge a failed move: cc_status := 0, cc_msg := "" (the controller state faults
        are cleared on the controller, not here)."""
        self._write("cc_status", "0")
        self._write("cc_msg", quote_string(""))

    def arm(self) -> RobotState:
        """Switch the motors on and, if RAPID is stopped, reset the program pointer to main and
        start it (AUTO mode only); returns the state."""
        rws = self._client()
        if rws.controller_state() == "motoroff":
            rws.set_motors(True)
        if rws.execution_state()[0] != "running":
            # From main: its first statement cc_done := cc_seq drops an interrupted command, so a
            # restart never resumes an old move the caller has given up on.
            rws.reset_pp()
            rws.start_rapid()
        return self.state()

    def pose(self, timeout_s: float | None = None) -> StampedPose:
        """The flange pose read over RWS now (tool0, Base coordinates, mm)."""
        rt = self._client().robtarget("tool0", "wobj0", coordinate="Base")
        return StampedPose(rt.T, time.time(), None)

    def bracketed_pose(self) -> BracketedPose:
        """The flange pose read over RWS now (tool0, Base coordinates, mm) with the host times
        its request was sent and its reply arrived (BracketedPose); what pose() raises."""
        rws = self._client()
        sent = time.monotonic()
        rt = rws.robtarget("tool0", "wobj0", coordinate="Base")
        received = time.monotonic()
        return BracketedPose(rt.T, sent + self._wall_minus_mono, received + self._wall_minus_mono)

    def joints_deg(self) -> np.ndarray:
        """(6,) axis angles, deg."""
        return self._client().jointtarget()

    def stop(self) -> None:
        """Stop RAPID execution now (stopmode stop: the arm stops on its path). Motion needs
        start_rapid()/arm() again afterwards."""
        self._client().stop_rapid("stop")

    # --- motion ------------------------------------------------------------------------------

    def _move_to(self, T_base_tool, speed_mm_s: float, timeout_s: float) -> StampedPose:
        rws = self._client()
        deadline = time.monotonic() + timeout_s
        self._moving = True
        try:
            try:
                config = rws.robtarget("tool0", "wobj0", coordinate="Base").config
                done = int(self._read_num("cc_done"))
                pending = int(self._read_num("cc_seq"))
                if pending != done:
                    raise DeviceStateError(
                        f"ABB {self.base_url}: RAPID is still busy with command cc_seq {pending} (cc_done {done}); "
                        "wait for it, or stop() and arm() (which resets the program pointer)"
                    )
                literal = self.target_literal(T_base_tool, config)
                self._write("cc_target", literal)
                self._write("cc_speed", f"{float(speed_mm_s):.3f}")  # fixed point: no exponent for RAPID
                seq = done + 1
                self._write("cc_seq", str(seq))
            except (DriverConnectionError, DriverTimeout) as exc:
                raise DriverConnectionError(f"ABB {self.base_url}: link lost while sending the move: {exc}") from exc
            self._wait_done(seq, deadline, timeout_s)
            status = int(self._read_num("cc_status"))
            if status != 0:
                msg = parse_string(self._read("cc_msg"))
                raise DeviceFault(f"ABB move {seq} failed: RAPID ERRNO {status}: {msg}", status)
            settled = self.pose()
            self._check_landed(seq, settled.T_base_tool, np.asarray(T_base_tool, dtype=float))
            return settled
        finally:
            self._moving = False

    def _frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_flange_tcp, T_base_wobj), (4, 4) mm, of the configured tool and wobj as the
        controller holds them now (identity for tool0 / wobj0, without a request)."""
        rws = self._client()
        T_flange_tcp = np.eye(4)
        T_base_wobj = np.eye(4)
        try:
            if self.tool != "tool0":
                robhold, T_flange_tcp = parse_tooldata(rws.read_symbol(self.task, "", self.tool))
                if not robhold:
                    raise DeviceStateError(f"ABB tool {self.tool} is a stationary tool (robhold FALSE): not supported")
            if self.wobj != "wobj0":
                robhold, T_base_wobj = parse_wobjdata(rws.read_symbol(self.task, "", self.wobj))
                if robhold:
                    raise DeviceStateError(f"ABB work object {self.wobj} is held by the robot (robhold TRUE): not supported")
        except DeviceFault as exc:
            raise DeviceStateError(f"ABB {self.base_url}: tool {self.tool!r} / work object {self.wobj!r} not readable "
                                   f"as task-global PERS data in {self.task}: {exc}") from exc
        return T_flange_tcp, T_base_wobj

    def target_literal(self, T_base_tool, config=(0, 0, 0, 0)) -> str:
        """The cc_target literal for flange pose T_base_tool ((4, 4) mm): the configured
        tool's TCP in the configured work object."""
        T_flange_tcp, T_base_wobj = self._frames()
        return robtarget_literal(inv_T(T_base_wobj) @ np.asarray(T_base_tool, dtype=float) @ T_flange_tcp, config)

    def _check_landed(self, seq: int, T_got: np.ndarray, T_want: np.ndarray) -> None:
        """A settled pose far from the target means the controller did something else (e.g. it
        resumed an older, interrupted move): never report that as success."""
        d_mm = translation_error_mm(T_got, T_want)
        d_deg = rotation_error_deg(T_got[:3, :3], T_want[:3, :3])
        if d_mm > self.landing_tolerance_mm or d_deg > self.landing_tolerance_deg:
            raise DeviceFault(f"ABB move {seq} settled {d_mm:.3f} mm / {d_deg:.4f} deg from its target "
                              f"(tolerance {self.landing_tolerance_mm:g} mm / {self.landing_tolerance_deg:g} deg)")

    def pending(self) -> bool:
        """True while RAPID has a command it has not finished (cc_seq != cc_done)."""
        return int(self._read_num("cc_seq")) != int(self._read_num("cc_done"))

    def _wait_done(self, seq: int, deadline: float, timeout_s: float) -> None:
        rws = self._client()
        polls = 0
        while True:
            try:
                if int(self._read_num("cc_done")) == seq:
                    return
                polls += 1
                if polls % 5 == 0:
                    ctrl = rws.controller_state()
                    if ctrl in FAULT_CTRLSTATES:
                        raise DeviceFault(f"ABB move {seq} interrupted: controller state {ctrl} "
                                          f"({FAULT_CTRLSTATES[ctrl]})")
                    execstate, _ = rws.execution_state()
                    if execstate != "running" and int(self._read_num("cc_done")) != seq:
                        raise DeviceStateError(f"ABB move {seq} interrupted: RAPID execution is {execstate}")
            except (DriverConnectionError, DriverTimeout) as exc:
                raise DriverConnectionError(f"ABB {self.base_url}: link lost during move {seq}: {exc}") from exc
            if self.egm is not None and self.egm.received and self.egm.last_age_s() > self.link_timeout_s:
                raise DriverConnectionError(f"ABB {self.base_url}: EGM stream on UDP {self.egm.port} silent for "
                                            f"{self.egm.last_age_s():.2f} s during move {seq}")
            if time.monotonic() > deadline:
                try:
                    rws.stop_rapid("stop")
                except DriverError:
                    pass
                raise DriverTimeout(f"ABB move {seq} did not settle within {timeout_s:g} s (RAPID stopped)")
            time.sleep(self.poll_s)

    # --- pose stream -------------------------------------------------------------------------

    def start_stream(self, timeout_s: float | None = None) -> None:
        """EGM (egm_port set): bind the UDP port and wait up to ``timeout_s`` (1 s) for the first
        datagram, DriverTimeout if none. Otherwise poll the robtarget over RWS at ~20 Hz."""
        self._client()
        if self.egm_port is not None:
            if self.egm is None:
                self.egm = EgmReceiver(self.egm_port, self.egm_host, buffer=self.poses).start()
            try:
                self.egm.wait_first(timeout_s or 1.0)
            except DriverTimeout:
                self.stop_stream()
                raise
            return
        if self._poller is None:
            self._poller_stop.clear()
            self._poller = threading.Thread(target=self._poll_stream, name="abb-rws-pose-poll", daemon=True)
            self._poller.start()

    def _poll_stream(self) -> None:
        while not self._poller_stop.is_set():
            try:
                self.poses.put(self.pose())
            except DriverError:
                pass  # a gap in the stream; pose() and moves report the link themselves
            self._poller_stop.wait(_RWS_POLL_STREAM_S)

    def stop_stream(self) -> None:
        """Stop the EGM receiver or the RWS poller. Idempotent."""
        if self.egm is not None:
            self.egm.stop()
            self.egm = None
        if self._poller is not None:
            self._poller_stop.set()
            self._poller.join(timeout=1.0)
            self._poller = None

    def target(self) -> np.ndarray:
        """(4, 4) cc_target as the controller holds it (configured tool in the configured work
        object), mm."""
        return parse_robtarget(self._read("cc_target"))[0]
