"""``cellcal reproduce``: the seed paper's simulation experiments (section 5.1), run and reported.

Runs Fig. 6, Table 1 and Table 2 of Liu, Luo, Qu (2024) (api/paper/experiments.py), fanning the
independent draws out over a pool of worker processes (api/paper/pool.py), and writes into an
output directory: report.md (api/paper/report.py: the three tables beside the published
numbers, with links to the figures), results.json (every number) and the PNG plots
(api/paper/plots.py).

Every draw has its own generator, spawned from one seed (numpy SeedSequence), so the numbers do
not depend on the number of workers or the order the draws finish in; only the measured times
do. Timing (Table 2's time per iteration, wall times) uses time.perf_counter here: the
experiments have no clock.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import experiments as ex
from .draw import REFUSE_SD_ROT_DEG, REFUSE_SD_TRANS_MM, make_scene
from .plots import FIGURES, plot_fig6, plot_table1, plot_table2
from .pool import DrawPool
from .report import report_markdown
from .settings import FULL, QUICK, ReproduceSettings

__all__ = ["TIMING_KEYS", "run"]

# Keys of results.json that hold measured times (they differ from run to run).
TIMING_KEYS = ("ms_per_iteration", "start_ms", "wall_s", "stage_wall_s")


def run(
    out_dir: str | Path,
    quick: bool = False,
    workers: int = 2,
    progress: Callable[[str], object] | None = print,
    *,
    settings: ReproduceSettings | None = None,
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
    scene = make_scene(rng_scene, settings.n_poses)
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
    pool = DrawPool(int(workers), scene)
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
            "refuse_sd_rot_deg": REFUSE_SD_ROT_DEG,
            "refuse_sd_trans_mm": REFUSE_SD_TRANS_MM,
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
