"""RAPID literals (drivers/abb/rapid.py): the one parser and formatter the driver and the
controller fake share. No network."""

from __future__ import annotations

import numpy as np
import pytest

from cellcal.geometry import exp_so3, make_T, rotation_error_deg
from drivers.abb.rapid import (
    EXTAX_UNDEFINED,
    LiteralError,
    format_literal,
    parse_literal,
    parse_num,
    parse_robtarget,
    parse_string,
    parse_tooldata,
    parse_wobjdata,
    quote_string,
    robtarget_literal,
)
from drivers.errors import ProtocolError

EAX = ",".join(["9E+09"] * 6)


def test_literal_round_trip_and_errors():
    lit = f"[[1.5,-2,3E+02],[1,0,0,0],[0,-1,0,1],[{EAX}]]"
    v = parse_literal("robtarget", lit)
    assert v[0] == [1.5, -2.0, 300.0] and v[2] == [0.0, -1.0, 0.0, 1.0]
    assert parse_literal("robtarget", format_literal(v)) == v
    assert format_literal(parse_literal("string", '"a""b\\\\c"')) == '"a""b\\\\c"'
    assert parse_literal("bool", "true") is True
    for rtype, bad in (("num", "1.2.3"), ("num", '"1"'), ("string", '"open'), ("bool", "1"),
                       ("string", '"' + "x" * 81 + '"'), ("robtarget", "[[1,2,3],[1,0,0,0],[0,0,0,0]]")):
        with pytest.raises(LiteralError):
            parse_literal(rtype, bad)


def test_robtarget_literal_round_trip():
    rng = np.random.default_rng(11)
    for _ in range(50):
        T = make_T(exp_so3(rng.uniform(-3, 3, 3)), rng.uniform(-2000, 2000, 3))
        cfg = tuple(int(v) for v in rng.integers(-3, 4, 4))
        lit = robtarget_literal(T, cfg)
        assert "e" not in lit.lower().replace("9e+09", "")  # fixed point, no exponent
        T2, cfg2, ext = parse_robtarget(lit)
        assert cfg2 == cfg
        np.testing.assert_allclose(T2[:3, 3], T[:3, 3], atol=1e-6)  # mm (6 decimals)
        assert rotation_error_deg(T2[:3, :3], T[:3, :3]) < 1e-6  # deg (9-decimal quaternion)
        np.testing.assert_array_equal(ext, np.full(6, 9e9))


def test_robtarget_literal_shape_and_parse_controller_style():
    lit = robtarget_literal(np.eye(4), (0, 0, 0, 1))
    assert lit == "[[0,0,0],[1,0,0,0],[0,0,0,1],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]]"
    T, cfg, _ = parse_robtarget("[[515,0,712.5],[0.5,-0.5,0.5,0.5],[0,0,0,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]]")
    np.testing.assert_allclose(T[:3, 3], [515, 0, 712.5])
    assert cfg == (0, 0, 0, 0)
    with pytest.raises(ProtocolError, match="robtarget"):
        parse_robtarget("[[1,2,3],[1,0,0,0]]")
    with pytest.raises(ProtocolError):
        parse_robtarget("[[1,2,3],[0,0,0,0],[0,0,0,0],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]]")  # zero quaternion


def test_num_and_string_literals():
    assert parse_num("3") == 3.0 and parse_num("-1.5E+02") == -150.0 and parse_num(" 0.25 ") == 0.25
    with pytest.raises(ProtocolError):
        parse_num("[1,2]")
    for s in ["", "plain", 'he said "hi"', "back\\slash", "ERR_ROBLIMIT: 1213"]:
        assert parse_string(quote_string(s)) == s
    assert quote_string('a"b') == '"a""b"'
    with pytest.raises(ProtocolError):
        parse_string("noquotes")
    assert EXTAX_UNDEFINED == 9e9


def test_tooldata_and_wobjdata_literals():
    robhold, T = parse_tooldata("[TRUE,[[0,0,100],[0.7071068,0,0,0.7071068]],[1,[0,0,1],[1,0,0,0],0,0,0]]")
    assert robhold is True
    np.testing.assert_allclose(T[:3, 3], [0, 0, 100])
    np.testing.assert_allclose(T[:3, 0], [0, 1, 0], atol=1e-6)  # 90 deg about z
    robhold, T = parse_wobjdata('[FALSE,TRUE,"ROB_1",[[10,0,0],[1,0,0,0]],[[0,5,0],[0,0,0,1]]]')
    assert robhold is False
    # uframe @ oframe: oframe is turned 180 deg about z, then offset (0, 5, 0) in uframe.
    np.testing.assert_allclose(T[:3, 3], [10, 5, 0])
    np.testing.assert_allclose(T[:3, 0], [-1, 0, 0], atol=1e-9)
    with pytest.raises(ProtocolError, match="tooldata"):
        parse_tooldata("[TRUE,[[0,0,100],[1,0,0,0]]]")
    with pytest.raises(ProtocolError, match="wobjdata"):
        parse_wobjdata("[[0,0,0],[1,0,0,0]]")


@pytest.mark.parametrize("bad", ["[", "[1,", "[[1,2,3],[1,0,0,0],[0,0,0,0],[1,2,3,4,5,", "]", ","])
def test_unfinished_aggregate_is_a_literal_error(bad):
    # An aggregate cut short is refused by name (the fake answers 400), not an IndexError.
    with pytest.raises(LiteralError, match="missing|unexpected"):
        parse_literal("robtarget", bad)


def test_driver_and_fake_read_each_other():
    """What the driver writes the fake parses to the same numbers, and what the fake prints the
    driver reads back: one parser on both sides."""
    T = make_T(exp_so3([0.3, -0.2, 0.1]), [515.25, -40.0, 712.5])
    lit = robtarget_literal(T, (0, -1, 2, 1))
    value = parse_literal("robtarget", lit)
    assert value[2] == [0.0, -1.0, 2.0, 1.0] and value[3] == [9e9] * 6
    T2, cfg, _ = parse_robtarget(format_literal(value))
    assert cfg == (0, -1, 2, 1)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3], atol=1e-6)  # mm: 6 decimals, printed with 9 digits
    assert rotation_error_deg(T2, T) < 1e-5  # deg
    assert parse_string(format_literal('say ""x"" \\')) == 'say ""x"" \\'
    # A literal error is a ProtocolError for the driver and a ValueError for the fake's checks.
    with pytest.raises(ProtocolError):
        parse_num('"1"')
    assert issubclass(LiteralError, ValueError)
