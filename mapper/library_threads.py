"""One thread for each BLAS and OpenMP library of a process that has a core to itself.

``mapper reconstruct`` splits its work over processes, one per core: the fusion workers,
the main process and the rebuild worker. NumPy's and SciPy's OpenBLAS and the OpenMP
runtime each keep their own pool of one thread per core, and OpenBLAS's threads spin
after each call they share, waiting for the next one: beside the other busy processes
those spins only took cores from them. On two cores, one thread each made the 10-minute
dive 2.8 s faster (33.2 -> 30.4 s, two runs each way, the same map); OpenBLAS alone gave
2.2 s of it.
"""

from __future__ import annotations

import os

from threadpoolctl import threadpool_limits

# what OpenBLAS and OpenMP runtimes read when they load
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_each() -> threadpool_limits:
    """Limit every BLAS and OpenMP library loaded in this process so far to one thread.
    The handle is a context manager that restores the previous limits on exit."""
    return threadpool_limits(limits=1)


def one_thread_each_for_good() -> None:
    """For a worker process that has a core of its own: the libraries loaded so far are
    limited to one thread, and those it loads later read one thread from the environment
    (which its own children inherit)."""
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"
    one_thread_each()
