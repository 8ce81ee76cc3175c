"""The one simulated robot both controller fakes move (drivers/sim/abb.py, drivers/sim/ur.py).

:class:`SimMotion` holds the flange pose T_base_tool (4, 4, base frame, mm) and moves it to a
target along a straight line (position) and a geodesic (orientation), with a trapezoidal
profile that respects a linear speed and acceleration (mm/s, mm/s^2) and a rotational speed and
acceleration (rad/s, rad/s^2) at once, so a move takes time and the pose changes smoothly while
it moves. ``stop`` decelerates along the path at the acceleration limit, as a category-1/2 stop
does; a protective stop uses the same ramp and then latches until it is cleared.

Every pose change can be pushed to the fake scanner's control port (:class:`ScannerLink`), so the
simulated LiDAR sees what the simulated robot's pose shows. The final pose of a move is pushed
and acknowledged before the move counts as settled, so a scan taken after "settled" is a scan
from the settled pose.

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

__all__ = ["MotionSettings", "SimMotion", "ScannerLink", "pseudo_joints_deg"]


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


class _Profile:
    """Trapezoidal time law u(t) in [0, 1] for one move, with an optional stop ramp."""

    def __init__(self, t0: float, u_speed: float, u_accel: float):
        self.t0 = t0
        self.a = u_accel
        # Triangle profile when the path is too short to reach the cruise speed.
        v = min(u_speed, math.sqrt(u_accel))
        self.v = v
        self.t_acc = v / u_accel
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


class SimMotion:
    """The simulated arm. Thread-safe: the fakes' protocol threads read and command it at once.

    ``T_home``: (4, 4) initial flange pose, base frame, mm. ``on_settled``: called with the final
    pose (4, 4) once a move has ended (or been stopped), before :meth:`moving` turns False for
    the callers waiting in :meth:`wait_settled`.
    """

    def __init__(self, T_home: np.ndarray, settings: MotionSettings = MotionSettings(), *,
                 clock=time.monotonic, on_settled=None, seed: int = 0):
        self.settings = settings
        self._clock = clock
        self._lock = threading.RLock()
        self._settled = threading.Condition(self._lock)
        self._T0 = np.array(T_home, dtype=float)
        self._T1 = self._T0.copy()
        self._dp = np.zeros(3)
        self._w = np.zeros(3)
        self._profile: _Profile | None = None
        self._on_settled = on_settled
        self._settle_reported = True
        self.protective_stop = False
        self.moves_started = 0
        self._rng = np.random.default_rng(seed)

    # --- reading ---------------------------------------------------------------------------

    def _pose_locked(self, t: float) -> tuple[np.ndarray, float]:
        if self._profile is None:
            return self._T1.copy(), 0.0
        u, du = self._profile.at(t)
        T = np.eye(4)
        T[:3, :3] = self._T0[:3, :3] @ exp_so3(u * self._w)
        T[:3, 3] = self._T0[:3, 3] + u * self._dp
        return T, du

    def pose(self, t: float | None = None) -> np.ndarray:
        """True flange pose (4, 4, mm) at time t (default now)."""
        with self._lock:
            self._poll_locked()
            return self._pose_locked(self._clock() if t is None else t)[0]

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
            T, du = self._pose_locked(t)
            return self._dp * du, (self._T0[:3, :3] @ self._w) * du

    def moving(self, t: float | None = None) -> bool:
        with self._lock:
            self._poll_locked(t)
            return self._profile is not None

    # --- commanding ------------------------------------------------------------------------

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
            now = self._clock()
            T_now, _ = self._pose_locked(now)
            self._T0 = T_now
            self._T1 = T_target.copy()
            self._dp = T_target[:3, 3] - T_now[:3, 3]
            self._w = log_so3(T_now[:3, :3].T @ T_target[:3, :3])
            L = float(np.linalg.norm(self._dp))
            th = float(np.linalg.norm(self._w))
            v = min(speed_mm_s, s.max_speed_mm_s)
            if L < 1e-9 and th < 1e-12:
                self._profile = None
                self._settle_reported = False
                self.moves_started += 1
                self._poll_locked(now)
                return 0.0
            # The slower of the two limits sets the pace for the whole path.
            u_speed = min(v / L if L > 0 else math.inf, s.rot_speed_rad_s / th if th > 0 else math.inf)
            u_accel = min(s.accel_mm_s2 / L if L > 0 else math.inf, s.rot_accel_rad_s2 / th if th > 0 else math.inf)
            self._profile = _Profile(now, u_speed, u_accel)
            self._settle_reported = False
            self.moves_started += 1
            return self._profile.duration

    def stop(self) -> None:
        """Decelerate to a stop along the path."""
        with self._lock:
            if self._profile is not None:
                self._profile.stop(self._clock())

    def trigger_protective_stop(self) -> None:
        """Stop (with the ramp) and refuse motion until :meth:`clear_protective_stop`."""
        with self._lock:
            self.protective_stop = True
            self.stop()

    def clear_protective_stop(self) -> None:
        with self._lock:
            self.protective_stop = False

    def poll(self) -> None:
        """Finish a move whose time is up (calls on_settled). The fakes call this from their
        streaming loops; every reader calls it too."""
        with self._lock:
            self._poll_locked()

    def _poll_locked(self, t: float | None = None) -> None:
        t = self._clock() if t is None else t
        if self._profile is not None and t >= self._profile.end_time():
            self._T1, _ = self._pose_locked(self._profile.end_time())
            self._T0 = self._T1.copy()
            self._profile = None
        if self._profile is None and not self._settle_reported:
            self._settle_reported = True
            if self._on_settled is not None:
                self._on_settled(self._T1.copy())
            self._settled.notify_all()

    def wait_settled(self, timeout_s: float) -> bool:
        """Block until no move is in progress (True) or timeout_s passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                self._poll_locked()
                if self._profile is None:
                    return True
                left = min(deadline - time.monotonic(), self._profile.end_time() - self._clock())
                if deadline - time.monotonic() <= 0:
                    return False
                self._settled.wait(max(1e-3, min(left, 0.05)))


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
    """Pushes the simulated flange pose to a fake scanner's JSON control port
    (drivers/sim/scanner.py, ``{"cmd": "pose", "T_base_tool": ...}``), so its scans follow the
    robot. ``push`` is synchronous: it returns after the scanner acknowledged the pose.
    ``min_interval_s`` rate-limits the pushes made while moving (``force`` bypasses it)."""

    def __init__(self, host: str, port: int, *, min_interval_s: float = 0.02, timeout_s: float = 2.0):
        self.address = (host, int(port))
        self.min_interval_s = min_interval_s
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._file = None
        self._lock = threading.Lock()
        self._last = -math.inf
        self.pushes = 0
        self.failures = 0

    def _connect(self) -> None:
        self._sock = socket.create_connection(self.address, timeout=self.timeout_s)
        self._file = self._sock.makefile("rb")

    def push(self, T_base_tool: np.ndarray, *, force: bool = False) -> bool:
        """Send the pose; True once acknowledged. A failure is counted and the link reopened on
        the next push: the robot fake must not die because the scanner fake restarted."""
        with self._lock:
            now = time.monotonic()
            if not force and now - self._last < self.min_interval_s:
                return False
            self._last = now
            msg = json.dumps({"cmd": "pose", "T_base_tool": np.asarray(T_base_tool, dtype=float).tolist()}) + "\n"
            for attempt in range(2):
                try:
                    if self._sock is None:
                        self._connect()
                    self._sock.sendall(msg.encode())
                    reply = json.loads(self._file.readline() or b"{}")
                    if reply.get("ok"):
                        self.pushes += 1
                        return True
                    break
                except (OSError, ValueError):
                    self._close_locked()
            self.failures += 1
            return False

    def _close_locked(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None
        self._file = None

    def close(self) -> None:
        with self._lock:
            self._close_locked()
