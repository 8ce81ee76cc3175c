"""The Modbus TCP server (pymodbus) of the register map in api/modbus/registers.py: the live
input-register image, holding-register writes turned into submitted commands, and its threads.

Threads: the asyncio loop (Modbus requests; never calls the control), a refresher (status()
every ``refresh_s``) and a command worker (one command at a time, in sequence order, through
api/modbus/commands.py). The control must therefore be thread-safe: status() may run
concurrently with a command.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import queue
import threading
from dataclasses import dataclass, field

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from .commands import CellControl, CommandRunner, Request
from .registers import DI_COUNT, HR, IR, Command, Flag, ResultCode
from .status import U16_MAX, U32_MAX, CellStatus, encode_status, message_regs, status_flags, u16

__all__ = ["ModbusServer", "ModbusServerError"]

log = logging.getLogger(__name__)


class ModbusServerError(RuntimeError):
    """The server cannot start (address in use, bad address) or is misused."""


_OTHER_UNIT_REGISTERS = 1024


async def _refuse_other_unit(*_args) -> ExcCodes:
    return ExcCodes.GATEWAY_NO_RESPONSE


@dataclass(eq=False)
class _Run:
    """One start()..stop() of the server: its threads, loop, listener and command queue."""

    stop: threading.Event = field(default_factory=threading.Event)
    ready: threading.Event = field(default_factory=threading.Event)
    queue: queue.Queue[Request | None] = field(default_factory=queue.Queue)
    failure: Exception | None = None
    loop: asyncio.AbstractEventLoop | None = None
    server: ModbusTcpServer | None = None
    loop_thread: threading.Thread | None = None
    workers: list = field(default_factory=list)


class ModbusServer:
    """Modbus TCP server for ``control`` (see api/modbus/__init__.py and docs/modbus.md).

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
        if activate_key is not None and not 1 <= int(activate_key) <= U32_MAX:
            raise ValueError("activate_key must be in 1..4294967295 (it is written as a uint32 in HR 2-3)")
        if allow_activate and activate_key is None:
            raise ValueError("allow_activate needs an activate_key: Modbus has no other way to tell who asks")
        if not refresh_s > 0:
            raise ValueError(f"refresh_s must be > 0, got {refresh_s}")
        self._control = control
        self._commands = CommandRunner(control, allow_activate, activate_key)
        self.host = host
        self._port = int(port)
        self.unit_id = int(unit_id)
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

    @property
    def allow_activate(self) -> bool:
        """Whether ACTIVATE_LAST may run on this server (flag ACTIVATE_ENABLED)."""
        return self._commands.allow_activate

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
            run.queue.put(Request(new[HR.SEQUENCE], Command(new[HR.COMMAND]), key, registers[HR.SEQUENCE]))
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
            regs[IR.PENDING] = u16(self._pending)
            message = self._message
        regs[IR.FLAGS] = flags
        regs[IR.MESSAGE : IR.COUNT] = message_regs(message)
        return regs

    # -- status refresh and commands (worker threads) -----------------------------------------------
    def _refresh(self) -> None:
        try:
            status = self._control.status()
            regs, flags = encode_status(status), status_flags(status)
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
            self._heartbeat = (self._heartbeat + 1) & U16_MAX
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
            result, message = self._commands.execute(request)
            if run.stop.is_set():
                return  # stopped meanwhile: a restarted server must not see this run's ack
            self._refresh()  # so the status the PLC reads with the ack already shows the command's effect
            with self._lock:
                self._ack_seq, self._ack_command = request.seq, int(request.command)
                self._result, self._message = result, message
                self._pending -= 1
