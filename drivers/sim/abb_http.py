"""The HTTP side of the fake ABB controller (drivers/sim/abb_controller.py): the listener and its
connections, authentication, sessions and content negotiation (docs/protocols/robots.md A.1,
A.2, B.1).

RWS 1.0: HTTP Digest MD5 qop=auth ("Default User" / "robotics" by default); the first request
gets 401 + ``WWW-Authenticate: Digest``; the 2xx reply that authenticates sets the cookies
``-http-session-`` and ``ABBCX``; a request carrying a live session cookie needs no
Authorization. ``?json=1`` (repeated is fine) answers ``application/json``; without it XHTML.
RWS 2.0: Basic authentication; ``Accept: application/hal+json;v=2.0`` (or the versioned XHTML)
is required (406 otherwise), a POST body needs ``Content-Type:
application/x-www-form-urlencoded;v=2.0`` (415 otherwise); HTTPS when a TLS context is given.
At most ``session_limit`` sessions (503 beyond); ``GET /logout`` ends one (the router's job).
"""

from __future__ import annotations

import base64
import functools
import hashlib
import http.server
import re
import secrets
import socket
import socketserver
import ssl
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import parse_qs, unquote, urlsplit

from drivers.sim.abb_rws import (
    E_AUTH,
    E_BAD_ARG,
    E_SESSIONS,
    E_STATE,
    RwsError,
    render_error,
    render_json_v1,
    render_json_v2,
    render_xhtml,
)

__all__ = ["DigestChallenger", "RwsHttp", "Session"]


@dataclass
class Session:
    """One RWS session: its cookie values and its RMMP state (NONE, PENDING, GRANTED)."""

    sid: str
    abbcx: int
    rmmp: str = "NONE"


# ---------------------------------------------------------------------- HTTP Digest (RFC 2617, MD5, qop=auth)


def _md5(s: str) -> str:
    return hashlib.md5(s.encode()).hexdigest()


def _parse_auth_params(text: str) -> dict:
    return {m.group(1).lower(): m.group(2) if m.group(2) is not None else m.group(3)
            for m in re.finditer(r'(\w+)=(?:"([^"]*)"|([^,\s]+))', text)}


class DigestChallenger:
    """Issues Digest challenges and checks Authorization headers against one user."""

    def __init__(self, username: str, password: str, realm: str = "validusers@robapi.abb"):
        self.username = username
        self.password = password
        self.realm = realm
        self._nonces: dict[str, int] = {}

    def challenge(self, stale: bool = False) -> str:
        nonce = secrets.token_hex(16)
        self._nonces[nonce] = 0
        if len(self._nonces) > 1000:
            self._nonces.pop(next(iter(self._nonces)))
        return (f'Digest realm="{self.realm}", qop="auth", nonce="{nonce}", opaque="{secrets.token_hex(8)}", '
                f'algorithm=MD5' + (", stale=true" if stale else ""))

    def check(self, header: str | None, method: str) -> str:
        """"ok", "stale" (an unknown nonce with an otherwise valid answer) or "bad"."""
        if not header or not header.lower().startswith("digest "):
            return "bad"
        p = _parse_auth_params(header[7:])
        try:
            if p["username"] != self.username or p.get("realm") != self.realm:
                return "bad"
            ha1 = _md5(f"{self.username}:{self.realm}:{self.password}")
            ha2 = _md5(f"{method}:{p['uri']}")
            if p.get("qop") == "auth":
                expect = _md5(f"{ha1}:{p['nonce']}:{p['nc']}:{p['cnonce']}:auth:{ha2}")
            else:
                expect = _md5(f"{ha1}:{p['nonce']}:{ha2}")
        except KeyError:
            return "bad"
        if not secrets.compare_digest(expect, p.get("response", "")):
            return "bad"
        return "ok" if p["nonce"] in self._nonces else "stale"


# ---------------------------------------------------------------------- the front


#: ``route(method, path, query, form, session, fmt) -> (status, items | bytes | None, extra headers)``;
#: raises RwsError for an error reply. Called with the controller's lock held.
Route = Callable[[str, str, dict, dict, Session, str], tuple]


class RwsHttp:
    """The listener, connections, authentication and sessions of one fake controller.

    ``lock``: the controller's lock (sessions change under it; ``route`` runs under it);
    ``route``: the RWS resources (drivers/sim/abb_routes.py); ``hold``: called before each
    request is answered, blocks while the controller stalls and returns False when the request
    is to be dropped unanswered. ``port`` 0 picks a free port, kept across :meth:`close` /
    :meth:`listen` (a controller that goes down comes back on the same port).
    """

    def __init__(self, host: str, port: int, *, version: int, username: str, password: str,
                 session_limit: int, tls: ssl.SSLContext | None, lock: threading.RLock, route: Route,
                 hold: Callable[[], bool]):
        self.host = host
        self.port = int(port)
        self.version = version
        self.session_limit = int(session_limit)
        self.tls = tls
        self.sessions: dict[str, Session] = {}
        self.auth_challenges = 0
        self.connections = 0
        self.requests = 0
        self._lock = lock
        self._route = route
        self._hold = hold
        self._auth_user, self._auth_password = username, password
        self._digest = DigestChallenger(username, password)
        self._abbcx = 0
        self._srv_lock = threading.Lock()
        self._server: _Server | None = None
        self._conns: set = set()
        self._conns_lock = threading.Lock()

    @property
    def base_url(self) -> str:
        return f"{'https' if self.tls else 'http'}://{self.host}:{self.port}"

    @property
    def open_connections(self) -> int:
        return len(self._conns)

    # ------------------------------------------------------------------ listener and connections

    def listen(self) -> None:
        """Open the listener and serve it from a daemon thread."""
        with self._srv_lock:
            srv = _Server((self.host, self.port), _Handler, self)
            self.port = srv.server_address[1]
            self._server = srv
            threading.Thread(target=functools.partial(srv.serve_forever, poll_interval=0.05),
                             name="fake-abb-rws", daemon=True).start()

    def close(self) -> None:
        """Close the listener and reset every connection."""
        with self._srv_lock:
            srv, self._server = self._server, None
            if srv is not None:
                srv.shutdown()
                srv.server_close()
        self.reset_connections()

    def register(self, conn) -> None:
        with self._conns_lock:
            self._conns.add(conn)
            self.connections += 1

    def unregister(self, conn) -> None:
        with self._conns_lock:
            self._conns.discard(conn)

    def reset_connections(self) -> None:
        """Reset (RST, not FIN) every open connection: requests in flight fail."""
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # ------------------------------------------------------------------ requests

    def _session_from_cookie(self, cookie_header: str | None) -> Session | None:
        if not cookie_header:
            return None
        for part in cookie_header.split(";"):
            k, _, v = part.strip().partition("=")
            if k == "-http-session-":
                return self.sessions.get(v)
        return None

    def _check_basic(self, header: str | None) -> bool:
        if not header or not header.lower().startswith("basic "):
            return False
        try:
            user, _, pw = base64.b64decode(header[6:].strip()).decode().partition(":")
        except (ValueError, UnicodeDecodeError):
            return False
        return secrets.compare_digest(user, self._auth_user) and secrets.compare_digest(pw, self._auth_password)

    def handle(self, method: str, target: str, headers, raw: bytes) -> tuple:
        """(status, body, content type[, headers]) for one request."""
        self.requests += 1
        url = urlsplit(target)
        path = unquote(url.path).rstrip("/") or "/"
        # abb_robot_client 0.4.0's poll_rmmp joins its base URL twice (GET /http://H:P/users/...):
        # tolerated here; what a real controller answers to that is not known.
        path = re.sub(r"^/https?://[^/]+", "", path) or "/"
        query = parse_qs(url.query, keep_blank_values=True)
        base = f"{self.base_url}/"
        v2 = self.version == 2
        if v2:
            accept = (headers.get("Accept") or "").replace(" ", "").lower()
            if "application/hal+json;v=2.0" in accept:
                fmt, ctype = "json2", "application/hal+json;v=2.0"
            elif "application/xhtml+xml;v=2.0" in accept:
                fmt, ctype = "xhtml", "application/xhtml+xml;v=2.0"
            else:
                err = RwsError(406, E_BAD_ARG, "Not Acceptable: use Accept application/hal+json;v=2.0 "
                                               "or application/xhtml+xml;v=2.0")
                return 406, render_error(err, "json2", base), "application/hal+json;v=2.0"
            if raw and (headers.get("Content-Type") or "").replace(" ", "").lower() != "application/x-www-form-urlencoded;v=2.0":
                err = RwsError(415, E_BAD_ARG, "Unsupported Media Type: POST needs "
                                               "Content-Type application/x-www-form-urlencoded;v=2.0")
                return 415, render_error(err, fmt, base), ctype
        else:
            if "1" in query.get("json", []):
                fmt, ctype = "json1", "application/json"
            else:
                fmt, ctype = "xhtml", "application/xhtml+xml;charset=utf-8"
        form = parse_qs(raw.decode("utf-8", "replace"), keep_blank_values=True) if raw else {}

        out_headers = []
        with self._lock:
            session = self._session_from_cookie(headers.get("Cookie"))
            if session is None:
                auth = headers.get("Authorization")
                if v2:
                    verdict = "ok" if self._check_basic(auth) else "bad"
                else:
                    verdict = self._digest.check(auth, method) if auth else "bad"
                if verdict != "ok":
                    self.auth_challenges += 1
                    chal = (f'Basic realm="{self._digest.realm}"' if v2
                            else self._digest.challenge(stale=verdict == "stale"))
                    err = RwsError(401, E_AUTH, "Unauthorized")
                    return 401, render_error(err, fmt, base), ctype, [("WWW-Authenticate", chal)]
                if len(self.sessions) >= self.session_limit:
                    err = RwsError(503, E_SESSIONS, f"Too many sessions (limit {self.session_limit})")
                    return 503, render_error(err, fmt, base), ctype, [("Retry-After", "1")]
                self._abbcx += 1
                session = Session(secrets.token_hex(12), self._abbcx)
                self.sessions[session.sid] = session
                out_headers += [("Set-Cookie", f"-http-session-={session.sid}; path=/; httponly"),
                                ("Set-Cookie", f"ABBCX={session.abbcx}; path=/")]
            try:
                status, items, extra = self._route(method, path, query, form, session, fmt)
            except RwsError as err:
                return err.status, render_error(err, fmt, base), ctype, out_headers
        if isinstance(items, bytes):  # a ready-made body (subscription)
            return status, items, extra.pop("ctype", "application/xhtml+xml"), out_headers + list(extra.items())
        out_headers += list(extra.items())
        if status == 204 or items is None:
            return 204, b"", None, out_headers
        if fmt == "json1":
            body = render_json_v1(items, base)
        elif fmt == "json2":
            body = render_json_v2(items, base, as_list=path == "/rw/rapid/tasks")
        else:
            body = render_xhtml(items, base)
        return status, body, ctype, out_headers


class _Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    block_on_close = False

    def __init__(self, addr, handler, front: RwsHttp):
        self.front = front
        super().__init__(addr, handler)

    def handle_error(self, request, client_address):
        # A reset or timed-out client connection is routine here (drop, down, stalls); anything
        # else is a bug of the fake and is printed.
        if not isinstance(sys.exc_info()[1], (OSError, ssl.SSLError)):
            super().handle_error(request, client_address)

    def get_request(self):
        conn, addr = self.socket.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.front.tls is not None:
            conn = self.front.tls.wrap_socket(conn, server_side=True, do_handshake_on_connect=False)
        self.front.register(conn)
        return conn, addr


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "Appweb/4"  # what an IRC5 calls itself
    timeout = 30.0

    def setup(self):
        super().setup()
        if isinstance(self.connection, ssl.SSLSocket):
            self.connection.do_handshake()

    def finish(self):
        try:
            super().finish()
        finally:
            self.server.front.unregister(self.connection)

    def log_message(self, fmt, *args):  # quiet: tests read stdout for "ready"
        pass

    def do_GET(self):
        self._handle("GET")

    def do_POST(self):
        self._handle("POST")

    def do_PUT(self):
        self._handle("PUT")

    def do_DELETE(self):
        self._handle("DELETE")

    def _reply(self, status: int, body: bytes = b"", ctype: str | None = None, headers=()) -> None:
        self.send_response(status)
        for k, v in headers:
            self.send_header(k, v)
        if status != 204:
            self.send_header("Content-Type", ctype or "text/plain")
            self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if status != 204 and body:
            self.wfile.write(body)

    def _handle(self, method: str) -> None:
        front: RwsHttp = self.server.front
        n = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(n) if n > 0 else b""
        if not front._hold():
            self.close_connection = True
            return
        try:
            reply = front.handle(method, self.path, self.headers, raw)
        except Exception as e:  # noqa: BLE001 - a bug of the fake answers 500 instead of hanging the client
            err = RwsError(500, E_STATE, f"fake ABB internal error: {type(e).__name__}: {e}")
            reply = (500, render_error(err, "json1", "/"), "application/json")
            print(f"fake ABB: {method} {self.path}: {type(e).__name__}: {e}", file=sys.stderr)
        try:
            self._reply(*reply)
        except OSError:
            self.close_connection = True
