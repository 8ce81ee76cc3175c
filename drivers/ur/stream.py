"""The UR pose stream: every RTDE output package of the controller, on an RTDE connection of
its own.

Why not ur_rtde's RTDEReceiveInterface, which the driver uses for everything else: it keeps
only the latest package (a stale one is dropped whenever another is buffered, docs/protocols/
robots.md D.3) and exposes it through getters, so a reader on a busy PC that polls them misses
every package that arrived while it was not scheduled (on a loaded 2-core PC, 40 % of a 500 Hz
stream, in gaps of up to 40 ms). A sweep needs the pose at every scan time, so this reader takes
the packages from the socket itself: TCP keeps what arrives while the reader waits, and each
package carries the controller's ``timestamp`` of the control cycle it was sampled in, which
drivers/clock.py maps onto the host clock by the lower envelope of the arrival times (a backlog
read late cannot move it). The controller serves several RTDE clients at once; output recipes
are per connection (docs/protocols/robots.md D.1).

The framing and payloads are drivers/ur/rtde.py's, the code the UR fake speaks too.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

from drivers.errors import DriverConnectionError, DriverTimeout, ProtocolError
from drivers.ur import rtde

__all__ = ["OUTPUTS", "RtdePoseStream"]

#: What the stream asks for: the controller time of the sample (s since start) and the TCP
#: pose (m, rotation vector) in the base frame.
OUTPUTS = ("timestamp", "actual_TCP_pose")
_TYPES = ["DOUBLE", "VECTOR6D"]


class RtdePoseStream:
    """One RTDE connection to ``host:port`` streaming :data:`OUTPUTS` at ``frequency_hz``.

    :meth:`start` connects and negotiates (protocol version 2, the output recipe, start) before
    it returns, raising DriverConnectionError / DriverTimeout / ProtocolError naming what the
    controller refused; then a thread calls ``on_package(timestamp_s, host_mono_s, tcp_pose)``
    for every package in order, ``host_mono_s`` being time.monotonic() when its bytes were read.
    A stream that ends by itself (the controller closed it, a malformed package) records why in
    :attr:`error`; :meth:`stop` ends it (idempotent)."""

    def __init__(self, host: str, on_package: Callable[[float, float, list], None], *,
                 port: int = rtde.RTDE_PORT, frequency_hz: float = 500.0):
        self.host, self.port, self.frequency_hz = host, int(port), float(frequency_hz)
        self._on_package = on_package
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._decoder = rtde.MessageDecoder()
        self._recipe: rtde.Recipe | None = None
        self.error: str | None = None

    def _where(self) -> str:
        return f"UR {self.host}:{self.port} RTDE pose stream"

    def _reply(self, want: str, deadline: float) -> bytes:
        """The payload of the next ``want`` message (data packages before it are not expected
        during the setup and are dropped)."""
        data = b""
        while True:
            for typ, payload in self._decoder.feed(data):
                if typ == want:
                    return payload
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriverTimeout(f"{self._where()}: no {want!r} reply in time")
            self._sock.settimeout(left)
            try:
                data = self._sock.recv(65536)
            except TimeoutError as e:
                raise DriverTimeout(f"{self._where()}: no {want!r} reply in time") from e
            if not data:
                raise DriverConnectionError(f"{self._where()}: the controller closed the connection")

    def start(self, timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + float(timeout_s)
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock.sendall(rtde.encode_message(rtde.REQUEST_PROTOCOL_VERSION, rtde.encode_protocol_version(2)))
            if not rtde.decode_success(self._reply(rtde.REQUEST_PROTOCOL_VERSION, deadline)):
                raise ProtocolError(f"{self._where()}: the controller refused RTDE protocol version 2")
            self._sock.sendall(rtde.encode_message(rtde.SETUP_OUTPUTS,
                                                   rtde.encode_output_setup(self.frequency_hz, OUTPUTS)))
            rid, types = rtde.decode_setup_reply(self._reply(rtde.SETUP_OUTPUTS, deadline))
            if rid == 0 or types != _TYPES:
                raise ProtocolError(f"{self._where()}: output recipe {list(OUTPUTS)} refused (types {types})")
            self._recipe = rtde.Recipe(rid, OUTPUTS, types)
            self._sock.sendall(rtde.encode_message(rtde.START))
            if not rtde.decode_success(self._reply(rtde.START, deadline)):
                raise ProtocolError(f"{self._where()}: the controller refused to start the stream")
        except OSError as e:
            self._close_socket()
            if isinstance(e, TimeoutError):
                raise DriverTimeout(f"{self._where()}: no connection within {timeout_s:g} s") from e
            raise DriverConnectionError(f"{self._where()}: {e}") from e
        except BaseException:
            self._close_socket()
            raise
        self._sock.settimeout(0.2)  # so that the reader sees a stop
        self._thread = threading.Thread(target=self._read_loop, name=f"ur-pose-stream-{self.host}", daemon=True)
        self._thread.start()

    def _read_loop(self) -> None:
        sock, recipe = self._sock, self._recipe
        try:
            while not self._stop.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                t = time.monotonic()
                if not data:
                    self.error = "the controller closed the connection"
                    return
                for typ, payload in self._decoder.feed(data):
                    if typ == rtde.DATA_PACKAGE:
                        ts, pose = recipe.unpack(payload)
                        self._on_package(ts, t, pose)
        except (OSError, ProtocolError) as e:
            if not self._stop.is_set():
                self.error = f"{type(e).__name__}: {e}"

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_socket()

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass
