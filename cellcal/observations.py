"""Labelled plane observations of a campaign: what every refinement and estimator consumes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PlaneObservations"]


@dataclass(frozen=True, eq=False)
class PlaneObservations:
    """Points on the fixture's planes, seen from N robot poses.

    T_base_tool: (N, 4, 4) flange (tool) poses in the robot base frame, mm.
    scan:        (P,) int, index 0..N-1 into T_base_tool of the scan each point came from.
    face:        (P,) int, plane label 0..F-1 (0 = floor pi1, 1 = pi2 (x-z), 2 = pi3 (y-z)).
    xy_mm:       (P, 2) point coordinates in the lidar frame (scan plane z = 0), mm.
    ray_xy:      (P, 2) unit beam direction of each point in the lidar frame (for the incidence
                 angle: a range error moves the point along this ray).
    """

    T_base_tool: np.ndarray
    scan: np.ndarray
    face: np.ndarray
    xy_mm: np.ndarray
    ray_xy: np.ndarray

    def __post_init__(self):
        T = np.asarray(self.T_base_tool, dtype=float)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T_base_tool must be (N, 4, 4), got {T.shape}")
        scan = np.asarray(self.scan, dtype=np.int64).reshape(-1)
        face = np.asarray(self.face, dtype=np.int64).reshape(-1)
        xy = np.asarray(self.xy_mm, dtype=float).reshape(-1, 2)
        ray = np.asarray(self.ray_xy, dtype=float).reshape(-1, 2)
        P = scan.size
        if not (face.size == P and xy.shape[0] == P and ray.shape[0] == P):
            raise ValueError(
                f"scan ({P}), face ({face.size}), xy_mm ({xy.shape[0]}), ray_xy ({ray.shape[0]}) lengths differ"
            )
        if P and (scan.min() < 0 or scan.max() >= T.shape[0]):
            raise ValueError(f"scan index out of range 0..{T.shape[0] - 1}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("xy_mm holds non-finite points")
        for name, v in (("T_base_tool", T), ("scan", scan), ("face", face), ("xy_mm", xy), ("ray_xy", ray)):
            object.__setattr__(self, name, v)

    @property
    def n_scans(self) -> int:
        return int(self.T_base_tool.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.face.max()) + 1 if self.face.size else 0

    def points_base(self, T_tool_lidar: np.ndarray) -> np.ndarray:
        """(P, 3) points mapped into the base frame with a given T_tool_lidar (4, 4), mm."""
        T_base_lidar = self.T_base_tool @ T_tool_lidar
        R = T_base_lidar[self.scan, :3, :3]
        t = T_base_lidar[self.scan, :3, 3]
        return np.einsum("pij,pj->pi", R[:, :, :2], self.xy_mm) + t

    def subset(self, scans) -> PlaneObservations:
        """Observations of the given scan indices only, renumbered 0..len(scans)-1 in that order."""
        scans = np.asarray(scans, dtype=np.int64).reshape(-1)
        remap = -np.ones(self.n_scans, dtype=np.int64)
        remap[scans] = np.arange(scans.size)
        keep = remap[self.scan] >= 0
        return PlaneObservations(
            self.T_base_tool[scans], remap[self.scan[keep]], self.face[keep], self.xy_mm[keep], self.ray_xy[keep]
        )
