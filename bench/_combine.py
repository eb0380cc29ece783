"""Run several ``bench/<name>.py`` modules' ``run()`` in this process and collect their JSON."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def run_parts(parts: list[str], prefix: str) -> dict[str, Any]:
    """``{name without prefix: run() result}``; a part that fails reports its error instead."""
    out: dict[str, Any] = {}
    for part in parts:
        key = part.removeprefix(prefix)
        try:
            spec = importlib.util.spec_from_file_location(part, HERE / f"{part}.py")
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            out[key] = module.run()
        except Exception as err:  # one missing model must not hide the other figures
            out[key] = {"error": repr(err)}
    return out
