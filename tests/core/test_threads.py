"""BLAS on one thread in the daemon's processes (emobot.threads, called by App.run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from threadpoolctl import threadpool_info

from emobot.threads import BLAS_THREAD_VARIABLES

_CHILD = """
import json, numpy, scipy.linalg
from threadpoolctl import threadpool_info
from emobot.threads import one_blas_thread
before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
did = one_blas_thread()
after = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
print(json.dumps({"did": did, "before": before, "after": after}))
"""


def _child(env: dict[str, str]) -> dict[str, object]:
    base = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                         check=True, env={**base, **env})
    return json.loads(out.stdout)


def test_every_blas_loaded_goes_to_one_thread() -> None:
    got = _child({})
    # numpy's and scipy's OpenBLAS (each wheel bundles its own): all of them, whatever before
    assert got["did"] is True and got["after"] and set(got["after"]) == {1}


def test_a_count_the_user_set_is_left_alone() -> None:
    got = _child({"OPENBLAS_NUM_THREADS": "2"})
    assert got["did"] is False and got["after"] == got["before"] and 2 in got["after"]


def test_the_runtime_runs_blas_on_one_thread(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from emobot.clock import run
    from emobot.config import parse
    from emobot.runtime import App

    for name in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    loaded = parse(f"[recording]\ndir = '{tmp_path}'\n", environ={})

    async def main(clock):  # type: ignore[no-untyped-def]
        return await App(loaded, clock).run()

    assert run(main, "virtual") == 0
    assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {1}
