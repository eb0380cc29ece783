"""PDN for American checkers (FEN lives in :mod:`emobot.checkers.position`; its names are
re-exported here).

PDN: ``[Tag "value"]`` pairs, then movetext ``1. 11-15 23-19 2. 8-11 ...`` and a result
(``1-0`` Black won, ``0-1`` White won, ``1/2-1/2`` draw, ``*`` unfinished; the draughts forms
``2-0``, ``0-2`` and ``1-1`` are read too). Comments ``{...}``, variations ``(...)``, NAGs
``$n`` and move marks (``!``, ``?``) are skipped on input. ``GameType "21"`` is American
checkers; a non-initial start position is given by a ``FEN`` tag.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

from emobot.checkers.game import DrawRules, Game, Result
from emobot.checkers.position import (
    START_FEN,
    NotationError,
    Position,
    parse_fen,
    read_fen,
    to_fen,
)

__all__ = [
    "START_FEN", "NotationError", "parse_fen", "parse_pdn", "read_fen", "result_token",
    "split_games", "to_fen", "to_pdn",
]  # fmt: skip


# --------------------------------------------------------------------------- PDN

_TAG = re.compile(r'\[\s*(\w+)\s+"((?:[^"\\]|\\.)*)"\s*\]')
_RESULTS: dict[str, Result | None] = {
    "1-0": "black",
    "2-0": "black",
    "0-1": "white",
    "0-2": "white",
    "1/2-1/2": "draw",
    "1-1": "draw",
    "*": None,
}
_MOVE_TOKEN = re.compile(r"^\d+(?:[-x]\d+)+$")


def _strip_braces(text: str) -> str:
    """Remove ``{comments}`` and nested ``(variations)``."""
    out = []
    depth_paren = 0
    in_comment = False
    for ch in text:
        if in_comment:
            if ch == "}":
                in_comment = False
            continue
        if ch == "{":
            in_comment = True
            continue
        if ch == "(":
            depth_paren += 1
            continue
        if ch == ")" and depth_paren:
            depth_paren -= 1
            continue
        if depth_paren == 0:
            out.append(ch)
    return "".join(out)


def split_games(text: str) -> Iterator[str]:
    """Split a PDN file's text into the texts of its games."""
    chunk: list[str] = []
    seen_moves = False
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("[") and seen_moves:
            yield "\n".join(chunk)
            chunk, seen_moves = [], False
        if stripped and not stripped.startswith("["):
            seen_moves = True
        chunk.append(line)
    if any(c.strip() for c in chunk):
        yield "\n".join(chunk)


def parse_pdn(text: str, rules: DrawRules | None = None) -> Game:
    """The first game of a PDN text, replayed move by move (so every move is checked).

    Raises:
        NotationError: no game, a malformed FEN tag, or a move that is unreadable or illegal
            (the message names the move number).
    """
    games = list(split_games(text))
    if not games:
        raise NotationError("PDN: no game found")
    body = games[0]
    tags = {m.group(1): m.group(2).replace('\\"', '"') for m in _TAG.finditer(body)}
    movetext = _strip_braces(_TAG.sub(" ", body))
    start = parse_fen(tags["FEN"]) if "FEN" in tags else Position.initial()
    game = Game(start, rules=rules, tags=tags)
    declared: str | None = None
    for raw in movetext.split():
        token = raw.strip()
        if token in _RESULTS:
            declared = token
            break
        token = re.sub(r"^\d+\.+", "", token)  # "12." or "12..." glued to a move
        token = token.rstrip("!?").replace(":", "x")
        if not token or token.startswith("$") or re.fullmatch(r"\d+\.*", token):
            continue
        if not _MOVE_TOKEN.match(token):
            raise NotationError(f"PDN: cannot read token {raw!r} at ply {game.ply + 1}")
        if game.over:
            raise NotationError(f"PDN: move {token!r} after the game ended ({game.reason})")
        try:
            game.play(token)
        except NotationError as err:
            raise NotationError(f"PDN: ply {game.ply + 1}: {err}") from None
    if declared is not None and game.result is None and (result := _RESULTS[declared]) is not None:
        # A result decided over the board (resignation, adjudication) rather than by the rules.
        game.declare(result, reason="declared")
    return game


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"')


def result_token(result: str | None) -> str:
    """PDN result token of a game result (``black``, ``white``, ``draw`` or None)."""
    return {"black": "1-0", "white": "0-1", "draw": "1/2-1/2"}.get(result or "", "*")


def to_pdn(game: Game, line_width: int = 80) -> str:
    """PDN text of ``game`` (tags, numbered movetext, result)."""
    tags = dict(game.tags)
    tags.setdefault("Event", "?")
    tags.setdefault("Black", "?")
    tags.setdefault("White", "?")
    tags["Result"] = result_token(game.result)
    tags["GameType"] = "21"
    start_fen = game.start.fen()
    if start_fen != START_FEN:
        tags["SetUp"] = "1"
        tags["FEN"] = start_fen
    else:
        tags.pop("FEN", None)
        tags.pop("SetUp", None)
    lines = [f'[{k} "{_escape(v)}"]' for k, v in tags.items()]
    tokens: list[str] = []
    number = 1
    black_turn = game.start.black_to_move
    if not black_turn:
        tokens.append("1...")
    for move in game.moves:
        if black_turn:
            tokens.append(f"{number}.")
        tokens.append(str(move))
        if not black_turn:
            number += 1
        black_turn = not black_turn
    tokens.append(tags["Result"])
    text_lines: list[str] = []
    current = ""
    for tok in tokens:
        if current and len(current) + 1 + len(tok) > line_width:
            text_lines.append(current)
            current = tok
        else:
            current = f"{current} {tok}" if current else tok
    if current:
        text_lines.append(current)
    return "\n".join(lines) + "\n\n" + "\n".join(text_lines) + "\n"
