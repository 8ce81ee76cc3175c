"""The PNG figures of ``cellcal reproduce``: Fig. 6 (rotation and translation), Table 1 and
Table 2's convergence, drawn with matplotlib's Agg backend. matplotlib is imported only when a
figure is drawn, so importing this module (or the CLI) does not load it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .experiments import Fig6Result, Table1Result, Table2Result

__all__ = ["FIGURES", "plot_fig6", "plot_table1", "plot_table2"]

# Figure key -> file name in the output directory (the report links them by these names).
FIGURES = {
    "fig6_rotation": "fig6_rotation.png",
    "fig6_translation": "fig6_translation.png",
    "table1": "table1_errors.png",
    "table2": "table2_convergence.png",
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _positive(y, floor: float = 1e-12):
    return np.maximum(np.asarray(y, dtype=float), floor)


def _finish_axes(ax, xlabel: str, ylabel: str, title: str, **legend) -> None:
    """Log y, labels, title, a light grid on both tick levels and a small legend."""
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, **legend)


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fig6(fig6: Fig6Result, rotation_png: Path, translation_png: Path) -> None:
    """Fig. 6: mean error against iteration per lambda (log y), the joint estimate's iterations
    dotted, the bound dashed; lambda = 0 (zero error) is left off the log axis and noted."""
    plt = _pyplot()
    s = fig6.summary()
    for col, path, name, unit in ((0, rotation_png, "E_R", "deg"), (1, translation_png, "E_T", "mm")):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        note = []
        for i, lv in enumerate(s["levels"]):
            if lv["lambda_mm"] == 0:
                mx = lv["handeye_max_E_R_deg"] if col == 0 else lv["handeye_max_E_T_mm"]
                note.append(f"lambda = 0: max corner-solve error {mx:.1e} {unit} (not shown)")
                continue
            c = f"C{i}"
            p = np.nanmean(fig6.paper[i], axis=0)[:, col]
            j = np.nanmean(fig6.joint[i], axis=0)[:, col]
            ax.plot(np.arange(p.size), _positive(p), "-o", color=c, ms=3, label=f"paper, lambda = {lv['lambda_mm']:g} mm")
            ax.plot(np.arange(j.size), _positive(j), ":", color=c, label=f"joint, lambda = {lv['lambda_mm']:g} mm")
            ax.axhline(max(fig6.bound[i, col], 1e-12), color=c, ls="--", lw=1, label=f"bound, lambda = {lv['lambda_mm']:g} mm")
        if note:
            ax.text(0.02, 0.02, "; ".join(note), transform=ax.transAxes, fontsize=8)
        _finish_axes(ax, "iteration (0 = start)", f"mean {name} ({unit})",
                     f"Fig. 6: mean {name} against iteration ({fig6.paper.shape[1]} draws, M = 50)", ncol=3)
        _save(plt, fig, path)


def plot_table1(t1: Table1Result, path: Path) -> None:
    """Table 1: mean E_R and E_T against N for the paper's method, joint, bound and published."""
    plt = _pyplot()
    rows = t1.summary()["rows"]
    N = np.array([r["N"] for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, (key, unit, name) in zip(axes, (("E_R_deg", "deg", "E_R"), ("E_T_mm", "mm", "E_T"))):
        for label, k, style in (("paper method", "paper", "-o"), ("joint", "joint", "-s")):
            mean = np.array([r[f"{k}_mean_{key}"] for r in rows], dtype=float)
            sd = np.array([r[f"{k}_sd_{key}"] for r in rows], dtype=float)
            ax.errorbar(N, _positive(mean), yerr=np.nan_to_num(sd), fmt=style, ms=4, capsize=3, label=f"{label} (mean, sd)")
        ax.plot(N, _positive([r[f"bound_mean_{key}"] for r in rows]), "--", color="k", label="bound")
        pub = [(r["N"], r["published"][f"mean_{key}"]) for r in rows if r["published"]]
        if pub:
            ax.plot(*zip(*pub), "x", color="C3", ms=8, label="published mean")
        _finish_axes(ax, "poses N", f"{name} ({unit})", f"Table 1: {name} against N (lambda = {t1.lam_mm:g} mm)")
    _save(plt, fig, path)


def plot_table2(t2: Table2Result, path: Path) -> None:
    """Table 2: mean E_R and E_T against iteration (log-log) for the paper's method and Carlson's,
    with the joint estimate and the bound as horizontal lines."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    k = np.arange(t2.iterations + 1)
    for ax, (col, unit, name) in zip(axes, ((0, "deg", "E_R"), (1, "mm", "E_T"))):
        for label, e, c, ls in (("paper method", t2.paper, "C0", "-"), ("Carlson et al.", t2.carlson, "C1", "--")):
            ax.plot(k, _positive(np.nanmean(e, axis=0)[:, col]), color=c, ls=ls, label=label)
        ax.axhline(max(float(np.nanmean(t2.joint[:, col])), 1e-12), color="C2", ls=":", label="joint (converged)")
        ax.axhline(max(float(t2.bound[col]), 1e-12), color="k", ls="--", lw=1, label="bound")
        # log beyond 1, linear below it, so that iteration 0 (the common start) shows too
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlim(0, t2.iterations)
        _finish_axes(ax, "iteration (0 = the common start)", f"mean {name} ({unit})",
                     f"Table 2: {t2.paper.shape[0]} runs, lambda = {t2.lam_mm:g} mm")
    _save(plt, fig, path)
