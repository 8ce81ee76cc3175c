"""``cellcal reproduce``: the seed paper's simulation experiments (section 5.1), run and reported.

Runs Fig. 6, Table 1 and Table 2 of Liu, Luo, Qu (2024) with cellcal.experiments, fanning the
independent draws out over a pool of worker processes, and writes into an output directory:
report.md (the three tables beside the published numbers, with links to the figures),
results.json (every number) and the PNG plots.

Every draw has its own generator, spawned from one seed (numpy SeedSequence), so the numbers do
not depend on the number of workers or the order the draws finish in; only the measured times
do. Timing (Table 2's time per iteration, wall times) uses time.perf_counter here: the core has
no clock.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from cellcal import experiments as ex

__all__ = ["FIGURES", "FULL", "QUICK", "Settings", "run"]

FIGURES = {
    "fig6_rotation": "fig6_rotation.png",
    "fig6_translation": "fig6_translation.png",
    "table1": "table1_errors.png",
    "table2": "table2_convergence.png",
}
# Many tiny linear-algebra calls: a multi-threaded BLAS in each of two workers on two cores makes
# a draw about three times slower than one thread each.
_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_PROGRESS_EVERY_S = 10.0
# Keys of results.json that hold measured times (they differ from run to run).
TIMING_KEYS = ("ms_per_iteration", "start_ms", "wall_s", "stage_wall_s")


@dataclass(frozen=True)
class Settings:
    """How much of each experiment to run (the paper's amounts by default)."""

    seed: int = 2024
    n_poses: int = ex.N_POSES
    iterations: int = ex.PAPER_ITERATIONS
    fig6_lambdas_mm: tuple[float, ...] = ex.FIG6_LAMBDAS_MM
    fig6_draws: int = 100
    table1_poses: tuple[int, ...] = ex.TABLE1_POSES
    table1_draws: int = 1000
    table1_lambda_mm: float = ex.TABLE1_LAMBDA_MM
    table2_runs: int = 100
    table2_iterations: int = ex.TABLE2_ITERATIONS
    table2_lambda_mm: float = ex.TABLE2_LAMBDA_MM


FULL = Settings()
QUICK = replace(FULL, fig6_draws=20, table1_draws=100, table2_runs=10)


# --- the worker pool ---------------------------------------------------------------------------

_SCENE: ex.Scene | None = None


def _init_worker(scene: ex.Scene) -> None:
    global _SCENE
    _SCENE = scene


def _work(task: ex.Task) -> ex.DrawResult:
    return ex.run_task(_SCENE, task, time.perf_counter)


class _Pool:
    """A spawn-context process pool whose workers run single-threaded BLAS and hold the scene."""

    def __init__(self, workers: int, scene: ex.Scene):
        saved = {k: os.environ.get(k) for k in _BLAS_THREAD_VARS}
        os.environ.update({k: "1" for k in _BLAS_THREAD_VARS})
        try:
            # spawn: the workers import numpy afresh, so the variables above take effect there.
            ctx = multiprocessing.get_context("spawn")
            self._pool = ctx.Pool(workers, initializer=_init_worker, initargs=(scene,))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self.workers = workers

    def map(self, plan: ex.Plan, progress: Callable[[str], object], label: str, unit: str) -> list[ex.DrawResult]:
        """Run every task of the plan, in order, reporting progress with counts and an ETA."""
        n = len(plan.tasks)
        chunk = max(1, min(8, n // (4 * self.workers)))
        t0 = last = time.perf_counter()
        progress(f"{label}: {n} {unit} on {self.workers} worker{'s' if self.workers > 1 else ''} ...")
        out = []
        for k, r in enumerate(self._pool.imap(_work, plan.tasks, chunksize=chunk), start=1):
            out.append(r)
            now = time.perf_counter()
            if now - last >= _PROGRESS_EVERY_S and k < n:
                last = now
                eta = (now - t0) / k * (n - k)
                progress(f"{label}: {k}/{n} {unit}, {now - t0:.0f} s elapsed, ETA {eta:.0f} s")
        progress(f"{label}: {n}/{n} {unit} done in {time.perf_counter() - t0:.1f} s")
        return out

    def close(self) -> None:
        self._pool.close()
        self._pool.join()


# --- the run -----------------------------------------------------------------------------------


def run(
    out_dir: str | Path,
    quick: bool = False,
    workers: int = 2,
    progress: Callable[[str], object] | None = print,
    *,
    settings: Settings | None = None,
) -> dict[str, Path]:
    """Run the three experiments and write report.md, results.json and the PNG plots into out_dir
    (created if missing; existing files of these names are replaced).

    quick: QUICK settings (fewer draws, about a minute) instead of FULL; settings overrides both.
    workers: processes to fan the draws out over (>= 1). progress(line) gets a line per stage
    and about every 10 s (None: silent). Returns {"report", "results", figure keys}: the paths.
    """
    settings = settings if settings is not None else (QUICK if quick else FULL)
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers {workers!r} must be a whole number >= 1")
    say = progress if progress is not None else (lambda line: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    stage_s: dict[str, float] = {}

    seeds = np.random.SeedSequence(settings.seed).spawn(4)
    rng_scene, rng_fig6, rng_t1, rng_t2 = (np.random.default_rng(s) for s in seeds)
    t = time.perf_counter()
    scene = ex.make_scene(rng_scene, settings.n_poses)
    stage_s["scene"] = time.perf_counter() - t
    say(f"scene: {scene.n_poses} poses of the paper's cell, {int((scene.face >= 0).sum())} plate beams in all")

    plans = {
        "fig6": ex.fig6_plan(rng_fig6, settings.fig6_lambdas_mm, settings.fig6_draws, settings.iterations),
        "table1": ex.table1_plan(
            rng_t1, settings.table1_poses, settings.table1_draws, settings.table1_lambda_mm, settings.iterations
        ),
        "table2": ex.table2_plan(rng_t2, settings.table2_runs, settings.table2_iterations, settings.table2_lambda_mm),
    }
    units = {"fig6": "draws", "table1": "draws", "table2": "runs"}
    pool = _Pool(int(workers), scene)
    try:
        raw = {}
        for name, plan in plans.items():
            t = time.perf_counter()
            raw[name] = pool.map(plan, say, name, units[name])
            stage_s[name] = time.perf_counter() - t
    finally:
        pool.close()

    t = time.perf_counter()
    fig6 = ex.collect_fig6(scene, plans["fig6"], raw["fig6"])
    table1 = ex.collect_table1(plans["table1"], raw["table1"])
    table2 = ex.collect_table2(scene, plans["table2"], raw["table2"])
    stage_s["collect"] = time.perf_counter() - t

    paths = {"report": out / "report.md", "results": out / "results.json"}
    paths.update({k: out / v for k, v in FIGURES.items()})
    t = time.perf_counter()
    plot_fig6(fig6, paths["fig6_rotation"], paths["fig6_translation"])
    plot_table1(table1, paths["table1"])
    plot_table2(table2, paths["table2"])
    stage_s["plots"] = time.perf_counter() - t
    wall = time.perf_counter() - t_start

    results = _results(settings, int(workers), scene, fig6, table1, table2, wall, stage_s)
    paths["results"].write_text(json.dumps(_jsonable(results), indent=1, allow_nan=True) + "\n")
    paths["report"].write_text(report_markdown(results))
    say(f"reproduce: done in {wall:.1f} s; wrote {', '.join(p.name for p in paths.values())} to {out}")
    return paths


def _results(settings, workers, scene, fig6, table1, table2, wall, stage_s) -> dict:
    return {
        "format": "cellcal.reproduce/1",
        "paper": "Liu, Luo, Qu, Optics and Precision Engineering 32(22):3336-3347, 2024, section 5.1",
        "settings": asdict(settings),
        "workers": workers,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__},
        "scene": {
            "poses": scene.n_poses,
            "plate_beams": int((scene.face >= 0).sum()),
            "T_tool_lidar_true": scene.truth.tolist(),
        },
        "thresholds": {
            "wild_E_R_deg": ex.WILD_ROT_DEG,
            "wild_E_T_mm": ex.WILD_TRANS_MM,
            "refuse_sd_rot_deg": ex.REFUSE_SD_ROT_DEG,
            "refuse_sd_trans_mm": ex.REFUSE_SD_TRANS_MM,
        },
        "fig6": fig6.summary(),
        "table1": table1.summary(),
        "table2": table2.summary(),
        "published": {"fig6": ex.PUBLISHED_FIG6, "table1": ex.PUBLISHED_TABLE1, "table2": ex.PUBLISHED_TABLE2},
        "figures": dict(FIGURES),
        "wall_s": wall,
        "stage_wall_s": stage_s,
    }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# --- the report --------------------------------------------------------------------------------


def _f(x, digits: int = 4) -> str:
    """A number for a table: significant digits, '-' for none."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if x == 0:
        return "0"
    if abs(x) < 1e-4:
        return f"{x:.1e}"
    return f"{x:.{digits}g}"


def _table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def report_markdown(results: dict) -> str:
    """The report (Markdown) from a results dict as written to results.json."""
    s, f6, t1, t2 = results["settings"], results["fig6"], results["table1"], results["table2"]
    L = [
        "# Reproduction of the seed paper's simulation experiments (section 5.1)",
        "",
        "Liu, Luo, Qu, *Hand-eye calibration between robot and 2D LiDAR using orthogonal corner feature*,",
        "Optics and Precision Engineering 32(22):3336-3347, 2024.",
        "",
        (
            "Simulation as the paper's: its truth (eqs. 20-21), the SICK LMS4121R beam fan (1/12 deg steps), "
            f"{results['scene']['poses']} flange poses sampled once (seed {s['seed']}) and reused, range noise "
            "U[-lambda, lambda] along each ray, points where the rays meet the plates with their true face "
            "labels. Per scan: total-least-squares line through each face's points, the closed-form corner pose "
            "(identity reading). Start: robot-world AX = ZB, then the fixture-aware re-solve "
            "(`calibrate.initial_estimate` + `calibrate.fixture_aware_estimate`). From that one start: the "
            "paper's three-stage refinement, Carlson et al.'s, and the joint maximum-likelihood estimate "
            "(`cellcal.joint`, run to convergence). The bound is the Gauss-Markov / Cramer-Rao covariance "
            "at the truth for the same poses (sigma = lambda / sqrt 3), turned into the expected paper metrics. "
            "E_R = sum of |Euler angle differences| (deg), E_T = |t - t*| (mm); all figures are means over draws."
        ),
        "",
        (
            f"Run: {results['workers']} worker processes on {results['machine']['cpus']} CPUs, "
            f"wall time {results['wall_s']:.0f} s (Python {results['machine']['python']}, numpy "
            f"{results['machine']['numpy']})."
        ),
        "",
    ]
    L += _fig6_section(f6, results)
    L += _table1_section(t1, results)
    L += _table2_section(t2, results)
    L += _reading_section(t1, t2)
    return "\n".join(L) + "\n"


def _fig6_section(f6: dict, results: dict) -> list[str]:
    levels = f6["levels"]
    it = f6["iterations"]
    cols = [0, 1, 2, 3, 5, it] if it > 5 else list(range(it + 1))
    L = [
        (
            f"## Fig. 6: error against iteration (M = {results['scene']['poses']} poses, "
            f"{levels[0]['draws']} noise draws per lambda)"
        ),
        "",
    ]
    for key, unit, name in (("E_R_deg", "deg", "Rotation E_R"), ("E_T_mm", "mm", "Translation E_T")):
        L.append(f"{name} ({unit}), mean over draws; iteration 0 is the start:")
        L.append("")
        header = ["lambda (mm)"] + [f"it {c}" for c in cols] + ["joint", "bound"]
        rows = [
            [_f(lv["lambda_mm"], 2)]
            + [_f(lv[f"paper_mean_{key}"][c]) for c in cols]
            + [_f(lv[f"joint_final_mean_{key}"]), _f(lv[f"bound_{key}"])]
            for lv in levels
        ]
        L += _table(header, rows) + [""]
    zero = [lv for lv in levels if lv["lambda_mm"] == 0]
    if zero:
        z = zero[0]
        L.append(
            f"Check, lambda = 0: the corner closed form + AX = ZB alone is off by at most "
            f"{_f(z['handeye_max_E_R_deg'])} deg / {_f(z['handeye_max_E_T_mm'])} mm over the draws (zero up to rounding)."
        )
    pub = results["published"]["fig6"]
    at = [lv for lv in levels if lv["lambda_mm"] == pub["lambda_mm"]]
    if at:
        a = at[0]
        k = pub["within_iterations"]
        er, et = a["paper_mean_E_R_deg"][min(k, it)], a["paper_mean_E_T_mm"][min(k, it)]
        ok = er < pub["E_R_below_deg"] and et < pub["E_T_below_mm"]
        L.append(
            f"Published: at lambda = {pub['lambda_mm']:g} mm the refined errors fall below {pub['E_R_below_deg']} deg and "
            f"{pub['E_T_below_mm']} mm within {k} iterations. Here after {min(k, it)}: {_f(er)} deg, {_f(et)} mm "
            f"({'holds' if ok else 'does not hold'})."
        )
    fails = sum(lv["failures"] for lv in levels)
    L += [f"Draws in which a method raised: {fails}.", ""]
    L += [f"![Fig. 6 rotation]({FIGURES['fig6_rotation']})", f"![Fig. 6 translation]({FIGURES['fig6_translation']})", ""]
    return L


def _table1_section(t1: dict, results: dict) -> list[str]:
    rows = t1["rows"]
    L = [
        (
            f"## Table 1: error against the number of poses (lambda = {t1['lambda_mm']:g} mm, "
            f"{rows[0]['draws']} draws per N, {t1['iterations']} iterations)"
        ),
        "",
        (
            "N poses drawn at random from the 50 in each draw. Mean and sd over all draws that finished "
            "(wild ones included, as a plain mean is what the paper reports); bound = its expected value "
            "averaged over the same draws' pose sets."
        ),
        "",
    ]
    for key, unit, name in (("E_R_deg", "deg", "Rotation E_R"), ("E_T_mm", "mm", "Translation E_T")):
        L.append(f"{name} ({unit}):")
        L.append("")
        header = ["N", "paper mean", "paper sd", "joint mean", "joint sd", "bound", "published mean", "published sd"]
        body = []
        for r in rows:
            p = r["published"] or {}
            body.append(
                [r["N"], _f(r[f"paper_mean_{key}"]), _f(r[f"paper_sd_{key}"]), _f(r[f"joint_mean_{key}"]),
                 _f(r[f"joint_sd_{key}"]), _f(r[f"bound_mean_{key}"]), _f(p.get(f"mean_{key}")), _f(p.get(f"sd_{key}"))]
            )
        L += _table(header, body) + [""]
    th = results["thresholds"]
    L += [
        (
            f"Failures per N: raised = some method raised; wild = E_R > {th['wild_E_R_deg']:g} deg or E_T > "
            f"{th['wild_E_T_mm']:g} mm; refused = the joint estimate's own predicted sd exceeds "
            f"{th['refuse_sd_rot_deg']:g} deg / {th['refuse_sd_trans_mm']:g} mm (norm over the axes) or its "
            "uncertainty warns that the poses leave the parameters ill-determined."
        ),
        "",
    ]
    body = [
        [r["N"], r["draws"], r["raised"], r["wild_paper"], r["wild_joint"], r["refused_joint"],
         r["wild_joint_not_refused"], _f(r["max_paper_E_R_deg"]), _f(r["max_paper_E_T_mm"])]
        for r in rows
    ]
    L += _table(
        ["N", "draws", "raised", "wild paper", "wild joint", "refused joint", "wild joint not refused",
         "max paper E_R (deg)", "max paper E_T (mm)"],
        body,
    )
    L += ["", f"![Table 1]({FIGURES['table1']})", ""]
    return L


def _table2_section(t2: dict, results: dict) -> list[str]:
    m = t2["methods"]
    L = [
        (
            f"## Table 2: paper method against Carlson et al. (lambda = {t2['lambda_mm']:g} mm, "
            f"M = {results['scene']['poses']}, "
            f"{t2['runs']} runs, {t2['iterations']} iterations)"
        ),
        "",
        (
            "Both refinements start from the same value (the project's start) and run every iteration; "
            "the joint estimate runs to convergence. Times per iteration are this Python/numpy code on this "
            "machine, one process per worker (the published times are C++ on an i7-12700H)."
        ),
        "",
    ]
    names = {"paper": "this method (paper)", "carlson": "Carlson et al. 2015", "joint": "joint (cellcal.joint)"}
    body = []
    for key, label in names.items():
        r = m[key]
        p = r.get("published") or {}
        body.append(
            [label, _f(r["mean_E_R_deg"]), _f(r["mean_E_T_mm"]), _f(r["ms_per_iteration"], 3),
             _f(r.get("iterations_to_0.01deg_1mm"), 4) if key != "joint" else "-",
             _f(p.get("mean_E_R_deg")), _f(p.get("mean_E_T_mm")), _f(p.get("ms_per_iteration"), 3)]
        )
    body.append(["bound", _f(t2["bound"]["E_R_deg"]), _f(t2["bound"]["E_T_mm"]), "-", "-", "-", "-", "-"])
    L += _table(
        ["method", "mean E_R (deg)", "mean E_T (mm)", "ms / iteration", "iterations to 0.01 deg & 1 mm",
         "published E_R", "published E_T", "published ms"],
        body,
    )
    L += [
        "",
        (
            f"The start itself (closed form + AX = ZB + fixture-aware re-solve) takes {_f(t2['start_ms'], 3)} ms per run. "
            f"Runs in which a method raised: {t2['failures']}."
        ),
        "",
        f"![Table 2 convergence]({FIGURES['table2']})",
        "",
    ]
    return L


def _ratio(published, ours) -> str:
    return _f(published / ours, 2) if published is not None and ours and math.isfinite(ours) else "-"


def _reading_section(t1: dict, t2: dict) -> list[str]:
    """How the reproduction compares with the published numbers, in ratios (no verdicts)."""
    rows = [r for r in t1["rows"] if r["published"]]
    body = [
        [r["N"], _ratio(r["published"]["mean_E_R_deg"], r["paper_mean_E_R_deg"]),
         _ratio(r["published"]["mean_E_T_mm"], r["paper_mean_E_T_mm"]),
         _ratio(r["paper_mean_E_R_deg"], r["bound_mean_E_R_deg"]), _ratio(r["paper_mean_E_T_mm"], r["bound_mean_E_T_mm"])]
        for r in rows
    ]
    L = ["## Reading the numbers", ""]
    if body:
        L += _table(
            ["N", "published / ours E_R", "published / ours E_T", "paper method / bound E_R", "paper method / bound E_T"],
            body,
        )
        L.append("")
    m = t2["methods"]
    pub = ex.PUBLISHED_TABLE2
    smallest = min(t1["rows"], key=lambda r: r["N"])
    wild = smallest["wild_paper"] + smallest["wild_joint"]
    below = all(
        r["paper_mean_E_R_deg"] < r["published"]["mean_E_R_deg"] and r["paper_mean_E_T_mm"] < r["published"]["mean_E_T_mm"]
        for r in rows
    )
    carlson_its = m["carlson"].get("iterations_to_0.01deg_1mm")
    L += [
        (
            "The paper does not list its 50 poses, its points per scan or its initial value. Here the poses come "
            "from `cellcal.sim.sample_tool_poses` (0.9-2 m from the vertex, at least 40 beams on every face, "
            "every angle of the corner triangle at least 10 deg) and the start is the fixture-aware AX = ZB "
            "estimate. The refinements settle within a few iterations on a value that does not depend on the "
            "start, so the pose set (and the points per scan) set the final errors: "
            + ("they are below the published ones at every N" if below else "they differ from the published ones")
            + (f", with no wild draw at N = {smallest['N']}" if wild == 0 else f", with {wild} wild results at N = {smallest['N']}")
            + ". The start sets the iteration counts: from this one Carlson's method is within 0.01 deg and 1 mm "
            f"after {_f(carlson_its, 4)} iterations (published: 300-350 from the paper's). "
            "The order of the methods is what to compare: in Table 2 "
            f"Carlson's mean E_R / E_T is {_ratio(m['carlson']['mean_E_R_deg'], m['paper']['mean_E_R_deg'])} / "
            f"{_ratio(m['carlson']['mean_E_T_mm'], m['paper']['mean_E_T_mm'])} times the paper method's "
            f"(published: {_ratio(pub['carlson']['mean_E_R_deg'], pub['paper']['mean_E_R_deg'])} / "
            f"{_ratio(pub['carlson']['mean_E_T_mm'], pub['paper']['mean_E_T_mm'])}), and the joint estimate's "
            f"{_ratio(m['joint']['mean_E_R_deg'], m['paper']['mean_E_R_deg'])} / "
            f"{_ratio(m['joint']['mean_E_T_mm'], m['paper']['mean_E_T_mm'])}."
        ),
        "",
    ]
    return L


# --- plots -------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _positive(y, floor: float = 1e-12):
    return np.maximum(np.asarray(y, dtype=float), floor)


def plot_fig6(fig6: ex.Fig6Result, rotation_png: Path, translation_png: Path) -> None:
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
        ax.set_yscale("log")
        ax.set_xlabel("iteration (0 = start)")
        ax.set_ylabel(f"mean {name} ({unit})")
        ax.set_title(f"Fig. 6: mean {name} against iteration ({fig6.paper.shape[1]} draws, M = 50)")
        if note:
            ax.text(0.02, 0.02, "; ".join(note), transform=ax.transAxes, fontsize=8)
        ax.legend(fontsize=7, ncol=3)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


def plot_table1(t1: ex.Table1Result, path: Path) -> None:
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
        ax.set_yscale("log")
        ax.set_xlabel("poses N")
        ax.set_ylabel(f"{name} ({unit})")
        ax.set_title(f"Table 1: {name} against N (lambda = {t1.lam_mm:g} mm)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_table2(t2: ex.Table2Result, path: Path) -> None:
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
        ax.set_yscale("log")
        ax.set_xlabel("iteration (0 = the common start)")
        ax.set_ylabel(f"mean {name} ({unit})")
        ax.set_title(f"Table 2: {t2.paper.shape[0]} runs, lambda = {t2.lam_mm:g} mm")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
