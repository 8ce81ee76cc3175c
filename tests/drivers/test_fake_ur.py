"""The fake UR controller (drivers/sim/ur.py) against the REAL ur_rtde 1.6.5 client, plus a raw
RTDE client on drivers/ur/rtde.py for the replies ur_rtde hides (IN_USE, NOT_FOUND, S without
outputs).

The fake runs as a subprocess (ur_rtde's constructors hold the GIL, docs/protocols/robots.md
D.3) on a loopback address of its own (its ports are fixed), reserved with
api.simcell.reserve_ur_host so that concurrent runs never meet another's fake. Every ur_rtde
control interface is disconnected before its fake stops: its receive thread reconnects by
itself on a lost link. Waits poll a condition up to a wide bound; intervals are read on the
fake's controller clock, never on the host's. What depends on the passing of time (the output
period, the end of a ``down``) is checked on an in-process fake driven by a manual clock.
"""

import math
import socket
import time
from contextlib import contextmanager

import numpy as np
import pytest
import rtde_control
import rtde_receive

from api.simcell import reserve_ur_host
from cellcal.geometry import T_from_ur_pose, rotation_error_deg
from drivers.sim.ur import FakeURProcess
from drivers.sim.ur_controller import FakeUR
from drivers.ur import rtde

from waiting import wait_until

WAIT_S = 30.0  # s: bound on every wait; a test fails past it and never sleeps for it


@contextmanager
def ur_fake(*args: str):
    """The UR fake as a process on a reserved loopback address; ``args``: its extra options."""
    host, lock = reserve_ur_host(20, 99)
    try:
        with FakeURProcess(host, *args, start_timeout_s=WAIT_S) as f:
            yield f
    finally:
        lock.close()

# Standard DH of the UR10e as Universal Robots publishes it (d, a in m; alpha in rad), written out
# again here so the test does not check the fake's kinematics with the fake's own code.
D = [0.1807, 0, 0, 0.17415, 0.11985, 0.11655]
A = [0, -0.6127, -0.57155, 0, 0, 0]
ALPHA = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]


def ur10e_flange_m(q):
    T = np.eye(4)
    for i in range(6):
        ct, st, ca, sa = math.cos(q[i]), math.sin(q[i]), math.cos(ALPHA[i]), math.sin(ALPHA[i])
        T = T @ np.array([[ct, -st * ca, st * sa, A[i] * ct], [st, ct * ca, -ct * sa, A[i] * st],
                          [0, sa, ca, D[i]], [0, 0, 0, 1]])
    return T


def caught_up(fake, recv):
    """Wait until the receive stream carries a sample from after now (the fake's clock): the
    done signal and the receive stream travel on different connections."""
    t = fake.status()["timestamp"]
    wait_until(lambda: recv.getTimestamp() > t, WAIT_S, "receive stream caught up")


def distinct_samples(recv, n: int, after: float, read):
    """``read()`` of the next ``n`` samples (distinct controller timestamps) newer than ``after``
    (s, controller clock)."""
    out, last = [], after
    deadline = time.monotonic() + WAIT_S
    while len(out) < n:
        ts, v = recv.getTimestamp(), read()
        if ts > last and recv.getTimestamp() == ts:  # value and stamp from one sample
            out.append(v)
            last = ts
        assert time.monotonic() < deadline, f"only {len(out)} of {n} samples within {WAIT_S} s"
        time.sleep(0.001)
    return out


@pytest.fixture(scope="module")
def fake():
    with ur_fake() as f:
        yield f


@pytest.fixture(scope="module")
def recv(fake):
    r = rtde_receive.RTDEReceiveInterface(fake.host)
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def ctrl(fake, recv):
    c = rtde_control.RTDEControlInterface(fake.host)
    yield c
    c.disconnect()


def test_receive_reads_what_the_fake_reports(fake, recv):
    st = fake.status()
    T = T_from_ur_pose(recv.getActualTCPPose())
    assert np.allclose(T[:3, 3], np.array(st["pose"])[:3, 3], atol=1e-6)  # mm; zero TCP offset
    assert rotation_error_deg(T, np.array(st["pose"])) < 1e-6
    assert recv.getRobotMode() == st["robot_mode"] == 7  # RUNNING
    assert recv.getSafetyMode() == st["safety_mode"] == 1  # NORMAL
    t1 = recv.getTimestamp()
    wait_until(lambda: recv.getTimestamp() > t1 + 0.01, WAIT_S, "timestamp advancing by 10 ms")
    assert recv.getTimestamp() <= fake.status()["timestamp"] + 1e-3  # s since controller start


def test_control_connects_uploads_script_and_moveL_lands(fake, recv, ctrl):
    assert ctrl.isProgramRunning()
    assert fake.status()["scripts_received"] >= 1
    start = recv.getActualTCPPose()
    target = [start[0] - 0.03, start[1] + 0.02, start[2] - 0.04, *start[3:]]
    assert ctrl.moveL(target, 0.25, 1.2)
    caught_up(fake, recv)
    got = recv.getActualTCPPose()
    assert np.allclose(got[:3], target[:3], atol=1e-5)  # m
    assert rotation_error_deg(T_from_ur_pose(got), T_from_ur_pose(target)) < math.degrees(1e-5)
    assert fake.status()["commands_received"]["movel"] >= 1


def test_moveJ_lands_on_the_forward_kinematics(fake, recv, ctrl):
    q = [0.3, -1.2, 1.4, -1.57, -1.57, 0.2]
    assert ctrl.moveJ(q, 1.5, 2.0)
    caught_up(fake, recv)
    T_expect = ur10e_flange_m(q)
    T_got = T_from_ur_pose(recv.getActualTCPPose())
    assert np.allclose(T_got[:3, 3] / 1000.0, T_expect[:3, 3], atol=1e-5)  # m
    assert rotation_error_deg(T_got, T_expect) < 1e-4
    assert np.allclose(recv.getActualQ(), q, atol=1e-6)  # rad: joints agree with the pose
    # After a linear move within reach the joints still agree with the pose (numeric IK).
    p = recv.getActualTCPPose()
    assert ctrl.moveL([p[0] + 0.03, p[1] - 0.02, p[2] + 0.01, *p[3:]], 0.25, 1.2)
    caught_up(fake, recv)
    q2 = recv.getActualQ()
    T_q2 = ur10e_flange_m(q2)
    T_got = T_from_ur_pose(recv.getActualTCPPose())
    assert np.allclose(T_got[:3, 3] / 1000.0, T_q2[:3, 3], atol=1e-6)  # m
    assert rotation_error_deg(T_got, T_q2) < 1e-4
    assert np.max(np.abs(np.array(q2) - q)) < 0.2  # rad: the same branch, a small step


def test_tcp_offset_set_and_read_back(fake, recv, ctrl):
    flange = np.array(fake.status()["pose"])
    ctrl.setTcp([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    try:
        assert np.allclose(ctrl.getTCPOffset(), [0, 0, 0.1, 0, 0, 0], atol=1e-12)
        caught_up(fake, recv)
        T_tcp = T_from_ur_pose(recv.getActualTCPPose())
        # actual_TCP_pose = flange pose composed with the 100 mm offset along flange z.
        assert np.allclose(T_tcp[:3, 3], flange[:3, 3] + 100.0 * flange[:3, 2], atol=1e-6)
    finally:
        ctrl.setTcp([0.0] * 6)


def test_stop_script_stops_the_program(fake, recv, ctrl):
    ctrl.stopScript()
    wait_until(lambda: not ctrl.isProgramRunning(), WAIT_S, "program stopped")
    wait_until(lambda: recv.getRuntimeState() == 1, WAIT_S, "runtime state STOPPED on the receive stream")
    assert fake.status()["commands_received"]["stop_script"] >= 1


def test_protective_stop_refuses_moveL_and_shows_in_safety_mode():
    with ur_fake() as f:
        r = rtde_receive.RTDEReceiveInterface(f.host)
        c = rtde_control.RTDEControlInterface(f.host)
        try:
            pose = r.getActualTCPPose()
            f.control("protective_stop")
            wait_until(lambda: r.getSafetyMode() == 3, WAIT_S, "safety mode PROTECTIVE_STOP")
            assert r.isProtectiveStopped()
            assert r.getSafetyStatusBits() & (1 << 2)
            before = f.status()["moves_started"]
            try:
                ok = c.moveL([pose[0], pose[1], pose[2] - 0.02, *pose[3:]], 0.1, 1.0)
            except RuntimeError:
                ok = False
            assert ok is False
            assert f.status()["moves_started"] == before  # nothing moved
            with socket.create_connection((f.host, rtde.DASHBOARD_PORT), timeout=WAIT_S) as s:
                fd = s.makefile("rb")
                fd.readline()
                s.sendall(b"safetystatus\n")
                assert fd.readline().strip() == b"Safetystatus: PROTECTIVE_STOP"
                s.sendall(b"unlock protective stop\n")
                assert fd.readline().strip() == b"Protective stop releasing"
            wait_until(lambda: r.getSafetyMode() == 1, WAIT_S, "safety mode NORMAL again")
            assert not r.isProtectiveStopped()
        finally:
            c.disconnect()
            r.disconnect()


def test_refused_move_stops_the_script_like_an_unreachable_target():
    with ur_fake() as f:
        r = rtde_receive.RTDEReceiveInterface(f.host)
        c = rtde_control.RTDEControlInterface(f.host)
        try:
            f.control("refuse_moves", on=True)
            pose = r.getActualTCPPose()
            assert c.moveL([pose[0] + 0.02, *pose[1:]], 0.1, 1.0) is False
            # The receive interface has its own stream: it shows STOPPED a cycle later at most.
            wait_until(lambda: r.getRuntimeState() == 1, WAIT_S, "runtime state STOPPED")
            assert f.status()["moves_started"] == 0
        finally:
            c.disconnect()
            r.disconnect()


def test_stall_leaves_ur_rtde_returning_a_stale_pose():
    """The behaviour the driver guards against: once the stream stops, isConnected() turns False
    after ur_rtde's 2.5 s read deadline, and getActualTCPPose() still returns the last value."""
    with ur_fake() as f:
        r = rtde_receive.RTDEReceiveInterface(f.host)
        try:
            # Stalled until ended below, longer than any wait: the silence outlasts ur_rtde's
            # deadline however late this thread runs.
            t_stall = f.control("stall", seconds=10 * WAIT_S)["timestamp"]  # s, the fake's clock
            pose = r.getActualTCPPose()  # the arm is still: every sample has this pose
            wait_until(lambda: not r.isConnected(), WAIT_S, "isConnected() False after the stall")
            assert r.getTimestamp() <= t_stall  # s: until its read deadline no data came...
            assert r.getActualTCPPose() == pose  # ...and the stale pose is returned without an error
        finally:
            f.control("stall", seconds=0.0)
            r.disconnect()


def test_noise_fault_perturbs_reported_poses(fake, recv):
    t_on = fake.control("noise", pose_mm=0.5, pose_deg=0.0)["timestamp"]  # s, the fake's clock
    try:
        xs = distinct_samples(recv, 20, t_on, lambda: recv.getActualTCPPose()[0])
        assert np.std(xs) * 1000.0 > 0.05  # mm: sd 0.5 mm configured, the arm is still
    finally:
        t_off = fake.control("noise", pose_mm=0.0, pose_deg=0.0)["timestamp"]
    poses = distinct_samples(recv, 5, t_off, recv.getActualTCPPose)
    assert all(p == poses[0] for p in poses)  # noise off: a still arm reports one pose


def test_polyscope_x_version_skips_the_dashboard():
    """Reporting 10.7 the fake is PolyScope X to ur_rtde: no dashboard connection, and (below
    10.10) no script upload either, so no control program runs."""
    with ur_fake("--version", "10.7.0") as f:
        c = rtde_control.RTDEControlInterface(f.host)
        try:
            st = f.status()
            assert st["connections"]["dashboard"] == 0 and st["connections"]["rtde"] == 1
            assert st["scripts_received"] == 0 and not c.isProgramRunning()
        finally:
            c.disconnect()


# --- raw RTDE ------------------------------------------------------------------------------


class RawRtde:
    """A bare RTDE client: messages framed and parsed by drivers/ur/rtde.py."""

    def __init__(self, host, port=rtde.RTDE_PORT):
        self.sock = socket.create_connection((host, port), timeout=WAIT_S)
        self.decoder = rtde.MessageDecoder()
        self.pending = []

    def send(self, typ, payload=b""):
        self.sock.sendall(rtde.encode_message(typ, payload))

    def recv(self):
        """The next message: (type, payload)."""
        while not self.pending:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            self.pending.extend(self.decoder.feed(data))
        return self.pending.pop(0)

    def request(self, typ, payload=b""):
        self.send(typ, payload)
        while True:
            t, body = self.recv()
            if t == typ:
                return body

    def setup_outputs(self, hz, names):
        """(recipe id, types) of an output recipe of ``names`` at ``hz``, names as ur_rtde
        writes them (with a trailing comma)."""
        return rtde.decode_setup_reply(self.request(rtde.SETUP_OUTPUTS,
                                                    rtde.encode_output_setup(hz, names, trailing_comma=True)))

    def setup_inputs(self, names):
        return rtde.decode_setup_reply(self.request(rtde.SETUP_INPUTS, rtde.encode_input_setup(names)))

    def start(self):
        return rtde.decode_success(self.request(rtde.START))

    def next_data(self, recipe):
        """The values of the next ``U`` package, decoded with ``recipe``."""
        while True:
            t, body = self.recv()
            if t == rtde.DATA_PACKAGE:
                return recipe.unpack(body)

    def close(self):
        self.sock.close()


def test_raw_rtde_protocol_replies(fake):
    a, b = RawRtde(fake.host), RawRtde(fake.host)
    try:
        assert rtde.decode_success(a.request(rtde.REQUEST_PROTOCOL_VERSION, rtde.encode_protocol_version(2)))
        major, minor, bugfix, _build = rtde.decode_controller_version(a.request(rtde.GET_URCONTROL_VERSION))
        assert (major, minor, bugfix) == (5, 11, 0)
        # S before any output recipe is refused.
        assert a.start() is False
        # Input recipes count 1, 2, ... per connection; a register held elsewhere is IN_USE.
        assert a.setup_inputs(["input_int_register_30", "input_double_register_30"]) == (1, ["INT32", "DOUBLE"])
        assert a.setup_inputs(["input_int_register_31"])[0] == 2
        rid, types = b.setup_inputs(["input_double_register_40", "input_int_register_30"])
        assert rid == 0 and types[1] == "IN_USE"
        rid, types = b.setup_inputs(["no_such_input"])
        assert rid == 0 and "NOT_FOUND" in types
        assert a.setup_outputs(500.0, ["timestamp", "no_such_output"]) == (0, ["DOUBLE", "NOT_FOUND"])
        # Output recipe ids start at 1, independent of the input ids; types as ur_rtde decodes.
        names = ["timestamp", "actual_TCP_pose", "robot_mode", "runtime_state"]
        rid, types = a.setup_outputs(500.0, names)
        assert (rid, types) == (1, ["DOUBLE", "VECTOR6D", "INT32", "UINT32"])
        assert a.start() is True
        # b at 125 Hz beside a at 500 Hz: each connection has its own output frequency.
        assert b.setup_outputs(125.0, ["timestamp"])[0] == 1
        assert b.start() is True
        # Stamps are the controller clock of the 2 ms control cycle a sample was taken in, so
        # the rate shows in them however busy the host: never off the cycle grid, never a cycle
        # twice. (That every period is sent, even when the fake looks late, is checked on a
        # manual clock, below.)
        for conn, recipe, hz in ((a, rtde.Recipe(1, names, types), 500.0),
                                 (b, rtde.Recipe(1, ["timestamp"], ["DOUBLE"]), 125.0)):
            stamps = [conn.next_data(recipe)[0] for _ in range(200)]
            steps = np.diff(stamps) * hz  # in periods of the requested rate
            assert np.all(np.abs(steps - np.round(steps)) < 1e-6), hz  # on the grid of 1/hz s
            assert np.all(np.round(steps) >= 1), hz  # strictly advancing, never faster than asked
        assert rtde.decode_success(a.request(rtde.PAUSE))
        assert rtde.decode_success(b.request(rtde.PAUSE))
        # Closing a's connection frees its registers for b.
        a.close()
        wait_until(lambda: "input_int_register_30" not in fake.status()["input_claims"], WAIT_S,
                   "a's registers freed")
        assert b.setup_inputs(["input_int_register_30"])[0] == 1
    finally:
        a.close()
        b.close()


class ManualClock:
    """A controller clock that moves only when the test says (s)."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def in_process_fake(clock, host="127.0.0.25"):
    """The fake in this process on free ports (pure-Python clients only), on ``clock``."""
    return FakeUR(host, rtde_port=0, dashboard_port=0, script_port=0, control_port=None, clock=clock)


@pytest.mark.parametrize("version, hz, cycles", [("5.11.0", 500.0, 1), ("5.11.0", 125.0, 4), ("3.15.0", 125.0, 1)])
def test_output_stream_sends_every_period_on_the_cycle_even_when_the_fake_looks_late(version, hz, cycles):
    """On the controller's clock: every period of the recipe's rate is sent once, stamped with its
    control cycle (2 ms on e-Series, 8 ms on CB3, s since start). The controller is real-time and
    never late; when the fake's own process is (the clock moved on by several periods before its
    stream looks), it sends each missed period, sampled at its own time, as the controller would
    have. Only a fake more than max_backlog_s (1 s) behind skips ahead."""
    cycle = 0.002 if version.startswith("5") else 0.008
    step = cycles * cycle  # s: the period asked for, in whole control cycles
    clock = ManualClock()
    with in_process_fake(clock) as f:
        clock.advance(0.5 * cycle)  # mid-cycle: no stamp sits on a rounding edge
        c = RawRtde(*f.addresses()["rtde"])
        try:
            recipe = rtde.Recipe(1, ["timestamp"], ["DOUBLE"])
            assert c.setup_outputs(hz, ["timestamp"]) == (1, ["DOUBLE"])
            assert c.start() is True
            first = c.next_data(recipe)[0]
            assert abs(first / step - round(first / step)) < 1e-9  # on the grid of the period
            jumps = [1] * 10 + [3, 1, 7, 1, 1]  # periods the clock moves before the stream looks
            got = []
            for periods in jumps:
                clock.advance(periods * step)
                got += [c.next_data(recipe)[0] for _ in range(periods)]
            want = first + np.arange(1, sum(jumps) + 1) * step
            assert np.allclose(got, want, atol=1e-9, rtol=0)  # s: each period once, none skipped
            # A fake 2 s behind (its own stall) resumes at the latest period, not 2 s late.
            clock.advance(2.0)
            latest = c.next_data(recipe)[0]
            assert abs(latest - (want[-1] + round(2.0 / step) * step)) < 1e-9
        finally:
            c.close()


def test_in_process_fake_with_free_ports_and_down_restores_them():
    """For pure-Python clients the fake can run in-process on any free ports; ``down`` closes
    them (connections refused) until its time has passed on the controller's clock, then listens
    again on the same ports."""
    clock = ManualClock()
    with in_process_fake(clock) as f:
        addr = f.addresses()["rtde"]
        socket.create_connection(addr, timeout=WAIT_S).close()
        f.down(1.5)
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(addr, timeout=WAIT_S)
        st = f.status()
        assert st["down"] and not st["program_running"]
        clock.advance(1.0)  # s: not yet
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(addr, timeout=WAIT_S)
        clock.advance(0.5)

        def listening():
            try:
                socket.create_connection(addr, timeout=WAIT_S).close()
                return True
            except ConnectionRefusedError:
                return False

        wait_until(listening, WAIT_S, "the fake listening again on the same port")
        b = RawRtde(*addr)
        try:
            assert rtde.decode_controller_version(b.request(rtde.GET_URCONTROL_VERSION))[:3] == (5, 11, 0)
        finally:
            b.close()


def test_dashboard_replies(fake):
    with socket.create_connection((fake.host, rtde.DASHBOARD_PORT), timeout=WAIT_S) as s:
        f = s.makefile("rb")
        assert f.readline().startswith(b"Connected: Universal Robots Dashboard Server")

        def ask(cmd):
            s.sendall(cmd.encode() + b"\n")
            return f.readline().decode().strip()

        assert ask("PolyscopeVersion").startswith("URSoftware 5.11.0.")
        assert ask("get serial number").isdigit()
        assert ask("is in remote control") == "true"
        assert ask("robotmode") == "Robotmode: RUNNING"
        assert ask("safetystatus") == "Safetystatus: NORMAL"
        assert ask("close safety popup") == "closing safety popup"
        assert ask("frobnicate") == "could not understand: 'frobnicate'"
        assert ask("power off") == "Powering off"
        assert ask("robotmode") == "Robotmode: POWER_OFF"
        assert ask("power on") == "Powering on"
        assert ask("brake release") == "Brake releasing"
        assert ask("robotmode") == "Robotmode: RUNNING"
        assert ask("programState").startswith("STOPPED")
