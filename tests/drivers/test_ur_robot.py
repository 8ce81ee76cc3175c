"""drivers.ur.robot.UrRobot against the UR fake (drivers/sim/ur.py) running as a subprocess on
a loopback address of its own (the UR ports are fixed): each fake reserves one with
api.simcell.reserve_ur_host, so concurrent runs, xdist workers and simulated cells never meet
another's fake. Fake noise is zero throughout.

Nothing here races the host's clock: faults are injected when the fake reports the arm moving
(not after a timer), waits poll a condition up to a bound with a wide margin (a loaded 2-core
machine can take seconds to spawn the ur_rtde child), and intervals are read on the fake's own
controller clock. What every robot does (landing, refused unsafe moves, the pose stream, stop,
protective stop, lost link, stale pose) is tested once for all of them in tests/contract."""

import math
import multiprocessing
import socket
import threading
from contextlib import contextmanager

import numpy as np
import pytest

from api.simcell import reserve_ur_host
from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.limits import MotionLimits
from drivers.errors import (
    DeviceFault,
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
    ProtocolError,
)
from drivers.sim.ur import FakeURProcess
from drivers.ur import rtde
from drivers.ur.robot import IN_USE_RETRY_S, UrRobot, read_controller_version

from waiting import When, wait_until

# Two shared cores run several test files at once and the fake is Python: a 0.1 s scheduling gap
# is possible, so tests not about staleness allow 0.3 s (still well inside the 1 s link-loss bound).
STALE_S = 0.3
# Bounds (s) on connect() and on every wait: a test fails past them and never sleeps for them.
CONNECT_S = 60.0
WAIT_S = 30.0
BOX = MotionLimits(np.array([500.0, 300.0, 200.0]), np.array([2000.0, 1500.0, 1200.0]), speed_cap_mm_s=400.0)


@contextmanager
def reserved_host():
    """A loopback address whose UR ports are free, reserved (flock) until the block ends."""
    host, lock = reserve_ur_host(20, 99)
    try:
        yield host
    finally:
        lock.close()


@contextmanager
def ur_fake(*args: str):
    """The UR fake as a process on a reserved address; ``args``: its extra options."""
    with reserved_host() as host, FakeURProcess(host, *args, start_timeout_s=WAIT_S) as f:
        yield f


def moving(f) -> bool:
    return f.status()["moving"]


def wait_for(pred, timeout_s, what):
    """wait_until for a pred that reads the driver: a DriverError counts as not yet."""
    def tolerant():
        try:
            return pred()
        except DriverError:
            return None

    return wait_until(tolerant, timeout_s, what, poll_s=0.02)


def fake_pose(f):
    return np.array(f.status()["pose"])


@pytest.fixture(scope="module")
def fake():
    with ur_fake() as f:
        yield f


@pytest.fixture(scope="module")
def robot(fake):
    r = UrRobot(fake.host, BOX, accel_mm_s2=2500.0, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
    r.connect()
    yield r
    r.close()


def test_version_and_pose_read(fake, robot):
    assert read_controller_version(fake.host)[:3] == (5, 11, 0)
    assert robot.controller_version[:3] == (5, 11, 0)
    p1 = robot.pose()
    T_fake = fake_pose(fake)
    assert translation_error_mm(p1.T_base_tool, T_fake) < 1e-6  # mm
    assert rotation_error_deg(p1.T_base_tool, T_fake) < 1e-6
    p2 = robot.pose()
    assert p2.controller_stamp_s > p1.controller_stamp_s  # s, RTDE timestamp advanced
    st = robot.state()
    assert st.connected and st.armed and not st.moving and st.fault is None and st.mode == "RUNNING"


def test_the_pose_stream_carries_every_package_of_the_controller(fake, robot):
    """The stream reads the RTDE packages from its own connection (drivers/ur/stream.py; ur_rtde's
    receive interface keeps only the latest one, which a reader on a busy PC loses): the
    controller stamps advance by exactly one 2 ms control cycle from pose to pose, however late
    the reader was scheduled."""
    robot.poses.clear()
    robot.start_stream(timeout_s=WAIT_S)
    got = []
    try:
        def enough():
            got.extend(robot.poses.take().scans)
            return len(got) >= 750  # 1.5 s of stream

        wait_until(enough, WAIT_S, "750 poses of the stream")
    finally:
        robot.stop_stream()
    ts = np.array([p.controller_stamp_s for p in got])
    assert np.allclose(np.diff(ts), 0.002, rtol=0, atol=1e-9)  # s: every cycle once, none lost
    # Measured stamps map the controller's cycles by the lower envelope of the arrival times:
    # never after a pose arrived.
    measured = np.array([p.measured_stamp_s for p in got])
    assert np.all(measured <= np.array([p.host_stamp_s for p in got]) + 1e-6)  # s
    T_fake = fake_pose(fake)  # the arm stands still: the stream shows where it is
    assert translation_error_mm(got[-1].T_base_tool, T_fake) < 1e-6  # mm


def test_scanner_link_receives_the_settled_flange_pose():
    """--scanner-control: the fake tells a scanner fake's control port the arm's trajectory; a
    stand-in JSON server here records the segments (and acks, as drivers/sim/scanner.py does)."""
    import json
    import socket

    from drivers.sim.motion import Segment

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    got = []

    def serve():
        conn, _ = srv.accept()
        with conn:
            for line in conn.makefile("rb"):
                msg = json.loads(line)
                if msg["cmd"] in ("segment", "trajectory"):
                    got.append(Segment.from_dict(msg["segment"]).end_pose())
                conn.sendall(b'{"ok": true}\n')

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        with ur_fake("--scanner-control", f"127.0.0.1:{srv.getsockname()[1]}") as f:
            r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
            try:
                r.connect()
                T1 = r.pose().T_base_tool.copy()
                T1[:3, 3] += [30.0, 0.0, -20.0]
                r.move_to(T1, 200.0, timeout_s=WAIT_S)
                # the initial trajectory, then the move's segment (sent by the link's own thread)
                wait_for(lambda: len(got) >= 2, WAIT_S, "the move's segment at the scanner")
                assert translation_error_mm(got[-1], T1) < 0.01  # mm
                assert rotation_error_deg(got[-1], T1) < 0.001
            finally:
                r.close()
    finally:
        srv.close()


@pytest.mark.parametrize("fault", ["down", "drop"])
def test_link_loss_mid_move_raises_and_reconnect_works(fault):
    with ur_fake() as f:
        host = f.host
        r = UrRobot(host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            T0 = r.pose().T_base_tool
            T1 = T0.copy()
            T1[1, 3] += 300.0  # mm: ~3 s at 100 mm/s
            injector = When(lambda: moving(f), lambda: f.control(fault, seconds=0.5), "the arm moving")
            # The link dies while the arm moves. Unnoticed, the move would end otherwise: landed
            # (after a drop, if ur_rtde reconnected by itself), a DeviceFault for the stopped
            # script (after a down) or a DriverTimeout at its deadline. It must be a lost link.
            with pytest.raises(DriverConnectionError):
                r.move_to(T1, 100.0, timeout_s=WAIT_S)
            injector.check()
            assert not r.state().connected
            # the ur_rtde child is ended at once, so that its own thread cannot reconnect later
            wait_for(lambda: not [p for p in multiprocessing.active_children() if p.name == f"ur-rtde-{host}"],
                     WAIT_S, "the ur_rtde child ended after the link loss")
            with pytest.raises(DriverConnectionError):
                r.pose()
            wait_for(lambda: not f.status()["down"], WAIT_S, "fake back up")
            wait_for(lambda: (r.connect() or True), CONNECT_S, "reconnect")
            assert r.state().armed
            wait_for(lambda: not f.status()["moving"], WAIT_S, "arm stopped after the reboot")
            p = r.pose()
            assert translation_error_mm(p.T_base_tool, fake_pose(f)) < 1e-6  # mm
            back = r.move_to(T0, 300.0, timeout_s=WAIT_S)
            assert translation_error_mm(back.T_base_tool, T0) < 0.01  # mm
        finally:
            r.close()


def test_tcp_offset_read_from_controller_and_flange_returned():
    # The controller's TCP: 100 mm along flange z, turned 30 deg about z (m, rotation vector).
    with ur_fake("--tcp-offset", f"0.01,0,0.1,0,0,{math.radians(30)}") as f:
        r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            assert np.allclose(r.T_flange_tcp[:3, 3], [10.0, 0.0, 100.0], atol=1e-9)  # mm
            T = r.pose().T_base_tool
            assert translation_error_mm(T, fake_pose(f)) < 1e-6  # the flange, not the TCP
            assert rotation_error_deg(T, fake_pose(f)) < 1e-6
            T1 = T.copy()
            T1[:3, 3] += [20.0, 10.0, -15.0]
            settled = r.move_to(T1, 200.0, timeout_s=WAIT_S)
            assert translation_error_mm(settled.T_base_tool, T1) < 0.01  # mm
            assert translation_error_mm(fake_pose(f), T1) < 0.01  # the fake's flange went there
        finally:
            r.close()
        # Configured explicitly (the same TCP): identical flange poses.
        tcp = np.array(r.T_flange_tcp)
        r2 = UrRobot(f.host, BOX, tcp_offset_T=tcp, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r2.connect()
            assert translation_error_mm(r2.pose().T_base_tool, fake_pose(f)) < 1e-6
        finally:
            r2.close()


def test_target_the_controller_refuses_is_a_device_fault():
    with ur_fake() as f:
        r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            T1 = r.pose().T_base_tool.copy()
            T1[0, 3] -= 50.0
            f.control("refuse_moves", on=True)
            with pytest.raises(DeviceFault, match="control script is not running"):
                r.move_to(T1, 100.0, timeout_s=WAIT_S)
            st = f.status()
            assert st["commands_received"]["movel"] == 1 and st["moves_started"] == 0
            assert not r.state().armed  # the script stopped, as after an unreachable target
        finally:
            r.close()


def test_polyscope_x_controller_reconnects_without_crashing():
    """Major >= 10: ur_rtde's own reconnect() segfaults (docs/protocols/robots.md D.3); the driver never calls
    it and rebuilds its objects in a fresh child process, so this process survives."""
    with ur_fake("--version", "10.11.0") as f:
        r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            assert r.controller_version[:2] == (10, 11)
            r.pose()
            f.control("down", seconds=0.5)
            wait_for(lambda: not r.state().connected, WAIT_S, "link loss noticed")
            wait_for(lambda: not f.status()["down"], WAIT_S, "fake back up")
            wait_for(lambda: (r.connect() or True), CONNECT_S, "reconnect")
            assert translation_error_mm(r.pose().T_base_tool, fake_pose(f)) < 1e-6  # mm
            assert r.state().armed
        finally:
            r.close()


def test_connect_times_out_when_the_server_never_streams():
    """An RTDE server that answers the setup (V, v, O, S) but never sends data: ur_rtde's
    constructor then waits forever holding its GIL; the driver gives up after connect_timeout_s
    and kills the child that holds it."""
    with reserved_host() as host:
        _connect_times_out_when_the_server_never_streams(host)


def _connect_times_out_when_the_server_never_streams(host):
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, rtde.RTDE_PORT))
    srv.listen(4)
    srv.settimeout(0.2)
    done = threading.Event()
    replies = {rtde.REQUEST_PROTOCOL_VERSION: rtde.encode_success(True),
               rtde.GET_URCONTROL_VERSION: rtde.encode_controller_version((5, 11, 0, 1)),
               rtde.START: rtde.encode_success(True)}

    def answer(conn):
        decoder = rtde.MessageDecoder()
        conn.settimeout(0.2)
        while not done.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            for typ, body in decoder.feed(data):
                reply = replies.get(typ)
                if typ == rtde.SETUP_OUTPUTS:
                    _hz, names = rtde.decode_output_setup(body)
                    reply = rtde.encode_setup_reply(1, ["DOUBLE"] * len(names))
                if reply is not None:
                    conn.sendall(rtde.encode_message(typ, reply))

    def serve():
        while not done.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=answer, args=(conn,), daemon=True).start()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        # 1.5 s: the bound under test (on a loaded host the child may still be starting then;
        # either way connect() gives up at its bound and the child is killed)
        r = UrRobot(host, BOX, connect_timeout_s=1.5)
        with pytest.raises(DriverTimeout, match="did not connect within"):
            r.connect()
        # The child stuck in ur_rtde's constructor was killed, not leaked.
        assert not [p for p in multiprocessing.active_children() if p.name == f"ur-rtde-{host}"]
        assert not r.state().connected
    finally:
        done.set()
        srv.close()
        th.join(timeout=2.0)


def test_connect_times_out_on_a_server_that_never_answers():
    with reserved_host() as host, socket.socket() as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, rtde.RTDE_PORT))
        srv.listen(4)  # the kernel accepts; nothing ever answers
        r = UrRobot(host, BOX, connect_timeout_s=1.0)
        with pytest.raises(DriverTimeout, match="no RTDE version reply within 1 s"):
            r.connect()
        r.close()
        assert not r.state().connected
        assert not [p for p in multiprocessing.active_children() if p.name == f"ur-rtde-{host}"]


@pytest.mark.parametrize("replies, error", [
    ([b"\x00\x02V"], "UR 127.0.0.1: RTDE message size 2 < 3"),
    ([b"\x00\x04V\x01", b"\x00\x12v" + bytes(15)], "UR 127.0.0.1: RTDE version reply has 15 bytes, expected 16"),
])
def test_a_malformed_version_reply_is_a_protocol_error_naming_the_controller(replies, error):
    """A server on RTDE's framing that answers V / v with bytes the protocol does not allow."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)

        def answer():
            conn, _ = srv.accept()
            with conn:
                for reply in replies:  # one reply per request
                    conn.recv(64)
                    conn.sendall(reply)
                conn.recv(64)  # until the client closes

        th = threading.Thread(target=answer, daemon=True)
        th.start()
        with pytest.raises(ProtocolError, match=error):
            read_controller_version("127.0.0.1", timeout_s=WAIT_S, port=srv.getsockname()[1])
        th.join(WAIT_S)


def test_connect_to_a_controller_that_is_not_there_fails_at_once_naming_it():
    """Nothing listens (a controller switched off): connection refused, whatever the bound."""
    with reserved_host() as host:
        r = UrRobot(host, BOX)  # the default bound, which is long enough for a busy cell PC
        with pytest.raises(DriverConnectionError, match=f"UR {host}:30004: cannot reach the RTDE server"):
            r.connect()
        assert not r.state().connected
        assert not [p for p in multiprocessing.active_children() if p.name == f"ur-rtde-{host}"]


def test_arm_powers_on_restarts_the_script_and_leaves_protective_stops_to_the_operator():
    with ur_fake() as f:
        r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            assert r.dashboard("power off").lower().startswith("powering off")
            wait_for(lambda: not r.state().armed, WAIT_S, "not armed after power off")
            st = r.arm()
            assert st.armed and st.mode == "RUNNING"
            assert f.status()["moves_started"] == 0  # arming moves nothing
            f.control("protective_stop")
            wait_for(lambda: r.state().fault, WAIT_S, "protective stop reported")
            with pytest.raises(DeviceStateError, match="protective stop.*pendant"):
                r.arm()
        finally:
            r.close()


def _hold_input_register(host: str, name: str = "input_int_register_0") -> socket.socket:
    """A raw RTDE connection that takes ``name`` in an input recipe (as a fieldbus adapter or a
    connection the controller has not torn down yet would hold it)."""
    s = socket.create_connection((host, rtde.RTDE_PORT), timeout=WAIT_S)
    s.sendall(rtde.encode_message(rtde.SETUP_INPUTS, rtde.encode_input_setup([name])))
    decoder, replies = rtde.MessageDecoder(), []
    while not replies:
        data = s.recv(4096)
        assert data, "the fake closed the connection"
        replies.extend(decoder.feed(data))
    typ, body = replies[0]
    assert typ == rtde.SETUP_INPUTS and rtde.decode_setup_reply(body)[0] == 1, body  # recipe 1: now held
    return s


def rtde_connections(f) -> int:
    return f.status()["connections"]["rtde"]


def test_connect_waits_for_input_registers_the_controller_is_still_freeing():
    with ur_fake() as f:
        held = _hold_input_register(f.host)
        n0 = rtde_connections(f)
        # Freed once the control interface was refused and is retrying: connections are the
        # version request, the receive interface, the refused control interface, a retry.
        freer = When(lambda: rtde_connections(f) >= n0 + 4, held.close, "a retried control connection")
        r = UrRobot(f.host, BOX, stale_after_s=STALE_S, connect_timeout_s=CONNECT_S)
        try:
            r.connect()
            freer.check()
            assert r.state().connected and r.pose() is not None
            assert "input_int_register_0" in f.status()["input_claims"]  # now the driver's
        finally:
            r.close()
            held.close()


def test_registers_held_for_good_fail_connect_with_the_controllers_reason():
    with ur_fake() as f:
        held = _hold_input_register(f.host)
        r = UrRobot(f.host, BOX, connect_timeout_s=CONNECT_S)
        try:
            n0 = rtde_connections(f)
            # The controller's reason, after IN_USE_RETRY_S of retries: not a timeout at the bound.
            with pytest.raises(DriverConnectionError, match="already in use"):
                r.connect()
            retries = rtde_connections(f) - n0 - 3  # less the version, receive and first control
            assert 1 <= retries <= IN_USE_RETRY_S / 0.1 + 1  # one try per 0.1 s of the window
            assert not r.state().connected
        finally:
            r.close()
            held.close()
