"""Campaign datasets, format ``cellcal.campaign/1``: the only file I/O of the core.

A campaign is a directory (docs/DESIGN.md, "Campaign dataset")::

    campaign.json   {"format": "cellcal.campaign/1", "fixture": {"kind": "inner-corner"},
                     "scanner": {...}, "robot": {...}, ...}
    samples.jsonl   one JSON object a line: {"index", "T_base_tool", "scan", stamps, ...}
    truth.json      simulated campaigns only: {"T_tool_lidar": {"xyz_mm", "quat_wxyz"}}

It is written sample by sample (append, flush, fsync), so a crash loses at most the sample being
written; the reader therefore accepts a truncated last line and flags it. Everything else that
is malformed raises :class:`cellcal.errors.DatasetError` naming the file, the 1-based line and
the field as a dotted path (``scan.ranges_mm[12]``).

Round trip: unknown top-level keys of a sample go to ``Sample.extra``, unknown keys of its
``scan`` object to ``Scan.meta``, and unknown keys of its ``T_base_tool`` object to
``Sample.extra["T_base_tool"]`` (a dict; the top-level key itself is always the pose, so the
name cannot clash). Numbers read back exactly; angles are stored in degrees and held in
radians, and the writer picks the shortest decimal degree value that reads back to the very
same radians. Poses go through a quaternion, so a matrix comes back within a few ulp.
"""

from __future__ import annotations

import functools
import json
import math
import os
import pathlib
from dataclasses import dataclass, field

import numpy as np

from cellcal.errors import DatasetError
from cellcal.fixture import FixtureKind
from cellcal.geometry import T_from_xyz_quat, T_to_xyz_quat
from cellcal.scan import Scan

__all__ = [
    "FORMAT",
    "Sample",
    "Campaign",
    "CampaignWriter",
    "read_campaign",
    "sample_to_json",
    "sample_from_json",
    "pose_to_json",
    "pose_from_json",
    "scan_to_json",
    "scan_from_json",
]

FORMAT = "cellcal.campaign/1"
_KIND_VALUES = tuple(k.value for k in FixtureKind)  # the spellings campaign.json holds

CAMPAIGN_FILE = "campaign.json"
SAMPLES_FILE = "samples.jsonl"
TRUTH_FILE = "truth.json"

_SAMPLE_KEYS = ("index", "T_base_tool", "scan", "robot_stamp_s", "scan_stamp_s")
_SCAN_KEYS = ("start_angle_deg", "step_deg", "ranges_mm", "rssi")
_POSE_KEYS = ("xyz_mm", "quat_wxyz")
_NUMBER_TYPES = frozenset((int, float))
# A stored quaternion comes from a unit one; a norm this far from 1 means the numbers are not a
# rotation at all (wrong field, wrong units), not rounding in a controller's printout.
_QUAT_NORM_TOL = 1e-3
_ROTATION_TOL = 1e-6
_SHOWN_CHARS = 40


@dataclass(frozen=True, eq=False)
class Sample:
    """One acquisition: the flange pose and the scan taken there.

    index:         sample number in the campaign (>= 0, strictly increasing along the file).
    T_base_tool:   (4, 4) flange pose in the robot base frame, mm.
    scan:          the scan (angles in radians; the file holds degrees).
    robot_stamp_s: host time the pose was read, s, or None.
    scan_stamp_s:  host time of the scan, s, or None.
    extra:         unknown top-level keys of the sample, kept verbatim; unknown keys inside the
                   file's ``T_base_tool`` object are kept as a dict under ``extra["T_base_tool"]``.
    """

    index: int
    T_base_tool: np.ndarray
    scan: Scan
    robot_stamp_s: float | None = None
    scan_stamp_s: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "T_base_tool", np.asarray(self.T_base_tool, dtype=float))


@dataclass(frozen=True, eq=False)
class Campaign:
    """A campaign as read from its directory.

    path:               the campaign directory, or None for one built in memory.
    meta:               campaign.json as read (every key kept).
    samples:            the complete samples, in file order.
    truth_T_tool_lidar: (4, 4) true flange-to-lidar transform from truth.json, mm, or None.
    truncated_tail:     True if the last line of samples.jsonl was cut off and ignored.
    """

    path: pathlib.Path | None
    meta: dict
    samples: tuple[Sample, ...]
    truth_T_tool_lidar: np.ndarray | None
    truncated_tail: bool = False

    @property
    def fixture_kind(self) -> FixtureKind:
        """The fixture kind of campaign.json (FixtureKind.INNER or .OUTER)."""
        return FixtureKind(self.meta["fixture"]["kind"])

    @property
    def T_base_tool(self) -> np.ndarray:
        """(N, 4, 4) flange poses in the base frame, mm, one per sample ((0, 4, 4) if empty)."""
        if not self.samples:
            return np.zeros((0, 4, 4))
        return np.stack([s.T_base_tool for s in self.samples])

    def __len__(self) -> int:
        return len(self.samples)


# ----------------------------------------------------------------------------- value checks
# The public helpers below are shared with cellcal/sweep.py, so both formats check values and
# word their errors alike.


def show(value) -> str:
    """A short JSON-ish rendering of a bad value for an error message."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= _SHOWN_CHARS else text[: _SHOWN_CHARS - 3] + "..."


def type_name(value) -> str:
    """The JSON type of a parsed value, for error messages ("a string", "an object", ...)."""
    if isinstance(value, bool):
        return "a boolean"
    if value is None:
        return "null"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "a list"
    return "a number" if isinstance(value, (int, float)) else type(value).__name__


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def finite_number(value, file, line, fld) -> float:
    """A finite JSON number as float; booleans, strings, NaN and infinities are rejected."""
    if not _is_number(value):
        raise DatasetError(file, line, fld, f"not a number ({show(value)})")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise DatasetError(file, line, fld, f"not finite ({show(value)})")
    return x


def _optional_stamp(obj: dict, key, file, line, fld) -> float | None:
    value = obj.get(key)
    return None if value is None else finite_number(value, file, line, fld)


def _number_array(value, file, line, fld, n: int | None = None) -> np.ndarray:
    """(m,) float64 from a JSON list of finite numbers (m == n if n is given).

    The happy path is vectorised: the element types are collected in C (set(map(type, ...)))
    and numpy converts and checks finiteness; only a bad list is walked to name the element.
    A (m,) float64 array stands for a list already known to hold numbers only (cellcal/sweep.py
    parses a scan line's arrays with orjson from number characters alone).
    """
    if isinstance(value, np.ndarray) and value.dtype == np.float64 and value.ndim == 1:
        value = value if np.all(np.isfinite(value)) else value.tolist()
        if isinstance(value, np.ndarray):
            if n is not None and value.size != n:
                raise DatasetError(file, line, fld, f"needs {n} numbers, got {value.size}")
            return value
    if not isinstance(value, list):
        want = f"{n} numbers" if n is not None else "a list of numbers"
        raise DatasetError(file, line, fld, f"needs {want}, got {type_name(value)}")
    if n is not None and len(value) != n:
        raise DatasetError(file, line, fld, f"needs {n} numbers, got {len(value)}")
    arr = None
    if set(map(type, value)) <= _NUMBER_TYPES:
        try:
            arr = np.asarray(value, dtype=float)
        except OverflowError:
            arr = None  # an integer beyond float range: located below
    if arr is None or not np.all(np.isfinite(arr)):
        for i, v in enumerate(value):
            finite_number(v, file, line, f"{fld}[{i}]")
    return arr


def check_json_value(value, file, line, fld):
    """Raise unless value serialises as strict JSON (no NaN/Infinity, JSON types only)."""
    try:
        json.dumps(value, allow_nan=False, default=json_default)
    except (TypeError, ValueError) as exc:
        raise DatasetError(file, line, fld, f"not representable as strict JSON ({exc})") from None


def json_default(obj):
    """Let numpy scalars and arrays (as drivers put them into meta) serialise as JSON."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def dumps(obj) -> str:
    """Compact strict JSON of obj (one jsonl line; numpy values allowed)."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":"), default=json_default)


def require(obj: dict, key, file, line, fld):
    """obj[key], or a DatasetError naming fld as missing."""
    if key not in obj:
        raise DatasetError(file, line, fld, "missing (required)")
    return obj[key]


def require_object(value, file, line, fld) -> dict:
    """value if it is a JSON object, else a DatasetError naming fld."""
    if not isinstance(value, dict):
        raise DatasetError(file, line, fld, f"needs an object, got {type_name(value)}")
    return value


def _check_rigid(T, file, line, fld) -> np.ndarray:
    """(4, 4) float64 proper rigid transform, or a DatasetError saying what is wrong with it."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise DatasetError(file, line, fld, f"not a numeric matrix ({show(T)})") from None
    if T.shape != (4, 4):
        raise DatasetError(file, line, fld, f"needs a (4, 4) matrix, got shape {T.shape}")
    bad = np.argwhere(~np.isfinite(T))
    if bad.size:
        i, j = bad[0]
        raise DatasetError(file, line, fld, f"element [{i}, {j}] is not finite ({T[i, j]})")
    if np.max(np.abs(T[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-9:
        raise DatasetError(file, line, fld, f"last row is {T[3].tolist()}, not [0, 0, 0, 1]")
    R = T[:3, :3]
    dev = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if dev > _ROTATION_TOL:
        raise DatasetError(file, line, fld, f"rotation is not orthonormal (max |R^T R - I| = {dev:.3g})")
    if np.linalg.det(R) < 0:
        raise DatasetError(file, line, fld, "rotation is a reflection (det -1), not a proper rotation")
    return T


def check_index(value, file, line, fld="index") -> int:
    """A record index: an integer >= 0 (booleans refused), else a DatasetError naming fld."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise DatasetError(file, line, fld, f"not an integer ({show(value)})")
    if value < 0:
        raise DatasetError(file, line, fld, f"negative ({int(value)})")
    return int(value)


# ----------------------------------------------------------------------------- JSON <-> objects


def pose_to_json(
    T: np.ndarray, *, file: str = "<memory>", line: int | None = None, field: str = "pose"
) -> dict:
    """{"xyz_mm": [x, y, z], "quat_wxyz": [w, x, y, z]} of a (4, 4) rigid transform in mm.

    Raises DatasetError (naming file, line and field) unless T is a finite proper rigid transform.
    """
    T = _check_rigid(T, file, line, field)
    xyz, q = T_to_xyz_quat(T)
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}


def pose_from_json(obj, file, line: int | None, field: str) -> np.ndarray:
    """(4, 4) transform (mm) from {"xyz_mm": (3,) mm, "quat_wxyz": (4,) unit quaternion}.

    ``file``, ``line`` (1-based or None) and ``field`` (dotted path of obj) name the place in
    error messages. Extra keys of obj are ignored here (sample_from_json keeps them).
    """
    obj = require_object(obj, file, line, field)
    fx, fq = f"{field}.xyz_mm", f"{field}.quat_wxyz"
    xyz = _number_array(require(obj, "xyz_mm", file, line, fx), file, line, fx, 3)
    q = _number_array(require(obj, "quat_wxyz", file, line, fq), file, line, fq, 4)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise DatasetError(file, line, fq, f"norm {norm:.6g} is not 1 (a unit quaternion is required)")
    return T_from_xyz_quat(xyz, q)


@functools.lru_cache(maxsize=256)  # a stream's scans share their few angles
def _angle_to_deg(angle_rad: float) -> float:
    """Shortest decimal degree value whose math.radians is exactly angle_rad (exact round trip)."""
    d = math.degrees(angle_rad)
    for digits in range(1, 18):
        candidate = float(f"{d:.{digits}g}")
        if math.radians(candidate) == angle_rad:
            return candidate
    # Not every double is the radians of a double (the factor pi/180 skips some): take the
    # neighbour that comes closest, one ulp of the radians off at most.
    candidates = (d, math.nextafter(d, math.inf), math.nextafter(d, -math.inf))
    return min(candidates, key=lambda c: abs(math.radians(c) - angle_rad))


def _array_to_json(a: np.ndarray) -> list:
    """List of a (n,) float array; integral values as JSON integers (half the bytes for ranges)."""
    if a.size and np.all(a == np.trunc(a)) and np.max(np.abs(a)) < 2.0**53:
        return a.astype(np.int64).tolist()
    return a.tolist()


def scan_to_json(scan: Scan, *, file: str = "<memory>", line: int | None = None) -> dict:
    """The JSON object of a scan: {"start_angle_deg", "step_deg", "ranges_mm", "rssi"?, meta...}.

    Angles in degrees that read back to the very same radians; ranges mm (0 = no return).
    Raises DatasetError naming ``file``, ``line`` and the field (``scan.ranges_mm[12]``) for
    negative or non-finite ranges, non-finite rssi, or meta keys that clash or are not JSON.
    """
    r = scan.ranges_mm
    bad = np.flatnonzero(~np.isfinite(r) | (r < 0))
    if bad.size:
        i = int(bad[0])
        raise DatasetError(
            file, line, f"scan.ranges_mm[{i}]", f"{r[i]} is not a finite range >= 0 (0 = no return)"
        )
    scan_obj = {
        "start_angle_deg": _angle_to_deg(float(scan.start_angle_rad)),
        "step_deg": _angle_to_deg(float(scan.step_rad)),
        "ranges_mm": _array_to_json(r),
    }
    if scan.rssi is not None:
        bad = np.flatnonzero(~np.isfinite(scan.rssi))
        if bad.size:
            i = int(bad[0])
            raise DatasetError(file, line, f"scan.rssi[{i}]", f"not finite ({scan.rssi[i]})")
        scan_obj["rssi"] = _array_to_json(scan.rssi)
    for key, value in scan.meta.items():
        if key in _SCAN_KEYS or not isinstance(key, str):
            raise DatasetError(file, line, f"scan.meta[{key!r}]", "clashes with a scan key or is not a string")
        check_json_value(value, file, line, f"scan.{key}")
        scan_obj[key] = value
    return scan_obj


def sample_to_json(sample: Sample, *, file: str = "<memory>", line: int | None = None) -> dict:
    """The JSON object of one sample (see module docstring), validated for writing.

    Raises DatasetError naming ``file``, ``line`` and the field if the sample cannot be written
    faithfully: a bad index, a non-finite or improper pose, negative or non-finite ranges,
    non-finite rssi or stamps, or extras that clash with known keys or are not strict JSON.
    """
    index = check_index(sample.index, file, line)
    pose = pose_to_json(sample.T_base_tool, file=file, line=line, field="T_base_tool")
    pose_extra = sample.extra.get("T_base_tool", {})
    if not isinstance(pose_extra, dict):
        raise DatasetError(file, line, "extra.T_base_tool", "must be a dict of extra pose keys")
    for key, value in pose_extra.items():
        if key in _POSE_KEYS:
            raise DatasetError(file, line, f"extra.T_base_tool.{key}", "clashes with a pose key")
        check_json_value(value, file, line, f"T_base_tool.{key}")
        pose[key] = value

    obj = {"index": index, "T_base_tool": pose, "scan": scan_to_json(sample.scan, file=file, line=line)}
    for key in ("robot_stamp_s", "scan_stamp_s"):
        value = getattr(sample, key)
        if value is not None:
            obj[key] = finite_number(value.item() if isinstance(value, np.generic) else value, file, line, key)
    for key, value in sample.extra.items():
        if key == "T_base_tool":
            continue
        if key in _SAMPLE_KEYS or not isinstance(key, str):
            raise DatasetError(file, line, f"extra[{key!r}]", "clashes with a sample key or is not a string")
        check_json_value(value, file, line, key)
        obj[key] = value
    return obj


def sample_from_json(obj, file, line: int | None) -> Sample:
    """Sample from one parsed line of samples.jsonl; DatasetError names file, line and field."""
    if not isinstance(obj, dict):
        raise DatasetError(file, line, None, f"not a JSON object (got {type_name(obj)})")
    index = check_index(require(obj, "index", file, line, "index"), file, line)
    pose_obj = require(obj, "T_base_tool", file, line, "T_base_tool")
    pose_obj = require_object(pose_obj, file, line, "T_base_tool")
    T = pose_from_json(pose_obj, file, line, "T_base_tool")
    scan = scan_from_json(require(obj, "scan", file, line, "scan"), file, line)
    robot_stamp = _optional_stamp(obj, "robot_stamp_s", file, line, "robot_stamp_s")
    scan_stamp = _optional_stamp(obj, "scan_stamp_s", file, line, "scan_stamp_s")

    extra = {k: v for k, v in obj.items() if k not in _SAMPLE_KEYS}
    for key, value in extra.items():
        check_json_value(value, file, line, key)
    pose_extra = {k: v for k, v in pose_obj.items() if k not in _POSE_KEYS}
    if pose_extra:
        for key, value in pose_extra.items():
            check_json_value(value, file, line, f"T_base_tool.{key}")
        extra["T_base_tool"] = pose_extra
    return Sample(index, T, scan, robot_stamp, scan_stamp, extra)


def scan_from_json(obj, file, line) -> Scan:
    """Scan from the parsed ``scan`` object of a line (scan_to_json's inverse); unknown keys go
    to Scan.meta. DatasetError names file, line and the field (``scan.ranges_mm[12]``)."""
    obj = require_object(obj, file, line, "scan")

    def required(key):
        return require(obj, key, file, line, f"scan.{key}")

    start_deg = finite_number(required("start_angle_deg"), file, line, "scan.start_angle_deg")
    step_deg = finite_number(required("step_deg"), file, line, "scan.step_deg")
    if step_deg == 0:
        raise DatasetError(file, line, "scan.step_deg", "is 0 (beams need distinct angles)")
    ranges = _number_array(required("ranges_mm"), file, line, "scan.ranges_mm")
    negative = np.flatnonzero(ranges < 0)
    if negative.size:
        i = int(negative[0])
        raise DatasetError(file, line, f"scan.ranges_mm[{i}]", f"negative ({ranges[i]}); 0 means no return")
    rssi = obj.get("rssi")
    if rssi is not None:
        rssi = _number_array(rssi, file, line, "scan.rssi")
        if rssi.size != ranges.size:
            raise DatasetError(
                file, line, "scan.rssi", f"has {rssi.size} values but scan.ranges_mm has {ranges.size}"
            )
    meta = {k: v for k, v in obj.items() if k not in _SCAN_KEYS}
    for key, value in meta.items():
        check_json_value(value, file, line, f"scan.{key}")
    try:
        return Scan(ranges, math.radians(start_deg), math.radians(step_deg), rssi, meta)
    except ValueError as exc:  # e.g. a step so small its radians underflow to 0
        raise DatasetError(file, line, "scan", str(exc)) from None


# ----------------------------------------------------------------------------- reading


class _DuplicateKey(ValueError):
    pass


def _no_duplicate_keys(pairs):
    """object_pairs_hook: JSON with a repeated key is ambiguous (json keeps the last silently)."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen = set()
        for key, _ in pairs:
            if key in seen:
                raise _DuplicateKey(key)
            seen.add(key)
    return obj


_DECODER = json.JSONDecoder(object_pairs_hook=_no_duplicate_keys)


def parse_json(text: str, file, line: int | None):
    """Parsed JSON; DatasetError (line from the decoder if line is None) on invalid JSON."""
    try:
        return _DECODER.decode(text)
    except _DuplicateKey as exc:
        raise DatasetError(file, line, str(exc), "duplicate key in a JSON object") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(file, line if line is not None else exc.lineno, None,
                           f"not valid JSON: {exc.msg} (column {exc.colno})") from None


def read_json_file(path: pathlib.Path):
    if not path.is_file():
        raise DatasetError(path, None, None, "missing (not a file)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DatasetError(path, None, None, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return parse_json(text, path, None)


def check_format(meta, file, expected: str) -> dict:
    """meta if it is a JSON object whose "format" is ``expected``, else a DatasetError."""
    if not isinstance(meta, dict):
        raise DatasetError(file, None, None, f"needs a JSON object, got {type_name(meta)}")
    if "format" not in meta:
        raise DatasetError(file, None, "format", f"missing (expected {expected!r})")
    if meta["format"] != expected:
        raise DatasetError(file, None, "format", f"is {show(meta['format'])}, this reader reads {expected!r}")
    return meta


def check_kind_object(meta: dict, key: str, kinds: tuple[str, ...], file) -> dict:
    """meta[key] if it is an object whose "kind" is one of ``kinds``, else a DatasetError."""
    allowed = ", ".join(kinds)
    obj = meta.get(key)
    if not isinstance(obj, dict):
        what = "missing" if obj is None else f"needs an object, got {type_name(obj)}"
        raise DatasetError(file, None, key, f"{what} (with kind one of {allowed})")
    if not isinstance(obj.get("kind"), str) or obj["kind"] not in kinds:
        what = "missing" if "kind" not in obj else f"is {show(obj['kind'])}"
        raise DatasetError(file, None, f"{key}.kind", f"{what}; allowed: {allowed}")
    return obj


def _validate_meta(meta, file) -> dict:
    """campaign.json's content: an object with the right format and a known fixture kind."""
    meta = check_format(meta, file, FORMAT)
    check_kind_object(meta, "fixture", _KIND_VALUES, file)
    check_json_value(meta, file, None, None)
    return meta


def _read_truth(path: pathlib.Path) -> np.ndarray | None:
    if not path.exists():
        return None
    obj = require_object(read_json_file(path), path, None, None)
    return pose_from_json(require(obj, "T_tool_lidar", path, None, "T_tool_lidar"), path, None, "T_tool_lidar")


#: What parse_jsonl yields in place of a last line that was cut off (the writer died inside it).
TRUNCATED_TAIL = object()


def parse_jsonl(data: bytes, file, what: str):
    """Yield (line, parsed JSON) for each line of a JSON-lines file's bytes; lines are 1-based.

    Lazily, so a caller converts each line before the next is parsed (a sweep's lists of
    Python numbers would take several times the file's size at once). Only the last line, if it
    has no newline and does not parse, counts as truncated: it yields (line, TRUNCATED_TAIL).
    Any other bad line, blank lines included, raises DatasetError. ``what`` names a line's
    content in the blank-line message ("sample", "scan").
    """
    lines = data.split(b"\n")
    terminated = lines[-1] == b""
    if terminated:
        lines.pop()  # the empty piece after the final newline
    for number, raw in enumerate(lines, start=1):
        is_tail = number == len(lines) and not terminated
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            if is_tail:
                yield number, TRUNCATED_TAIL  # cut inside a multi-byte character
                return
            reason = f"not UTF-8 text ({exc.reason} at byte {exc.start})"
            raise DatasetError(file, number, None, reason) from None
        if not text.strip():
            raise DatasetError(file, number, None, f"blank line (every line must hold one {what})")
        try:
            obj = parse_json(text, file, number)
        except DatasetError:
            if is_tail:
                yield number, TRUNCATED_TAIL
                return
            raise
        yield number, obj


def check_increasing_index(index: int, previous: tuple[int, int] | None, file, line) -> None:
    """Refuse an index that does not follow ``previous`` = (index, line) of the last record."""
    if previous is None:
        return
    last_index, last_line = previous
    if index == last_index:
        raise DatasetError(file, line, "index", f"duplicate index {index} (also on line {last_line})")
    if index < last_index:
        raise DatasetError(file, line, "index", f"{index} follows {last_index} (indices must increase)")


def _parse_samples(data: bytes, file) -> tuple[tuple[Sample, ...], bool]:
    """(samples, truncated_tail) of samples.jsonl's bytes (see parse_jsonl)."""
    samples = []
    truncated = False
    previous: tuple[int, int] | None = None  # (index, line) of the last sample
    for number, obj in parse_jsonl(data, file, "sample"):
        if obj is TRUNCATED_TAIL:
            truncated = True
            break
        sample = sample_from_json(obj, file, number)
        check_increasing_index(sample.index, previous, file, number)
        previous = (sample.index, number)
        samples.append(sample)
    return tuple(samples), truncated


def existing_directory(directory, what: str) -> pathlib.Path:
    """The path of a dataset directory that exists; ``what`` ("campaign") names it in the error."""
    path = pathlib.Path(directory)
    if not path.exists():
        raise DatasetError(path, None, None, f"{what} directory does not exist")
    if not path.is_dir():
        raise DatasetError(path, None, None, f"not a directory (a {what} is a directory)")
    return path


def read_campaign(directory) -> Campaign:
    """Read and validate a campaign directory; DatasetError names the file, line and field."""
    path = existing_directory(directory, "campaign")
    meta = _validate_meta(read_json_file(path / CAMPAIGN_FILE), path / CAMPAIGN_FILE)
    samples_path = path / SAMPLES_FILE
    if not samples_path.is_file():
        raise DatasetError(samples_path, None, None, "missing (an empty campaign has an empty file)")
    samples, truncated = _parse_samples(samples_path.read_bytes(), samples_path)
    truth = _read_truth(path / TRUTH_FILE)
    return Campaign(path, meta, samples, truth, truncated)


# ----------------------------------------------------------------------------- writing


def _fsync_directory(directory: pathlib.Path) -> None:
    """Make a created or replaced directory entry durable (POSIX; a no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json_atomic(path: pathlib.Path, obj) -> None:
    """Write obj as JSON to path so a reader sees the old file or the whole new one, never half."""
    text = json.dumps(obj, allow_nan=False, indent=2, default=json_default) + "\n"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)


class CampaignWriter:
    """Writes a campaign sample by sample; every appended sample is on disk when append returns.

    Use :meth:`create` for a new campaign and :meth:`open` to resume one; both return a writer
    that is also a context manager.
    """

    def __init__(self, directory: pathlib.Path, meta: dict, fh, next_index: int, n_lines: int, size: int):
        self.directory = directory
        self.meta = meta
        self.next_index = next_index
        self._fh = fh
        self._lines = n_lines
        self._size = size

    @property
    def samples_path(self) -> pathlib.Path:
        return self.directory / SAMPLES_FILE

    @classmethod
    def create(cls, directory, meta: dict, *, exist_ok: bool = False) -> CampaignWriter:
        """Start a new campaign in directory (made if needed) with campaign.json from meta.

        meta must hold fixture.kind, a FixtureKind value; "format" is filled in. A directory already
        holding a campaign is refused unless exist_ok, which starts it over (its samples and
        truth are discarded).
        """
        path = pathlib.Path(directory)
        meta = dict(meta)
        if meta.setdefault("format", FORMAT) != FORMAT:
            reason = f"is {show(meta['format'])}, expected {FORMAT!r}"
            raise DatasetError(path / CAMPAIGN_FILE, None, "format", reason)
        meta = _validate_meta(meta, path / CAMPAIGN_FILE)
        if path.exists() and not path.is_dir():
            raise DatasetError(path, None, None, "not a directory (a campaign is a directory)")
        existing = [n for n in (CAMPAIGN_FILE, SAMPLES_FILE, TRUTH_FILE) if (path / n).exists()]
        if existing and not exist_ok:
            raise DatasetError(path, None, None, f"already holds a campaign ({', '.join(existing)}); "
                               "resume it with CampaignWriter.open or pass exist_ok=True to start over")
        path.mkdir(parents=True, exist_ok=True)
        # samples.jsonl first, so a directory with campaign.json always has its samples file.
        fh = open(path / SAMPLES_FILE, "wb", buffering=0)
        try:
            os.fsync(fh.fileno())
            (path / TRUTH_FILE).unlink(missing_ok=True)
            write_json_atomic(path / CAMPAIGN_FILE, meta)
        except BaseException:
            fh.close()
            raise
        return cls(path, meta, fh, 0, 0, 0)

    @classmethod
    def open(cls, directory) -> CampaignWriter:
        """Resume an existing campaign: validate it, drop a truncated last line, append after it.

        Only a last line that read_campaign flags as truncated is cut; a complete last sample
        that lacks its newline gets one.
        """
        campaign = read_campaign(directory)
        path = campaign.path
        samples_path = path / SAMPLES_FILE
        data = samples_path.read_bytes()
        fh = open(samples_path, "ab", buffering=0)
        try:
            if data and not data.endswith(b"\n"):
                tail_start = data.rfind(b"\n") + 1
                if campaign.truncated_tail:
                    fh.truncate(tail_start)
                    data = data[:tail_start]
                else:
                    _write_all(fh, b"\n")
                    data += b"\n"
                os.fsync(fh.fileno())
        except BaseException:
            fh.close()
            raise
        next_index = campaign.samples[-1].index + 1 if campaign.samples else 0
        return cls(path, campaign.meta, fh, next_index, data.count(b"\n"), len(data))

    def append(self, sample: Sample) -> None:
        """Validate sample, write it as one line, flush and fsync; nothing is written if invalid.

        The index must be >= next_index (gaps allowed, strictly increasing).
        """
        self._check_open("append")
        line = self._lines + 1
        index = check_index(sample.index, self.samples_path, line)
        if index < self.next_index:
            raise DatasetError(self.samples_path, line, "index",
                               f"{index} is below the next index {self.next_index} (indices must increase)")
        data = (dumps(sample_to_json(sample, file=str(self.samples_path), line=line)) + "\n").encode("ascii")
        append_line(self._fh, data, self._size, fsync=True)
        self._size += len(data)
        self._lines += 1
        self.next_index = index + 1

    def write_truth(self, T_tool_lidar: np.ndarray) -> None:
        """Write truth.json atomically: T_tool_lidar (4, 4) the true flange-to-lidar transform, mm."""
        self._check_open("write_truth")
        path = self.directory / TRUTH_FILE
        pose = pose_to_json(T_tool_lidar, file=str(path), line=None, field="T_tool_lidar")
        write_json_atomic(path, {"T_tool_lidar": pose})

    def close(self) -> None:
        """Close the samples file; closing again does nothing."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    @property
    def closed(self) -> bool:
        return self._fh is None

    def _check_open(self, what: str) -> None:
        if self._fh is None:
            raise ValueError(f"campaign writer for {self.directory}: {what} after close")

    def __enter__(self) -> CampaignWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def append_line(fh, data: bytes, size: int, *, fsync: bool) -> None:
    """Append one whole line to an unbuffered file now ``size`` bytes long (and fsync it if
    asked); if that fails the file is cut back to ``size``, so no partial line is left behind
    for the next append to glue onto."""
    try:
        _write_all(fh, data)
        if fsync:
            os.fsync(fh.fileno())
    except BaseException:
        try:
            fh.truncate(size)
            fh.seek(size)  # truncate leaves the position past the end: the next line would follow a hole
        except OSError:
            pass
        raise


def _write_all(fh, data: bytes) -> None:
    """Write every byte through an unbuffered file (a raw write may write only part)."""
    view = memoryview(data)
    while view:
        n = fh.write(view)
        view = view[n:]
