"""The simulated cell as processes: the fake SICK scanner and a fake ABB or UR controller, each
its own process on loopback, the robot fake telling the scanner fake the arm's trajectory so
each scan shows the cell as it was when it was measured (drivers/sim/motion.py). ``cellcal serve --sim`` and ``cellcal demo`` start one and connect the real
drivers to it; the settings it returns describe it like a real cell (a nominal mount and
fixture pose a few mm and a fraction of a degree off the hidden truth, as CAD values are).

The scene holds the corner fixture and, out of every corner view's reach, the ladle nozzle of
the paper's moving-scan application (:func:`cell_nozzle`: a 120 mm cylinder hanging from its
plate, its bottom face 2.5 m above the scanner looking straight up from the sweep path). The
scanner's stamps lag its true measuring times by a hidden offset with jitter
(TRUE_CLOCK_OFFSET_S, CLOCK_JITTER_S; drivers/sim/scanner.py), which a moving scan must
estimate and a stop-and-scan campaign never sees.
"""

from __future__ import annotations

import fcntl
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
from scipy.spatial.transform import Rotation

from cellcal.geometry import T_to_xyz_quat
from cellcal.sim import PAPER_T_BASE_CORNER, PAPER_T_TOOL_LIDAR, paper_cell, sample_tool_poses
from cellcal.simsweep import NozzleScene, paper_nozzle
from drivers.ur.rtde import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT

__all__ = ["SimCellProcesses", "cell_settings_dict", "SimCellError", "TRUE_T_TOOL_LIDAR", "TRUE_CLOCK_OFFSET_S",
           "CLOCK_JITTER_S", "MAX_ROTATION_DEG", "cell_nozzle", "nominal_mount", "reference_pose", "reserve_ur_host"]

#: The hidden truth of the simulated cell (what `cellcal demo` compares against).
TRUE_T_TOOL_LIDAR = np.array(PAPER_T_TOOL_LIDAR)
#: The scanner's hidden clock offset, s: its scan stamps lag the true measuring time by this
#: (cellcal.sweep's time_offset_s: true time on the pose clock = scan_stamp_s + offset).
TRUE_CLOCK_OFFSET_S = 0.006
#: sd of each scan stamp's jitter about that offset, s.
CLOCK_JITTER_S = 50e-6
#: The cell's orientation limit from the taught reference, deg: wide enough for the sweep under
#: the nozzle, whose scanner looks straight up (121 deg from the reference, which looks down at
#: the corner). The planner turns at most 35 deg (cellcal/plan.py), so the campaign is unchanged.
MAX_ROTATION_DEG = 135.0
# The flange at the middle of the sweep under the nozzle, base frame, mm: inside the workspace
# box, 1.3 m above the corner campaign's highest views, so no corner view reaches the nozzle.
_SWEEP_MIDDLE_MM = (1500.0, 0.0, 600.0)

# The CAD mount is never the real one: off by a few mm and about a degree.
_MOUNT_OFFSET_MM = np.array([2.0, -3.0, 1.5])
_MOUNT_OFFSET_ROT = Rotation.from_euler("xyz", [0.6, -0.4, 0.5], degrees=True).as_matrix()


def reference_pose() -> np.ndarray:
    """The simulated cell's taught reference flange pose, (4, 4) base frame, mm: a view that sees
    the corner with room around it (one of the simulator's sampled views, fixed by its seed)."""
    return sample_tool_poses(paper_cell(), 3, np.random.default_rng(11))[2]


def cell_nozzle() -> tuple[NozzleScene, np.ndarray]:
    """The simulated cell's nozzle (the hidden truth of its centre and axis) and the waypoints
    (2, 4, 4) T_base_tool (base frame, mm) of the straight 300 mm sweep along base x under it:
    cellcal.simsweep.paper_nozzle with the flange at _SWEEP_MIDDLE_MM and the cell's scanner."""
    return paper_nozzle(flange_mm=_SWEEP_MIDDLE_MM, T_tool_lidar=TRUE_T_TOOL_LIDAR)


def nominal_mount() -> np.ndarray:
    """The simulated cell's nominal (CAD) T_tool_lidar, (4, 4) mm: the truth, slightly off."""
    T = TRUE_T_TOOL_LIDAR.copy()
    T[:3, :3] = T[:3, :3] @ _MOUNT_OFFSET_ROT
    T[:3, 3] = T[:3, 3] + _MOUNT_OFFSET_MM
    return T


class SimCellError(RuntimeError):
    """A fake did not start (its stderr is in the message)."""


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def reserve_ur_host(first: int = 100, last: int = 250) -> tuple[str, IO]:
    """A 127.0.0.x address whose UR ports (30004, 29999, 30003) are free, and the open lock
    file that reserves it: the UR fake's ports are fixed, so parallel cells take distinct
    loopback addresses. The reservation (an flock on a file per address, shared by every process
    of this user) lasts until the file is closed or its process dies; free ports alone are not
    enough, since a fake that is "down" has closed them and another cell would take its address."""
    for x in range(first, last + 1):
        host = f"127.0.0.{x}"
        fh = open(Path(tempfile.gettempdir()) / f"cellcal-ur-host-{os.getuid()}-{host}.lock", "a")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            continue
        if all(_port_free(host, p) for p in (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT)):
            return host, fh
        fh.close()  # taken by something that is not a cell of ours
    raise SimCellError(f"no free 127.0.0.{first}-{last} address for the UR fake's fixed ports")


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen
    lines: list = field(default_factory=list)
    stderr_tail: deque = field(default_factory=lambda: deque(maxlen=50))


def _pump(pipe, lines: queue.Queue | None, tail: deque | None) -> None:
    try:
        for line in pipe:
            line = line.rstrip("\n")
            if lines is not None:
                lines.put(line)
            if tail is not None:
                tail.append(line)
    except (OSError, ValueError):
        pass


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the process that started it dies (Linux prctl
    PR_SET_PDEATHSIG), so a killed service leaves no fake behind."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class SimCellProcesses:
    """Start with :meth:`start` (or as a context manager), stop with :meth:`stop` (idempotent).

    kind: "abb" or "ur". noise_mm: the scanner's uniform range noise (the paper's 2 mm).
    ``nozzle``: the nozzle of :func:`cell_nozzle` in the scanner's scene (default on).
    ``clock_offset_s`` / ``clock_jitter_s``: the scanner's hidden stamp lag and its per-scan sd, s.
    ``log_dir``: a directory for the fakes' truth logs (off by default): the scanner fake's send
    log ``scanner-send.jsonl`` and the robot fake's motion log ``robot-motion.jsonl``
    (:attr:`send_log` / :attr:`motion_log`; drivers/sim/truth.py checks a campaign against them).
    Addresses after start: ``scanner`` (host, port), ``scanner_control``, ``robot_host``,
    ``rws_port`` / ``egm_port`` (ABB), ``robot_control`` (host, port).
    """

    def __init__(self, kind: str = "abb", *, noise_mm: float = 2.0, seed: int = 0, ur_host: str | None = None,
                 startup_timeout_s: float = 30.0, python: str = sys.executable, log_dir=None, nozzle: bool = True,
                 clock_offset_s: float = TRUE_CLOCK_OFFSET_S, clock_jitter_s: float = CLOCK_JITTER_S):
        if kind not in ("abb", "ur"):
            raise ValueError(f"robot kind {kind!r} must be 'abb' or 'ur'")
        self.kind = kind
        self.noise_mm = noise_mm
        self.seed = seed
        self.ur_host = ur_host
        self.startup_timeout_s = startup_timeout_s
        self.python = python
        self.nozzle = nozzle
        self.clock_offset_s = float(clock_offset_s)
        self.clock_jitter_s = float(clock_jitter_s)
        self.procs: list[_Proc] = []
        self.scanner = self.scanner_control = self.robot_control = None
        self.robot_host = None
        self._host_lock: IO | None = None  # the reservation of robot_host (UR), held until stop()
        self.rws_port = self.egm_port = None
        self.send_log = self.motion_log = None
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            self.send_log = Path(log_dir) / "scanner-send.jsonl"
            self.motion_log = Path(log_dir) / "robot-motion.jsonl"

    # --- processes ---------------------------------------------------------------------------

    def _spawn(self, name: str, args: list[str]) -> _Proc:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([self.python, "-m", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env, start_new_session=True, preexec_fn=_die_with_parent)
        proc = _Proc(name, p)
        self.procs.append(proc)
        lines: queue.Queue = queue.Queue()
        # Both pipes are drained for the fake's whole life: a full pipe would block the fake.
        threading.Thread(target=_pump, args=(p.stdout, lines, None), daemon=True, name=f"{name}-stdout").start()
        threading.Thread(target=_pump, args=(p.stderr, None, proc.stderr_tail), daemon=True, name=f"{name}-stderr").start()
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SimCellError(f"the {name} fake did not get ready within {self.startup_timeout_s:g} s: "
                                   + " | ".join(proc.stderr_tail)[-2000:])
            try:
                line = lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                if p.poll() is not None and lines.empty():
                    time.sleep(0.1)  # let the stderr pump finish
                    raise SimCellError(f"the {name} fake exited with status {p.returncode}: "
                                       + " | ".join(proc.stderr_tail)[-2000:]) from None
                continue
            if line is None:
                continue
            if line == "ready":
                return proc
            proc.lines.append(line)

    def start(self) -> SimCellProcesses:
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        send = ["--send-log", str(self.send_log)] if self.send_log else []
        motion = ["--motion-log", str(self.motion_log)] if self.motion_log else []
        scene = []
        if self.nozzle:
            noz, _ = cell_nozzle()
            scene = ["--nozzle", *(repr(float(v)) for v in noz.center_mm), "--nozzle-diameter-mm", repr(noz.diameter_mm),
                     "--nozzle-length-mm", repr(noz.length_mm)]
        clock = ["--clock-offset-ms", repr(self.clock_offset_s * 1e3), "--clock-jitter-us", repr(self.clock_jitter_s * 1e6)]
        sc = self._spawn("scanner", ["drivers.sim.scanner", "--host", "127.0.0.1", "--port", "0", "--control-port", "0",
                                     "--noise-mm", str(self.noise_mm), "--seed", str(self.seed), *send, *scene, *clock])
        m = re.search(r"scanner (\S+):(\d+) control (\S+):(\d+)", " ".join(sc.lines))
        if not m:
            raise SimCellError(f"scanner fake printed no addresses: {sc.lines}")
        self.scanner = (m.group(1), int(m.group(2)))
        self.scanner_control = (m.group(3), int(m.group(4)))
        link = f"{self.scanner_control[0]}:{self.scanner_control[1]}"
        if self.kind == "abb":
            self.robot_host = "127.0.0.1"
            self.egm_port = _free_udp_port("127.0.0.1")
            rb = self._spawn("abb", ["drivers.sim.abb", "--host", "127.0.0.1", "--rws-port", "0", "--egm-host", "127.0.0.1",
                                     "--egm-port", str(self.egm_port), "--control-port", "0", "--scanner-control", link,
                                     *motion])
            text = " ".join(rb.lines)
            m = re.search(r"rws https?://(\S+):(\d+)", text)
            c = re.search(r"control (\S+):(\d+)", text)
            if not m or not c:
                raise SimCellError(f"ABB fake printed no addresses: {rb.lines}")
            self.rws_port = int(m.group(2))
        else:
            if self.ur_host:
                self.robot_host = self.ur_host
            else:
                self.robot_host, self._host_lock = reserve_ur_host()
            rb = self._spawn("ur", ["drivers.sim.ur", "--host", self.robot_host, "--control-port", "0",
                                    "--scanner-control", link, *motion])
            c = re.search(r"control (\S+):(\d+)", " ".join(rb.lines))
            if not c:
                raise SimCellError(f"UR fake printed no control address: {rb.lines}")
        self.robot_control = (c.group(1), int(c.group(2)))

    def stop(self) -> None:
        for proc in reversed(self.procs):
            p = proc.popen
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)
        self.procs.clear()
        if self._host_lock is not None:
            self._host_lock.close()  # after the fake is gone: its address may be taken again
            self._host_lock = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # --- the cell as settings --------------------------------------------------------------

    def settings_dict(self) -> dict:
        """The [robot], [scanner], [fixture] and [plan] tables that describe this cell."""
        return cell_settings_dict(self.kind, self.robot_host, self.scanner, rws_port=self.rws_port, egm_port=self.egm_port)


def cell_settings_dict(kind: str, robot_host: str, scanner: tuple[str, int], *, rws_port: int | None = None,
                       egm_port: int | None = None) -> dict:
    """The [robot], [scanner], [fixture] and [plan] tables of the simulated cell: its fixture
    pose, the fakes' home pose as the taught reference, the slightly-off CAD mount, a workspace
    box around the fixture and the robot at ``robot_host`` (ABB: RWS and EGM ports)."""
    ref = reference_pose()
    fx, fq = T_to_xyz_quat(PAPER_T_BASE_CORNER)
    rx, rq = T_to_xyz_quat(ref)
    mx, mq = T_to_xyz_quat(nominal_mount())
    centre = PAPER_T_BASE_CORNER[:3, 3]
    robot = {"kind": kind, "address": robot_host, "speed_cap_mm_s": 1000.0, "max_rotation_deg": MAX_ROTATION_DEG,
             "workspace_box_mm": {"min_mm": (centre - 2600.0).tolist(), "max_mm": (centre + 2600.0).tolist()}}
    if kind == "abb":
        robot.update(port=rws_port, egm_port=egm_port)
    return {
        "robot": robot,
        "scanner": {"address": scanner[0], "port": scanner[1]},
        "fixture": {"kind": "inner-corner", "xyz_mm": fx.tolist(), "quat_wxyz": fq.tolist()},
        "plan": {"reference": {"xyz_mm": rx.tolist(), "quat_wxyz": rq.tolist()},
                 "mount": {"xyz_mm": mx.tolist(), "quat_wxyz": mq.tolist()},
                 "n_poses": 30, "speed_mm_s": 800.0, "scans_per_pose": 5, "settle_s": 0.02},
    }
