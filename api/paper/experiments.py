"""The seed paper's simulation experiments (section 5.1): Fig. 6, Table 1 and Table 2.

Each experiment is a ``DrawPlan`` of independent draws (``Task``, one ``draw`` of
api/paper/draw.py each), each with its own generator spawned from the experiment's, so that a
caller may run them in any order or in other processes (api/paper/run.py does) and get the same
numbers: ``fig6_plan`` / ``run_task`` / ``collect_fig6`` and likewise for the tables; ``fig6``,
``table1`` and ``table2`` do all three in this process. Pure numpy: no clocks (Table 2's timing
comes in as a ``timer`` callable returning seconds), no I/O, no global random state.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cellcal.errors import CalibrationError

from .draw import PAPER_ITERATIONS, DrawResult, Scene, draw, pose_bound

__all__ = [
    "FIG6_LAMBDAS_MM",
    "PUBLISHED_FIG6",
    "PUBLISHED_TABLE1",
    "PUBLISHED_TABLE2",
    "TABLE1_LAMBDA_MM",
    "TABLE1_POSES",
    "TABLE2_ITERATIONS",
    "TABLE2_LAMBDA_MM",
    "WILD_ROT_DEG",
    "WILD_TRANS_MM",
    "DrawPlan",
    "Fig6Result",
    "Table1Result",
    "Table2Result",
    "Task",
    "collect_fig6",
    "collect_table1",
    "collect_table2",
    "fig6",
    "fig6_plan",
    "run_plan",
    "run_task",
    "table1",
    "table1_plan",
    "table2",
    "table2_plan",
]

# --- the paper's settings and published numbers ------------------------------------------------

FIG6_LAMBDAS_MM = (0.0, 1.0, 2.0, 3.0)
TABLE1_LAMBDA_MM = 2.0
TABLE1_POSES = (10, 20, 30, 40, 50)
TABLE2_LAMBDA_MM = 2.0
TABLE2_ITERATIONS = 1000

# Table 1 of the paper (lambda = 2 mm, 1000 draws, 10 iterations): N -> mean and sd of E_R (deg)
# and of E_T (mm).
PUBLISHED_TABLE1 = {
    10: {"mean_E_R_deg": 0.049, "sd_E_R_deg": 0.117, "mean_E_T_mm": 1.509, "sd_E_T_mm": 4.314},
    20: {"mean_E_R_deg": 0.014, "sd_E_R_deg": 0.008, "mean_E_T_mm": 0.408, "sd_E_T_mm": 0.228},
    30: {"mean_E_R_deg": 0.011, "sd_E_R_deg": 0.004, "mean_E_T_mm": 0.324, "sd_E_T_mm": 0.151},
    40: {"mean_E_R_deg": 0.010, "sd_E_R_deg": 0.004, "mean_E_T_mm": 0.286, "sd_E_T_mm": 0.115},
    50: {"mean_E_R_deg": 0.009, "sd_E_R_deg": 0.003, "mean_E_T_mm": 0.265, "sd_E_T_mm": 0.097},
}
# Table 2 (lambda = 2 mm, M = 50, 100 runs, 1000 iterations; C++ on an i7-12700H).
PUBLISHED_TABLE2 = {
    "paper": {"mean_E_R_deg": 0.0088, "mean_E_T_mm": 0.253, "ms_per_iteration": 76.0},
    "carlson": {"mean_E_R_deg": 0.0071, "mean_E_T_mm": 0.180, "ms_per_iteration": 58.0},
}
# What the text says of Fig. 6: at lambda = 2 mm the refined errors fall below these within 10
# iterations; lambda = 0 gives zero error from the corner solve alone.
PUBLISHED_FIG6 = {"lambda_mm": 2.0, "E_R_below_deg": 0.01, "E_T_below_mm": 1.0, "within_iterations": 10}

# A result this far off is no calibration at all, whatever its statistics say.
WILD_ROT_DEG = 1.0
WILD_TRANS_MM = 10.0


# --- plans: independent draws, each with its own generator -------------------------------------


@dataclass(frozen=True, eq=False)
class Task:
    """One draw to run: its group (noise level or pose count) and number within the group, its
    arguments to ``draw`` and its own generator (spawned from the experiment's)."""

    group: int
    index: int
    lam_mm: float
    rng: np.random.Generator
    n_poses: int | None = None
    paper_iterations: int = PAPER_ITERATIONS
    carlson_iterations: int = 0
    with_bound: bool = False
    timed: bool = False


@dataclass(frozen=True, eq=False)
class DrawPlan:
    """An experiment's draws (``tasks``, independent, any order, any process) and the generator
    its collect step uses for the bound's Monte Carlo. ``experiment``: fig6, table1 or table2."""

    experiment: str
    tasks: tuple[Task, ...]
    bound_rng: np.random.Generator

    def __len__(self) -> int:
        return len(self.tasks)


def run_task(scene: Scene, task: Task, timer: Callable[[], float] | None = None) -> DrawResult:
    """``draw`` with the task's arguments; timer is used only for timed tasks (Table 2)."""
    return draw(
        scene,
        task.lam_mm,
        task.rng,
        n_poses=task.n_poses,
        paper_iterations=task.paper_iterations,
        carlson_iterations=task.carlson_iterations,
        with_bound=task.with_bound,
        timer=timer if task.timed else None,
    )


def run_plan(scene: Scene, plan: DrawPlan, timer: Callable[[], float] | None = None) -> list[DrawResult]:
    """Every task of the plan, in order, in this process."""
    return [run_task(scene, t, timer) for t in plan.tasks]


def _plan(experiment: str, rng: np.random.Generator, n_tasks: int, make: Callable) -> DrawPlan:
    if not isinstance(rng, np.random.Generator):
        raise CalibrationError("experiments: rng must be a numpy.random.Generator")
    rngs = rng.spawn(n_tasks + 1)
    return DrawPlan(experiment, tuple(make(i, rngs[i]) for i in range(n_tasks)), rngs[-1])


def _check_count(name: str, n, least: int = 1) -> int:
    if not float(n).is_integer() or n < least:
        raise CalibrationError(f"experiments: {name} {n} must be a whole number >= {least}")
    return int(n)


def _check_results(plan: DrawPlan, results: Sequence[DrawResult], experiment: str) -> None:
    if plan.experiment != experiment:
        raise CalibrationError(f"experiments: a {plan.experiment} plan given to collect_{experiment}")
    if len(results) != len(plan.tasks):
        raise CalibrationError(f"experiments: {len(results)} results for the {len(plan.tasks)} tasks of {experiment}")


def _groups(plan: DrawPlan, results: Sequence[DrawResult]) -> list[tuple[Task, list[DrawResult]]]:
    """(first task, its results) of each group, groups ascending, draws in task order."""
    out = []
    for g in sorted({t.group for t in plan.tasks}):
        pairs = [(t, r) for t, r in zip(plan.tasks, results) if t.group == g]
        out.append((pairs[0][0], [r for _, r in pairs]))
    return out


def _pad(rows: Sequence[np.ndarray], length: int) -> np.ndarray:
    """(D, length, 2): each (k, 2) history extended with its last row (an estimate that has
    converged stays put); an empty one stays NaN."""
    out = np.full((len(rows), length, 2), np.nan)
    for i, r in enumerate(rows):
        if len(r):
            k = min(len(r), length)
            out[i, :k] = r[:k]
            out[i, k:] = r[k - 1]
    return out


def _messages(results: Sequence[DrawResult]) -> tuple[str, ...]:
    return tuple(sorted({f"{k}: {m}" for r in results for k, m in r.errors.items()}))


def _stats(x: np.ndarray) -> dict:
    """Mean and sd (ddof 1) over the finite values of x (D,), and how many there were."""
    x = np.asarray(x, dtype=float)
    f = x[np.isfinite(x)]
    return {
        "mean": float(f.mean()) if f.size else float("nan"),
        "sd": float(f.std(ddof=1)) if f.size > 1 else float("nan"),
        "n": int(f.size),
    }


def _mean_curve(e: np.ndarray) -> np.ndarray:
    """(k, 2) mean over draws of (D, k, 2) histories, ignoring draws that raised."""
    keep = np.isfinite(e).all(axis=(1, 2))
    return e[keep].mean(axis=0) if keep.any() else np.full(e.shape[1:], np.nan)


# --- Fig. 6 ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Fig6Result:
    """Error against iteration per noise level (L levels, D draws, I iterations).

    lambdas_mm: (L,) noise half-widths, mm.
    paper:      (L, D, I + 1, 2) (E_R deg, E_T mm) of the paper's refinement per iteration
                (row 0 = the project's start).
    joint:      (L, D, J + 1, 2) of the joint estimate per iteration (draws that converged
                sooner are padded with their result; row -1 is the result).
    handeye:    (L, D, 2) the corner closed form + AX = ZB alone (no fixture-aware step).
    bound:      (L, 2) the bound's expected (E_R, E_T) for the scene's poses.
    failures:   (L,) draws in which some method raised; messages: what they said.
    """

    lambdas_mm: np.ndarray
    iterations: int
    paper: np.ndarray
    joint: np.ndarray
    handeye: np.ndarray
    bound: np.ndarray
    failures: np.ndarray
    messages: tuple[str, ...] = ()

    def summary(self) -> dict:
        """Plain numbers: per lambda the mean curves, the joint result and the bound."""
        levels = []
        for i, lam in enumerate(self.lambdas_mm):
            p, j = _mean_curve(self.paper[i]), _mean_curve(self.joint[i])
            levels.append(
                {
                    "lambda_mm": float(lam),
                    "draws": int(self.paper.shape[1]),
                    "failures": int(self.failures[i]),
                    "paper_mean_E_R_deg": p[:, 0].tolist(),
                    "paper_mean_E_T_mm": p[:, 1].tolist(),
                    "joint_mean_E_R_deg": j[:, 0].tolist(),
                    "joint_mean_E_T_mm": j[:, 1].tolist(),
                    "joint_final_mean_E_R_deg": float(j[-1, 0]),
                    "joint_final_mean_E_T_mm": float(j[-1, 1]),
                    "handeye_max_E_R_deg": float(np.nanmax(self.handeye[i, :, 0])),
                    "handeye_max_E_T_mm": float(np.nanmax(self.handeye[i, :, 1])),
                    "bound_E_R_deg": float(self.bound[i, 0]),
                    "bound_E_T_mm": float(self.bound[i, 1]),
                }
            )
        return {"iterations": self.iterations, "levels": levels, "messages": list(self.messages)}


def fig6_plan(
    rng: np.random.Generator, lambdas_mm=FIG6_LAMBDAS_MM, draws: int = 100, iterations: int = PAPER_ITERATIONS
) -> DrawPlan:
    """The draws of Fig. 6: for each lambda, ``draws`` fresh-noise draws on all the scene's poses."""
    draws = _check_count("draws", draws)
    iterations = _check_count("iterations", iterations)
    lams = [float(v) for v in lambdas_mm]
    if not lams or min(lams) < 0:
        raise CalibrationError(f"experiments: lambdas_mm {lams} must be one or more values >= 0")
    return _plan(
        "fig6", rng, len(lams) * draws,
        lambda i, r: Task(i // draws, i % draws, lams[i // draws], r, paper_iterations=iterations),
    )


def collect_fig6(scene: Scene, plan: DrawPlan, results: Sequence[DrawResult]) -> Fig6Result:
    """Assemble Fig. 6 from its plan and the results of its tasks (in the tasks' order)."""
    _check_results(plan, results, "fig6")
    groups = _groups(plan, results)
    iterations = plan.tasks[0].paper_iterations
    j_len = max(len(r.joint) for _, rs in groups for r in rs)
    bounds = [pose_bound(scene, t.lam_mm, r) for (t, _), r in zip(groups, plan.bound_rng.spawn(len(groups)))]
    return Fig6Result(
        lambdas_mm=np.array([t.lam_mm for t, _ in groups]),
        iterations=iterations,
        paper=np.stack([_pad([r.paper for r in rs], iterations + 1) for _, rs in groups]),
        joint=np.stack([_pad([r.joint for r in rs], j_len) for _, rs in groups]),
        handeye=np.array([[r.handeye for r in rs] for _, rs in groups]),
        bound=np.array([[b.E_R_deg, b.E_T_mm] for b in bounds]),
        failures=np.array([sum(bool(r.errors) for r in rs) for _, rs in groups]),
        messages=_messages(results),
    )


def fig6(
    rng: np.random.Generator,
    scene: Scene,
    lambdas_mm=FIG6_LAMBDAS_MM,
    draws: int = 100,
    iterations: int = PAPER_ITERATIONS,
) -> Fig6Result:
    """Fig. 6 in this process: mean errors against iteration for each lambda (the scene's poses
    in every draw, fresh noise each draw), the joint estimate and the bound."""
    plan = fig6_plan(rng, lambdas_mm, draws, iterations)
    return collect_fig6(scene, plan, run_plan(scene, plan))


# --- Table 1 -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Table1Result:
    """Errors against the number of poses N (K values of N, D draws each) at one lambda.

    Ns:       (K,) poses per draw, drawn at random from the scene's.
    paper:    (K, D, 2) (E_R deg, E_T mm) after the paper's iterations (NaN: it raised).
    joint:    (K, D, 2) the joint estimate (NaN: it raised).
    bound:    (K, D, 2) the bound's expected (E_R, E_T) for each draw's pose set (NaN: not asked).
    joint_sd: (K, D, 2) norms of the joint estimate's predicted sd (deg, mm).
    refused:  (K, D) bool, the joint estimate reported itself untrustworthy (DrawResult.refused).
    raised:   (K, D) bool, the start, the paper's refinement or the joint solve raised.
    """

    Ns: np.ndarray
    lam_mm: float
    iterations: int
    paper: np.ndarray
    joint: np.ndarray
    bound: np.ndarray
    joint_sd: np.ndarray
    refused: np.ndarray
    raised: np.ndarray
    messages: tuple[str, ...] = ()

    def wild(self, method: str) -> np.ndarray:
        """(K, D) bool: the method's result ("paper" or "joint") is off by more than
        WILD_ROT_DEG or WILD_TRANS_MM."""
        e = {"paper": self.paper, "joint": self.joint}[method]
        with np.errstate(invalid="ignore"):
            return (e[..., 0] > WILD_ROT_DEG) | (e[..., 1] > WILD_TRANS_MM)

    def summary(self) -> dict:
        """Per N: mean and sd of E_R and E_T of both methods over the draws that finished (wild
        ones included: a plain mean over the draws is what the paper reports), of the joint
        estimate over the draws it did not refuse, the bound's mean, the counts, the published row."""
        rows = []
        wild_p, wild_j = self.wild("paper"), self.wild("joint")
        for k, N in enumerate(self.Ns):
            row: dict = {"N": int(N), "draws": int(self.paper.shape[1])}
            ok = ~self.refused[k]
            for m, col in (("E_R_deg", 0), ("E_T_mm", 1)):
                for name, e in (("paper", self.paper[k]), ("joint", self.joint[k]), ("joint_accepted", self.joint[k, ok])):
                    s = _stats(e[:, col])
                    row[f"{name}_mean_{m}"], row[f"{name}_sd_{m}"] = s["mean"], s["sd"]
                row[f"bound_mean_{m}"] = _stats(self.bound[k, :, col])["mean"]
            row.update(
                {
                    "raised": int(self.raised[k].sum()),
                    "wild_paper": int(wild_p[k].sum()),
                    "wild_joint": int(wild_j[k].sum()),
                    "refused_joint": int(self.refused[k].sum()),
                    "wild_joint_not_refused": int((wild_j[k] & ~self.refused[k]).sum()),
                    "max_paper_E_R_deg": float(np.nanmax(self.paper[k, :, 0])),
                    "max_paper_E_T_mm": float(np.nanmax(self.paper[k, :, 1])),
                    "max_joint_E_R_deg": float(np.nanmax(self.joint[k, :, 0])),
                    "max_joint_E_T_mm": float(np.nanmax(self.joint[k, :, 1])),
                    "published": PUBLISHED_TABLE1.get(int(N)),
                }
            )
            rows.append(row)
        return {"lambda_mm": self.lam_mm, "iterations": self.iterations, "rows": rows, "messages": list(self.messages)}


def table1_plan(
    rng: np.random.Generator,
    Ns=TABLE1_POSES,
    draws: int = 1000,
    lam_mm: float = TABLE1_LAMBDA_MM,
    iterations: int = PAPER_ITERATIONS,
    with_bound: bool = True,
) -> DrawPlan:
    """The draws of Table 1: for each N, ``draws`` draws of N poses from the scene's, fresh noise."""
    draws = _check_count("draws", draws)
    iterations = _check_count("iterations", iterations)
    Ns = [_check_count("N", n, 3) for n in Ns]
    return _plan(
        "table1", rng, len(Ns) * draws,
        lambda i, r: Task(
            i // draws, i % draws, float(lam_mm), r, n_poses=Ns[i // draws], paper_iterations=iterations,
            with_bound=with_bound,
        ),
    )


def collect_table1(plan: DrawPlan, results: Sequence[DrawResult]) -> Table1Result:
    """Assemble Table 1 from its plan and the results of its tasks (in the tasks' order)."""
    _check_results(plan, results, "table1")
    groups = _groups(plan, results)
    return Table1Result(
        Ns=np.array([t.n_poses for t, _ in groups]),
        lam_mm=plan.tasks[0].lam_mm,
        iterations=plan.tasks[0].paper_iterations,
        paper=np.array([[r.paper[-1] for r in rs] for _, rs in groups]),
        joint=np.array([[r.joint[-1] for r in rs] for _, rs in groups]),
        bound=np.array([[r.bound for r in rs] for _, rs in groups]),
        joint_sd=np.array([[r.joint_sd for r in rs] for _, rs in groups]),
        refused=np.array([[r.refused for r in rs] for _, rs in groups]),
        raised=np.array([[any(k != "bound" for k in r.errors) for r in rs] for _, rs in groups]),
        messages=_messages(results),
    )


def table1(
    rng: np.random.Generator,
    scene: Scene,
    Ns=TABLE1_POSES,
    draws: int = 1000,
    lam_mm: float = TABLE1_LAMBDA_MM,
    iterations: int = PAPER_ITERATIONS,
    with_bound: bool = True,
) -> Table1Result:
    """Table 1 in this process: the errors for N poses drawn at random from the scene's."""
    plan = table1_plan(rng, Ns, draws, lam_mm, iterations, with_bound)
    return collect_table1(plan, run_plan(scene, plan))


# --- Table 2 -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Table2Result:
    """The paper's refinement against Carlson et al.'s over many iterations (R runs, I iterations)
    from the same start, and the joint estimate to convergence.

    paper, carlson:   (R, I + 1, 2) (E_R deg, E_T mm) per iteration (row 0 = the common start).
    joint:            (R, 2) the joint estimate.
    ms_per_iteration: {"paper", "carlson", "joint", "start"} -> (R,) ms (NaN without a timer;
                      "start" is the whole corner + hand-eye start, not per iteration).
    bound:            (2,) the bound's expected (E_R, E_T) for the scene's poses.
    """

    lam_mm: float
    iterations: int
    paper: np.ndarray
    carlson: np.ndarray
    joint: np.ndarray
    ms_per_iteration: dict
    bound: np.ndarray
    failures: int
    messages: tuple[str, ...] = ()

    def iterations_to_reach(self, method: str, rot_deg: float = 0.01, trans_mm: float = 1.0) -> float:
        """First iteration from which the mean E_R of "paper" or "carlson" stays below rot_deg
        and its mean E_T below trans_mm (NaN if it does not end there): the paper's "Carlson
        needs 300-350 iterations" measure."""
        mean = _mean_curve({"paper": self.paper, "carlson": self.carlson}[method])
        good = (mean[:, 0] < rot_deg) & (mean[:, 1] < trans_mm)
        if not good[-1]:
            return float("nan")
        bad = np.flatnonzero(~good)
        return float(bad[-1] + 1) if bad.size else 0.0

    def summary(self) -> dict:
        methods = {}
        finals = {"paper": self.paper[:, -1], "carlson": self.carlson[:, -1], "joint": self.joint}
        for name, e in finals.items():
            er, et = _stats(e[:, 0]), _stats(e[:, 1])
            methods[name] = {
                "mean_E_R_deg": er["mean"],
                "sd_E_R_deg": er["sd"],
                "mean_E_T_mm": et["mean"],
                "sd_E_T_mm": et["sd"],
                "ms_per_iteration": _stats(self.ms_per_iteration[name])["mean"],
                "published": PUBLISHED_TABLE2.get(name),
            }
            if name != "joint":
                methods[name]["iterations_to_0.01deg_1mm"] = self.iterations_to_reach(name)
                curve = _mean_curve(getattr(self, name))
                methods[name]["mean_E_R_deg_per_iteration"] = curve[:, 0].tolist()
                methods[name]["mean_E_T_mm_per_iteration"] = curve[:, 1].tolist()
        return {
            "lambda_mm": self.lam_mm,
            "iterations": self.iterations,
            "runs": int(self.paper.shape[0]),
            "failures": self.failures,
            "methods": methods,
            "start_ms": _stats(self.ms_per_iteration["start"])["mean"],
            "bound": {"E_R_deg": float(self.bound[0]), "E_T_mm": float(self.bound[1])},
            "messages": list(self.messages),
        }


def table2_plan(
    rng: np.random.Generator, runs: int = 100, iterations: int = TABLE2_ITERATIONS, lam_mm: float = TABLE2_LAMBDA_MM
) -> DrawPlan:
    """The runs of Table 2: each on all the scene's poses with fresh noise, timed."""
    runs = _check_count("runs", runs)
    iterations = _check_count("iterations", iterations)
    return _plan(
        "table2", rng, runs,
        lambda i, r: Task(
            0, i, float(lam_mm), r, paper_iterations=iterations, carlson_iterations=iterations, timed=True
        ),
    )


def collect_table2(scene: Scene, plan: DrawPlan, results: Sequence[DrawResult]) -> Table2Result:
    """Assemble Table 2 from its plan and the results of its tasks (in the tasks' order)."""
    _check_results(plan, results, "table2")
    iterations = plan.tasks[0].paper_iterations
    ms = {k: np.array([r.ms_per_iteration.get(k, np.nan) for r in results]) for k in ("paper", "carlson", "joint", "start")}
    b = pose_bound(scene, plan.tasks[0].lam_mm, plan.bound_rng)
    return Table2Result(
        lam_mm=plan.tasks[0].lam_mm,
        iterations=iterations,
        paper=_pad([r.paper for r in results], iterations + 1),
        carlson=_pad([r.carlson for r in results], iterations + 1),
        joint=np.array([r.joint[-1] for r in results]),
        ms_per_iteration=ms,
        bound=np.array([b.E_R_deg, b.E_T_mm]),
        failures=sum(bool(r.errors) for r in results),
        messages=_messages(results),
    )


def table2(
    rng: np.random.Generator,
    scene: Scene,
    runs: int = 100,
    iterations: int = TABLE2_ITERATIONS,
    timer: Callable[[], float] | None = None,
    lam_mm: float = TABLE2_LAMBDA_MM,
) -> Table2Result:
    """Table 2 in this process; timer (a clock in seconds, e.g. time.perf_counter) times each
    method's iterations (the experiments have no clock of their own)."""
    plan = table2_plan(rng, runs, iterations, lam_mm)
    return collect_table2(scene, plan, run_plan(scene, plan, timer))
