"""The one simulated robot both controller fakes move (drivers/sim/abb.py, drivers/sim/ur.py).

:class:`SimMotion` holds the flange pose T_base_tool (4, 4, base frame, mm) and moves it to a
target along a straight line (position) and a geodesic (orientation), with a trapezoidal
profile that respects a linear speed and acceleration (mm/s, mm/s^2) and a rotational speed and
acceleration (rad/s, rad/s^2) at once, so a move takes time and the pose changes smoothly while
it moves. ``stop`` decelerates along the path at the acceleration limit, as a category-1/2 stop
does; a protective stop uses the same ramp and then latches until it is cleared.

A move is one :class:`Segment`: start pose, end pose and the time law (:class:`Profile`, with its
start time on CLOCK_MONOTONIC, which every process on one host shares, and any stop ramp). The
segment is the one definition of where the arm is at any time: the robot fakes read it and the
scanner fake (drivers/sim/scanner.py) evaluates the same code on a copy, so a scan shows the
cell as it was at the scan's own measuring time. :class:`ScannerLink` tells the scanner fake
each segment (and each change of it, a stop) on its control port, and promises a horizon: "no
motion change before t" (``{"cmd": "until", "t": t}``). The arm keeps that promise: a move or a
stop commanded now takes effect at the promised time at the earliest (``lead_s``, 50 ms), so the
scanner fake never renders a time whose motion it does not yet know, and holds (or refuses) the
scans past the horizon when the robot fake or the link falls behind.

``motion_log``: a JSON-lines file of every segment as it ended (start and end on the host wall
clock and CLOCK_MONOTONIC, start and end flange poses), the truth drivers/sim/truth.py checks a
campaign against.

Time is ``time.monotonic`` unless a clock is passed in (tests pass a fake clock).
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from cellcal.geometry import exp_so3, log_so3

__all__ = ["MotionSettings", "Profile", "Segment", "SimMotion", "ScannerLink", "MotionLog", "pseudo_joints_deg"]


@dataclass(frozen=True)
class MotionSettings:
    """Dynamic limits of the simulated arm (defaults: an IRB 4600 / UR10e at a careful pace).
    ``max_speed_mm_s`` caps any requested speed; ``pose_noise_mm`` / ``pose_noise_deg``: sd of
    the noise on *reported* poses (0 = exact)."""

    max_speed_mm_s: float = 1000.0
    accel_mm_s2: float = 2000.0
    rot_speed_rad_s: float = math.radians(90.0)
    rot_accel_rad_s2: float = math.radians(360.0)
    pose_noise_mm: float = 0.0
    pose_noise_deg: float = 0.0


class Profile:
    """Trapezoidal time law u(t) in [0, 1] for one move, with an optional stop ramp.

    ``t0``: start, s on the motion clock (CLOCK_MONOTONIC in the fakes); ``u_speed`` (1/s) and
    ``u_accel`` (1/s^2): the path-normalised speed and acceleration limits. Serialised with
    :meth:`to_dict` and rebuilt with :meth:`from_dict` from the same numbers, so another process
    evaluates exactly the same law."""

    def __init__(self, t0: float, u_speed: float, u_accel: float):
        self.t0 = float(t0)
        self.u_speed = float(u_speed)
        self.a = float(u_accel)
        # Triangle profile when the path is too short to reach the cruise speed.
        v = min(self.u_speed, math.sqrt(self.a))
        self.v = v
        self.t_acc = v / self.a
        self.t_cruise = max(0.0, (1.0 - v * self.t_acc) / v)
        self.duration = 2 * self.t_acc + self.t_cruise
        self.stop_at: float | None = None
        self.stop_u = 0.0
        self.stop_du = 0.0

    def _nominal(self, t: float) -> tuple[float, float]:
        s = t - self.t0
        if s <= 0:
            return 0.0, 0.0
        if s < self.t_acc:
            return 0.5 * self.a * s * s, self.a * s
        u_acc = 0.5 * self.a * self.t_acc ** 2
        if s < self.t_acc + self.t_cruise:
            return u_acc + self.v * (s - self.t_acc), self.v
        r = self.duration - s
        if r <= 0:
            return 1.0, 0.0
        return 1.0 - 0.5 * self.a * r * r, self.a * r

    def at(self, t: float) -> tuple[float, float]:
        """(u, du/dt) at time t."""
        if self.stop_at is None or t <= self.stop_at:
            return self._nominal(t)
        s = min(t - self.stop_at, self.stop_du / self.a)
        return self.stop_u + self.stop_du * s - 0.5 * self.a * s * s, max(0.0, self.stop_du - self.a * s)

    def end_time(self) -> float:
        if self.stop_at is None:
            return self.t0 + self.duration
        return self.stop_at + self.stop_du / self.a

    def stop(self, t: float) -> None:
        if self.stop_at is not None:
            return
        u, du = self._nominal(t)
        # Decelerating from du over du/a never overshoots the nominal end (the nominal ramp is
        # no steeper), so the stopped path stays on the planned line.
        self.stop_at, self.stop_u, self.stop_du = t, u, du

    def to_dict(self) -> dict:
        return {"t0": self.t0, "u_speed": self.u_speed, "u_accel": self.a, "stop_at": self.stop_at}

    @classmethod
    def from_dict(cls, d: dict) -> Profile:
        p = cls(float(d["t0"]), float(d["u_speed"]), float(d["u_accel"]))
        if d.get("stop_at") is not None:
            p.stop(float(d["stop_at"]))
        return p


class Segment:
    """One motion segment: from T0 to T1 ((4, 4) flange poses, base frame, mm) along a line and a
    geodesic by ``profile`` (None: at rest at T0 from ``t_start`` on). Before its start the arm
    is at T0, after its end at :meth:`end_pose`."""

    def __init__(self, seg_id: int, T0: np.ndarray, T1: np.ndarray, profile: Profile | None,
                 t_start: float | None = None):
        self.id = int(seg_id)
        self.T0 = np.array(T0, dtype=float)
        self.T1 = np.array(T1, dtype=float)
        self.dp = self.T1[:3, 3] - self.T0[:3, 3]
        self.w = log_so3(self.T0[:3, :3].T @ self.T1[:3, :3]) if profile is not None else np.zeros(3)
        self.profile = profile
        self.t_start = float(profile.t0 if profile is not None else (t_start if t_start is not None else -math.inf))
        self._end: tuple[float | None, np.ndarray] | None = None

    def _at_u(self, u: float) -> np.ndarray:
        if u == 0.0:
            return self.T0.copy()
        T = np.eye(4)
        T[:3, :3] = self.T0[:3, :3] @ exp_so3(u * self.w)
        T[:3, 3] = self.T0[:3, 3] + u * self.dp
        return T

    def end_time(self) -> float:
        return self.t_start if self.profile is None else self.profile.end_time()

    def end_pose(self) -> np.ndarray:
        """(4, 4) pose once the segment has ended (cached until a stop changes the end)."""
        if self.profile is None:
            return self.T0.copy()
        key = self.profile.stop_at
        if self._end is None or self._end[0] != key:
            self._end = (key, self._at_u(self.profile.at(self.profile.end_time())[0]))
        return self._end[1].copy()

    def pose_at(self, t: float) -> tuple[np.ndarray, float]:
        """(pose (4, 4), du/dt) at time t, s on the motion clock."""
        if self.profile is None:
            return self.T0.copy(), 0.0
        if t >= self.profile.end_time():
            return self.end_pose(), 0.0
        u, du = self.profile.at(t)
        return self._at_u(u), du

    def moving_at(self, t: float) -> bool:
        """True while the arm is in motion (strictly between the start and the end)."""
        return self.profile is not None and self.profile.t0 < t < self.profile.end_time()

    def to_dict(self) -> dict:
        return {"id": self.id, "T0": self.T0.tolist(), "T1": self.T1.tolist(), "t_start": self.t_start,
                "profile": None if self.profile is None else self.profile.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> Segment:
        T0 = np.array(d["T0"], dtype=float).reshape(4, 4)
        T1 = np.array(d["T1"], dtype=float).reshape(4, 4)
        if not (np.all(np.isfinite(T0)) and np.all(np.isfinite(T1))):
            raise ValueError("segment poses must be finite")
        prof = d.get("profile")
        return cls(int(d["id"]), T0, T1, None if prof is None else Profile.from_dict(prof), float(d["t_start"]))


class SimMotion:
    """The simulated arm. Thread-safe: the fakes' protocol threads read and command it at once.

    ``T_home``: (4, 4) initial flange pose, base frame, mm. ``on_settled``: called with the final
    pose (4, 4) once a move has ended (or been stopped), before :meth:`moving` turns False for
    the callers waiting in :meth:`wait_settled`. ``link``: a :class:`ScannerLink` told every
    segment; with one, commands take effect at the promised horizon at the earliest (module
    docstring) and the fakes' loops call :meth:`heartbeat`. ``motion_log``: path of the segment
    log (module docstring).
    """

    def __init__(self, T_home: np.ndarray, settings: MotionSettings = MotionSettings(), *,
                 clock=time.monotonic, on_settled=None, seed: int = 0, link: ScannerLink | None = None,
                 motion_log: str | None = None):
        self.settings = settings
        self._clock = clock
        self._lock = threading.RLock()
        self._settled = threading.Condition(self._lock)
        T_home = np.array(T_home, dtype=float)
        self._seg = Segment(0, T_home, T_home, None, t_start=clock())
        self._next_id = 1
        self._active = False  # a move segment that has not ended yet
        self._promised = -math.inf  # no motion change before this time (told to the link)
        self._on_settled = on_settled
        self._settle_reported = True
        self.protective_stop = False
        self.moves_started = 0
        self._rng = np.random.default_rng(seed)
        self._link = link
        self._log = MotionLog(motion_log) if motion_log else None
        if link is not None:
            link.attach(self._seg)

    # --- reading ---------------------------------------------------------------------------

    def _pose_locked(self, t: float) -> tuple[np.ndarray, float]:
        return self._seg.pose_at(t)

    def pose(self, t: float | None = None) -> np.ndarray:
        """True flange pose (4, 4, mm) at time t (default now)."""
        with self._lock:
            self._poll_locked()
            return self._pose_locked(self._clock() if t is None else t)[0]

    def segment(self) -> dict:
        """The current segment as sent to the scanner fake (:meth:`Segment.to_dict`)."""
        with self._lock:
            return self._seg.to_dict()

    def reported_pose(self, t: float | None = None) -> np.ndarray:
        """The pose as the controller reports it: true pose plus the configured noise."""
        T = self.pose(t)
        s = self.settings
        if s.pose_noise_mm > 0 or s.pose_noise_deg > 0:
            with self._lock:
                T[:3, 3] += self._rng.normal(0.0, s.pose_noise_mm, 3)
                T[:3, :3] = T[:3, :3] @ exp_so3(self._rng.normal(0.0, math.radians(s.pose_noise_deg), 3))
        return T

    def tcp_speed(self, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(linear velocity (3,) mm/s, angular velocity (3,) rad/s), base frame."""
        with self._lock:
            t = self._clock() if t is None else t
            seg = self._seg
            _, du = seg.pose_at(t)
            return seg.dp * du, (seg.T0[:3, :3] @ seg.w) * du

    def moving(self, t: float | None = None) -> bool:
        """True from a move's command until its end (a move waiting for its start counts)."""
        with self._lock:
            self._poll_locked(t)
            return self._active

    # --- commanding ------------------------------------------------------------------------

    def _effective_time_locked(self) -> float:
        """When a command given now takes effect: now, or the horizon promised to the scanner."""
        return max(self._clock(), self._promised)

    def _replace_locked(self, seg: Segment, active: bool, t_end_old: float) -> None:
        old = self._seg
        if self._active and self._log is not None:
            self._log.write(old, t_end_old, self._pose_locked(t_end_old)[0], replaced=True)
        self._seg = seg
        self._active = active
        self._settle_reported = False
        self.moves_started += 1
        if self._link is not None:
            self._link.segment(seg)

    def start_move(self, T_target: np.ndarray, speed_mm_s: float) -> float:
        """Start a move to T_target (4, 4, mm) at up to speed_mm_s (capped by the settings);
        returns its nominal duration, s. A move in progress is replaced from where it is."""
        s = self.settings
        T_target = np.asarray(T_target, dtype=float)
        if not (speed_mm_s > 0 and math.isfinite(speed_mm_s)):
            raise ValueError(f"speed {speed_mm_s} mm/s must be a positive number")
        with self._lock:
            if self.protective_stop:
                raise RuntimeError("protective stop: clear it before moving")
            t_s = self._effective_time_locked()
            T_now, _ = self._pose_locked(t_s)
            dp = T_target[:3, 3] - T_now[:3, 3]
            w = log_so3(T_now[:3, :3].T @ T_target[:3, :3])
            L = float(np.linalg.norm(dp))
            th = float(np.linalg.norm(w))
            v = min(speed_mm_s, s.max_speed_mm_s)
            seg_id = self._next_id
            self._next_id += 1
            if L < 1e-9 and th < 1e-12:
                self._replace_locked(Segment(seg_id, T_now, T_now, None, t_start=t_s), False, t_s)
                if self._log is not None:
                    self._log.write(self._seg, t_s, T_now)
                self._poll_locked()
                return 0.0
            # The slower of the two limits sets the pace for the whole path.
            u_speed = min(v / L if L > 0 else math.inf, s.rot_speed_rad_s / th if th > 0 else math.inf)
            u_accel = min(s.accel_mm_s2 / L if L > 0 else math.inf, s.rot_accel_rad_s2 / th if th > 0 else math.inf)
            seg = Segment(seg_id, T_now, T_target, Profile(t_s, u_speed, u_accel))
            self._replace_locked(seg, True, t_s)
            return seg.profile.duration

    def stop(self) -> None:
        """Decelerate to a stop along the path (from the promised horizon at the earliest)."""
        with self._lock:
            self._poll_locked()
            if self._active and self._seg.profile.stop_at is None:
                self._seg.profile.stop(self._effective_time_locked())
                if self._link is not None:
                    self._link.segment(self._seg)

    def trigger_protective_stop(self) -> None:
        """Stop (with the ramp) and refuse motion until :meth:`clear_protective_stop`."""
        with self._lock:
            self.protective_stop = True
            self.stop()

    def clear_protective_stop(self) -> None:
        with self._lock:
            self.protective_stop = False

    def heartbeat(self) -> None:
        """Promise the scanner fake the horizon ``now + link.lead_s`` (no motion change before
        it), at most every ``link.heartbeat_s``; the fakes' loops call this every cycle."""
        link = self._link
        if link is None:
            return
        with self._lock:
            self._poll_locked()
            until = self._clock() + link.lead_s
            if until - self._promised >= link.heartbeat_s:
                self._promised = until
                link.until(until)

    def poll(self) -> None:
        """Finish a move whose time is up (calls on_settled). The fakes call this from their
        streaming loops; every reader calls it too."""
        with self._lock:
            self._poll_locked()

    def _poll_locked(self, t: float | None = None) -> None:
        t = self._clock() if t is None else t
        if self._active and t >= self._seg.end_time():
            self._active = False
            if self._log is not None:
                self._log.write(self._seg, self._seg.end_time(), self._seg.end_pose())
        if not self._active and not self._settle_reported:
            self._settle_reported = True
            if self._on_settled is not None:
                self._on_settled(self._seg.end_pose())
            self._settled.notify_all()

    def wait_settled(self, timeout_s: float) -> bool:
        """Block until no move is in progress (True) or timeout_s passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                self._poll_locked()
                if not self._active:
                    return True
                left = min(deadline - time.monotonic(), self._seg.end_time() - self._clock())
                if deadline - time.monotonic() <= 0:
                    return False
                self._settled.wait(max(1e-3, min(left, 0.05)))

    def close(self) -> None:
        """Log the segment in progress (if any) and close the motion log."""
        with self._lock:
            if self._log is not None:
                if self._active:
                    self._log.write(self._seg, self._seg.end_time(), self._seg.end_pose(), in_progress=True)
                self._log.close()


class MotionLog:
    """JSON lines, one per ended segment: ``id``, ``start_s`` / ``end_s`` (host wall clock, s),
    ``start_mono`` / ``end_mono`` (CLOCK_MONOTONIC, s), ``T_start`` / ``T_end`` ((4, 4) flange
    poses, base frame, mm), ``segment`` (:meth:`Segment.to_dict`: the time law on
    CLOCK_MONOTONIC, so a checker finds where the arm was at any instant), and ``replaced`` /
    ``in_progress`` when it did not end at rest. Flushed per line, so a reader sees the segments
    ended so far."""

    def __init__(self, path: str):
        self._fh = open(path, "a", encoding="utf-8")
        self._wall_minus_mono = time.time() - time.monotonic()

    def write(self, seg: Segment, t_end: float, T_end: np.ndarray, *, replaced: bool = False,
              in_progress: bool = False) -> None:
        t0 = seg.t_start if math.isfinite(seg.t_start) else t_end
        row = {"id": seg.id, "start_s": round(t0 + self._wall_minus_mono, 6),
               "end_s": round(t_end + self._wall_minus_mono, 6), "start_mono": round(t0, 6),
               "end_mono": round(t_end, 6), "T_start": np.round(seg.T0, 6).tolist(),
               "T_end": np.round(T_end, 6).tolist(), "segment": seg.to_dict()}
        if replaced:
            row["replaced"] = True
        if in_progress:
            row["in_progress"] = True
        if not self._fh.closed:
            self._fh.write(json.dumps(row) + "\n")
            self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def pseudo_joints_deg(T_base_tool: np.ndarray) -> np.ndarray:
    """Six joint values (deg) for a flange pose, for the fakes' joint readings.

    Not inverse kinematics: a smooth, deterministic stand-in (base yaw from the position, the
    rest from position and orientation) so joint streams change while the arm moves. cellcal
    never calibrates from joint values.
    """
    T = np.asarray(T_base_tool, dtype=float)
    p = T[:3, 3]
    rv = np.degrees(log_so3(T[:3, :3]))
    return np.array([
        math.degrees(math.atan2(p[1], p[0])),
        -30.0 + 0.02 * p[2],
        20.0 + 0.01 * math.hypot(p[0], p[1]),
        rv[0] / 2.0,
        rv[1] / 2.0,
        rv[2] / 2.0,
    ])


class ScannerLink:
    """Tells a fake scanner's JSON control port (drivers/sim/scanner.py) the arm's trajectory:
    ``{"cmd": "segment", "segment": {...}}`` for every new or changed segment and ``{"cmd":
    "until", "t": t}`` for every horizon promised (module docstring), in the order they were
    made. A thread of its own sends them, so the robot fake never waits on the scanner; after a
    (re)connection it first sends ``{"cmd": "trajectory", "segment": {...}, "until": t}`` with
    the current state, which the scanner takes as the truth from that segment's start on (what
    it missed in between it refuses to render). Failures are counted, never raised: the robot
    fake must not die because the scanner fake restarted.

    ``lead_s``: how far ahead of now the horizon is promised (the delay a command may take
    effect with); ``heartbeat_s``: the step in which it advances."""

    def __init__(self, host: str, port: int, *, lead_s: float = 0.05, heartbeat_s: float = 0.01,
                 timeout_s: float = 2.0, retry_s: float = 0.2):
        if not (0 < heartbeat_s < lead_s):
            raise ValueError(f"heartbeat_s {heartbeat_s} must be in (0, lead_s = {lead_s})")
        self.address = (host, int(port))
        self.lead_s = float(lead_s)
        self.heartbeat_s = float(heartbeat_s)
        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self._cond = threading.Condition()
        self._queue: list[dict] = []
        self._current: dict | None = None
        self._until = -math.inf
        self._reset = True
        self._closed = False
        self._busy = False
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.acknowledged = 0
        self.refused = 0
        self.failures = 0
        self.last_error = ""

    def attach(self, seg: Segment) -> None:
        """The arm's initial segment; starts the sending thread."""
        with self._cond:
            self._current = seg.to_dict()
            self._reset = True
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="scanner-link", daemon=True)
                self._thread.start()
            self._cond.notify()

    def segment(self, seg: Segment) -> None:
        """Queue a new or changed segment (called under the arm's lock, in order)."""
        d = seg.to_dict()
        with self._cond:
            self._current = d
            self._queue.append({"cmd": "segment", "segment": d})
            self._cond.notify()

    def until(self, t: float) -> None:
        """Queue the promise "no motion change before t" (s, CLOCK_MONOTONIC)."""
        with self._cond:
            self._until = t
            if self._queue and self._queue[-1]["cmd"] == "until":
                self._queue[-1] = {"cmd": "until", "t": t}  # only the latest horizon matters
            else:
                self._queue.append({"cmd": "until", "t": t})
            self._cond.notify()

    def wait_idle(self, timeout_s: float) -> bool:
        """True once everything queued was sent and answered (tests wait on this)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._reset or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def _run(self) -> None:
        sock = f = None
        while True:
            with self._cond:
                while not self._closed and not self._queue and not self._reset:
                    self._cond.wait(0.5)
                if self._closed:
                    break
                if sock is None or self._reset:
                    until = self._until if math.isfinite(self._until) else None
                    batch = [{"cmd": "trajectory", "segment": self._current, "until": until}]
                    self._queue.clear()
                else:
                    batch, self._queue = self._queue, []
                self._reset = False
                self._busy = True
            try:
                if sock is None:
                    sock = socket.create_connection(self.address, timeout=self.timeout_s)
                    f = sock.makefile("rb")
                    if batch[0]["cmd"] != "trajectory":
                        raise ConnectionError("connected without a reset")  # never: _reset is set on failure
                data = "".join(json.dumps(m) + "\n" for m in batch)
                sock.sendall(data.encode())
                self.sent += len(batch)
                for _ in batch:
                    reply = json.loads(f.readline() or b"null")
                    if reply is None:
                        raise ConnectionError("the scanner fake closed the control connection")
                    if reply.get("ok"):
                        self.acknowledged += 1
                    else:
                        self.refused += 1
                        self.last_error = str(reply.get("error", reply))
            except (OSError, ValueError) as e:
                self.failures += 1
                self.last_error = f"{type(e).__name__}: {e}"
                if sock is not None:
                    try:
                        sock.close()
                    except OSError:
                        pass
                sock = f = None
                with self._cond:
                    self._reset = True
                    self._busy = False
                    self._cond.notify_all()
                    self._cond.wait(self.retry_s)  # a scanner that is down: retry, don't spin
                continue
            with self._cond:
                self._busy = False
                self._cond.notify_all()
        if sock is not None:
            sock.close()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
