"""RAPID data literals: the values RWS reads and writes as ``value`` (docs/protocols/robots.md A.1).

Leaves: ``num`` (``515``, ``-0.5``, ``9E+09``), ``bool`` (``TRUE``/``FALSE``, any case) and
``string`` (``"tool0"``; a ``"`` inside is written ``""`` and a backslash ``\\\\``; at most
:data:`STRING_MAX` characters). Aggregates are in brackets. A RAPID type is a *shape*: a nested
list of leaf kinds (:data:`RAPID_TYPES`), e.g. robtarget
``[[x,y,z],[q1,q2,q3,q4],[cf1,cf4,cf6,cfx],[eax_a..eax_f]]``.

:func:`parse_literal` turns a literal into nested Python values checked against the shape and
:func:`format_literal` writes such values back the way RAPID prints them (the controller fake
does both). The typed helpers below them are what the driver reads and writes: poses (4, 4) in
mm from robtarget / tooldata / wobjdata, nums, strings, and robtarget literals of a fixed
precision. Every refusal is a :class:`LiteralError` naming the type and the component.
"""

from __future__ import annotations

import math
import re

import numpy as np

from cellcal.geometry import T_from_abb, T_to_abb
from drivers.errors import ProtocolError

__all__ = [
    "EXTAX_UNDEFINED", "RAPID_TYPES", "STRING_MAX", "LiteralError", "format_literal", "format_num",
    "parse_literal", "parse_num", "parse_robtarget", "parse_string", "parse_tooldata", "parse_wobjdata",
    "pose_T", "quote_string", "robtarget_literal", "tooldata_T", "wobjdata_T",
]

#: Undefined external axis value in a RAPID robtarget.
EXTAX_UNDEFINED = 9e9

#: RAPID strings hold at most 80 characters.
STRING_MAX = 80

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

_NUM_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_WORD_RE = re.compile(r"[A-Za-z_]\w*")


class LiteralError(ProtocolError, ValueError):
    """A RAPID literal that does not parse or does not fit its data type (a ProtocolError when
    the controller sent it; the controller fake answers it with 400)."""


# ---------------------------------------------------------------------- parse and format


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
            m = _WORD_RE.match(text, i)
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
            if k >= len(toks):
                raise LiteralError("missing ']'")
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
    toks = list(_tokens(str(text)))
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
    """The RAPID literal of a value as :func:`parse_literal` returns it (nested lists, float,
    bool, str)."""
    if isinstance(value, list):
        return "[" + ",".join(format_literal(v) for v in value) + "]"
    if isinstance(value, bool):
        return "TRUE" if value else "FALSE"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '""') + '"'
    return format_num(value)


# ---------------------------------------------------------------------- poses of values


def pose_T(pose_value, what: str = "pose") -> np.ndarray:
    """(4, 4) transform, mm, of a RAPID pose value ``[[x,y,z],[q1,q2,q3,q4]]`` (q1 the scalar;
    the quaternion is normalised). LiteralError naming ``what`` for a zero quaternion."""
    try:
        return T_from_abb(pose_value[0], pose_value[1])
    except ValueError as exc:
        raise LiteralError(f"{what}: {exc}") from exc


def tooldata_T(value) -> tuple[bool, np.ndarray]:
    """(robhold, T_flange_tcp (4, 4) mm: the ``tframe``) of a parsed tooldata value."""
    return value[0], pose_T(value[1], "tooldata tframe")


def wobjdata_T(value) -> tuple[bool, np.ndarray]:
    """(robhold, T_world_wobj (4, 4) mm = uframe @ oframe) of a parsed wobjdata value."""
    return value[0], pose_T(value[3], "wobjdata uframe") @ pose_T(value[4], "wobjdata oframe")


# ---------------------------------------------------------------------- typed literals


def _parse_as(rapid_type: str, literal: str):
    try:
        return parse_literal(rapid_type, literal)
    except LiteralError as exc:
        raise LiteralError(f"not a RAPID {rapid_type} literal ({exc}): {str(literal)[:120]!r}") from None


def parse_num(literal: str) -> float:
    """The value of a RAPID num literal, e.g. ``"3"``, ``"-1.5E+02"``."""
    return _parse_as("num", literal)


def quote_string(s: str) -> str:
    """The RAPID string literal of ``s``: in quotes, ``"`` and ``\\`` doubled."""
    return format_literal(str(s))


def parse_string(literal: str) -> str:
    """The text of a RAPID string literal (inverse of :func:`quote_string`)."""
    return _parse_as("string", literal)


def parse_robtarget(literal: str) -> tuple[np.ndarray, tuple[int, int, int, int], np.ndarray]:
    """(T (4, 4) mm, config (cf1, cf4, cf6, cfx), extax (6,)) of a RAPID robtarget literal."""
    trans, rot, cfg, ext = _parse_as("robtarget", literal)
    T = pose_T([trans, rot], f"robtarget literal {str(literal)[:120]!r}")
    return T, tuple(int(c) for c in cfg), np.array(ext)


def parse_tooldata(literal: str) -> tuple[bool, np.ndarray]:
    """(robhold, T_flange_tcp (4, 4) mm) of a RAPID tooldata literal
    ``[robhold,[[x,y,z],[q1..q4]],[mass,[cog],[aom],ix,iy,iz]]``."""
    return tooldata_T(_parse_as("tooldata", literal))


def parse_wobjdata(literal: str) -> tuple[bool, np.ndarray]:
    """(robhold, T_world_wobj (4, 4) mm = uframe @ oframe) of a RAPID wobjdata literal
    ``[robhold,ufprog,"ufmec",[[uframe]],[[oframe]]]``."""
    return wobjdata_T(_parse_as("wobjdata", literal))


def _fixed(v: float, decimals: int) -> str:
    """A RAPID num literal in fixed point (no exponent), trailing zeros dropped."""
    if not math.isfinite(v):
        raise ValueError(f"{v} is not a finite number for a RAPID literal")
    s = f"{v:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def robtarget_literal(T: np.ndarray, config=(0, 0, 0, 0), extax=None) -> str:
    """The RAPID robtarget literal of pose ``T`` ((4, 4), mm): ``[[x,y,z],[q1,q2,q3,q4],
    [cf1,cf4,cf6,cfx],[eax_a..eax_f]]``, 6 decimals in mm (1 nm), 9 in the quaternion;
    external axes 9E+09 (none) unless ``extax`` (6,) is given."""
    trans, q = T_to_abb(np.asarray(T, dtype=float))
    cfg = [int(c) for c in config]
    if len(cfg) != 4:
        raise ValueError(f"robtarget config {config!r} must have 4 integers (cf1, cf4, cf6, cfx)")
    ext = (["9E+09"] * 6 if extax is None
           else [_fixed(float(e), 6) if float(e) < 8.9e9 else "9E+09" for e in extax])
    if len(ext) != 6:
        raise ValueError(f"robtarget external axes {extax!r} must have 6 values")
    return (
        "[[" + ",".join(_fixed(v, 6) for v in trans) + "],"
        "[" + ",".join(_fixed(v, 9) for v in q) + "],"
        "[" + ",".join(str(c) for c in cfg) + "],"
        "[" + ",".join(ext) + "]]"
    )
