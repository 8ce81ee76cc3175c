"""The command protocol of the Modbus interface: the service side a command runs on
(CellControl), how it refuses (CellCommandError), and what the server does with a submitted
command (CommandRunner): the sequence check, the key check of the privileged ACTIVATE_LAST, the
call into the control, and the result code and message the PLC reads (docs/modbus.md, "Command
handshake")."""

from __future__ import annotations

import hmac
import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from .registers import Command, ResultCode
from .status import U16_MAX, CellStatus

__all__ = ["CellCommandError", "CellControl", "CommandRunner", "Request"]

log = logging.getLogger(__name__)

_COMMAND_METHOD = {
    Command.START_CAMPAIGN: "start_campaign",
    Command.PAUSE: "pause",
    Command.RESUME: "resume",
    Command.ABORT: "abort",
    Command.CALIBRATE_LAST: "calibrate_last",
    Command.ACTIVATE_LAST: "activate_last",
}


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


@dataclass(frozen=True)
class Request:
    """A command the PLC submitted: the new sequence (HR 1), the command word (HR 0), the key
    latched from HR 2-3 (0: none) and the sequence it replaced."""

    seq: int
    command: Command
    key: int
    previous_seq: int

    @property
    def in_sequence(self) -> bool:
        return self.seq == (self.previous_seq + 1) & U16_MAX


class CommandRunner:
    """Runs submitted commands on ``control``, one at a time (the caller serialises them).

    allow_activate: whether ACTIVATE_LAST may run at all; activate_key (1 .. 2**32-1) the key it
    then needs. The caller (ModbusServer) checks that the two agree.
    """

    def __init__(self, control: CellControl, allow_activate: bool, activate_key: int | None):
        self._control = control
        self.allow_activate = bool(allow_activate)
        self._activate_key = None if activate_key is None else int(activate_key)

    def execute(self, request: Request) -> tuple[ResultCode, str]:
        """(result code, message) of one submitted command; a control's exception other than
        CellCommandError is an INTERNAL_ERROR (logged), never raised."""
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
