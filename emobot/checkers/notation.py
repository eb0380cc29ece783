"""FEN and PDN for American checkers.

FEN: ``<side>:W<white squares>:B<black squares>``, e.g. ``B:W21,22:BK1,5`` — side to move
``B`` or ``W``, kings prefixed with ``K``, ranges such as ``1-12`` accepted on input, the two
colour fields in either order, an optional trailing ``.``.

PDN: ``[Tag "value"]`` pairs, then movetext ``1. 11-15 23-19 2. 8-11 ...`` and a result
(``1-0`` Black won, ``0-1`` White won, ``1/2-1/2`` draw, ``*`` unfinished; the draughts forms
``2-0``, ``0-2`` and ``1-1`` are read too). Comments ``{...}``, variations ``(...)``, NAGs
``$n`` and move marks (``!``, ``?``) are skipped on input. ``GameType "21"`` is American
checkers; a non-initial start position is given by a ``FEN`` tag.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import TYPE_CHECKING

from emobot.checkers import board as bb
from emobot.checkers.position import NotationError, Position

if TYPE_CHECKING:
    from emobot.checkers.game import DrawRules, Game, Result

START_FEN = "B:W21,22,23,24,25,26,27,28,29,30,31,32:B1,2,3,4,5,6,7,8,9,10,11,12"


def _parse_field(field: str, fen: str) -> tuple[int, int]:
    """Pieces of one colour field (without its colour letter): (all bits, king bits)."""
    pieces = kings = 0
    if not field:
        return 0, 0
    for item in field.split(","):
        token = item.strip().upper()
        if not token:
            continue
        king = token.startswith("K")
        if king:
            token = token[1:]
        try:
            if "-" in token:
                lo_s, hi_s = token.split("-", 1)
                lo, hi = int(lo_s), int(hi_s)
                squares = range(lo, hi + 1)
                if lo > hi:
                    raise ValueError
            else:
                squares = range(int(token), int(token) + 1)
        except ValueError:
            raise NotationError(f"FEN {fen!r}: cannot read square {item.strip()!r}") from None
        for s in squares:
            if not 1 <= s <= 32:
                raise NotationError(f"FEN {fen!r}: square {s} is outside 1..32")
            bit = 1 << (s - 1)
            if pieces & bit:
                raise NotationError(f"FEN {fen!r}: square {s} is listed twice")
            pieces |= bit
            if king:
                kings |= bit
    return pieces, kings


def parse_fen(fen: str) -> Position:
    """The position a FEN describes.

    Raises:
        NotationError: malformed text, a square outside 1..32 or listed twice, a square held by
            both colours, more than 12 pieces of a colour, or an uncrowned man on its crown row.
    """
    text = fen.strip().rstrip(".").strip()
    if text.startswith('"') and text.endswith('"'):
        text = text[1:-1]
    parts = [p.strip() for p in text.split(":")]
    if len(parts) != 3 or parts[0].upper() not in ("B", "W"):
        raise NotationError(
            f"FEN {fen!r}: expected '<B|W>:W<squares>:B<squares>', e.g. 'B:W21,22:BK1,5'"
        )
    fields: dict[str, tuple[int, int]] = {}
    for part in parts[1:]:
        if not part or part[0].upper() not in ("B", "W"):
            raise NotationError(f"FEN {fen!r}: field {part!r} must start with W or B")
        color = part[0].upper()
        if color in fields:
            raise NotationError(f"FEN {fen!r}: colour {color} appears twice")
        fields[color] = _parse_field(part[1:], fen)
    black, bk = fields["B"]
    white, wk = fields["W"]
    both = black & white
    if both:
        raise NotationError(
            f"FEN {fen!r}: square(s) {bb.squares(both)} hold both a black and a white piece"
        )
    for name, own in (("black", black), ("white", white)):
        if own.bit_count() > 12:
            raise NotationError(f"FEN {fen!r}: {name} has {own.bit_count()} pieces (max 12)")
    bad = (black & ~bk & bb.BLACK_CROWN_ROW) | (white & ~wk & bb.WHITE_CROWN_ROW)
    if bad:
        raise NotationError(
            f"FEN {fen!r}: uncrowned man on its crown row at square(s) {bb.squares(bad)}"
        )
    return Position(black, white, bk | wk, parts[0].upper() == "B")


def _field(own: int, kings: int) -> str:
    return ",".join(
        ("K" if kings & (1 << (s - 1)) else "") + str(s) for s in bb.squares(own)
    )


def to_fen(position: Position) -> str:
    """FEN of ``position``: side, White's field, Black's field (squares ascending)."""
    side = "B" if position.black_to_move else "W"
    return (
        f"{side}:W{_field(position.white, position.kings)}"
        f":B{_field(position.black, position.kings)}"
    )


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
    from emobot.checkers.game import Game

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
