"""The Markdown report of ``cellcal reproduce`` (report.md), from the results dict that
api/paper/run.py writes to results.json: the three experiments beside the published numbers,
with links to the figures of api/paper/plots.py."""

from __future__ import annotations

import math

from .experiments import PUBLISHED_TABLE2
from .plots import FIGURES

__all__ = ["format_number", "report_markdown"]


def format_number(x, digits: int = 4) -> str:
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
            [format_number(lv["lambda_mm"], 2)]
            + [format_number(lv[f"paper_mean_{key}"][c]) for c in cols]
            + [format_number(lv[f"joint_final_mean_{key}"]), format_number(lv[f"bound_{key}"])]
            for lv in levels
        ]
        L += _table(header, rows) + [""]
    zero = [lv for lv in levels if lv["lambda_mm"] == 0]
    if zero:
        z = zero[0]
        L.append(
            f"Check, lambda = 0: the corner closed form + AX = ZB alone is off by at most "
            f"{format_number(z['handeye_max_E_R_deg'])} deg / {format_number(z['handeye_max_E_T_mm'])} mm over the draws (zero up to rounding)."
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
            f"{pub['E_T_below_mm']} mm within {k} iterations. Here after {min(k, it)}: {format_number(er)} deg, {format_number(et)} mm "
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
                [r["N"], format_number(r[f"paper_mean_{key}"]), format_number(r[f"paper_sd_{key}"]), format_number(r[f"joint_mean_{key}"]),
                 format_number(r[f"joint_sd_{key}"]), format_number(r[f"bound_mean_{key}"]), format_number(p.get(f"mean_{key}")), format_number(p.get(f"sd_{key}"))]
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
         r["wild_joint_not_refused"], format_number(r["max_paper_E_R_deg"]), format_number(r["max_paper_E_T_mm"])]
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
            [label, format_number(r["mean_E_R_deg"]), format_number(r["mean_E_T_mm"]), format_number(r["ms_per_iteration"], 3),
             format_number(r.get("iterations_to_0.01deg_1mm"), 4) if key != "joint" else "-",
             format_number(p.get("mean_E_R_deg")), format_number(p.get("mean_E_T_mm")), format_number(p.get("ms_per_iteration"), 3)]
        )
    body.append(["bound", format_number(t2["bound"]["E_R_deg"]), format_number(t2["bound"]["E_T_mm"]), "-", "-", "-", "-", "-"])
    L += _table(
        ["method", "mean E_R (deg)", "mean E_T (mm)", "ms / iteration", "iterations to 0.01 deg & 1 mm",
         "published E_R", "published E_T", "published ms"],
        body,
    )
    L += [
        "",
        (
            f"The start itself (closed form + AX = ZB + fixture-aware re-solve) takes {format_number(t2['start_ms'], 3)} ms per run. "
            f"Runs in which a method raised: {t2['failures']}."
        ),
        "",
        f"![Table 2 convergence]({FIGURES['table2']})",
        "",
    ]
    return L


def _ratio(published, ours) -> str:
    return format_number(published / ours, 2) if published is not None and ours and math.isfinite(ours) else "-"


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
    pub = PUBLISHED_TABLE2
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
            f"after {format_number(carlson_its, 4)} iterations (published: 300-350 from the paper's). "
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
