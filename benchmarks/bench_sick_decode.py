"""Decoding speed of binary LMDscandata telegrams as the LMS4121R sends them.

841 points from 55 deg in steps of 833/10000 deg, DIST1 (scale 0.1) and RSSI1 as 16-bit
channels, time block on: 3485-byte payloads, 600 per second from the device. Target: >= 20,000
telegrams/s on one core (30 times the device's rate). Run: python benchmarks/bench_sick_decode.py
"""

from __future__ import annotations

import time

import numpy as np

from drivers.sick.codec import (
    Channel,
    DeviceTime,
    FrameDecoder,
    ScanData,
    decode_scandata,
    decode_telegram,
    encode_frame,
    encode_scandata,
)

N_TELEGRAMS = 256
TARGET_PER_S = 20_000


def lms4000_telegrams(n: int, rng: np.random.Generator) -> list[bytes]:
    """``n`` LMDscandata argument blocks with counters stepping by one and random returns."""
    out = []
    for k in range(n):
        ranges_raw = rng.integers(6500, 31500, 841).astype(np.uint16)  # 0.65..3.15 m in 1/10 mm
        rssi_raw = rng.integers(0, 1000, 841).astype(np.uint16)
        sd = ScanData(
            serial_number=21_230_017, telegram_counter=k & 0xFFFF, scan_counter=k & 0xFFFF,
            time_since_startup_us=1_000_000 + 1667 * k, time_of_transmission_us=1_001_500 + 1667 * k,
            channels16=(Channel("DIST1", 0.1, 0.0, 550000, 833, ranges_raw), Channel("RSSI1", 1.0, 0.0, 550000, 833, rssi_raw)),
            time=DeviceTime(1970, 1, 1, 0, 0, 1, 0),
        )
        out.append(encode_scandata(sd))
    return out


def rate(fn, items, min_seconds: float = 1.0) -> float:
    """Calls per second of ``fn`` over ``items``, repeated for at least ``min_seconds``."""
    n = 0
    t0 = time.perf_counter()
    while True:
        for x in items:
            fn(x)
        n += len(items)
        dt = time.perf_counter() - t0
        if dt >= min_seconds:
            return n / dt


def main() -> None:
    rng = np.random.default_rng(4)
    args = lms4000_telegrams(N_TELEGRAMS, rng)
    assert len(args[0]) + len(b"sSN LMDscandata ") == 3485
    frames = [encode_frame(b"sSN LMDscandata " + a) for a in args]
    stream = b"".join(frames)

    r_scan = rate(decode_scandata, args)
    r_ranges = rate(lambda a: decode_scandata(a).ranges_mm(), args)

    def full(_):
        dec = FrameDecoder()
        for p in dec.feed(stream):
            decode_scandata(decode_telegram(p).args).ranges_mm()

    r_full = rate(full, [None]) * len(frames)
    print(f"decode_scandata                       {r_scan:10,.0f} telegrams/s")
    print(f"decode_scandata + ranges_mm           {r_ranges:10,.0f} telegrams/s")
    print(f"deframe + telegram + scandata + mm    {r_full:10,.0f} telegrams/s  (stream of {len(stream):,} bytes)")
    print(f"target                                {TARGET_PER_S:10,d} telegrams/s: {'met' if min(r_scan, r_full) >= TARGET_PER_S else 'NOT met'}")


if __name__ == "__main__":
    main()
