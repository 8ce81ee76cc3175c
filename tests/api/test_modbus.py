"""api.modbus against the real pymodbus client on loopback, with a fake CellControl.

Registers are decoded here with struct, from the map in docs/modbus.md, not with the module's
encoder, so a word-order or address mistake in the server shows up as a failed test.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from api.modbus import (
    HR,
    IR,
    MAP_VERSION,
    CampaignCode,
    CellCommandError,
    CellStatus,
    Command,
    Flag,
    ModbusServer,
    ModbusServerError,
    ResultCode,
    ServiceState,
    encode_status,
)

from waiting import wait_until

UNIT = 1
WAIT_S = 30.0  # bound on every wait for the server; a test fails past it, it never sleeps for it
CLIENT_S = 10.0  # s: the client's bound on one request (a loaded 2-core host answers late, not never)
F32_TOL = 1e-4  # float32 round trip of values below ~1000 (mm, deg, %)
KEY = 0xDEADBEEF


# -- the fake service --------------------------------------------------------------------------
def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


ROLL_DEG, PITCH_DEG, YAW_DEG = 12.5, -31.0, 147.25
XYZ_MM = np.array([41.25, -17.5, 123.456])


def example_T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(math.radians(YAW_DEG)) @ rot_y(math.radians(PITCH_DEG)) @ rot_x(math.radians(ROLL_DEG))
    T[:3, 3] = XYZ_MM
    return T


def example_status(**changes) -> CellStatus:
    fields = {
        "service_state": ServiceState.ARMED,
        "campaign_state": CampaignCode.RUNNING,
        "samples_taken": 17,
        "samples_planned": 30,
        "progress_pct": 56.6667,
        "last_error": ResultCode.DEVICE_ERROR,
        "active_number": 70001,  # above 16 bits: checks both words of the u32
        "T_tool_lidar": example_T(),
        "sd_rot_deg": 0.0123,
        "sd_trans_mm": 0.234,
        "drift_rot_deg": 0.0456,
        "drift_trans_mm": 0.789,
        "last_result_number": 70002,
    }
    fields.update(changes)
    return CellStatus(**fields)


class FakeControl:
    """Counts calls; a method raises what is in ``fail[name]``; status() returns ``current``."""

    def __init__(self, status: CellStatus | None = None):
        self.current = status if status is not None else example_status()
        self.fail: dict[str, BaseException] = {}
        self.calls: Counter[str] = Counter()
        self.order: list[str] = []
        self._lock = threading.Lock()

    def _call(self, name: str) -> None:
        with self._lock:
            self.calls[name] += 1
            self.order.append(name)
        if name in self.fail:
            raise self.fail[name]

    def status(self) -> CellStatus:
        if "status" in self.fail:
            raise self.fail["status"]
        return self.current

    def start_campaign(self) -> None:
        self._call("start_campaign")

    def pause(self) -> None:
        self._call("pause")

    def resume(self) -> None:
        self._call("resume")

    def abort(self) -> None:
        self._call("abort")

    def calibrate_last(self) -> None:
        self._call("calibrate_last")

    def activate_last(self) -> None:
        self._call("activate_last")


# -- fixtures and decoding -------------------------------------------------------------------
@pytest.fixture
def fake():
    return FakeControl()


def make_server(fake, **kw) -> ModbusServer:
    server = ModbusServer(fake, port=0, unit_id=UNIT, refresh_s=0.05, **kw)
    server.start()
    return server


@pytest.fixture
def server(fake):
    s = make_server(fake)
    yield s
    s.stop()


@pytest.fixture
def client(server):
    c = ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0)
    assert c.connect()
    yield c
    c.close()


def read_ir(client) -> list[int]:
    r = client.read_input_registers(0, count=IR.COUNT, device_id=UNIT)
    assert not r.isError(), r
    return r.registers


def f32(regs, addr) -> float:
    """Big-endian word order: the high word at the lower address."""
    return struct.unpack(">f", struct.pack(">HH", regs[addr], regs[addr + 1]))[0]


def u32(regs, addr) -> int:
    return (regs[addr] << 16) | regs[addr + 1]


def message(regs) -> str:
    raw = struct.pack(f">{IR.COUNT - IR.MESSAGE}H", *regs[IR.MESSAGE : IR.COUNT])
    return raw.rstrip(b"\0").decode("ascii")


def flag(regs, bit) -> bool:
    return bool(regs[IR.FLAGS] >> bit & 1)


def send(client, command: int, seq: int, key: int | None = None):
    values = [command, seq] if key is None else [command, seq, key >> 16, key & 0xFFFF]
    r = client.write_registers(HR.COMMAND, values, device_id=UNIT)
    return r


def read_until(read, predicate, what: str):
    """The first value of read() that satisfies predicate; fails the test after WAIT_S s."""

    def hit():
        value = read()
        return [value] if predicate(value) else None

    return wait_until(hit, WAIT_S, what)[0]


def wait_ack(client, seq: int) -> list[int]:
    """Input registers once the server acknowledged ``seq`` and has nothing pending."""
    return read_until(lambda: read_ir(client),
                      lambda r: r[IR.ACK_SEQ] == seq and r[IR.PENDING] == 0 and not flag(r, Flag.COMMAND_BUSY),
                      f"acknowledgement of sequence {seq}")


def command(client, cmd: int, seq: int, key: int | None = None) -> list[int]:
    r = send(client, cmd, seq, key)
    assert not r.isError(), r
    return wait_ack(client, seq)


# -- the map is the one docs/modbus.md publishes ---------------------------------------------
MAP_DOC = Path(__file__).resolve().parents[2] / "docs" / "modbus.md"


def doc_table(heading: str) -> list[list[str]]:
    """The body rows (cells stripped) of the first Markdown table under ``heading``."""
    lines = MAP_DOC.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("#") and heading in line)
    rows = []
    for line in lines[start + 1 :]:
        if line.startswith("#"):
            break
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    return rows[2:]  # after the header and the |---| row


def doc_codes(heading: str) -> dict[int, str]:
    """{code: name} of a code table; "IDLE (no campaign yet)" counts as IDLE, "11-15 | -" is skipped."""
    return {int(r[0]): r[1].split()[0] for r in doc_table(heading) if r[0].isdigit()}


@pytest.mark.parametrize("heading, enum", [
    ("Service state (IR 2)", ServiceState),
    ("Campaign state (IR 3)", CampaignCode),
    ("Flags (IR 9", Flag),
    ("Commands (HR 0)", Command),
    ("Result codes (IR 11", ResultCode),
], ids=lambda x: x if isinstance(x, str) else x.__name__)
def test_codes_are_those_of_the_published_map(heading, enum):
    assert doc_codes(heading) == {m.value: m.name for m in enum}


def test_register_blocks_are_those_of_the_published_map():
    def addresses(heading):
        out = []
        for r in doc_table(heading):
            lo, _, hi = r[0].partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
        return out

    assert addresses("Input registers") == list(range(IR.COUNT))  # 0..77, no gap, no overlap
    assert addresses("Holding registers") == list(range(HR.COUNT))
    assert MAP_VERSION == 1 and "version 1" in MAP_DOC.read_text().splitlines()[0]


# -- status ----------------------------------------------------------------------------------
def test_status_registers_decode_to_the_fake_values(client, fake):
    regs = read_ir(client)
    st = fake.current
    assert regs[IR.MAP_VERSION] == 1
    assert regs[IR.SERVICE_STATE] == ServiceState.ARMED == 4
    assert regs[IR.CAMPAIGN_STATE] == CampaignCode.RUNNING == 1
    assert regs[IR.SAMPLES_TAKEN] == 17 and regs[IR.SAMPLES_PLANNED] == 30
    assert regs[IR.LAST_ERROR] == ResultCode.DEVICE_ERROR == 10
    assert f32(regs, IR.PROGRESS_PCT) == pytest.approx(st.progress_pct, abs=F32_TOL)
    assert u32(regs, IR.ACTIVE_NUMBER) == 70001
    assert u32(regs, IR.LAST_RESULT_NUMBER) == 70002
    xyz = [f32(regs, IR.XYZ_MM + 2 * i) for i in range(3)]
    np.testing.assert_allclose(xyz, XYZ_MM, atol=F32_TOL)  # mm
    rpy = [f32(regs, IR.RPY_DEG + 2 * i) for i in range(3)]
    np.testing.assert_allclose(rpy, [ROLL_DEG, PITCH_DEG, YAW_DEG], atol=F32_TOL)  # deg
    for addr, value in [(IR.SD_ROT_DEG, 0.0123), (IR.SD_TRANS_MM, 0.234),
                        (IR.DRIFT_ROT_DEG, 0.0456), (IR.DRIFT_TRANS_MM, 0.789)]:
        assert f32(regs, addr) == pytest.approx(value, abs=F32_TOL)


def test_quaternion_registers_describe_the_active_rotation(client):
    regs = read_ir(client)
    w, x, y, z = (f32(regs, IR.QUAT_WXYZ + 2 * i) for i in range(4))
    assert math.hypot(w, x, y, z) == pytest.approx(1.0, abs=1e-6)
    assert w >= 0
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    np.testing.assert_allclose(R, example_T()[:3, :3], atol=1e-6)  # float32 quaternion components


def test_flags_and_discrete_inputs_agree(client):
    regs = read_ir(client)
    bits = client.read_discrete_inputs(0, count=16, device_id=UNIT).bits
    for b in Flag:
        assert bits[b] == flag(regs, b), b.name
    assert flag(regs, Flag.RUNNING) and flag(regs, Flag.ARMED) and flag(regs, Flag.ACTIVE_CALIBRATION)
    assert flag(regs, Flag.LAST_RESULT)
    assert not flag(regs, Flag.PAUSED) and not flag(regs, Flag.STATUS_STALE) and not flag(regs, Flag.ACTIVATE_ENABLED)


def test_no_active_calibration_reads_nan_and_clears_its_flag(fake, client):
    fake.current = example_status(T_tool_lidar=None, active_number=0, sd_rot_deg=math.nan,
                                  campaign_state=CampaignCode.IDLE)
    regs = read_until(lambda: read_ir(client), lambda r: r[IR.CAMPAIGN_STATE] == CampaignCode.IDLE, "refresh")
    assert all(math.isnan(f32(regs, IR.XYZ_MM + 2 * i)) for i in range(10))
    assert math.isnan(f32(regs, IR.SD_ROT_DEG))
    assert u32(regs, IR.ACTIVE_NUMBER) == 0
    assert not flag(regs, Flag.ACTIVE_CALIBRATION) and not flag(regs, Flag.RUNNING)


def test_heartbeat_advances(client):
    first = read_ir(client)[IR.HEARTBEAT]
    read_until(lambda: read_ir(client)[IR.HEARTBEAT], lambda hb: hb != first, "heartbeat change")


def test_failing_status_marks_the_registers_stale_and_the_server_keeps_answering(fake, client):
    fake.fail["status"] = RuntimeError("store locked")
    regs = read_until(lambda: read_ir(client), lambda r: flag(r, Flag.STATUS_STALE), "stale flag")
    assert regs[IR.SAMPLES_TAKEN] == 17  # the last good status stays readable
    del fake.fail["status"]
    read_until(lambda: read_ir(client), lambda r: not flag(r, Flag.STATUS_STALE), "stale flag cleared")


# -- commands ------------------------------------------------------------------------------
def test_start_runs_once_per_new_sequence(client, fake):
    regs = command(client, Command.START_CAMPAIGN, 1)
    assert regs[IR.RESULT] == ResultCode.OK and regs[IR.ACK_COMMAND] == Command.START_CAMPAIGN
    assert fake.calls["start_campaign"] == 1
    assert not send(client, Command.START_CAMPAIGN, 1).isError()  # same sequence: ignored
    command(client, Command.NONE, 2)  # a later acknowledgement proves the repeat was seen
    assert fake.calls["start_campaign"] == 1
    command(client, Command.START_CAMPAIGN, 3)
    assert fake.calls["start_campaign"] == 2


def test_command_and_sequence_written_separately(client, fake):
    assert not client.write_register(HR.COMMAND, Command.ABORT, device_id=UNIT).isError()
    assert fake.calls["abort"] == 0  # the command word alone does nothing
    assert not client.write_register(HR.SEQUENCE, 1, device_id=UNIT).isError()
    wait_ack(client, 1)
    assert fake.calls["abort"] == 1


def test_commands_run_in_sequence_order(client, fake):
    for seq, cmd in enumerate([Command.PAUSE, Command.RESUME, Command.CALIBRATE_LAST], start=1):
        assert not send(client, cmd, seq).isError()
    regs = wait_ack(client, 3)
    assert fake.order == ["pause", "resume", "calibrate_last"]
    assert regs[IR.ACK_COMMAND] == Command.CALIBRATE_LAST


def test_sequence_jump_is_not_run(client, fake):
    regs = command(client, Command.START_CAMPAIGN, 5)  # the register held 0: 5 is not 0 + 1
    assert regs[IR.RESULT] == ResultCode.SEQUENCE_ERROR == 12
    assert fake.calls["start_campaign"] == 0
    assert "not run" in message(regs)
    regs = command(client, Command.START_CAMPAIGN, 6)
    assert regs[IR.RESULT] == ResultCode.OK and fake.calls["start_campaign"] == 1


def test_sequence_wraps_around(fake):
    server = make_server(fake)
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            command(c, Command.NONE, 1)
            assert not c.write_register(HR.SEQUENCE, 0xFFFF, device_id=UNIT).isError()  # a jump: resync
            wait_ack(c, 0xFFFF)
            regs = command(c, Command.ABORT, 0)
            assert regs[IR.RESULT] == ResultCode.OK and fake.calls["abort"] == 1
    finally:
        server.stop()


def test_refused_command_reports_its_code_and_message(client, fake):
    fake.fail["pause"] = CellCommandError(ResultCode.WRONG_STATE, "no campaign is running")
    regs = command(client, Command.PAUSE, 1)
    assert regs[IR.RESULT] == ResultCode.WRONG_STATE == 4
    assert message(regs) == "no campaign is running"
    fake.fail["start_campaign"] = CellCommandError(ResultCode.NOT_ARMED, "robot not armed")
    regs = command(client, Command.START_CAMPAIGN, 2)
    assert regs[IR.RESULT] == ResultCode.NOT_ARMED == 1


def test_exception_in_control_is_an_internal_error_and_the_server_survives(client, fake):
    fake.fail["resume"] = RuntimeError("boom")
    regs = command(client, Command.RESUME, 1)
    assert regs[IR.RESULT] == ResultCode.INTERNAL_ERROR == 255
    assert "boom" in message(regs)
    regs = command(client, Command.ABORT, 2)
    assert regs[IR.RESULT] == ResultCode.OK and fake.calls["abort"] == 1


def test_long_message_is_cut_to_64_characters(client, fake):
    fake.fail["abort"] = CellCommandError(ResultCode.NO_CAMPAIGN, "x" * 100 + " é")
    regs = command(client, Command.ABORT, 1)
    assert message(regs) == "x" * 64


# -- activate (privileged) -------------------------------------------------------------------
def test_activate_refused_when_disabled_even_with_a_key(client, fake):
    regs = command(client, Command.ACTIVATE_LAST, 1, key=KEY)
    assert regs[IR.RESULT] == ResultCode.NOT_PERMITTED == 7
    assert fake.calls["activate_last"] == 0


def test_activate_needs_the_key_and_the_key_is_consumed(fake):
    server = make_server(fake, allow_activate=True, activate_key=KEY)
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            assert flag(read_ir(c), Flag.ACTIVATE_ENABLED)
            assert command(c, Command.ACTIVATE_LAST, 1)[IR.RESULT] == ResultCode.BAD_KEY == 8
            assert command(c, Command.ACTIVATE_LAST, 2, key=KEY ^ 1)[IR.RESULT] == ResultCode.BAD_KEY
            assert fake.calls["activate_last"] == 0
            regs = command(c, Command.ACTIVATE_LAST, 3, key=KEY)
            assert regs[IR.RESULT] == ResultCode.OK and fake.calls["activate_last"] == 1
            assert c.read_holding_registers(HR.KEY, count=2, device_id=UNIT).registers == [0, 0]  # write-only
            assert command(c, Command.ACTIVATE_LAST, 4)[IR.RESULT] == ResultCode.BAD_KEY  # used up by seq 3
            assert fake.calls["activate_last"] == 1
    finally:
        server.stop()


def test_key_written_before_the_command_counts(fake):
    server = make_server(fake, allow_activate=True, activate_key=KEY)
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            assert not c.write_registers(HR.KEY, [KEY >> 16, KEY & 0xFFFF], device_id=UNIT).isError()
            assert command(c, Command.ACTIVATE_LAST, 1)[IR.RESULT] == ResultCode.OK
    finally:
        server.stop()


def test_a_16_bit_key_can_be_written_into_the_low_word_alone(fake):
    server = make_server(fake, allow_activate=True, activate_key=4321)
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            assert not c.write_register(HR.KEY + 1, 4321, device_id=UNIT).isError()
            assert command(c, Command.ACTIVATE_LAST, 1)[IR.RESULT] == ResultCode.OK
            assert fake.calls["activate_last"] == 1
    finally:
        server.stop()


def test_activate_configuration_is_checked():
    with pytest.raises(ValueError, match="activate_key"):
        ModbusServer(FakeControl(), allow_activate=True)
    with pytest.raises(ValueError, match="activate_key"):
        ModbusServer(FakeControl(), allow_activate=True, activate_key=0)
    with pytest.raises(ValueError, match="unit_id"):
        ModbusServer(FakeControl(), unit_id=256)


# -- bad requests ------------------------------------------------------------------------------
def assert_still_answers(client):
    assert read_ir(client)[IR.MAP_VERSION] == 1


def test_unknown_command_code_is_an_illegal_value(client, fake):
    r = send(client, 99, 1)
    assert r.isError() and r.exception_code == 3  # ILLEGAL DATA VALUE
    assert client.read_holding_registers(HR.COMMAND, count=2, device_id=UNIT).registers == [0, 0]  # nothing stored
    assert_still_answers(client)
    assert read_ir(client)[IR.ACK_SEQ] == 0 and sum(fake.calls.values()) == 0


@pytest.mark.parametrize("request_", [
    ("write_register", (50, 1), 2),  # holding register outside the map: ILLEGAL DATA ADDRESS
    ("write_registers", (3, [1, 2]), 2),  # runs past the last holding register
    ("read_input_registers", (IR.COUNT - 1, 2), 2),
    ("write_coil", (0, True), 1),  # no coils: ILLEGAL FUNCTION
    ("read_coils", (0, 1), 1),
    ("read_discrete_inputs", (16, 1), 2),
])
def test_bad_requests_get_a_modbus_exception(client, request_):
    name, args, code = request_
    fn = getattr(client, name)
    r = fn(args[0], count=args[1], device_id=UNIT) if name.startswith("read") else fn(*args, device_id=UNIT)
    assert r.isError() and r.exception_code == code, r
    assert_still_answers(client)


def test_other_unit_id_gets_a_gateway_exception(client):
    r = client.read_input_registers(0, count=2, device_id=UNIT + 1)
    assert r.isError() and r.exception_code == 0x0B
    assert_still_answers(client)


def test_unit_id_zero_answers_every_unit_id(fake):
    server = ModbusServer(fake, port=0, unit_id=0, refresh_s=0.05)
    server.start()
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            for unit in (0, 1, 17, 255):
                r = c.read_input_registers(IR.MAP_VERSION, count=1, device_id=unit)
                assert not r.isError() and r.registers == [1], (unit, r)
    finally:
        server.stop()


# -- lifecycle -------------------------------------------------------------------------------
def test_stop_twice_is_fine_and_frees_the_port(fake):
    server = make_server(fake)
    port = server.port
    assert server.running
    server.stop()
    server.stop()
    assert not server.running
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # raises if the port were still held
    again = ModbusServer(fake, port=port, refresh_s=0.05)
    again.start()
    try:
        with ModbusTcpClient("127.0.0.1", port=port, timeout=CLIENT_S, retries=0) as c:
            assert_still_answers(c)
    finally:
        again.stop()


def test_port_in_use_and_double_start_raise(fake, server):
    other = ModbusServer(fake, port=server.port)
    with pytest.raises(ModbusServerError, match="cannot serve"):
        other.start()
    assert not other.running
    with pytest.raises(ModbusServerError, match="already running"):
        server.start()


def test_restart_keeps_the_acknowledged_sequence(fake):
    server = make_server(fake)
    try:
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            command(c, Command.START_CAMPAIGN, 1)
        server.stop()
        server.start()
        with ModbusTcpClient("127.0.0.1", port=server.port, timeout=CLIENT_S, retries=0) as c:
            assert c.read_holding_registers(HR.SEQUENCE, count=1, device_id=UNIT).registers == [1]
            assert not send(c, Command.START_CAMPAIGN, 1).isError()  # a cyclic rewrite: not a new command
            regs = command(c, Command.PAUSE, 2)
            assert regs[IR.RESULT] == ResultCode.OK
        assert fake.calls["start_campaign"] == 1 and fake.calls["pause"] == 1
    finally:
        server.stop()


def test_stop_with_a_client_connected_drops_it(fake):
    server = make_server(fake)
    c = ModbusTcpClient("127.0.0.1", port=server.port, timeout=1, retries=0, reconnect_delay=0)
    try:
        assert c.connect()
        assert_still_answers(c)
        server.stop()
        assert not server.running
        try:
            r = c.read_input_registers(0, count=1, device_id=UNIT)
        except ModbusException:
            pass  # the closed connection raised: what a client should see
        else:
            assert r.isError(), r
    finally:
        c.close()
        server.stop()


# -- encoding without a server -----------------------------------------------------------------
def test_counts_saturate_instead_of_wrapping():
    regs = encode_status(example_status(samples_taken=70000, samples_planned=-3, active_number=2**40))
    assert regs[IR.SAMPLES_TAKEN] == 0xFFFF and regs[IR.SAMPLES_PLANNED] == 0
    assert u32(regs, IR.ACTIVE_NUMBER) == 0xFFFFFFFF


def test_a_malformed_status_marks_the_registers_stale(fake, client):
    fake.current = example_status(T_tool_lidar=np.eye(3))
    read_until(lambda: read_ir(client), lambda r: flag(r, Flag.STATUS_STALE), "stale flag")
    fake.current = example_status()
    read_until(lambda: read_ir(client), lambda r: not flag(r, Flag.STATUS_STALE), "stale flag cleared")
