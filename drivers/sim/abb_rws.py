"""RWS resource representations of the fake ABB controller (drivers/sim/abb_controller.py) and
its error replies: RWS 1.0 ``?json=1`` JSON and XHTML, RWS 2.0 hal+json (docs/protocols/robots.md
A.1, A.2, B.1).

An item is a dict with ``_type``, ``_title`` and the resource's fields; every value goes out as a
string (nums printed as RAPID prints them). Errors: ``{"_embedded": {"status": {"code", "msg"}}}``
(1.0), ``{"status": {...}}`` (2.0) or an XHTML ``div.status``. The error ``code`` numbers are
this fake's own negative stand-ins, not RobotWare's.
"""

from __future__ import annotations

import html
import json

from drivers.abb.rapid import format_num

__all__ = [
    "E_AUTH", "E_BAD_ARG", "E_IO_ACCESS", "E_MASTERSHIP", "E_NOT_FOUND", "E_SESSIONS", "E_STATE", "RwsError",
    "field", "render_error", "render_json_v1", "render_json_v2", "render_xhtml", "robtarget_item",
]

# The fake's own RWS error codes (negative like the controller's HRESULT-style codes).
E_NOT_FOUND = -1073445859
E_BAD_ARG = -1073445865
E_MASTERSHIP = -1073445860
E_STATE = -1073442812
E_IO_ACCESS = -1073445881  # the code of "IO write rejected by access level" (abb_robot_client#11)
E_SESSIONS = -1073445880
E_AUTH = -1073445876


class RwsError(Exception):
    """An RWS error reply: HTTP ``status``, the controller's ``code`` and ``msg``."""

    def __init__(self, status: int, code: int, msg: str):
        super().__init__(msg)
        self.status = status
        self.code = code
        self.msg = msg


def field(params: dict, key: str, default=None):
    """The first value of ``key`` in parsed query or form ``params`` (parse_qs), else ``default``."""
    v = params.get(key)
    return v[0] if v else default


def robtarget_item(rtype: str, title: str, value: list, fmt: str) -> dict:
    """The item of a robtarget ``value`` (nested lists as drivers/abb/rapid.py parses them)."""
    (x, y, z), q, cf, ex = value
    item = {"_type": rtype, "_title": title}
    item.update({"x": format_num(x), "y": format_num(y), "z": format_num(z)})
    item.update({f"q{i + 1}": format_num(v) for i, v in enumerate(q)})
    item.update({k: format_num(v) for k, v in zip(("cf1", "cf4", "cf6", "cfx"), cf)})
    # abb_robot_client reads eaxa..eaxf from the JSON; ABB's XHTML sample spells eax_a.
    sep = "_" if fmt == "xhtml" else ""
    item.update({f"eax{sep}{c}": format_num(v) for c, v in zip("abcdef", ex)})
    return item


# ---------------------------------------------------------------------- representations


def _strs(item: dict) -> dict:
    return {k: (v if isinstance(v, str) else format_num(v) if isinstance(v, (int, float)) else v)
            for k, v in item.items()}


def render_json_v1(items: list[dict], base: str) -> bytes:
    """RWS 1.0 ``?json=1``: ``{"_links":..., "_embedded": {"_state": [items]}}``, every value a string."""
    return json.dumps({"_links": {"base": {"href": base}},
                       "_embedded": {"_state": [_strs(i) for i in items]}}).encode()


def render_json_v2(items: list[dict], base: str, as_list: bool = False) -> bytes:
    """RWS 2.0 hal+json: single resources in ``state[]``, lists in ``_embedded.resources[]``."""
    body = {"_links": {"base": {"href": base}}}
    if as_list:
        body["_embedded"] = {"resources": [_strs(i) for i in items]}
    else:
        body["state"] = [_strs(i) for i in items]
    return json.dumps(body).encode()


def render_xhtml(items: list[dict], base: str) -> bytes:
    """The XHTML form: ``<li class="_type" title="_title"><span class="key">value</span>...``."""
    lis = []
    for it in items:
        spans = "".join(f'<span class="{html.escape(k)}">{html.escape(str(_strs({k: v})[k]))}</span>'
                        for k, v in it.items() if not k.startswith("_"))
        lis.append(f'<li class="{html.escape(it["_type"])}" title="{html.escape(it.get("_title", ""))}">'
                   f'<a href="" rel="self"></a>{spans}</li>')
    return ('<?xml version="1.0" encoding="utf-8"?>\n<html xmlns="http://www.w3.org/1999/xhtml">'
            f'<head><title>RWS</title><base href="{html.escape(base)}"/></head><body>'
            f'<div class="state"><a href="" rel="self"></a><ul>{"".join(lis)}</ul></div></body></html>').encode()


def render_error(err: RwsError, fmt: str, base: str) -> bytes:
    """An error body in the requested representation (``json1``, ``json2`` or ``xhtml``)."""
    status = {"code": err.code, "msg": err.msg}
    if fmt == "json1":
        return json.dumps({"_links": {"base": {"href": base}}, "_embedded": {"_type": "status", "status": status}}).encode()
    if fmt == "json2":
        return json.dumps({"_links": {"base": {"href": base}}, "status": status}).encode()
    return ('<?xml version="1.0" encoding="utf-8"?>\n<html xmlns="http://www.w3.org/1999/xhtml"><body>'
            f'<div class="status"><span class="code">{err.code}</span>'
            f'<span class="msg">{html.escape(err.msg)}</span></div></body></html>').encode()
