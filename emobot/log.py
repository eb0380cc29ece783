"""Structured logging, configured once by the CLI (never at import time).

JSON lines for services (systemd journal, files), a console renderer on terminals. Because
``import d3rlpy`` reconfigures structlog, ``emobot.learning`` imports d3rlpy first and then calls
:func:`configure` again.
"""

from __future__ import annotations

import logging
import sys
from typing import Literal

import structlog

_LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40, "critical": 50}


def configure(fmt: Literal["auto", "console", "json"] | str = "auto", level: str = "info") -> None:
    """Configure structlog and the stdlib root logger for this process."""
    lvl = _LEVELS.get(level.lower())
    if lvl is None:
        from emobot.errors import UserInputError

        raise UserInputError(f"--log-level: unknown level {level!r} (one of {', '.join(_LEVELS)})")
    if fmt == "auto":
        fmt = "console" if sys.stderr.isatty() else "json"
    renderer: structlog.types.Processor = (
        structlog.processors.JSONRenderer()
        if fmt == "json"
        else structlog.dev.ConsoleRenderer(colors=False)
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=False,
    )
    logging.basicConfig(
        level=lvl, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s", force=True
    )
    # third-party chatter that says nothing to a user (fontTools logs every PDF font subset)
    for name in _QUIET:
        logging.getLogger(name).setLevel(max(lvl, logging.WARNING))


_QUIET = ("fontTools", "matplotlib", "PIL")
