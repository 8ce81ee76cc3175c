"""The worker processes of ``cellcal reproduce``: a spawn-context pool whose workers hold the
scene and run the draws of an experiment's plan (api/paper/experiments.py) with single-threaded
BLAS, timing them with time.perf_counter (the experiments keep no clock of their own)."""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable

from .draw import DrawResult, Scene
from .experiments import DrawPlan, Task, run_task

__all__ = ["DrawPool"]

# Many tiny linear-algebra calls: a multi-threaded BLAS in each of two workers on two cores makes
# a draw about three times slower than one thread each.
_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_PROGRESS_EVERY_S = 10.0

_SCENE: Scene | None = None


def _init_worker(scene: Scene) -> None:
    global _SCENE
    _SCENE = scene


def _work(task: Task) -> DrawResult:
    return run_task(_SCENE, task, time.perf_counter)


class DrawPool:
    """A spawn-context process pool of ``workers`` processes, each holding ``scene``, whose
    workers run single-threaded BLAS. close() when done."""

    def __init__(self, workers: int, scene: Scene):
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

    def map(self, plan: DrawPlan, progress: Callable[[str], object], label: str, unit: str) -> list[DrawResult]:
        """Run every task of the plan, results in task order, reporting progress with counts and
        an ETA (a line at the start, about every 10 s, and at the end)."""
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
