"""A fake SICK LMS4121R on loopback: a TCP server that speaks the device's CoLa-B dialogue.

It answers everything sick_scan_xd's LMS4xxx startup sequence sends (docs/protocols/sick.md
5.1), login (``sMN SetAccessMode`` with the level's password hash; a write or method at the
wrong access level gets ``sFA 1``), identity (``DeviceIdent``), ``FirmwareVersion``,
``SerialNumber``, the scan output configuration (``LMPoutputRange``, ``LMDscandatacfg``),
``LMCstartmeas`` / ``LMCstopmeas`` / ``LMCstandby``, ``Run``, the subscription (``sEN
LMDscandata 1`` -> ``sEA``, then ``sSN LMDscandata`` telegrams at ``rate_hz``, 600 Hz native),
polling (``sRN LMDscandata`` -> ``sRA``), and ``sFA`` for unknown commands (2 unknown method,
3 unknown variable, 12 unknown CoLa command, 15 unknown event). It also understands the few
CoLa-A (ASCII) commands a client needs to switch a factory-set device to CoLa-B
(``dialect="A"``: binary frames are ignored until ``sWN EIHstCola 1``).

Scans are ray-cast in the simulated cell (cellcal.sim) from the flange pose at each scan's own
measuring time: a robot fake tells the scanner the arm's trajectory over the control port
(drivers/sim/motion.py: ``segment`` / ``until`` / ``trajectory`` commands, the one time law both
evaluate), or, until one does, from a fixed pose (settable, :meth:`FakeLMS4121R.set_pose` /
``{"cmd": "pose"}``, which returns to this fixed mode; default: one pose from sample_tool_poses
with seed 7). A scan measured past the horizon the robot promised is held until the horizon
passes it; a view that cannot be made in time (held longer than ``hold_limit_s``, a moving view
still unmade ``view_budget_s`` after its measuring time, or a time the trajectory is not known
for) is not sent but counted (status ``views_refused``, by reason): never sent stale. DIST1 in
tenths of a millimetre (scale 0.1), 841 beams from 55 deg (550000) in steps of 833
(cellcal.scanner_model.LMS4121R_FAN), RSSI1 and the time block. The device clock and counters
run from the server's start: scan k is taken at ``t0 + k / rate_hz``; its scan and telegram
counters are u16 and its microsecond stamps u32, starting close to their wrap so that tests
see them wrap. Telegrams at rest are cast once per pose and configuration without noise; each
scan patches in its own range noise, counters, stamps and checksum. While the arm moves every scan
is ray-cast on its own, each beam at its own time (FakeLMS4121R._moving_readings; about 1.5 ms).

The scene is the cell's corner fixture and, when given one (``nozzle``, a
cellcal.simsweep.NozzleScene; ``--nozzle X Y Z``), the ladle nozzle of the paper's moving-scan
application hanging from its plate: each beam reads the nearer of the two (docs/protocols/moving-scans.md).
A hidden clock offset (``clock_offset_s``, ``--clock-offset-ms``): the device stamps each scan's
first shot (``time_since_startup_us``) that long before it truly measured it, plus a per-scan
normal jitter of sd ``clock_jitter_s`` (``--clock-jitter-us``), while its transmission stamp stays
true, so a host that maps the device clock by the transmissions (cellcal/timesync.py) gets scan
stamps that lag the pose clock by the offset, as cellcal/simsweep.py's sweeps do
(docs/protocols/moving-scans.md, "Time"). Standing still it changes no view; a stop-and-scan
check of "measured after the settle" only gets stricter by it.

Faults, by method or over the control channel (a TCP port speaking one JSON object per line,
each answered with one JSON line): ``{"cmd": "drop"}`` (reset every client connection),
``{"cmd": "stall", "seconds": s}`` (answer nothing and stream nothing for s seconds; requests
that arrive meanwhile are never answered), ``{"cmd": "fragment", "on": true}`` (write in random
pieces), ``{"cmd": "corrupt", "count": n}`` (the next n scan telegrams carry a wrong checksum),
``{"cmd": "garbage", "bytes": n}`` (n random bytes before the next frame), ``{"cmd": "pose",
"T_base_tool": [[...4x4...]]}``, ``{"cmd": "status"}``. The send log (``send_log``) is one
JSON line per scan telegram sent: ``scan_counter``, ``time_since_startup_us``, ``measured_s``
and ``sent_s`` (host wall clock, s), ``view_xyz_mm`` (the flange position the view was cast
from), ``moving``, and ``true_us`` (the device clock, u32 us, at the true first shot: the
stamp without the hidden offset and jitter).

Run it as a process: ``python -m drivers.sim.scanner --host 127.0.0.1 --port 2112`` prints
``scanner HOST:PORT control HOST:PORT`` and then ``ready`` once it listens, and stops cleanly on
SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import operator
import select
import socket
import struct
import sys
import threading
import time
from bisect import bisect_right
from collections import OrderedDict

import numpy as np

from cellcal.scanner_model import LMS4121R_FAN
from drivers.errors import ProtocolError
from drivers.sick.codec import (
    PASSWORD_HASH,
    STX,
    Channel,
    DeviceTime,
    OutputRange,
    ScanData,
    ScanDataConfig,
    Telegram,
    channel_data_offset,
    checksum,
    decode_output_range,
    decode_telegram,
    encode_flexstring,
    encode_frame,
    encode_output_range,
    encode_scandata,
)
from drivers.sim.control import run_until_signalled, serve_control_port
from drivers.sim.motion import Segment

__all__ = ["FakeLMS4121R", "main"]

U32 = 1 << 32
U16 = 1 << 16
_JITTER_TABLE = 1 << 16  # per-scan stamp errors drawn once, indexed by scan mod this
# The fan it sends, in the device's units: the LMS4121R's, whose BeamModel (cellcal/scanner_model.py)
# is the beam of the simulated cell it ray-casts.
FAN = LMS4121R_FAN
#: mm: a beam whose ranges from the first and the last beam's pose of a moving scan differ by more
#: crosses an edge within the scan (FakeLMS4121R._moving_readings)
_EDGE_MM = 20.0
TX_DELAY_S = 1.5e-3  # first shot to transmission: the sweep of one scan (1/600 s) and its encoding

# Frame offsets of the per-telegram fields (docs/protocols/sick.md section 6).
_OFF_COUNTERS = 34  # telegram counter u16, scan counter u16, time since start-up u32, transmission u32
_PATCH = struct.Struct(">HHII")
_PATCH_END = _OFF_COUNTERS + _PATCH.size

# Variables a client may write and read back without the fake doing anything with them
# (the filters and NTP settings of the startup sequences in docs/protocols/sick.md 5.1 and 5.2).
_PLAIN_VARIABLES = {
    "EIHstCola": b"\x01", "LFPmeanfilter": b"\x00\x00\x02\x00", "LFPmedianfilter": b"\x00\x00\x03",
    "LFPfrontendEdgefilter": b"\x00\x01", "LFPedgefilter": b"\x00", "LFPcubicareafilter": b"\x00",
    "LFPglossfilter": b"\x00", "TSCTCtimezone": b"\x16", "TSCRole": b"\x00", "TSCTCInterface": b"\x00",
    "TSCTCSrvAddr": b"\x00\x00\x00\x00", "TSCTCupdatetime": b"\x00\x00\x02\x58", "LICencset": b"\x00",
}
_LOGIN_METHODS = {"LMCstartmeas": b"\x00", "LMCstopmeas": b"\x00", "LMCstandby": b"\x00", "Run": b"\x01",
                  "mEEwriteall": b"\x01", "mSCloadappdef": b""}


def _xor(b: bytes) -> int:
    return functools.reduce(operator.xor, b, 0)


class _RangeNoise:
    """Scan k's own range noise over a view standing still: ``ranges_mm`` (m,) the noise-free
    DIST1 readings of the frame (mm, 0 = no return), written big-endian u16 in tenths of a mm at
    byte ``offset``; each scan k reads them plus U[-noise_mm, noise_mm] drawn from
    ``(seed, k)`` (a device's noise is new in every scan, so scans at one pose never repeat it),
    0 where the reading leaves the working range [lo_mm, hi_mm]."""

    def __init__(self, offset: int, ranges_mm: np.ndarray, noise_mm: float, lo_mm: float, hi_mm: float, seed: int):
        self.offset, self.ranges_mm, self.noise_mm = offset, np.asarray(ranges_mm, dtype=float), float(noise_mm)
        self.lo_mm, self.hi_mm, self.seed = float(lo_mm), float(hi_mm), int(seed)
        self.end = offset + 2 * self.ranges_mm.size

    def data(self, k: int) -> bytes:
        r = self.ranges_mm
        reading = r + np.random.default_rng([self.seed, k, 0x5EED]).uniform(-self.noise_mm, self.noise_mm, r.size)
        ok = (r > 0) & (reading >= self.lo_mm) & (reading <= self.hi_mm)
        return np.clip(np.rint(np.where(ok, reading, 0.0) * 10.0), 0, U16 - 1).astype(">u2").tobytes()


class _Telegrams:
    """The encoded scan telegrams of one pose and configuration: ``frames`` (one, or for a cell
    whose noise cannot be drawn apart from its cast, ``variants`` noise draws), and ``noise``:
    the per-scan range noise patched into the one frame (:class:`_RangeNoise`; None: as encoded)."""

    def __init__(self, frames: list[bytes], noise: _RangeNoise | None = None):
        self.frames = []
        self.noise = noise
        for f in frames:
            base = bytearray(f)
            base[_OFF_COUNTERS:_PATCH_END] = bytes(_PATCH.size)
            self.frames.append((base, checksum(bytes(base[8:-1]))))

    def frame(self, k: int, fields: tuple[int, int, int, int], kind: bytes = b"sSN", corrupt: bool = False) -> bytes:
        base, x = self.frames[k % len(self.frames)]
        f = bytearray(base)
        if self.noise is not None:
            f[self.noise.offset:self.noise.end] = self.noise.data(k)
            x = checksum(bytes(f[8:-1]))
        _PATCH.pack_into(f, _OFF_COUNTERS, *fields)
        x ^= _xor(f[_OFF_COUNTERS:_PATCH_END])
        if kind != b"sSN":
            f[8:11] = kind
            x ^= _xor(b"sSN") ^ _xor(kind)
        f[-1] = x ^ (0xFF if corrupt else 0)
        return bytes(f)


class FakeLMS4121R:
    """The fake scanner. ``port`` 0 picks a free port (see :attr:`address`); ``control_port``
    None opens no control channel, 0 any free port. ``rate_hz``: scan rate (600 native).
    ``clock_start_us`` / ``counter_start``: device clock and counters at scan 0 (defaults wrap
    the u32 clock after 30 s and the u16 counters after ~5 s at 600 Hz). ``cell``: a
    cellcal.sim.SimCell (default paper_cell()). ``noise_mm``: uniform range noise, new in every scan (drawn from ``seed`` and the scan; a cell
    with clutter standing still cycles through ``variants`` cached draws per pose).
    ``send_log``: path of the JSON-lines log of every scan telegram sent (module docstring).
    ``view_budget_s``: a moving view not made by this long after its measuring time is refused;
    ``hold_limit_s``: a scan past the robot's promised horizon for this long is refused.
    ``nozzle``: a cellcal.simsweep.NozzleScene also in the scene (None: the corner alone); its
    T_tool_lidar must be the cell's. ``clock_offset_s`` / ``clock_jitter_s``: the hidden lag of
    each scan's first-shot stamp behind its true measuring time and the sd of its per-scan
    jitter, s (module docstring; drawn from ``seed``, the same for a scan however often sent)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 2112, *, control_port: int | None = None,
                 rate_hz: float = 600.0, cell=None, T_base_tool=None,
                 serial: str = "23450001", firmware: str = "1.5.0.0R", device_type: str = "LMS4121R-13000",
                 clock_start_us: int = U32 - 30_000_000, counter_start: int = U16 - 3000,
                 noise_mm: float = 0.0, variants: int = 4, seed: int = 0, dialect: str = "B",
                 send_log: str | None = None, view_budget_s: float = 0.05, hold_limit_s: float = 0.5,
                 nozzle=None, clock_offset_s: float = 0.0, clock_jitter_s: float = 0.0):
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 2000):
            raise ValueError(f"fake scanner: rate_hz {rate_hz} must be in (0, 2000]")
        if not (math.isfinite(clock_offset_s) and abs(clock_offset_s) <= 1.0):
            raise ValueError(f"fake scanner: clock_offset_s {clock_offset_s} must be a finite number within +-1 s")
        if not (math.isfinite(clock_jitter_s) and 0.0 <= clock_jitter_s <= 1e-3):
            raise ValueError(f"fake scanner: clock_jitter_s {clock_jitter_s} must be in [0, 1e-3] s")
        if dialect not in ("A", "B"):
            raise ValueError(f"fake scanner: dialect {dialect!r} must be 'A' or 'B'")
        self.host = host
        self._port = int(port)
        self._control_port = control_port
        # Imported here so that the CLI can build its parser without loading the simulator.
        from cellcal.sim import paper_cell, sample_tool_poses

        self.rate_hz = float(rate_hz)
        self.cell = cell if cell is not None else paper_cell()
        b, fan = self.cell.beam, FAN.beam_model()
        if (b.start_angle_rad, b.step_rad, b.n_beams) != (fan.start_angle_rad, fan.step_rad, fan.n_beams):
            # Its telegrams give every beam the LMS4121R's angle: another fan would be sent mislabelled.
            raise ValueError(f"fake scanner: the cell's beam fan {b} is not the LMS4121R's {fan}")
        if nozzle is not None and not np.allclose(nozzle.T_tool_lidar, self.cell.T_tool_lidar, atol=1e-9):
            raise ValueError("fake scanner: the nozzle scene's T_tool_lidar is not the cell's: one scanner sees both")
        self.nozzle = nozzle
        self._beam_dirs = self.cell.beam.directions()  # (n, 3) unit, lidar frame
        if nozzle is not None:
            from cellcal.geometry import inv_T
            from cellcal.sim import plates_of

            self._T_nozzle_base = inv_T(nozzle.T_base_nozzle)
            pl = plates_of(self.cell.fixture)
            corners = np.concatenate([pl.origin, pl.origin + pl.e1, pl.origin + pl.e2, pl.origin + pl.e1 + pl.e2])
            corners = corners @ self.cell.T_base_corner[:3, :3].T + self.cell.T_base_corner[:3, 3]  # base frame, mm
            centre = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
            self._corner_sphere = (centre, float(np.linalg.norm(corners - centre, axis=1).max()) + 1.0)
        self.clock_offset_s = float(clock_offset_s)
        self.clock_jitter_s = float(clock_jitter_s)
        # Per-scan stamp error, us (true first shot minus stamp), a table indexed by k mod its
        # size (109 s at 600 Hz): O(1) per telegram, the same for a scan sent twice.
        jitter = np.random.default_rng([int(seed), 0x7157]).normal(0.0, 1.0, _JITTER_TABLE) * self.clock_jitter_s
        self._lag_us = np.rint((self.clock_offset_s - jitter) * 1e6).astype(np.int64)
        self.serial = serial
        self.firmware = firmware
        self.device_type = device_type
        self.clock_start_us = int(clock_start_us) % U32
        self.counter_start = int(counter_start) % U16
        self.noise_mm = float(noise_mm)
        self.variants = max(1, int(variants))
        self.seed = int(seed)
        self.binary_enabled = dialect == "B"
        if T_base_tool is None:
            T_base_tool = sample_tool_poses(self.cell, 1, np.random.default_rng(7))[0]
        self._pose = np.array(T_base_tool, dtype=float)
        self.output_range = OutputRange(FAN.step, FAN.start_angle, FAN.stop_angle)
        self.scan_config = ScanDataConfig()
        self.variables = dict(_PLAIN_VARIABLES)
        self.measuring = True
        self._lock = threading.RLock()
        self._telegrams: _Telegrams | None = None
        self._stop = threading.Event()
        self._sessions: set[_Session] = set()
        self._threads: list[threading.Thread] = []
        self._listener: socket.socket | None = None
        self._control: socket.socket | None = None
        self.t0 = time.monotonic()
        # faults
        self._stall_until = 0.0
        self.fragment = False
        self._corrupt = 0
        self._garbage = 0
        self._fault_rng = np.random.default_rng(self.seed + 1)
        self.telegrams_sent = 0
        self.connections = 0
        self._wall_minus_mono = time.time() - time.monotonic()
        self._send_log = _SendLog(send_log) if send_log else None
        self.view_budget_s = float(view_budget_s)
        self.hold_limit_s = float(hold_limit_s)
        self._traj: _Trajectory | None = None  # None: the fixed pose (no robot told a trajectory)
        self._rest_views: OrderedDict[bytes, _Telegrams] = OrderedDict()
        self._moving_views: OrderedDict[int, tuple[bytes, np.ndarray]] = OrderedDict()
        self._config_gen = 0  # bumped when the output range or data config changes
        self.views_refused: dict[str, int] = {"late": 0, "no_trajectory": 0, "unknown": 0}
        self.views_cast = 0
        self.views_held = 0  # scans that waited for the robot's horizon before their view was made

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> FakeLMS4121R:
        self._listener = self._listen(self._port)
        self._threads.append(_spawn(self._accept_loop, "fake-lms-accept"))
        if self._control_port is not None:
            self._control = self._listen(int(self._control_port))
            self._threads.append(_spawn(self._control_loop, "fake-lms-control"))
        self.telegrams()  # encode before the first client needs it
        return self

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(8)
        s.settimeout(0.2)
        return s

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self._listener.getsockname()[1]

    @property
    def control_address(self) -> tuple[str, int] | None:
        return None if self._control is None else (self.host, self._control.getsockname()[1])

    def stop(self) -> None:
        """Close every connection and the listeners; joins the server threads."""
        self._stop.set()
        for s in list(self._sessions):
            s.close()
        for t in self._threads:
            t.join(timeout=2.0)
        for sock in (self._listener, self._control):
            if sock is not None:
                sock.close()
        if self._send_log is not None:
            self._send_log.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ device clock and scans

    def scan_index(self, now: float | None = None) -> int:
        """Index of the latest scan taken by ``now`` (host monotonic s)."""
        now = time.monotonic() if now is None else now
        return math.floor((now - self.t0) * self.rate_hz)

    def sendable_index(self, now: float | None = None) -> int:
        """Index of the latest scan ready to go out by ``now`` (host monotonic s): a scan leaves
        the device ``TX_DELAY_S`` after its first shot, never before."""
        now = time.monotonic() if now is None else now
        return self.scan_index(now - TX_DELAY_S)

    def measured_s(self, k: int) -> float:
        """Host wall-clock time (s) at which scan k's first shot was measured."""
        return self.t0 + k / self.rate_hz + self._wall_minus_mono

    def log_sent(self, ks: list[int], views: list[tuple[np.ndarray, bool]] | None = None) -> None:
        """Record scans ``ks`` as written to a client now (``send_log``); ``views``: per scan
        the flange position (3,) mm it was cast from and whether the arm was moving."""
        if self._send_log is not None and ks:
            sent = time.time()
            views = views or [(self._pose[:3, 3], False)] * len(ks)
            self._send_log.write([(self.scan_fields(k)[1], self.scan_fields(k)[2], self.measured_s(k), sent, xyz, mv,
                                   self.true_device_us(k)) for k, (xyz, mv) in zip(ks, views)])

    def true_device_us(self, k: int) -> int:
        """The device clock (u32 us) at scan k's true first shot: its stamp without the hidden
        offset and jitter."""
        return (self.clock_start_us + round(k * 1e6 / self.rate_hz)) % U32

    def scan_fields(self, k: int, now: float | None = None) -> tuple[int, int, int, int]:
        """(telegram counter, scan counter, time since start-up us, time of transmission us) of
        scan k sent at ``now`` (host monotonic s; default: on schedule). Transmission is
        ``TX_DELAY_S`` after the first shot, or when the scan really goes out if that is later: a
        device that sends late stamps its transmission late too. The first-shot stamp lags the true
        first shot by the hidden clock offset and jitter (module docstring); the transmission's does not."""
        counter = (self.counter_start + k) % U16
        true_us = self.clock_start_us + round(k * 1e6 / self.rate_hz)
        t_us = true_us - int(self._lag_us[k % _JITTER_TABLE])
        tx_us = true_us + round(TX_DELAY_S * 1e6)
        if now is not None:
            tx_us = max(tx_us, self.clock_start_us + round((now - self.t0) * 1e6))
        return counter, counter, t_us % U32, tx_us % U32

    def set_pose(self, T_base_tool) -> None:
        """Fix the simulated flange: later scans see the cell from T_base_tool (4, 4, base frame,
        mm), whatever trajectory a robot told before (it takes a new ``trajectory`` to follow one)."""
        with self._lock:
            self._pose = np.array(T_base_tool, dtype=float)
            self._telegrams = None
            self._traj = None

    def trajectory_command(self, msg: dict) -> dict:
        """Apply a robot fake's ``segment``, ``until`` or ``trajectory`` message (motion.py)."""
        with self._lock:
            if self._traj is None:
                if msg["cmd"] != "trajectory":
                    raise ValueError(f"{msg['cmd']} before a trajectory: a robot starts with 'trajectory'")
                self._traj = _Trajectory()
            traj = self._traj
        return traj.apply(msg)

    def pose_at(self, t: float | None = None) -> np.ndarray | None:
        """The flange pose (4, 4, mm) a scan measured at t (s, CLOCK_MONOTONIC; default now) is
        cast from, or None while t is past the robot's horizon or not known."""
        traj = self._traj
        if traj is None:
            return self._pose.copy()
        st = traj.view_at(time.monotonic() if t is None else t)
        return None if st is HOLD or st is None else st[0]

    def view(self, k: int, *, budget: bool = True):
        """Scan k's view: (telegrams, index into them, flange position (3,) mm, moving), or
        ``HOLD`` (past the promised horizon: not yet), or ``REFUSED`` (counted by reason)."""
        traj = self._traj
        if traj is None:
            return self.telegrams(), k, self._pose[:3, 3], False
        t_k = self.t0 + k / self.rate_hz
        st = traj.view_at(t_k)
        if st is HOLD:
            if time.monotonic() - t_k <= self.hold_limit_s:
                return HOLD
            return self._refuse("no_trajectory")
        if st is None:
            return self._refuse("unknown")
        T, moving = st
        if not moving:
            return self._rest_view(T), k, T[:3, 3], False
        with self._lock:
            cached = self._moving_views.get(k)
        if cached is not None and cached[0] == T.tobytes():
            return cached[1], 0, T[:3, 3], True
        if budget and time.monotonic() - t_k > self.view_budget_s:
            return self._refuse("late")
        moved = self._moving_readings(k, T)
        if moved is None:
            return self._refuse("unknown")
        tel = _Telegrams([self._encode_readings(*moved)])
        with self._lock:
            self.views_cast += 1
            self._moving_views[k] = (T.tobytes(), tel)
            while len(self._moving_views) > 64:
                self._moving_views.popitem(last=False)
        return tel, 0, T[:3, 3], True

    def _moving_readings(self, k: int, T_first: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(m,) ranges (mm, 0 = no return) and |cos incidence| (m,) of moving scan k, whose first
        shot is taken from T_first (4, 4, base frame, mm): the device measures beam j of its fan
        j * beam_dt_s after the first shot (cellcal.simsweep.beam_dt_s; docs/protocols/sick.md,
        section 7, item 5), so each output beam reads the range at its own time. The scan is cast
        without noise from the poses of the output range's first and last beams and each beam's
        range interpolated linearly in its time (over 0.32 ms the arm's path is a line to well
        under a micrometre), or taken from the nearer cast where the two differ by more than
        ``_EDGE_MM`` (a beam crossing an edge); then scan k's own noise is added. None when the
        trajectory does not know the last beam's pose."""
        from cellcal.simsweep import beam_dt_s

        sl = self._beam_slice()
        t_k = self.t0 + k / self.rate_hz
        dt = beam_dt_s(self.cell.beam, self.rate_hz)
        T_last = self._traj.view_at(t_k + (sl.stop - 1) * dt) if sl.stop > 1 else None
        if T_last is HOLD or T_last is None:
            return None
        if sl.start > 0:
            first = self._traj.view_at(t_k + sl.start * dt)
            if first is HOLD or first is None:
                return None
            T_first = first[0]
        r0, c0 = self._view_readings(T_first, None)
        r1, _ = self._view_readings(T_last[0], None)
        w = np.linspace(0.0, 1.0, r0.size) if r0.size > 1 else np.zeros(r0.size)
        both = (r0 > 0) & (r1 > 0) & (np.abs(r1 - r0) <= _EDGE_MM)
        ranges = np.where(both, r0 + w * (r1 - r0), np.where(w < 0.5, r0, r1))
        if self.noise_mm > 0:
            from cellcal.sim import range_noise

            beam = self.cell.beam
            rng = np.random.default_rng([self.seed, k])
            reading = ranges + range_noise(rng, ranges.size, self.noise_mm, "uniform")
            ok = (ranges > 0) & (reading >= beam.min_range_mm) & (reading <= beam.max_range_mm)
            ranges = np.where(ok, reading, 0.0)
        return ranges, c0

    def _refuse(self, reason: str):
        with self._lock:
            self.views_refused[reason] += 1
        return REFUSED

    def _rest_view(self, T: np.ndarray) -> _Telegrams:
        key = T.tobytes()
        with self._lock:
            tel = self._rest_views.get(key)
            if tel is not None:
                self._rest_views.move_to_end(key)
                return tel
        tel = self._still_telegrams(T)
        with self._lock:
            self._rest_views[key] = tel
            while len(self._rest_views) > 8:
                self._rest_views.popitem(last=False)
        return tel

    def _config_changed_locked(self) -> None:
        self._telegrams = None
        self._rest_views.clear()
        self._moving_views.clear()

    def telegrams(self) -> _Telegrams:
        with self._lock:
            if self._telegrams is None:
                self._telegrams = self._encode_telegrams()
            return self._telegrams

    def _beam_slice(self) -> slice:
        r = self.output_range
        i0 = max(0, math.ceil((r.start_angle - FAN.start_angle) / FAN.pitch - 1e-6))
        i1 = min(FAN.n_beams - 1, math.floor((r.stop_angle - FAN.start_angle) / FAN.pitch + 1e-6))
        return slice(i0, i1 + 1)

    def _encode_telegrams(self) -> _Telegrams:
        return self._still_telegrams(self._pose)

    def _still_telegrams(self, T_base_tool: np.ndarray) -> _Telegrams:
        """The telegrams of a view from T_base_tool (4, 4, base frame, mm) standing still: cast
        once without noise, each scan then drawing its own range noise (:class:`_RangeNoise`). A
        cell with clutter draws its mixed edges and spikes in the cast, so it gets ``variants``
        cast draws instead."""
        if self.noise_mm <= 0:
            return _Telegrams([self._encode_view(T_base_tool, None)])
        if self.cell.clutter:
            rng = np.random.default_rng(self.seed)
            return _Telegrams([self._encode_view(T_base_tool, rng) for _ in range(self.variants)])
        ranges, cos = self._view_readings(T_base_tool, None)
        frame = self._encode_readings(ranges, cos)
        data = np.clip(np.rint(ranges * 10.0), 0, U16 - 1).astype(">u2").tobytes()
        # Found by the channel's header, not by its bytes: a view without returns has DIST1 and
        # RSSI1 blocks of the same zeros.
        offset = channel_data_offset(frame, "DIST1")
        if frame[offset:offset + len(data)] != data:
            raise RuntimeError("fake scanner: the DIST1 block of a still view is not where its header says")
        beam = self.cell.beam
        return _Telegrams([frame], _RangeNoise(offset, ranges, self.noise_mm, beam.min_range_mm, beam.max_range_mm,
                                               self.seed))

    def _encode_view(self, T_base_tool: np.ndarray, rng) -> bytes:
        """One scan telegram ray-cast from T_base_tool (4, 4, base frame, mm), counters zero."""
        return self._encode_readings(*self._view_readings(T_base_tool, rng))

    def _view_readings(self, T_base_tool: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
        """(m,) ranges (mm, 0 = no return) and |cos incidence| (m,) of the output range's beams,
        ray-cast from T_base_tool (4, 4, base frame, mm); ``rng`` None: without noise."""
        from cellcal.sim import simulate_scan

        sl = self._beam_slice()
        noise_mm = self.noise_mm if rng is not None else 0.0
        n = self.cell.beam.n_beams
        if self.nozzle is None or self._may_see_corner(T_base_tool):
            sim = simulate_scan(self.cell, T_base_tool, rng, noise_mm=noise_mm)
            ranges, cos, corner_true = sim.scan.ranges_mm, np.nan_to_num(sim.cos_incidence, nan=0.0), sim.true_ranges_mm
        else:
            ranges, cos, corner_true = np.zeros(n), np.zeros(n), np.zeros(n)  # what simulate_scan would read
        if self.nozzle is not None:
            ranges, cos = self._with_nozzle(T_base_tool, rng, noise_mm, corner_true, ranges, cos)
        return ranges[sl], cos[sl]

    def _encode_readings(self, ranges: np.ndarray, cos: np.ndarray) -> bytes:
        """One scan telegram of the output range's readings (ranges (m,) mm, |cos incidence| (m,)),
        counters zero."""
        start = round(FAN.start_angle + self._beam_slice().start * FAN.pitch)
        cfg = self.scan_config
        dist = Channel("DIST1", 0.1, 0.0, start, FAN.step, np.clip(np.rint(ranges * 10.0), 0, U16 - 1).astype(np.uint16))
        channels = [dist]
        if cfg.remission:
            rssi = np.where(ranges > 0, 300.0 + 700.0 * np.abs(cos), 0.0)
            channels.append(Channel("RSSI1", 1.0, 0.0, start, FAN.step, np.rint(rssi).astype(np.uint16)))
        sd = ScanData(
            version=1, device_number=1, serial_number=int(self.serial) if self.serial.isdigit() else 0,
            scan_frequency=round(self.rate_hz * 100), measurement_frequency=8640, channels16=tuple(channels),
            time=DeviceTime(1970, 1, 1, 0, 0, 0, 0) if cfg.time else None,
        )
        return encode_frame(b"sSN LMDscandata " + encode_scandata(sd))

    def _with_nozzle(self, T_base_tool: np.ndarray, rng, noise_mm: float, corner_true_mm: np.ndarray,
                     ranges: np.ndarray, cos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) ranges (mm, 0 = no return) and |cos incidence| (n,) of the corner's scan with the
        nozzle scene in it: a beam whose nozzle hit lies nearer than the corner's return (or where
        the corner gives none in the working range) reads the nozzle, with the same range noise
        and working range. The nozzle's returns get no incidence (the background's RSSI)."""
        from cellcal.sim import range_noise

        beam = self.cell.beam
        T = np.asarray(T_base_tool, dtype=float)
        if not self._may_see_nozzle(T):
            return ranges, cos
        t_noz = self.nozzle.true_ranges_mm(np.broadcast_to(T, (beam.n_beams, 4, 4)))
        corner = np.where(corner_true_mm > 0, corner_true_mm, np.inf)
        near = np.isfinite(t_noz) & (t_noz < corner)
        if not near.any():
            return ranges, cos
        reading = t_noz[near] + range_noise(rng, int(near.sum()), noise_mm, "uniform")
        ok = (reading >= beam.min_range_mm) & (reading <= beam.max_range_mm)
        ranges, cos = ranges.copy(), cos.copy()
        ranges[near] = np.where(ok, reading, 0.0)
        cos[near] = 0.0
        return ranges, cos

    def _may_see_corner(self, T_base_tool: np.ndarray) -> bool:
        """False when no beam from T_base_tool (4, 4, base frame, mm) can meet the fixture
        within the working range (a view under the nozzle: half the cost of its scan): no beam
        passes within the radius of the fixture's bounding sphere at a distance inside the
        range. A cell with clutter (floor, wall, posts everywhere) is always cast."""
        if self.cell.clutter:
            return True
        c, r = self._corner_sphere
        T = T_base_tool @ self.cell.T_tool_lidar
        rel = (c - T[:3, 3]) @ T[:3, :3]  # sphere centre in the lidar frame, mm
        along = self._beam_dirs @ rel
        miss2 = float(rel @ rel) - along**2
        near = (miss2 <= r * r) & (along + r >= 0) & (along - np.sqrt(np.maximum(r * r - miss2, 0.0))
                                                       <= self.cell.beam.max_range_mm)
        return bool(near.any())

    def _may_see_nozzle(self, T_base_tool: np.ndarray) -> bool:
        """False when no beam from T_base_tool (4, 4, base frame, mm) can meet the nozzle scene
        within the working range: all of it lies on or above its bottom face's plane (nozzle
        frame z >= 0), so a beam meets it no nearer than where it crosses that plane. Keeps the
        corner's views at their cost (the nozzle's cast is about 1 ms more a scan)."""
        T_nozzle_lidar = self._T_nozzle_base @ T_base_tool @ self.cell.T_tool_lidar
        z0 = float(T_nozzle_lidar[2, 3])
        if z0 >= 0.0:
            return True
        dz = self._beam_dirs @ T_nozzle_lidar[2, :3]
        with np.errstate(divide="ignore"):
            return bool(np.any((dz > 0) & (-z0 / dz <= self.cell.beam.max_range_mm)))

    # ------------------------------------------------------------------ faults

    def drop(self) -> None:
        """Reset every client connection (the clients see the link drop)."""
        for s in list(self._sessions):
            s.close(reset=True)

    def stall(self, seconds: float) -> None:
        """Answer nothing and stream nothing for ``seconds``."""
        self._stall_until = time.monotonic() + float(seconds)

    @property
    def stalled(self) -> bool:
        return time.monotonic() < self._stall_until

    def corrupt_checksum(self, count: int = 1) -> None:
        """The next ``count`` scan telegrams go out with a wrong checksum."""
        with self._lock:
            self._corrupt += int(count)

    def send_garbage(self, n_bytes: int = 64) -> None:
        """``n_bytes`` random bytes go out before the next frame."""
        with self._lock:
            self._garbage += int(n_bytes)

    def set_fragment(self, on: bool = True) -> None:
        """Write every frame in random pieces (each its own send)."""
        self.fragment = bool(on)

    def _take_corrupt(self) -> bool:
        with self._lock:
            if self._corrupt > 0:
                self._corrupt -= 1
                return True
            return False

    def _take_garbage(self) -> bytes:
        with self._lock:
            n, self._garbage = self._garbage, 0
            if not n:
                return b""
            g = self._fault_rng.integers(0, 256, n, dtype=np.uint8)
            g[g == 2] = 0x55  # no accidental STX bytes: the garbage must not look like a frame start
            return g.tobytes()

    def _pieces(self, data: bytes) -> list[bytes]:
        if not self.fragment or len(data) < 2:
            return [data]
        with self._lock:
            cuts = np.sort(self._fault_rng.choice(np.arange(1, len(data)), size=min(len(data) - 1, 1 + len(data) // 512),
                                                  replace=False))
        return [data[a:b] for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(data)])]

    # ------------------------------------------------------------------ servers

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.connections += 1
            s = _Session(self, conn)
            self._sessions.add(s)
            s.start()

    def _control_loop(self) -> None:
        serve_control_port(self._control, self.control, self._stop, "fake-lms-control")

    def status(self) -> dict:
        traj = self._traj
        with self._lock:
            refused = dict(self.views_refused)
        return {"scan_index": self.scan_index(), "telegrams_sent": self.telegrams_sent,
                "connections": self.connections, "clients": len(self._sessions),
                "views_refused": sum(refused.values()), "views_refused_by_reason": refused,
                "views_cast": self.views_cast, "views_held": self.views_held,
                "scene": ["corner"] + (["nozzle"] if self.nozzle is not None else []),
                "trajectory": None if traj is None else traj.status()}

    def control(self, line: bytes | str | dict) -> dict:
        """Run one control command (a JSON object, see the module docstring); returns the reply."""
        try:
            msg = line if isinstance(line, dict) else json.loads(line)
            cmd = msg["cmd"]
            if cmd == "drop":
                self.drop()
            elif cmd == "stall":
                self.stall(float(msg["seconds"]))
            elif cmd == "fragment":
                self.set_fragment(bool(msg.get("on", True)))
            elif cmd == "corrupt":
                self.corrupt_checksum(int(msg.get("count", 1)))
            elif cmd == "garbage":
                self.send_garbage(int(msg.get("bytes", 64)))
            elif cmd == "pose":
                self.set_pose(np.array(msg["T_base_tool"], dtype=float).reshape(4, 4))
            elif cmd in ("segment", "until", "trajectory"):
                return {"ok": True, **self.trajectory_command(msg)}  # the robot's stream: kept short
            elif cmd != "status":
                return {"ok": False, "error": f"unknown command {cmd!r}"}
            return {"ok": True, **self.status()}
        except (ValueError, KeyError, TypeError) as e:
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}


def _spawn(fn, name: str) -> threading.Thread:
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t


class _Session:
    """One client connection: a reader thread that answers requests and, while subscribed,
    a streaming thread."""

    def __init__(self, dev: FakeLMS4121R, conn: socket.socket):
        self.dev = dev
        self.conn = conn
        conn.setblocking(False)  # reads and writes wait in select (see _send_all)
        self.level = 0
        self.subscribed = threading.Event()
        self.closed = threading.Event()
        self._send_lock = threading.Lock()
        self._stream_thread: threading.Thread | None = None
        self._held = -1  # the scan index last held back (past the robot's horizon)
        self._polled: tuple | None = None  # (scan index, view xyz, moving) of a polled (sRA) reply being sent

    def start(self) -> None:
        _spawn(self._read_loop, "fake-lms-session")

    def close(self, reset: bool = False) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        self.subscribed.clear()
        try:
            if reset:
                self.conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            else:
                self.conn.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.conn.close()
        self.dev._sessions.discard(self)

    def send(self, frame: bytes) -> None:
        data = self.dev._take_garbage() + frame
        with self._send_lock:
            try:
                for piece in self.dev._pieces(data):
                    self._send_all(piece)
            except (OSError, ValueError):
                self.close()

    def _send_all(self, data: bytes) -> None:
        # A client slow to read (a busy host) only makes the device fall behind (the stream loop
        # drops what is too old); it never loses its connection for it, as it would if a socket
        # timeout bounded the send. The socket is non-blocking, so a close wakes this at once.
        view = memoryview(data)
        while view:
            if self.closed.is_set():
                raise OSError("session closed")
            try:
                view = view[self.conn.send(view):]
            except BlockingIOError:
                select.select([], [self.conn], [], 0.2)

    # ------------------------------------------------------------------ requests

    def _read_loop(self) -> None:
        buf = bytearray()
        while not self.closed.is_set() and not self.dev._stop.is_set():
            try:
                ready, _, _ = select.select([self.conn], [], [], 0.2)
                if not ready:
                    continue
                data = self.conn.recv(65536)
            except BlockingIOError:
                continue
            except (OSError, ValueError):
                break
            if not data:
                break
            buf += data
            for dialect, payload in _split_requests(buf):
                if self.dev.stalled:
                    continue  # a stalled device never answers
                self._polled = None
                reply = self._answer(dialect, payload)
                if reply is not None:
                    self.send(reply)
                    if self._polled is not None:
                        k, xyz, moving = self._polled
                        self.dev.log_sent([k], [(xyz, moving)])
        self.close()

    def _answer(self, dialect: str, payload: bytes) -> bytes | None:
        if dialect == "A":
            return self._answer_ascii(payload.decode("latin-1").split())
        if not self.dev.binary_enabled:
            return None  # a device set to CoLa-A ignores binary frames
        try:
            t = decode_telegram(payload)
        except ProtocolError:
            return encode_frame(Telegram.sfa(12).payload())
        reply = self._handle(t)
        return encode_frame(reply.payload()) if isinstance(reply, Telegram) else reply

    def _answer_ascii(self, words: list[str]) -> bytes:
        def ascii_frame(text: str) -> bytes:
            return b"\x02" + text.encode("ascii") + b"\x03"

        if words[:2] == ["sRN", "SCdevicestate"]:
            return ascii_frame("sRA SCdevicestate 1")
        if words[:2] == ["sMN", "SetAccessMode"] and len(words) == 4:
            ok = _ascii_login_ok(words[2], words[3])
            if ok:
                self.level = int(words[2])
            return ascii_frame(f"sAN SetAccessMode {1 if ok else 0}")
        if words[:2] == ["sWN", "EIHstCola"] and len(words) == 3:
            if self.level < 3:
                return ascii_frame("sFA 1")
            self.dev.binary_enabled = words[2] == "1"
            return ascii_frame("sWA EIHstCola")
        return ascii_frame("sFA 2" if words[:1] == ["sMN"] else "sFA C")

    def _handle(self, t: Telegram):
        if t.kind == "sRN":
            return self._read(t.name)
        if t.kind == "sWN":
            return self._write(t.name, t.args)
        if t.kind == "sMN":
            return self._method(t.name, t.args)
        if t.kind == "sEN":
            if t.name != "LMDscandata":
                return Telegram.sfa(15)
            if t.args not in (b"\x00", b"\x01"):
                return Telegram.sfa(5)
            if t.args == b"\x01":
                self._subscribe()
            else:
                self.subscribed.clear()
            return Telegram("sEA", "LMDscandata", t.args)
        return Telegram.sfa(12)  # a device never takes replies as requests

    def _read(self, name: str):
        dev = self.dev
        if name == "LMDscandata":
            k = dev.sendable_index()
            known = dev._traj.latest_known_index(dev) if dev._traj is not None else k
            v = dev.view(min(k, known), budget=False)  # a poll is one scan: made however late
            if v is HOLD or v is REFUSED:
                return Telegram.sfa(3)  # no view can be made for any recent time
            tel, j, xyz, moving = v
            k = min(k, known)
            self._polled = (k, xyz, moving)
            return tel.frame(j, dev.scan_fields(k, time.monotonic()), kind=b"sRA")
        values = {
            "SCdevicestate": lambda: b"\x01",
            "FirmwareVersion": lambda: encode_flexstring(dev.firmware),
            "DeviceIdent": lambda: encode_flexstring(dev.device_type) + encode_flexstring(dev.firmware),
            "SerialNumber": lambda: encode_flexstring(dev.serial),
            "LocationName": lambda: encode_flexstring("not defined"),
            "ODoprh": lambda: struct.pack(">I", 12345),
            "ODpwrc": lambda: struct.pack(">I", 42),
            "LMPoutputRange": lambda: encode_output_range([dev.output_range]),
            "LMDscandatacfg": lambda: dev.scan_config.encode(),
            "LMPscancfg": lambda: struct.pack(">IHIii", round(dev.rate_hz * 100), 1, FAN.step, FAN.start_angle,
                                                   FAN.stop_angle),
        }
        if name in values:
            return Telegram("sRA", name, values[name]())
        if name in dev.variables:
            return Telegram("sRA", name, dev.variables[name])
        return Telegram.sfa(3)

    def _write(self, name: str, args: bytes) -> Telegram:
        dev = self.dev
        if name not in ("LMPoutputRange", "LMDscandatacfg") and name not in dev.variables:
            return Telegram.sfa(3)
        if self.level < 3:
            return Telegram.sfa(1)
        try:
            if name == "LMPoutputRange":
                sectors = decode_output_range(args)
                if len(sectors) != 1:
                    return Telegram.sfa(4)
                r = sectors[0]
                if r.resolution != FAN.step or not FAN.start_angle <= r.start_angle < r.stop_angle <= FAN.stop_angle:
                    return Telegram.sfa(4)
                with dev._lock:
                    dev.output_range = r
                    dev._config_changed_locked()
            elif name == "LMDscandatacfg":
                cfg = ScanDataConfig.decode(args)
                if cfg.output_interval < 1:
                    return Telegram.sfa(4)
                with dev._lock:
                    dev.scan_config = cfg
                    dev._config_changed_locked()
            else:
                if len(args) == 0:
                    return Telegram.sfa(5)
                dev.variables[name] = args
        except ProtocolError:
            return Telegram.sfa(5)
        return Telegram("sWA", name)

    def _method(self, name: str, args: bytes) -> Telegram:
        dev = self.dev
        if name == "SetAccessMode":
            ok = len(args) == 5 and PASSWORD_HASH.get(args[0]) == int.from_bytes(args[1:5], "big")
            if ok:
                self.level = args[0]
            return Telegram("sAN", name, b"\x01" if ok else b"\x00")
        if name not in _LOGIN_METHODS:
            return Telegram.sfa(2)
        if self.level < 3:
            return Telegram.sfa(1)
        if name == "LMCstartmeas":
            dev.measuring = True
        elif name in ("LMCstopmeas", "LMCstandby"):
            dev.measuring = False
        elif name == "Run":
            self.level = 0  # Run logs off
        return Telegram("sAN", name, _LOGIN_METHODS[name])

    # ------------------------------------------------------------------ streaming

    def _subscribe(self) -> None:
        self.subscribed.set()
        if self._stream_thread is None or not self._stream_thread.is_alive():
            self._stream_thread = _spawn(self._stream_loop, "fake-lms-stream")

    def _stream_loop(self) -> None:
        dev = self.dev
        period = 1.0 / dev.rate_hz
        next_k = dev.sendable_index() + 1
        max_batch = max(1, int(dev.rate_hz * 0.5))  # further behind than 0.5 s: the device drops scans
        while self.subscribed.is_set() and not self.closed.is_set():
            wait = dev.t0 + next_k * period + TX_DELAY_S - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now_k = dev.sendable_index()
            if dev.stalled or not dev.measuring:
                next_k = now_k + 1
                continue
            if now_k - next_k >= max_batch:
                next_k = now_k - max_batch + 1
            interval = max(1, dev.scan_config.output_interval)
            parts, ks, views = [], [], []
            k = next_k
            while k <= now_k:
                if k % interval == 0:
                    v = dev.view(k)
                    if v is HOLD:
                        if k != self._held:
                            self._held = k
                            dev.views_held += 1
                        break  # past the robot's horizon: this scan and later ones wait
                    if v is not REFUSED:
                        tel, j, xyz, moving = v
                        parts.append(tel.frame(j, dev.scan_fields(k, time.monotonic()), corrupt=dev._take_corrupt()))
                        ks.append(k)
                        views.append((xyz, moving))
                k += 1
            next_k = k
            if parts and self.subscribed.is_set():
                if dev.fragment or dev._garbage:
                    for p in parts:
                        self.send(p)
                else:
                    self.send(b"".join(parts))
                if not self.closed.is_set():
                    dev.log_sent(ks, views)
                dev.telegrams_sent += len(parts)


HOLD = "hold"  # FakeLMS4121R.view: past the promised horizon, not yet
REFUSED = "refused"  # FakeLMS4121R.view: the view cannot be made (counted)


class _Trajectory:
    """The arm's trajectory as a robot fake told it (drivers/sim/motion.py ScannerLink): the
    segments in start order, the horizon ``known_until`` (s, CLOCK_MONOTONIC) up to which no
    further change can come, and intervals the scanner knows it missed (``unknown``)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.segments: list[Segment] = []
        self._starts: list[float] = []
        self.known_until = -math.inf
        self.unknown: list[tuple[float, float]] = []
        self.source_changes = 0
        self.conflicts = 0
        self.messages = 0

    def _put_locked(self, seg: Segment) -> None:
        for i in range(len(self.segments) - 1, max(-1, len(self.segments) - 4), -1):
            if self.segments[i].id == seg.id:
                old = self.segments[i]
                changed = old.profile.stop_at if old.profile else None
                if seg.profile is not None and seg.profile.stop_at is not None and changed is None:
                    if seg.profile.stop_at < self.known_until:
                        # A stop taking effect before the promised horizon: views already made
                        # for that span may be wrong; never serve the span again.
                        self.conflicts += 1
                        self.unknown.append((seg.profile.stop_at, self.known_until))
                self.segments[i] = seg
                return
        if seg.t_start < self.known_until:
            self.conflicts += 1
            self.unknown.append((seg.t_start, self.known_until))
        if self.segments and seg.t_start < self._starts[-1]:
            # Out of order (a robot fake restarted with an older clock reading): start afresh.
            self.segments.clear()
            self._starts.clear()
        self.segments.append(seg)
        self._starts.append(seg.t_start)
        if len(self.segments) > 512:
            del self.segments[:256]
            del self._starts[:256]

    def apply(self, msg: dict) -> dict:
        cmd = msg["cmd"]
        with self._lock:
            self.messages += 1
            if cmd == "until":
                self.known_until = max(self.known_until, float(msg["t"]))
            else:
                seg = Segment.from_dict(msg["segment"])
                if cmd == "trajectory":
                    # A (re)connection: what came between the last horizon and this segment's
                    # start was missed.
                    if seg.t_start > self.known_until and math.isfinite(self.known_until):
                        self.unknown.append((self.known_until, seg.t_start))
                    if not any(s.id == seg.id for s in self.segments[-4:]):
                        self.source_changes += 1
                    if self.segments and seg.t_start < self._starts[-1] and not any(
                            s.id == seg.id for s in self.segments[-4:]):
                        self.segments.clear()
                        self._starts.clear()
                    # Before this segment's start nothing is known on a first connection.
                    if not self.segments:
                        self.unknown.append((-math.inf, seg.t_start))
                        self.known_until = max(self.known_until, seg.t_start)
                self._put_locked(seg)
                if cmd == "trajectory" and msg.get("until") is not None:
                    self.known_until = max(self.known_until, float(msg["until"]))
                if len(self.unknown) > 256:
                    del self.unknown[:128]
            return {"known_until": self.known_until}

    def view_at(self, t: float):
        """(pose (4, 4), moving) at t (s, CLOCK_MONOTONIC); HOLD past the horizon; None unknown."""
        with self._lock:
            if t > self.known_until:
                return HOLD
            for a, b in self.unknown[-16:]:
                if a <= t < b:
                    return None
            i = bisect_right(self._starts, t) - 1
            if i < 0:
                return None
            seg = self.segments[i]
        T, _ = seg.pose_at(t)
        return T, seg.moving_at(t)

    def latest_known_index(self, dev: FakeLMS4121R) -> int:
        return math.floor((self.known_until - dev.t0) * dev.rate_hz)

    def status(self) -> dict:
        with self._lock:
            return {"segments": len(self.segments), "known_until": self.known_until,
                    "unknown_intervals": len(self.unknown), "conflicts": self.conflicts,
                    "source_changes": self.source_changes, "messages": self.messages}


class _SendLog:
    """JSON lines of (scan counter, device stamp us, measured_s, sent_s, view xyz, moving, true
    device us), one per telegram sent; flushed after every batch so a reader of the file sees what was sent so far."""

    def __init__(self, path: str):
        self._fh = open(path, "a", encoding="utf-8")
        self._lock = threading.Lock()

    def write(self, rows: list[tuple]) -> None:
        text = "".join(json.dumps({"scan_counter": c, "time_since_startup_us": us, "measured_s": round(m, 6),
                                   "sent_s": round(t, 6), "view_xyz_mm": [round(float(x), 3) for x in xyz],
                                   "moving": bool(mv), "true_us": int(tu)}) + "\n" for c, us, m, t, xyz, mv, tu in rows)
        with self._lock:
            if not self._fh.closed:
                self._fh.write(text)
                self._fh.flush()

    def close(self) -> None:
        with self._lock:
            self._fh.close()


def _ascii_login_ok(level: str, password: str) -> bool:
    try:
        return PASSWORD_HASH.get(int(level)) == int(password, 16)
    except ValueError:
        return False


def _split_requests(buf: bytearray):
    """Cut whole requests off the front of ``buf``: yields ("B", payload) for a CoLa-B frame with
    a good checksum, ("A", text bytes) for a CoLa-A ``02 ... 03`` telegram. Bytes that start
    neither are dropped; an incomplete request stays in ``buf``."""
    while buf:
        if buf[0] != 0x02:
            i = buf.find(b"\x02")
            del buf[: len(buf) if i < 0 else i]
            continue
        if len(buf) < 4 and STX.startswith(bytes(buf)):
            return  # perhaps the start of an STX
        if buf[:4] == STX:
            if len(buf) < 9:
                return
            n = int.from_bytes(buf[4:8], "big")
            if n == 0 or n > 65536:
                del buf[:1]
                continue
            if len(buf) < n + 9:
                return
            payload = bytes(buf[8 : 8 + n])
            if checksum(payload) != buf[8 + n]:
                del buf[:1]
                continue
            del buf[: n + 9]
            yield "B", payload
        if buf[1:2] == b"\x02":
            del buf[:1]  # a lone 02 before another frame start
            continue
        j = buf.find(b"\x03")
        if j < 0:
            if len(buf) > 4096:
                del buf[:1]
                continue
            return
        text = bytes(buf[1:j])
        del buf[: j + 1]
        yield "A", text


# ---------------------------------------------------------------------- process entry point


def build_arg_parser(prog: str = "python -m drivers.sim.scanner") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="A fake SICK LMS4121R speaking CoLa-B on loopback.")
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=2112, help="CoLa-B port (default 2112; 0 = any free port)")
    p.add_argument("--control-port", type=int, default=0,
                   help="JSON fault-control port (default 0 = any free port; -1 = none)")
    p.add_argument("--rate-hz", type=float, default=600.0, help="scan rate (default 600, the device's)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="uniform range noise, mm (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clock-start-us", type=int, default=U32 - 30_000_000,
                   help="device clock (u32 us) at the first scan (default: wraps 30 s after start)")
    p.add_argument("--counter-start", type=int, default=U16 - 3000,
                   help="scan and telegram counter (u16) at the first scan (default: wraps 5 s after start)")
    p.add_argument("--dialect", choices=("A", "B"), default="B", help="B (default) or A: factory CoLa-A")
    p.add_argument("--send-log", metavar="FILE", default=None,
                   help="append one JSON line per scan telegram sent: scan_counter, time_since_startup_us, "
                        "measured_s and sent_s (host wall clock, s), true_us")
    p.add_argument("--nozzle", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="put the ladle nozzle in the scene: the centre of its bottom face, base frame, mm "
                        "(a vertical cylinder hanging from a plate; default: no nozzle)")
    p.add_argument("--nozzle-diameter-mm", type=float, default=120.0, help="the nozzle's diameter, mm (default 120)")
    p.add_argument("--nozzle-length-mm", type=float, default=300.0,
                   help="from its bottom face up to the plate, mm (default 300)")
    p.add_argument("--clock-offset-ms", type=float, default=0.0,
                   help="hidden lag of each scan's first-shot stamp behind its true time, ms (default 0)")
    p.add_argument("--clock-jitter-us", type=float, default=0.0,
                   help="sd of the per-scan stamp jitter, us (default 0)")


def serve(a, out=sys.stdout) -> int:
    """Run the fake until SIGTERM or SIGINT; prints the addresses, then ``ready``. Options the
    fake refuses: one line on stderr naming what, exit status 2."""
    try:
        nozzle = None
        if a.nozzle is not None:
            from cellcal.geometry import make_T
            from cellcal.sim import PAPER_T_TOOL_LIDAR
            from cellcal.simsweep import NozzleScene

            nozzle = NozzleScene(make_T(np.eye(3), np.array(a.nozzle)), a.nozzle_diameter_mm, a.nozzle_length_mm,
                                 PAPER_T_TOOL_LIDAR)
        fake = FakeLMS4121R(a.host, a.port, control_port=None if a.control_port < 0 else a.control_port,
                            rate_hz=a.rate_hz, noise_mm=a.noise_mm, seed=a.seed, dialect=a.dialect,
                            clock_start_us=a.clock_start_us, counter_start=a.counter_start, send_log=a.send_log,
                            nozzle=nozzle, clock_offset_s=a.clock_offset_ms * 1e-3,
                            clock_jitter_s=a.clock_jitter_us * 1e-6)
    except ValueError as e:  # cellcal's CalibrationError too
        print(e, file=sys.stderr)  # it names the option's value: "fake scanner: ..." or "nozzle scene: ..."
        return 2

    def line(f) -> str:
        ctl = f.control_address
        return f"scanner {f.address[0]}:{f.address[1]} control " + (f"{ctl[0]}:{ctl[1]}" if ctl else "none")

    return run_until_signalled(fake, line, out)


def main(argv: list[str] | None = None) -> int:
    return serve(build_arg_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
