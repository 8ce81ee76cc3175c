"""Tests of api.paper.run and `cellcal reproduce`: files written, numbers independent of the
number of worker processes. Settings are tiny: the statistics are not under test here."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

from api.cli import main
from api.paper import experiments as ex
from api.paper.plots import FIGURES
from api.paper.report import format_number
from api.paper.run import TIMING_KEYS, run
from api.paper.settings import FULL, QUICK, ReproduceSettings

TINY = ReproduceSettings(
    seed=7,
    fig6_lambdas_mm=(0.0, 2.0),
    fig6_draws=2,
    table1_poses=(10, 50),
    table1_draws=2,
    table2_runs=2,
    table2_iterations=5,
)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@cache
def tiny_run(workers: int, root: str) -> tuple[dict, list[str]]:
    lines: list[str] = []
    paths = run(Path(root) / f"w{workers}", workers=workers, progress=lines.append, settings=TINY)
    return paths, lines


@pytest.fixture(scope="module")
def out_root(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("reproduce"))


def _without_timing(x):
    if isinstance(x, dict):
        return {k: _without_timing(v) for k, v in x.items() if k not in TIMING_KEYS and k != "workers"}
    if isinstance(x, list):
        return [_without_timing(v) for v in x]
    return x


def test_run_writes_the_report_the_numbers_and_the_plots(out_root):
    paths, lines = tiny_run(1, out_root)
    assert set(paths) == {"report", "results", *FIGURES}
    for key, name in FIGURES.items():
        data = paths[key].read_bytes()
        assert paths[key].name == name and len(data) > 1000 and data.startswith(PNG_SIGNATURE)

    results = json.loads(paths["results"].read_text())
    for key in ("settings", "scene", "thresholds", "fig6", "table1", "table2", "published", "figures", "wall_s"):
        assert key in results
    assert results["settings"]["fig6_draws"] == 2
    assert [lv["lambda_mm"] for lv in results["fig6"]["levels"]] == [0.0, 2.0]
    assert len(results["fig6"]["levels"][1]["paper_mean_E_R_deg"]) == TINY.iterations + 1
    assert [r["N"] for r in results["table1"]["rows"]] == [10, 50]
    assert len(results["table2"]["methods"]["paper"]["mean_E_R_deg_per_iteration"]) == TINY.table2_iterations + 1
    assert results["table2"]["methods"]["carlson"]["ms_per_iteration"] > 0  # measured in the workers

    report = paths["report"].read_text()
    for heading in ("## Fig. 6", "## Table 1", "## Table 2"):
        assert heading in report
    for published in ("0.049", "0.117", "1.509", "4.314", "0.265", "0.097", "0.0088", "0.253", "0.0071", "0.18", "| 76 |", "| 58 |"):
        assert published in report
    row = results["table1"]["rows"][0]
    assert format_number(row["paper_mean_E_R_deg"]) in report  # the table shows the computed numbers
    for name in FIGURES.values():
        assert f"]({name})" in report

    assert any(line.startswith("fig6: ") for line in lines)
    assert any(line.startswith("table1: ") for line in lines)
    assert any("done" in line for line in lines)


def test_results_do_not_depend_on_the_number_of_workers(out_root):
    one = json.loads(tiny_run(1, out_root)[0]["results"].read_text())
    two = json.loads(tiny_run(2, out_root)[0]["results"].read_text())
    assert two["workers"] == 2
    assert _without_timing(one) == _without_timing(two)


def test_quick_settings_cut_the_draws_only():
    q, f = QUICK, FULL
    assert (q.fig6_draws, q.table1_draws, q.table2_runs) == (20, 100, 10)
    assert (f.fig6_draws, f.table1_draws, f.table2_runs, f.table2_iterations) == (100, 1000, 100, 1000)
    assert q.table1_poses == f.table1_poses == ex.TABLE1_POSES and q.table2_iterations == f.table2_iterations


def test_bad_workers_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="workers 0"):
        run(tmp_path, workers=0, settings=TINY)
    assert main(["reproduce", "--workers", "0", "--out", str(tmp_path)]) == 2
    assert "--workers 0" in capsys.readouterr().err


def test_matplotlib_is_imported_only_to_plot():
    code = "import sys, api.paper.run, api.cli; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
