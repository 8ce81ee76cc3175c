"""SICK LMS4000-family scanners over CoLa-B. ``codec``: the pure byte <-> message layer."""

from drivers.sick.codec import (
    Channel,
    FrameDecoder,
    ScanData,
    Telegram,
    check_reply,
    decode_records,
    decode_scandata,
    decode_stream,
    decode_telegram,
    encode_command,
    encode_frame,
    encode_scandata,
)

__all__ = [
    "Channel",
    "FrameDecoder",
    "ScanData",
    "Telegram",
    "check_reply",
    "decode_records",
    "decode_scandata",
    "decode_stream",
    "decode_telegram",
    "encode_command",
    "encode_frame",
    "encode_scandata",
]
