"""The ``emobot`` command line.

Each subcommand lives in a module of this package that defines
``register(subparsers: argparse._SubParsersAction) -> None``; the parser it adds sets
``func=callable(args) -> int``. Modules are discovered, so adding a command is adding a file.
Only this package imports ``emobot.learning`` (lazily, inside the command functions).

A user mistake (:class:`~emobot.errors.EmobotError`) prints one clear message and exits with its
code (2 for bad input), never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence
from typing import NoReturn

from pydantic import ValidationError

from emobot import __version__
from emobot.errors import EmobotError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``emobot CMD: error: ... (see emobot CMD --help)``.

    argparse's own ``error()`` prints the whole usage block first; a script calling emobot
    then gets a multi-line message for one mistake.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


#: The top-level options that take a value (``_command`` skips it).
_VALUED = ("--log-format", "--log-level")


def _command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is no top-level option), if any
    (None after ``-h``: the top-level help lists every command)."""
    it = iter(argv)
    for word in it:
        if word in ("-h", "--help"):
            return None
        if word in _VALUED:
            next(it, None)
        elif not word.startswith("-"):
            return word
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or with ``command`` that of its module only, if it has
    one that registers it: start-up time (issue 15), since some modules import the runtime."""
    if command is not None:
        parser = _build([command])
        if command in _choices(parser):
            return parser
    return _build(None)


def _choices(parser: argparse.ArgumentParser) -> set[str]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return set(subs[0].choices) if subs else set()


def _build(only: list[str] | None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="emobot",
        description="Emotion-adaptive checkers robot: daemon, tools and research kit.",
    )
    parser.add_argument("--log-format", choices=("auto", "console", "json"), default="auto",
                        help="log rendering (auto: console on a terminal, JSON otherwise)")
    parser.add_argument("--log-level", default=None,
                        help="debug, info, warning, error (default: info; warning for `run` "
                        "and `replay`, whose -v gives info)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_") or (only is not None and info.name not in only):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser(_command(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from emobot import log

    level = args.log_level or ("info" if getattr(args, "verbose", False)
                               else getattr(args, "log_level_default", "info"))
    log.configure(fmt=args.log_format, level=level)
    try:
        return int(args.func(args) or 0)
    except EmobotError as err:
        return _fail(args, str(err), err.exit_code)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except UnicodeDecodeError as err:  # a binary file where text was expected
        return _fail(args, f"a file given is not UTF-8 text ({err.reason} at byte {err.start})", 2)
    except OSError as err:
        # A path the user gave that is missing, a directory, not a directory, exists already,
        # or is not ours to read: their mistake to fix, not a crash to report.
        where = err.filename if err.filename is not None else ""
        what = err.strerror or type(err).__name__
        return _fail(args, f"{where}: {what}" if where else what, 2)
    except ValidationError as err:  # an option value a model refuses
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()
        )
        return _fail(args, problems, 2)


def _fail(args: argparse.Namespace, message: str, code: int) -> int:
    """One line per problem, each prefixed with the command (messages may list several)."""
    for line in message.splitlines() or [""]:
        print(f"emobot {args.command}: error: {line}", file=sys.stderr)
    return code


__all__ = ["__version__", "build_parser", "main"]
