"""One threading policy for the whole program (issue 22, item 1).

relume's parallel work is spread over the cores by numba (``prange`` kernels, their
``NUMBA_NUM_THREADS`` threads), by Dask (one worker process per share of the cores)
or by relume's own threads (the batched smooth render). BLAS and LAPACK (OpenBLAS, MKL,
BLIS) then run **one thread** inside them: a BLAS that starts its own threads inside
work that already holds every core oversubscribes them, which on a busy 2-core
machine was measured 2-17x slower (a matrix-vector product fell from 9.4 to 0.2 GFLOP/s).
The opposite holds for **one big factorisation** that runs alone (an eigendecomposition of a
large Gram, nothing else running): :func:`blas_on_all_cores` gives BLAS every core
for the duration of that call.

Where it is applied:

- the command line (:func:`pipeline.cli.main`), before any subcommand runs;
- every Dask worker, by a worker plugin (:func:`pipeline.distributed.cluster_client`);
- the benchmarks (they run under the command line, and state the policy in their header);
- library users call :func:`apply_policy` once (the renderers that spread work over
  threads also hold BLAS at one thread while they run, :func:`blas_single`).

The limits are set through environment variables for BLAS libraries not loaded yet
(read once, when the library loads: also inherited by worker processes) and through
threadpoolctl for those already loaded.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

#: Environment variables that set the thread count of a BLAS when it loads.
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def cores() -> int:
    """Cores this process may run on (its CPU affinity; at least 1)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return max(os.cpu_count() or 1, 1)


def apply_policy() -> None:
    """BLAS and LAPACK on one thread, process-wide, from now on.

    Sets :data:`BLAS_ENV` to 1 (for BLAS libraries loaded later, and for child
    processes) and, once numpy (which loads BLAS) is imported, limits the BLAS libraries
    already loaded (threadpoolctl). Idempotent; imports neither numpy nor, before numpy
    is loaded, threadpoolctl (about 30-90 ms here): the command line's start-up stays light.
    """
    for name in BLAS_ENV:
        os.environ[name] = "1"
    if "numpy" not in sys.modules:  # no BLAS loaded yet: the variables are read when it loads
        return
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


@contextlib.contextmanager
def blas_single() -> Iterator[None]:
    """BLAS on one thread inside the block (work spread over threads by the caller),
    the previous limits restored after it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def blas_on_all_cores() -> Iterator[None]:
    """BLAS on every core (:func:`cores`) inside the block: for one big factorisation
    or product that runs alone, never inside numba, Dask or relume's own threads.
    The previous limits (one thread, under :func:`apply_policy`) are restored after it."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=cores(), user_api="blas"):
        yield


def blas_threads() -> list[int]:
    """Thread counts of the BLAS libraries loaded in this process (threadpoolctl), one
    per library; empty when none is loaded."""
    from threadpoolctl import threadpool_info

    return [int(lib["num_threads"]) for lib in threadpool_info() if lib.get("user_api") == "blas"]


def describe() -> str:
    """One line for benchmark headers: numba threads, BLAS threads, cores."""
    import numba

    blas = blas_threads()
    return (f"threads: numba {numba.get_num_threads()}, BLAS "
            f"{'/'.join(map(str, blas)) if blas else 'not loaded'} (policy: 1 inside parallel work), "
            f"{cores()} cores")
