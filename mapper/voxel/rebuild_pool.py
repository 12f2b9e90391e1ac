"""Worker processes for summing frame contributions (a rebuild), started before they are
needed.

Why: a spawned worker spends seconds importing NumPy, the map code and numba's cached
carving kernels before it carves its first frame. A job that knows it will rebuild
(``mapper reconstruct`` integrates every frame at the end of the dive) starts the pool
first, so that those imports overlap its other work instead of leaving a core idle at the
end; :meth:`OccupancyMap.integrate_frames` takes the pool.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from mapper.library_threads import one_thread_each_for_good


def rebuild_pool(processes: int) -> ProcessPoolExecutor | None:
    """A pool of ``processes - 1`` spawned workers (the caller carves too), already starting
    and loading the carving kernels; None for ``processes <= 1`` or in a daemon process
    (which may not have children). The caller shuts it down."""
    if int(processes) <= 1 or multiprocessing.current_process().daemon:
        return None
    n = int(processes) - 1
    pool = worker_pool(n)
    for _ in range(n):  # a submit spawns a worker while fewer than n run
        pool.submit(warm_up)
    return pool


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes for carving, each with one thread per BLAS and OpenMP
    library (see :mod:`mapper.library_threads`): the caller carves too, one process per
    core."""
    ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(int(workers), mp_context=ctx, initializer=one_thread_each_for_good)


def close_pool(pool: ProcessPoolExecutor, abandon: bool = False) -> None:
    """Shut ``pool`` down. With ``abandon`` (the job failed before its rebuild) the workers
    are terminated at once rather than waited for through their start-up."""
    if abandon:
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def warm_up() -> int:
    """Carve one small fan: loads every kernel of a frame's contribution from numba's cache.
    Returns the number of blocks it touched (> 0)."""
    from mapper.voxel.config import SonarFan
    from mapper.voxel.frames import frame_contribution

    bearings = np.linspace(-0.5, 0.5, 16)
    fans = [
        SonarFan(np.eye(4), bearings, np.full(16, 3.0), 0.35, 0.2, 4.0, 0.06, 0.01),
        SonarFan(np.eye(4), bearings, np.full(16, np.inf), 0.35, 0.2, 4.0, 0.06, 0.01),
    ]
    bkeys, _, _ = frame_contribution(np.eye(4), np.array([[3.0, 0.0, 0.0]]), fans, 0.1, 0.1, 0.5)
    return len(bkeys)
