"""A PNG picture of a base-frame point cloud, so an integrator looks before trusting a number
(issue 12, part 3).

Two views side by side: from above (base x-y) and from the side (base x-z), the points coloured
by their height (base z, mm, with a colour bar), equal aspect, axes in mm; the located nozzle's
bottom-face centre marked in both and its axis drawn in the side view. Drawn with matplotlib's
Agg canvas on a Figure of its own (no pyplot state, so service threads may draw at once) and
written with api/cloudio.py's replace_atomically.
"""

from __future__ import annotations

import io
import math
import pathlib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from api.cloudio import replace_atomically

__all__ = ["MAX_DRAWN_POINTS", "NOZZLE_WINDOW_DIAMETERS", "write_cloud_png"]

#: Points drawn at most: a larger cloud is drawn as every k-th point (the title says so). A view
#: is about 500 x 450 pixels, so 60,000 points already cover it as densely as a pixel shows, at
#: a quarter of 200,000's drawing time (3-5 s a picture).
MAX_DRAWN_POINTS = 60_000
#: A picture of a located nozzle shows this many diameters either side of its centre (window_mm).
NOZZLE_WINDOW_DIAMETERS = 3.0
# Share of the points left out at either end of each axis when framing a view without a window,
# so a few spikes do not shrink the cloud to a dot.
_FRAME_QUANTILE = 0.2
_SIZE_IN = (12.0, 5.5)
_DPI = 100


def write_cloud_png(path, points_mm, *, center_mm=None, axis=None, title: str = "",
                    window_mm: float | None = None) -> pathlib.Path:
    """Draw ``points_mm`` (K, 3, base frame, mm) into the PNG file ``path`` and return its path.

    center_mm (3,): a centre to mark (the located bottom-face centre, base frame, mm); axis (3,):
    a direction to draw from it in the side view (unit, base frame). window_mm: with center_mm,
    show only the points within this distance of the centre in x and y (mm); else the views
    draw the points inside the cloud's 0.2 %..99.8 % range of each view's two axes. The image is
    1200 x 550 pixels.

    ValueError for points that are not (K, 3), a centre or axis that is not 3 finite numbers, or
    a window that is not > 0.
    """
    path = pathlib.Path(path)
    P = np.asarray(points_mm, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"write_cloud_png: points_mm must be (K, 3), got shape {P.shape}")
    c = _vector("center_mm", center_mm)
    a = _vector("axis", axis)
    if a is not None:
        norm = float(np.linalg.norm(a))
        if norm == 0:
            raise ValueError("write_cloud_png: axis is the zero vector")
        a = a / norm
    P = P[np.all(np.isfinite(P), axis=1)]
    total = P.shape[0]
    if window_mm is not None:
        window_mm = float(window_mm)
        if not (math.isfinite(window_mm) and window_mm > 0):
            raise ValueError(f"write_cloud_png: window_mm {window_mm!r} must be a finite number > 0")
        if c is None:
            raise ValueError("write_cloud_png: window_mm needs center_mm")
        P = P[np.all(np.abs(P[:, :2] - c[:2]) <= window_mm, axis=1)]
    step = max(1, math.ceil(P.shape[0] / MAX_DRAWN_POINTS))
    drawn = P[::step]
    views = {}  # view -> the drawn points inside its frame (axes autoscale to them)
    for name, (i, j) in (("top", (0, 1)), ("side", (0, 2))):
        if window_mm is None and drawn.shape[0]:
            lo, hi = np.percentile(drawn[:, [i, j]], [_FRAME_QUANTILE, 100 - _FRAME_QUANTILE], axis=0)
            views[name] = drawn[np.all((drawn[:, [i, j]] >= lo) & (drawn[:, [i, j]] <= hi), axis=1)]
        else:
            views[name] = drawn

    notes = [f"{total:,} points"]
    if window_mm is not None:
        notes.append(f"{P.shape[0]:,} within {window_mm:g} mm of the centre")
    if step > 1:
        notes.append(f"1 in {step} drawn")
    fig = Figure(figsize=_SIZE_IN, dpi=_DPI)
    FigureCanvasAgg(fig)
    fig.suptitle((f"{title}\n" if title else "") + " - ".join(notes), fontsize=10)
    top, side = fig.subplots(1, 2)
    if drawn.shape[0]:
        z_lo, z_hi = np.percentile(drawn[:, 2], [_FRAME_QUANTILE, 100 - _FRAME_QUANTILE])
        z_hi = z_hi if z_hi > z_lo else z_lo + 1.0
        for ax, name, (i, j) in ((top, "top", (0, 1)), (side, "side", (0, 2))):
            V = views[name]
            sc = ax.scatter(V[:, i], V[:, j], c=V[:, 2], s=0.5, marker=".", linewidths=0,
                            cmap="viridis", vmin=z_lo, vmax=z_hi, rasterized=True)
        fig.colorbar(sc, ax=[top, side], label="height z (mm)", shrink=0.9)
    else:
        for ax in (top, side):
            ax.text(0.5, 0.5, "no points", ha="center", va="center", transform=ax.transAxes)
    if c is not None:
        for ax, (i, j) in ((top, (0, 1)), (side, (0, 2))):
            ax.plot([c[i]], [c[j]], marker="+", color="red", markersize=18, markeredgewidth=2.0,
                    label="centre" if ax is top else None)
        if a is not None:
            reach = 0.5 * (window_mm if window_mm is not None else max(np.ptp(drawn[:, 2]) if drawn.size else 1.0, 1.0))
            side.plot([c[0], c[0] + reach * a[0]], [c[2], c[2] + reach * a[2]], color="red", linewidth=1.5)
        top.legend(loc="upper right", fontsize=8)
        top.set_title(f"top (x-y); centre {c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f} mm", fontsize=9)
    else:
        top.set_title("top (x-y)", fontsize=9)
    side.set_title("side (x-z)", fontsize=9)
    for ax, ylabel in ((top, "y (mm)"), (side, "z (mm)")):
        ax.set_xlabel("x (mm)")
        ax.set_ylabel(ylabel)
        ax.set_aspect("equal", adjustable="datalim")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    replace_atomically(path, lambda fh: fh.write(buf.getvalue()))
    return path


def _vector(name: str, value) -> np.ndarray | None:
    if value is None:
        return None
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"write_cloud_png: {name} must be 3 finite numbers, got {np.asarray(value).tolist()!r}")
    return v
