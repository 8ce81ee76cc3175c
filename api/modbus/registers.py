"""The Modbus register map, version 1 (docs/modbus.md is the contract; these constants are its
source): register addresses, flag bits and the codes written into the registers."""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "DI_COUNT",
    "HR",
    "IR",
    "MAP_VERSION",
    "MESSAGE_CHARS",
    "CampaignCode",
    "Command",
    "Flag",
    "ResultCode",
    "ServiceState",
]

MAP_VERSION = 1
MESSAGE_CHARS = 64
DI_COUNT = 16


class ServiceState(IntEnum):
    """IR 2: the cell's devices, as the service sees them."""

    UNKNOWN = 0
    NOT_CONFIGURED = 1  # no robot / scanner in the config: stored data only
    DISCONNECTED = 2
    CONNECTED = 3  # read-only: poses and scans, no motion
    ARMED = 4  # motion allowed
    FAULT = 5


class CampaignCode(IntEnum):
    """IR 3: the current (or last) campaign's state as a PLC reads it (the runner's
    api.runner.CampaignState, folded into these six codes by api/plc.py)."""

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
