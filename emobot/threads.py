"""Thread pools of the numeric libraries: BLAS on one thread in the daemon's processes.

Called by :meth:`emobot.runtime.App.run` (every daemon process, a split run's subjects
included) and by the board benches; threadpoolctl is imported at the call.
"""

from __future__ import annotations

import os

#: Environment variables by which a user sets the BLAS thread count themselves.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> bool:
    """Run numpy's and scipy's BLAS on one thread in this process (returns whether it did).

    The daemon's array work is many small products (a board's 3 x 102,400 top-view map, its
    region means, the SCR filter), and OpenBLAS splits every one over a thread per core: on a
    busy 2-core machine one top-view map took 7 ms of CPU that way against 0.35 ms on one
    thread, its threads spinning for each other, and the robustness bench's first frame of a
    scene 22 ms against 9.8 ms. A process per core (the simulated subjects of ``emobot run
    --jobs``) wants one thread each anyway. Left alone where the user
    chose a count (one of :data:`BLAS_THREAD_VARIABLES` set); uses threadpoolctl, which finds
    every BLAS loaded (numpy's and scipy's each bundle their own OpenBLAS).
    """
    if any(os.environ.get(name) for name in BLAS_THREAD_VARIABLES):
        return False
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    return True
