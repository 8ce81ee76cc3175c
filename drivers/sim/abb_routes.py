"""The RWS resources of the fake ABB controller: which request reaches which operation of
drivers/sim/abb_controller.py FakeIRC5 (its ``op_*`` methods), for RWS 1.0 and 2.0.

Each router takes ``(fake, method, path, query, form, session, fmt)`` with the controller's
lock held and returns ``(status, items, extra headers)``: items (dicts) for the representation
of drivers/sim/abb_rws.py, None for 204, or ready-made bytes; an unknown resource is a 404
RwsError.

Endpoints (RWS 1.0 form): ``rw/motionsystem/mechunits/ROB_1/robtarget`` (``tool``, ``wobj``,
``coordinate`` = Base | Word | World | Wobj | Tool, default Wobj), ``.../jointtarget`` (deg),
``rw/rapid/symbol/data/RAPID/T_ROB1[/module]/{symbol}`` (GET; POST ``?action=set`` ``value=``),
``rw/rapid/tasks[/T_ROB1?action=activate|deactivate]``,
``rw/rapid/tasks/T_ROB1/motion?resource=robtarget``, ``rw/rapid/execution`` (GET; POST
``?action=start|stop|resetpp``), ``rw/panel/ctrlstate`` (GET; ``?action=setctrlstate``),
``rw/panel/opmode``, ``rw/panel/speedratio`` (GET; ``?action=setspeedratio``),
``rw/mastership[/cfg|motion|rapid]?action=request|release``, ``users/rmmp``,
``users/rmmp/poll``, ``rw/iosystem/signals/Local/DRV_1/{DRV1K1|DO_SCAN|AO_SPEED}``,
``POST /subscription`` (201 + the ``ws://.../poll/N`` link and a Location header; there is NO
WebSocket server behind it), ``GET /logout``, ``GET /``. RWS 2.0 (docs/protocols/robots.md
A.2): actions are path segments (``rw/rapid/execution/start``, ``rw/mastership/edit/request``,
``rw/iosystem/signals/.../set-value``), ``rw/rapid/symbol/RAPID/{task/module/symbol}/data``,
``rw/panel/ctrl-state``.
"""

from __future__ import annotations

import re

from drivers.sim.abb_http import Session
from drivers.sim.abb_rws import E_BAD_ARG, E_NOT_FOUND, RwsError, field

__all__ = ["ROUTES", "route_v1", "route_v2"]

_RE_ROBT = re.compile(r"^/rw/motionsystem/mechunits/([^/]+)/robtarget$")
_RE_JOINT = re.compile(r"^/rw/motionsystem/mechunits/([^/]+)/jointtarget$")
_RE_SIG = re.compile(r"^/rw/iosystem/signals/(.+?)$")


def _common_get(fake, path: str, query: dict, fmt: str, session: Session):
    """The GET resources both versions spell alike: (status, items, headers), None if not one."""
    if path == "/logout":
        fake.op_logout(session)
        return 204, None, {}
    m = _RE_SIG.match(path)
    if m:
        return 200, fake.op_signal(m.group(1)), {}
    items = _common_items(fake, path, query, fmt)
    return None if items is None else (200, items, {})


def _common_items(fake, path: str, query: dict, fmt: str):
    m = _RE_ROBT.match(path)
    if m:
        return fake.op_robtarget(m.group(1), query, fmt)
    m = _RE_JOINT.match(path)
    if m:
        return fake.op_jointtarget(m.group(1))
    if path == "/rw/rapid/execution":
        return fake.op_execution()
    if path == "/rw/rapid/tasks":
        return fake.op_tasks()
    if path == "/rw/panel/opmode":
        return fake.op_opmode()
    if path == "/rw/panel/speedratio":
        return fake.op_speedratio()
    if path == "/rw/mastership":
        return fake.op_mastership()
    if path == "/":
        return [{"_type": "rws-root", "_title": "root", "rws-version": str(fake.rws_version)}]
    return None


def route_v1(fake, method: str, path: str, query: dict, form: dict, session: Session, fmt: str):
    """RWS 1.0: actions as ``?action=...`` (docs/protocols/robots.md A.1)."""
    action = field(query, "action")
    if method == "GET":
        if path == "/rw/panel/ctrlstate":
            return 200, fake.op_ctrlstate(), {}
        if path.startswith("/rw/rapid/symbol/data/RAPID/"):
            return 200, fake.op_symbol_get(path[len("/rw/rapid/symbol/data/RAPID/"):]), {}
        m = re.match(r"^/rw/rapid/tasks/([^/]+)/motion$", path)
        if m and field(query, "resource") == "robtarget":
            return 200, fake.op_task_robtarget(m.group(1), query, fmt), {}
        if path == "/users/rmmp/poll":
            return 200, fake.op_rmmp_poll(session), {}
        reply = _common_get(fake, path, query, fmt, session)
        if reply is not None:
            return reply
    elif method == "POST":
        if path.startswith("/rw/rapid/symbol/data/RAPID/") and action == "set":
            fake.op_symbol_set(path[len("/rw/rapid/symbol/data/RAPID/"):], form, session)
            return 204, None, {}
        if path == "/rw/rapid/execution":
            if action == "start":
                fake.op_exec_start(form, session)
            elif action == "stop":
                fake.op_exec_stop(form)
            elif action == "resetpp":
                fake.op_exec_resetpp()
            else:
                raise RwsError(400, E_BAD_ARG, f"Unknown execution action {action!r}")
            return 204, None, {}
        m = re.match(r"^/rw/rapid/tasks/([^/]+)$", path)
        if m:
            fake.op_task_action(m.group(1), action)
            return 204, None, {}
        if path == "/rw/panel/ctrlstate" and action == "setctrlstate":
            fake.op_set_ctrlstate(form)
            return 204, None, {}
        if path == "/rw/panel/speedratio" and action == "setspeedratio":
            fake.op_set_speedratio(form)
            return 204, None, {}
        if re.match(r"^/rw/mastership(/(cfg|motion|rapid))?$", path):
            fake.op_mastership_action(action, session)
            return 204, None, {}
        if path == "/users/rmmp":
            fake.op_rmmp_request(form, session)
            return 202, None, {}
        m = _RE_SIG.match(path)
        if m and action == "set":
            fake.op_set_signal(m.group(1), form)
            return 204, None, {}
        if path == "/subscription":
            body, link = fake.subscription_body(form)
            return 201, body, {"Location": link, "ctype": "application/xhtml+xml"}
    raise RwsError(404, E_NOT_FOUND, f"Resource {method} {path} not found")


def route_v2(fake, method: str, path: str, query: dict, form: dict, session: Session, fmt: str):
    """RWS 2.0: actions are path segments (docs/protocols/robots.md A.2)."""
    if method == "GET":
        if path == "/rw/panel/ctrl-state":
            return 200, fake.op_ctrlstate(), {}
        m = re.match(r"^/rw/rapid/symbol/RAPID/(.+)/data$", path)
        if m:
            return 200, fake.op_symbol_get(m.group(1)), {}
        if path == "/users/rmmp":
            return 200, fake.op_rmmp_poll(session), {}
        reply = _common_get(fake, path, query, fmt, session)
        if reply is not None:
            return reply
    elif method == "POST":
        m = re.match(r"^/rw/rapid/symbol/RAPID/(.+)/data$", path)
        if m:
            fake.op_symbol_set(m.group(1), form, session)
            return 204, None, {}
        m = re.match(r"^/rw/rapid/execution/(start|stop|resetpp)$", path)
        if m:
            {"start": lambda: fake.op_exec_start(form, session), "stop": lambda: fake.op_exec_stop(form),
             "resetpp": fake.op_exec_resetpp}[m.group(1)]()
            return 204, None, {}
        if path == "/rw/panel/ctrl-state":
            fake.op_set_ctrlstate(form)
            return 204, None, {}
        m = re.match(r"^/rw/mastership/(edit|motion)/(request|release)$", path)
        if m:
            fake.op_mastership_action(m.group(2), session)
            return 204, None, {}
        if path == "/users/rmmp":
            fake.op_rmmp_request(form, session)
            return 202, None, {}
        m = re.match(r"^/rw/iosystem/signals/(.+)/set-value$", path)
        if m:
            fake.op_set_signal(m.group(1), form)
            return 204, None, {}
    raise RwsError(404, E_NOT_FOUND, f"Resource {method} {path} not found")


#: The router of each RWS version.
ROUTES = {1: route_v1, 2: route_v2}
