"""The JSON-lines control port every fake has (scanner, ABB, UR): one JSON object a line in,
one JSON reply a line out, on a listening socket of the fake's own. The fakes differ in their
commands (their ``control(line) -> dict``), not in how the port is served."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable

__all__ = ["serve_control_port"]


def _serve_connection(conn: socket.socket, handle: Callable[[bytes], dict], stop: threading.Event) -> None:
    conn.settimeout(0.5)
    buf = b""
    with conn:
        while not stop.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if not line.strip():
                    continue
                try:
                    conn.sendall((json.dumps(handle(line)) + "\n").encode())
                except OSError:
                    return


def serve_control_port(listener: socket.socket, handle: Callable[[bytes], dict], stop: threading.Event,
                       name: str) -> None:
    """Accept control connections on ``listener`` (a listening socket with a timeout) until
    ``stop`` is set or the socket is closed; each connection is served on its own daemon thread,
    every line answered with ``handle(line)`` as one JSON line."""
    while not stop.is_set():
        try:
            conn, _ = listener.accept()
        except TimeoutError:
            continue
        except OSError:
            return
        threading.Thread(target=_serve_connection, args=(conn, handle, stop), name=f"{name}-conn", daemon=True).start()


def run_until_signalled(fake, address_line: Callable[[object], str], out) -> int:
    """The fakes' process life: start ``fake``, print ``address_line(fake)`` and then ``ready``,
    serve until SIGTERM or SIGINT, stop the fake cleanly; exit status 0."""
    import signal
    import time

    # A plain flag, not a threading.Event: the handler runs on the main thread between two
    # bytecodes, possibly while Event.wait holds the Event's lock, and Event.set would then
    # wait for that lock forever (seen: a fake that never exited on SIGTERM).
    stop = [False]

    def on_signal(signum, frame):
        stop[0] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    fake.start()
    try:
        print(address_line(fake), file=out)
        print("ready", file=out, flush=True)
        while not stop[0]:
            time.sleep(0.1)
    finally:
        fake.stop()
    return 0
