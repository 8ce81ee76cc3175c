"""Sweep datasets, format ``cellcal.sweep/1``: scans and poses streamed while the robot moves.

A sweep is a directory, laid out like a campaign (docs/DESIGN.md, "Campaign dataset")::

    sweep.json   {"format": "cellcal.sweep/1", "scanner": {"model": ...}, "robot": {"model": ...},
                  "target": {"kind": "nozzle", "diameter_mm": 120} | {"kind": "inner-corner"}
                            | {"kind": "outer-corner"} | {"kind": "none"}, ...}
    scans.jsonl  one scan a line: {"index": i, "scan_stamp_s": t, "scan": {"start_angle_deg",
                  "step_deg", "beam_dt_s", "ranges_mm": [...], "rssi": [...] (optional)}}
    poses.jsonl  one controller pose a line: {"stamp_s": t,
                  "T_base_tool": {"xyz_mm": [x, y, z], "quat_wxyz": [w, x, y, z]}}
    truth.json   simulated sweeps only: {"T_tool_lidar": {"xyz_mm", "quat_wxyz"},
                  "time_offset_s": s, ...}

Where the controller streams no poses (an ABB without the EGM option), poses.jsonl is empty and
sweep.json holds the planned motion instead (docs/protocols/moving-scans.md, "What the paper
did")::

    "motion": {"source": "planned", "segments": [{"from": pose, "to": pose, "start_s": t,
               "speed_mm_s": v, "accel_mm_s2": a, "start_sd_s": sd (optional),
               "ramp_mm": r (optional), "after_gap": true (optional)}, ...]}

pose as {"xyz_mm", "quat_wxyz"} (T_base_tool, mm), start_s the host time the MoveL starts on
the pose clock (start_sd_s its sd where it was measured), ramp_mm the distance from either end
inside which the plan gives no pose, after_gap where the motion before the segment is unknown;
cellcal.trajectory.PlannedSegment and PlannedTrack are what they mean. The motion object's other
keys are kept (a recorder says there how each pass was measured). A "motion" object without
"source" (or with "source": "stream") only describes the motion.

A recorder that learns the motion while it records rewrites sweep.json with it
(:meth:`SweepWriter.write_motion`, atomically), so a sweep cut short holds the motion measured
until then.

Two clocks (docs/protocols/moving-scans.md, "Time"): ``scan_stamp_s`` is the host time of a
scan's first beam as cellcal.timesync maps the scanner's clock; beam i is measured at
``scan_stamp_s + i * beam_dt_s`` (0 where the telegram does not tell). ``stamp_s`` is the host
time at which the controller measured the pose. The true time of a scan on the pose clock is
``scan_stamp_s + time_offset_s``, the offset unknown unless truth.json gives it.

Written as it streams: every scan or pose is one appended line, handed to the OS at once and
fsynced in batches spanning at most 0.5 s of data time (the core has no clock, so it judges by
the stamps it is given), and on flush() and close(). A crash therefore loses at most the last
0.5 s, and the reader accepts a truncated last line in either file. Everything else that is
malformed raises :class:`cellcal.errors.DatasetError` naming file, 1-based line and field:
scans must come in increasing index, poses in increasing time.

Numbers read back exactly (JSON holds Python's shortest round-trip repr of each float); angles
are stored in degrees that read back to the same radians; a pose goes through a quaternion, so
its matrix comes back within a few ulp (cellcal/dataset.py holds these shared codecs).
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass

import numpy as np
import orjson

from cellcal.dataset import (
    TRUNCATED_TAIL,
    append_line,
    check_format,
    check_increasing_index,
    check_index,
    check_json_value,
    check_kind_object,
    existing_directory,
    finite_number,
    json_default,
    parse_json,
    parse_jsonl,
    pose_from_json,
    pose_to_json,
    read_json_file,
    require,
    require_object,
    scan_from_json,
    scan_to_json,
    show,
    type_name,
    write_json_atomic,
)
from cellcal.errors import DatasetError
from cellcal.fixture import FixtureKind
from cellcal.scan import Scan
from cellcal.trajectory import PlanError, PlannedSegment, PlannedTrack

__all__ = [
    "FORMAT",
    "TARGET_KINDS",
    "SYNC_SPAN_S",
    "SweepScan",
    "Sweep",
    "SweepWriter",
    "read_sweep",
    "planned_motion_to_json",
]

FORMAT = "cellcal.sweep/1"
#: What a sweep looks at: the nozzle of issue 12's application, a corner fixture, or nothing known.
TARGET_KINDS = ("nozzle", *(k.value for k in FixtureKind), "none")
#: The writer fsyncs once the data it was given since the last fsync spans this much time, s.
SYNC_SPAN_S = 0.5

SWEEP_FILE = "sweep.json"
SCANS_FILE = "scans.jsonl"
POSES_FILE = "poses.jsonl"
TRUTH_FILE = "truth.json"

_SCAN_LINE_KEYS = frozenset(("index", "scan_stamp_s", "scan"))
_POSE_LINE_KEYS = frozenset(("stamp_s", "T_base_tool"))
_POSE_KEYS = frozenset(("xyz_mm", "quat_wxyz"))


@dataclass(frozen=True, eq=False)
class SweepScan:
    """One scan of a sweep.

    index:        scan number in the sweep (>= 0, strictly increasing along scans.jsonl).
    scan_stamp_s: host time of beam 0, s (scanner clock mapped to the host).
    scan:         the scan (angles in radians; the file holds degrees).
    beam_dt_s:    time from one beam to the next, s (>= 0; 0 where unknown).
    """

    index: int
    scan_stamp_s: float
    scan: Scan
    beam_dt_s: float = 0.0

    def beam_stamps_s(self) -> np.ndarray:
        """(n_beams,) host time of each beam, s: scan_stamp_s + i * beam_dt_s."""
        return self.scan_stamp_s + self.beam_dt_s * np.arange(self.scan.n_beams)


@dataclass(frozen=True, eq=False)
class Sweep:
    """A sweep as read from its directory.

    meta:           sweep.json as read (every key kept).
    scans:          the complete scans, in file (= index) order.
    pose_stamps_s:  (M,) host times the controller measured the poses, s, strictly increasing.
    T_base_tool:    (M, 4, 4) flange poses in the robot base frame, mm.
    truth:          truth.json, or None: {"T_tool_lidar": (4, 4) ndarray mm, "time_offset_s":
                    float s, other keys as JSON gave them (the nozzle's "center_mm", ...)}.
    path:           the sweep directory, or None for one built in memory.
    truncated:      names of the jsonl files whose cut-off last line was ignored.
    """

    meta: dict
    scans: tuple[SweepScan, ...]
    pose_stamps_s: np.ndarray
    T_base_tool: np.ndarray
    truth: dict | None = None
    path: pathlib.Path | None = None
    truncated: tuple[str, ...] = ()

    def __post_init__(self):
        stamps = np.asarray(self.pose_stamps_s, dtype=float)
        T = np.asarray(self.T_base_tool, dtype=float)
        if stamps.ndim != 1 or T.shape != (stamps.size, 4, 4):
            raise ValueError(f"sweep: pose_stamps_s {stamps.shape} and T_base_tool {T.shape} "
                             "are not (M,) and (M, 4, 4)")
        object.__setattr__(self, "pose_stamps_s", stamps)
        object.__setattr__(self, "T_base_tool", T)

    @property
    def planned_motion(self) -> tuple[PlannedSegment, ...] | None:
        """The segments of sweep.json's planned motion, or None where it has none."""
        return _planned_segments(self.meta, self.path / SWEEP_FILE if self.path else "sweep.json")

    @property
    def target(self) -> dict:
        """sweep.json's target object ({"kind": one of TARGET_KINDS, ...})."""
        return self.meta["target"]

    def scan_stamps_s(self) -> np.ndarray:
        """(N,) host time of beam 0 of each scan, s."""
        return np.array([s.scan_stamp_s for s in self.scans], dtype=float)


# ----------------------------------------------------------------------------- sweep.json


def _validate_meta(meta, file) -> dict:
    """sweep.json's content: an object with the right format and a valid target."""
    meta = check_format(meta, file, FORMAT)
    target = check_kind_object(meta, "target", TARGET_KINDS, file)
    kind = target["kind"]
    if kind == "nozzle":
        d = finite_number(require(target, "diameter_mm", file, None, "target.diameter_mm"),
                          file, None, "target.diameter_mm")
        if d <= 0:
            raise DatasetError(file, None, "target.diameter_mm", f"{d} is not a diameter > 0 mm")
    elif "diameter_mm" in target:
        raise DatasetError(file, None, "target.diameter_mm", f"belongs to a nozzle, not to a {kind!r} target")
    for key in ("scanner", "robot", "motion"):
        if key in meta and not isinstance(meta[key], dict):
            raise DatasetError(file, None, key, f"needs an object, got {type_name(meta[key])}")
    check_json_value(meta, file, None, None)
    plan = _planned_segments(meta, file)
    if plan is not None:
        try:
            PlannedTrack(plan)
        except PlanError as e:
            raise DatasetError(file, None, f"motion.{e.field}", e.reason) from None
    return meta


_MOTION_SOURCES = ("stream", "planned")
_SEGMENT_KEYS = frozenset(("from", "to", "start_s", "speed_mm_s", "accel_mm_s2", "start_sd_s", "ramp_mm", "after_gap"))


def _planned_segments(meta: dict, file) -> tuple[PlannedSegment, ...] | None:
    """sweep.json's planned motion as segments (module docstring), None where it has none;
    DatasetError names the field."""
    motion = meta.get("motion")
    if not isinstance(motion, dict) or "source" not in motion:
        return None
    source = motion["source"]
    if source not in _MOTION_SOURCES:
        raise DatasetError(file, None, "motion.source", f"is {show(source)}; allowed: {', '.join(_MOTION_SOURCES)}")
    if source != "planned":
        return None
    segments = require(motion, "segments", file, None, "motion.segments")
    if not isinstance(segments, list) or not segments:
        raise DatasetError(file, None, "motion.segments", f"needs a non-empty list of segments, got {show(segments)}")
    out = []
    for j, seg in enumerate(segments):
        fld = f"motion.segments[{j}]"
        seg = require_object(seg, file, None, fld)
        _check_keys(seg, _SEGMENT_KEYS, file, None, f"{fld}.")
        poses = [pose_from_json(require(seg, k, file, None, f"{fld}.{k}"), file, None, f"{fld}.{k}") for k in ("from", "to")]
        numbers = [finite_number(require(seg, k, file, None, f"{fld}.{k}"), file, None, f"{fld}.{k}")
                   for k in ("start_s", "speed_mm_s", "accel_mm_s2")]
        for k, v in zip(("speed_mm_s", "accel_mm_s2"), numbers[1:]):
            if v <= 0:
                raise DatasetError(file, None, f"{fld}.{k}", f"{v!r} is not > 0")
        optional = {}
        for k in ("start_sd_s", "ramp_mm"):
            if k in seg:
                v = finite_number(seg[k], file, None, f"{fld}.{k}")
                if v < 0:
                    raise DatasetError(file, None, f"{fld}.{k}", f"{v!r} is not >= 0")
                optional[k] = v
        if "after_gap" in seg:
            if not isinstance(seg["after_gap"], bool):
                raise DatasetError(file, None, f"{fld}.after_gap", f"needs true or false, got {show(seg['after_gap'])}")
            optional["after_gap"] = seg["after_gap"]
        out.append(PlannedSegment(*poses, *numbers, **optional))
    return tuple(out)


def planned_motion_to_json(segments, **extra) -> dict:
    """sweep.json's "motion" object of a planned motion: PlannedSegment-like objects (T_from,
    T_to (4, 4) mm, start_s s, speed_mm_s, accel_mm_s2; ramp_mm, after_gap, start_sd_s where
    they are set) as the module docstring lays it out, and ``extra`` JSON values beside them."""
    out = []
    for j, seg in enumerate(segments):
        fld = f"motion.segments[{j}]"
        obj = {"from": pose_to_json(seg.T_from, field=f"{fld}.from"), "to": pose_to_json(seg.T_to, field=f"{fld}.to"),
               "start_s": float(seg.start_s), "speed_mm_s": float(seg.speed_mm_s),
               "accel_mm_s2": float(seg.accel_mm_s2)}
        if getattr(seg, "start_sd_s", None) is not None:
            obj["start_sd_s"] = float(seg.start_sd_s)
        if getattr(seg, "ramp_mm", 0.0):
            obj["ramp_mm"] = float(seg.ramp_mm)
        if getattr(seg, "after_gap", False):
            obj["after_gap"] = True
        out.append(obj)
    return {**extra, "source": "planned", "segments": out}


# ----------------------------------------------------------------------------- lines


def _check_keys(obj: dict, allowed: frozenset, file, line, prefix: str = "") -> None:
    for key in obj:
        if key not in allowed:
            raise DatasetError(file, line, f"{prefix}{key}", f"unknown key; allowed: {', '.join(sorted(allowed))}")


def _beam_dt(value, file, line, fld) -> float:
    dt = finite_number(value, file, line, fld)
    if dt < 0:
        raise DatasetError(file, line, fld, f"negative ({dt}); 0 means unknown")
    return dt


def _scan_to_line(index, scan_stamp_s, scan: Scan, beam_dt_s, file, line) -> dict:
    index = check_index(index, file, line)
    stamp = finite_number(_plain(scan_stamp_s), file, line, "scan_stamp_s")
    dt = _beam_dt(_plain(beam_dt_s), file, line, "scan.beam_dt_s")
    if "beam_dt_s" in scan.meta:
        raise DatasetError(file, line, "scan.meta['beam_dt_s']", "clashes with the sweep's beam_dt_s")
    scan_obj = scan_to_json(scan, file=file, line=line)
    scan_obj["beam_dt_s"] = dt
    return {"index": index, "scan_stamp_s": stamp, "scan": scan_obj}


def _scan_from_line(obj, file, line) -> SweepScan:
    if not isinstance(obj, dict):
        raise DatasetError(file, line, None, f"not a JSON object (got {type_name(obj)})")
    _check_keys(obj, _SCAN_LINE_KEYS, file, line)
    index = check_index(require(obj, "index", file, line, "index"), file, line)
    stamp = finite_number(require(obj, "scan_stamp_s", file, line, "scan_stamp_s"), file, line, "scan_stamp_s")
    scan_obj = dict(require_object(require(obj, "scan", file, line, "scan"), file, line, "scan"))
    dt = _beam_dt(require(scan_obj, "beam_dt_s", file, line, "scan.beam_dt_s"), file, line, "scan.beam_dt_s")
    del scan_obj["beam_dt_s"]
    return SweepScan(index, stamp, scan_from_json(scan_obj, file, line), dt)


def _pose_to_line(stamp_s, T_base_tool, file, line) -> dict:
    stamp = finite_number(_plain(stamp_s), file, line, "stamp_s")
    return {"stamp_s": stamp, "T_base_tool": pose_to_json(T_base_tool, file=file, line=line, field="T_base_tool")}


def _pose_from_line(obj, file, line) -> tuple[float, np.ndarray]:
    if not isinstance(obj, dict):
        raise DatasetError(file, line, None, f"not a JSON object (got {type_name(obj)})")
    _check_keys(obj, _POSE_LINE_KEYS, file, line)
    stamp = finite_number(require(obj, "stamp_s", file, line, "stamp_s"), file, line, "stamp_s")
    pose = require_object(require(obj, "T_base_tool", file, line, "T_base_tool"), file, line, "T_base_tool")
    _check_keys(pose, _POSE_KEYS, file, line, "T_base_tool.")
    return stamp, pose_from_json(pose, file, line, "T_base_tool")


def _check_pose_order(stamp: float, previous: tuple[float, int] | None, file, line) -> None:
    if previous is not None and not stamp > previous[0]:
        last, last_line = previous
        word = "repeats" if stamp == last else "is before"
        raise DatasetError(file, line, "stamp_s", f"{stamp!r} {word} {last!r} of line {last_line} "
                           "(poses must be in increasing time)")


def _plain(value):
    """A numpy scalar as the Python number it holds (JSON writes Python numbers)."""
    return value.item() if isinstance(value, np.generic) else value


# ----------------------------------------------------------------------------- reading


def _read_scans(path: pathlib.Path) -> tuple[tuple[SweepScan, ...], bool]:
    scans = []
    previous: tuple[int, int] | None = None
    for number, obj in _scan_lines(path.read_bytes(), path):
        if obj is TRUNCATED_TAIL:
            return tuple(scans), True
        scan = _scan_from_line(obj, path, number)
        check_increasing_index(scan.index, previous, path, number)
        previous = (scan.index, number)
        scans.append(scan)
    return tuple(scans), False


def _scan_lines(data: bytes, path):
    """parse_jsonl of scans.jsonl, line by line through _fast_scan_line where it can: the same
    objects and, for a line it cannot take, the general reader's error or truncated tail."""
    lines = data.split(b"\n")
    terminated = lines[-1] == b""
    if terminated:
        lines.pop()
    for number, raw in enumerate(lines, start=1):
        obj = _fast_scan_line(raw)
        if obj is None:
            tail = number == len(lines) and not terminated
            try:
                ((_, obj),) = parse_jsonl(raw if tail else raw + b"\n", path, "scan")
            except DatasetError as e:
                raise DatasetError(e.file, number, e.field, e.reason) from None
        yield number, obj


# The arrays of a line as SweepWriter writes them, each replaced by a string in the rest of the line.
_ARRAYS = ((b'"ranges_mm":[', "ranges_mm", b'"\\u0000r"', "\u0000r"), (b'"rssi":[', "rssi", b'"\\u0000s"', "\u0000s"))
_NUMBER_BYTES = b"0123456789+-.eE, \t\r"


def _fast_scan_line(raw: bytes):
    """The parsed line, or None where this path cannot vouch for it (the caller then parses it
    with the general reader).

    json's decoder takes 0.3 ms a scan line, nearly all of it in the 1,700 numbers of its two
    arrays; orjson (RFC 8259, floats correctly rounded as json's) parses them six times faster,
    but cannot refuse a repeated key. So the arrays are cut out and parsed by orjson, and the
    rest of the line, each array replaced by a string, goes through the general decoder with its
    duplicate-key check. A cut array holds nothing but number characters, so it is a whole JSON
    value with no key in it; the marker strings (a NUL escape) appear nowhere else in the line;
    and the parsed rest must hold them exactly at scan.ranges_mm and scan.rssi. The arrays come
    back as float64 arrays, which cellcal.dataset takes as numbers checked already."""
    if b"\\u0000" in raw:
        return None
    rest, arrays = raw, {}
    for key_bytes, key, marker_bytes, marker in _ARRAYS:
        start = rest.find(key_bytes)
        if start < 0:
            continue
        lo = start + len(key_bytes) - 1
        hi = rest.find(b"]", lo)
        if hi < 0 or rest[lo + 1:hi].translate(None, _NUMBER_BYTES):
            return None
        try:
            arrays[key] = (np.asarray(orjson.loads(rest[lo:hi + 1]), dtype=float), marker)
        except (orjson.JSONDecodeError, OverflowError):
            return None
        rest = rest[:lo] + marker_bytes + rest[hi + 1:]
    if "ranges_mm" not in arrays:
        return None
    try:
        obj = parse_json(rest.decode("utf-8"), None, None)
    except (UnicodeDecodeError, DatasetError):
        return None
    scan = obj.get("scan") if isinstance(obj, dict) else None
    if not isinstance(scan, dict):
        return None
    for key, (values, marker) in arrays.items():
        if scan.get(key) != marker:
            return None
        scan[key] = values
    return obj


def _read_poses(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray, bool]:
    stamps, poses = [], []
    truncated = False
    previous: tuple[float, int] | None = None
    for number, obj in parse_jsonl(path.read_bytes(), path, "pose"):
        if obj is TRUNCATED_TAIL:
            truncated = True
            break
        stamp, T = _pose_from_line(obj, path, number)
        _check_pose_order(stamp, previous, path, number)
        previous = (stamp, number)
        stamps.append(stamp)
        poses.append(T)
    T_all = np.stack(poses) if poses else np.zeros((0, 4, 4))
    return np.array(stamps, dtype=float), T_all, truncated


def _read_truth(path: pathlib.Path) -> dict | None:
    if not path.exists():
        return None
    obj = require_object(read_json_file(path), path, None, None)
    truth = dict(obj)
    truth["T_tool_lidar"] = pose_from_json(require(obj, "T_tool_lidar", path, None, "T_tool_lidar"),
                                           path, None, "T_tool_lidar")
    truth["time_offset_s"] = finite_number(require(obj, "time_offset_s", path, None, "time_offset_s"),
                                           path, None, "time_offset_s")
    return truth


def read_sweep(directory) -> Sweep:
    """Read and validate a sweep directory; DatasetError names the file, line and field."""
    path = existing_directory(directory, "sweep")
    meta = _validate_meta(read_json_file(path / SWEEP_FILE), path / SWEEP_FILE)
    for name in (SCANS_FILE, POSES_FILE):
        if not (path / name).is_file():
            raise DatasetError(path / name, None, None, "missing (an empty stream has an empty file)")
    scans, scans_cut = _read_scans(path / SCANS_FILE)
    stamps, T, poses_cut = _read_poses(path / POSES_FILE)
    truncated = tuple(n for n, cut in ((SCANS_FILE, scans_cut), (POSES_FILE, poses_cut)) if cut)
    return Sweep(meta, scans, stamps, T, _read_truth(path / TRUTH_FILE), path, truncated)


# ----------------------------------------------------------------------------- writing


class _Stream:
    """One jsonl file of a sweep, appended line by line through an unbuffered file."""

    def __init__(self, path: pathlib.Path):
        self.path = path
        self.fh = open(path, "wb", buffering=0)
        self.lines = 0
        self.size = 0
        self.dirty = False

    def append(self, obj: dict) -> None:
        # orjson writes a scan's arrays ~20x faster than json.dumps, the same JSON values; every
        # value was validated finite before (what json's allow_nan=False would refuse).
        data = orjson.dumps(obj, default=json_default) + b"\n"
        append_line(self.fh, data, self.size, fsync=False)
        self.size += len(data)
        self.lines += 1
        self.dirty = True

    def sync(self) -> None:
        if self.dirty:
            os.fsync(self.fh.fileno())
            self.dirty = False


class SweepWriter:
    """Writes a sweep as it streams; use :meth:`create`; also a context manager.

    Every add_scan/add_pose validates its record first (nothing is written if it is invalid) and
    hands one line to the OS; both files are fsynced once the stamps given since the last fsync
    span SYNC_SPAN_S, and on flush() and close(). One thread writes: a caller with a scanner
    thread and a robot thread hands both to one writer under its own lock.
    """

    def __init__(self, directory: pathlib.Path, meta: dict, scans: _Stream, poses: _Stream):
        self.directory = directory
        self.meta = meta
        self._scans = scans
        self._poses = poses
        self._last_scan: tuple[int, int] | None = None  # (index, line)
        self._last_pose: tuple[float, int] | None = None  # (stamp, line)
        self._span: tuple[float, float] | None = None  # (min, max) stamp since the last fsync
        self._closed = False

    @classmethod
    def create(cls, directory, meta: dict, *, exist_ok: bool = False) -> SweepWriter:
        """Start a new sweep in directory (made if needed) with sweep.json from meta.

        meta must hold a valid target (module docstring); "format" is filled in. A directory
        already holding a sweep is refused unless exist_ok, which starts it over (its scans,
        poses and truth are discarded).
        """
        path = pathlib.Path(directory)
        meta = dict(meta)
        if meta.setdefault("format", FORMAT) != FORMAT:
            raise DatasetError(path / SWEEP_FILE, None, "format", f"is {show(meta['format'])}, expected {FORMAT!r}")
        meta = _validate_meta(meta, path / SWEEP_FILE)
        if path.exists() and not path.is_dir():
            raise DatasetError(path, None, None, "not a directory (a sweep is a directory)")
        existing = [n for n in (SWEEP_FILE, SCANS_FILE, POSES_FILE, TRUTH_FILE) if (path / n).exists()]
        if existing and not exist_ok:
            raise DatasetError(path, None, None, f"already holds a sweep ({', '.join(existing)}); "
                               "pass exist_ok=True to start it over")
        path.mkdir(parents=True, exist_ok=True)
        # The streams first, so a directory with sweep.json always has both files.
        scans = _Stream(path / SCANS_FILE)
        try:
            poses = _Stream(path / POSES_FILE)
        except BaseException:
            scans.fh.close()
            raise
        try:
            os.fsync(scans.fh.fileno())
            os.fsync(poses.fh.fileno())
            (path / TRUTH_FILE).unlink(missing_ok=True)
            write_json_atomic(path / SWEEP_FILE, meta)
        except BaseException:
            scans.fh.close()
            poses.fh.close()
            raise
        return cls(path, meta, scans, poses)

    @property
    def scans_path(self) -> pathlib.Path:
        return self._scans.path

    @property
    def poses_path(self) -> pathlib.Path:
        return self._poses.path

    def add_scan(self, index: int, scan_stamp_s: float, scan: Scan, beam_dt_s: float = 0.0) -> None:
        """Append one scan: index > the last one's, scan_stamp_s the host time of beam 0 (s),
        beam_dt_s the time between beams (s, >= 0, 0 = unknown)."""
        self._check_open("add_scan")
        file, line = str(self._scans.path), self._scans.lines + 1
        obj = _scan_to_line(index, scan_stamp_s, scan, beam_dt_s, file, line)
        check_increasing_index(obj["index"], self._last_scan, file, line)
        last_stamp = obj["scan_stamp_s"] + obj["scan"]["beam_dt_s"] * max(scan.n_beams - 1, 0)
        self._scans.append(obj)
        self._last_scan = (obj["index"], line)
        self._after_append(obj["scan_stamp_s"], last_stamp)

    def add_pose(self, stamp_s: float, T_base_tool: np.ndarray) -> None:
        """Append one controller pose: stamp_s host time it was measured (s, later than the last
        pose's), T_base_tool (4, 4) the flange in the base frame, mm."""
        self._check_open("add_pose")
        file, line = str(self._poses.path), self._poses.lines + 1
        obj = _pose_to_line(stamp_s, T_base_tool, file, line)
        _check_pose_order(obj["stamp_s"], self._last_pose, file, line)
        self._poses.append(obj)
        self._last_pose = (obj["stamp_s"], line)
        self._after_append(obj["stamp_s"], obj["stamp_s"])

    def _after_append(self, first_s: float, last_s: float) -> None:
        lo, hi = (first_s, last_s) if self._span is None else (min(self._span[0], first_s), max(self._span[1], last_s))
        self._span = (lo, hi)
        if hi - lo >= SYNC_SPAN_S:
            self.flush()

    def flush(self) -> None:
        """fsync both streams: every line added so far is on disk when this returns."""
        self._check_open("flush")
        self._scans.sync()
        self._poses.sync()
        self._span = None

    def write_truth(self, T_tool_lidar: np.ndarray, time_offset_s: float, **extra) -> None:
        """Write truth.json atomically: T_tool_lidar (4, 4) the true flange-to-lidar transform
        (mm), time_offset_s the true offset of the scan clock to the pose clock (s), and any
        extra JSON values (the nozzle's center_mm, axis, ...)."""
        self._check_open("write_truth")
        path = self.directory / TRUTH_FILE
        obj = {
            "T_tool_lidar": pose_to_json(T_tool_lidar, file=str(path), line=None, field="T_tool_lidar"),
            "time_offset_s": finite_number(_plain(time_offset_s), path, None, "time_offset_s"),
        }
        for key, value in extra.items():
            check_json_value(value, path, None, key)
            obj[key] = value
        write_json_atomic(path, obj)

    def write_motion(self, motion: dict) -> None:
        """Rewrite sweep.json atomically with ``motion`` as its "motion" object (module
        docstring; planned_motion_to_json makes a planned one); DatasetError, and sweep.json
        unchanged, for one that does not validate. Allowed after close: the motion of a sweep is
        often known only once its last pass ended."""
        path = self.directory / SWEEP_FILE
        meta = _validate_meta({**self.meta, "motion": motion}, path)
        write_json_atomic(path, meta)
        self.meta = meta

    def close(self) -> None:
        """fsync and close both streams; closing again does nothing."""
        if self._closed:
            return
        try:
            self._scans.sync()
            self._poses.sync()
        finally:
            self._closed = True
            self._scans.fh.close()
            self._poses.fh.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise ValueError(f"sweep writer for {self.directory}: {what} after close")

    def __enter__(self) -> SweepWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

