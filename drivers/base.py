"""The device interfaces the service uses (docs/DESIGN.md, "Devices"): :class:`Scanner` and
:class:`Robot` (with :class:`RobotState`, :class:`StampedPose`).

A scanner driver delivers :class:`StampedScan` objects: a cellcal Scan plus its host time stamp
(mapped from the device clock by cellcal.timesync) and the device's raw stamps and counters.
Streaming scans go through a :class:`ScanBuffer`: bounded, so a slow consumer gets the latest
scans and a count of what it missed, never a stale backlog.

States: ``disconnected`` -> ``connected`` (read only: info, poll) -> ``streaming`` (subscribed
to the scan stream); ``recovering`` while a lost or stalled link is being restored (then back to
the state it had, or ``disconnected`` when it could not be). A scanner has no motion, so there
is no ``armed`` state here.

Time stamps are true or the scan is not delivered: a driver drops (and counts in its
``scans_unstamped``) every scan it cannot stamp with confidence.
"""

from __future__ import annotations

import abc
import enum
import math
import threading
from collections import deque
from dataclasses import dataclass, field

from cellcal.scan import Scan
from drivers.errors import DriverTimeout

__all__ = ["ScanBatch", "ScanBuffer", "Scanner", "ScannerInfo", "ScannerState", "StampedScan", "scan_record",
           "RECORD_DEVICE_FIELDS"]


class ScannerState(str, enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    STREAMING = "streaming"
    RECOVERING = "recovering"


@dataclass(frozen=True)
class ScannerInfo:
    """What the device says it is: ``firmware`` version, ``identity`` (type and its version),
    ``serial`` number, and any further device-specific fields in ``extra``."""

    firmware: str
    identity: str
    serial: str
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class StampedScan:
    """One scan with its times.

    ``scan``: the cellcal Scan (lidar frame, mm, rad). ``scan_stamp_s``: host wall-clock time of
    the scan's first shot, s (the device stamp mapped by cellcal.timesync). ``receive_stamp_s``:
    host wall-clock time the telegram arrived, s. Raw device values: ``time_since_startup_us``
    (u32 device clock at the first shot), ``time_of_transmission_us`` (u32), ``scan_counter`` and
    ``telegram_counter`` (u16, they wrap), ``serial`` (device serial number), ``device_status``.
    ``stamp_source``: how the arrival was timed: ``"kernel"`` (the socket's kernel receive stamp),
    ``"read"`` (when the driver read the bytes), ``"sim"`` (a simulated device, stamped exactly:
    drivers/sim/inprocess.py), ``""`` unknown. ``support_age_s``: device time
    between this scan and the latest arrival that supported the clock map (s): a stamp is off by
    at most the drift bound times twice this, beyond the smallest transport delay.
    """

    scan: Scan
    scan_stamp_s: float
    receive_stamp_s: float
    scan_counter: int
    telegram_counter: int
    time_since_startup_us: int
    time_of_transmission_us: int
    serial: int = 0
    device_status: int = 0
    stamp_source: str = ""
    support_age_s: float | None = None

    def to_record(self, with_scan: bool = True) -> dict:
        """The scan's :func:`scan_record` as `cellcal scanner capture` writes it, with the host
        stamps (wall clock, s) ``scan_stamp_s``, ``receive_stamp_s`` and ``stamp`` {"source",
        "support_age_s"}; ``with_scan=False`` leaves "scan" out (the timing only)."""
        s = self.scan
        return scan_record(
            math.degrees(s.start_angle_rad), math.degrees(s.step_rad), s.ranges_mm, s.rssi,
            {"scan_counter": self.scan_counter, "telegram_counter": self.telegram_counter,
             "time_since_startup_us": self.time_since_startup_us,
             "time_of_transmission_us": self.time_of_transmission_us, "serial": self.serial},
            scan_stamp_s=self.scan_stamp_s, receive_stamp_s=self.receive_stamp_s,
            stamp={"source": self.stamp_source, "support_age_s": self.support_age_s}, with_scan=with_scan)


#: The device values a scan record carries, in its "device" object.
RECORD_DEVICE_FIELDS = ("scan_counter", "telegram_counter", "time_since_startup_us", "time_of_transmission_us", "serial")


def scan_record(start_angle_deg: float, step_deg: float, ranges_mm, rssi, device: dict, *,
                with_scan: bool = True, **stamps) -> dict:
    """The JSON object of one scan, as `cellcal scanner capture` and `decode` write it:
    ``{"scan": {start_angle_deg, step_deg, ranges_mm, rssi}, **stamps, "device": {...}}``.

    Beam i is at start_angle_deg + i * step_deg (deg, the device's own angles); ``ranges_mm``
    (N,) mm, 0 for no return; ``rssi`` (N,) or None; ``device``: the raw values of
    :data:`RECORD_DEVICE_FIELDS` (u32 us stamps, u16 counters, serial); ``stamps``: the
    record's time keys in order (host wall clock, s, or None where unknown).
    ``with_scan=False`` leaves "scan" out."""
    rec = {"scan": {
        "start_angle_deg": start_angle_deg,
        "step_deg": step_deg,
        "ranges_mm": ranges_mm.tolist(),
        "rssi": None if rssi is None else rssi.tolist(),
    }} if with_scan else {}
    return rec | stamps | {"device": {k: device[k] for k in RECORD_DEVICE_FIELDS}}


@dataclass(frozen=True)
class ScanBatch:
    """Scans taken from a buffer, oldest first, and how many arrived since the previous take
    but were pushed out of the full buffer before anyone took them (``dropped``)."""

    scans: list
    dropped: int


class ScanBuffer:
    """A bounded, thread-safe FIFO of the latest ``capacity`` items (one producer thread, any
    consumers). When full, the oldest item is discarded and counted in ``dropped``.
    :meth:`interrupt` makes waiting and later :meth:`get` calls on an empty buffer raise at once
    (a lost link), until :meth:`resume`."""

    def __init__(self, capacity: int = 1024):
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"ScanBuffer: capacity {capacity} must be an integer >= 1")
        self.capacity = int(capacity)
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._dropped_since_take = 0
        self.dropped_total = 0
        self.put_total = 0
        self._interrupt: BaseException | None = None

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, item) -> None:
        with self._cond:
            if len(self._items) >= self.capacity:
                self._items.popleft()
                self._dropped_since_take += 1
                self.dropped_total += 1
            self._items.append(item)
            self.put_total += 1
            self._cond.notify_all()

    def take(self, max_items: int | None = None) -> ScanBatch:
        """Every buffered item (or the newest ``max_items``, counting the older ones as dropped),
        without blocking."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            dropped = self._dropped_since_take
            if max_items is not None and len(items) > max_items:
                cut = len(items) - max(0, int(max_items))
                dropped += cut
                self.dropped_total += cut
                items = items[cut:]
            self._dropped_since_take = 0
            return ScanBatch(items, dropped)

    def get(self, timeout_s: float):
        """The oldest buffered item, waiting at most ``timeout_s``; DriverTimeout if none came,
        the :meth:`interrupt` exception if the buffer is empty and interrupted."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._interrupt is not None, timeout=timeout_s):
                raise DriverTimeout(f"no scan arrived within {timeout_s:g} s")
            if self._items:
                return self._items.popleft()
            raise self._interrupt

    def interrupt(self, exc: BaseException) -> None:
        """Wake every waiting :meth:`get`; while the buffer is empty, get raises ``exc``."""
        with self._cond:
            self._interrupt = exc
            self._cond.notify_all()

    def resume(self) -> None:
        """Undo :meth:`interrupt`: get waits for items again."""
        with self._cond:
            self._interrupt = None

    @property
    def interrupted(self) -> BaseException | None:
        return self._interrupt

    def clear(self) -> None:
        with self._cond:
            self._items.clear()


class Scanner(abc.ABC):
    """A 2D scanner as the service uses it. Every blocking call takes a finite timeout and raises
    DriverTimeout when it runs out; failures raise the drivers.errors tree. ``close`` is safe to
    call twice; the scanner is a context manager (connects on enter, closes on exit)."""

    @property
    @abc.abstractmethod
    def state(self) -> ScannerState:
        """disconnected, connected, streaming, or recovering (a lost link being restored)."""

    @abc.abstractmethod
    def connect(self, timeout_s: float | None = None) -> None:
        """Open the link, log in and read the device's identity (state -> connected)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop streaming if needed and close the link (state -> disconnected). Idempotent."""

    @abc.abstractmethod
    def info(self) -> ScannerInfo:
        """Firmware, identity and serial number."""

    @abc.abstractmethod
    def start(self, timeout_s: float | None = None) -> None:
        """Configure the scan output, start measuring and subscribe to the stream (-> streaming)."""

    @abc.abstractmethod
    def stop(self, timeout_s: float | None = None) -> None:
        """Unsubscribe from the stream (-> connected). Buffered scans stay readable."""

    @abc.abstractmethod
    def latest(self, max_scans: int | None = None) -> ScanBatch:
        """The streamed scans buffered since the last call (oldest first) and how many were
        dropped because the buffer was full. Never blocks. With nothing buffered while the link
        is down or being recovered: DriverConnectionError."""

    @abc.abstractmethod
    def next_scan(self, timeout_s: float) -> StampedScan:
        """The oldest buffered streamed scan, waiting up to ``timeout_s``. DriverTimeout means
        only "the link is fine, no scan yet"; a link that is down, being recovered, or silent for
        the driver's stream timeout while streaming raises DriverConnectionError (at once, also
        for a call already waiting)."""

    @abc.abstractmethod
    def device_time_at(self, wall_s: float) -> int:
        """The device clock's raw reading (the clock of ``StampedScan.time_since_startup_us``, u32
        us for the SICK) at host wall time ``wall_s`` (s), through the driver's current clock map;
        DeviceStateError while the map is not ready (no confident stamps yet)."""

    @abc.abstractmethod
    def poll(self, timeout_s: float | None = None) -> StampedScan:
        """Ask the device for one scan and return it (needs connected, works while streaming)."""

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- robots ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotState:
    """What a robot controller reports: connected, armed (motion allowed), moving, fault (a
    message, or None), and the controller's own mode word (e.g. ABB "AUTO", UR "RUNNING")."""

    connected: bool
    armed: bool
    moving: bool
    fault: str | None = None
    mode: str = ""


@dataclass(frozen=True, eq=False)
class StampedPose:
    """T_base_tool: (4, 4) flange (or configured TCP) pose in the base frame, mm; host_stamp_s:
    host wall clock when it was read; controller_stamp_s: the controller's own time, where it has
    one (raw); measured_stamp_s: that controller time mapped onto the host wall clock by
    cellcal.timesync (drivers.clock.ControllerClock), i.e. when the controller measured the
    pose, free of the network's delay; None where the stream has no controller clock."""

    T_base_tool: object
    host_stamp_s: float
    controller_stamp_s: float | None = None
    measured_stamp_s: float | None = None


class Robot(abc.ABC):
    """A robot as the service uses it, whatever the brand.

    ``move_to`` is the only way to move: it refuses, before anything moves, a robot that is not
    armed and a target outside the configured limits (cellcal.limits.MotionLimits, through
    drivers.limits.check_move), then hands the move to the brand's ``_move_to``. ``close`` is
    safe to call twice; the robot is a context manager.
    """

    def __init__(self, limits, stream_capacity: int = 4096):
        self.limits = limits
        #: The pose stream: StampedPose objects, oldest first (see start_stream).
        self.poses = ScanBuffer(stream_capacity)

    @abc.abstractmethod
    def connect(self, timeout_s: float | None = None) -> None:
        """Open the links to the controller (state -> connected, not armed)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop any motion and close the links. Idempotent."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """The controller's state now."""

    @abc.abstractmethod
    def pose(self, timeout_s: float | None = None) -> StampedPose:
        """The current flange pose; raises rather than return a stale one."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop motion now."""

    def arm(self) -> RobotState:
        """Make the robot ready to move where the controller allows it remotely (ABB: motors on
        and the CellCal program started, in AUTO; UR: power on, brakes released). Brands that
        cannot raise DeviceStateError: arm it at the pendant."""
        from drivers.errors import DeviceStateError

        raise DeviceStateError(f"{type(self).__name__} cannot be armed remotely: arm it at the pendant")

    @abc.abstractmethod
    def start_stream(self, timeout_s: float | None = None) -> None:
        """Start the pose stream at the controller's rate (ABB: EGM, UR: RTDE): every new pose
        goes into :attr:`poses` (a ScanBuffer of StampedPose) until :meth:`stop_stream`."""

    @abc.abstractmethod
    def stop_stream(self) -> None:
        """Stop the pose stream. Idempotent; buffered poses stay readable."""

    @abc.abstractmethod
    def _move_to(self, T_base_tool, speed_mm_s: float, timeout_s: float) -> StampedPose:
        """Brand-specific stop-and-go move; returns the settled pose."""

    def move_to(self, T_base_tool, speed_mm_s: float, timeout_s: float) -> StampedPose:
        """Move to T_base_tool (4, 4, mm) at speed_mm_s and return the settled pose.

        Raises drivers.errors.MotionRefused (nothing moved) if the robot is not armed or the
        target breaks a limit, DriverTimeout if it does not settle within timeout_s."""
        from drivers.errors import MotionRefused
        from drivers.limits import check_move

        if not (timeout_s and timeout_s > 0):
            raise MotionRefused(f"move refused: timeout {timeout_s!r} s must be a positive number")
        st = self.state()
        if not st.connected or not st.armed:
            raise MotionRefused(
                "move refused: the robot is not " + ("connected" if not st.connected else "armed (motion not enabled)")
            )
        if st.fault:
            raise MotionRefused(f"move refused: the controller reports a fault: {st.fault}")
        check_move(self.limits, T_base_tool, speed_mm_s)
        return self._move_to(T_base_tool, speed_mm_s, timeout_s)

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()
