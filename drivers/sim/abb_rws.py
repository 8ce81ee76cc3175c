"""Helpers of the fake ABB controller (drivers/sim/abb.py): RAPID data literals, RWS
representations (RWS 1.0 ``?json=1`` JSON and XHTML, RWS 2.0 hal+json) and HTTP Digest.

RAPID literals (what RWS reads and writes as ``value``): ``num`` (``515``, ``-0.5``,
``9E+09``), ``bool`` (``TRUE``/``FALSE``), ``string`` (``"tool0"``, a ``"`` inside is written
``""`` and a backslash ``\\\\``) and aggregates in brackets. A RAPID type is a *shape*: a nested
list of leaf kinds, e.g. robtarget ``[[x,y,z],[q1,q2,q3,q4],[cf1,cf4,cf6,cfx],[e1..e6]]``.
:func:`parse_literal` turns a literal into nested Python lists checked against the shape,
:func:`format_literal` writes it back the way RAPID prints it.
"""

from __future__ import annotations

import hashlib
import html
import json
import re
import secrets

__all__ = [
    "RAPID_TYPES", "DigestChallenger", "LiteralError", "RwsError", "format_literal", "format_num",
    "parse_literal", "render_error", "render_json_v1", "render_json_v2", "render_xhtml",
]

# Leaf kinds: "num", "bool", "string". A list is an aggregate whose items have those shapes.
_POS = ["num"] * 3
_ORIENT = ["num"] * 4
_POSE = [_POS, _ORIENT]
RAPID_TYPES: dict[str, object] = {
    "num": "num",
    "dnum": "num",
    "bool": "bool",
    "string": "string",
    "pos": _POS,
    "orient": _ORIENT,
    "pose": _POSE,
    "robtarget": [_POS, _ORIENT, ["num"] * 4, ["num"] * 6],
    "jointtarget": [["num"] * 6, ["num"] * 6],
    "tooldata": ["bool", _POSE, ["num", _POS, _ORIENT, "num", "num", "num"]],
    "wobjdata": ["bool", "bool", "string", _POSE, _POSE],
}

STRING_MAX = 80  # RAPID strings hold at most 80 characters

_NUM_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


class LiteralError(ValueError):
    """A RAPID literal that does not parse or does not fit the data type."""


class RwsError(Exception):
    """An RWS error reply: HTTP ``status``, the controller's ``code`` and ``msg``."""

    def __init__(self, status: int, code: int, msg: str):
        super().__init__(msg)
        self.status = status
        self.code = code
        self.msg = msg


# ---------------------------------------------------------------------- RAPID literals


def _tokens(text: str):
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
        elif c in "[],":
            yield c, c
            i += 1
        elif c == '"':
            j = i + 1
            out = []
            while True:
                if j >= n:
                    raise LiteralError("unterminated string")
                if text[j] == '"':
                    if j + 1 < n and text[j + 1] == '"':
                        out.append('"')
                        j += 2
                        continue
                    break
                if text[j] == "\\" and j + 1 < n and text[j + 1] == "\\":
                    out.append("\\")
                    j += 2
                    continue
                out.append(text[j])
                j += 1
            yield "string", "".join(out)
            i = j + 1
        else:
            m = _NUM_RE.match(text, i)
            if m:
                yield "num", float(m.group(0))
                i = m.end()
                continue
            m = re.compile(r"[A-Za-z_]\w*").match(text, i)
            if m and m.group(0).upper() in ("TRUE", "FALSE"):
                yield "bool", m.group(0).upper() == "TRUE"
                i = m.end()
                continue
            raise LiteralError(f"unexpected {text[i:i + 12]!r} at character {i}")


def _parse_value(toks: list, k: int):
    kind, val = toks[k]
    if kind == "[":
        items = []
        k += 1
        if k < len(toks) and toks[k][0] == "]":
            return items, k + 1
        while True:
            item, k = _parse_value(toks, k)
            items.append(item)
            if k >= len(toks):
                raise LiteralError("missing ']'")
            if toks[k][0] == ",":
                k += 1
                continue
            if toks[k][0] == "]":
                return items, k + 1
            raise LiteralError(f"expected ',' or ']', got {toks[k][1]!r}")
    if kind in ("num", "bool", "string"):
        return (kind, val), k + 1
    raise LiteralError(f"unexpected {val!r}")


def _check(shape, value, where: str):
    if isinstance(shape, list):
        if not isinstance(value, list):
            raise LiteralError(f"{where}: expected an aggregate of {len(shape)} components")
        if len(value) != len(shape):
            raise LiteralError(f"{where}: expected {len(shape)} components, got {len(value)}")
        return [_check(s, v, f"{where}[{i + 1}]") for i, (s, v) in enumerate(zip(shape, value))]
    if isinstance(value, list):
        raise LiteralError(f"{where}: expected a {shape}, got an aggregate")
    kind, val = value
    if kind != shape:
        raise LiteralError(f"{where}: expected a {shape}, got a {kind}")
    if kind == "string" and len(val) > STRING_MAX:
        raise LiteralError(f"{where}: string longer than {STRING_MAX} characters")
    return val


def parse_literal(rapid_type: str, text: str):
    """Parse ``text`` as a value of ``rapid_type`` (a key of RAPID_TYPES): a float, bool, str
    or nested lists of them. Raises LiteralError naming the component that is wrong."""
    shape = RAPID_TYPES[rapid_type]
    toks = list(_tokens(text))
    if not toks:
        raise LiteralError("empty value")
    value, k = _parse_value(toks, 0)
    if k != len(toks):
        raise LiteralError(f"trailing {toks[k][1]!r} after the value")
    return _check(shape, value, rapid_type)


def format_num(v: float) -> str:
    """A num as RAPID prints it: integers without a decimal point, 9E+09 style exponents."""
    v = float(v)
    if v == int(v) and abs(v) < 1e7:
        return str(int(v))
    return f"{v:.9g}".replace("e", "E")


def format_literal(value) -> str:
    if isinstance(value, list):
        return "[" + ",".join(format_literal(v) for v in value) + "]"
    if isinstance(value, bool):
        return "TRUE" if value else "FALSE"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '""') + '"'
    return format_num(value)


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
