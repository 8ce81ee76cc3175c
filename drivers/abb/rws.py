"""ABB Robot Web Services client (RWS 1.0 on IRC5 / RobotWare 6, RWS 2.0 on OmniCore / RobotWare 7).

One :class:`RwsClient` speaks either version; the version picks transport, authentication, media
types and paths (docs/protocols/robots.md A.1, A.2):

* RWS 1.0: HTTP, digest authentication, ``json=1`` on every request, the session cookies
  (``-http-session-``, ``ABBCX``) kept by the httpx client and sent back, so the controller sees
  one session (a client opening a session per request ends in ``503``). Lists in
  ``_embedded._state``; actions as ``?action=...``.
* RWS 2.0: HTTPS (self-signed, ``verify=False`` by default), basic authentication, the versioned
  media types ``application/hal+json;v=2.0`` / ``application/x-www-form-urlencoded;v=2.0``; lists
  in ``state`` or ``_embedded.resources``; actions as path segments.

Every request has a finite timeout (``timeout_s``, 0.5 s by default) so a lost link surfaces
within a second: a refused/reset connection raises DriverConnectionError, no answer in time
raises DriverTimeout, both naming the URL. A controller error reply raises DeviceFault with the
controller's own code and message.

The values read and written are RAPID literals: drivers/abb/rapid.py parses and writes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import httpx
import numpy as np

from cellcal.geometry import T_from_abb
from drivers.errors import (
    DeviceFault,
    DriverConnectionError,
    DriverTimeout,
    ProtocolError,
)

__all__ = ["RobTarget", "RwsClient"]

_V2_ACCEPT = "application/hal+json;v=2.0"
_V2_FORM = "application/x-www-form-urlencoded;v=2.0"


@dataclass(frozen=True, eq=False)
class RobTarget:
    """A robtarget read from the controller. ``T``: (4, 4) pose of the requested tool in the
    requested coordinate frame, mm; ``config``: (cf1, cf4, cf6, cfx) axis configuration;
    ``raw``: the controller's fields as it sent them (strings)."""

    T: np.ndarray
    config: tuple[int, int, int, int]
    raw: dict = field(default_factory=dict)


class RwsClient:
    """A synchronous RWS client on httpx.

    ``base_url``: e.g. ``http://192.168.125.1`` (1.0) or ``https://192.168.125.1`` (2.0);
    ``version``: 1 or 2; ``timeout_s``: limit of every request (connect, read, write), s;
    ``transport``: an httpx transport to use instead of the network (tests: httpx.MockTransport).
    The first request logs in (digest challenge for 1.0); :meth:`logout` ends the session and
    :meth:`close` releases the connections (both idempotent).
    """

    def __init__(
        self,
        base_url: str,
        *,
        version: int = 1,
        username: str = "Default User",
        password: str = "robotics",
        timeout_s: float = 0.5,
        verify: bool | str = False,
        transport: httpx.BaseTransport | None = None,
    ):
        if version not in (1, 2):
            raise ValueError(f"RWS version {version!r} must be 1 or 2")
        if not (timeout_s and timeout_s > 0):
            raise ValueError(f"RWS timeout {timeout_s!r} s must be positive")
        self.base_url = base_url.rstrip("/")
        self.version = version
        self.timeout_s = float(timeout_s)
        if version == 1:
            auth: httpx.Auth = httpx.DigestAuth(username, password)
            headers = {"Accept": "application/json"}
        else:
            auth = httpx.BasicAuth(username, password)
            headers = {"Accept": _V2_ACCEPT}
        self._http = httpx.Client(
            base_url=self.base_url,
            auth=auth,
            headers=headers,
            timeout=httpx.Timeout(self.timeout_s),
            verify=verify,
            transport=transport,
        )
        self._closed = False

    # --- transport -------------------------------------------------------------------------

    @property
    def cookies(self) -> dict:
        """The session cookies the client holds (name -> value)."""
        return dict(self._http.cookies.items())

    def request(self, method: str, path: str, *, params: dict | None = None, data: dict | None = None,
                timeout_s: float | None = None) -> dict | None:
        """One RWS request; returns the parsed JSON body (None for an empty reply such as 204).

        Raises DriverConnectionError (refused, reset), DriverTimeout (no answer within the
        timeout), DeviceFault (the controller's error reply, with its code), ProtocolError (a
        body that is not the JSON RWS sends)."""
        if self._closed:
            raise DriverConnectionError(f"RWS client for {self.base_url} is closed")
        params = dict(params or {})
        if self.version == 1:
            params["json"] = "1"
        headers = {}
        content = None
        if data is not None:
            # Encoded here so that RWS 2.0 gets its versioned form media type.
            content = str(httpx.QueryParams(data)).encode()
            headers["Content-Type"] = _V2_FORM if self.version == 2 else "application/x-www-form-urlencoded"
        url = f"{self.base_url}{path}"
        try:
            resp = self._http.request(
                method, path, params=params, content=content, headers=headers,
                timeout=httpx.Timeout(timeout_s if timeout_s else self.timeout_s),
            )
        except httpx.TimeoutException as exc:
            raise DriverTimeout(f"RWS {method} {url}: no answer within {timeout_s or self.timeout_s:g} s") from exc
        except httpx.TransportError as exc:
            raise DriverConnectionError(f"RWS {method} {url}: {type(exc).__name__}: {exc or 'connection failed'}") from exc
        return self._process(method, url, resp)

    def _process(self, method: str, url: str, resp: httpx.Response) -> dict | None:
        body = None
        if resp.content:
            ctype = resp.headers.get("content-type", "")
            if "json" in ctype:
                try:
                    body = resp.json()
                except ValueError as exc:
                    raise ProtocolError(f"RWS {method} {url}: reply is not valid JSON ({exc})") from exc
        if resp.status_code < 400:
            return body
        code, msg = _status_of(body)
        what = f"RWS {method} {url}: HTTP {resp.status_code}"
        if resp.status_code == 401:
            raise DeviceFault(f"{what}: authentication failed (check user name and password){': ' + msg if msg else ''}", code)
        if resp.status_code == 503:
            raise DeviceFault(
                f"{what}: the controller refuses new sessions (too many active sessions: a client that "
                f"drops its session cookies opens one per request; log out idle clients){': ' + msg if msg else ''}",
                code if code is not None else 503,
            )
        raise DeviceFault(f"{what}: {msg or resp.reason_phrase}", code if code is not None else resp.status_code)

    def _get(self, path: str, params: dict | None = None) -> dict:
        body = self.request("GET", path, params=params)
        if not isinstance(body, dict):
            raise ProtocolError(f"RWS GET {self.base_url}{path}: no JSON object in the reply (JSON expected)")
        return body

    def _post(self, path: str, data: dict | None = None, params: dict | None = None) -> dict | None:
        return self.request("POST", path, params=params, data=data if data is not None else {})

    def _states(self, body: dict, path: str) -> list[dict]:
        """The list of state objects of a reply (1.0 ``_embedded._state``; 2.0 ``state`` or
        ``_embedded.resources``)."""
        if self.version == 1:
            items = (body.get("_embedded") or {}).get("_state")
        else:
            items = body.get("state")
            if items is None:
                items = (body.get("_embedded") or {}).get("resources")
        if not isinstance(items, list) or not items or not isinstance(items[0], dict):
            raise ProtocolError(f"RWS {self.base_url}{path}: reply has no state list ({sorted(body)})")
        return items

    def _first(self, path: str, params: dict | None = None, type_: str | None = None) -> dict:
        items = self._states(self._get(path, params), path)
        if type_ is not None:
            for it in items:
                if it.get("_type") == type_:
                    return it
            raise ProtocolError(f"RWS {self.base_url}{path}: no {type_!r} in reply (types {[i.get('_type') for i in items]})")
        return items[0]

    def _field(self, obj: dict, key: str, path: str) -> str:
        if key not in obj:
            raise ProtocolError(f"RWS {self.base_url}{path}: reply lacks field {key!r} (has {sorted(obj)})")
        return obj[key]

    # --- motion system -----------------------------------------------------------------------

    def robtarget(self, tool: str = "tool0", wobj: str = "wobj0", mechunit: str = "ROB_1",
                  coordinate: str = "Base") -> RobTarget:
        """Current robtarget of ``tool`` (in ``wobj`` for coordinate="Wobj"), as a RobTarget
        (T (4, 4) mm). ``coordinate``: Base, Word (sic, the RWS spelling of world), Tool, Wobj."""
        path = f"/rw/motionsystem/mechunits/{mechunit}/robtarget"
        st = self._first(path, {"tool": tool, "wobj": wobj, "coordinate": coordinate}, "ms-robtargets")
        try:
            xyz = [float(self._field(st, k, path)) for k in ("x", "y", "z")]
            q = [float(self._field(st, k, path)) for k in ("q1", "q2", "q3", "q4")]
            cfg = tuple(int(float(self._field(st, k, path))) for k in ("cf1", "cf4", "cf6", "cfx"))
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"RWS {self.base_url}{path}: robtarget value is not a number ({exc})") from exc
        try:
            T = T_from_abb(xyz, q)
        except ValueError as exc:
            raise ProtocolError(f"RWS {self.base_url}{path}: {exc}") from exc
        return RobTarget(T, cfg, dict(st))

    def jointtarget(self, mechunit: str = "ROB_1") -> np.ndarray:
        """(6,) robot axis angles, deg."""
        path = f"/rw/motionsystem/mechunits/{mechunit}/jointtarget"
        st = self._first(path, None, "ms-jointtarget")
        try:
            return np.array([float(self._field(st, f"rax_{i}", path)) for i in range(1, 7)])
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"RWS {self.base_url}{path}: joint value is not a number ({exc})") from exc

    # --- RAPID data --------------------------------------------------------------------------

    def _symbol_path(self, task: str, module: str, name: str) -> str:
        scope = f"{task}/{module}/{name}" if module else f"{task}/{name}"
        if self.version == 1:
            return f"/rw/rapid/symbol/data/RAPID/{scope}"
        return f"/rw/rapid/symbol/RAPID/{scope}/data"

    def read_symbol(self, task: str, module: str, name: str) -> str:
        """The value of RAPID data ``task/module/name`` as a RAPID literal string."""
        path = self._symbol_path(task, module, name)
        return str(self._field(self._first(path), "value", path))

    def write_symbol(self, task: str, module: str, name: str, literal: str) -> None:
        """Set RAPID data ``task/module/name`` to a RAPID ``literal`` (RWS takes mastership
        implicitly for the write in AUTO)."""
        path = self._symbol_path(task, module, name)
        if self.version == 1:
            self._post(path, {"value": literal}, {"action": "set"})
        else:
            self._post(path, {"value": literal})

    # --- RAPID execution ---------------------------------------------------------------------

    def execution_state(self) -> tuple[str, str]:
        """(ctrlexecstate "running"|"stopped", cycle "forever"|"asis"|"once"|...)."""
        path = "/rw/rapid/execution"
        st = self._first(path)
        return str(self._field(st, "ctrlexecstate", path)), str(st.get("cycle", ""))

    def _execution_action(self, action: str, data: dict) -> None:
        if self.version == 1:
            self._post("/rw/rapid/execution", data, {"action": action})
        else:
            self._post(f"/rw/rapid/execution/{action}", data)

    def start_rapid(self, cycle: str = "forever") -> None:
        """Start RAPID execution from the program pointer (regain=continue)."""
        self._execution_action("start", {
            "regain": "continue", "execmode": "continue", "cycle": cycle, "condition": "none",
            "stopatbp": "disabled", "alltaskbytsp": "false",
        })

    def stop_rapid(self, stopmode: str = "stop") -> None:
        """Stop RAPID execution (``stopmode`` stop: the arm stops on the path)."""
        self._execution_action("stop", {"stopmode": stopmode, "usetsp": "normal"})

    def reset_pp(self) -> None:
        """Move the program pointer to main."""
        self._execution_action("resetpp", {})

    # --- panel ---------------------------------------------------------------------------------

    def controller_state(self) -> str:
        """init, motoron, motoroff, guardstop, emergencystop, emergencystopreset or sysfail."""
        path = "/rw/panel/ctrlstate" if self.version == 1 else "/rw/panel/ctrl-state"
        return str(self._field(self._first(path), "ctrlstate", path))

    def set_motors(self, on: bool) -> None:
        """Motors on (True) or off (AUTO mode only)."""
        value = {"ctrl-state": "motoron" if on else "motoroff"}
        if self.version == 1:
            self._post("/rw/panel/ctrlstate", value, {"action": "setctrlstate"})
        else:
            self._post("/rw/panel/ctrl-state", value)

    def operation_mode(self) -> str:
        """INIT, AUTO_CH, MANF_CH, MANR, MANF, AUTO or UNDEF."""
        path = "/rw/panel/opmode"
        return str(self._field(self._first(path), "opmode", path))

    # --- mastership, session -------------------------------------------------------------------

    def _mastership(self, action: str, domain: str | None) -> None:
        if self.version == 1:
            path = "/rw/mastership" if domain is None else f"/rw/mastership/{domain}"
            self._post(path, {}, {"action": action})
        else:
            self._post(f"/rw/mastership/{domain or 'edit'}/{action}", {})

    def request_mastership(self, domain: str | None = None) -> None:
        """Request mastership: RWS 1.0 all domains (None) or one of cfg/motion/rapid;
        RWS 2.0 domain edit (None) or motion."""
        self._mastership("request", domain)

    def release_mastership(self, domain: str | None = None) -> None:
        """Release what :meth:`request_mastership` took."""
        self._mastership("release", domain)

    def logout(self) -> None:
        """End the controller session (GET /logout) and forget the cookies. Errors are raised."""
        try:
            self.request("GET", "/logout")
        finally:
            self._http.cookies.clear()

    def close(self) -> None:
        """Release the HTTP connections (no logout). Idempotent."""
        if not self._closed:
            self._closed = True
            self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _status_of(body) -> tuple[int | None, str]:
    """(code, msg) of an RWS error body: 1.0 ``_embedded.status``, 2.0 ``status``."""
    if not isinstance(body, dict):
        return None, ""
    st = (body.get("_embedded") or {}).get("status") or body.get("status") or {}
    if not isinstance(st, dict):
        return None, ""
    code = st.get("code")
    try:
        code = int(code) if code is not None else None
    except (TypeError, ValueError):
        code = None
    return code, str(st.get("msg", ""))
