"""Sweeps in the service: the robot moves continuously while the scanner and the pose stream are
recorded into a sweep directory (cellcal.sweep/1; issue 12 part 4, docs/protocols/moving-scans.md).

A sweep is started by :meth:`SweepRunner.start` (``POST /v1/sweeps``). Before anything moves it
checks, in the caller's thread, that no campaign or other sweep runs, that the robot is connected,
armed and without fault, that both poses and the speed are inside the configured motion limits
(cellcal.limits.MotionLimits, the check the drivers' move_to makes again; the straight line
between two poses inside the box stays inside it), that the scanner streams, and that the pose stream starts; any refusal
raises before motion (MotionRefused, RunnerBusy, DriverError). Then, on a worker thread:

1. ``robot.move_to(from)`` (stop and go), then what both buffers hold is discarded;
2. a recorder thread drains ``robot.poses`` (StampedPose, stamped with ``measured_stamp_s``: when
   the controller measured it, on the host clock) and the scanner's buffer (StampedScan, stamped
   with ``scan_stamp_s``: the first beam's device time mapped to the host clock by
   cellcal.timesync) into one SweepWriter, every ``poll_s``;
3. ``passes`` straight moves at ``speed_mm_s`` (the drivers' ``move_to`` is MoveL / moveL):
   pass 1 to ``to``, pass 2 back to ``from``, ...;
4. after the last pass the recorder waits for a scan and a pose measured after the robot
   settled, as long as newer data keeps coming (a busy host's drivers deliver late), stops, and
   the writer is closed; when nothing newer comes for ``drain_s`` before that, the sweep fails
   (RecordingBehind, the data kept): a sweep cut short never reads as done.

What is dropped is counted, never guessed (``counts``): a pose without a measured stamp
("unstamped") or not later than the last ("not_increasing"); a scan whose stamp is after its
arrival ("stamp_after_arrival"), not later than the last, or whose scan counter does not advance
("not_increasing"); the scans a full buffer pushed out ("buffer_full"), and those the driver
refused to stamp, by its reason ("clock_not_ready", ...). ``scans_missed`` counts every scan the
device counted but the sweep does not hold (the scan counter's gaps; the index of a scan in
scans.jsonl is its unwrapped scan counter from the first one, so the gaps stay visible).
``beam_dt_s`` is the beam step's share of one mirror turn in the scan period the device clock
measured (docs/protocols/sick.md, section 7, item 5 "Per-point time"; cellcal.simsweep.beam_dt_s),
0 for a scan before the period is known.

Without a pose stream (an ABB without EGM: the robot's stream gives no measured time, and the
driver has ``bracketed_pose``, drivers/abb/robot.py) the poses come from the planned motion
(docs/protocols/moving-scans.md, "What the paper did"; cellcal.trajectory.PlannedTrack): no pose
stream is recorded, and during each pass a timer thread reads the arm's position over RWS every
``position_poll_s``, each read bracketed by its request's send and its reply's arrival on the host
clock. After the pass, cellcal.motionfit.fit_segment_start measures when the MoveL started from
the polls in its cruise phase, with an sd from the brackets; the pass becomes a planned segment
(its programmed speed, ``[robot] accel_mm_s2`` or, unset, the ABB fake's acceleration, whose
ramps are then refused: the segment's ``ramp_mm`` is the cruise guard) and sweep.json is
rewritten with the motion so far (SweepWriter.write_motion), with each pass's measurement in
``motion.passes``. A pass whose start cannot be measured (too few polls in cruise, polls that
contradict the plan, an sd whose distance at the pass's speed is above ``start_sd_max_mm``,
polls that failed) is no segment and the next one follows a gap: its scans get no pose, never a
guessed one. ``counts`` says
``pose_source`` "planned", each pass's start and sd (``pass_starts``) and the scans the plan
gives no pose (``scans_without_pose``, by reason). No pass measured: the sweep fails, its data kept.

A lost link (a DriverConnectionError of the robot's move, a scanner whose driver says its link is
down or that sends nothing for ``scan_timeout_s``, a pose stream silent for ``pose_timeout_s``),
a write that fails (DatasetError, OSError) or an abort ends the sweep ``failed`` with the reason:
the robot is stopped, the writer closed, and every line written so far stays readable by
cellcal.sweep.read_sweep. A sweep a dead service left running is marked failed at the next start.
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cellcal.errors import CalibrationError, DatasetError
from cellcal.geometry import T_to_xyz_quat
from cellcal.motionfit import cruise_guard_mm, fit_segment_start
from cellcal.scanner_model import BeamModel
from cellcal.simsweep import beam_dt_s
from cellcal.sweep import SweepWriter, planned_motion_to_json, read_sweep
from cellcal.timesync import unwrap_counter
from cellcal.trajectory import PlannedSegment, PlannedTrack
from drivers.errors import DeviceStateError, DriverConnectionError, DriverError, DriverTimeout, MotionRefused
from drivers.sim.motion import MotionSettings

from .events import SweepFinished, SweepPassDone, SweepPassStarted, SweepProgress, SweepStarted
from .runner import CampaignRunner, RunnerBusy, ScannerLinkLost
from .settings import limits_from_settings
from .store import new_id

__all__ = ["SweepState", "SweepOptions", "SweepRunner", "SweepCounts", "RecordingBehind"]

log = logging.getLogger("cellcal.sweeps")

COUNTER_BITS = 16  # the scanner's scan counter is a u16
U32 = 1 << 32  # the scanner's device clock (time_since_startup_us) wraps here
#: scan periods (device clock) the beam_dt_s estimate is the median of
PERIODS_KEPT = 64
#: The MoveL acceleration assumed where ``[robot] accel_mm_s2`` is unset, mm/s^2: the ABB fake's
#: arm (drivers/sim/motion.py MotionSettings). Assumed, its ramps are refused.
DEFAULT_ACCEL_MM_S2 = MotionSettings().accel_mm_s2


class SweepState:
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    FINAL = (DONE, FAILED)


@dataclass(frozen=True)
class SweepOptions:
    """speed_mm_s: TCP speed of every pass (mm/s); passes: straight moves, the first toward
    ``to``; scan_timeout_s / pose_timeout_s: no scan / no pose for this long while recording is a
    lost link (s); drain_s: after the last pass, how long the recorder waits without newer data
    for a scan and a pose measured after the robot settled (s); poll_s: how often the recorder drains the buffers (s);
    progress_s: how often progress is published and stored (s). Planned motion (module
    docstring): position_poll_s: how often the arm's position is read during a pass (s);
    start_sd_max_mm: a pass whose start's sd times its speed (how far along its line the plan
    may be off) is above this is no segment (mm); position_tol_mm: the error of a position read (mm)."""

    speed_mm_s: float = 80.0
    passes: int = 2
    scan_timeout_s: float = 2.0
    pose_timeout_s: float = 1.0
    drain_s: float = 1.0
    poll_s: float = 0.02
    progress_s: float = 1.0
    position_poll_s: float = 0.01
    start_sd_max_mm: float = 0.5
    position_tol_mm: float = 0.01

    def move_timeout_s(self, T_a: np.ndarray, T_b: np.ndarray) -> float:
        """The time a straight move from T_a to T_b (4, 4, mm) may take: three times its
        length at the speed, plus 10 s for acceleration, orientation and a busy controller."""
        length = float(np.linalg.norm(np.asarray(T_b)[:3, 3] - np.asarray(T_a)[:3, 3]))
        return 3.0 * length / self.speed_mm_s + 10.0


@dataclass
class SweepCounts:
    """What the sweep holds and left out: scans and poses written, dropped by reason, scans the
    device counted but the sweep lacks (``scans_missed``), passes ended."""

    scans: int = 0
    poses: int = 0
    scans_dropped: dict = field(default_factory=dict)
    poses_dropped: dict = field(default_factory=dict)
    scans_missed: int = 0
    passes_done: int = 0
    #: scans the scanner's driver refused to stamp during the sweep, by the driver's reason
    unstamped: dict = field(default_factory=dict)
    #: "stream" (the controller's measured poses) or "planned" (sweep.json's planned motion)
    pose_source: str = "stream"
    #: planned motion: each pass's measured start (cellcal.motionfit.StartFit.to_json + "pass")
    pass_starts: list = field(default_factory=list)
    #: planned motion: scans written that the plan gives no pose, by reason (trajectory.REASONS)
    scans_without_pose: dict = field(default_factory=dict)

    def dropped(self) -> dict:
        """Every scan left out, by reason: the sweep's own and the driver's."""
        out = dict(self.scans_dropped)
        for reason, n in self.unstamped.items():
            _count(out, reason, n)
        return dict(sorted(out.items()))

    def to_json(self) -> dict:
        return {"scans": self.scans, "poses": self.poses, "scans_dropped": self.dropped(),
                "poses_dropped": dict(sorted(self.poses_dropped.items())), "scans_missed": self.scans_missed,
                "passes_done": self.passes_done, "pose_source": self.pose_source,
                "pass_starts": list(self.pass_starts), "scans_without_pose": dict(sorted(self.scans_without_pose.items()))}


def _count(d: dict, reason: str, n: int = 1) -> None:
    if n:
        d[reason] = d.get(reason, 0) + n


def _pose_json(T: np.ndarray) -> dict:
    xyz, q = T_to_xyz_quat(np.asarray(T, dtype=float))
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


class _Recorder(threading.Thread):
    """Drains the robot's pose stream and the scanner's buffer into ``writer`` (the only thread
    that writes, under ``lock``) until :meth:`finish`; a failure is kept in ``error`` and
    ``on_error`` is called (the run stops the robot)."""

    def __init__(self, job: _Job, robot, scanner, on_error):
        super().__init__(name=f"sweep-{job.sweep_id}-recorder", daemon=True)
        self.job, self.robot, self.scanner, self.on_error = job, robot, scanner, on_error
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self._stop_at: float | None = None  # host wall time the data must reach before stopping
        self._stopping = threading.Event()
        self._progress_mark: tuple[float, float] | None = None
        self._unwrapped: int | None = None
        self._first_counter: int | None = None
        self._last_scan: tuple[int, float, int] | None = None  # (index, stamp_s, device us)
        self._last_pose_s = -math.inf
        self._periods: deque = deque(maxlen=PERIODS_KEPT)
        self._dt_key: tuple | None = None
        self._dt = 0.0
        self._unstamped0 = dict(getattr(scanner, "unstamped_reasons", None) or {})
        self.last_scan_s = -math.inf  # newest stamps written, host wall s
        self.planned = job.plan is not None  # no pose stream: the poses are the plan's
        #: (first beam, last beam) host time of every scan written, s (planned motion's count)
        self.scan_spans: list[tuple[float, float]] = []
        now = time.monotonic()
        self._scan_seen = self._pose_seen = now

    # --- the thread ------------------------------------------------------------------------

    def run(self) -> None:
        o = self.job.options
        next_progress = time.monotonic() + o.progress_s
        try:
            while True:
                self.drain()
                now = time.monotonic()
                if self._stopping.is_set():
                    if self._caught_up():
                        self.drain()
                        return
                    if self._advanced():
                        self._drain_deadline = now + o.drain_s  # the data still comes: a busy host, late
                    elif now >= self._drain_deadline:
                        raise RecordingBehind(self._behind())
                if now - self._scan_seen > o.scan_timeout_s:
                    refused = self.job.counts.unstamped
                    why = (" (its driver refused to stamp " + ", ".join(f"{n} {r}" for r, n in refused.items()) + ")"
                           if refused else "")
                    raise ScannerLinkLost(f"the scanner sent no scan for {o.scan_timeout_s:g} s during the sweep{why}")
                if not self.planned and now - self._pose_seen > o.pose_timeout_s:
                    raise DriverConnectionError(f"the robot's pose stream sent no pose for {o.pose_timeout_s:g} s "
                                                "during the sweep")
                if now >= next_progress:
                    next_progress = now + o.progress_s
                    self.job.progress()
                self._stopping.wait(o.poll_s)
        except BaseException as e:  # the run must learn of any failure, and stop the robot
            self.error = e
            self.on_error(e)

    def finish(self, settled_s: float | None, timeout_s: float) -> None:
        """Stop once a scan and a pose measured at or after ``settled_s`` (host wall s) are
        written, or after the options' drain_s; join (at most timeout_s)."""
        self._stop_at = settled_s
        self._drain_deadline = time.monotonic() + self.job.options.drain_s
        self._stopping.set()
        self.join(timeout_s)

    def _caught_up(self) -> bool:
        t = self._stop_at
        return t is None or (self.last_scan_s >= t and (self.planned or self._last_pose_s >= t))

    def _advanced(self) -> bool:
        """Whether newer stamps were written since the last ask."""
        now = (self.last_scan_s, self._last_pose_s)
        moved, self._progress_mark = now != self._progress_mark, now
        return moved

    def _behind(self) -> str:
        t = self._stop_at
        parts = [f"the newest scan written was measured {t - self.last_scan_s:.2f} s before"
                 if self.last_scan_s < t else ""]
        if not self.planned and self._last_pose_s < t:
            parts.append(f"the newest pose {t - self._last_pose_s:.2f} s before")
        return ("the recording stopped short of the end of the last pass: " + ", ".join(p for p in parts if p)
                + f" the robot settled, and nothing newer came for {self.job.options.drain_s:g} s (the data is kept)")

    # --- draining --------------------------------------------------------------------------

    def drain(self) -> None:
        """Write what both buffers hold now. Raises ScannerLinkLost when the scanner's driver
        reports its link down (with nothing buffered), what the writer raises otherwise."""
        try:
            batch = self.scanner.latest()
        except DriverConnectionError as e:
            raise ScannerLinkLost(f"the scanner link is lost: {e}") from e
        poses = self.robot.poses.take() if not self.planned else None
        c = self.job.counts
        with self.lock:
            if poses is not None:
                for p in poses.scans:
                    self._add_pose(p, c)
                _count(c.poses_dropped, "buffer_full", poses.dropped)
            for s in batch.scans:
                self._add_scan(s, c)
            _count(c.scans_dropped, "buffer_full", batch.dropped)
            self._unstamped(c)
        if poses is not None and (poses.scans or poses.dropped):
            self._pose_seen = time.monotonic()
        if batch.scans or batch.dropped:
            self._scan_seen = time.monotonic()

    def _add_pose(self, p, c: SweepCounts) -> None:
        t = p.measured_stamp_s
        if t is None or not math.isfinite(t):
            _count(c.poses_dropped, "unstamped")
            return
        if not t > self._last_pose_s:
            _count(c.poses_dropped, "not_increasing")
            return
        self.job.writer.add_pose(float(t), p.T_base_tool)
        self._last_pose_s = float(t)
        c.poses += 1

    def _add_scan(self, s, c: SweepCounts) -> None:
        t = float(s.scan_stamp_s)
        if not math.isfinite(t) or t > s.receive_stamp_s:
            _count(c.scans_dropped, "stamp_after_arrival" if math.isfinite(t) else "unstamped")
            return
        if self._first_counter is None:
            self._first_counter = self._unwrapped = int(s.scan_counter)
        else:
            self._unwrapped = unwrap_counter(self._unwrapped, s.scan_counter, COUNTER_BITS)
        index = self._unwrapped - self._first_counter
        last = self._last_scan
        if last is not None and (index <= last[0] or not t > last[1]):
            _count(c.scans_dropped, "not_increasing")
            self._unwrapped = last[0] + self._first_counter  # a stale counter does not move the count
            return
        device_us = int(s.time_since_startup_us)
        if last is not None:
            c.scans_missed += index - last[0] - 1
            self._periods.append(((device_us - last[2]) % U32) / (index - last[0]) * 1e-6)
        dt = self._beam_dt(s.scan)
        self.job.writer.add_scan(index, t, s.scan, dt)
        if self.planned:
            self.scan_spans.append((t, t + dt * max(s.scan.n_beams - 1, 0)))
        self._last_scan = (index, t, device_us)
        self.last_scan_s = t
        c.scans += 1

    def _beam_dt(self, scan) -> float:
        """Time between beams of ``scan``, s: 0 until a scan period is measured."""
        period = statistics.median(self._periods) if self._periods else 0.0
        key = (scan.start_angle_rad, scan.step_rad, scan.n_beams, period)
        if key != self._dt_key:  # the same fan and period scan after scan: computed once
            self._dt_key = key
            self._dt = 0.0
            if period > 0 and scan.n_beams >= 2:
                self._dt = beam_dt_s(BeamModel(scan.start_angle_rad, scan.step_rad, scan.n_beams), 1.0 / period)
        return self._dt

    def _unstamped(self, c: SweepCounts) -> None:
        """The scans the driver refused to stamp since the sweep began, by its reason."""
        now = getattr(self.scanner, "unstamped_reasons", None) or {}
        c.unstamped = {r: d for r, n in now.items() if (d := int(n) - int(self._unstamped0.get(r, 0))) > 0}


class _PassTimer(threading.Thread):
    """Reads the arm's position (robot.bracketed_pose) every ``period_s`` until :meth:`finish`:
    ``xyz`` (mm), ``sent`` and ``received`` (host s) of each read; the first DriverError ends
    the reads and is kept in ``error``."""

    def __init__(self, robot, period_s: float, name: str):
        super().__init__(name=name, daemon=True)
        self.robot, self.period_s = robot, float(period_s)
        self.xyz: list = []
        self.sent: list[float] = []
        self.received: list[float] = []
        self.error: DriverError | None = None
        self._stop_reads = threading.Event()

    def run(self) -> None:
        while not self._stop_reads.is_set():
            try:
                p = self.robot.bracketed_pose()
            except DriverError as e:
                self.error = e
                return
            self.xyz.append(np.asarray(p.T_base_tool, dtype=float)[:3, 3])
            self.sent.append(float(p.sent_s))
            self.received.append(float(p.received_s))
            self._stop_reads.wait(self.period_s)

    def finish(self, timeout_s: float = 5.0) -> None:
        self._stop_reads.set()
        self.join(timeout_s)


@dataclass
class _Plan:
    """A sweep's planned motion as its passes are measured: accel_mm_s2 (mm/s^2) and whether it
    was configured (else its ramps are refused); the measured segments; whether the next one
    follows a pass that is no segment."""

    accel_mm_s2: float
    accel_configured: bool
    segments: list = field(default_factory=list)
    gap: bool = False

    def motion_json(self, passes: list) -> dict:
        """sweep.json's motion object: the planned segments (none yet: a description only)."""
        extra = {"measured_by": "rws_position_polls", "accel_source": "setting" if self.accel_configured else "assumed",
                 "passes": list(passes)}
        return planned_motion_to_json(self.segments, **extra) if self.segments else extra


@dataclass
class _Job:
    """path: (P + 1, 4, 4) flange poses, base frame, mm: the start, then where each of the P
    passes (MoveL) ends; names: what each pose is called in events ("to", "from", "waypoint 3");
    on_end: called with (state, counts, reason) once the sweep ended (a sweep campaign's record)."""

    sweep_id: str
    directory: Path
    path: np.ndarray
    names: tuple
    options: SweepOptions
    writer: SweepWriter
    runner: SweepRunner
    #: the robot driver the sweep moves (stopped directly: a lost link is not connected again to stop it)
    robot: object = None
    counts: SweepCounts = field(default_factory=SweepCounts)
    abort: threading.Event = field(default_factory=threading.Event)
    abort_reason: str | None = None
    thread: threading.Thread | None = None
    state: str = SweepState.RUNNING
    on_end: object = None
    #: the planned motion being measured (None: the poses are the controller's stream)
    plan: _Plan | None = None

    def progress(self) -> None:
        c = self.counts
        self.runner.store.update_sweep(self.sweep_id, counts=c.to_json())
        self.runner.events.publish(self.sweep_id, SweepProgress(scans=c.scans, poses=c.poses,
                                                                scans_dropped=sum(c.dropped().values())))


class SweepRunner:
    """Runs sweeps on the cell's devices, one at a time and never beside a campaign.

    ``store``: api.store.Store; ``devices``: robot() and scanner() as api.devices.Devices;
    ``events``: the service's EventLog; ``settings``: api.settings.Settings (limits, models);
    ``directory``: where sweep directories are made; ``campaigns``: the CampaignRunner whose
    running campaign refuses a sweep (None: none)."""

    def __init__(self, store, devices, events, settings, directory: Path, campaigns=None):
        self.store, self.devices, self.events, self.settings = store, devices, events, settings
        self.directory = Path(directory)
        self.campaigns = campaigns
        self._lock = threading.Lock()
        self._job: _Job | None = None

    @property
    def job(self) -> _Job | None:
        return self._job

    def busy(self) -> bool:
        j = self._job
        return j is not None and j.thread is not None and j.thread.is_alive()

    # --- start -----------------------------------------------------------------------------

    def start(self, T_from, T_to, options: SweepOptions, target: dict, started_by: str) -> str:
        """Check everything, then start a sweep from T_from to T_to ((4, 4) flange poses, base
        frame, mm) and back as ``options`` says, looking at ``target`` (sweep.json's target
        object); returns its id once it records on its thread. Raises before any motion:
        RunnerBusy (a campaign or sweep runs), MotionRefused (not armed, a fault, a pose or the
        speed outside the limits), DeviceStateError (a pose stream without the controller's
        time), DriverError (a device cannot be reached or will not stream),
        DatasetError (the target is not one sweep.json takes)."""
        T_from = np.asarray(T_from, dtype=float).reshape(4, 4)
        T_to = np.asarray(T_to, dtype=float).reshape(4, 4)
        path = np.stack([T_from if k % 2 == 0 else T_to for k in range(options.passes + 1)])
        names = tuple("from" if k % 2 == 0 else "to" for k in range(options.passes + 1))
        request = {"from": _pose_json(T_from), "to": _pose_json(T_to), "speed_mm_s": options.speed_mm_s,
                   "passes": options.passes}
        return self._begin(path, names, options, target, started_by, request)

    def start_path(self, waypoints, options: SweepOptions, target: dict, started_by: str, *,
                   extra_meta: dict | None = None, on_created=None, on_end=None) -> str:
        """As :meth:`start`, along ``waypoints`` ((P + 1, 4, 4) flange poses, base frame, mm):
        to the first (stop and go), then P straight passes through the others; options.passes
        is ignored. ``extra_meta`` goes into sweep.json; ``on_created(sweep_id, directory,
        meta)`` runs before the sweep's thread starts (a failure there starts nothing),
        ``on_end(state, counts, reason)`` once it ended (the sweep campaign's record,
        api/routes/acquisition.py)."""
        path = np.asarray(waypoints, dtype=float)
        if path.ndim != 3 or path.shape[1:] != (4, 4) or len(path) < 2:
            raise MotionRefused(f"sweep refused: waypoints must be at least 2 poses (4, 4), got shape {path.shape}")
        names = tuple(f"waypoint {k}" for k in range(len(path)))
        request = {"waypoints": [_pose_json(T) for T in path], "speed_mm_s": options.speed_mm_s,
                   "passes": len(path) - 1, **(extra_meta or {})}
        return self._begin(path, names, options, target, started_by, request, on_created=on_created, on_end=on_end)

    def _begin(self, path, names, options: SweepOptions, target: dict, started_by: str, request: dict, *,
               on_created=None, on_end=None) -> str:
        with self._lock:
            if self.busy():
                raise RunnerBusy(f"sweep {self._job.sweep_id} is running; one sweep runs at a time")
            if self.campaigns is not None and self.campaigns.busy():
                raise RunnerBusy(f"campaign {self.campaigns.job.campaign_id} is {self.campaigns.job.state}; "
                                 "a sweep waits until it ends")
            robot = self.devices.robot()
            st = robot.state()
            if not st.connected or not st.armed or st.fault:
                why = st.fault or ("not connected" if not st.connected else "not armed")
                raise MotionRefused(f"sweep refused: the robot is {why}: motors on, automatic mode and the "
                                    "program running are needed before a sweep moves it")
            limits = limits_from_settings(self.settings)
            seen = set()
            problems = limits.speed_problems(options.speed_mm_s) + [
                f"pose {name!r}: {p}" for name, T in zip(names, path, strict=True)
                if not (name in seen or seen.add(name)) for p in limits.pose_problems(T)]
            if problems:
                raise MotionRefused("sweep refused: " + "; ".join(problems))
            scanner = self.devices.scanner()
            plan = self._start_stream(robot, options)
            sweep_id = new_id("swp")
            directory = self.directory / sweep_id
            meta = self._meta(sweep_id, request, target, started_by)
            if plan is not None:
                meta["motion"] = plan.motion_json([])
            try:
                writer = SweepWriter.create(directory, meta)
            except BaseException:
                robot.stop_stream()
                raise
            job = _Job(sweep_id, directory, path, names, replace(options, passes=len(path) - 1), writer, self, robot,
                       on_end=on_end, plan=plan)
            if plan is not None:
                job.counts.pose_source = "planned"
            try:
                self.store.add_sweep(sweep_id, directory, SweepState.RUNNING, job.counts.to_json(), meta)
                if on_created is not None:
                    on_created(sweep_id, directory, meta)
            except BaseException:
                writer.close()
                robot.stop_stream()
                raise
            self._job = job
            job.thread = threading.Thread(target=self._run, args=(job, robot, scanner), name=f"sweep-{sweep_id}",
                                          daemon=True)
            job.thread.start()
            return sweep_id

    def _start_stream(self, robot, options: SweepOptions) -> _Plan | None:
        """Start the pose stream and check that its poses carry the controller's measured time
        (None: the sweep records them). A stream without it (an ABB without EGM polls RWS poses
        stamped on arrival) is stopped again: a robot whose position reads come bracketed
        (``bracketed_pose``, read once here) gets its poses from the planned motion (the _Plan
        returned), any other is refused (DeviceStateError)."""
        robot.start_stream()
        try:
            first = robot.poses.get(options.pose_timeout_s + 1.0)
        except DriverTimeout as e:
            robot.stop_stream()
            raise DriverTimeout(f"sweep refused: the robot's pose stream sent no pose within "
                                f"{options.pose_timeout_s + 1.0:g} s of its start") from e
        if first.measured_stamp_s is not None:
            return None
        robot.stop_stream()
        if not callable(getattr(robot, "bracketed_pose", None)):
            raise DeviceStateError("sweep refused: the robot's pose stream gives no measured time (the "
                                   "controller's clock) for its poses, and its position reads say no time "
                                   "either, so no pose can be put beside a scan")
        robot.bracketed_pose()  # the reads a pass is timed by work before anything moves
        accel = getattr(self.settings.robot, "accel_mm_s2", None) if self.settings.robot is not None else None
        return _Plan(DEFAULT_ACCEL_MM_S2 if accel is None else float(accel), accel is not None)

    def _meta(self, sweep_id, request: dict, target: dict, started_by: str) -> dict:
        r, s = self.settings.robot, self.settings.scanner
        return {
            "sweep_id": sweep_id, "acquired": "moving", "started_by": started_by, "created_s": time.time(),
            "scanner": {"model": "SICK LMS4121R", **({"address": s.address} if s is not None else {})},
            "robot": {"model": r.kind, "address": r.address, "tool": r.tool, "work_object": r.work_object}
            if r is not None else {},
            "target": dict(target),
            "request": request,
        }

    # --- control ---------------------------------------------------------------------------

    def abort(self, sweep_id: str, reason: str) -> None:
        """End the running sweep ``sweep_id`` as failed with ``reason``; the robot stops at once."""
        j = self._job
        if j is None or j.sweep_id != sweep_id or not self.busy():
            raise RunnerBusy(f"sweep {sweep_id} is not running; cannot abort it")
        j.abort_reason = reason
        j.abort.set()
        self._stop_robot(j)

    wait = CampaignRunner.wait  # the one definition: both runners keep their job in _job, its thread in .thread

    def recover(self) -> list[str]:
        """At service start: sweeps a dead service left running are marked failed, with the
        scans and poses their directories hold; returns their ids."""
        out = []
        for rec in self.store.sweeps():
            if rec.state != SweepState.RUNNING:
                continue
            counts = dict(rec.counts)
            try:
                sw = read_sweep(rec.directory)
                counts.update(scans=len(sw.scans), poses=int(sw.pose_stamps_s.size))
            except (CalibrationError, OSError) as e:
                log.warning("sweep %s: its directory does not read: %s", rec.id, e)
            self.store.update_sweep(rec.id, state=SweepState.FAILED, counts=counts, finished=True,
                                    reason="the service stopped during the sweep (its data is kept)")
            out.append(rec.id)
        return out

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """The service is stopping: a running sweep ends failed (the robot stopped, its data kept)."""
        j = self._job
        if j is None or not self.busy():
            return
        self.abort(j.sweep_id, "the service stopped during the sweep")
        self.wait(timeout_s)

    @staticmethod
    def _stop_robot(job: _Job) -> None:
        try:
            job.robot.stop()
        except DriverError as e:
            log.warning("sweep: stopping the robot failed: %s", e)

    # --- the run ---------------------------------------------------------------------------

    def _run(self, job: _Job, robot, scanner) -> None:
        recorder: _Recorder | None = None
        reason = None
        try:
            robot.move_to(job.path[0], job.options.speed_mm_s, job.options.move_timeout_s(robot.pose().T_base_tool,
                                                                                          job.path[0]))
            self._check_abort(job)
            robot.poses.take()  # the approach is not part of the sweep
            scanner.latest()
            recorder = _Recorder(job, robot, scanner, lambda e: self._stop_robot(job))
            recorder.start()
            self.events.publish(job.sweep_id, SweepStarted(passes=job.options.passes, speed_mm_s=job.options.speed_mm_s))
            settled = None
            n = job.options.passes
            for k in range(n):
                T = job.path[k + 1]
                self.events.publish(job.sweep_id, SweepPassStarted(number=k + 1, of=n, toward=job.names[k + 1]))
                timer = None
                if job.plan is not None:
                    timer = _PassTimer(robot, job.options.position_poll_s, f"sweep-{job.sweep_id}-pass-{k + 1}")
                    timer.start()
                try:
                    settled = robot.move_to(T, job.options.speed_mm_s, job.options.move_timeout_s(job.path[k], T))
                finally:
                    if timer is not None:
                        timer.finish()
                self._check_abort(job, recorder)
                if timer is not None:
                    self._measure_pass(job, recorder, k, timer)
                job.counts.passes_done = k + 1
                self.events.publish(job.sweep_id, SweepPassDone(number=k + 1, of=n, scans=job.counts.scans,
                                                                poses=job.counts.poses))
            stamp = None if settled is None else (settled.measured_stamp_s or settled.host_stamp_s)
            recorder.finish(stamp, job.options.drain_s + 10.0)
            self._check_abort(job, recorder)
            if job.plan is not None and not job.plan.segments:
                why = "; ".join(f"pass {p['pass']}: {p['reason']}" for p in job.counts.pass_starts)
                raise _Unmeasured(f"no pass's start could be measured ({why}), so no scan has a pose (the data is kept)")
        except BaseException as e:  # the thread must leave a state behind, whatever happened
            cause = recorder.error if recorder is not None and recorder.error is not None else e
            reason = job.abort_reason if job.abort.is_set() and job.abort_reason else f"{type(cause).__name__}: {cause}"
            if not isinstance(cause, (DriverError, DatasetError, OSError, _Aborted)):
                log.error("sweep %s failed", job.sweep_id, exc_info=cause)
            self._stop_robot(job)
        finally:
            self._end(job, robot, recorder, reason)

    @staticmethod
    def _measure_pass(job: _Job, recorder: _Recorder, k: int, timer: _PassTimer) -> None:
        """Pass k (0-based) ended at rest: measure its start from the timer's reads
        (cellcal.motionfit), make it the next planned segment or, unmeasured, a gap before the
        next, and rewrite sweep.json's motion."""
        o, plan = job.options, job.plan
        T0, T1 = job.path[k], job.path[k + 1]
        n = len(timer.xyz)
        xyz = np.asarray(timer.xyz, dtype=float).reshape(n, 3)
        fit = fit_segment_start(T0[:3, 3], T1[:3, 3], o.speed_mm_s, plan.accel_mm_s2, xyz, timer.sent, timer.received,
                                position_tol_mm=o.position_tol_mm)
        reason = fit.reason
        if timer.error is not None:
            reason = f"position reads failed: {timer.error}"
        elif fit.ok and fit.sd_s * o.speed_mm_s > o.start_sd_max_mm:
            reason = (f"start_sd {fit.sd_s * 1e3:.3g} ms, {fit.sd_s * o.speed_mm_s:.3g} mm along the line at "
                      f"{o.speed_mm_s:g} mm/s, above {o.start_sd_max_mm:g} mm")
        segment = None
        if not reason:
            ramp_mm = 0.0 if plan.accel_configured else cruise_guard_mm(o.speed_mm_s, plan.accel_mm_s2)
            segment = PlannedSegment(T0, T1, fit.start_s, o.speed_mm_s, plan.accel_mm_s2, ramp_mm=ramp_mm,
                                     after_gap=plan.gap and bool(plan.segments), start_sd_s=fit.sd_s)
            if plan.segments:
                prev = PlannedTrack(plan.segments[-1:])
                if fit.start_s < prev.span_s[1]:
                    reason = (f"starts {1e3 * (prev.span_s[1] - fit.start_s):.3g} ms before pass {k} ends as "
                              f"planned (is [robot] accel_mm_s2 too low?)")
                    segment = None
        entry = {"pass": k + 1, **fit.to_json(), "reason": reason}
        if segment is None:
            plan.gap = True
        else:
            plan.segments.append(segment)
            plan.gap = False
        job.counts.pass_starts.append(entry)
        if reason:
            log.warning("sweep %s: pass %d gives no planned segment: %s", job.sweep_id, k + 1, reason)
        with recorder.lock:
            job.writer.write_motion(plan.motion_json(job.counts.pass_starts))

    @staticmethod
    def _check_abort(job: _Job, recorder: _Recorder | None = None) -> None:
        if recorder is not None and recorder.error is not None:
            raise recorder.error
        if job.abort.is_set():
            raise _Aborted(job.abort_reason or "aborted")

    def _end(self, job: _Job, robot, recorder: _Recorder | None, reason: str | None) -> None:
        """Stop recording, close the writer (everything written stays), store and publish the end."""
        if recorder is not None and recorder.is_alive():
            recorder.finish(None, job.options.drain_s + 10.0)  # one last drain: what arrived is kept
        if recorder is not None and recorder.is_alive() and reason is None:
            reason = "the recorder did not finish writing what arrived (the data written is kept)"
        if recorder is not None and recorder.error is not None and reason is None:
            reason = f"{type(recorder.error).__name__}: {recorder.error}"
        try:
            robot.stop_stream()
        except DriverError as e:
            log.warning("sweep %s: stopping the pose stream: %s", job.sweep_id, e)
        try:
            job.writer.close()
        except OSError as e:
            reason = reason or f"{type(e).__name__}: {e}"
        if job.plan is not None and recorder is not None:
            job.counts.scans_without_pose = _unposed(job.plan, recorder.scan_spans)
        state = SweepState.FAILED if reason is not None else SweepState.DONE
        job.state = state
        c = job.counts
        if state == SweepState.FAILED:
            log.warning("sweep %s failed: %s (%d scans, %d poses kept)", job.sweep_id, reason, c.scans, c.poses)
        self.events.publish(job.sweep_id, SweepFinished(state=state, scans=c.scans, poses=c.poses, reason=reason))
        self.store.update_sweep(job.sweep_id, state=state, counts=c.to_json(), reason=reason, finished=True)
        if job.on_end is not None:
            try:
                job.on_end(state, c, reason)
            except Exception:  # the sweep's own record is stored; its campaign's must not end the thread silently
                log.exception("sweep %s: recording its end in its campaign failed", job.sweep_id)


def _unposed(plan: _Plan, spans: list) -> dict:
    """The scans (first and last beam host times, s) the plan gives no pose (its time offset
    taken as 0), by the reason of the first beam without one: all of them without a segment."""
    if not spans:
        return {}
    if not plan.segments:
        return {"no_planned_motion": len(spans)}
    t = np.asarray(spans, dtype=float)
    track = PlannedTrack(plan.segments)
    first, last = track.at(t[:, 0]), track.at(t[:, 1])
    why = np.where(first.ok, last.reason, first.reason)
    out: dict = {}
    for r in why[~(first.ok & last.ok)]:
        _count(out, str(r))
    return dict(sorted(out.items()))


class _Aborted(DriverError):
    """The sweep was aborted (its reason is the message)."""


class RecordingBehind(DriverError):
    """After the last pass, the scans or poses stopped coming before one measured after the robot
    settled was written (a driver that fell too far behind, or went quiet at the end)."""


class _Unmeasured(DriverError):
    """No pass of a planned-motion sweep had its start measured (the reasons are the message)."""
