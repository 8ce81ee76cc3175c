"""The SICK LMS4000 family (LMS4121R) over TCP and CoLa-B: the Scanner the service uses.

Dialogue (docs/protocols/sick.md 5.1): probe the dialect with ``sRN SCdevicestate``; if only
CoLa-A (ASCII) answers, log in and send ``sWN EIHstCola 1`` in ASCII, then reconnect in CoLa-B
(or fail clearly with ``switch_dialect=False``); log in (``sMN SetAccessMode`` level 3); read
``FirmwareVersion``, ``DeviceIdent`` and ``SerialNumber``. :meth:`SickLMS4000.start` writes
``LMPoutputRange`` and ``LMDscandatacfg``, sends ``LMCstartmeas`` and ``Run`` and subscribes
(``sEN LMDscandata 1``). A reader thread keeps the socket drained (600 scans/s, 2 MB/s): it only
deframes and stamps (the stamps are read at fixed offsets) and puts each scan telegram, stamped
and still encoded, into a bounded :class:`~drivers.base.ScanBuffer`, so it keeps up at line rate
on a busy host; ``next_scan`` and ``latest`` decode what they take (a telegram that does not
decode as a scan is skipped and counted in ``bad_frames``). Replies to requests go to the
waiting caller, matched by kind and name (scans interleave with replies).

Time: each scan's ``time_of_transmission_us`` and its arrival time feed a
cellcal.timesync.ClockMap (lower envelope of the transport delay, bounded drift, u32 unwrap) on
the host's monotonic clock; the scan's first-shot stamp ``time_since_startup_us`` is mapped
through it and shifted to wall-clock time. The arrival is the kernel's receive stamp of the
socket (drivers/sick/transport.py), so a reader that is starved or paused reads late but stamps
true; where the kernel gives none, the time of a read that left nothing waiting on the socket
(a read with a backlog is late by an unknown amount and does not feed the map). A scan is
delivered only if its stamp can be trusted: the map has spanned ``min_span_s`` of device time
since the link (or the device clock) started, a supporting arrival lies within
``(max_stamp_error_s - support_s) / (2 * max_drift)`` of device time (10 s by default: 3 ms,
1 ms, 100 ppm), and the stamp is not later than the arrival. Every other scan is dropped and counted in ``scans_unstamped`` (by reason in
``unstamped_reasons``), never delivered with a guessed stamp.

A dropped link (reset, EOF, or no scan for ``stream_timeout_s`` while streaming) is recovered
by the reader thread: reconnect, log in, reconfigure and resubscribe, retrying for up to
``reconnect_timeout_s``; meanwhile the state is ``recovering`` and ``next_scan``/``latest`` raise
DriverConnectionError once the buffer is empty. Errors belong to the drivers.errors tree,
chaining their cause.
"""

from __future__ import annotations

import queue
import struct
import threading
import time

from cellcal.scanner_model import LMS4121R_FAN
from cellcal.timesync import ClockMap
from drivers.base import (
    ScanBatch,
    ScanBuffer,
    Scanner,
    ScannerInfo,
    ScannerState,
    StampedScan,
)
from drivers.errors import (
    DeviceStateError,
    DriverConnectionError,
    DriverError,
    DriverTimeout,
    ProtocolError,
)
from drivers.sick.codec import (
    STX,
    FrameDecoder,
    OutputRange,
    ScanData,
    ScanDataConfig,
    Telegram,
    access_mode_args,
    check_reply,
    decode_flexstring,
    decode_scandata,
    decode_telegram,
    encode_output_range,
    encode_telegram,
    is_reply_to,
)
from drivers.sick.transport import Received, Transport

__all__ = ["DEFAULT_OUTPUT_RANGE", "SickLMS4000"]

# The whole 55..125 deg fan at 1/12 deg (cellcal/scanner_model.py).
DEFAULT_OUTPUT_RANGE = OutputRange(LMS4121R_FAN.step, LMS4121R_FAN.start_angle, LMS4121R_FAN.stop_angle)

_ASCII_PROBE = b"\x02sRN SCdevicestate\x03"
# The stamps of a scan telegram, read without decoding it (docs/protocols/sick.md 6: frame offsets 38 and 42,
# i.e. payload offsets 30 and 34 behind the 8-byte frame header).
_SCAN_PREFIX = b"sSN LMDscandata "
_SCAN_TIMES = struct.Struct(">II")  # time since start-up (first shot), time of transmission; us
_SCAN_TIMES_AT = 38 - 8
_SCAN_HEAD_END = _SCAN_TIMES_AT + _SCAN_TIMES.size


class SickLMS4000(Scanner):
    """An LMS4000-family scanner at ``host``:``port`` (2112, CoLa-B).

    ``timeout_s``: default reply timeout of every request; ``connect_timeout_s``: TCP connect;
    ``probe_timeout_s``: how long the dialect probe waits for an answer in each dialect.
    ``user_level`` / ``password_hash``: the login (3 = authorised client, its known hash).
    ``output_range`` / ``scan_config``: written by :meth:`start` (default: the whole fan; DIST1,
    RSSI1 and the time block, every scan). ``buffer_size``: streamed scans
    kept for the consumer (1024 = 1.7 s at 600 Hz). ``reconnect``: recover a dropped link while
    connected. ``stream_timeout_s``: no scan for this long while streaming counts as a dropped link.
    ``kernel_stamps``: time arrivals by the socket's kernel receive stamps where available (else
    by clean reads only). ``max_stamp_error_s``: the error a delivered stamp may carry beyond the
    link's smallest delay: the map's ``support_s`` plus twice its drift bound times the age of
    its support (module docstring). ``clock``: the ClockMap
    to use (default ClockMap(): 100 ppm drift bound, 2 s span before the first stamp).
    """

    def __init__(self, host: str, port: int = 2112, *, timeout_s: float = 5.0, connect_timeout_s: float = 3.0,
                 probe_timeout_s: float = 1.0, user_level: int = 3, password_hash: int | None = None,
                 output_range: OutputRange = DEFAULT_OUTPUT_RANGE, scan_config: ScanDataConfig | None = None,
                 buffer_size: int = 1024, reconnect: bool = True, reconnect_timeout_s: float = 10.0,
                 stream_timeout_s: float = 2.0, switch_dialect: bool = True, kernel_stamps: bool = True,
                 max_stamp_error_s: float = 3e-3, clock: ClockMap | None = None):
        for name, v in (("timeout_s", timeout_s), ("connect_timeout_s", connect_timeout_s),
                        ("probe_timeout_s", probe_timeout_s), ("reconnect_timeout_s", reconnect_timeout_s),
                        ("stream_timeout_s", stream_timeout_s), ("max_stamp_error_s", max_stamp_error_s)):
            if not (0 < v < float("inf")):
                raise ValueError(f"SickLMS4000: {name} {v} must be a finite number of seconds > 0")
        self.host = host
        self.port = int(port)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.probe_timeout_s = float(probe_timeout_s)
        self._login_args = access_mode_args(user_level, password_hash)
        self.output_range = output_range
        self.scan_config = ScanDataConfig() if scan_config is None else scan_config
        self.reconnect = bool(reconnect)
        self.reconnect_timeout_s = float(reconnect_timeout_s)
        self.stream_timeout_s = float(stream_timeout_s)
        self.switch_dialect = bool(switch_dialect)
        self._buffer = ScanBuffer(buffer_size)
        self._clock = ClockMap() if clock is None else clock
        self.kernel_stamps = bool(kernel_stamps)
        self.max_stamp_error_s = float(max_stamp_error_s)
        # How far (device s) a stamp may lie from the map's latest support: support + 2 * drift * age <= error.
        slack = self.max_stamp_error_s - self._clock.support_s
        if slack <= 0:
            raise ValueError(f"SickLMS4000: max_stamp_error_s {max_stamp_error_s} must exceed the clock map's "
                             f"support_s {self._clock.support_s}")
        self.max_support_age_s = slack / (2e-6 * self._clock.max_drift_ppm)
        self._clock_lock = threading.Lock()
        self._wall_minus_mono = time.time() - time.monotonic()
        self._transport: Transport | None = None
        self._decoder = FrameDecoder()
        self._replies: queue.Queue = queue.Queue()
        self._request_lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._closing = threading.Event()
        self._state = ScannerState.DISCONNECTED
        self._want_stream = False
        self._info: ScannerInfo | None = None
        self._link_error: DriverError | None = None
        self._last_scan_mono = 0.0
        # Figures for monitoring and tests.
        self.link_drops = 0
        self.reconnects = 0
        self.scans_received = 0
        self.bad_frames = 0
        #: Scans received but not delivered because they could not be stamped with confidence.
        self.scans_unstamped = 0
        #: Reads that left bytes waiting on the socket: the reader was behind the stream.
        self.backlog_reads = 0
        self.unstamped_reasons: dict[str, int] = {}
        #: How arrivals were timed while the last link was up: "kernel" or "read".
        self.stamp_source = ""

    # ------------------------------------------------------------------ Scanner interface

    @property
    def state(self) -> ScannerState:
        return self._state

    @property
    def where(self) -> str:
        return f"LMS4000 at {self.host}:{self.port}"

    def connect(self, timeout_s: float | None = None) -> None:
        if self._state is not ScannerState.DISCONNECTED:
            return
        self._closing.clear()
        self._link_error = None
        self._buffer.resume()
        self._open_session(timeout_s)
        self._state = ScannerState.CONNECTED
        self._reader = threading.Thread(target=self._read_loop, name=f"lms4000-reader-{self.port}", daemon=True)
        self._reader.start()

    def close(self) -> None:
        if self._closing.is_set() and self._state is ScannerState.DISCONNECTED:
            return
        if self._state is ScannerState.STREAMING:
            try:
                self._request(Telegram("sEN", "LMDscandata", b"\x00"), 0.5)
            except DriverError:
                pass  # closing anyway; the device stops sending when the link goes
        self._closing.set()
        self._want_stream = False
        t = self._transport
        if t is not None:
            t.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=2.0)
        self._reader = None
        self._state = ScannerState.DISCONNECTED
        self._buffer.resume()

    def info(self) -> ScannerInfo:
        if self._info is None:
            raise DeviceStateError(f"{self.where}: not connected")
        return self._info

    def start(self, timeout_s: float | None = None) -> None:
        self._require_connected("start")
        self._configure_and_subscribe(timeout_s)
        self._want_stream = True
        self._last_scan_mono = time.monotonic()
        self._state = ScannerState.STREAMING

    def stop(self, timeout_s: float | None = None) -> None:
        self._want_stream = False  # also for a link being recovered: it comes back unsubscribed
        self._require_connected("stop")
        self._request(Telegram("sEN", "LMDscandata", b"\x00"), timeout_s)
        self._state = ScannerState.CONNECTED

    def latest(self, max_scans: int | None = None) -> ScanBatch:
        batch = self._buffer.take(max_scans)
        if not batch.scans:
            down = self._down_error()
            if down is not None:
                raise down
        scans = [s for s in map(self._decode, batch.scans) if s is not None]
        return ScanBatch(scans, batch.dropped)

    def next_scan(self, timeout_s: float) -> StampedScan:
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                s = self._decode(self._buffer.get(max(0.0, deadline - time.monotonic())))
                if s is not None:
                    return s
        except DriverConnectionError as e:
            raise (self._down_error() or DriverConnectionError(f"{self.where}: {e}")) from e
        except DriverTimeout as e:
            down = self._down_error()
            if down is not None:
                raise down from e
            unstamped = f", {self.scans_unstamped} dropped so far as unstamped {self.unstamped_reasons}" \
                if self.scans_unstamped else ""
            raise DriverTimeout(f"{self.where}: no scan within {timeout_s:g} s (state {self._state.value}{unstamped})") from e

    def device_time_at(self, wall_s: float) -> int:
        with self._clock_lock:
            if not self._clock.ready:
                raise DeviceStateError(f"{self.where}: the device clock map is not ready (it needs "
                                       f"{self._clock.min_span_s:g} s of scans since the stream or the device clock started)")
            return self._clock.to_device(float(wall_s) - self._wall_minus_mono)

    def _down_error(self) -> DriverConnectionError | None:
        """The error for a consumer while the link is down or being recovered, else None."""
        if self._link_error is not None:
            err = DriverConnectionError(f"{self.where}: the link is down: {self._link_error}")
            err.__cause__ = self._link_error
            return err
        cause = self._buffer.interrupted
        if self._state is ScannerState.RECOVERING or cause is not None:
            err = DriverConnectionError(f"{self.where}: the link is being recovered: {cause}")
            err.__cause__ = cause
            return err
        return None

    def poll(self, timeout_s: float | None = None) -> StampedScan:
        """Ask for one scan. Its stamp comes from the clock map when that is confident, else from
        the round trip (the device answered between sending and arrival: error <= half of it);
        a poll whose round trip is too long for ``max_stamp_error_s`` is asked again until the
        timeout (DriverTimeout)."""
        self._require_connected("poll")
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + timeout
        tries = 0
        while True:
            sent_mono = time.monotonic()
            reply, rcv = self._request(Telegram("sRN", "LMDscandata"), max(1e-3, deadline - sent_mono), with_stamp=True)
            tries += 1
            try:
                sd = decode_scandata(reply.args)
            except ProtocolError as e:
                raise ProtocolError(f"{self.where}: sRA LMDscandata: {e}") from e
            stamped = self._stamp(sd, rcv)
            if stamped is None:
                rtt = rcv.arrival_mono - sent_mono
                if 0.5 * rtt <= self.max_stamp_error_s:
                    tx_mono = sent_mono + 0.5 * rtt
                    scan_mono = tx_mono - ((sd.time_of_transmission_us - sd.time_since_startup_us) % (1 << 32)) * 1e-6
                    stamped = self._stamped(sd, scan_mono, rcv, None)
            if stamped is not None:
                return stamped
            if time.monotonic() >= deadline:
                raise DriverTimeout(f"{self.where}: sRN LMDscandata: no poll of {tries} answered within a round trip of "
                                    f"{2e3 * self.max_stamp_error_s:g} ms while the clock map is not confident, "
                                    f"within {timeout:g} s: no stamp to trust")

    def request(self, kind: str, name: str, args: bytes = b"", timeout_s: float | None = None) -> Telegram:
        """Send one SOPAS request (e.g. ``request("sRN", "LocationName")``) and return its checked
        reply; SopasError if the device answers sFA."""
        self._require_connected(f"{kind} {name}")
        return self._request(Telegram(kind, name, bytes(args)), timeout_s)

    @property
    def dropped_total(self) -> int:
        """Streamed scans pushed out of the full buffer before the consumer took them."""
        return self._buffer.dropped_total

    @property
    def link_error(self) -> DriverError | None:
        """The error the link failed with for good (recovery gave up), None while it is up or recovering."""
        return self._link_error

    @property
    def clock(self) -> ClockMap:
        return self._clock

    # ------------------------------------------------------------------ session setup

    def _require_connected(self, what: str) -> None:
        if self._link_error is not None:
            raise DriverConnectionError(f"{self.where}: {what}: the link is down") from self._link_error
        if self._state is ScannerState.DISCONNECTED:
            raise DeviceStateError(f"{self.where}: {what}: not connected (call connect first)")
        if self._state is ScannerState.RECOVERING and threading.current_thread() is not self._reader:
            raise DriverConnectionError(f"{self.where}: {what}: the link is being recovered")

    def _open_session(self, timeout_s: float | None) -> None:
        """Connect, settle the dialect, log in and read the identity (in the calling thread)."""
        for attempt in range(2):
            self._open_transport()
            try:
                dialect = self._probe_dialect()
                if dialect == "B":
                    break
                if not self.switch_dialect or attempt:
                    raise ProtocolError(
                        f"{self.where}: the device speaks CoLa-A (ASCII); set it to CoLa-B "
                        f"(sWN EIHstCola 1) or allow switch_dialect"
                    )
                self._switch_to_binary()
            except BaseException:
                self._close_transport()
                raise
            self._close_transport()  # the device answers CoLa-B on a new connection
        try:
            self._login(timeout_s)
            self._info = self._read_info(timeout_s)
        except BaseException:
            self._close_transport()
            raise

    def _open_transport(self) -> None:
        t = Transport(self.host, self.port, kernel_stamps=self.kernel_stamps)
        t.open(self.connect_timeout_s)
        self._transport = t
        self.stamp_source = "kernel" if t.kernel_stamps else "read"
        self._decoder = FrameDecoder()
        while not self._replies.empty():
            self._replies.get_nowait()

    def _close_transport(self) -> None:
        t, self._transport = self._transport, None
        if t is not None:
            t.close()

    def _probe_dialect(self) -> str:
        """"B" if ``sRN SCdevicestate`` is answered in CoLa-B, "A" if only the ASCII probe is."""
        t = self._transport
        t.send(encode_telegram(Telegram("sRN", "SCdevicestate")), self.timeout_s)
        got = self._raw_answer(self.probe_timeout_s)
        if got.startswith(STX):
            try:
                self._await_reply(Telegram("sRN", "SCdevicestate"), self.timeout_s, first=got)
            except ProtocolError:
                pass  # the answer (say sFA) is CoLa-B all the same
            return "B"
        if not got:
            t.send(_ASCII_PROBE, self.timeout_s)
            got = self._raw_answer(self.probe_timeout_s)
        if got.startswith(b"\x02s"):
            return "A"
        if not got:
            raise DriverTimeout(f"{self.where}: no answer to the dialect probe (sRN SCdevicestate) in CoLa-B or CoLa-A "
                                f"within {2 * self.probe_timeout_s:g} s")
        raise ProtocolError(f"{self.where}: the answer to the dialect probe is neither CoLa-B nor CoLa-A: {got[:16].hex(' ')}")

    def _raw_answer(self, timeout_s: float) -> bytes:
        """The first bytes the device sends within ``timeout_s`` (b"" if none)."""
        deadline = time.monotonic() + timeout_s
        got = b""
        while time.monotonic() < deadline and len(got) < 4:
            try:
                got += self._transport.recv(max(1e-3, deadline - time.monotonic()))
            except DriverTimeout:
                break
        return got

    def _switch_to_binary(self) -> None:
        """Log in and send ``sWN EIHstCola 1`` in CoLa-A (docs/protocols/sick.md 4, "Dialect switch")."""
        level, pw = self._login_args[0], self._login_args[1:].hex().upper()
        for text, expect in ((f"sMN SetAccessMode {level} {pw}", b"sAN SetAccessMode 1"),
                             ("sWN EIHstCola 1", b"sWA EIHstCola")):
            self._transport.send(b"\x02" + text.encode("ascii") + b"\x03", self.timeout_s)
            got = self._raw_answer(self.timeout_s)
            if not got.startswith(b"\x02" + expect):
                raise ProtocolError(f"{self.where}: CoLa-A {text.split()[1]}: answered {got[:40]!r}, expected {expect!r}")

    def _login(self, timeout_s: float | None) -> None:
        self._request(Telegram("sMN", "SetAccessMode", self._login_args), timeout_s)

    def _read_info(self, timeout_s: float | None) -> ScannerInfo:
        firmware = self._read_string("FirmwareVersion", timeout_s)
        ident = self._request(Telegram("sRN", "DeviceIdent"), timeout_s).args
        try:
            name, off = decode_flexstring(ident)
            version, _ = decode_flexstring(ident, off) if off < len(ident) else ("", off)
        except ProtocolError as e:
            raise ProtocolError(f"{self.where}: sRA DeviceIdent: {e}") from e
        serial = self._read_string("SerialNumber", timeout_s)
        identity = f"{name.strip()} {version.strip()}".strip()
        return ScannerInfo(firmware=firmware.strip(), identity=identity, serial=serial.strip(),
                           extra={"device_type": name.strip(), "host": self.host, "port": self.port, "dialect": "CoLa-B"})

    def _read_string(self, name: str, timeout_s: float | None) -> str:
        reply = self._request(Telegram("sRN", name), timeout_s)
        try:
            return decode_flexstring(reply.args)[0]
        except ProtocolError as e:
            raise ProtocolError(f"{self.where}: sRA {name}: {e}") from e

    def _configure_and_subscribe(self, timeout_s: float | None) -> None:
        self._configure(timeout_s)
        self._subscribe(timeout_s)

    def _configure(self, timeout_s: float | None) -> None:
        # Run (log off) ends the previous configuration session, so log in again first.
        self._login(timeout_s)
        self._request(Telegram("sWN", "LMPoutputRange", encode_output_range([self.output_range])), timeout_s)
        self._request(Telegram("sWN", "LMDscandatacfg", self.scan_config.encode()), timeout_s)
        self._request(Telegram("sMN", "LMCstartmeas"), timeout_s)
        self._request(Telegram("sMN", "Run"), timeout_s)

    def _subscribe(self, timeout_s: float | None) -> None:
        self._request(Telegram("sEN", "LMDscandata", b"\x01"), timeout_s)

    # ------------------------------------------------------------------ requests

    def _request(self, req: Telegram, timeout_s: float | None, with_stamp: bool = False):
        """Send ``req`` and return its checked reply (and its receive time if ``with_stamp``).
        From the reader thread, or before it runs, the reply is read from the socket here;
        otherwise the reader hands it over."""
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        t = self._transport
        if t is None:
            raise DriverConnectionError(f"{self.where}: {req.kind} {req.name}: not connected") from self._link_error
        with self._request_lock:
            while not self._replies.empty():
                self._replies.get_nowait()  # answers to earlier requests that timed out
            t.send(encode_telegram(req), timeout)
            reply, rcv = self._await_reply(req, timeout)
        check_reply(req, reply)
        return (reply, rcv) if with_stamp else reply

    def _await_reply(self, req: Telegram, timeout_s: float, first: bytes = b"") -> tuple[Telegram, Received]:
        deadline = time.monotonic() + timeout_s
        direct = self._reader is None or self._reader is threading.current_thread()
        # bytes read by the dialect probe: their read time is no arrival time to trust
        pending = self._dispatch(Received(first, time.monotonic(), False, -1)) if first else []
        while True:
            for item in pending:
                if is_reply_to(req, item[0]):
                    return item
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriverTimeout(f"{self.where}: no reply to {req.kind} {req.name} within {timeout_s:g} s")
            if direct:
                pending = self._dispatch(self._recv_or_timeout(left, req))
            else:
                try:
                    pending = [self._replies.get(timeout=left)]
                except queue.Empty:
                    continue
                if pending[0][0] is None:  # the reader lost the link
                    raise DriverConnectionError(f"{self.where}: link lost waiting for the reply to {req.kind} {req.name}") \
                        from pending[0][1]

    def _recv_or_timeout(self, left: float, req: Telegram) -> Received:
        try:
            return self._transport.recv_stamped(left)
        except DriverTimeout as e:
            raise DriverTimeout(f"{self.where}: no reply to {req.kind} {req.name} within the timeout") from e

    # ------------------------------------------------------------------ reading

    def _dispatch(self, rcv: Received) -> list[tuple[Telegram, Received]]:
        """Deframe one read: scans are stamped and buffered undecoded (the reader keeps up at line
        rate; a consumer decodes what it takes, :meth:`_decode`), other telegrams are returned."""
        out = []
        before = self._decoder.skipped
        if rcv.waiting > 0:
            self.backlog_reads += 1
        for payload in self._decoder.feed(rcv.data):
            if payload.startswith(b"sSN "):
                if payload.startswith(_SCAN_PREFIX) and len(payload) >= _SCAN_HEAD_END:
                    self.scans_received += 1
                    self._last_scan_mono = max(self._last_scan_mono, rcv.arrival_mono)
                    tsu, tx = _SCAN_TIMES.unpack_from(payload, _SCAN_TIMES_AT)
                    stamp = self._clock_stamp(tsu, tx, rcv)
                    if stamp is not None:
                        self._buffer.put((payload, rcv, *stamp))
                elif payload.startswith(_SCAN_PREFIX):
                    self.bad_frames += 1  # too short to be a scan
                continue  # other events are not ours
            try:
                t = decode_telegram(payload)
            except ProtocolError:
                self.bad_frames += 1
                continue
            out.append((t, rcv))
        self.bad_frames += self._decoder.skipped - before
        return out

    def _decode(self, item) -> StampedScan | None:
        """A buffered (payload, arrival, scan_mono, support_age) as a StampedScan; None (counted
        in ``bad_frames``) if the telegram does not decode as a scan."""
        payload, rcv, scan_mono, age = item
        try:
            return self._stamped(decode_scandata(payload[len(_SCAN_PREFIX):]), scan_mono, rcv, age)
        except (ProtocolError, ValueError):
            # ValueError: a telegram that parses but cannot be a scan (e.g. a step of 0).
            self.bad_frames += 1
            return None

    def _stamp(self, sd: ScanData, rcv: Received) -> StampedScan | None:
        """The decoded scan with its mapped stamp, or None (counted) if it cannot be trusted."""
        stamp = self._clock_stamp(sd.time_since_startup_us, sd.time_of_transmission_us, rcv)
        return None if stamp is None else self._stamped(sd, stamp[0], rcv, stamp[1])

    def _clock_stamp(self, tsu: int, tx: int, rcv: Received) -> tuple[float, float] | None:
        """(host monotonic s of device stamp ``tsu``, support age s) through the clock map, fed
        first with (``tx``, arrival) if the arrival is tight; None, counted by reason, if the map
        cannot give a stamp to trust."""
        with self._clock_lock:
            cm = self._clock
            if rcv.clean:
                # The transmission stamp is the one closest to the host's receive time.
                cm.update(tx, rcv.arrival_mono)
            if not cm.ready:
                reason = "clock_not_ready"
            else:
                age = cm.support_age_s(tsu)
                scan_mono = cm.to_host(tsu)
                if age > self.max_support_age_s:
                    reason = "clock_support_stale"
                elif scan_mono > rcv.arrival_mono:
                    reason = "stamp_after_arrival"  # the device clock ran ahead of the map
                else:
                    return scan_mono, age
        self.scans_unstamped += 1
        self.unstamped_reasons[reason] = self.unstamped_reasons.get(reason, 0) + 1
        return None

    def _stamped(self, sd: ScanData, scan_mono: float, rcv: Received, support_age_s: float | None) -> StampedScan:
        w = self._wall_minus_mono
        return StampedScan(
            scan=sd.to_scan(), scan_stamp_s=scan_mono + w, receive_stamp_s=rcv.arrival_mono + w,
            scan_counter=sd.scan_counter, telegram_counter=sd.telegram_counter,
            time_since_startup_us=sd.time_since_startup_us, time_of_transmission_us=sd.time_of_transmission_us,
            serial=sd.serial_number, device_status=sd.device_status,
            stamp_source="kernel" if rcv.kernel else "read", support_age_s=support_age_s,
        )

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            try:
                t = self._transport
                if t is None:
                    raise DriverConnectionError(f"{self.where}: not connected")
                try:
                    rcv = t.recv_stamped(0.2)
                except DriverTimeout:
                    # nothing waiting on the socket either: the device (or the link) went silent
                    if self._want_stream and time.monotonic() - self._last_scan_mono > self.stream_timeout_s:
                        raise DriverConnectionError(
                            f"{self.where}: no scan for {self.stream_timeout_s:g} s while subscribed") from None
                    continue
                for item in self._dispatch(rcv):
                    self._replies.put(item)
            except DriverError as e:
                if self._closing.is_set():
                    return
                self._replies.put((None, e))
                if not self._recover(e):
                    return
            except Exception as e:
                # A bug must not leave a silent dead reader: the next call reports it.
                err = DriverError(f"{self.where}: the reader thread failed: {type(e).__name__}: {e}")
                err.__cause__ = e
                self._replies.put((None, err))
                self._close_transport()
                self._fail(err)
                return

    def _recover(self, cause: DriverError) -> bool:
        """Reconnect and restore the session (login, configuration, subscription)."""
        self.link_drops += 1
        self._close_transport()
        if not self.reconnect:
            self._fail(cause)
            return False
        self._state = ScannerState.RECOVERING
        self._buffer.interrupt(cause)
        deadline = time.monotonic() + self.reconnect_timeout_s
        delay, last = 0.05, cause
        while not self._closing.is_set() and time.monotonic() < deadline:
            try:
                self._open_session(None)
                if self._want_stream:
                    self._configure(None)
                    # Scans follow the subscription's reply in the same read: the link is up and
                    # streaming before they are buffered, so no scan is delivered while recovering.
                    self._last_scan_mono = time.monotonic()
                    self._state = ScannerState.STREAMING
                    self._buffer.resume()
                    self._subscribe(None)
                else:
                    self._state = ScannerState.CONNECTED
                    self._buffer.resume()
                self.reconnects += 1
                return True
            except DriverError as e:
                last = e
                self._state = ScannerState.RECOVERING
                self._buffer.interrupt(cause)
                self._close_transport()
                self._closing.wait(delay)
                delay = min(2 * delay, 1.0)
        if self._closing.is_set():
            return False
        err = DriverConnectionError(f"{self.where}: link lost and not restored within {self.reconnect_timeout_s:g} s: {last}")
        err.__cause__ = last
        self._fail(err)
        return False

    def _fail(self, err: DriverError) -> None:
        self._link_error = err if isinstance(err, DriverConnectionError) else DriverConnectionError(f"{self.where}: {err}")
        if self._link_error is not err:
            self._link_error.__cause__ = err
        self._want_stream = False
        self._state = ScannerState.DISCONNECTED
        self._buffer.interrupt(self._link_error)
