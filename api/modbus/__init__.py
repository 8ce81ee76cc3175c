"""Modbus TCP server for PLCs with no HTTP stack: the cell's status in input registers, its
calibration commands through a command word and a sequence number in holding registers.

    server = ModbusServer(control, host="127.0.0.1", port=5020, unit_id=1)
    server.start()        # own thread, own asyncio loop; returns once listening
    ...
    server.stop()         # idempotent; frees the port

The register map is in docs/modbus.md (the IR, HR and Flag constants of registers.py are its
source). Modbus has no authentication: anyone who reaches the port can read and command. The
server binds 127.0.0.1 unless told otherwise, and the privileged command (activate) is refused
unless the service enables it and the PLC writes the configured key with the command.

The service side is a ``CellControl`` (a Protocol, implemented by api/plc.py on the campaign
runner). Its commands signal a refusal by raising ``CellCommandError(code, message)``; any other
exception is an internal error: logged, reported as ``ResultCode.INTERNAL_ERROR``, and the server
goes on serving.

    registers.py  the register map: addresses, flag bits, the codes in the registers
    status.py     CellStatus and its encoding into registers
    commands.py   CellControl, CellCommandError, and how a submitted command is run
    server.py     ModbusServer: pymodbus, the live register image, the threads

The names below are the interface's public names (docs/modbus.md), re-imported here from the
modules that define them.
"""

from .commands import CellCommandError, CellControl
from .registers import HR, IR, MAP_VERSION, CampaignCode, Command, Flag, ResultCode, ServiceState
from .server import ModbusServer, ModbusServerError
from .status import CellStatus, encode_status

__all__ = [
    "MAP_VERSION",
    "ServiceState",
    "CampaignCode",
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
