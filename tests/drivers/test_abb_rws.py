"""RwsClient against httpx.MockTransport handlers that implement the RWS facts of
docs/protocols/robots.md A.1/A.2 (digest challenge, session cookies, JSON shapes, errors). No
network."""

from __future__ import annotations

import hashlib
import json
import re
import threading
from urllib.parse import parse_qs

import httpx
import numpy as np
import pytest

from drivers.abb.rws import RwsClient
from drivers.errors import (
    DeviceFault,
    DriverConnectionError,
    DriverTimeout,
    ProtocolError,
)

USER, PASSWORD, REALM = "Default User", "robotics", "validusers@robapi.abb"


def _md5(s: str) -> str:
    return hashlib.md5(s.encode()).hexdigest()


class FakeRws:
    """A MockTransport handler: RWS 1.0 (digest, cookies, json=1, _embedded._state) or RWS 2.0
    (basic, versioned media types, state[], path-segment actions)."""

    def __init__(self, version: int = 1):
        self.version = version
        self.challenges = 0  # 401 answers
        self.sessions = 0  # session cookies handed out
        self.requests: list[httpx.Request] = []
        self.symbols = {"T_ROB1/CellCal/cc_seq": "0", "T_ROB1/CellCal/cc_msg": '"ok"'}
        self.actions: list[tuple[str, dict]] = []
        self.nonce = "abc123nonce"
        self.fail: tuple[int, dict] | None = None

    # -- auth ------------------------------------------------------------------------------
    def _digest_ok(self, req: httpx.Request) -> bool:
        h = req.headers.get("authorization", "")
        if not h.lower().startswith("digest "):
            return False
        f = dict(re.findall(r'(\w+)="?([^",]*)"?', h[7:]))
        ha1 = _md5(f"{USER}:{REALM}:{PASSWORD}")
        ha2 = _md5(f"{req.method}:{f.get('uri')}")
        want = _md5(f"{ha1}:{self.nonce}:{f.get('nc')}:{f.get('cnonce')}:{f.get('qop')}:{ha2}")
        return f.get("username") == USER and f.get("response") == want

    def _basic_ok(self, req: httpx.Request) -> bool:
        return req.headers.get("authorization", "") == httpx.BasicAuth(USER, PASSWORD)._auth_header

    def __call__(self, req: httpx.Request) -> httpx.Response:
        self.requests.append(req)
        if self.version == 1:
            if req.headers.get("cookie", "").find("-http-session-=") < 0:
                if not self._digest_ok(req):
                    self.challenges += 1
                    return httpx.Response(401, headers={"WWW-Authenticate":
                        f'Digest realm="{REALM}", nonce="{self.nonce}", qop="auth", algorithm=MD5'})
                self.sessions += 1
                resp = self.route(req)
                headers = list(resp.headers.multi_items()) + [
                    ("set-cookie", f"-http-session-={self.sessions}::http-session; path=/"),
                    ("set-cookie", f"ABBCX={self.sessions}; path=/"),
                ]
                return httpx.Response(resp.status_code, headers=headers, content=resp.content)
            return self.route(req)
        if not self._basic_ok(req):
            self.challenges += 1
            return httpx.Response(401, headers={"WWW-Authenticate": 'Basic realm="RWS"'})
        if req.headers.get("accept") != "application/hal+json;v=2.0":
            return httpx.Response(406)
        return self.route(req)

    # -- resources -------------------------------------------------------------------------
    def _ok(self, *items) -> httpx.Response:
        if self.version == 1:
            body = {"_links": {}, "_embedded": {"_state": list(items)}}
            return httpx.Response(200, content=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
        body = {"_links": {}, "status": {"code": 294912}, "state": list(items)}
        return httpx.Response(200, content=json.dumps(body).encode(),
                              headers={"Content-Type": "application/hal+json;v=2.0"})

    def _err(self, status: int, code: int, msg: str) -> httpx.Response:
        st = {"code": code, "msg": msg}
        body = {"_embedded": {"status": st}} if self.version == 1 else {"status": st}
        return httpx.Response(status, content=json.dumps(body).encode(), headers={"Content-Type": "application/json"})

    def route(self, req: httpx.Request) -> httpx.Response:
        if self.fail is not None:
            return self._err(self.fail[0], self.fail[1]["code"], self.fail[1]["msg"])
        path = req.url.path
        q = {k: v[0] for k, v in parse_qs(req.url.query.decode()).items()}
        form = {k: v[0] for k, v in parse_qs(req.content.decode()).items()} if req.content else {}
        if self.version == 1 and q.get("json") != "1":
            return httpx.Response(200, content=b"<html/>", headers={"Content-Type": "text/html"})
        if self.version == 2 and req.method == "POST" and req.headers.get("content-type") != "application/x-www-form-urlencoded;v=2.0":
            return httpx.Response(415)
        if path == "/rw/motionsystem/mechunits/ROB_1/robtarget":
            self.actions.append(("robtarget", q))
            return self._ok({"_type": "ms-robtargets", "_title": "ROB_1", "x": "600.5", "y": "-20", "z": "812.25",
                             "q1": "0.7071068", "q2": "0", "q3": "0.7071068", "q4": "0",
                             "cf1": "0", "cf4": "-1", "cf6": "2", "cfx": "0"})
        if path == "/rw/motionsystem/mechunits/ROB_1/jointtarget":
            return self._ok({"_type": "ms-jointtarget", **{f"rax_{i}": str(10.5 * i) for i in range(1, 7)}})
        m = re.fullmatch(r"/rw/rapid/symbol/data/RAPID/(.+)" if self.version == 1 else r"/rw/rapid/symbol/RAPID/(.+)/data", path)
        if m:
            key = m.group(1)
            if req.method == "POST":
                if self.version == 1 and q.get("action") != "set":
                    return self._err(400, -1, "action missing")
                self.symbols[key] = form["value"]
                return httpx.Response(204)
            if key not in self.symbols:
                return self._err(400, -1073442812, "Symbol not found")
            return self._ok({"_type": "rap-data", "value": self.symbols[key]})
        if path == "/rw/rapid/execution" and req.method == "GET":
            return self._ok({"_type": "rap-execution", "ctrlexecstate": "running", "cycle": "forever"})
        if path.startswith("/rw/rapid/execution") and req.method == "POST":
            action = q.get("action") if self.version == 1 else path.rsplit("/", 1)[1]
            self.actions.append((action, form))
            return httpx.Response(204)
        if path in ("/rw/panel/ctrlstate", "/rw/panel/ctrl-state"):
            if req.method == "POST":
                self.actions.append(("ctrlstate", {**q, **form, "path": path}))
                return httpx.Response(204)
            return self._ok({"_type": "pnl-ctrlstate", "ctrlstate": "motoron"})
        if path == "/rw/panel/opmode":
            return self._ok({"_type": "pnl-opmode", "opmode": "AUTO"})
        if path.startswith("/rw/mastership"):
            self.actions.append(("mastership", {**q, "path": path}))
            return httpx.Response(204)
        if path == "/logout":
            return httpx.Response(204)
        return self._err(404, -1073741823, f"no resource {path}")


def _client(fake: FakeRws, **kw) -> RwsClient:
    url = "http://ctrl.test" if fake.version == 1 else "https://ctrl.test"
    return RwsClient(url, version=fake.version, transport=httpx.MockTransport(fake), **kw)


# --- RWS 1.0 ---------------------------------------------------------------------------------


def test_digest_challenge_once_then_cookie_session_reused():
    fake = FakeRws(1)
    c = _client(fake)
    for _ in range(5):
        assert c.execution_state() == ("running", "forever")
    assert fake.challenges == 1  # one 401 for the whole session
    assert fake.sessions == 1  # the controller saw one session, not one per request
    assert set(c.cookies) == {"-http-session-", "ABBCX"}
    assert all(r.url.params.get("json") == "1" for r in fake.requests)


def test_v1_robtarget_parsed_to_T_config_raw():
    fake = FakeRws(1)
    rt = _client(fake).robtarget("tool0", "wobj0")
    assert fake.actions[-1] == ("robtarget", {"tool": "tool0", "wobj": "wobj0", "coordinate": "Base", "json": "1"})
    np.testing.assert_allclose(rt.T[:3, 3], [600.5, -20.0, 812.25], atol=1e-9)  # mm
    # q = (cos 45, 0, sin 45, 0): 90 deg about y maps x to -z.
    np.testing.assert_allclose(rt.T[:3, 0], [0, 0, -1], atol=1e-6)
    assert rt.config == (0, -1, 2, 0)
    assert rt.raw["x"] == "600.5"


def test_v1_jointtarget_symbols_execution_panel_mastership():
    fake = FakeRws(1)
    c = _client(fake)
    np.testing.assert_allclose(c.jointtarget(), [10.5 * i for i in range(1, 7)])
    c.write_symbol("T_ROB1", "CellCal", "cc_seq", "7")
    assert c.read_symbol("T_ROB1", "CellCal", "cc_seq") == "7"
    assert c.controller_state() == "motoron" and c.operation_mode() == "AUTO"
    c.start_rapid()
    c.stop_rapid()
    c.reset_pp()
    c.set_motors(True)
    c.request_mastership()
    c.release_mastership("motion")
    start = fake.actions[-6]
    assert start[0] == "start" and start[1]["regain"] == "continue" and start[1]["cycle"] == "forever"
    assert fake.actions[-5] == ("stop", {"stopmode": "stop", "usetsp": "normal"})
    assert fake.actions[-4] == ("resetpp", {})
    assert fake.actions[-3][1]["action"] == "setctrlstate" and fake.actions[-3][1]["ctrl-state"] == "motoron"
    assert fake.actions[-2][1]["path"] == "/rw/mastership" and fake.actions[-2][1]["action"] == "request"
    assert fake.actions[-1][1]["path"] == "/rw/mastership/motion" and fake.actions[-1][1]["action"] == "release"


def test_v1_error_reply_is_device_fault_with_code_and_msg():
    fake = FakeRws(1)
    c = _client(fake)
    with pytest.raises(DeviceFault, match="Symbol not found") as ei:
        c.read_symbol("T_ROB1", "CellCal", "cc_nothere")
    assert ei.value.code == -1073442812
    fake.fail = (503, {"code": -1, "msg": "Too many sessions"})
    with pytest.raises(DeviceFault, match="too many active sessions") as ei:
        c.operation_mode()
    assert "Too many sessions" in str(ei.value)


def test_wrong_password_is_device_fault_401():
    fake = FakeRws(1)
    c = _client(fake, password="wrong")
    with pytest.raises(DeviceFault, match="authentication failed"):
        c.operation_mode()


def test_timeout_and_refused_map_to_driver_errors_naming_url():
    def slow(req):
        raise httpx.ReadTimeout("timed out", request=req)

    def refused(req):
        raise httpx.ConnectError("connection refused", request=req)

    c = RwsClient("http://ctrl.test", timeout_s=0.5, transport=httpx.MockTransport(slow))
    with pytest.raises(DriverTimeout, match=r"http://ctrl.test/rw/panel/opmode.*0.5 s"):
        c.operation_mode()
    c = RwsClient("http://ctrl.test", transport=httpx.MockTransport(refused))
    with pytest.raises(DriverConnectionError, match="http://ctrl.test/rw/panel/opmode"):
        c.operation_mode()


def test_real_socket_timeout_surfaces_as_the_configured_bound():
    """A listener that accepts and never answers: the request gives up after timeout_s (the
    error names it; how late a loaded host lets it fire is not asserted, only that it is no hang)."""
    import socket

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    try:
        c = RwsClient(f"http://127.0.0.1:{srv.getsockname()[1]}", timeout_s=0.3)
        out = {}

        def call():
            try:
                c.execution_state()
            except BaseException as exc:  # noqa: BLE001 - reported to the test
                out["exc"] = exc

        th = threading.Thread(target=call, daemon=True)
        th.start()
        th.join(30.0)  # s: a hang guard (100x the bound), not a measurement
        assert not th.is_alive(), "the request hung past its timeout"
        assert isinstance(out.get("exc"), DriverTimeout) and "no answer within 0.3 s" in str(out["exc"]), out
        c.close()
    finally:
        srv.close()


def test_non_json_reply_is_protocol_error():
    html = httpx.MockTransport(lambda r: httpx.Response(200, content=b"<html/>", headers={"Content-Type": "text/html"}))
    c = RwsClient("http://ctrl.test", transport=html)
    with pytest.raises(ProtocolError, match="no JSON object"):
        c.operation_mode()


def test_closed_client_refuses():
    c = _client(FakeRws(1))
    c.close()
    c.close()
    with pytest.raises(DriverConnectionError, match="closed"):
        c.operation_mode()


# --- RWS 2.0 ---------------------------------------------------------------------------------


def test_v2_headers_basic_auth_and_paths():
    fake = FakeRws(2)
    c = _client(fake)
    assert c.controller_state() == "motoron"
    c.write_symbol("T_ROB1", "CellCal", "cc_seq", "3")
    assert c.read_symbol("T_ROB1", "CellCal", "cc_seq") == "3"
    c.start_rapid()
    c.stop_rapid()
    c.request_mastership("motion")
    c.set_motors(False)
    rt = c.robtarget()
    np.testing.assert_allclose(rt.T[:3, 3], [600.5, -20.0, 812.25])
    assert fake.challenges == 0  # basic auth is sent up front
    assert all("json" not in r.url.params for r in fake.requests)
    assert all(r.headers["accept"] == "application/hal+json;v=2.0" for r in fake.requests)
    posts = [r for r in fake.requests if r.method == "POST"]
    assert posts and all(r.headers["content-type"] == "application/x-www-form-urlencoded;v=2.0" for r in posts)
    paths = [r.url.path for r in posts]
    assert paths == ["/rw/rapid/symbol/RAPID/T_ROB1/CellCal/cc_seq/data", "/rw/rapid/execution/start",
                     "/rw/rapid/execution/stop", "/rw/mastership/motion/request", "/rw/panel/ctrl-state"]


def test_v2_resources_list_and_error_shape():
    def handler(req):
        if req.url.path == "/rw/panel/opmode":
            body = {"_embedded": {"resources": [{"_type": "pnl-opmode", "opmode": "MANR"}]}}
            return httpx.Response(200, content=json.dumps(body).encode(),
                                  headers={"Content-Type": "application/hal+json;v=2.0"})
        body = {"status": {"code": -1073445879, "msg": "Not mastership holder"}}
        return httpx.Response(403, content=json.dumps(body).encode(),
                              headers={"Content-Type": "application/hal+json;v=2.0"})

    c = RwsClient("https://ctrl.test", version=2, transport=httpx.MockTransport(handler))
    assert c.operation_mode() == "MANR"
    with pytest.raises(DeviceFault, match="Not mastership holder") as ei:
        c.write_symbol("T_ROB1", "CellCal", "cc_seq", "1")
    assert ei.value.code == -1073445879


def test_bad_version_rejected():
    with pytest.raises(ValueError, match="1 or 2"):
        RwsClient("http://x", version=3)
