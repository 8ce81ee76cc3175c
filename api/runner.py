"""The stop-and-scan campaign runner: move, settle, scan, read the pose, check, persist, go on.

One runner per service (one cell, one arm): at most one campaign runs at a time, on a worker
thread. For each target of the campaign's plan:

1. ``robot.move_to(target, speed, timeout)``; the driver checks the workspace, orientation and
   speed limits and that the robot is armed before anything moves, and returns the settled pose;
2. wait ``settle_s`` more, then take ``scans_per_pose`` scans measured after the settle time on
   both clocks: the host stamp (the scanner's clock mapped by cellcal.timesync) and the device's
   own stamp against the settle time mapped to the device clock (``Scanner.device_time_at``,
   u32 wrap-aware), so no scan from the motion slips in; both are kept in the sample's ``extra``
   (``scan_device_us``, ``settle_device_us``) for a check against the device's own log;
3. read the pose again: if it moved by more than ``still_mm`` / ``still_deg`` while scanning, the
   pose is scanned again (up to ``retries`` times);
4. combine the scans beam by beam (median of the valid returns), check that it does not repeat
   the view of one of the last targets although the robot moved, that the corner is in it
   (cellcal.features) and that the fixture pose it implies through the pose agrees with the
   campaign's (cellcal.consistency: a stale view, another pose's scan, does neither); a sample
   failing a check is kept in ``rejected.jsonl`` with the reason, not in the samples. A scan
   whose corner is not found but whose face points the solve still uses (two faces, nearly
   parallel lines, too few lines: cellcal.partial.is_partial_candidate) is stored as a partial
   sample, its pose and stamps checked as for any sample, marked ``extra["corner"] = False``
   with the ``reason``; it has no corner pose, so the consistency check cannot judge it (the
   solve tests its points against the fitted planes instead, cellcal.partial);
5. append the sample (cellcal.dataset, fsynced) and update the campaign's status in the store.

``sample_count`` and the events' ``samples`` count every stored sample (the lines of
samples.jsonl, as for an imported campaign), ``partial`` the partial ones among them;
``min_samples`` counts corner samples only.

Both links are treated alike: a DriverConnectionError of the robot or the scanner, or no scan
for ``scan_timeout_s`` while the scanner streams, is a lost link (event ``link_lost``); robot
and scanner get ``reconnect_s`` to come back (the scanner counts as back when a scan arrives that
was received after the loss), then the target is taken again (``link_restored``), once.

Pause takes effect between poses; abort stops the arm at once. Every step is published as a
typed event (api.events) for the SSE endpoint; the Modbus status reads the job. A campaign whose service
died is marked ``interrupted`` at the next start and resumes at the first target without a
stored (or rejected) sample: nothing persisted is taken again or lost.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cellcal.consistency import FixtureConsistency, corner_pose_candidates, repeated_view
from cellcal.dataset import CampaignWriter, Sample, read_campaign
from cellcal.errors import CalibrationError, FeatureError
from cellcal.features import extract_corner
from cellcal.fixture import FixtureKind
from cellcal.geometry import rotation_error_deg
from cellcal.partial import is_partial_candidate
from cellcal.scan import Scan
from drivers.errors import DeviceStateError, DriverConnectionError, DriverError, DriverTimeout, MotionRefused

from .events import (
    CampaignInterrupted,
    EventLog,
    LinkLost,
    LinkRestored,
    MovedWhileScanning,
    Moving,
    ResumeSkipped,
    RunStarted,
    SampleStored,
    StateChanged,
    TargetRejected,
)
from .planning import SWEEP_MODE

__all__ = ["CampaignState", "RunOptions", "CampaignRunner", "RunnerBusy", "ScannerLinkLost", "median_scan",
           "device_after", "is_partial_sample", "PLAN_FILE", "REJECTED_FILE", "create_campaign"]

log = logging.getLogger("cellcal.runner")

PLAN_FILE = "plan.json"
REJECTED_FILE = "rejected.jsonl"
U32 = 1 << 32  # the scanner's device clock (time_since_startup_us) wraps here
# How long a pose waits for the scanner's clock map to be ready (a few seconds of streaming
# after a connect) before the run fails: without it no scan can be checked on the device clock.
CLOCK_READY_S = 5.0
# A new scan is compared with the views of this many previous targets (cellcal.consistency.
# repeated_view): a simulator or device that lags serves one of those.
RECENT_VIEWS = 3


def device_after(stamp_us: int, settle_us: int) -> bool:
    """True if the u32 device stamp ``stamp_us`` is at or after ``settle_us`` (modular difference
    in [0, 2**31): a stamp just after the wrap counts as after a settle time just before it)."""
    return (int(stamp_us) - int(settle_us)) % U32 < U32 >> 1


class CampaignState:
    """The states a campaign goes through (stored as its status)."""

    PLANNED = "planned"
    RUNNING = "running"
    PAUSED = "paused"
    DONE = "done"
    FAILED = "failed"
    ABORTED = "aborted"
    INTERRUPTED = "interrupted"
    ACTIVE = (RUNNING, PAUSED)
    #: a campaign's event stream ends at these (an interrupted one may be resumed by the service)
    FINAL = (DONE, FAILED, ABORTED)
    #: the run is over: a client following it stops at these
    ENDED = (DONE, FAILED, ABORTED, INTERRUPTED)
    RESUMABLE = (PLANNED, PAUSED, INTERRUPTED, FAILED, ABORTED)


class RunnerBusy(RuntimeError):
    """Another campaign is running (one cell, one arm)."""


class ScannerLinkLost(DriverConnectionError):
    """The scanner's link is lost: its driver said so, or it sent no usable scan in time."""

    device = "scanner"


def _next_scan(scanner, timeout_s: float):
    """scanner.next_scan; a scanner that sends nothing for timeout_s while it should stream, or
    whose driver reports its link down, is a lost scanner link (ScannerLinkLost)."""
    try:
        return scanner.next_scan(timeout_s)
    except DriverTimeout as e:
        raise ScannerLinkLost(f"the scanner sent no scan for {timeout_s:g} s while streaming: {e}") from e
    except DriverConnectionError as e:
        raise ScannerLinkLost(f"the scanner link is lost: {e}") from e


@dataclass(frozen=True)
class RunOptions:
    """speed_mm_s: TCP speed of every move; move_timeout_s: per move; settle_s: extra wait after
    the robot reports settled; scans_per_pose: scans combined per sample; scan_timeout_s: the
    longest wait for the next scan measured after the settle time (longer: the scanner link is
    lost); still_mm / still_deg: how far the pose may move while scanning; retries: re-scans
    of one pose before it counts as failed; min_samples: fewer corner samples (partial ones
    not counted) fail the run;
    reconnect_s: after a lost robot or scanner link, how long to try to connect again (and, for
    the scanner, to receive a scan again) before the run fails (the target is then taken again
    from the start, once; 0: fail at once)."""

    speed_mm_s: float = 250.0
    move_timeout_s: float = 60.0
    settle_s: float = 0.05
    scans_per_pose: int = 5
    scan_timeout_s: float = 2.0
    still_mm: float = 0.05
    still_deg: float = 0.005
    retries: int = 2
    min_samples: int = 6
    reconnect_s: float = 2.0

    def to_json(self) -> dict:
        return dict(self.__dict__)


def median_scan(scans: list[Scan]) -> Scan:
    """Beam-by-beam median of the valid returns of K scans of one pose (same fan); a beam with
    returns in fewer than half the scans has none (range 0)."""
    first = scans[0]
    R = np.stack([s.ranges_mm for s in scans]).astype(float)
    for k, s in enumerate(scans):
        if s.ranges_mm.shape != first.ranges_mm.shape or s.start_angle_rad != first.start_angle_rad or s.step_rad != first.step_rad:
            raise ValueError(f"scan {k} of the pose has another fan (beams, start or step) than scan 0")
    valid = R > 0
    Rn = np.where(valid, R, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # beams with no return at all: NaN, dropped below
        med = np.nanmedian(Rn, axis=0) if R.shape[0] > 1 else R[0]
    keep = valid.sum(axis=0) * 2 >= R.shape[0]
    out = np.where(keep & np.isfinite(med), med, 0.0)
    rssi = None
    if first.rssi is not None:
        rssi = np.median(np.stack([s.rssi for s in scans]).astype(float), axis=0)
    return Scan(out, first.start_angle_rad, first.step_rad, rssi=rssi)


@dataclass
class _Job:
    campaign_id: str
    directory: Path
    targets: np.ndarray
    options: RunOptions
    fixture_kind: FixtureKind
    #: the campaign's fixture-pose check (cellcal.consistency), built when the run starts
    consistency: FixtureConsistency | None = None
    #: the plan's CAD mount T_tool_lidar and nominal fixture pose T_base_corner (4, 4, mm), if known
    prior: dict = field(default_factory=dict)
    #: (name, T_base_tool, combined Scan) of the last targets scanned, for the repeated-view check
    recent_views: deque = field(default_factory=lambda: deque(maxlen=RECENT_VIEWS))
    pause: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)
    resume: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    state: str = CampaignState.RUNNING
    current: int = 0
    #: samples stored (corner and partial), partial ones among them, targets rejected
    accepted: int = 0
    partial: int = 0
    rejected: int = 0
    error: str | None = None
    interrupted: bool = False
    #: per handled pose: {"move_s", "scan_s", "pose_s", "overhead_s"}: motion, waiting for the
    #: scans, reading the pose after them, and the service's own work (combine, check, persist).
    timings: list = field(default_factory=list)


def create_campaign(store, directory: Path, targets: np.ndarray, options: RunOptions, meta: dict,
                    plan_id: str | None = None, *, T_tool_lidar_nominal=None, T_base_corner_nominal=None) -> str:
    """A new campaign in ``directory`` for ``targets`` (N, 4, 4 flange poses, base frame, mm):
    campaign.json from meta (fixture kind, robot, scanner), plan.json with the targets, the run
    options and, when given, the plan's CAD mount ``T_tool_lidar_nominal`` and nominal fixture
    pose ``T_base_corner_nominal`` (4, 4, mm; the per-sample consistency check starts from
    them), registered in the store as planned. Returns its id."""
    from api.store import new_id

    targets = np.asarray(targets, dtype=float).reshape(-1, 4, 4)
    campaign_id = new_id("cmp")
    directory = Path(directory) / campaign_id
    meta = {**meta, "campaign_id": campaign_id, "plan_id": plan_id, "acquired": "stop-and-scan"}
    CampaignWriter.create(directory, meta).close()
    plan = {"plan_id": plan_id, "targets": targets.tolist(), "options": options.to_json()}
    for key, T in (("T_tool_lidar_nominal", T_tool_lidar_nominal), ("T_base_corner_nominal", T_base_corner_nominal)):
        if T is not None:
            plan[key] = np.asarray(T, dtype=float).reshape(4, 4).tolist()
    tmp = directory / (PLAN_FILE + ".tmp")
    tmp.write_text(json.dumps(plan))
    os.replace(tmp, directory / PLAN_FILE)
    store.add_campaign(directory, CampaignState.PLANNED, 0, meta, campaign_id=campaign_id)
    return campaign_id


def is_partial_sample(sample: Sample) -> bool:
    """True for a partial sample (stored without a corner, see the module docstring)."""
    return sample.extra.get("corner") is False


def _done_targets(directory: Path) -> tuple[set[int], int, int, int]:
    """Target indices already handled (stored or rejected), and how many samples, partial ones
    among them, and rejected targets."""
    done: set[int] = set()
    campaign = read_campaign(directory)
    for s in campaign.samples:
        done.add(int(s.extra.get("target_index", s.index)))
    rejected = 0
    path = directory / REJECTED_FILE
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                done.add(int(json.loads(line)["target_index"]))
                rejected += 1
            except (ValueError, KeyError, TypeError):
                continue  # a line cut by a crash: that target is simply taken again
    return done, len(campaign.samples), sum(map(is_partial_sample, campaign.samples)), rejected


class CampaignRunner:
    """Runs campaigns on the cell's devices.

    ``devices``: an object with ``robot()`` and ``scanner()`` returning connected drivers
    (drivers.base.Robot / Scanner) or raising DriverError. ``store``: api.store.Store.
    ``events``: the EventLog the API streams.
    """

    def __init__(self, store, devices, events: EventLog | None = None):
        self.store = store
        self.devices = devices
        self.events = events or EventLog()
        self._lock = threading.Lock()
        self._job: _Job | None = None

    # --- lifecycle -------------------------------------------------------------------------

    def recover(self) -> list[str]:
        """At service start: campaigns left running or paused by a dead service are marked
        interrupted (their samples are on disk), sweep campaigns failed; returns their ids."""
        out = []
        for rec in self.store.campaigns():
            if rec.status in CampaignState.ACTIVE and rec.meta.get("mode") == SWEEP_MODE:
                # A sweep campaign (api/sweep_campaigns.py) is not resumed: its sweep record says
                # why it ended (api.sweeps.SweepRunner.recover), its data stays solvable.
                self.store.update_campaign(rec.id, status=CampaignState.FAILED)
                out.append(rec.id)
            elif rec.status in CampaignState.ACTIVE:
                n = len(read_campaign(rec.directory).samples)
                self.store.update_campaign(rec.id, status=CampaignState.INTERRUPTED, sample_count=n)
                self.events.publish(rec.id, CampaignInterrupted(samples=n))
                out.append(rec.id)
        return out

    def resume_interrupted(self) -> str | None:
        """Start the newest interrupted campaign again if the robot is armed; its id, or None
        (nothing interrupted, robot not armed or unreachable: said in an event)."""
        waiting = [r for r in self.store.campaigns() if r.status == CampaignState.INTERRUPTED]
        if not waiting:
            return None
        rec = waiting[0]
        try:
            st = self.devices.robot().state()
        except DriverError as e:
            self.events.publish(rec.id, ResumeSkipped(reason=f"{type(e).__name__}: {e}"))
            return None
        if not st.armed or st.fault:
            self.events.publish(rec.id, ResumeSkipped(reason=st.fault or "the robot is not armed"))
            return None
        try:
            self.start(rec.id)
        except (RunnerBusy, OSError, ValueError, KeyError) as e:  # runs on a thread of its own at start-up
            log.warning("resuming campaign %s failed: %s", rec.id, e)
            self.events.publish(rec.id, ResumeSkipped(reason=f"{type(e).__name__}: {e}"))
            return None
        return rec.id

    @property
    def job(self) -> _Job | None:
        return self._job

    def busy(self) -> bool:
        j = self._job
        return j is not None and j.thread is not None and j.thread.is_alive()

    def start(self, campaign_id: str) -> None:
        """Run (or resume) the stored campaign ``campaign_id`` from its first unhandled target."""
        rec = self.store.campaign(campaign_id)
        directory = Path(rec.directory)
        plan = json.loads((directory / PLAN_FILE).read_text())
        targets = np.asarray(plan["targets"], dtype=float).reshape(-1, 4, 4)
        options = RunOptions(**plan.get("options", {}))
        with self._lock:
            if self.busy():
                raise RunnerBusy(f"campaign {self._job.campaign_id} is {self._job.state}; one campaign runs at a time")
            if rec.status not in CampaignState.RESUMABLE:
                raise RunnerBusy(f"campaign {campaign_id} is {rec.status}; only a campaign that is "
                                 f"{', '.join(CampaignState.RESUMABLE)} can be started")
            meta = json.loads((directory / "campaign.json").read_text())
            kind = FixtureKind.parse(meta["fixture"]["kind"], f"{directory / 'campaign.json'}: fixture.kind")
            job = _Job(campaign_id, directory, targets, options, kind,
                       prior={k: plan[k] for k in ("T_tool_lidar_nominal", "T_base_corner_nominal") if k in plan})
            self._job = job
            self.store.update_campaign(campaign_id, status=CampaignState.RUNNING)
            job.thread = threading.Thread(target=self._run, args=(job,), name=f"campaign-{campaign_id}", daemon=True)
            job.thread.start()

    def pause(self) -> None:
        j = self._require_active("pause")
        j.pause.set()

    def resume(self) -> None:
        j = self._require_active("resume")
        j.pause.clear()
        j.resume.set()

    def abort(self) -> None:
        j = self._require_active("abort")
        j.abort.set()
        j.resume.set()
        try:
            self.devices.robot().stop()
        except DriverError as e:
            log.warning("abort: stopping the robot failed: %s", e)

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """The service is stopping: end a running campaign as interrupted (the arm stopped, the
        samples kept) so the next start can resume it."""
        j = self._job
        if j is None or not self.busy():
            return
        j.interrupted = True
        self.abort()
        self.wait(timeout_s)

    def wait(self, timeout_s: float) -> bool:
        """Block until the current job's thread ends (True) or timeout_s passes (a campaign's here,
        a sweep's in api.sweeps.SweepRunner, which shares this definition)."""
        j = self._job
        if j is None or j.thread is None:
            return True
        j.thread.join(timeout_s)
        return not j.thread.is_alive()

    def _require_active(self, what: str) -> _Job:
        j = self._job
        if j is None or not self.busy():
            raise RunnerBusy(f"cannot {what}: no campaign is running")
        return j

    # --- the run ---------------------------------------------------------------------------

    def _set_state(self, job: _Job, state: str, *, error: str | None = None, target: int | None = None) -> None:
        job.state = state
        if state == CampaignState.FAILED:
            log.warning("campaign %s failed: %s", job.campaign_id, error or job.error)
        else:
            log.info("campaign %s: %s (%d samples)", job.campaign_id, state, job.accepted)
        # The event first: a reader that sees the final status in the store finds its event.
        self.events.publish(job.campaign_id, StateChanged(state=state, samples=job.accepted, error=error, target=target,
                                                          partial=job.partial or None))
        self.store.update_campaign(job.campaign_id, status=state, sample_count=job.accepted)

    @staticmethod
    def _ended(job: _Job) -> str:
        return CampaignState.INTERRUPTED if job.interrupted else CampaignState.ABORTED

    def _run(self, job: _Job) -> None:
        try:
            self._run_targets(job)
        except Exception as e:  # the thread must leave a state behind, whatever happened
            log.exception("campaign %s failed", job.campaign_id)
            job.error = f"{type(e).__name__}: {e}"
            self._set_state(job, CampaignState.FAILED, error=job.error)

    def _run_targets(self, job: _Job) -> None:
        done, job.accepted, job.partial, job.rejected = _done_targets(job.directory)
        n = len(job.targets)
        self.events.publish(job.campaign_id, RunStarted(targets=n, already=len(done), samples=job.accepted))
        job.consistency = self._consistency(job)
        robot = self.devices.robot()
        scanner = self.devices.scanner()
        with CampaignWriter.open(job.directory) as writer:
            for i in range(n):
                if i in done:
                    continue
                job.current = i
                if job.pause.is_set():
                    self._set_state(job, CampaignState.PAUSED, target=i)
                    while job.pause.is_set() and not job.abort.is_set():
                        job.resume.wait(0.2)
                        job.resume.clear()
                    if not job.abort.is_set():
                        self._set_state(job, CampaignState.RUNNING, target=i)
                if job.abort.is_set():
                    self._set_state(job, self._ended(job), target=i)
                    return
                relinked = False
                while True:
                    try:
                        self._take(job, writer, robot, scanner, i)
                    except MotionRefused as e:
                        self._reject(job, i, None, f"move refused: {e}")
                    except DriverError as e:
                        if job.abort.is_set():
                            self._set_state(job, self._ended(job), target=i)
                            return
                        job.error = f"target {i}: {type(e).__name__}: {e}"
                        if isinstance(e, DriverConnectionError) and not relinked and job.options.reconnect_s > 0:
                            # A link that comes back within reconnect_s (a stalled stream, a
                            # switch hiccup) costs one target's time, not the campaign.
                            relinked = True
                            devices, why = self._relink(job, i, e)
                            if devices is not None:
                                robot, scanner = devices
                                continue
                            if why:
                                job.error = f"target {i}: {type(e).__name__}: {e}; {why}"
                        if job.abort.is_set():
                            self._set_state(job, self._ended(job), target=i)
                            return
                        self._set_state(job, CampaignState.FAILED, error=job.error, target=i)
                        return
                    break
        if job.accepted - job.partial < job.options.min_samples:
            job.error = (f"only {job.accepted - job.partial} of {n} targets gave a usable corner sample "
                         f"(need {job.options.min_samples}; {job.partial} partial)")
            self._set_state(job, CampaignState.FAILED, error=job.error)
            return
        self._set_state(job, CampaignState.DONE)

    @staticmethod
    def _consistency(job: _Job) -> FixtureConsistency:
        """The campaign's fixture-pose check, with the samples stored before (a resumed run)
        taken in as accepted."""
        check = FixtureConsistency(job.fixture_kind, job.prior.get("T_tool_lidar_nominal"),
                                   job.prior.get("T_base_corner_nominal"))
        for s in read_campaign(job.directory).samples:
            if is_partial_sample(s):
                continue  # no corner: nothing to judge a fixture pose by
            try:
                cand = corner_pose_candidates(s.scan, extract_corner(s.scan, job.fixture_kind, scan_id=s.index), s.index)
            except CalibrationError:
                continue  # a stored sample whose corner is not found: cellcal.solve skips it with its reason
            v = check.check(s.T_base_tool, cand)
            if v.ok:
                check.accept(s.T_base_tool, cand, v)
        return check

    def _relink(self, job: _Job, i: int, lost: DriverError):
        """Connect robot and scanner again within ``reconnect_s``: ((robot, scanner), None), or
        (None, what did not come back) if the links did not (or the run was aborted meanwhile).
        The scanner is back only when a scan received after the loss arrives."""
        device = "scanner" if getattr(lost, "device", None) == "scanner" else "robot"
        self.events.publish(job.campaign_id, LinkLost(target=i, device=device, error=f"{type(lost).__name__}: {lost}"))
        log.warning("campaign %s, target %d: %s; connecting again", job.campaign_id, i, lost)
        t_lost = time.time()
        t0 = time.monotonic()
        deadline = t0 + job.options.reconnect_s
        why = f"the {device} link did not come back within {job.options.reconnect_s:g} s"
        while not job.abort.is_set():
            try:
                robot = self.devices.robot()
                if not robot.state().connected:
                    raise DriverConnectionError("the robot is not connected")
                try:
                    scanner = self.devices.scanner()
                    left = deadline - time.monotonic()
                    s = scanner.next_scan(max(0.05, min(0.5, left)))
                except DriverError as e:
                    raise ScannerLinkLost(f"the scanner: {e}") from e
                if s.receive_stamp_s >= t_lost:
                    self.events.publish(job.campaign_id, LinkRestored(target=i, device=device,
                                                                     outage_s=round(time.monotonic() - t0, 3)))
                    return (robot, scanner), None
                # a scan buffered before the loss is no sign of life: read on
                if time.monotonic() >= deadline:
                    return None, "the scanner sent no scan received after the loss"
                continue
            except DriverError as e:
                log.info("reconnect: %s", e)
                why = f"the links did not come back within {job.options.reconnect_s:g} s: {type(e).__name__}: {e}"
            if time.monotonic() >= deadline:
                return None, why
            job.abort.wait(0.2)  # a connect attempt may be costly (the UR driver starts a process)
        return None, None

    @staticmethod
    def _settle_device_us(job: _Job, scanner, t_settle: float) -> int:
        """The settle time on the scanner's device clock (u32 us). While the driver's clock map is
        not ready, scans are read and dropped (they cannot be checked) for up to CLOCK_READY_S."""
        deadline = time.monotonic() + CLOCK_READY_S
        while True:
            try:
                return int(scanner.device_time_at(t_settle)) % U32
            except DeviceStateError as e:
                if time.monotonic() >= deadline:
                    raise DeviceStateError(f"the scanner's clock map is not ready after {CLOCK_READY_S:g} s: {e}") from e
                if job.abort.is_set():
                    raise DriverError("aborted") from e
                try:
                    scanner.next_scan(0.1)  # a driver may deliver none until its map is ready
                except DriverTimeout:
                    pass
                except DriverConnectionError as lost:
                    raise ScannerLinkLost(f"the scanner link is lost: {lost}") from lost

    def _take(self, job: _Job, writer: CampaignWriter, robot, scanner, i: int) -> None:
        o = job.options
        n = len(job.targets)
        t_start = time.perf_counter()
        st = robot.state()
        if not st.connected:
            raise DriverConnectionError(f"the robot link is lost: {st.fault or 'not connected'}")
        if not st.armed or st.fault:
            # The robot's state, not this target, stops the run: fail it rather than reject
            # every remaining target one by one.
            why = st.fault or "not armed"
            raise DeviceStateError(f"the robot cannot move: {why}")
        self.events.publish(job.campaign_id, Moving(target=i, of=n))
        settled = robot.move_to(job.targets[i], o.speed_mm_s, o.move_timeout_s)
        t_moved = time.perf_counter()
        scan_s = pose_s = 0.0
        for attempt in range(o.retries + 1):
            if job.abort.is_set():
                raise DriverError("aborted")
            t_wait = time.perf_counter()
            time.sleep(o.settle_s)
            t_settle = time.time()
            settle_us = self._settle_device_us(job, scanner, t_settle)
            try:
                scanner.latest()  # drop what was buffered during the move
            except DriverError as e:
                raise ScannerLinkLost(f"the scanner link is lost: {e}") from e
            stamped = []
            # A scan measured before the settle time does not count: with none measured after it
            # for scan_timeout_s (a stream that stalled, or lags behind), the scanner link is lost.
            fresh_by = time.monotonic() + o.scan_timeout_s
            while len(stamped) < o.scans_per_pose:
                left = fresh_by - time.monotonic()
                if left <= 0:
                    raise ScannerLinkLost(f"the scanner delivered no scan measured after the settle time "
                                            f"within {o.scan_timeout_s:g} s")
                s = _next_scan(scanner, left)
                if s.scan_stamp_s >= t_settle and device_after(s.time_since_startup_us, settle_us):
                    stamped.append(s)
                    fresh_by = time.monotonic() + o.scan_timeout_s
            t_scanned = time.perf_counter()
            after = self._pose_after_scans(robot)
            t_pose = time.perf_counter()
            scan_s += t_scanned - t_wait
            pose_s += t_pose - t_scanned
            moved_mm = float(np.linalg.norm(after.T_base_tool[:3, 3] - settled.T_base_tool[:3, 3]))
            moved_deg = rotation_error_deg(after.T_base_tool[:3, :3], settled.T_base_tool[:3, :3])
            if moved_mm <= o.still_mm and moved_deg <= o.still_deg:
                break
            self.events.publish(job.campaign_id, MovedWhileScanning(target=i, moved_mm=moved_mm, moved_deg=moved_deg,
                                                                   attempt=attempt))
            settled = after
        else:
            self._reject(job, i, None, f"the robot kept moving while scanning ({moved_mm:.3f} mm, {moved_deg:.4f} deg)")
            return
        timing = {"move_s": t_moved - t_start, "scan_s": scan_s, "pose_s": pose_s}
        scan = median_scan([s.scan for s in stamped])
        repeated = repeated_view(scan, settled.T_base_tool, list(job.recent_views))
        job.recent_views.append((f"target {i}", settled.T_base_tool, scan))
        if repeated is not None:
            self._reject(job, i, scan, repeated)
            job.timings.append({**timing, "overhead_s": time.perf_counter() - t_start - sum(timing.values())})
            return
        try:
            feature = extract_corner(scan, job.fixture_kind, scan_id=f"target {i}")
            candidates = corner_pose_candidates(scan, feature, scan_id=f"target {i}")
        except CalibrationError as e:
            reason = e.reason if isinstance(e, FeatureError) else str(e)
            if isinstance(e, FeatureError) and is_partial_candidate(scan, reason):
                self._store(job, writer, i, settled, stamped, settle_us, scan, {"corner": False, "reason": reason})
            else:
                self._reject(job, i, scan, str(e))
            job.timings.append({**timing, "overhead_s": time.perf_counter() - t_start - sum(timing.values())})
            return
        verdict = job.consistency.check(settled.T_base_tool, candidates)
        if not verdict.ok:
            self._reject(job, i, scan, verdict.reason, consistency=verdict.to_json())
            job.timings.append({**timing, "overhead_s": time.perf_counter() - t_start - sum(timing.values())})
            return
        self._store(job, writer, i, settled, stamped, settle_us, scan, {"consistency": verdict.to_json()})
        job.consistency.accept(settled.T_base_tool, candidates, verdict)
        job.timings.append({**timing, "overhead_s": time.perf_counter() - t_start - sum(timing.values())})

    def _store(self, job: _Job, writer: CampaignWriter, i: int, settled, stamped: list, settle_us: int, scan: Scan,
               extra: dict) -> None:
        """Append target i's sample (settled pose, the combined scan of the stamped scans, their
        stamps; ``extra`` added: the consistency verdict, or the partial marks), count it in the
        store and publish SampleStored."""
        sample = Sample(
            index=writer.next_index, T_base_tool=settled.T_base_tool, scan=scan,
            robot_stamp_s=settled.host_stamp_s,
            scan_stamp_s=float(np.median([s.scan_stamp_s for s in stamped])),
            extra={"target_index": i, "scans_combined": len(stamped),
                   "controller_stamp_s": settled.controller_stamp_s,
                   "scan_counters": [s.scan_counter for s in stamped],
                   "scan_device_us": [int(s.time_since_startup_us) for s in stamped],
                   "settle_device_us": settle_us, **extra},
        )
        writer.append(sample)
        job.accepted += 1
        partial = is_partial_sample(sample)
        job.partial += partial
        self.store.update_campaign(job.campaign_id, sample_count=job.accepted)
        n = len(job.targets)
        self.events.publish(job.campaign_id, SampleStored(target=i, of=n, samples=job.accepted,
                                                          progress=round(100.0 * (i + 1) / n, 1),
                                                          partial=job.partial or None,
                                                          reason=extra.get("reason") if partial else None))

    @staticmethod
    def _pose_after_scans(robot, attempts: int = 3):
        """The pose read after the scans; a read that times out is tried again (a pause on a
        busy network is not a lost link), a lost link is not."""
        for k in range(attempts):
            try:
                return robot.pose()
            except DriverTimeout:
                if k == attempts - 1:
                    raise
                log.info("pose read timed out; reading again")

    def _reject(self, job: _Job, i: int, scan: Scan | None, reason: str, **detail) -> None:
        rec = {"target_index": i, "reason": reason, "time_s": time.time(), **detail}
        if scan is not None:
            rec["scan"] = {"start_angle_deg": math.degrees(scan.start_angle_rad), "step_deg": math.degrees(scan.step_rad),
                           "ranges_mm": scan.ranges_mm.tolist()}
        with open(job.directory / REJECTED_FILE, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        job.rejected += 1
        self.events.publish(job.campaign_id, TargetRejected(target=i, of=len(job.targets), reason=reason))
