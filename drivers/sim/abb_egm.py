"""The EGM side of the fake ABB controller (drivers/sim/abb_controller.py): builds ``abb.egm.EgmRobot``
messages and sends them over UDP, as a controller running ``EGMStreamStart`` does.

The controller initiates: it sends EgmRobot datagrams to the configured sensor address (the
PC) and reads the EgmSensor replies arriving on the same socket. This fake counts the replies
and does not act on them (it streams poses; it is not position-guided by EGM).
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
from google.protobuf.message import DecodeError

from cellcal.geometry import T_to_abb
from drivers.abb import egm_pb2

__all__ = ["EgmSender", "build_egm_robot"]

U32 = 1 << 32


def _fill_pose(pose, T: np.ndarray) -> None:
    trans, q = T_to_abb(T)
    pose.pos.x, pose.pos.y, pose.pos.z = trans
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = q


def _fill_clock(clock, unix_s: float) -> None:
    sec = int(unix_s)
    clock.sec = sec
    clock.usec = round((unix_s - sec) * 1e6) % 1_000_000


def build_egm_robot(seqno: int, tm_ms: int, T_feedback: np.ndarray, joints_feedback_deg: np.ndarray,
                    T_planned: np.ndarray, joints_planned_deg: np.ndarray, *, unix_s: float,
                    motors_on: bool, rapid_running: bool, move_index: int,
                    utilization: float) -> egm_pb2.EgmRobot:
    """One EgmRobot. Poses (4, 4): flange in the base frame, mm; joints (6,) deg; ``tm_ms``:
    controller clock, ms (u32); ``unix_s``: the wall-clock time stamped into feedBack/planned."""
    m = egm_pb2.EgmRobot()
    m.header.seqno = seqno % U32
    m.header.tm = tm_ms % U32
    m.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
    m.feedBack.joints.joints.extend(float(j) for j in joints_feedback_deg)
    _fill_pose(m.feedBack.cartesian, T_feedback)
    _fill_clock(m.feedBack.time, unix_s)
    m.planned.joints.joints.extend(float(j) for j in joints_planned_deg)
    _fill_pose(m.planned.cartesian, T_planned)
    _fill_clock(m.planned.time, unix_s)
    m.motorState.state = (egm_pb2.EgmMotorState.MOTORS_ON if motors_on else egm_pb2.EgmMotorState.MOTORS_OFF)
    # The fake streams (EGMStreamStart); no EGM position guidance runs, so MCI is stopped.
    m.mciState.state = egm_pb2.EgmMCIState.MCI_STOPPED
    m.mciConvergenceMet = False
    m.rapidExecState.state = (egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING if rapid_running
                              else egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED)
    m.moveIndex = move_index % U32
    m.utilizationRate = float(utilization)
    return m


class EgmSender:
    """UDP socket of the controller's EGM UdpUc device: sends to ``(host, port)``, counts the
    EgmSensor replies. ``send`` never raises on a network error (the PC may not listen yet)."""

    def __init__(self, host: str, port: int, bind_host: str = "127.0.0.1"):
        self.target = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_host, 0))
        self.sock.setblocking(False)
        self.seqno = 0
        self.sent = 0
        self.send_errors = 0
        self.received = 0
        self.bad_replies = 0
        self.last_reply: egm_pb2.EgmSensor | None = None
        self.t0 = time.monotonic()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def tm_ms(self, t_mono: float | None = None) -> int:
        """The controller clock (ms, u32) at monotonic ``t_mono`` s (default now)."""
        return self.sample(t_mono)[0]

    def sample(self, t_mono: float | None = None) -> tuple[int, float]:
        """(tm, its instant): the controller clock's last millisecond tick at or before monotonic
        ``t_mono`` s (default now), as u32 ms, and the monotonic time of that tick, s. A controller
        measures the pose it sends at the tick its header.tm names, so the fake reads the arm's
        pose at that instant, not at ``t_mono`` (up to 1 ms later)."""
        t = time.monotonic() if t_mono is None else t_mono
        ticks = math.floor((t - self.t0) * 1000.0)
        return ticks % U32, self.t0 + ticks / 1000.0

    def send(self, msg: egm_pb2.EgmRobot) -> None:
        try:
            self.sock.sendto(msg.SerializeToString(), self.target)
            self.sent += 1
        except OSError:
            self.send_errors += 1

    def next_seqno(self) -> int:
        self.seqno = (self.seqno + 1) % U32
        return self.seqno

    def drain_replies(self) -> int:
        """Read every pending EgmSensor reply; returns how many arrived."""
        n = 0
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                # An ICMP port unreachable from an earlier send surfaces here on Linux.
                return n
            msg = egm_pb2.EgmSensor()
            try:
                msg.ParseFromString(data)
            except DecodeError:  # a reply we cannot parse is only counted
                self.bad_replies += 1
                continue
            self.last_reply = msg
            self.received += 1
            n += 1

    def close(self) -> None:
        self.sock.close()
