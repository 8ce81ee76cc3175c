"""Modbus TCP server for PLCs with no HTTP stack: the cell's status in input registers, its
calibration commands through a command word and a sequence number in holding registers.

    server = ModbusServer(control, host="127.0.0.1", port=5020, unit_id=1)
    server.start()        # own thread, own asyncio loop; returns once listening
    ...
    server.stop()         # idempotent; frees the port

The register map is in docs/modbus.md (this module's IR, HR and Flag constants are its source).
Modbus has no authentication: anyone who reaches the port can read and command. The server
binds 127.0.0.1 unless told otherwise, and the privileged command (activate) is refused unless
the service enables it and the PLC writes the configured key with the command.

The service side is a ``CellControl`` (a Protocol, implemented by the lead on the campaign
runner). Its commands signal a refusal by raising ``CellCommandError(code, message)``; any other
exception is an internal error: logged, reported as ``ResultCode.INTERNAL_ERROR``, and the server
goes on serving.

Threads: the asyncio loop (Modbus requests; never calls the control), a refresher (status()
every ``refresh_s``) and a command worker (one command at a time, in sequence order). The
control must therefore be thread-safe: status() may run concurrently with a command.
"""

from __future__ import annotations

import asyncio
import functools
import hmac
import logging
import math
import queue
import struct
import threading
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol, runtime_checkable

import numpy as np
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice
from scipy.spatial.transform import Rotation

from cellcal.geometry import T_to_xyz_quat

__all__ = [
    "MAP_VERSION",
    "ServiceState",
    "CampaignState",
    "Command",
    "ResultCode",
    "Flag",
    "IR",
    "HR",
    "CellStatus",
    "CellControl",
    "CellCommandError",
    "ModbusServerError",
    "encode_status",
    "ModbusServer",
]

log = logging.getLogger(__name__)

MAP_VERSION = 1
MESSAGE_CHARS = 64


class ServiceState(IntEnum):
    """IR 2: the cell's devices, as the service sees them."""

    UNKNOWN = 0
    NOT_CONFIGURED = 1  # no robot / scanner in the config: stored data only
    DISCONNECTED = 2
    CONNECTED = 3  # read-only: poses and scans, no motion
    ARMED = 4  # motion allowed
    FAULT = 5


class CampaignState(IntEnum):
    """IR 3: the current (or last) campaign."""

    IDLE = 0
    RUNNING = 1
    PAUSED = 2
    DONE = 3
    FAILED = 4
    ABORTED = 5


class Command(IntEnum):
    """HR 0: the command word. Any other value is refused with Modbus exception 03."""

    NONE = 0  # acknowledged, does nothing (lets a PLC resynchronise its sequence)
    START_CAMPAIGN = 1
    PAUSE = 2
    RESUME = 3
    ABORT = 4
    CALIBRATE_LAST = 5
    ACTIVATE_LAST = 6  # privileged: needs allow_activate and the key in HR 2-3


class ResultCode(IntEnum):
    """IR 11 (result of the acknowledged command) and IR 8 (the service's last error)."""

    OK = 0
    NOT_ARMED = 1
    CAMPAIGN_RUNNING = 2
    NO_CAMPAIGN = 3
    WRONG_STATE = 4
    NO_PLAN = 5
    NO_RESULT = 6
    NOT_PERMITTED = 7
    BAD_KEY = 8
    UNTRUSTED_RESULT = 9
    DEVICE_ERROR = 10
    CALIBRATION_FAILED = 11
    SEQUENCE_ERROR = 12  # the sequence did not step by exactly 1: the command was not run
    INTERNAL_ERROR = 255


class Flag(IntEnum):
    """Bit numbers of the flags word (IR 9), identical to discrete inputs 0..15."""

    RUNNING = 0
    PAUSED = 1
    DONE = 2
    FAILED = 3
    ABORTED = 4
    COMMAND_BUSY = 5
    ACTIVE_CALIBRATION = 6
    LAST_RESULT = 7
    STATUS_STALE = 8
    ACTIVATE_ENABLED = 9
    ARMED = 10


_CAMPAIGN_FLAG = {
    CampaignState.RUNNING: Flag.RUNNING,
    CampaignState.PAUSED: Flag.PAUSED,
    CampaignState.DONE: Flag.DONE,
    CampaignState.FAILED: Flag.FAILED,
    CampaignState.ABORTED: Flag.ABORTED,
}


class IR:
    """Input register addresses (0-based protocol addresses; 30001 + address in 3xxxx notation).
    F32 values take two registers, high word first (big-endian word and byte order)."""

    MAP_VERSION = 0
    HEARTBEAT = 1
    SERVICE_STATE = 2
    CAMPAIGN_STATE = 3
    SAMPLES_TAKEN = 4
    SAMPLES_PLANNED = 5
    PROGRESS_PCT = 6  # f32
    LAST_ERROR = 8
    FLAGS = 9
    ACK_SEQ = 10
    RESULT = 11
    ACK_COMMAND = 12
    PENDING = 13
    ACTIVE_NUMBER = 14  # u32
    XYZ_MM = 16  # 3 x f32
    QUAT_WXYZ = 22  # 4 x f32
    RPY_DEG = 30  # 3 x f32
    SD_ROT_DEG = 36  # f32
    SD_TRANS_MM = 38  # f32
    DRIFT_ROT_DEG = 40  # f32
    DRIFT_TRANS_MM = 42  # f32
    LAST_RESULT_NUMBER = 44  # u32
    MESSAGE = 46  # 32 registers, 64 ASCII chars
    COUNT = 46 + MESSAGE_CHARS // 2


class HR:
    """Holding register addresses (0-based; 40001 + address in 4xxxx notation)."""

    COMMAND = 0
    SEQUENCE = 1
    KEY = 2  # u32, high word first; write-only (reads 0)
    COUNT = 4


DI_COUNT = 16


@dataclass(frozen=True, eq=False)
class CellStatus:
    """What the service reports to the PLC.

    T_tool_lidar: (4, 4) the active calibration, flange to lidar, mm; None when none is active.
    active_number / last_result_number: numbers (1 .. 2**32-1) identifying the active calibration
    and the last computed result (e.g. activation / row sequence numbers); 0 = none.
    sd_*: the active calibration's standard deviations (rotation deg, translation mm).
    drift_*: the last result against the active calibration (deg, mm). NaN: not available.
    last_error: the service's last error (e.g. why the campaign failed); OK when none.
    """

    service_state: ServiceState = ServiceState.UNKNOWN
    campaign_state: CampaignState = CampaignState.IDLE
    samples_taken: int = 0
    samples_planned: int = 0
    progress_pct: float = 0.0
    last_error: ResultCode = ResultCode.OK
    active_number: int = 0
    T_tool_lidar: np.ndarray | None = None
    sd_rot_deg: float = math.nan
    sd_trans_mm: float = math.nan
    drift_rot_deg: float = math.nan
    drift_trans_mm: float = math.nan
    last_result_number: int = 0


@runtime_checkable
class CellControl(Protocol):
    """The service as the Modbus server sees it. Thread-safe; commands return once accepted
    (start_campaign does not wait for the campaign to finish) and raise CellCommandError to refuse."""

    def status(self) -> CellStatus: ...

    def start_campaign(self) -> None:
        """Start a campaign with the default (or last previewed) plan."""

    def pause(self) -> None: ...

    def resume(self) -> None: ...

    def abort(self) -> None: ...

    def calibrate_last(self) -> None:
        """Solve the last campaign and store the result (not activated)."""

    def activate_last(self) -> None:
        """Activate the last result (privileged: the server checks the key before calling)."""


class CellCommandError(Exception):
    """A command the control refuses: its code goes to IR 11, its message to IR 46-77."""

    def __init__(self, code: ResultCode, message: str):
        super().__init__(message)
        self.code = ResultCode(code)


class ModbusServerError(RuntimeError):
    """The server cannot start (address in use, bad address) or is misused."""


# -- encoding ---------------------------------------------------------------------------------
_COMMAND_METHOD = {
    Command.START_CAMPAIGN: "start_campaign",
    Command.PAUSE: "pause",
    Command.RESUME: "resume",
    Command.ABORT: "abort",
    Command.CALIBRATE_LAST: "calibrate_last",
    Command.ACTIVATE_LAST: "activate_last",
}
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF


def _u16(value: int) -> int:
    # Saturate rather than wrap: a count that wrapped would look plausible and be wrong.
    return min(max(int(value), 0), _U16_MAX)


def _u32_regs(value: int) -> list[int]:
    v = min(max(int(value), 0), _U32_MAX)
    return [v >> 16, v & _U16_MAX]


def _f32_regs(values) -> list[int]:
    values = np.atleast_1d(np.asarray(values, dtype=np.float64))
    raw = struct.pack(f">{values.size}f", *values)
    return list(struct.unpack(f">{2 * values.size}H", raw))


def _message_regs(message: str) -> list[int]:
    raw = message.encode("ascii", "replace")[:MESSAGE_CHARS].ljust(MESSAGE_CHARS, b"\0")
    return list(struct.unpack(f">{MESSAGE_CHARS // 2}H", raw))


def _pose_regs(T_tool_lidar: np.ndarray | None) -> list[int]:
    """xyz mm, quat wxyz, rpy deg (R = Rz(yaw) Ry(pitch) Rx(roll)) as f32 registers; NaN if None."""
    if T_tool_lidar is None:
        return _f32_regs(np.full(10, np.nan))
    T = np.asarray(T_tool_lidar, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"status: T_tool_lidar must be a finite (4, 4) transform, got shape {T.shape}")
    xyz_mm, quat_wxyz = T_to_xyz_quat(T)
    rpy_deg = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return _f32_regs(np.concatenate([xyz_mm, quat_wxyz, rpy_deg]))


def encode_status(status: CellStatus) -> list[int]:
    """The status part of the input registers: IR 2..8 and IR 14..45 (see IR), as a full-length
    image (IR.COUNT registers) whose server-owned registers (heartbeat, flags, ack, message) are 0."""
    regs = [0] * IR.COUNT
    regs[IR.MAP_VERSION] = MAP_VERSION
    regs[IR.SERVICE_STATE] = int(ServiceState(status.service_state))
    regs[IR.CAMPAIGN_STATE] = int(CampaignState(status.campaign_state))
    regs[IR.SAMPLES_TAKEN] = _u16(status.samples_taken)
    regs[IR.SAMPLES_PLANNED] = _u16(status.samples_planned)
    regs[IR.PROGRESS_PCT : IR.PROGRESS_PCT + 2] = _f32_regs(status.progress_pct)
    regs[IR.LAST_ERROR] = int(ResultCode(status.last_error))
    regs[IR.ACTIVE_NUMBER : IR.ACTIVE_NUMBER + 2] = _u32_regs(status.active_number)
    regs[IR.XYZ_MM : IR.SD_ROT_DEG] = _pose_regs(status.T_tool_lidar)
    regs[IR.SD_ROT_DEG : IR.LAST_RESULT_NUMBER] = _f32_regs(
        [status.sd_rot_deg, status.sd_trans_mm, status.drift_rot_deg, status.drift_trans_mm]
    )
    regs[IR.LAST_RESULT_NUMBER : IR.LAST_RESULT_NUMBER + 2] = _u32_regs(status.last_result_number)
    return regs


def _status_flags(status: CellStatus) -> int:
    flags = 0
    bit = _CAMPAIGN_FLAG.get(CampaignState(status.campaign_state))
    if bit is not None:
        flags |= 1 << bit
    if status.T_tool_lidar is not None and status.active_number:
        flags |= 1 << Flag.ACTIVE_CALIBRATION
    if status.last_result_number:
        flags |= 1 << Flag.LAST_RESULT
    if status.service_state == ServiceState.ARMED:
        flags |= 1 << Flag.ARMED
    return flags


_OTHER_UNIT_REGISTERS = 1024


async def _refuse_other_unit(*_args) -> ExcCodes:
    return ExcCodes.GATEWAY_NO_RESPONSE


@dataclass(frozen=True)
class _Request:
    seq: int
    command: Command
    key: int
    previous_seq: int

    @property
    def in_sequence(self) -> bool:
        return self.seq == (self.previous_seq + 1) & _U16_MAX


@dataclass(eq=False)
class _Run:
    """One start()..stop() of the server: its threads, loop, listener and command queue."""

    stop: threading.Event = field(default_factory=threading.Event)
    ready: threading.Event = field(default_factory=threading.Event)
    queue: queue.Queue[_Request | None] = field(default_factory=queue.Queue)
    failure: Exception | None = None
    loop: asyncio.AbstractEventLoop | None = None
    server: ModbusTcpServer | None = None
    loop_thread: threading.Thread | None = None
    workers: list = field(default_factory=list)


# -- the server ---------------------------------------------------------------------------------
class ModbusServer:
    """Modbus TCP server for ``control`` (see module docstring and docs/modbus.md).

    host, port: where to listen (port 0: any free port, see ``port`` after start()).
    unit_id: the Modbus unit (device) id answered, 1..255; 0 answers every unit id.
    allow_activate: whether ACTIVATE_LAST may run at all; it then needs activate_key
    (1 .. 2**32-1), which the PLC writes into HR 2-3 with (or before) the command.
    refresh_s: period of the status refresh (s).
    """

    def __init__(self, control: CellControl, host: str = "127.0.0.1", port: int = 5020, unit_id: int = 1,
                 allow_activate: bool = False, activate_key: int | None = None, refresh_s: float = 0.1):
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port {port} is not in 0..65535")
        if not 0 <= int(unit_id) <= 255:
            raise ValueError(f"unit_id {unit_id} is not in 0..255 (0: answer every unit id)")
        if activate_key is not None and not 1 <= int(activate_key) <= _U32_MAX:
            raise ValueError("activate_key must be in 1..4294967295 (it is written as a uint32 in HR 2-3)")
        if allow_activate and activate_key is None:
            raise ValueError("allow_activate needs an activate_key: Modbus has no other way to tell who asks")
        if not refresh_s > 0:
            raise ValueError(f"refresh_s must be > 0, got {refresh_s}")
        self._control = control
        self.host = host
        self._port = int(port)
        self.unit_id = int(unit_id)
        self.allow_activate = bool(allow_activate)
        self._activate_key = None if activate_key is None else int(activate_key)
        self._refresh_s = float(refresh_s)

        self._lock = threading.Lock()
        self._status_regs = encode_status(CellStatus())
        self._status_flags = 0
        self._stale = True
        self._heartbeat = 0
        self._ack_seq = 0
        self._ack_command = 0
        self._result = ResultCode.OK
        self._message = ""
        self._pending = 0
        self._last_status_error: str | None = None
        # Touched only on the loop thread (the Modbus action).
        self._key_regs = [0, 0]

        self._run: _Run | None = None
        self._state_lock = threading.Lock()  # start/stop

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The listening port (the actual one when constructed with port 0 and started)."""
        return self._port

    @property
    def running(self) -> bool:
        return self._run is not None

    def start(self, timeout: float = 5.0) -> None:
        """Refresh the status once, listen, and serve in background threads.

        Raises ModbusServerError if already running or if it cannot listen within ``timeout`` s."""
        with self._state_lock:
            if self._run is not None:
                raise ModbusServerError("the Modbus server is already running")
            run = _Run()
            with self._lock:
                self._pending = 0  # commands queued by a previous run were dropped with it
            self._refresh()
            run.loop_thread = threading.Thread(target=self._serve, args=(run,), name="modbus-loop", daemon=True)
            run.loop_thread.start()
            if not run.ready.wait(timeout):
                run.stop.set()  # _serve closes the listener if it ever gets there
                raise ModbusServerError(f"Modbus server on {self.host}:{self._port} did not start within {timeout} s")
            if run.failure is not None or run.server is None:
                run.loop_thread.join(timeout)
                raise ModbusServerError(
                    f"cannot serve Modbus TCP on {self.host}:{self._port}: {run.failure}"
                ) from run.failure
            run.workers = [
                threading.Thread(target=self._refresh_forever, args=(run,), name="modbus-refresh", daemon=True),
                threading.Thread(target=self._work_forever, args=(run,), name="modbus-commands", daemon=True),
            ]
            for w in run.workers:
                w.start()
            self._run = run
            log.info("Modbus TCP server listening on %s:%d, unit %d", self.host, self._port, self.unit_id)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving and close the port. Idempotent. Queued commands are dropped; one still
        running in the control finishes in the background (daemon thread), unreported."""
        with self._state_lock:
            run, self._run = self._run, None
            if run is None:
                return
            run.stop.set()
            run.queue.put(None)
            loop = run.loop
            if loop is not None and loop.is_running():
                try:
                    asyncio.run_coroutine_threadsafe(self._close_server(run), loop).result(timeout)
                except Exception:  # the loop is going away anyway; closing it below frees the port
                    log.exception("Modbus server: error while closing the listener")
                loop.call_soon_threadsafe(loop.stop)
            for t in [run.loop_thread, *run.workers]:
                if t is not None:
                    t.join(timeout)
            log.info("Modbus TCP server on %s:%d stopped", self.host, self._port)

    def __enter__(self) -> ModbusServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _serve(self, run: _Run) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        run.loop = loop
        try:
            try:
                loop.run_until_complete(self._open_server(run))
            except Exception as e:  # noqa: BLE001 -- reported to start(), which raises it in the caller
                run.failure = e
                return
            finally:
                run.ready.set()
            if not run.stop.is_set():
                loop.run_forever()
            loop.run_until_complete(self._close_server(run))
        finally:
            for task in asyncio.all_tasks(loop):
                task.cancel()
            loop.run_until_complete(asyncio.sleep(0))
            loop.close()

    async def _open_server(self, run: _Run) -> None:
        device = SimDevice(
            id=self.unit_id,
            simdata=(
                [SimData(0, count=1, values=[False] * 16, datatype=DataType.BITS)],  # coils: none, refused
                [SimData(0, count=1, values=[False] * DI_COUNT, datatype=DataType.BITS)],
                # The sequence register starts at the last acknowledged one, so a restarted server
                # accepts the PLC's ACK_SEQ + 1 and nothing else.
                [SimData(0, values=[0, self._ack_seq, 0, 0], datatype=DataType.REGISTERS)],
                [SimData(0, count=IR.COUNT, values=0, datatype=DataType.REGISTERS)],
            ),
            action=functools.partial(self._on_access, run),
        )
        devices = [device]
        if self.unit_id != 0:  # pymodbus routes unknown unit ids to device 0
            # A catch-all, so a PLC configured with the wrong unit id gets a clear "gateway
            # target failed to respond" (0x0B) instead of a server-side KeyError.
            devices.append(SimDevice(
                id=0,
                simdata=[SimData(0, count=_OTHER_UNIT_REGISTERS, values=0, datatype=DataType.REGISTERS)],
                action=_refuse_other_unit,
            ))
        server = ModbusTcpServer(devices, address=(self.host, self._port))
        await server.serve_forever(background=True)
        run.server = server
        sockets = getattr(server.transport, "sockets", None)
        if sockets:
            self._port = sockets[0].getsockname()[1]

    @staticmethod
    async def _close_server(run: _Run) -> None:
        server, run.server = run.server, None
        if server is not None:
            await server.shutdown()

    # -- register access (loop thread) ---------------------------------------------------------
    async def _on_access(self, run: _Run, func_code: int, start: int, address: int, count: int,
                         registers: list, values: list | None) -> ExcCodes | None:
        """pymodbus' hook for every access: serve the live image on reads, run commands on writes."""
        if func_code in (1, 5, 15):
            return ExcCodes.ILLEGAL_FUNCTION  # this device has no coils
        if func_code == 4:
            registers[0 : IR.COUNT] = self._input_image()
        elif func_code == 2:
            registers[0] = self._flags_word()
        elif values is not None:
            return self._on_holding_write(run, address - start, registers, values)
        return None

    def _on_holding_write(self, run: _Run, offset: int, registers: list[int], values: list[int]) -> ExcCodes | None:
        written = range(offset, offset + len(values))
        new = list(registers[0 : HR.COUNT])
        new[offset : offset + len(values)] = values
        if HR.COMMAND in written and new[HR.COMMAND] not in Command._value2member_map_:
            log.warning("Modbus: refused command code %d (unknown)", new[HR.COMMAND])
            return ExcCodes.ILLEGAL_VALUE
        for i in (HR.KEY, HR.KEY + 1):
            if i in written:
                # Latched here and blanked in the register, so the key cannot be read back.
                self._key_regs[i - HR.KEY] = values[i - offset]
                values[i - offset] = 0
        if HR.SEQUENCE in written and new[HR.SEQUENCE] != registers[HR.SEQUENCE]:
            key = (self._key_regs[0] << 16) | self._key_regs[1]
            self._key_regs = [0, 0]
            with self._lock:
                self._pending += 1
            run.queue.put(_Request(new[HR.SEQUENCE], Command(new[HR.COMMAND]), key, registers[HR.SEQUENCE]))
        return None

    def _flags_word(self) -> int:
        with self._lock:
            flags = self._status_flags
            if self._pending:
                flags |= 1 << Flag.COMMAND_BUSY
            if self._stale:
                flags |= 1 << Flag.STATUS_STALE
        if self.allow_activate:
            flags |= 1 << Flag.ACTIVATE_ENABLED
        return flags

    def _input_image(self) -> list[int]:
        flags = self._flags_word()
        with self._lock:
            regs = list(self._status_regs)
            regs[IR.HEARTBEAT] = self._heartbeat
            regs[IR.ACK_SEQ] = self._ack_seq
            regs[IR.RESULT] = int(self._result)
            regs[IR.ACK_COMMAND] = self._ack_command
            regs[IR.PENDING] = _u16(self._pending)
            message = self._message
        regs[IR.FLAGS] = flags
        regs[IR.MESSAGE : IR.COUNT] = _message_regs(message)
        return regs

    # -- status refresh and commands (worker threads) -----------------------------------------------
    def _refresh(self) -> None:
        try:
            status = self._control.status()
            regs, flags = encode_status(status), _status_flags(status)
        except Exception as e:
            text = f"{type(e).__name__}: {e}"
            with self._lock:
                self._stale = True
                repeated, self._last_status_error = self._last_status_error == text, text
            if not repeated:  # once per distinct failure, not ten times a second
                log.exception("Modbus: control.status() failed; input registers are stale")
            return
        with self._lock:
            self._status_regs, self._status_flags, self._stale = regs, flags, False
            self._heartbeat = (self._heartbeat + 1) & _U16_MAX
            recovered, self._last_status_error = self._last_status_error is not None, None
        if recovered:
            log.info("Modbus: control.status() answers again")

    def _refresh_forever(self, run: _Run) -> None:
        while not run.stop.wait(self._refresh_s):
            self._refresh()

    def _work_forever(self, run: _Run) -> None:
        while True:
            request = run.queue.get()
            if request is None or run.stop.is_set():
                return
            result, message = self._execute(request)
            if run.stop.is_set():
                return  # stopped meanwhile: a restarted server must not see this run's ack
            self._refresh()  # so the status the PLC reads with the ack already shows the command's effect
            with self._lock:
                self._ack_seq, self._ack_command = request.seq, int(request.command)
                self._result, self._message = result, message
                self._pending -= 1

    def _execute(self, request: _Request) -> tuple[ResultCode, str]:
        command = request.command
        if not request.in_sequence:
            # A PLC that rewrites its outputs cyclically would otherwise replay its last command
            # after a service restart (the register starts at the last acknowledged sequence).
            log.warning("Modbus: sequence jumped from %d to %d; %s not run", request.previous_seq, request.seq, command.name)
            return (ResultCode.SEQUENCE_ERROR,
                    f"sequence jumped {request.previous_seq} -> {request.seq}: not run; write ACK_SEQ + 1")
        if command == Command.NONE:
            return ResultCode.OK, "no-op"
        if command == Command.ACTIVATE_LAST:
            refusal = self._check_key(request.key)
            if refusal is not None:
                log.warning("Modbus: ACTIVATE_LAST (seq %d) refused: %s", request.seq, refusal[1])
                return refusal
        name = _COMMAND_METHOD[command]
        try:
            getattr(self._control, name)()
        except CellCommandError as e:
            log.info("Modbus: %s (seq %d) refused: %s", command.name, request.seq, e)
            return e.code, str(e)
        except Exception as e:
            log.exception("Modbus: %s (seq %d) failed with an internal error", command.name, request.seq)
            return ResultCode.INTERNAL_ERROR, f"internal error in {name}: {type(e).__name__}: {e}"
        log.info("Modbus: %s (seq %d) done", command.name, request.seq)
        return ResultCode.OK, f"{name} ok"

    def _check_key(self, key: int) -> tuple[ResultCode, str] | None:
        if not self.allow_activate:
            return ResultCode.NOT_PERMITTED, "activate over Modbus is disabled (settings: modbus.allow_activate)"
        # compare_digest: the comparison's timing says nothing about how much of the key matched.
        if not hmac.compare_digest(key.to_bytes(4, "big"), self._activate_key.to_bytes(4, "big")):
            return ResultCode.BAD_KEY, "wrong or missing key in HR 2-3 for ACTIVATE_LAST"
        return None
