"""Cloud files and calibration files: what ``cellcal cloud`` reads and writes.

A cloud (cellcal.cloud.Cloud) is written as

- binary little-endian PLY (plyfile), one ``vertex`` element with the properties
  ``x y z`` (float32, base frame, mm), ``stamp_s`` (float64, pose clock, s), ``scan_index``
  (uint32), ``beam_index`` (uint16) and ``rssi`` (float32, NaN where none): the x, y, z vertex
  CloudCompare, Open3D and PCL read, with the rest as extra scalar fields. x, y, z are float32
  because that is the point type those tools hold (PCL's PointXYZ, CloudCompare's local
  coordinates); within 8 m of the base its step is at most 0.0005 mm, four thousand times
  finer than the scanner's range noise. ``stamp_s`` needs float64: host seconds are ~1e9.
  The header's ``obj_info`` lines carry the frame, the units, the time offset and the scan
  counts.
- ``.npz`` (numpy): the Cloud's arrays at full precision (``points_mm`` float64 (K, 3),
  ``stamp_s``, ``scan_index``, ``beam_index``, ``rssi``) and ``scans_used``,
  ``scans_dropped_json``, ``time_offset_s``.

Both are written to a temporary file beside the target and renamed over it, so a target is
either the old file or the whole new one.

A calibration is any JSON object holding ``T_tool_lidar`` as ``cellcal solve --json`` prints
it and api/export.py exports a stored one: ``{"matrix": (4, 4)}`` and/or ``{"xyz_mm": (3,),
"quat_wxyz": (4,)}`` in mm (both given: they must agree).
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile

import numpy as np
import plyfile

from cellcal.cloud import Cloud
from cellcal.dataset import pose_from_json, read_json_file, require_object
from cellcal.errors import DatasetError
from cellcal.geometry import is_rigid, rotation_error_deg, translation_error_mm

__all__ = ["CLOUD_SUFFIXES", "write_cloud", "read_cloud", "read_calibration", "replace_atomically"]

CLOUD_SUFFIXES = (".ply", ".npz")

_VERTEX_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("stamp_s", "<f8"), ("scan_index", "<u4"), ("beam_index", "<u2"), ("rssi", "<f4"),
])
_INFO = "cellcal"
# The two forms of one calibration come from one matrix: they agree to rounding, far inside
# these. A larger difference means one of them was edited.
_AGREE_DEG = 1e-6
_AGREE_MM = 1e-6


def _suffix(path: pathlib.Path) -> str:
    s = path.suffix.lower()
    if s not in CLOUD_SUFFIXES:
        raise ValueError(f"{path}: a cloud file ends in {' or '.join(CLOUD_SUFFIXES)}, not {path.suffix or 'nothing'!r}")
    return s


def replace_atomically(path: pathlib.Path, write) -> None:
    """Call write(binary file) on a temporary file beside path, fsync it, rename it over path
    (a reader sees the old file or the whole new one; the temporary file is removed on failure)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def write_cloud(path, cloud: Cloud) -> pathlib.Path:
    """Write ``cloud`` to ``path`` (.ply or .npz, by its suffix); return the path.

    ValueError for another suffix, or indices beyond the PLY's integer types."""
    path = pathlib.Path(path)
    kind = _suffix(path)
    if kind == ".ply":
        element = plyfile.PlyElement.describe(_vertex_array(cloud), "vertex")
        data = plyfile.PlyData([element], text=False, byte_order="<", obj_info=_info_lines(cloud))
        replace_atomically(path, data.write)
    else:
        arrays = {
            "points_mm": cloud.points_mm, "stamp_s": cloud.stamp_s, "scan_index": cloud.scan_index,
            "beam_index": cloud.beam_index, "rssi": cloud.rssi, "scans_used": np.int64(cloud.scans_used),
            "scans_dropped_json": np.str_(json.dumps(cloud.scans_dropped)),
            "time_offset_s": np.float64(cloud.time_offset_s),
        }
        replace_atomically(path, lambda fh: np.savez(fh, **arrays))
    return path


def _vertex_array(cloud: Cloud) -> np.ndarray:
    for name, values, top in (("scan_index", cloud.scan_index, 2**32 - 1), ("beam_index", cloud.beam_index, 2**16 - 1)):
        if values.size and (values.min() < 0 or values.max() > top):
            raise ValueError(f"{name} spans {values.min()}..{values.max()}, beyond the PLY's 0..{top}")
    v = np.empty(len(cloud), dtype=_VERTEX_DTYPE)
    v["x"], v["y"], v["z"] = cloud.points_mm.T
    v["stamp_s"] = cloud.stamp_s
    v["scan_index"] = cloud.scan_index
    v["beam_index"] = cloud.beam_index
    v["rssi"] = cloud.rssi
    return v


def _info_lines(cloud: Cloud) -> list[str]:
    return [
        f"{_INFO} frame base, units mm; stamp_s on the pose clock, s",
        f"{_INFO} time_offset_s {cloud.time_offset_s!r}",
        f"{_INFO} scans_used {cloud.scans_used}",
        f"{_INFO} scans_dropped {json.dumps(cloud.scans_dropped, separators=(',', ':'))}",
    ]


def read_cloud(path) -> Cloud:
    """A cloud file written by write_cloud (or any PLY with a vertex element holding x, y, z:
    its other fields, where missing, read as NaN stamps and rssi, and -1 indices).

    DatasetError naming the file for a file that is not such a cloud."""
    path = pathlib.Path(path)
    kind = _suffix(path)
    if not path.is_file():
        raise DatasetError(path, None, None, "missing (not a file)")
    if kind == ".npz":
        return _read_npz(path)
    try:
        ply = plyfile.PlyData.read(str(path))
    except (plyfile.PlyParseError, plyfile.PlyHeaderParseError, ValueError, EOFError) as e:
        raise DatasetError(path, None, None, f"not a readable PLY file ({e})") from None
    if "vertex" not in ply:
        raise DatasetError(path, None, "vertex", "missing (a point cloud needs a vertex element)")
    v = ply["vertex"].data
    names = v.dtype.names or ()
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise DatasetError(path, None, f"vertex.{axis}", "missing (a point needs x, y, z)")
    k = len(v)

    def column(name, dtype, fill):
        return np.asarray(v[name], dtype=dtype) if name in names else np.full(k, fill, dtype=dtype)

    info = _parse_info(ply.obj_info, path)
    return Cloud(
        points_mm=np.column_stack([np.asarray(v[a], dtype=float) for a in ("x", "y", "z")]).reshape(k, 3),
        stamp_s=column("stamp_s", float, np.nan), scan_index=column("scan_index", np.int64, -1),
        beam_index=column("beam_index", np.int64, -1), rssi=column("rssi", float, np.nan),
        scans_used=int(info.get("scans_used", 0)), scans_dropped=info.get("scans_dropped", {}),
        time_offset_s=float(info.get("time_offset_s", 0.0)),
    )


def _parse_info(lines, path) -> dict:
    out: dict = {}
    for line in lines:
        head, _, rest = line.partition(" ")
        key, _, value = rest.partition(" ")
        if head != _INFO or key not in ("time_offset_s", "scans_used", "scans_dropped"):
            continue
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            raise DatasetError(path, None, f"obj_info {key}", f"not a JSON value ({value[:40]!r})") from None
    return out


def _read_npz(path: pathlib.Path) -> Cloud:
    try:
        with np.load(path, allow_pickle=False) as z:
            need = ("points_mm", "stamp_s", "scan_index", "beam_index", "rssi", "scans_used",
                    "scans_dropped_json", "time_offset_s")
            for name in need:
                if name not in z.files:
                    raise DatasetError(path, None, name, "missing (not a cellcal cloud)")
            points = np.asarray(z["points_mm"], dtype=float)
            if points.ndim != 2 or points.shape[1] != 3:
                raise DatasetError(path, None, "points_mm", f"needs shape (K, 3), got {points.shape}")
            k = points.shape[0]
            cols = {name: np.asarray(z[name]) for name in ("stamp_s", "scan_index", "beam_index", "rssi")}
            for name, a in cols.items():
                if a.shape != (k,):
                    raise DatasetError(path, None, name, f"needs shape ({k},) like points_mm, got {a.shape}")
            return Cloud(
                points_mm=points, stamp_s=cols["stamp_s"].astype(float), scan_index=cols["scan_index"].astype(np.int64),
                beam_index=cols["beam_index"].astype(np.int64), rssi=cols["rssi"].astype(float),
                scans_used=int(z["scans_used"]), scans_dropped=json.loads(str(z["scans_dropped_json"])),
                time_offset_s=float(z["time_offset_s"]),
            )
    except (OSError, ValueError, EOFError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(path, None, None, f"not a readable .npz file ({e})") from None


def read_calibration(path) -> np.ndarray:
    """(4, 4) T_tool_lidar (mm) from a JSON file holding a ``T_tool_lidar`` object (see the
    module docstring). A calibration the file marks ``"trusted": false`` is refused.

    DatasetError naming the file and the field for anything else."""
    path = pathlib.Path(path)
    doc = require_object(read_json_file(path), path, None, None)
    if doc.get("trusted") is False:
        why = doc.get("untrusted_reason")
        raise DatasetError(path, None, "trusted", "the calibration is marked untrusted" + (f" ({why})" if why else ""))
    obj = doc.get("T_tool_lidar")
    if obj is None:
        raise DatasetError(path, None, "T_tool_lidar",
                           "missing (needs an object with matrix, or xyz_mm and quat_wxyz, as `cellcal solve --json` prints)")
    if not isinstance(obj, dict):
        raise DatasetError(path, None, "T_tool_lidar", "needs an object with matrix, or xyz_mm and quat_wxyz")
    T_matrix = None
    if "matrix" in obj:
        rows = obj["matrix"]
        if not (isinstance(rows, list) and all(isinstance(r, list) for r in rows) and len({len(r) for r in rows}) < 2
                and all(type(x) in (int, float) for r in rows for x in r)):
            raise DatasetError(path, None, "T_tool_lidar.matrix", "needs 4 rows of 4 numbers")
        T_matrix = np.array(rows, dtype=float)
        if T_matrix.shape != (4, 4):
            raise DatasetError(path, None, "T_tool_lidar.matrix", f"needs a (4, 4) matrix, got shape {T_matrix.shape}")
        if not is_rigid(T_matrix):
            raise DatasetError(path, None, "T_tool_lidar.matrix",
                               "is not a rigid transform (finite, orthonormal rotation with det +1, last row 0 0 0 1)")
    T_pose = None
    if "xyz_mm" in obj or "quat_wxyz" in obj:
        T_pose = pose_from_json(obj, path, None, "T_tool_lidar")
    if T_matrix is None and T_pose is None:
        raise DatasetError(path, None, "T_tool_lidar", "has neither matrix nor xyz_mm and quat_wxyz")
    if T_matrix is not None and T_pose is not None:
        d_deg, d_mm = rotation_error_deg(T_matrix, T_pose), translation_error_mm(T_matrix, T_pose)
        if d_deg > _AGREE_DEG or d_mm > _AGREE_MM:
            raise DatasetError(path, None, "T_tool_lidar",
                               f"matrix and xyz_mm/quat_wxyz disagree by {d_deg:.3g} deg, {d_mm:.3g} mm")
    return T_matrix if T_matrix is not None else T_pose

