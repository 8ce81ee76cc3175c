"""A TCP link with deadlines: every call takes a finite timeout (shared/DESIGN.md, "Devices").

The socket keeps one short internal timeout (``tick_s``) so that one thread may block in
:meth:`Transport.recv` while another sends, each with its own deadline, and so that
:meth:`close` from any thread ends a blocked receive promptly.
"""

from __future__ import annotations

import socket
import threading
import time

from drivers.errors import DriverConnectionError, DriverTimeout

__all__ = ["Transport"]


class Transport:
    """One TCP connection to ``host``:``port``. Errors: DriverConnectionError (refused, reset,
    closed by the peer), DriverTimeout (nothing within the timeout), both chaining the OSError."""

    def __init__(self, host: str, port: int, tick_s: float = 0.1):
        self.host = host
        self.port = int(port)
        self.tick_s = float(tick_s)
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self.bytes_received = 0

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self, timeout_s: float) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except TimeoutError as e:
            raise DriverTimeout(f"{self.where}: no TCP connection within {timeout_s:g} s") from e
        except OSError as e:
            raise DriverConnectionError(f"{self.where}: cannot connect: {e.strerror or e}") from e
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # A large receive buffer rides out a short pause of the reader at 2 MB/s.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.settimeout(self.tick_s)
        self._sock = sock

    def _socket(self) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise DriverConnectionError(f"{self.where}: not connected")
        return sock

    def send(self, data: bytes, timeout_s: float) -> None:
        """Send all of ``data`` within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        view = memoryview(data)
        with self._send_lock:
            while view:
                sock = self._socket()
                try:
                    n = sock.send(view)
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise DriverTimeout(f"{self.where}: could not send {len(data)} bytes within {timeout_s:g} s") from None
                    continue
                except OSError as e:
                    raise DriverConnectionError(f"{self.where}: link lost while sending: {e.strerror or e}") from e
                view = view[n:]

    def recv(self, timeout_s: float, size: int = 1 << 18) -> bytes:
        """Some bytes (at least one) within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            sock = self._socket()
            try:
                data = sock.recv(size)
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise DriverTimeout(f"{self.where}: nothing received within {timeout_s:g} s") from None
                continue
            except OSError as e:
                if self._sock is None:
                    raise DriverConnectionError(f"{self.where}: link closed") from e
                raise DriverConnectionError(f"{self.where}: link lost: {e.strerror or e}") from e
            if not data:
                raise DriverConnectionError(f"{self.where}: the device closed the connection")
            self.bytes_received += len(data)
            return data

    def close(self) -> None:
        """Close the socket (idempotent; a thread blocked in recv returns within ``tick_s``)."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()
