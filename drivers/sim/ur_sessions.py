"""The client connections of the UR fake (drivers/sim/ur_controller.py FakeUR): one session per
accepted connection, on the RTDE port (30004), the dashboard server (29999) and the script port
(30003). A session reads on a thread of its own and asks the controller for every answer; the
RTDE framing and payloads are drivers/ur/rtde.py's, the same code the UR driver uses.

The RTDE output stream keeps the controller's timing (docs/protocols/robots.md D.1): the state
is sampled on the control cycle and every n-th cycle is sent (:class:`CycleSchedule`), stamped
with that cycle's time on the controller clock.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

from drivers.errors import ProtocolError
from drivers.ur import rtde

if TYPE_CHECKING:
    from drivers.sim.ur_controller import FakeUR

__all__ = ["CycleSchedule", "RtdeSession", "DashboardSession", "ScriptSession", "listen", "spawn"]


def listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port) (0: any free port) whose accept() times out after
    0.2 s, so that accept loops can see a stop."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.listen(8)
    s.settimeout(0.2)
    return s


def spawn(fn, name: str) -> threading.Thread:
    """``fn`` started on a daemon thread called ``name``."""
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t


class CycleSchedule:
    """Which control cycle an RTDE output stream sends, and when. The controller samples its
    state every ``cycle_s`` (2 ms on e-Series, 8 ms on CB3, s); a recipe at ``frequency_hz`` gets
    every n-th cycle, n = round(1 / (frequency_hz * cycle_s)), at least 1. The controller is a
    real-time system and sends every period; this fake is a process on a shared host that may be
    scheduled late. Asked at controller time ``now`` (s), :meth:`next` gives the oldest period not
    sent yet once it is due, so a late fake catches up period by period (each sampled at its own
    time: the arm's state is a function of time) and the client sees the stream the controller
    would have sent, only delivered late. Only a fake more than ``max_backlog_s`` behind (a stall
    of its own, not the device's) skips ahead to the latest period. :meth:`restart` (after a
    pause or a stall) starts afresh at the latest due period."""

    def __init__(self, cycle_s: float, max_backlog_s: float = 1.0):
        self.cycle_s = float(cycle_s)
        self.max_backlog_s = float(max_backlog_s)
        self.last = -math.inf  # s on the controller clock: the latest period handed out

    def step_s(self, frequency_hz: float) -> float:
        """The stream's period (s): a whole number of control cycles."""
        return self.cycle_s * max(1, round(1.0 / (frequency_hz * self.cycle_s)))

    def restart(self) -> None:
        """Forget what was sent: the next ask gets the latest due period."""
        self.last = -math.inf

    def next(self, now: float, frequency_hz: float) -> tuple[float | None, float]:
        """(stamp of the period to send now, s on the controller clock, or None if none is due;
        s to wait before asking again)."""
        step = self.step_s(frequency_hz)
        latest = math.floor(now / step + 1e-9) * step
        if latest - self.last > self.max_backlog_s:  # also the first ask (last is -inf)
            due = latest
        else:
            due = round(self.last / step + 1.0) * step
        if due > now + 1e-9 or due <= self.last:
            return None, max(0.0, self.last + step - now) + 1e-5
        self.last = due
        return due, 0.0


class _Session(ABC):
    """One client connection: a reader thread, sends serialised by a lock; closing it tells the
    controller (which frees what the session held)."""

    def __init__(self, dev: FakeUR, conn: socket.socket):
        self.dev = dev
        self.conn = conn
        try:
            host, port = conn.getpeername()[:2]
            self.peer = f"{host}:{port}"
        except OSError:
            self.peer = "?"
        self.closed = threading.Event()
        self._send_lock = threading.Lock()

    def start(self) -> None:
        spawn(self._read_loop, f"fake-ur-{type(self).__name__}")

    @abstractmethod
    def _read_loop(self) -> None:
        """Serve the connection until it closes (each port's own dialogue)."""

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        try:
            self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.conn.close()
        self.dev.session_closed(self)

    def send(self, data: bytes) -> None:
        with self._send_lock:
            try:
                self.conn.sendall(data)
            except OSError:
                self.close()

    def _recv_chunks(self):
        self.conn.settimeout(0.2)
        while not self.closed.is_set() and self.dev.running:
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


class RtdeSession(_Session):
    """One RTDE client: requests answered on the reader thread, outputs sent by a streamer
    thread. Output and input recipe ids count 1, 2, 3... separately per connection, as ur_rtde
    hard-codes them (docs/protocols/robots.md D.3)."""

    def __init__(self, dev: FakeUR, conn: socket.socket):
        super().__init__(dev, conn)
        self.outputs: dict[int, rtde.Recipe] = {}
        self.inputs: dict[int, rtde.Recipe] = {}
        self.frequency = 125.0
        self.streaming = threading.Event()
        self._streamer: threading.Thread | None = None

    def reply(self, typ: str, payload: bytes = b"") -> None:
        self.send(rtde.encode_message(typ, payload))

    def _read_loop(self) -> None:
        decoder = rtde.MessageDecoder()
        for data in self._recv_chunks():
            try:
                for typ, payload in decoder.feed(data):
                    self._handle(typ, payload)
            except ProtocolError:
                self.close()  # a size below the header's: the stream cannot be framed past it
                return

    def _handle(self, typ: str, payload: bytes) -> None:
        dev = self.dev
        if typ == rtde.REQUEST_PROTOCOL_VERSION:
            self.reply(typ, rtde.encode_success(True))
        elif typ == rtde.GET_URCONTROL_VERSION:
            self.reply(typ, rtde.encode_controller_version(dev.version))
        elif typ == rtde.SETUP_OUTPUTS:
            self._setup_outputs(payload)
        elif typ == rtde.SETUP_INPUTS:
            names = rtde.decode_names(payload)
            types = dev.claim(self, names)
            if not names or any(t in ("IN_USE", "NOT_FOUND") for t in types):
                self.reply(typ, rtde.encode_setup_reply(0, types))
                return
            rid = len(self.inputs) + 1
            self.inputs[rid] = rtde.Recipe(rid, names, types)
            self.reply(typ, rtde.encode_setup_reply(rid, types))
        elif typ == rtde.START:
            if not self.outputs:
                self.reply(typ, rtde.encode_success(False))  # RTDE refuses to start without outputs
                return
            self.reply(typ, rtde.encode_success(True))
            self.streaming.set()
            if self._streamer is None:
                self._streamer = spawn(self._stream_loop, "fake-ur-rtde-stream")
        elif typ == rtde.PAUSE:
            self.streaming.clear()
            self.reply(typ, rtde.encode_success(True))
        elif typ == rtde.DATA_PACKAGE:
            rec = self.inputs.get(payload[0]) if payload else None
            if rec is None:
                return
            try:
                values = rec.unpack(payload)
            except ProtocolError:
                return  # a package that does not fit its recipe writes nothing
            dev.write_inputs(list(rec.names), values)
        # "M" text messages and anything else need no answer.

    def _setup_outputs(self, payload: bytes) -> None:
        try:
            freq, names = rtde.decode_output_setup(payload)
        except ProtocolError:
            self.reply(rtde.SETUP_OUTPUTS, rtde.encode_setup_reply(0, ["NOT_FOUND"]))
            return
        types = [rtde.output_type(n) or "NOT_FOUND" for n in names]
        if not names or "NOT_FOUND" in types:
            self.reply(rtde.SETUP_OUTPUTS, rtde.encode_setup_reply(0, types))
            return
        rid = len(self.outputs) + 1
        self.outputs[rid] = rtde.Recipe(rid, names, types)
        if freq > 0:
            self.frequency = min(float(freq), self.dev.cycle_hz)
        self.reply(rtde.SETUP_OUTPUTS, rtde.encode_setup_reply(rid, types))

    def _stream_loop(self) -> None:
        """As a controller: every period of :class:`CycleSchedule` is sampled at its cycle's
        time (the arm's state is a function of time) and sent in every output recipe; a paused
        or stalled stream sends nothing and resumes at the present."""
        dev = self.dev
        schedule = CycleSchedule(1.0 / dev.cycle_hz)
        while not self.closed.is_set() and dev.running:
            if not self.streaming.is_set() or dev.stalled:
                schedule.restart()  # a paused or stalled stream resumes at the present
                time.sleep(0.001)
                continue
            due, wait_s = schedule.next(dev.clock() - dev.t0, self.frequency)
            if due is None:
                time.sleep(wait_s)
                continue
            snap = dev.snapshot(dev.t0 + due)
            for rec in list(self.outputs.values()):
                vals = [dev.value(n, t, snap) for n, t in zip(rec.names, rec.types)]
                self.send(rtde.encode_message(rtde.DATA_PACKAGE, rec.pack(vals)))


class DashboardSession(_Session):
    """The dashboard server: a welcome line, then one reply line per command line."""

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


class ScriptSession(_Session):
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
                self.dev.program_uploaded()
                buf = ""
