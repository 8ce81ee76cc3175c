"""Corner feature extraction from one 2D scan (the paper's sections 2 and 3.1, docs/method.md).

The scan plane cuts the fixture's plates in straight segments. This module finds them among
the returns of one :class:`~cellcal.scan.Scan`, fits a line to each by total least squares and
labels every beam with the line it lies on.

Pipeline:

1. valid beams become points in the lidar frame (mm); the range noise of the scan is estimated
   from second differences of neighbouring ranges and sets the inlier band
   ``max(inlier_mm, inlier_k * sigma)``;
2. the points are cut into runs at range jumps and long gaps, each run is split recursively
   at its farthest point from the chord, tiny pieces (spikes, mixed edge points) are dropped;
   then neighbouring pieces are merged when two lines explain them no better than noise
   would, else their common breakpoint is moved to where two lines fit best, and each piece
   grows over unassigned in-band returns (across dropouts and spikes) up to its neighbours;
3. chains of adjacent segments are searched whose joints are geometrically consistent: the
   two lines' intersection lies at the facing ends of both segments, the joint is concave
   (inner corner) or follows floor-wall-wall-floor = concave, convex, concave (outer corner),
   the lines are not nearly parallel; the chain with most points wins;
4. the chosen chain is refined: beams are assigned to lines by the beam angle of each joint
   (the visible surface switches exactly there), the outer ends are grown over contiguous
   inliers allowing small gaps, and the lines are refit until the labels stop changing.

Two passes run these steps, each in a module of its own. The careful pass
(cellcal.features.careful) does them as written above. The fast pass (cellcal.features.fast)
does them the short way: points from a cached beam table, chord splitting and merging from moment
sums (one reduceat gives every piece's TLS fit), but no breakpoint moves or growth into gaps,
joints and chains in plain floats, and the refinement with one matrix product per assignment.
The fast pass answers only when its chain passes every test the careful pass makes and no
neighbouring segment meets the chain's ends (a sign its pieces needed those moves).
Otherwise the careful pass decides, and only the careful pass raises. Step 1 (the valid returns
and their band, cellcal.features.returns) runs once for both; the line fit and the feature types
(cellcal.features.lines, cellcal.features.feature) are shared. In simulated campaigns
the fast pass answers about 98 % of scans (every noise-free one, 94-97 % in clutter). Where
both answer, they agree, except that now and then a noisy beam beside a joint lands on the
other side.

Many scans at once: cellcal.features.batch.extract_corners runs the fast pass over the
concatenated returns of up to 128 scans as array operations and leaves the careful pass the
scans it does not answer; every scan gets what extract_corner gives it (the lines to rounding).
The stop-and-scan solve (cellcal.calibrate.extract) extracts that way.

Line order (the corner solver depends on it): inner corner, three lines in the beam order of
their segments; outer corner, ``lines[0]`` is the floor fitted jointly to both floor pieces,
``lines[1]`` and ``lines[2]`` the two walls in beam order. ``labels`` index into ``lines``.
"""

from __future__ import annotations

from ..fixture import FixtureKind
from ..scan import Scan
from .careful import careful_extract
from .fast import fast_extract
from .feature import DEFAULT_PARAMS, CornerFeature, FeatureParams
from .lines import Line2D, fit_line_tls
from .returns import valid_returns

__all__ = ["CornerFeature", "FeatureParams", "Line2D", "extract_corner", "fit_line_tls"]


def extract_corner(
    scan: Scan, kind: FixtureKind | str = FixtureKind.INNER, scan_id=None, params: FeatureParams | None = None
) -> CornerFeature:
    """Find the fixture corner in one scan: three lines and the beam labels.

    scan:    the ranges (lidar frame; beam i at start_angle_rad + i * step_rad).
    kind:    the FixtureKind (or its name, FixtureKind.parse): INNER (three faces, two concave
             joints) or OUTER (floor, wall, wall, floor).
    scan_id: names the scan in error messages ("?" if not given).
    Raises FeatureError (DegenerateScanError for nearly parallel lines) with the reason when the
    scan does not show the feature; ValueError naming the scan for an unknown kind.

    The fast pass answers clean views; whenever one of its own checks fails, the careful pass
    decides, and it alone raises.
    """
    sid = "?" if scan_id is None else scan_id
    p = DEFAULT_PARAMS if params is None else params
    try:
        kind = FixtureKind.parse(kind)
    except ValueError as e:
        raise ValueError(f"scan {sid}: {e}") from None
    returns = valid_returns(scan, p)
    feature = fast_extract(scan, kind, p, returns)
    if feature is not None:
        return feature
    return careful_extract(scan, kind, sid, p, returns)
