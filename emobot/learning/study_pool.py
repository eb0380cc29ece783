"""The study's worker processes start: a fork server that imports torch once (issue 15).

A study's workers need torch and the engine's modules (seconds of imports each); the parent
needs neither. So the workers come from one ``forkserver`` process that imports them as soon
as the CLI starts (:func:`start_early`), in parallel with the parent reading the dataset and
making the folds (scikit-learn); each worker is then a fork of it, with everything imported,
instead of a fresh interpreter importing torch on its own (``spawn``, as before). The fork
server itself has not used torch (no intra-op thread pool yet), so its forks are safe; they
set one torch thread each (:func:`emobot.learning.study._worker_init`).

Only the standard library is imported here, so the CLI can call :func:`start_early` before it
imports anything heavy.
"""

from __future__ import annotations

import multiprocessing
from multiprocessing.context import BaseContext

#: Modules a worker of each engine imports, preloaded by the fork server. ``__main__``: the
#: parent's main script, when it is one (the ``emobot`` console script, which imports the CLI):
#: multiprocessing imports it in every child it starts, so the server imports it once for all
#: (a no-op under ``python -m``); ``emobot.learning.study`` holds the worker's functions;
#: ``emobot.log`` (structlog) is what each worker's initializer configures. These import
#: neither pydantic nor the event models (the batched worker has no use for them).
WORKER_MODULES: dict[str, tuple[str, ...]] = {
    "batched": (
        "torch", "emobot.learning.batched.trainer", "emobot.learning.study", "emobot.log",
        "__main__",
    ),
    "d3rlpy": (
        "torch", "emobot.learning.engines.d3rlpy_engine", "emobot.learning.study", "__main__"
    ),
}

_started: list[str] = []


def context() -> BaseContext:
    """The context of the study's pools: ``forkserver`` where the platform has it, else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("forkserver")
    return multiprocessing.get_context("spawn")


def start_early(engine: str) -> None:
    """Start the fork server now, preloading ``engine``'s worker modules (returns at once).

    The server imports them in its own process; the first worker started waits for that to
    finish. A no-op after the first call (the server's preload is fixed once it runs), for an
    engine without a known module list, and where there is no fork server (spawn).
    """
    ctx = context()
    if _started or engine not in WORKER_MODULES or ctx.get_start_method() != "forkserver":
        return
    from multiprocessing import forkserver

    ctx.set_forkserver_preload(list(WORKER_MODULES[engine]))
    # ensure_running() forks and execs the server and returns; the imports run over there
    forkserver.ensure_running()
    _started.append(engine)
