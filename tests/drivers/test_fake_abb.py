"""The fake ABB controller (drivers/sim/abb.py) against the real abb-robot-client 0.4.0 (RWS 1.0
over requests + digest, EGM over UDP), httpx for RWS 2.0, and CellCal.mod (the module the fake
emulates). Fakes run in-process (pure-Python clients; no ur_rtde here), except the CLI test."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import requests
from abb_robot_client.egm import EGM
from abb_robot_client.rws import RWS, ABBException

from cellcal.geometry import (
    T_from_abb,
    make_T,
    rotation_error_deg,
    translation_error_mm,
)
from drivers.abb.rapid import parse_literal, robtarget_literal
from drivers.sim.abb_controller import CC_MSG, CELLCAL_SYMBOLS, ERRNO_STANDIN, FakeIRC5
from drivers.sim.abb_rws import E_BAD_ARG, E_MASTERSHIP, E_NOT_FOUND
from drivers.sim.motion import MotionSettings, pseudo_joints_deg

from waiting import ManualClock, wait_until

ROOT = Path(__file__).resolve().parents[2]
MODULE = ROOT / "deploy" / "abb" / "CellCal.mod"
# A fast arm so that the moves of these tests take a few tenths of a second.
FAST = MotionSettings(max_speed_mm_s=1000.0, accel_mm_s2=4000.0)


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def T_home():
    from cellcal.sim import paper_cell, sample_tool_poses

    return sample_tool_poses(paper_cell(), 1, np.random.default_rng(7))[0]


@pytest.fixture
def make_fake(T_home):
    fakes = []

    def make(**kw):
        kw.setdefault("rws_port", 0)
        kw.setdefault("egm_port", None)
        kw.setdefault("T_home", T_home)
        kw.setdefault("settings", FAST)
        f = FakeIRC5(**kw).start()
        fakes.append(f)
        return f

    yield make
    for f in fakes:
        f.stop()


@pytest.fixture
def fake(make_fake):
    return make_fake(control_port=0)


@pytest.fixture
def client(fake):
    c = RWS(fake.base_url)
    yield c
    c._session.close()


# s: bound on every wait for the fake; a test fails past it and never sleeps for it (a loaded
# 2-core machine can be seconds late). Faults are injected on conditions (a request inside the
# stall), stalls and downs are ended by command, and a move to be interrupted runs on a clock the
# test advances (ManualClock), so no test races a timer.
WAIT_S = 30.0


@pytest.fixture
def arm(make_fake):
    """(fake with a hand-advanced arm clock and a control port, that ManualClock, an RWS client)."""
    clock = ManualClock()
    fake = make_fake(control_port=0, clock=clock)
    c = RWS(fake.base_url)
    yield fake, clock, c
    c._session.close()


def advance_until(clock: ManualClock, pred, what: str, step_s: float = 0.5):
    """Advance the arm ``step_s`` at a time until ``pred()`` holds (the fake's loop acts between)."""

    def step():
        clock.advance(step_s)
        return pred()

    return wait_until(step, WAIT_S, what)


def on_its_way(fake, T_start: np.ndarray, mm: float = 5.0) -> bool:
    """True once the fake's arm is more than ``mm`` from ``T_start`` (mid-move)."""
    return float(np.linalg.norm(fake.motion.pose()[:3, 3] - T_start[:3, 3])) > mm


def command_move(c: RWS, T_target: np.ndarray, speed_mm_s: float) -> int:
    """The CellCal handshake with the client's own calls: target, speed, then cc_seq last."""
    c.set_rapid_variable("cc_target", robtarget_literal(T_target))
    c.set_rapid_variable("cc_speed", f"{speed_mm_s:g}")
    seq = int(float(c.get_rapid_variable("cc_done"))) + 1
    c.set_rapid_variable("cc_seq", str(seq))
    return seq


def offset(T: np.ndarray, dx_mm: float, dy_mm: float = 0.0, dz_mm: float = 0.0) -> np.ndarray:
    T2 = T.copy()
    T2[:3, 3] += [dx_mm, dy_mm, dz_mm]
    return T2


def control(fake: FakeIRC5, msg: dict) -> dict:
    with socket.create_connection(fake.control_address, timeout=WAIT_S) as s:
        s.sendall((json.dumps(msg) + "\n").encode())
        return json.loads(s.makefile("rb").readline())


# ---------------------------------------------------------------------- RWS 1.0 with abb-robot-client


def test_robtarget_and_jointtarget_match_the_simulated_arm(fake, client, T_home):
    rt = client.get_robtarget()
    T = T_from_abb(rt.trans, rt.rot)
    assert translation_error_mm(T, T_home) < 1e-3  # mm: 9 significant digits on the wire
    assert rotation_error_deg(T, T_home) < 1e-5
    assert np.all(rt.extax == 9e9)
    jt = client.get_jointtarget()
    np.testing.assert_allclose(jt.robax, pseudo_joints_deg(T_home), atol=1e-5)  # deg


def test_robtarget_with_a_declared_tool_and_wobj(fake, client, T_home):
    fake.add_symbol("tProbe", "tooldata", "[TRUE,[[0,0,150],[1,0,0,0]],[1,[0,0,50],[1,0,0,0],0,0,0]]")
    fake.add_symbol("wFix", "wobjdata", '[FALSE,TRUE,"",[[100,-200,50],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]')
    T_tool = make_T(np.eye(3), np.array([0.0, 0.0, 150.0]))
    expect_base = T_home @ T_tool
    rt = client.get_robtarget(tool="tProbe", wobj="wFix", coordinate="Base")
    np.testing.assert_allclose(rt.trans, expect_base[:3, 3], atol=1e-3)
    rt = client.get_robtarget(tool="tProbe", wobj="wFix", coordinate="Wobj")
    np.testing.assert_allclose(rt.trans, expect_base[:3, 3] - [100, -200, 50], atol=1e-3)
    with pytest.raises(ABBException) as e:
        client.get_robtarget(tool="no_such_tool")
    assert e.value.code == E_BAD_ARG and "no_such_tool" in str(e.value)


def test_rapid_variables_get_set_and_malformed_literals(make_fake):
    fake = make_fake(symbols={"t_num": ("num", "1.5"), "t_str": ("string", '"a"'), "t_ok": ("bool", "FALSE")})
    c = RWS(fake.base_url)
    assert c.get_rapid_variable("t_num") == "1.5"
    c.set_rapid_variable("t_num", "-2.25E+02")
    assert float(c.get_rapid_variable("t_num")) == -225.0
    c.set_rapid_variable("t_str", '"say ""hi"""')
    assert c.get_rapid_variable("t_str") == '"say ""hi"""'
    c.set_rapid_variable("t_ok", "TRUE")
    assert c.get_rapid_variable("t_ok") == "TRUE"
    # Module-qualified path, as the client builds it from task="T_ROB1/CellCal".
    assert c.get_rapid_variable("cc_tool", task="T_ROB1/CellCal") == '"tool0"'
    before = c.get_rapid_variable("cc_target")
    for bad in ("[[1,2],[1,0,0,0]]", "[[1,2,3],[1,0,0,0],[0,0,0,0],[9E+09]]", "[[1,2,3]", "hello"):
        with pytest.raises(ABBException) as e:
            c.set_rapid_variable("cc_target", bad)
        assert e.value.code == E_BAD_ARG and "robtarget" in str(e.value)
    assert c.get_rapid_variable("cc_target") == before
    with pytest.raises(ABBException) as e:
        c.set_rapid_variable("t_num", '"text"')
    assert e.value.code == E_BAD_ARG
    with pytest.raises(ABBException) as e:
        c.get_rapid_variable("no_such_var")
    assert e.value.code == E_NOT_FOUND
    assert fake.status()["symbol_writes"] == {"t_num": 1, "t_str": 1, "t_ok": 1}


def test_cellcal_handshake_by_hand_reaches_the_target(fake, client, T_home):
    client.start(cycle="forever")
    assert client.get_execution_state().ctrlexecstate == "running"
    target = offset(T_home, 60.0, -40.0, 25.0)
    seq = command_move(client, target, 200.0)
    # While the move runs the reported pose changes (finite speed: ~80 mm at 200 mm/s).
    seen = wait_until(lambda: np.linalg.norm(client.get_robtarget().trans - T_home[:3, 3]) > 1.0, WAIT_S, "motion")
    assert seen
    wait_until(lambda: int(float(client.get_rapid_variable("cc_done"))) == seq, WAIT_S, "cc_done == cc_seq")
    assert float(client.get_rapid_variable("cc_status")) == 0
    rt = client.get_robtarget()
    assert np.linalg.norm(rt.trans - target[:3, 3]) < 0.01  # mm
    assert rotation_error_deg(T_from_abb(rt.trans, rt.rot), target) < 0.001
    st = fake.status()
    assert st["moves_started"] == 1 and st["commands_received"]["move"] == 1 and not st["moving"]


def test_handshake_with_a_tool_and_wobj_moves_the_tcp_onto_the_target(make_fake, T_home):
    tool = "[TRUE,[[0,0,150],[1,0,0,0]],[1,[0,0,50],[1,0,0,0],0,0,0]]"
    wobj = '[FALSE,TRUE,"",[[100,-200,50],[1,0,0,0]],[[0,0,0],[1,0,0,0]]]'
    fake = make_fake(tools={"tProbe": tool}, wobjs={"wFix": wobj}, rapid_running=True)
    c = RWS(fake.base_url)
    c.set_rapid_variable("cc_tool", '"tProbe"')
    c.set_rapid_variable("cc_wobj", '"wFix"')
    T_tool = make_T(np.eye(3), np.array([0.0, 0.0, 150.0]))
    T_wobj = make_T(np.eye(3), np.array([100.0, -200.0, 50.0]))
    target_tcp_in_wobj = np.linalg.inv(T_wobj) @ offset(T_home, 40.0) @ T_tool
    seq = command_move(c, target_tcp_in_wobj, 300.0)
    wait_until(lambda: int(float(c.get_rapid_variable("cc_done"))) == seq, WAIT_S, "cc_done")
    assert float(c.get_rapid_variable("cc_status")) == 0
    assert translation_error_mm(fake.motion.pose(), offset(T_home, 40.0)) < 0.01  # the flange, mm
    rt = c.get_robtarget(tool="tProbe", wobj="wFix", coordinate="Wobj")
    np.testing.assert_allclose(rt.trans, target_tcp_in_wobj[:3, 3], atol=0.01)
    assert c.get_rapid_variable("cc_tooldata", task="T_ROB1/CellCal") == tool


def test_execution_start_stop_resetpp_and_panel_state(fake, client):
    assert client.get_controller_state() == "motoron"
    assert client.get_operation_mode() == "AUTO"
    assert client.get_execution_state().ctrlexecstate == "stopped"
    client.start(cycle="once")
    st = client.get_execution_state()
    assert (st.ctrlexecstate, st.cycle) == ("running", "once")
    with pytest.raises(ABBException):
        client.resetpp()  # not while running
    client.stop()
    assert client.get_execution_state().ctrlexecstate == "stopped"
    client.resetpp()
    client.set_controller_state("motoroff")
    assert client.get_controller_state() == "motoroff"
    with pytest.raises(ABBException):
        client.start()  # motors off
    client.set_controller_state("motoron")
    assert client.get_speedratio() == 100.0
    client.set_speedratio(50)
    assert client.get_speedratio() == 50.0
    # A start missing one of the required fields is a 400.
    r = client._session.post(fake.base_url + "/rw/rapid/execution?action=start&json=1",
                             data={"regain": "continue", "execmode": "continue", "cycle": "once"}, auth=client.auth)
    assert r.status_code == 400 and "condition" in r.json()["_embedded"]["status"]["msg"]
    r = client._session.post(fake.base_url + "/rw/rapid/execution?action=stop&json=1",
                             data={"stopmode": "sideways"}, auth=client.auth)
    assert r.status_code == 400


def test_stopping_rapid_mid_move_stops_the_arm_and_start_finishes_the_move(arm, T_home):
    fake, clock, client = arm
    client.start()
    target = offset(T_home, 300.0)
    seq = command_move(client, target, 200.0)  # 1.5 s of the arm's clock
    wait_until(fake.motion.moving, WAIT_S, "the RAPID loop to start the move")
    clock.advance(0.5)  # ~95 mm of 300 (FAST ramps in 0.05 s)
    assert on_its_way(fake, T_home)
    client.stop()
    advance_until(clock, lambda: not fake.motion.moving(), "the arm to stand still", step_s=0.01)
    stopped_at = client.get_robtarget().trans
    assert np.linalg.norm(stopped_at - target[:3, 3]) > 100.0  # mm: it stopped on the way (~200 short)
    assert int(float(client.get_rapid_variable("cc_done"))) == seq - 1
    client.start()
    advance_until(clock, lambda: int(float(client.get_rapid_variable("cc_done"))) == seq, "the resumed move")
    assert np.linalg.norm(client.get_robtarget().trans - target[:3, 3]) < 0.01


def test_refused_move_reports_errno_and_never_moves(fake, client, T_home):
    client.start()
    assert control(fake, {"cmd": "refuse_moves", "on": True})["ok"]
    seq = command_move(client, offset(T_home, 100.0), 200.0)
    wait_until(lambda: int(float(client.get_rapid_variable("cc_done"))) == seq, WAIT_S, "cc_done")
    assert float(client.get_rapid_variable("cc_status")) == ERRNO_STANDIN["ERR_ROBLIMIT"]
    assert client.get_rapid_variable("cc_msg") == f'"{CC_MSG["ERR_ROBLIMIT"]}"'
    st = control(fake, {"cmd": "status"})
    assert st["moves_started"] == 0 and st["commands_received"]["move_refused"] == 1
    np.testing.assert_allclose(client.get_robtarget().trans, T_home[:3, 3], atol=1e-3)
    # An unknown tool fails the same way (GetDataVal's ERR_SYM_ACCESS), also without motion.
    control(fake, {"cmd": "refuse_moves", "on": False})
    client.set_rapid_variable("cc_tool", '"tNone"')
    seq = command_move(client, offset(T_home, 100.0), 200.0)
    wait_until(lambda: int(float(client.get_rapid_variable("cc_done"))) == seq, WAIT_S, "cc_done")
    assert float(client.get_rapid_variable("cc_status")) == ERRNO_STANDIN["ERR_SYM_ACCESS"]
    assert fake.status()["moves_started"] == 0


def test_digital_and_analog_io(fake, client):
    assert client.get_digital_io("DO_SCAN") == 0
    client.set_digital_io("DO_SCAN", 1)
    assert client.get_digital_io("DO_SCAN") == 1
    assert client.get_digital_io("DRV1K1") == 1  # motors on
    with pytest.raises(ABBException):
        client.set_digital_io("DRV1K1", 0)  # an input
    client.set_analog_io("AO_SPEED", 12.5)
    assert client.get_analog_io("AO_SPEED") == 12.5
    with pytest.raises(ABBException) as e:
        client.get_digital_io("NO_SUCH_SIGNAL")
    assert e.value.code == E_NOT_FOUND


def test_manual_mode_writes_need_rmmp_and_auto_mastership_blocks_others(fake, client):
    control(fake, {"cmd": "opmode", "mode": "MANR"})
    assert client.get_operation_mode() == "MANR"
    with pytest.raises(ABBException) as e:
        client.set_rapid_variable("cc_speed", "50")
    assert e.value.code == E_MASTERSHIP
    client.request_rmmp(timeout=WAIT_S)
    client.set_rapid_variable("cc_speed", "50")
    assert client.get_rapid_variable("cc_speed") == "50"
    control(fake, {"cmd": "opmode", "mode": "AUTO"})
    other = RWS(fake.base_url)
    other._do_post("rw/mastership?action=request")
    with pytest.raises(ABBException) as e:
        client.set_rapid_variable("cc_speed", "60")
    assert e.value.code == E_MASTERSHIP
    other._do_post("rw/mastership?action=release")
    client.set_rapid_variable("cc_speed", "60")


# ---------------------------------------------------------------------- sessions and authentication


def test_digest_session_cookie_is_reused(fake, client):
    for _ in range(5):
        client.get_controller_state()
    st = fake.status()
    assert st["auth_challenges"] == 1 and st["sessions"] == 1
    assert {"-http-session-", "ABBCX"} <= set(client._session.cookies.keys())
    client.logout()
    assert fake.status()["sessions"] == 0


def test_wrong_password_is_refused(fake):
    bad = RWS(fake.base_url, password="wrong")
    with pytest.raises(ABBException) as e:
        bad.get_robtarget()
    assert "Unauthorized" in str(e.value)
    assert fake.status()["sessions"] == 0 and fake.status()["auth_challenges"] >= 2


def test_session_limit_answers_503(make_fake):
    fake = make_fake(session_limit=2)
    clients = [RWS(fake.base_url) for _ in range(2)]
    for c in clients:
        c.get_controller_state()
    r = requests.get(fake.base_url + "/rw/panel/ctrlstate?json=1", auth=requests.auth.HTTPDigestAuth("Default User", "robotics"))
    assert r.status_code == 503
    clients[0].logout()
    r = requests.get(fake.base_url + "/rw/panel/ctrlstate?json=1", auth=requests.auth.HTTPDigestAuth("Default User", "robotics"))
    assert r.status_code == 200 and r.headers["Content-Type"] == "application/json"


def test_first_request_gets_a_digest_challenge_and_xhtml_is_the_default(fake):
    r = requests.get(fake.base_url + "/rw/panel/ctrlstate")
    assert r.status_code == 401 and r.headers["WWW-Authenticate"].startswith("Digest ")
    assert 'qop="auth"' in r.headers["WWW-Authenticate"]
    r = requests.get(fake.base_url + "/rw/motionsystem/mechunits/ROB_1/robtarget?tool=tool0&wobj=wobj0",
                     auth=requests.auth.HTTPDigestAuth("Default User", "robotics"))
    assert r.status_code == 200 and "xhtml" in r.headers["Content-Type"]
    assert re.search(r'<li class="ms-robtargets" title="ROB_1">', r.text)
    x = float(re.search(r'<span class="x">([^<]+)</span>', r.text).group(1))
    assert abs(x - fake.motion.pose()[0, 3]) < 1e-3
    assert '<span class="eax_a">9E+09</span>' in r.text


def test_unknown_resources_are_404_in_either_representation(fake, client):
    r = client._session.get(fake.base_url + "/rw/no/such/thing?json=1", auth=client.auth)
    assert r.status_code == 404 and r.headers["Content-Type"] == "application/json"
    assert int(r.json()["_embedded"]["status"]["code"]) == E_NOT_FOUND
    r = client._session.get(fake.base_url + "/rw/rapid/symbol/data/RAPID/T_ROB1/Other/cc_seq", auth=client.auth)
    assert r.status_code == 404 and '<div class="status"><span class="code">' in r.text
    r = client._session.get(fake.base_url + "/rw/rapid/tasks/T_ROB1/motion?resource=robtarget&json=1", auth=client.auth)
    assert r.json()["_embedded"]["_state"][0]["_type"] == "rapid-robtarget"


def test_noise_applies_to_reported_poses_only(fake, client, T_home):
    control(fake, {"cmd": "noise", "pose_mm": 0.5, "pose_deg": 0.0})
    xs = np.array([client.get_robtarget().trans for _ in range(40)])
    dev = np.linalg.norm(xs - T_home[:3, 3], axis=1)
    assert 0.2 < np.std(xs - T_home[:3, 3]) < 1.0  # mm: per-axis sd 0.5 mm, 120 samples
    assert dev.max() < 5.0  # mm, 10 sd: the truth is unchanged
    np.testing.assert_allclose(np.array(fake.status()["pose"]), T_home, atol=1e-9)
    control(fake, {"cmd": "noise", "pose_mm": 0.0, "pose_deg": 0.0})
    np.testing.assert_allclose(client.get_robtarget().trans, T_home[:3, 3], atol=1e-3)


def test_subscription_returns_the_ws_link(fake, client):
    r = client._session.post(fake.base_url + "/subscription?json=1", auth=client.auth,
                             data={"resources": ["1"], "1": "/rw/panel/ctrlstate", "1-p": "1"})
    assert r.status_code == 201
    m = re.search(r'<a href="ws:\/\/.*(\/poll\/\d+)" rel="self">', r.text)  # abb_robot_client's own regex
    assert m and r.headers["Location"].endswith(m.group(1))


# ---------------------------------------------------------------------- RWS 2.0


def test_rws2_needs_versioned_media_types_and_basic_auth(make_fake, T_home):
    fake = make_fake(rws_version=2)
    url = fake.base_url + "/rw/motionsystem/mechunits/ROB_1/robtarget?tool=tool0&wobj=wobj0&coordinate=Base"
    auth = ("Default User", "robotics")
    assert httpx.get(url, auth=auth).status_code == 406
    assert httpx.get(url, auth=auth, headers={"Accept": "application/json"}).status_code == 406
    hal = {"Accept": "application/hal+json;v=2.0"}
    assert httpx.get(url, auth=("Default User", "nope"), headers=hal).status_code == 401
    with httpx.Client(auth=auth, headers=hal) as c:
        r = c.get(url)
        assert r.status_code == 200 and r.headers["content-type"] == "application/hal+json;v=2.0"
        s = r.json()["state"][0]
        assert s["_type"] == "ms-robtargets"
        np.testing.assert_allclose([float(s[k]) for k in "xyz"], T_home[:3, 3], atol=1e-3)
        form = {"Content-Type": "application/x-www-form-urlencoded;v=2.0"}
        sym = fake.base_url + "/rw/rapid/symbol/RAPID/T_ROB1/CellCal/cc_speed/data"
        assert c.post(sym, content="value=42", headers=form).status_code == 204
        assert c.get(sym).json()["state"][0]["value"] == "42"
        r = c.post(sym, content="value=42", headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert r.status_code == 415
        start = ("regain=continue&execmode=continue&cycle=forever&condition=none&stopatbp=disabled"
                 "&alltaskbytsp=false")
        assert c.post(fake.base_url + "/rw/rapid/execution/start", content=start, headers=form).status_code == 204
        assert c.get(fake.base_url + "/rw/rapid/execution").json()["state"][0]["ctrlexecstate"] == "running"
        assert c.get(fake.base_url + "/rw/panel/ctrl-state").json()["state"][0]["ctrlstate"] == "motoron"
        tasks = c.get(fake.base_url + "/rw/rapid/tasks").json()["_embedded"]["resources"]
        assert tasks[0]["name"] == "T_ROB1"
        r = c.get(fake.base_url + "/rw/rapid/symbol/RAPID/T_ROB1/CellCal/nothing/data")
        assert r.status_code == 404 and "status" in r.json()


def test_rws2_over_https_when_given_a_certificate(make_fake, tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    try:
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                        "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        pytest.skip("openssl cannot make a test certificate here")
    fake = make_fake(rws_version=2, certfile=str(cert), keyfile=str(key))
    assert fake.base_url.startswith("https://")
    with httpx.Client(auth=("Default User", "robotics"), headers={"Accept": "application/hal+json;v=2.0"}, verify=False) as c:
        r = c.get(fake.base_url + "/rw/panel/opmode")
        assert r.status_code == 200 and r.json()["state"][0]["opmode"] == "AUTO"
    with pytest.raises(httpx.HTTPError):
        httpx.get(fake.base_url.replace("https:", "http:") + "/rw/panel/opmode", timeout=WAIT_S)


# ---------------------------------------------------------------------- EGM


def test_egm_streams_poses_that_follow_a_move(make_fake, T_home):
    port = free_udp_port()
    egm = EGM(port=port)
    try:
        fake = make_fake(egm_port=port, rapid_running=True)
        c = RWS(fake.base_url)
        ok, st = egm.receive_from_robot(WAIT_S)
        assert ok and st.motors_on and st.rapid_running
        pos, quat = st.cartesian
        np.testing.assert_allclose(pos, T_home[:3, 3], atol=1e-6)  # mm
        assert rotation_error_deg(T_from_abb(pos, quat), T_home) < 1e-6
        assert egm.send_to_robot(st.joint_angles)  # the client answers the controller's socket
        target = offset(T_home, 0.0, 120.0)
        # 30 mm/s, 4 s on the way: a starved fake sends fewer datagrams (load 29 on 2 cores left
        # fewer than 5 of a 0.4 s move), and a datagram is only as frequent as the fake's loop
        seq = command_move(c, target, 30.0)
        seqnos, ys, tms = [], [], []
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            ok, st = egm.receive_from_robot(0.1)
            if not ok:
                continue
            seqnos.append(st.robot_message.header.seqno)
            tms.append(st.robot_message.header.tm)
            ys.append(st.cartesian[0][1])
            if int(float(c.get_rapid_variable("cc_done"))) == seq and len(ys) > 50:
                break
        assert np.all(np.diff(seqnos) >= 1) and np.all(np.diff(tms) >= 0)
        inner = [y for y in ys if T_home[1, 3] + 1.0 < y < target[1, 3] - 1.0]
        assert len(inner) >= 5  # intermediate poses streamed while moving
        while egm.receive_from_robot(0.0)[0]:
            pass  # datagrams queued while this loop was busy with RWS calls
        ok, st = egm.receive_from_robot(WAIT_S)  # sent after the move settled
        assert ok and abs(st.cartesian[0][1] - target[1, 3]) < 0.01  # mm
        assert st.robot_message.header.mtype == st.robot_message.header.MSGTYPE_DATA
        assert fake.status()["egm_received"] >= 1
    finally:
        egm.socket.close()


def test_an_egm_pose_is_the_arm_pose_at_the_instant_its_header_tm_names(make_fake, T_home):
    # A controller measures the pose it streams at the servo tick its header.tm names, and the
    # driver stamps the pose with that tm (drivers/abb/egm.py): a pose read later (when the loop
    # got round to it) would lag its stamp by up to a millisecond and more on a loaded host.
    port = free_udp_port()
    egm = EGM(port=port)
    try:
        fake = make_fake(egm_port=port, rapid_running=True)
        c = RWS(fake.base_url)
        assert egm.receive_from_robot(WAIT_S)[0]
        target = offset(T_home, 0.0, 300.0)
        seq = command_move(c, target, 100.0)  # 100 mm/s: 1 ms of lag is 0.1 mm
        got = []
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            ok, st = egm.receive_from_robot(0.1)
            if ok:
                got.append((st.robot_message.header.tm, np.array(st.cartesian[0])))
            if int(float(c.get_rapid_variable("cc_done"))) == seq and len(got) > 50:
                break
        seg = fake.motion._seg  # the move's segment (no other move followed)
        moving = [(tm, p) for tm, p in got if seg.moving_at(fake._egm.t0 + tm / 1000.0)]
        assert len(moving) >= 5, len(got)
        for tm, p in moving:
            want = seg.pose_at(fake._egm.t0 + tm / 1000.0)[0][:3, 3]
            np.testing.assert_allclose(p, want, atol=1e-3)  # mm: float round-off, not 0.1 mm of lag
    finally:
        egm.socket.close()


def test_egm_goes_silent_during_a_stall(make_fake):
    port = free_udp_port()
    egm = EGM(port=port)
    try:
        fake = make_fake(egm_port=port, control_port=0)
        assert egm.receive_from_robot(WAIT_S)[0]
        control(fake, {"cmd": "stall", "seconds": 3600.0})  # until ended below
        tm_stall = fake._egm.tm_ms()  # ms, the controller clock just after the stall began
        # Datagrams sent before the stall may still be queued; none is measured after it began.
        seen = 0
        while True:
            ok, st = egm.receive_from_robot(0.3)
            if not ok:
                break
            assert st.robot_message.header.tm <= tm_stall
            seen += 1
            assert seen < 10_000, "EGM kept streaming during the stall"
        control(fake, {"cmd": "stall", "seconds": 0.0})  # the stall ends now
        ok, st = egm.receive_from_robot(WAIT_S)
        assert ok and st.robot_message.header.tm > tm_stall  # ms: streaming again
    finally:
        egm.socket.close()


# ---------------------------------------------------------------------- faults


def test_down_refuses_connections_then_comes_back(fake, client):
    assert client.get_controller_state() == "motoron"
    control(fake, {"cmd": "down", "seconds": 3600.0})  # until ended below, however late this thread runs
    with pytest.raises(requests.ConnectionError):
        client.get_controller_state()
    control(fake, {"cmd": "down", "seconds": 0.0})  # back now

    def answers() -> bool:
        try:
            return client.get_controller_state() == "motoron"
        except requests.ConnectionError:
            return False

    wait_until(answers, WAIT_S, "the fake back after the down", poll_s=0.05)
    assert fake.status()["auth_challenges"] >= 1


def test_drop_fails_the_call_in_flight_then_works(fake, client):
    client.get_controller_state()
    in_flight = threading.Event()
    wait_stalled = fake._wait_while_stalled

    def spy():  # the request handler, held by the stall: the call is in flight
        in_flight.set()
        return wait_stalled()

    fake._wait_while_stalled = spy
    control(fake, {"cmd": "stall", "seconds": 3600.0})  # until ended below
    result = {}

    def call():
        try:
            result["value"] = client.get_controller_state()
        except requests.RequestException as e:
            result["error"] = e

    t = threading.Thread(target=call)
    t.start()
    assert in_flight.wait(WAIT_S)
    control(fake, {"cmd": "drop"})
    t.join(WAIT_S)
    assert not t.is_alive()
    assert isinstance(result.get("error"), requests.ConnectionError)
    control(fake, {"cmd": "stall", "seconds": 0.0})
    assert client.get_controller_state() == "motoron"


def test_protective_stop_stops_motion_and_shows_in_ctrlstate(arm, T_home):
    fake, clock, client = arm
    client.start()
    target = offset(T_home, 0.0, 0.0, 250.0)
    seq = command_move(client, target, 200.0)  # 1.3 s of the arm's clock
    wait_until(fake.motion.moving, WAIT_S, "the RAPID loop to start the move")
    clock.advance(0.5)  # ~95 mm of 250
    assert on_its_way(fake, T_home)
    assert control(fake, {"cmd": "protective_stop"})["ok"]
    assert client.get_controller_state() == "guardstop"
    assert client.get_execution_state().ctrlexecstate == "stopped"
    advance_until(clock, lambda: not fake.motion.moving(), "the arm to stand still", step_s=0.01)
    assert np.linalg.norm(client.get_robtarget().trans - target[:3, 3]) > 100.0  # mm short of the target (~150)
    with pytest.raises(ABBException):
        client.set_controller_state("motoron")
    with pytest.raises(ABBException):
        client.start()
    assert int(float(client.get_rapid_variable("cc_done"))) == seq - 1
    control(fake, {"cmd": "clear_protective_stop"})
    assert client.get_controller_state() == "motoroff"
    client.set_controller_state("motoron")
    client.start()
    advance_until(clock, lambda: int(float(client.get_rapid_variable("cc_done"))) == seq, "the move after the reset")
    assert np.linalg.norm(client.get_robtarget().trans - target[:3, 3]) < 0.01


def test_stall_holds_answers_past_a_client_timeout(fake, client):
    client.get_controller_state()
    control(fake, {"cmd": "stall", "seconds": 3600.0})  # until ended below
    with pytest.raises(requests.Timeout):
        client._session.get(fake.base_url + "/rw/panel/ctrlstate?json=1", auth=client.auth, timeout=0.3)
    control(fake, {"cmd": "stall", "seconds": 0.0})
    assert client.get_controller_state() == "motoron"


def test_scanner_fake_sees_the_settled_pose(make_fake, T_home):
    from drivers.sim.scanner import FakeLMS4121R

    with FakeLMS4121R(port=0, control_port=0, T_base_tool=T_home) as scanner:
        fake = make_fake(scanner_control=scanner.control_address, rapid_running=True)
        c = RWS(fake.base_url)
        target = offset(T_home, -30.0, 20.0, 10.0)
        seq = command_move(c, target, 300.0)
        wait_until(lambda: int(float(c.get_rapid_variable("cc_done"))) == seq, WAIT_S, "cc_done")
        # "settled": the scanner fake, told the move's segment before it began, casts scans
        # measured now from the target (once the robot's horizon has passed now).
        now = time.monotonic()
        wait_until(lambda: scanner.pose_at(now) is not None, WAIT_S, "the scanner's horizon")
        assert translation_error_mm(scanner.pose_at(now), target) < 0.01  # mm
        assert fake._scanner.acknowledged >= 2  # the initial trajectory and the move's segment


def test_motors_off_stops_the_program(fake, client):
    client.start()
    control(fake, {"cmd": "motors", "on": "off"})
    assert client.get_controller_state() == "motoroff"
    assert client.get_execution_state().ctrlexecstate == "stopped"
    reply = control(fake, {"cmd": "no_such_command"})
    assert reply["ok"] is False and "no_such_command" in reply["error"]


# ---------------------------------------------------------------------- the RAPID module


def _module_pers(text: str) -> dict[str, str]:
    code = "\n".join(line.split("!", 1)[0] for line in text.splitlines())
    return {m.group(3): m.group(2) for m in
            re.finditer(r"^\s*(LOCAL\s+)?PERS\s+(\w+)\s+(\w+)\s*:=", code, flags=re.MULTILINE)}


def test_cellcal_module_declares_what_the_fake_emulates():
    text = MODULE.read_text()
    pers = _module_pers(text)
    assert pers == {name: rtype for name, rtype, _ in CELLCAL_SYMBOLS}
    # Each initial value is a literal of its declared type.
    code = "\n".join(line.split("!", 1)[0] for line in text.splitlines())
    for name, rtype in pers.items():
        lit = re.search(rf"PERS\s+{rtype}\s+{name}\s*:=\s*(.+?);\s*$", code, flags=re.MULTILINE).group(1)
        parse_literal(rtype, lit)
    assert re.search(r"^MODULE CellCal\b", text, flags=re.MULTILINE) and text.rstrip().endswith("ENDMODULE")
    assert re.search(r"WaitUntil\s+cc_seq\s*<>\s*cc_done", code)
    assert re.search(r"MoveL\s+cc_target\s*,\s*cc_v\s*,\s*fine\s*,\s*cc_tooldata\s*\\WObj:=cc_wobjdata;", code)
    assert re.search(r"WaitRob\s*\\InPos;", code)
    assert re.search(r"GetDataVal\s+cc_tool\s*,\s*cc_tooldata;", code)
    assert re.search(r"^\s*ERROR\s*$", code, flags=re.MULTILINE) and "cc_status:=ERRNO;" in code
    for instr in ("EGMGetId", "EGMSetupUC", "EGMStreamStart"):
        assert instr in code
    # The module's messages are the ones the fake reports.
    for msg in CC_MSG.values():
        assert f'"{msg}"' in code
    for word in ("PROC", "IF", "WHILE", "TEST"):
        opened = len(re.findall(rf"^\s*(LOCAL\s+)?{word}\b", code, flags=re.MULTILINE))
        closed = len(re.findall(rf"^\s*END{word}\b", code, flags=re.MULTILINE))
        assert opened == closed, word


# ---------------------------------------------------------------------- the process


def test_cli_prints_ready_serves_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "drivers.sim.abb", "--rws-port", "0", "--egm-port", "-1"],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert proc.stdout.readline().strip() == "ready"
        m = re.fullmatch(r"abb rws (http://[\d.]+:\d+) egm none control ([\d.]+):(\d+)", line.strip())
        assert m, line
        c = RWS(m.group(1))
        assert c.get_controller_state() == "motoron"
        with socket.create_connection((m.group(2), int(m.group(3))), timeout=WAIT_S) as s:
            s.sendall(b'{"cmd":"status"}\n')
            assert json.loads(s.makefile("rb").readline())["sessions"] == 1
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=WAIT_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
