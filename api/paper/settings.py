"""How much of each of the paper's experiments ``cellcal reproduce`` runs: ReproduceSettings,
with the paper's amounts (FULL) and a quick cut (QUICK, about a minute on two cores)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from . import experiments as ex
from .draw import N_POSES, PAPER_ITERATIONS

__all__ = ["FULL", "QUICK", "ReproduceSettings"]


@dataclass(frozen=True)
class ReproduceSettings:
    """How much of each experiment to run (the paper's amounts by default).

    seed: the one seed every generator is spawned from (numpy SeedSequence). n_poses: the
    scene's flange poses M. iterations: the paper's refinement iterations in Fig. 6 and Table 1.
    *_lambdas_mm / *_lambda_mm: range-noise half-widths, mm. *_draws / table2_runs: draws per
    group. table1_poses: the pose counts N of Table 1.
    """

    seed: int = 2024
    n_poses: int = N_POSES
    iterations: int = PAPER_ITERATIONS
    fig6_lambdas_mm: tuple[float, ...] = ex.FIG6_LAMBDAS_MM
    fig6_draws: int = 100
    table1_poses: tuple[int, ...] = ex.TABLE1_POSES
    table1_draws: int = 1000
    table1_lambda_mm: float = ex.TABLE1_LAMBDA_MM
    table2_runs: int = 100
    table2_iterations: int = ex.TABLE2_ITERATIONS
    table2_lambda_mm: float = ex.TABLE2_LAMBDA_MM


FULL = ReproduceSettings()
QUICK = replace(FULL, fig6_draws=20, table1_draws=100, table2_runs=10)
