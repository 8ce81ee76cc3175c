"""A stored calibration as a file for other tools: JSON, YAML, or a URDF fixed-joint snippet.

URDF convention: <origin xyz="x y z" rpy="r p y"/> with xyz in metres and rpy in radians,
where R = Rz(y) @ Ry(p) @ Rx(r): roll about the parent's fixed x axis, then pitch about its
fixed y, then yaw about its fixed z. That is scipy's Rotation.from_euler("xyz", [r, p, y])
(lower-case = extrinsic = fixed axes), which is what urdf_origin and T_from_urdf_origin use.
The joint's parent link is the tool (flange) frame and its child the lidar frame, so the
joint's transform is T_tool_lidar (the parent-from-child transform URDF expects).
"""

from __future__ import annotations

import re
from xml.sax.saxutils import quoteattr

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from cellcal.geometry import T_to_xyz_quat, make_T

from .store import CalibrationRecord

__all__ = ["FORMATS", "MEDIA_TYPES", "urdf_origin", "T_from_urdf_origin", "export_document", "to_json", "to_yaml", "to_urdf"]

FORMATS = ("json", "yaml", "urdf")
MEDIA_TYPES = {"json": "application/json", "yaml": "application/yaml", "urdf": "application/xml"}
LINK_NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_.\-]*$"
_LINK_RE = re.compile(LINK_NAME_PATTERN)


def urdf_origin(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz_m (3,), rpy_rad (3,)) of a (4, 4) transform in mm, in URDF's convention (above)."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3] / 1000.0, Rotation.from_matrix(T[:3, :3]).as_euler("xyz")


def T_from_urdf_origin(xyz_m, rpy_rad) -> np.ndarray:
    """(4, 4) transform in mm from a URDF origin (xyz in m, rpy in rad)."""
    R = Rotation.from_euler("xyz", np.asarray(rpy_rad, dtype=float)).as_matrix()
    return make_T(R, np.asarray(xyz_m, dtype=float) * 1000.0)


def export_document(rec: CalibrationRecord, cell: str) -> dict:
    """The calibration as plain data: T_tool_lidar (matrix, xyz_mm, quat_wxyz), provenance,
    uncertainty (1 sd per tool axis) and the URDF origin."""
    T = rec.T_tool_lidar
    xyz, q = T_to_xyz_quat(T)
    xyz_m, rpy = urdf_origin(T)
    unc = rec.result.get("uncertainty") or {}
    return {
        "format": "cellcal.calibration/1",
        "cell": cell,
        "calibration_id": rec.id,
        "campaign_id": rec.campaign_id,
        "created_s": rec.created_s,
        "method": rec.method,
        "trusted": rec.trusted,
        "frames": {"parent": "tool", "child": "lidar", "meaning": "p_tool = T_tool_lidar @ p_lidar"},
        "T_tool_lidar": {"matrix": T.tolist(), "xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()},
        "uncertainty": {"sd_rot_deg": unc.get("sd_rot_deg"), "sd_trans_mm": unc.get("sd_trans_mm")},
        "urdf_origin": {"xyz_m": xyz_m.tolist(), "rpy_rad": rpy.tolist(), "convention": "fixed-axis x, y, z (scipy 'xyz')"},
    }


def to_json(rec: CalibrationRecord, cell: str) -> dict:
    return export_document(rec, cell)


def to_yaml(rec: CalibrationRecord, cell: str) -> str:
    return yaml.safe_dump(export_document(rec, cell), sort_keys=False)


def _numbers(v) -> str:
    # repr gives the shortest string that reads back to the same double: no precision lost.
    return " ".join(repr(float(x)) for x in v)


def to_urdf(rec: CalibrationRecord, parent_link: str = "tool0", child_link: str = "lidar") -> str:
    """A <joint name="tool_to_lidar" type="fixed"> snippet; link names must be XML-name-like."""
    for what, name in (("parent_link", parent_link), ("child_link", child_link)):
        if not _LINK_RE.match(name):
            raise ValueError(f"{what} {name!r}: a link name is letters, digits, '_', '.', '-', not starting with a digit")
    xyz_m, rpy = urdf_origin(rec.T_tool_lidar)
    return (
        f"<!-- cellcal calibration {rec.id} (campaign {rec.campaign_id}, method {rec.method}): "
        f"xyz in m, rpy in rad, fixed-axis roll-pitch-yaw -->\n"
        f'<joint name="tool_to_lidar" type="fixed">\n'
        f"  <parent link={quoteattr(parent_link)}/>\n"
        f"  <child link={quoteattr(child_link)}/>\n"
        f'  <origin xyz="{_numbers(xyz_m)}" rpy="{_numbers(rpy)}"/>\n'
        f"</joint>\n"
    )
