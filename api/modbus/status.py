"""What the service reports to the PLC (CellStatus) and its encoding into 16-bit registers:
saturating u16 / u32 counts, big-endian f32 pairs, the pose, the flags word and the ASCII
message, as docs/modbus.md lays them out."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.geometry import T_to_xyz_quat

from .registers import IR, MAP_VERSION, MESSAGE_CHARS, CampaignCode, Flag, ResultCode, ServiceState

__all__ = ["U16_MAX", "U32_MAX", "CellStatus", "encode_status", "message_regs", "status_flags", "u16"]

U16_MAX = 0xFFFF
U32_MAX = 0xFFFFFFFF

_CAMPAIGN_FLAG = {
    CampaignCode.RUNNING: Flag.RUNNING,
    CampaignCode.PAUSED: Flag.PAUSED,
    CampaignCode.DONE: Flag.DONE,
    CampaignCode.FAILED: Flag.FAILED,
    CampaignCode.ABORTED: Flag.ABORTED,
}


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
    campaign_state: CampaignCode = CampaignCode.IDLE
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


def u16(value: int) -> int:
    """A count as one register, 0..65535."""
    # Saturate rather than wrap: a count that wrapped would look plausible and be wrong.
    return min(max(int(value), 0), U16_MAX)


def _u32_regs(value: int) -> list[int]:
    v = min(max(int(value), 0), U32_MAX)
    return [v >> 16, v & U16_MAX]


def _f32_regs(values) -> list[int]:
    values = np.atleast_1d(np.asarray(values, dtype=np.float64))
    raw = struct.pack(f">{values.size}f", *values)
    return list(struct.unpack(f">{2 * values.size}H", raw))


def message_regs(message: str) -> list[int]:
    """IR 46-77: the message as MESSAGE_CHARS ASCII characters, two per register, NUL-padded
    (longer ones cut, non-ASCII characters as '?')."""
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
    regs[IR.CAMPAIGN_STATE] = int(CampaignCode(status.campaign_state))
    regs[IR.SAMPLES_TAKEN] = u16(status.samples_taken)
    regs[IR.SAMPLES_PLANNED] = u16(status.samples_planned)
    regs[IR.PROGRESS_PCT : IR.PROGRESS_PCT + 2] = _f32_regs(status.progress_pct)
    regs[IR.LAST_ERROR] = int(ResultCode(status.last_error))
    regs[IR.ACTIVE_NUMBER : IR.ACTIVE_NUMBER + 2] = _u32_regs(status.active_number)
    regs[IR.XYZ_MM : IR.SD_ROT_DEG] = _pose_regs(status.T_tool_lidar)
    regs[IR.SD_ROT_DEG : IR.LAST_RESULT_NUMBER] = _f32_regs(
        [status.sd_rot_deg, status.sd_trans_mm, status.drift_rot_deg, status.drift_trans_mm]
    )
    regs[IR.LAST_RESULT_NUMBER : IR.LAST_RESULT_NUMBER + 2] = _u32_regs(status.last_result_number)
    return regs


def status_flags(status: CellStatus) -> int:
    """The flags word's bits that follow from the status (campaign state, active calibration,
    last result, armed); the server adds COMMAND_BUSY, STATUS_STALE and ACTIVATE_ENABLED."""
    flags = 0
    bit = _CAMPAIGN_FLAG.get(CampaignCode(status.campaign_state))
    if bit is not None:
        flags |= 1 << bit
    if status.T_tool_lidar is not None and status.active_number:
        flags |= 1 << Flag.ACTIVE_CALIBRATION
    if status.last_result_number:
        flags |= 1 << Flag.LAST_RESULT
    if status.service_state == ServiceState.ARMED:
        flags |= 1 << Flag.ARMED
    return flags
