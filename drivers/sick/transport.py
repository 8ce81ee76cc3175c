"""A TCP link with deadlines: every call takes a finite timeout (docs/DESIGN.md, "Devices").

The socket keeps one short internal timeout (``tick_s``) so that one thread may block in
:meth:`Transport.recv` while another sends, each with its own deadline, and so that
:meth:`close` from any thread ends a blocked receive promptly.

Arrival times (:meth:`Transport.recv_stamped`): where the kernel offers it (Linux
``SO_TIMESTAMPNS``), each read carries the kernel's receive time stamp of the newest segment
it consumed (coalesced segments carry the newest one), taken when the bytes reached the socket,
not when a busy or paused reader got round to them: an upper bound of the arrival of every byte
read, close to it for the last. Without it, the arrival is bounded by the time the read
returned, which is close only when the read left nothing waiting (``ioctl SIOCINQ`` after the
read is 0): :attr:`Received.clean` says so, and the caller must not trust a late read's time.
"""

from __future__ import annotations

import fcntl
import platform
import socket
import struct
import sys
import termios
import threading
import time
from typing import NamedTuple

from drivers.errors import DriverConnectionError, DriverTimeout

__all__ = ["Received", "Transport"]

# Python's socket module does not export it; 35 on every Linux architecture but a few old ones
# (asm-generic/socket.h SO_TIMESTAMPNS_OLD; alpha, mips, parisc, sparc differ: no kernel stamps there).
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") and platform.machine() in (
    "x86_64", "aarch64", "armv7l", "armv6l", "i686", "riscv64", "ppc64le", "s390x") else None
_TIMESPEC = struct.Struct("@qq")  # struct timespec of SCM_TIMESTAMPNS on 64-bit Linux
_CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


class Received(NamedTuple):
    """One read: ``data`` (>= 1 byte); ``arrival_mono``: host monotonic time (s) at or after the
    arrival of every byte of it; ``kernel``: that time is the kernel's receive stamp;
    ``waiting``: bytes still queued on the socket after the read (-1 if unknown); ``clean``:
    the arrival time is tight (a kernel stamp, or a user-space read that left nothing waiting)."""

    data: bytes
    arrival_mono: float
    kernel: bool
    waiting: int

    @property
    def clean(self) -> bool:
        return self.kernel or self.waiting == 0


def _wall_minus_mono() -> float:
    """time.time() - time.monotonic() now, from the tightest of three bracketed readings."""
    best, out = float("inf"), 0.0
    for _ in range(3):
        m0 = time.monotonic()
        w = time.time()
        m1 = time.monotonic()
        if m1 - m0 < best:
            best, out = m1 - m0, w - 0.5 * (m0 + m1)
    return out


class Transport:
    """One TCP connection to ``host``:``port``. Errors: DriverConnectionError (refused, reset,
    closed by the peer), DriverTimeout (nothing within the timeout), both chaining the OSError."""

    def __init__(self, host: str, port: int, tick_s: float = 0.1, kernel_stamps: bool = True):
        self.host = host
        self.port = int(port)
        self.tick_s = float(tick_s)
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._want_kernel = bool(kernel_stamps)
        #: True once the socket delivers kernel receive stamps (SO_TIMESTAMPNS accepted).
        self.kernel_stamps = False
        self.bytes_received = 0
        #: Reads that left bytes waiting on the socket (the reader is behind), and the most left.
        self.backlog_reads = 0
        self.backlog_max_bytes = 0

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
        self.kernel_stamps = False
        if self._want_kernel and _SO_TIMESTAMPNS is not None and _CMSG_SPACE:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass  # the portable path: read times, trusted only when clean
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
        return self.recv_stamped(timeout_s, size).data

    def recv_stamped(self, timeout_s: float, size: int = 1 << 18) -> Received:
        """Some bytes (at least one) within ``timeout_s``, with their arrival time (module docstring)."""
        deadline = time.monotonic() + timeout_s
        while True:
            sock = self._socket()
            try:
                if self.kernel_stamps:
                    data, anc, _, _ = sock.recvmsg(size, _CMSG_SPACE)
                else:
                    data, anc = sock.recv(size), ()
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise DriverTimeout(f"{self.where}: nothing received within {timeout_s:g} s") from None
                continue
            except OSError as e:
                if self._sock is None:
                    raise DriverConnectionError(f"{self.where}: link closed") from e
                raise DriverConnectionError(f"{self.where}: link lost: {e.strerror or e}") from e
            read_mono = time.monotonic()
            if not data:
                raise DriverConnectionError(f"{self.where}: the device closed the connection")
            self.bytes_received += len(data)
            waiting = self._waiting(sock)
            if waiting > 0:
                self.backlog_reads += 1
                self.backlog_max_bytes = max(self.backlog_max_bytes, waiting)
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    # The stamp is on the wall clock; a stamp after the read (a clock step) is not kept.
                    kernel_mono = sec + nsec * 1e-9 - _wall_minus_mono()
                    if kernel_mono <= read_mono:
                        return Received(data, kernel_mono, True, waiting)
            return Received(data, read_mono, False, waiting)

    @staticmethod
    def _waiting(sock: socket.socket) -> int:
        """Bytes queued on the socket and not yet read (SIOCINQ = FIONREAD), -1 if unknown."""
        try:
            return struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]
        except (OSError, ValueError):
            return -1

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
