"""BLAS threads of the processes that solve (the ``cellcal`` CLI and the service).

    from api.blas import limit_blas_threads
    limit_blas_threads()          # once, at process start: BLAS to CELLCAL_BLAS_THREADS (default 1)

The solver's matrices are small (tens of columns): OpenBLAS's default of one thread per core
gains nothing on them and, on a machine whose cores other processes keep busy, its threads
spin-wait for each other and make solve_joint 3-4x slower (benchmarks/bench_solve.py). The
limit is process state, so it is set here in the api layer, never in the core (cellcal/).

CELLCAL_BLAS_THREADS: a positive integer (the thread count), or "default" to leave BLAS as
the libraries start it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

__all__ = ["BLAS_THREADS_ENV", "DEFAULT_BLAS_THREADS", "blas_threads_setting", "limit_blas_threads"]

BLAS_THREADS_ENV = "CELLCAL_BLAS_THREADS"
DEFAULT_BLAS_THREADS = 1

#: The limiter applied by limit_blas_threads (kept so the limit stays for the process's life).
_applied = None


def blas_threads_setting(env: Mapping[str, str] | None = None) -> int | None:
    """The BLAS thread count asked by CELLCAL_BLAS_THREADS in env (default os.environ):
    an int >= 1, or None for "default" (no limit). Raises ValueError naming the variable."""
    raw = (os.environ if env is None else env).get(BLAS_THREADS_ENV, "").strip()
    if not raw:
        return DEFAULT_BLAS_THREADS
    if raw.lower() == "default":
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{BLAS_THREADS_ENV}={raw!r}: expected a positive integer or 'default'")
    return n


def limit_blas_threads(env: Mapping[str, str] | None = None) -> int | None:
    """Limit the BLAS libraries loaded by numpy and scipy to the count of blas_threads_setting(env).

    numpy and scipy.linalg are imported first, so that every BLAS they bring is loaded when
    the limit is set (threadpoolctl limits only loaded libraries). Returns the count applied,
    or None when the setting is "default" (nothing changed).
    """
    global _applied
    n = blas_threads_setting(env)
    if n is None:
        return None
    import numpy  # noqa: F401  (loads numpy's BLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, which a wheel may bundle apart)
    from threadpoolctl import threadpool_limits

    _applied = threadpool_limits(limits=n, user_api="blas")
    return n
