"""What cellcal.features finds in a scan (CornerFeature), how it is tuned (FeatureParams), and
the chain each fixture kind makes: its joint pattern and the line of each of its segments."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..fixture import FixtureKind
from ..scan import Scan
from .lines import Line2D

__all__ = ["DEFAULT_PARAMS", "LINE_OF_PIECE", "PATTERN", "CornerFeature", "FeatureParams"]

# Joint types each kind needs, in beam order.
PATTERN = {
    FixtureKind.INNER: ("concave", "concave"),
    FixtureKind.OUTER: ("concave", "convex", "concave"),
}
# Line index of each segment of the chain, in beam order.
LINE_OF_PIECE = {FixtureKind.INNER: (0, 1, 2), FixtureKind.OUTER: (0, 1, 2, 0)}


@dataclass(frozen=True, eq=False)
class CornerFeature:
    """The corner as one scan shows it.

    kind:     FixtureKind.INNER or FixtureKind.OUTER.
    lines:    three lines, see the cellcal.features docstring for their order.
    labels:   (n_beams,) int, -1 = beam not on the feature, k = beam is an inlier of lines[k].
    segments: (first_beam, last_beam, line_index) of each segment in beam order; inner: three,
              outer: four (floor, wall, wall, floor; both floor pieces have line_index 0).
    """

    kind: FixtureKind
    lines: tuple[Line2D, Line2D, Line2D]
    labels: np.ndarray
    segments: tuple[tuple[int, int, int], ...]

    def points(self, scan: Scan, k: int) -> np.ndarray:
        """(m, 2) inlier points of ``lines[k]`` in beam order, lidar frame, mm."""
        if scan.n_beams != self.labels.size:
            raise ValueError(f"scan has {scan.n_beams} beams but the feature labels {self.labels.size}")
        return scan.points_xy()[self.labels == k]


@dataclass(frozen=True)
class FeatureParams:
    """Tuning of cellcal.features.extract_corner.

    min_points_per_face: fewest inliers a line may have.
    inlier_mm:           floor of the inlier band (half width, mm); the band widens to
                         ``inlier_k`` times the scan's robust range-noise sigma when that is larger.
    inlier_k:            band width in robust sigmas.
    max_gap_beams:       most consecutive beams inside a face that may be missing or outliers
                         (dropouts, spikes) without cutting the face.
    corner_tolerance_mm: how far the intersection of two neighbouring lines may lie from the
                         facing ends of their segments, beyond the beam spacing across the gap.
    min_angle_between_lines_deg: the three lines must be at least this far from parallel.
    min_grazing_deg:     smallest angle between beam and surface at which neighbouring returns
                         still count as one surface (sets the range-jump breakpoints).
    min_segment_points:  pieces with fewer points are noise (spikes, mixed edge points).
    split_gain_sigma2:   two neighbouring segments stay apart only if two lines lower the
                         summed squared residual by more than this many sigma^2 below one line
                         (sigma = band / inlier_k).
    floor_inlier_fraction: outer corner: share of each floor piece's points that must lie in
                         the band of the line fitted to both pieces.
    max_range_mm:        returns farther than this are ignored (limits the search to the fixture).
    refit_iterations:    most assign-and-refit rounds on the chosen chain.
    """

    min_points_per_face: int = 8
    inlier_mm: float = 8.0
    inlier_k: float = 4.0
    max_gap_beams: int = 6
    corner_tolerance_mm: float = 15.0
    min_angle_between_lines_deg: float = 8.0
    min_grazing_deg: float = 5.0
    min_segment_points: int = 3
    split_gain_sigma2: float = 25.0
    floor_inlier_fraction: float = 0.8
    max_range_mm: float = float("inf")
    refit_iterations: int = 5

    def __post_init__(self):
        positive = {f.name for f in fields(self)} - {"max_gap_beams"}
        for name in positive:
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"FeatureParams.{name} must be > 0, got {v!r}")
        if self.max_gap_beams < 0:
            raise ValueError(f"FeatureParams.max_gap_beams must be >= 0, got {self.max_gap_beams!r}")
        if self.min_segment_points < 2 or self.min_points_per_face < 2:
            raise ValueError("FeatureParams.min_segment_points and min_points_per_face must be >= 2")
        if not 0 < self.floor_inlier_fraction <= 1:
            raise ValueError(
                f"FeatureParams.floor_inlier_fraction must be in (0, 1], got {self.floor_inlier_fraction!r}"
            )
        if not 0 < self.min_grazing_deg < 90 or not 0 < self.min_angle_between_lines_deg < 90:
            raise ValueError(
                "FeatureParams.min_grazing_deg and min_angle_between_lines_deg must be in (0, 90)"
            )


DEFAULT_PARAMS = FeatureParams()  # frozen: one instance serves every call without params
