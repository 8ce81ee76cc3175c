"""AbbRobot and EgmReceiver.

Part 1 needs no fake process: the EGM receiver against a local UDP "controller", and AbbRobot's
motion contract against an httpx.MockTransport emulation of the CellCal RAPID module.
Part 2 runs AbbRobot against the ABB controller fake (``python -m drivers.sim.abb``) as a
subprocess on free loopback ports: RWS sessions and symbols, stop and timeout, a dropped or
stalled link, refused moves, tool and work object, link loss with the session limit, RWS 2.0.
What every robot does (landing, refused unsafe moves, the pose stream, stop, protective stop,
lost link, stale pose) is tested once for all of them in tests/contract.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import parse_qs

import httpx
import numpy as np
import pytest

from cellcal.geometry import (
    T_to_xyz_quat,
    exp_so3,
    make_T,
    rotation_error_deg,
    translation_error_mm,
)
from cellcal.limits import MotionLimits
from drivers.abb import egm_pb2
from drivers.abb.egm import EgmPose, EgmReceiver
from drivers.abb.rapid import (
    parse_robtarget,
    parse_string,
    parse_tooldata,
    parse_wobjdata,
    robtarget_literal,
)
from drivers.abb.robot import FAULT_CTRLSTATES, AbbRobot
from drivers.abb.rws import RwsClient
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
    MotionRefused,
)

from waiting import wait_until

REPO = Path(__file__).resolve().parents[2]
# Bounds (s) on waits, joins and moves that are expected to end: a test fails past them and never
# sleeps for them (a loaded 2-core machine can be seconds late). A fault (down, stall) lasts until
# the test ends it by command, so a starved move cannot outwait it; how soon the driver sees it is
# measured in benchmarks/bench_abb_links.py, not here.
WAIT_S = 30.0
MOVE_S = 60.0
# mm/s of a move a fault is to interrupt: 120-300 mm take 12-30 s, so the fault, sent once the
# fake moves, lands mid-move however late a loaded machine runs this test's threads.
SLOW = 10.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _egm_robot(seq: int, tm: int, xyz, quat_wxyz) -> bytes:
    m = egm_pb2.EgmRobot()
    m.header.seqno = seq
    m.header.tm = tm
    m.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
    c = m.feedBack.cartesian
    c.pos.x, c.pos.y, c.pos.z = xyz
    c.orient.u0, c.orient.u1, c.orient.u2, c.orient.u3 = quat_wxyz
    m.motorState.state = egm_pb2.EgmMotorState.MOTORS_ON
    m.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    return m.SerializeToString()


# === Part 1a: EGM receiver ====================================================================


def test_egm_receiver_parses_counts_malformed_and_gaps():
    rx = EgmReceiver(0, "127.0.0.1", clock=lambda: 500.0).start()  # s: a clock that stands still
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        q = np.array([0.5, 0.5, -0.5, 0.5])
        tms = [4294967290, 4294967294, 2, 6]  # the u32 ms clock wraps
        for seq, tm in zip([10, 11, 13, 14], tms):
            tx.sendto(_egm_robot(seq, tm, (100.0 + seq, -5.0, 700.25), q), ("127.0.0.1", rx.port))
        tx.sendto(b"\x0a\xff\xff garbage", ("127.0.0.1", rx.port))
        wait_until(lambda: rx.received == 4 and rx.malformed == 1, WAIT_S, "4 poses and 1 malformed datagram")
        items = rx.buffer.take().scans
        assert [p.seqno for p in items] == [10, 11, 13, 14]
        assert all(isinstance(p, EgmPose) for p in items)
        assert rx.gaps == 1 and rx.missed == 1  # seqno 12 never came
        assert [p.controller_stamp_s for p in items] == [t / 1000.0 for t in tms]
        np.testing.assert_allclose(items[-1].T_base_tool[:3, 3], [114.0, -5.0, 700.25])
        _, qq = T_to_xyz_quat(items[-1].T_base_tool)
        np.testing.assert_allclose(qq, q, atol=1e-12)
        assert items[-1].motors_on is True and items[-1].rapid_running is True
        assert rx.latest() is items[-1] and rx.last_age_s() == 0.0  # s, on the standing clock
        assert "EgmRobot" in str(rx.last_error) or "cartesian" in str(rx.last_error)
        assert rx.replies_sent == 0  # reply=False by default: never steer
    finally:
        tx.close()
        rx.stop()
        rx.stop()


def test_egm_receiver_reply_holds_pose_when_asked_and_silence_is_visible():
    now = [1000.0]  # s, the receiver's monotonic clock, advanced by hand
    rx = EgmReceiver(0, "127.0.0.1", reply=True, clock=lambda: now[0]).start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.settimeout(WAIT_S)
    try:
        assert rx.last_age_s() == float("inf")
        with pytest.raises(DriverTimeout, match="no EgmRobot"):
            rx.wait_first(0.05)
        tx.sendto(_egm_robot(1, 5, (1.0, 2.0, 3.0), (1, 0, 0, 0)), ("127.0.0.1", rx.port))
        data, _ = tx.recvfrom(4096)
        s = egm_pb2.EgmSensor()
        s.ParseFromString(data)
        assert s.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION and s.header.seqno == 1
        assert (s.planned.cartesian.pos.x, s.planned.cartesian.pos.y, s.planned.cartesian.pos.z) == (1.0, 2.0, 3.0)
        wait_until(lambda: rx.received == 1, WAIT_S, "the datagram counted")
        assert rx.last_age_s() == 0.0
        now[0] += 0.15
        assert rx.last_age_s() == pytest.approx(0.15, abs=1e-9)  # s: silence grows when nothing arrives
    finally:
        tx.close()
        rx.stop()


# === Part 1b: AbbRobot against a MockTransport CellCal emulation ==============================


def _limits(center, half=300.0, cap=250.0):
    c = np.asarray(center, dtype=float)
    return MotionLimits(c - half, c + half, cap)


class RapidEmu:
    """The CellCal module and the RWS 1.0 resources AbbRobot uses (no auth)."""

    def __init__(self, with_module=True):
        self.T = make_T(np.eye(3), [500.0, 0.0, 800.0])
        self.sym = {}
        if with_module:
            self.sym = {"cc_target": robtarget_literal(self.T), "cc_speed": "100", "cc_seq": "4", "cc_done": "4",
                        "cc_status": "0", "cc_msg": '""', "cc_tool": '"tool0"', "cc_wobj": '"wobj0"'}
        self.ctrl, self.opmode, self.exec = "motoron", "AUTO", "running"
        self.writes: list[tuple[str, str]] = []
        self.actions: list[str] = []
        self.mode = "ok"  # ok | fail | hang
        self.polls_to_settle = 3
        self._pending = None

    def _ok(self, item):
        body = {"_embedded": {"_state": [item]}}
        return httpx.Response(200, content=json.dumps(body).encode(), headers={"Content-Type": "application/json"})

    def __call__(self, req):
        path = req.url.path
        q = {k: v[0] for k, v in parse_qs(req.url.query.decode()).items()}
        m = re.fullmatch(r"/rw/rapid/symbol/data/RAPID/T_ROB1/CellCal/(\w+)", path)
        if m:
            name = m.group(1)
            if name not in self.sym:
                body = {"_embedded": {"status": {"code": -1073442812, "msg": "Symbol not found"}}}
                return httpx.Response(400, content=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
            if req.method == "POST":
                value = parse_qs(req.content.decode())["value"][0]
                self.writes.append((name, value))
                self.sym[name] = value
                if name == "cc_seq":
                    self._pending = [int(value), self.polls_to_settle]
                return httpx.Response(204)
            if name == "cc_done":
                self._advance()
            return self._ok({"_type": "rap-data", "value": self.sym[name]})
        if path.endswith("/robtarget"):
            x, qt = T_to_xyz_quat(self.T)
            item = {"_type": "ms-robtargets", **{k: str(v) for k, v in zip("xyz", x)},
                    **{f"q{i + 1}": str(v) for i, v in enumerate(qt)}, "cf1": "0", "cf4": "0", "cf6": "0", "cfx": "0"}
            return self._ok(item)
        if path == "/rw/panel/ctrlstate":
            return self._ok({"_type": "pnl-ctrlstate", "ctrlstate": self.ctrl})
        if path == "/rw/panel/opmode":
            return self._ok({"_type": "pnl-opmode", "opmode": self.opmode})
        if path == "/rw/rapid/execution":
            if req.method == "POST":
                self.actions.append(q["action"])
                if q["action"] == "stop":
                    self.exec = "stopped"
                elif q["action"] == "start":
                    self.exec = "running"
                elif q["action"] == "resetpp":  # main starts with cc_done := cc_seq
                    self.sym["cc_done"] = self.sym["cc_seq"]
                    self._pending = None
                return httpx.Response(204)
            return self._ok({"_type": "rap-execution", "ctrlexecstate": self.exec, "cycle": "forever"})
        if path == "/logout":
            self.actions.append("logout")
            return httpx.Response(204)
        return httpx.Response(404)

    def _advance(self):
        if self._pending is None or self.mode == "hang":
            return
        self._pending[1] -= 1
        if self._pending[1] > 0:
            return
        seq = self._pending[0]
        self._pending = None
        if self.mode == "fail":
            self.sym["cc_status"], self.sym["cc_msg"] = "1102", '"MoveL failed: target out of reach"'
        elif self.mode == "elsewhere":  # settles, but not at cc_target
            self.T = make_T(np.eye(3), [480.0, 0.0, 800.0])
        else:
            self.T = parse_robtarget(self.sym["cc_target"])[0]
            self.sym["cc_status"] = "0"
        self.sym["cc_done"] = str(seq)


def _emu_robot(emu, **kw):
    return AbbRobot("ctrl.test", _limits([500, 0, 800]), transport=httpx.MockTransport(emu), poll_s=0.001, **kw)


def test_emu_move_writes_target_speed_then_seq_and_returns_settled_pose():
    emu = RapidEmu()
    r = _emu_robot(emu)
    r.connect()
    assert r.state().armed
    T = make_T(exp_so3([0.0, 0.1, 0.05]), [520.0, 30.0, 790.0])
    got = r.move_to(T, 100.0, WAIT_S)
    assert [n for n, _ in emu.writes] == ["cc_target", "cc_speed", "cc_seq"]  # cc_seq last
    assert emu.writes[2][1] == "5"  # cc_done (4) + 1
    assert float(emu.writes[1][1]) == 100.0
    assert translation_error_mm(got.T_base_tool, T) < 1e-5  # mm (6-decimal literal)
    assert rotation_error_deg(got.T_base_tool[:3, :3], T[:3, :3]) < 1e-5  # deg
    r.close()
    r.close()
    assert emu.actions.count("logout") == 1


def test_emu_missing_module_is_clear_state_error():
    r = _emu_robot(RapidEmu(with_module=False))
    with pytest.raises(DeviceStateError, match="CellCal.mod not loaded in T_ROB1"):
        r.connect()
    assert not r.state().connected


def test_emu_failed_move_is_device_fault_with_errno_and_state_fault():
    emu = RapidEmu()
    emu.mode = "fail"
    r = _emu_robot(emu)
    r.connect()
    with pytest.raises(DeviceFault, match="ERRNO 1102.*out of reach") as ei:
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, WAIT_S)
    assert ei.value.code == 1102
    st = r.state()
    assert not st.armed and "1102" in st.fault
    r.clear_fault()
    assert r.state().fault is None


def test_emu_timeout_stops_rapid_and_raises():
    emu = RapidEmu()
    emu.mode = "hang"
    r = _emu_robot(emu)
    r.connect()
    with pytest.raises(DriverTimeout, match="did not settle within 0.2 s"):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, 0.2)
    assert emu.actions[-1] == "stop"


def test_emu_not_armed_and_unsafe_refused_without_writes():
    emu = RapidEmu()
    r = _emu_robot(emu)
    r.connect()
    emu.writes.clear()
    T_out = make_T(np.eye(3), [900.0, 0, 800])  # 100 mm beyond the box (max x 800)
    with pytest.raises(MotionRefused, match="above the workspace box"):
        r.move_to(T_out, 50.0, 2.0)
    with pytest.raises(MotionRefused, match="exceeds the cap"):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 1000.0, 2.0)
    emu.ctrl = "motoroff"
    st = r.state()
    assert not st.armed and any("motors are not on" in m for m in r.not_armed_reasons)
    with pytest.raises(MotionRefused, match="not armed"):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, 2.0)
    emu.ctrl, emu.exec = "motoron", "stopped"
    r.state()
    assert any("startable" in m for m in r.not_armed_reasons)
    assert emu.writes == []


def test_emu_pending_command_refused_and_arm_resets_pp():
    emu = RapidEmu()
    emu.mode = "hang"
    r = _emu_robot(emu)
    r.connect()
    with pytest.raises(DriverTimeout):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, 0.1)
    assert r.pending() and not r.state().armed  # RAPID stopped with cc_seq 5, cc_done 4
    emu.exec = "running"
    n = len(emu.writes)
    with pytest.raises(DeviceStateError, match="still busy with command cc_seq 5"):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, WAIT_S)
    assert len(emu.writes) == n  # nothing written
    emu.exec = "stopped"
    emu.mode = "ok"
    assert r.arm().armed
    assert emu.actions[-2:] == ["resetpp", "start"] and not r.pending()
    T = make_T(np.eye(3), [530.0, 0, 800])
    assert translation_error_mm(r.move_to(T, 50.0, WAIT_S).T_base_tool, T) < 1e-5  # mm


def test_emu_settling_away_from_target_is_a_fault():
    emu = RapidEmu()
    emu.mode = "elsewhere"
    r = _emu_robot(emu)
    r.connect()
    with pytest.raises(DeviceFault, match=r"settled 30.000 mm"):
        r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, WAIT_S)


def test_emu_egm_silence_during_move_is_link_loss():
    emu = RapidEmu()
    emu.mode = "hang"
    r = _emu_robot(emu, egm_port=0, egm_host="127.0.0.1", link_timeout_s=0.2)
    r.connect()
    r.egm = EgmReceiver(0, "127.0.0.1", buffer=r.poses).start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(_egm_robot(1, 0, (500.0, 0.0, 800.0), (1, 0, 0, 0)), ("127.0.0.1", r.egm.port))
        r.start_stream(timeout_s=WAIT_S)
        with pytest.raises(DriverConnectionError, match="EGM stream .* silent"):
            r.move_to(make_T(np.eye(3), [510.0, 0, 800]), 50.0, MOVE_S)
    finally:
        tx.close()
        r.close()
    assert r.egm is None


def test_bad_tool_name_refused_at_construction():
    with pytest.raises(ValueError, match="not a RAPID identifier"):
        AbbRobot("ctrl.test", _limits([0, 0, 0]), tool="tool 1")


def test_emu_missing_tooldata_is_state_error():
    r = _emu_robot(RapidEmu(), tool="tLidar")
    with pytest.raises(DeviceStateError, match="tool 'tLidar'"):
        r.connect()


# === Part 2: against the ABB controller fake =================================================

class Fake:
    def __init__(self, proc, rws_url, control, egm_port, version):
        self.proc, self.rws_url, self.control, self.egm_port, self.version = proc, rws_url, control, egm_port, version
        self.port = int(rws_url.rsplit(":", 1)[1].split("/")[0])

    def cmd(self, **kw) -> dict:
        with socket.create_connection(self.control, timeout=WAIT_S) as s:
            s.sendall((json.dumps(kw) + "\n").encode())
            f = s.makefile("r")
            reply = json.loads(f.readline())
        assert reply.get("ok"), reply
        return reply


@contextmanager
def abb_fake(version: int = 1, egm: bool = True, extra=()):
    egm_port = _free_udp_port() if egm else -1
    args = [sys.executable, "-m", "drivers.sim.abb", "--host", "127.0.0.1", "--rws-port", "0",
            "--egm-host", "127.0.0.1", "--egm-port", str(egm_port), "--control-port", "0", *extra]
    if version == 2:
        args += ["--rws-version", "2"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        lines = []
        t_end = time.monotonic() + 120  # s: a bound on the fake's start
        while time.monotonic() < t_end:
            line = proc.stdout.readline()
            if not line:
                raise AssertionError(f"ABB fake exited: {proc.stderr.read()[-2000:]}")
            lines.append(line.strip())
            if line.strip() == "ready":
                break
        text = " ".join(lines)
        rws = re.search(r"rws (https?://[\w.]+:\d+)", text).group(1)
        ctl = re.search(r"control ([\d.]+):(\d+)", text)
        fake = Fake(proc, rws, (ctl.group(1), int(ctl.group(2))), egm_port if egm else None, version)
        fake.cmd(cmd="noise", pose_mm=0.0, pose_deg=0.0)
        yield fake
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _robot_for(fake: Fake, limits=None, **kw) -> AbbRobot:
    scheme = "http" if fake.version == 1 else fake.rws_url.split(":", 1)[0]
    r = AbbRobot("127.0.0.1", limits or _limits([0, 0, 0], half=5000.0, cap=500.0), rws_port=fake.port,
                 rws_version=fake.version, scheme=scheme, egm_port=fake.egm_port, egm_host="127.0.0.1", **kw)
    r.connect()
    if not r.state().armed:
        r.arm()
    return r


TOOL_LIT = "[TRUE,[[10,-20,150],[0.9659258,0,0.2588190,0]],[1.5,[0,0,50],[1,0,0,0],0,0,0]]"
WOBJ_LIT = '[FALSE,TRUE,"",[[300,-100,20],[0.9961947,0,0,0.0871557]],[[5,5,0],[1,0,0,0]]]'


@pytest.fixture(scope="module")
def fake():
    # The extra tool and work object serve test_fake_tool_and_wobj_converted_flange_lands; every
    # other robot connects with tool0 / wobj0 (connect writes cc_tool / cc_wobj back).
    with abb_fake(extra=["--tooldata", f"tLidar={TOOL_LIT}", "--wobjdata", f"wCell={WOBJ_LIT}"]) as f:
        yield f


@pytest.fixture
def robot(fake):
    r = _robot_for(fake)
    home = r.pose().T_base_tool
    r.limits = _limits(home[:3, 3], half=400.0, cap=500.0)
    yield r
    r.close()


def test_fake_pose_and_rws_round_trip(robot, fake):
    st = robot.state()
    assert st.connected and st.armed and st.mode == "AUTO" and st.fault is None
    p = robot.pose()
    T_fake = np.array(fake.cmd(cmd="status")["pose"])
    assert translation_error_mm(p.T_base_tool, T_fake) < 0.01  # mm, fake noise 0
    assert robot.joints_deg().shape == (6,)
    before = fake.cmd(cmd="status")
    for _ in range(30):
        robot.rws.execution_state()
    after = fake.cmd(cmd="status")
    assert after["auth_challenges"] == before["auth_challenges"]  # the session cookie is reused
    assert after["sessions"] == before["sessions"]
    assert {"-http-session-", "ABBCX"} <= set(robot.rws.cookies)


def test_fake_connect_is_one_session_and_close_logs_out(fake):
    before = fake.cmd(cmd="status")
    r = _robot_for(fake)
    mid = fake.cmd(cmd="status")
    assert mid["sessions"] == before["sessions"] + 1
    assert mid["auth_challenges"] == before["auth_challenges"] + 1  # one digest challenge per connect
    r.close()
    r.close()
    assert fake.cmd(cmd="status")["sessions"] == before["sessions"]
    assert not r.state().connected
    with pytest.raises(DeviceStateError, match="not connected"):
        r.pose()


def test_fake_mastership_and_symbol_round_trip(robot, fake):
    robot.rws.request_mastership()
    try:
        robot.rws.write_symbol("T_ROB1", "CellCal", "cc_speed", "123.5")
        assert float(robot.rws.read_symbol("T_ROB1", "CellCal", "cc_speed")) == 123.5
    finally:
        robot.rws.release_mastership()
    lit = robot.rws.read_symbol("T_ROB1", "CellCal", "cc_target")
    assert parse_robtarget(lit)[0].shape == (4, 4)
    with pytest.raises(DeviceFault) as ei:
        robot.rws.read_symbol("T_ROB1", "CellCal", "no_such_symbol")
    assert ei.value.code is not None


def test_fake_stop_mid_move_and_timeout_stop_rapid(robot, fake):
    home = robot.pose().T_base_tool
    far = make_T(home[:3, :3], home[:3, 3] + [250.0, 0, 0])
    th, out = _move_in_thread(robot, far, SLOW, MOVE_S)
    wait_until(lambda: fake.cmd(cmd="status")["moving"], WAIT_S, "the fake to start moving")
    robot.stop()
    th.join(WAIT_S)
    assert not th.is_alive() and isinstance(out.get("exc"), DeviceStateError), out
    assert "RAPID execution is stopped" in str(out["exc"])
    wait_until(lambda: not fake.cmd(cmd="status")["moving"], WAIT_S, "the arm to stand still")
    assert not robot.state().armed
    _recover(robot)  # arm() resets the program pointer: the interrupted move is dropped
    with pytest.raises(DriverTimeout, match="did not settle within 0.3 s"):
        robot.move_to(far, 100.0, 0.3)
    st = fake.cmd(cmd="status")
    assert st["execution"] == "stopped"  # the driver stopped RAPID on the timeout
    _recover(robot)
    robot.move_to(home, 300.0, MOVE_S)


def test_fake_drop_mid_move_never_hangs_or_lies(fake):
    """A reset of the TCP connections: a request in flight fails (DriverConnectionError), an
    idle keep-alive connection is replaced transparently; either way no hang, no wrong pose."""
    r = _robot_for(fake)
    try:
        home = r.pose().T_base_tool
        T = make_T(home[:3, :3], home[:3, 3] + [0, 120.0, 0])
        th, out = _move_in_thread(r, T, 150.0, MOVE_S)
        wait_until(lambda: fake.cmd(cmd="status")["moving"], WAIT_S, "the fake to start moving")
        fake.cmd(cmd="drop")
        th.join(WAIT_S)
        assert not th.is_alive()
        if "exc" in out:
            assert isinstance(out["exc"], DriverConnectionError), out
            wait_until(lambda: _try_connect(r), WAIT_S, "reconnect after the drop", poll_s=0.1)
            _recover(r)
        else:
            assert translation_error_mm(out["pose"].T_base_tool, T) < 0.01  # mm
        r.move_to(home, 300.0, MOVE_S)
    finally:
        r.close()


def test_fake_rws_polled_stream_during_a_move(fake):
    """No EGM port: the stream polls the robtarget over RWS (~20 Hz) from its own thread while
    the move polls cc_done from the caller's: one session shared by both."""
    r = AbbRobot("127.0.0.1", _limits([0, 0, 0], half=5000.0, cap=500.0), rws_port=fake.port, egm_port=None)
    r.connect()
    try:
        r.arm()
        home = r.pose().T_base_tool
        T = make_T(home[:3, :3], home[:3, 3] + [0.0, 0.0, 100.0])
        r.start_stream()
        r.move_to(T, 25.0, MOVE_S)  # 4 s on the way: even a starved poller sees it
        r.stop_stream()
        zs = np.array([p.T_base_tool[2, 3] for p in r.poses.take().scans])
        assert ((zs > home[2, 3] + 5.0) & (zs < home[2, 3] + 95.0)).sum() >= 3  # mm, poses on the way
        r.move_to(home, 300.0, MOVE_S)
    finally:
        r.close()


def test_fake_refuse_moves_gives_errno(robot, fake):
    home = robot.pose().T_base_tool
    fake.cmd(cmd="refuse_moves", on=True)
    try:
        with pytest.raises(DeviceFault, match="ERRNO") as ei:
            robot.move_to(make_T(home[:3, :3], home[:3, 3] + [20.0, 0, 0]), 100.0, MOVE_S)
    finally:
        fake.cmd(cmd="refuse_moves", on=False)
    code = int(float(robot.rws.read_symbol("T_ROB1", "CellCal", "cc_status")))
    assert ei.value.code == code != 0
    assert str(code) in robot.state().fault
    robot.clear_fault()
    assert robot.state().fault is None
    robot.move_to(make_T(home[:3, :3], home[:3, 3] + [20.0, 0, 0]), 100.0, MOVE_S)


def _move_in_thread(robot, T, speed, timeout):
    out = {}

    def run():
        try:
            out["pose"] = robot.move_to(T, speed, timeout)
        except BaseException as exc:  # noqa: BLE001 (reported to the test)
            out["exc"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def _recover(robot, timeout_s=WAIT_S):
    """After a fault: wait for the controller to leave the fault state, acknowledge a failed
    move, arm again, and let an interrupted command finish or be dropped."""
    wait_until(lambda: robot.rws.controller_state() not in FAULT_CTRLSTATES, timeout_s, "the fault state to clear")
    if robot.state().fault:
        robot.clear_fault()
    robot.arm()
    wait_until(lambda: not robot.pending(), timeout_s, "no pending RAPID command")
    st = robot.state()
    assert st.armed and st.fault is None, robot.not_armed_reasons


def test_fake_tool_and_wobj_converted_flange_lands(fake):
    """With a real tool and work object configured, poses in and out stay the flange in base:
    the target written is the TCP in the wobj, and the fake (which resolves both itself) ends
    with its flange on the requested flange pose."""
    f = fake
    r = _robot_for(f, tool="tLidar", wobj="wCell")
    try:
        assert parse_string(r.rws.read_symbol("T_ROB1", "CellCal", "cc_tool")) == "tLidar"
        assert parse_string(r.rws.read_symbol("T_ROB1", "CellCal", "cc_wobj")) == "wCell"
        home = r.pose().T_base_tool
        np.testing.assert_allclose(home, np.array(f.cmd(cmd="status")["pose"]), atol=1e-4)  # mm: the flange
        T = make_T(home[:3, :3] @ exp_so3([0.05, -0.03, 0.02]), home[:3, 3] + [30.0, -40.0, 25.0])
        got = r.move_to(T, 200.0, MOVE_S).T_base_tool
        assert translation_error_mm(got, T) < 0.01  # mm
        assert rotation_error_deg(got[:3, :3], T[:3, :3]) < 0.001  # deg
        T_fake = np.array(f.cmd(cmd="status")["pose"])
        assert translation_error_mm(T_fake, T) < 0.01  # mm, the fake's own flange
        # What the controller holds is the TCP in the work object, not the flange.
        T_tcp = parse_tooldata(TOOL_LIT)[1]
        T_wobj = parse_wobjdata(WOBJ_LIT)[1]
        expect = np.linalg.inv(T_wobj) @ T @ T_tcp
        assert translation_error_mm(r.target(), expect) < 1e-4  # mm
        assert translation_error_mm(r.target(), T) > 100.0  # mm: clearly not the flange pose
    finally:
        r.close()


# The link-loss tests get their own fake: "down" takes the whole controller away.
def test_fake_link_loss_mid_move_then_reconnect():
    with abb_fake(extra=["--session-limit", "2"]) as f:
        r = _robot_for(f)
        try:
            # Session limit (2): the robot holds one, a second client fits, a third gets the 503.
            second = RwsClient(f.rws_url)
            third = RwsClient(f.rws_url)
            second.operation_mode()
            with pytest.raises(DeviceFault, match="too many active sessions") as ei:
                third.operation_mode()
            assert ei.value.code is not None
            second.logout()
            third.operation_mode()  # the freed session is available again
            third.logout()
            second.close()
            third.close()
            home = r.pose().T_base_tool
            th, out = _move_in_thread(r, make_T(home[:3, :3], home[:3, 3] + [150.0, 0, 0]), SLOW, MOVE_S)
            wait_until(lambda: f.cmd(cmd="status")["moving"], WAIT_S, "the fake to start moving")
            f.cmd(cmd="down", seconds=3600.0)  # until ended below: the move cannot outwait it
            th.join(WAIT_S)
            assert not th.is_alive()
            assert isinstance(out.get("exc"), DriverError), out
            with pytest.raises(DriverError):
                r.pose()
            st = r.state()
            assert not st.connected and "link lost" in st.fault
            with pytest.raises(MotionRefused, match="not connected"):
                r.move_to(home, 100.0, MOVE_S)
            f.cmd(cmd="down", seconds=0.0)  # the controller comes back now
            wait_until(lambda: _try_connect(r), WAIT_S, "reconnect after the fake came back", poll_s=0.1)
            _recover(r)
            back = r.move_to(home, 300.0, MOVE_S).T_base_tool
            assert translation_error_mm(back, home) < 0.01  # mm
        finally:
            r.close()


def _try_connect(r) -> bool:
    """One connect attempt (for wait_until, which paces the attempts)."""
    try:
        r.connect(timeout_s=WAIT_S)
        return True
    except DriverError:
        return False


def test_fake_stall_mid_move_surfaces_as_driver_error(fake):
    r = _robot_for(fake)
    try:
        home = r.pose().T_base_tool
        th, out = _move_in_thread(r, make_T(home[:3, :3], home[:3, 3] + [120.0, 0, 0]), SLOW, MOVE_S)
        wait_until(lambda: fake.cmd(cmd="status")["moving"], WAIT_S, "the fake to start moving")
        fake.cmd(cmd="stall", seconds=3600.0)  # until ended below: the move cannot outwait it
        try:
            th.join(WAIT_S)
        finally:
            fake.cmd(cmd="stall", seconds=0.0)  # the shared fake answers again
        assert not th.is_alive() and isinstance(out.get("exc"), DriverConnectionError), out
        wait_until(lambda: _try_connect(r), WAIT_S, "reconnect after the stall", poll_s=0.1)
        _recover(r)
        r.move_to(home, 300.0, MOVE_S)
    finally:
        r.close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make a self-signed certificate")
def test_fake_rws2_https_pose_move_and_polled_stream(tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True, timeout=30)
    with abb_fake(version=2, egm=False, extra=["--cert", str(cert), "--key", str(key)]) as f:
        assert f.rws_url.startswith("https://")
        r = _robot_for(f)  # self-signed: verify=False
        try:
            assert r.base_url.startswith("https://") and r.state().armed
            home = r.pose().T_base_tool
            T = make_T(home[:3, :3] @ exp_so3([0.0, 0.0, 0.05]), home[:3, 3] + [0, 40.0, -20.0])
            got = r.move_to(T, 200.0, MOVE_S).T_base_tool
            assert translation_error_mm(got, T) < 0.01  # mm
            assert rotation_error_deg(got[:3, :3], T[:3, :3]) < 0.001  # deg
            assert f.cmd(cmd="status")["auth_challenges"] == 0  # basic auth sent up front
            r.start_stream()  # no EGM port: RWS polling at ~20 Hz
            wait_until(lambda: len(r.poses) >= 3, WAIT_S, "3 polled poses")
            r.stop_stream()
            p = r.poses.take().scans[-1]
            assert p.controller_stamp_s is None and translation_error_mm(p.T_base_tool, T) < 0.01  # mm
        finally:
            r.close()
