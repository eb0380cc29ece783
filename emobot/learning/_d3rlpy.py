"""The one place d3rlpy (and with it torch) is imported.

``import d3rlpy`` calls ``structlog.configure(...)`` at import time and so silently replaces the
application's processors (STYLE §4 "Avoid"). We snapshot structlog's configuration, import
d3rlpy, and put the snapshot back, which is ``emobot.log.configure()`` "called again" with the
arguments the CLI chose.
"""

from __future__ import annotations

import contextlib
import io
import types
from typing import Any

import structlog

_D3RLPY: types.ModuleType | None = None


def import_d3rlpy() -> Any:
    """Import d3rlpy once, keeping emobot's logging configuration intact."""
    global _D3RLPY
    if _D3RLPY is None:
        saved = structlog.get_config()
        # gym (a d3rlpy dependency) prints an "unmaintained" banner to stderr on import.
        with contextlib.redirect_stderr(io.StringIO()):
            import d3rlpy

        structlog.configure(**saved)
        _D3RLPY = d3rlpy
    return _D3RLPY
