"""ABB Externally Guided Motion (EGM) receiver: the controller's pose stream over UDP.

The controller sends one ``abb.egm.EgmRobot`` protobuf datagram per EGM cycle (up to 250 Hz) to
a configured PC port; the PC never has to answer for streaming (``EGMStreamStart``). The
receiver parses each datagram with the generated ``drivers.abb.egm_pb2`` (never by hand) and
puts an :class:`EgmPose` (a StampedPose plus the EGM sequence number and states) into a
:class:`drivers.base.ScanBuffer`. Bad datagrams are counted (``malformed``, the last
:class:`ProtocolError` kept in ``last_error``), not fatal; sequence-number gaps are counted.

Answering with ``EgmSensor`` corrections (``reply=True``) is for guided motion only: a
stop-and-scan cell must not steer the robot, so the default is to stay silent. When it does
answer, it echoes the feedback pose as the planned pose, i.e. "stay where you are".
"""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from dataclasses import dataclass

from google.protobuf.message import DecodeError

from cellcal.geometry import T_from_xyz_quat, T_to_xyz_quat
from drivers.abb import egm_pb2
from drivers.base import ScanBuffer, StampedPose
from drivers.clock import ControllerClock
from drivers.errors import DriverConnectionError, DriverTimeout, ProtocolError

__all__ = ["EgmPose", "EgmReceiver", "parse_egm_robot"]

_U32 = 1 << 32


@dataclass(frozen=True, eq=False)
class EgmPose(StampedPose):
    """A StampedPose from EGM: ``T_base_tool`` (4, 4) mm from feedBack.cartesian (the pose EGM
    is configured to report: flange for tool0), ``host_stamp_s`` host wall clock at receipt,
    ``controller_stamp_s`` = header.tm / 1000 (the controller's u32 millisecond clock: it wraps
    after ~49.7 days), plus ``seqno`` (u32), ``motors_on``, ``rapid_running`` (None if absent)."""

    seqno: int = 0
    motors_on: bool | None = None
    rapid_running: bool | None = None


def parse_egm_robot(data: bytes, host_stamp_s: float) -> EgmPose:
    """Parse one EgmRobot datagram. ProtocolError if it is not one or has no cartesian feedback."""
    msg = egm_pb2.EgmRobot()
    try:
        msg.ParseFromString(data)
    except (DecodeError, ValueError) as exc:
        raise ProtocolError(f"EGM datagram of {len(data)} bytes is not an EgmRobot message: {exc}") from exc
    if not (msg.HasField("feedBack") and msg.feedBack.HasField("cartesian")
            and msg.feedBack.cartesian.HasField("pos") and msg.feedBack.cartesian.HasField("orient")):
        raise ProtocolError(f"EGM datagram of {len(data)} bytes has no feedBack.cartesian pose")
    c = msg.feedBack.cartesian
    try:
        T = T_from_xyz_quat([c.pos.x, c.pos.y, c.pos.z], [c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3])
    except ValueError as exc:
        raise ProtocolError(f"EGM feedBack.cartesian: {exc}") from exc
    hdr = msg.header
    ctrl = hdr.tm / 1000.0 if hdr.HasField("tm") else None
    motors = None
    if msg.HasField("motorState"):
        motors = msg.motorState.state == egm_pb2.EgmMotorState.MOTORS_ON
    rapid = None
    if msg.HasField("rapidExecState"):
        rapid = msg.rapidExecState.state == egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    return EgmPose(T, host_stamp_s, ctrl, seqno=int(hdr.seqno), motors_on=motors, rapid_running=rapid)


class EgmReceiver:
    """Receive the EGM stream on UDP ``host:port`` (port 0: any free port, see :attr:`port`).

    ``buffer``: where the poses go (a new ScanBuffer of ``capacity`` if None). Counters:
    ``received`` (valid EgmRobot datagrams), ``malformed``, ``gaps`` (sequence discontinuities),
    ``missed`` (datagrams missing in those gaps). ``reply=True`` answers each datagram with an
    EgmSensor MSGTYPE_CORRECTION holding the feedback pose (off by default: do not steer).
    ``clock``: the host's monotonic clock, s (receipt times and :meth:`last_age_s`; tests pass
    their own).
    """

    def __init__(self, port: int, host: str = "0.0.0.0", *, buffer: ScanBuffer | None = None,
                 capacity: int = 4096, reply: bool = False, clock=time.monotonic):
        self.host = host
        self.port = int(port)
        self.buffer = buffer if buffer is not None else ScanBuffer(capacity)
        self.reply = bool(reply)
        self._now = clock
        self.received = 0
        self.malformed = 0
        self.gaps = 0
        self.missed = 0
        self.replies_sent = 0
        self.last_error: ProtocolError | None = None
        self.peer: tuple[str, int] | None = None
        self._latest: EgmPose | None = None
        self._last_mono: float | None = None
        self._last_seq: int | None = None
        self._clock = ControllerClock(wrap_ms_bits=32)  # header.tm: the controller's u32 ms clock
        self._reply_seq = 0
        self._lock = threading.Lock()
        self._got_first = threading.Event()
        self._stopping = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> EgmReceiver:
        """Bind the UDP socket and start the reader thread. DriverConnectionError if the port
        cannot be bound."""
        if self.running:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise DriverConnectionError(f"EGM: cannot bind UDP {self.host}:{self.port}: {exc}") from exc
        sock.settimeout(0.05)
        self.port = sock.getsockname()[1]
        self._sock = sock
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name=f"egm-rx-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the reader and close the socket. Idempotent; buffered poses stay readable."""
        self._stopping.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def wait_first(self, timeout_s: float) -> EgmPose:
        """The first pose, waiting at most ``timeout_s``; DriverTimeout naming the port if none."""
        if not self._got_first.wait(timeout_s):
            raise DriverTimeout(f"EGM: no EgmRobot datagram on UDP {self.host}:{self.port} within {timeout_s:g} s")
        return self.latest()

    def latest(self) -> EgmPose | None:
        """The newest pose received (None before the first)."""
        with self._lock:
            return self._latest

    def last_age_s(self) -> float:
        """Seconds since the last valid datagram (inf before the first): silence detection."""
        with self._lock:
            return float("inf") if self._last_mono is None else self._now() - self._last_mono

    def _run(self) -> None:
        sock = self._sock
        while not self._stopping.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                if self._stopping.is_set():
                    return
                time.sleep(0.01)
                continue
            self._handle(data, addr)

    def _handle(self, data: bytes, addr) -> None:
        recv_mono = self._now()
        try:
            pose = parse_egm_robot(data, time.time())
        except ProtocolError as exc:
            with self._lock:
                self.malformed += 1
                self.last_error = exc
            return
        with self._lock:
            if self._last_seq is not None:
                step = (pose.seqno - self._last_seq) % _U32
                if step != 1:
                    self.gaps += 1
                    # A step "backwards" (controller restarted EGM) is a gap with nothing missed.
                    if 1 < step < _U32 // 2:
                        self.missed += step - 1
            self._last_seq = pose.seqno
            if pose.controller_stamp_s is not None:
                tm = int(round(pose.controller_stamp_s * 1000.0))
                pose = dataclasses.replace(pose, measured_stamp_s=self._clock.update(tm, recv_mono))
            self.received += 1
            self._latest = pose
            self._last_mono = self._now()
            self.peer = addr
        self.buffer.put(pose)
        self._got_first.set()
        if self.reply:
            self._send_hold(pose, addr)

    def _send_hold(self, pose: EgmPose, addr) -> None:
        self._reply_seq = (self._reply_seq + 1) % _U32
        msg = egm_pb2.EgmSensor()
        msg.header.seqno = self._reply_seq
        msg.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
        xyz, q = T_to_xyz_quat(pose.T_base_tool)
        c = msg.planned.cartesian
        c.pos.x, c.pos.y, c.pos.z = (float(v) for v in xyz)
        c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = (float(v) for v in q)
        try:
            self._sock.sendto(msg.SerializeToString(), addr)
            self.replies_sent += 1
        except OSError:
            pass
