"""The simulated cell in-process: :class:`SimRobot` (a drivers.base.Robot) and :class:`SimScanner`
(a drivers.base.Scanner), registered as kind "sim" (drivers/registry.py), for tests and notebooks.
No sockets, no child processes; the protocol-level fakes (drivers/sim/abb.py, ur.py, scanner.py)
are what the brand drivers are tested against.

A robot and a scanner opened on the same ``address`` share one :class:`SimWorld`: the simulated
arm (drivers.sim.motion.SimMotion, the same arm the controller fakes move) and the cell it
looks at (cellcal.sim.SimCell), so each scan is ray-cast from the arm's true flange pose at
that scan's measuring time, moving or not. An empty address gives each driver a world of its own.

Faults are injected on the drivers, as the fakes' control ports do (drivers/sim/control.py):
``lose_link(seconds)`` (the device is gone: the move in progress ends with
DriverConnectionError, reads raise it, connect is refused until the time is up),
``stall(seconds)`` (the device goes quiet with the link up), and on the robot
``protective_stop()`` / ``clear_protective_stop()`` and ``disarm()`` (motors off at the pendant).

Time: one clock, ``clock`` (s, default time.monotonic; tests may pass a fake one), drives the
arm, the faults, the scan schedule and every stamp; host wall stamps are that clock plus the
wall offset read when the world was made. A simulated stamp is exact, so nothing is dropped as
unstamped (``scans_unstamped`` stays 0); scans the device measured but did not send (a stall, or
the producer thread more than ``MAX_LAG_S`` behind on a busy host) are counted in
``scans_missed``, so the scan counters' gaps always add up.

In a notebook::

    from cellcal.limits import MotionLimits
    from drivers import open_robot, open_scanner

    robot = open_robot("sim", "bench", MotionLimits([-3000] * 3, [3000] * 3, 1000.0))
    scanner = open_scanner("sim", "bench", noise_mm=2.0)
    with robot, scanner:
        scanner.start()
        T = robot.pose().T_base_tool.copy()
        T[0, 3] += 50.0
        robot.move_to(T, 500.0, timeout_s=10.0)
        scan = scanner.next_scan(1.0).scan  # the corner seen from the new pose
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from collections import OrderedDict

import numpy as np

from cellcal.geometry import rotation_error_deg, translation_error_mm
from cellcal.sim import SimCell, paper_cell, sample_tool_poses, simulate_scan
from drivers.base import (
    Robot,
    RobotState,
    ScanBatch,
    ScanBuffer,
    Scanner,
    ScannerInfo,
    ScannerState,
    StampedPose,
    StampedScan,
)
from drivers.errors import DeviceFault, DeviceStateError, DriverConnectionError, DriverTimeout
from drivers.sim.motion import MotionSettings, SimMotion

__all__ = ["SimRobot", "SimScanner", "SimWorld", "sim_world"]

U16 = 1 << 16
U32 = 1 << 32
#: Farther behind its schedule than this (s), the scanner's producer skips scans (counted).
MAX_LAG_S = 0.5
#: A settled move farther than this from its target was stopped on the way (mm, deg).
ARRIVAL_TOL_MM = 0.01
ARRIVAL_TOL_DEG = 0.001
#: The fast arm of the default world: moves of a few hundred mm take a fraction of a second.
FAST_ARM = MotionSettings(max_speed_mm_s=4000.0, accel_mm_s2=40000.0, rot_speed_rad_s=20.0, rot_accel_rad_s2=200.0)


class SimWorld:
    """One simulated cell: ``arm`` (SimMotion, flange pose T_base_tool (4, 4), base frame, mm)
    and ``cell`` (cellcal.sim.SimCell). ``T_home``: the arm's first pose (default: a view of the
    corner, from the simulator's pose sampler); ``motion``: the arm's dynamic limits (default
    :data:`FAST_ARM`); ``clock``: s, monotonic. Listeners added by :meth:`on_settled` get the
    final pose of every move."""

    def __init__(self, *, T_home=None, motion: MotionSettings | None = None, cell: SimCell | None = None,
                 clock=None):
        self.cell = paper_cell() if cell is None else cell
        self.clock = time.monotonic if clock is None else clock
        #: host wall time minus ``clock`` (s): stamps are on the wall clock
        self.wall_offset_s = time.time() - self.clock()
        if T_home is None:
            T_home = sample_tool_poses(self.cell, 1, np.random.default_rng(7))[0]
        self._listeners: list = []
        self.arm = SimMotion(np.array(T_home, dtype=float), FAST_ARM if motion is None else motion,
                             clock=self.clock, on_settled=self._settled)

    def on_settled(self, fn) -> None:
        """Call ``fn(T_base_tool)`` with the final pose (4, 4, mm) each time a move ends."""
        self._listeners.append(fn)

    def _settled(self, T) -> None:
        for fn in list(self._listeners):
            fn(T)

    def wall(self, t: float) -> float:
        """Host wall time (s) of world time ``t``."""
        return t + self.wall_offset_s


_worlds: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_worlds_lock = threading.Lock()


def sim_world(address: str = "", **options) -> SimWorld:
    """The world named ``address``, made with ``options`` (SimWorld's) by whoever opens it first;
    it lives while a driver holds it. Options given for a world that exists are refused (they
    would be ignored). ``address`` "": a new world of its own."""
    if not address:
        return SimWorld(**options)
    with _worlds_lock:
        world = _worlds.get(address)
        if world is None:
            world = _worlds[address] = SimWorld(**options)
        elif any(v is not None for v in options.values()):
            given = sorted(k for k, v in options.items() if v is not None)
            raise ValueError(f"sim cell {address!r} exists already; its {', '.join(given)} were set when it was opened")
        return world


class _Faults:
    """A device's injected faults on the world clock: link down until, stalled until."""

    def __init__(self, clock):
        self.clock = clock
        self.down_from = self.down_until = -math.inf
        self.stall_from = self.stall_until = -math.inf

    def lose_link(self, seconds: float) -> None:
        now = self.clock()
        if now >= self.down_until:
            self.down_from = now
        self.down_until = now + float(seconds)

    def stall(self, seconds: float) -> None:
        now = self.clock()
        if now >= self.stall_until:
            self.stall_from = now
        self.stall_until = now + float(seconds)

    def down(self, now: float) -> bool:
        return now < self.down_until

    def stalled(self, now: float) -> bool:
        return now < self.stall_until

    def quiet_at(self, t: float) -> bool:
        """Whether world time ``t`` fell in the last stall or link loss."""
        return self.stall_from <= t < self.stall_until or self.down_from <= t < self.down_until


# --- the robot -------------------------------------------------------------------------------


class SimRobot(Robot):
    """The simulated arm as a Robot. ``address``: the sim cell's name (module docstring);
    ``limits``: cellcal.limits.MotionLimits, enforced by Robot.move_to; ``T_home``, ``motion``,
    ``cell``, ``clock``: the world's (SimWorld) when this robot opens it. ``on_settled``: also
    call this with the final pose (4, 4, mm) of every move (e.g. a scanner fake's set_pose).
    ``stale_after_s``: a pose whose controller stamp has not advanced for this long is refused
    (as drivers/ur/robot.py does); ``stream_hz``: pose stream rate; ``poll_s``: how often a move
    checks the link and the controller (s). Counters: ``moves`` (moves handed to the arm or
    refused by it), ``connects`` (connect calls); ``link_lost_at``: world time (s) at which the
    driver noticed the last lost link."""

    def __init__(self, address: str, limits, *, T_home=None, motion: MotionSettings | None = None,
                 cell: SimCell | None = None, clock=None, on_settled=None, stale_after_s: float = 0.5,
                 stream_hz: float = 250.0, poll_s: float = 0.005, stream_capacity: int = 4096):
        super().__init__(limits, stream_capacity)
        self.address = address
        self.world = sim_world(address, T_home=T_home, motion=motion, cell=cell, clock=clock)
        if on_settled is not None:
            self.world.on_settled(on_settled)
        self.clock = self.world.clock
        self.stale_after_s = float(stale_after_s)
        self.stream_hz = float(stream_hz)
        self.poll_s = float(poll_s)
        self.faults = _Faults(self.clock)
        self.moves = 0
        self.connects = 0
        self.link_lost_at: float | None = None
        self._lock = threading.RLock()
        self._connected = False
        self._lost: str | None = None
        self._armed = True
        self._fault: str | None = None
        self._stops = 0
        self._stream: threading.Thread | None = None
        self._streaming = threading.Event()

    @property
    def name(self) -> str:
        return f"sim robot {self.address!r}" if self.address else "sim robot"

    # --- link --------------------------------------------------------------------------------

    def connect(self, timeout_s: float | None = None) -> None:
        with self._lock:
            self.connects += 1
            now = self.clock()
            if self.faults.down(now):
                raise DriverConnectionError(f"{self.name}: connection refused (the controller is down for "
                                            f"{self.faults.down_until - now:.2f} s more)")
            self._connected, self._lost = True, None

    def close(self) -> None:
        self.stop_stream()
        with self._lock:
            if self._connected and self.world.arm.moving():
                self.world.arm.stop()
            self._connected, self._lost = False, None

    def _link(self) -> None:
        """Raise if the link is not up; a controller that is gone is noticed here."""
        with self._lock:
            if self._connected and self.faults.down(self.clock()):
                self._mark_lost()
            if not self._connected:
                if self._lost:
                    raise DriverConnectionError(f"{self.name}: {self._lost}")
                raise DeviceStateError(f"{self.name} is not connected (call connect())")

    def lose_link(self, seconds: float) -> None:
        """The controller is unreachable for ``seconds`` (world clock); the driver sees it at
        once (``link_lost_at``), and a move in progress ends with DriverConnectionError."""
        with self._lock:
            self.faults.lose_link(seconds)
            if self._connected:
                self._mark_lost()

    def _mark_lost(self) -> None:
        self._connected = False
        self._lost = "link lost: the controller does not answer"
        self.link_lost_at = self.clock()
        self.world.arm.stop()  # the controller stops an arm whose client is gone

    def stall(self, seconds: float) -> None:
        """The controller's pose stream stops advancing for ``seconds``; the link stays up."""
        self.faults.stall(seconds)

    # --- state -------------------------------------------------------------------------------

    def state(self) -> RobotState:
        try:
            self._link()
        except (DriverConnectionError, DeviceStateError):
            return RobotState(False, False, self.world.arm.moving(), fault=self._lost, mode="")
        fault = self._fault
        return RobotState(True, self._armed and fault is None, self.world.arm.moving(), fault, "SIM")

    def arm(self) -> RobotState:
        """Motors on, ready to move; a protective stop is the operator's to clear."""
        self._link()
        if self._fault:
            raise DeviceStateError(f"{self.name}: {self._fault}: clear it at the pendant before arming")
        self._armed = True
        return self.state()

    def disarm(self) -> None:
        """Motors off, as at the pendant: moves are refused until :meth:`arm`."""
        self._armed = False

    def protective_stop(self) -> None:
        """The safety system stops the arm (with its ramp); latched until cleared."""
        with self._lock:
            self._fault = "protective stop"
            self.world.arm.trigger_protective_stop()

    def clear_protective_stop(self) -> None:
        """The operator clears the stop; the robot needs :meth:`arm` again."""
        with self._lock:
            self.world.arm.clear_protective_stop()
            self._fault = None
            self._armed = False

    # --- poses -------------------------------------------------------------------------------

    def _sample_time(self, timeout_s: float) -> float:
        """World time of the newest pose sample the controller gives; waits up to ``timeout_s``
        (s, host time) for one no older than ``stale_after_s``, else DriverTimeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._link()
            now = self.clock()
            if not self.faults.stalled(now):
                return now
            if now - self.faults.stall_from <= self.stale_after_s:
                return self.faults.stall_from
            if time.monotonic() >= deadline:
                raise DriverTimeout(f"{self.name}: the pose has not advanced for {now - self.faults.stall_from:.2f} s "
                                    "(stale stream, link stalled?)")
            time.sleep(self.poll_s)

    def _stamped(self, t: float) -> StampedPose:
        w = self.world
        return StampedPose(w.arm.reported_pose(t), w.wall(self.clock()), controller_stamp_s=t, measured_stamp_s=w.wall(t))

    def pose(self, timeout_s: float | None = None) -> StampedPose:
        """The flange pose (4, 4, mm) the controller reports, with its stamps; never a stale one."""
        return self._stamped(self._sample_time(self.stale_after_s if timeout_s is None else float(timeout_s)))

    def start_stream(self, timeout_s: float | None = None) -> None:
        self._link()
        if self._stream is not None and self._stream.is_alive():
            return
        self._streaming.set()
        self._stream = threading.Thread(target=self._stream_loop, name=f"{self.name} stream", daemon=True)
        self._stream.start()

    def _stream_loop(self) -> None:
        last = -math.inf
        while self._streaming.is_set():
            now = self.clock()
            if not (self.faults.stalled(now) or self.faults.down(now)) and now > last:
                last = now
                self.poses.put(self._stamped(now))
            time.sleep(1.0 / self.stream_hz)

    def stop_stream(self) -> None:
        self._streaming.clear()
        if self._stream is not None:
            self._stream.join(5.0)
            self._stream = None

    # --- motion ------------------------------------------------------------------------------

    def stop(self) -> None:
        with self._lock:
            self._stops += 1
            self.world.arm.stop()

    def _move_to(self, T_base_tool, speed_mm_s: float, timeout_s: float) -> StampedPose:
        arm = self.world.arm
        T = np.asarray(T_base_tool, dtype=float)
        with self._lock:
            self.moves += 1
            stops = self._stops
            try:
                arm.start_move(T, speed_mm_s)
            except RuntimeError as e:  # the arm refuses while a protective stop is latched
                raise DeviceFault(f"{self.name}: {e}") from e
        t_end = self.clock() + timeout_s
        while True:
            self._link()
            if self._fault:
                raise DeviceFault(f"{self.name}: {self._fault} during the move")
            if not arm.moving():
                break
            if self.clock() > t_end:
                self.stop()
                raise DriverTimeout(f"{self.name}: the move did not settle within {timeout_s:g} s")
            arm.wait_settled(self.poll_s)
        settled = self.pose()
        off_mm = translation_error_mm(settled.T_base_tool, T)
        off_deg = rotation_error_deg(settled.T_base_tool[:3, :3], T[:3, :3])
        if off_mm > ARRIVAL_TOL_MM or off_deg > ARRIVAL_TOL_DEG:
            why = "stopped by stop()" if self._stops != stops else "settled away from it"
            raise DeviceFault(f"{self.name}: the move ended {off_mm:.2f} mm / {off_deg:.3f} deg short of its "
                              f"target ({why})")
        return settled


# --- the scanner -----------------------------------------------------------------------------


class SimScanner(Scanner):
    """The simulated LMS4121R as a Scanner: scans of the world's cell (cellcal.sim.simulate_scan)
    from the arm's flange pose at each scan's measuring time, every 1/``rate_hz`` s of the world
    clock. ``address``: the sim cell's name (module docstring); ``cell``, ``T_home``, ``clock``:
    the world's when this scanner opens it. ``noise_mm``: uniform range noise (the paper's
    lambda), ``variants`` noisy scans cached per still pose, drawn from ``seed``;
    ``buffer_size``: streamed scans kept for the consumer; ``stream_timeout_s``: no scan for this
    long while streaming is a lost link (-> recovering, then streaming again when scans come
    back); ``counter_start`` / ``clock_start_us``: the u16 counters and the u32 device clock (us)
    at world time 0 of the scanner. Monitoring counters as drivers/sick/device.py has them."""

    def __init__(self, address: str, *, cell: SimCell | None = None, T_home=None, clock=None,
                 rate_hz: float = 100.0, noise_mm: float = 0.0, variants: int = 4, seed: int = 0,
                 buffer_size: int = 1024, stream_timeout_s: float = 2.0, serial: str = "0",
                 counter_start: int = 0, clock_start_us: int = 0):
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 2000):
            raise ValueError(f"SimScanner: rate_hz {rate_hz} must be in (0, 2000]")
        if not (0 < stream_timeout_s < math.inf):
            raise ValueError(f"SimScanner: stream_timeout_s {stream_timeout_s} must be a finite number of seconds > 0")
        self.address = address
        self.world = sim_world(address, cell=cell, T_home=T_home, clock=clock)
        self.clock = self.world.clock
        self.rate_hz = float(rate_hz)
        self.noise_mm = float(noise_mm)
        self.variants = max(1, int(variants))
        self.serial = str(serial)
        self.stream_timeout_s = float(stream_timeout_s)
        self.counter_start = int(counter_start) % U16
        self.clock_start_us = int(clock_start_us) % U32
        self.faults = _Faults(self.clock)
        self._rng = np.random.default_rng(seed)
        self._views: OrderedDict = OrderedDict()  # still pose -> its cached noisy scans
        self._t0 = self.clock()  # world time of scan 0
        self._buffer = ScanBuffer(buffer_size)
        self._lock = threading.RLock()
        self._state = ScannerState.DISCONNECTED
        self._producer: threading.Thread | None = None
        self._stop_producer = threading.Event()
        self.scans_received = 0
        self.scans_unstamped = 0
        self.unstamped_reasons: dict[str, int] = {}
        self.scans_missed = 0
        self.link_drops = 0
        self.reconnects = 0

    @property
    def name(self) -> str:
        return f"sim scanner {self.address!r}" if self.address else "sim scanner"

    @property
    def state(self) -> ScannerState:
        return self._state

    @property
    def dropped_total(self) -> int:
        return self._buffer.dropped_total

    def lose_link(self, seconds: float) -> None:
        """The device is unreachable for ``seconds`` (world clock): the link drops at once."""
        self.faults.lose_link(seconds)
        with self._lock:
            if self._state == ScannerState.STREAMING:
                self._drop_link("the link dropped (simulated)")

    def stall(self, seconds: float) -> None:
        """The device sends nothing for ``seconds`` (world clock), the link stays up."""
        self.faults.stall(seconds)

    # --- link --------------------------------------------------------------------------------

    def connect(self, timeout_s: float | None = None) -> None:
        with self._lock:
            if self.faults.down(self.clock()):
                raise DriverConnectionError(f"{self.name}: connection refused (simulated link down)")
            if self._state == ScannerState.DISCONNECTED:
                self._state = ScannerState.CONNECTED

    def close(self) -> None:
        self._stop_stream_thread()
        with self._lock:
            self._state = ScannerState.DISCONNECTED
            self._buffer.interrupt(DriverConnectionError(f"{self.name}: closed"))

    def info(self) -> ScannerInfo:
        self._require_connected("info")
        return ScannerInfo(firmware="sim", identity="LMS4121R (in-process simulation)", serial=self.serial,
                           extra={"address": self.address, "rate_hz": self.rate_hz})

    def _require_connected(self, what: str) -> None:
        if self._state == ScannerState.DISCONNECTED:
            raise DeviceStateError(f"{self.name}: {what} needs a connected scanner (call connect())")

    def start(self, timeout_s: float | None = None) -> None:
        self._require_connected("start")
        with self._lock:
            if self._state != ScannerState.CONNECTED:
                return
            self._state = ScannerState.STREAMING
            self._buffer.resume()
            self._stop_producer.clear()
            self._producer = threading.Thread(target=self._produce, name=f"{self.name} stream", daemon=True)
            self._producer.start()

    def stop(self, timeout_s: float | None = None) -> None:
        self._require_connected("stop")
        self._stop_stream_thread()
        with self._lock:
            self._state = ScannerState.CONNECTED
            self._buffer.resume()

    def _stop_stream_thread(self) -> None:
        self._stop_producer.set()
        th = self._producer
        if th is not None and th is not threading.current_thread():
            th.join(5.0)
        self._producer = None

    # --- scans -------------------------------------------------------------------------------

    def _index(self, t: float) -> int:
        """Index of the latest scan measured by world time ``t``."""
        return math.floor((t - self._t0) * self.rate_hz)

    def _device_us(self, t: float) -> int:
        return (self.clock_start_us + round((t - self._t0) * 1e6)) % U32

    def _render(self, T: np.ndarray, k: int):
        """A scan from flange pose T (4, 4, mm): a new pose (a moving arm) costs one ray cast;
        a still one gets up to ``variants`` noisy scans, then cycles through them."""
        key = T.tobytes()
        views = self._views.setdefault(key, [])
        self._views.move_to_end(key)
        while len(self._views) > 64:
            self._views.popitem(last=False)
        if len(views) < (self.variants if self.noise_mm > 0 else 1):
            rng = self._rng if self.noise_mm > 0 else None
            views.append(simulate_scan(self.world.cell, T, rng, noise_mm=self.noise_mm).scan)
            return views[-1]
        return views[k % len(views)]

    def _scan(self, k: int) -> StampedScan:
        """Scan ``k`` (its first shot at world time t0 + k / rate_hz), stamped as received now."""
        t = self._t0 + k / self.rate_hz
        scan = self._render(self.world.arm.pose(t), k)
        counter = (self.counter_start + k) % U16
        us = self._device_us(t)
        return StampedScan(scan, self.world.wall(t), self.world.wall(self.clock()), counter, counter, us, us,
                           serial=int(self.serial) if self.serial.isdigit() else 0, stamp_source="sim",
                           support_age_s=0.0)

    def _drop_link(self, why: str) -> None:
        self._state = ScannerState.RECOVERING
        self.link_drops += 1
        self._buffer.interrupt(DriverConnectionError(f"{self.name}: {why}"))

    def _produce(self) -> None:
        period = 1.0 / self.rate_hz
        next_k = self._index(self.clock()) + 1
        last_sent = self.clock()
        while not self._stop_producer.is_set():
            now = self.clock()
            with self._lock:
                quiet = self.faults.stalled(now) or self.faults.down(now)
                if self._state == ScannerState.RECOVERING and not quiet:
                    self._state = ScannerState.STREAMING  # scans flow again: the link is back
                    self.reconnects += 1
                    self._buffer.resume()
                    last_sent = now
                elif self._state == ScannerState.STREAMING and quiet and now - last_sent > self.stream_timeout_s:
                    self._drop_link(f"no scan for {now - last_sent:.2f} s while streaming")
            now_k = self._index(now)
            if (now_k - next_k) * period > MAX_LAG_S:  # a busy host: skip, and say so
                skip = now_k - next_k - int(MAX_LAG_S * self.rate_hz)
                self.scans_missed += skip
                next_k += skip
            while next_k <= now_k and not self._stop_producer.is_set():
                if self.faults.quiet_at(self._t0 + next_k * period):
                    self.scans_missed += 1  # measured in a stall or while the link was down: never sent
                else:
                    self._buffer.put(self._scan(next_k))
                    self.scans_received += 1
                    last_sent = self.clock()
                next_k += 1
            wait = self._t0 + next_k * period - self.clock()
            self._stop_producer.wait(min(max(wait, 1e-4), 0.05))

    def latest(self, max_scans: int | None = None) -> ScanBatch:
        batch = self._buffer.take(max_scans)
        if not batch.scans and self._state in (ScannerState.DISCONNECTED, ScannerState.RECOVERING):
            raise DriverConnectionError(f"{self.name}: the link is {self._state.value}")
        return batch

    def next_scan(self, timeout_s: float) -> StampedScan:
        if self._state == ScannerState.DISCONNECTED:
            raise DriverConnectionError(f"{self.name}: not connected")
        return self._buffer.get(timeout_s)

    def device_time_at(self, wall_s: float) -> int:
        self._require_connected("device_time_at")
        return self._device_us(wall_s - self.world.wall_offset_s)

    def poll(self, timeout_s: float | None = None) -> StampedScan:
        self._require_connected("poll")
        if self.faults.down(self.clock()) or self.faults.stalled(self.clock()):
            raise DriverTimeout(f"{self.name}: no answer to the poll")
        return self._scan(self._index(self.clock()))
