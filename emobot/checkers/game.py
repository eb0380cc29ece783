"""A game of checkers: positions, move history, result and the draw rules."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Literal

from emobot.checkers.position import Color, Move, NotationError, Position

Result = Literal["black", "white", "draw"]


@dataclass(frozen=True)
class DrawRules:
    """When a game is drawn by rule (0 switches a rule off).

    Attributes:
        repetitions: the same position with the same side to move this many times (3: the
            threefold-repetition rule).
        quiet_moves_each: this many moves by *each* side with no capture and no man moved
            (only kings shuffling): the ACF 40-move rule.
    """

    repetitions: int = 3
    quiet_moves_each: int = 40

    def __post_init__(self) -> None:
        if self.repetitions < 0 or self.repetitions == 1:
            raise ValueError("repetitions must be 0 (off) or >= 2")
        if self.quiet_moves_each < 0:
            raise ValueError("quiet_moves_each must be >= 0")


class Game:
    """A game from a start position; :meth:`play` checks legality and updates the result.

    ``result`` is ``"black"``/``"white"`` (the winner), ``"draw"`` or None while the game is
    on; ``reason`` says why: ``no_moves`` (the side to move cannot move: it loses),
    ``repetition``, ``quiet_moves`` (the 40-move rule) or whatever :meth:`declare` was given.
    """

    def __init__(
        self,
        start: Position | None = None,
        *,
        rules: DrawRules | None = None,
        tags: dict[str, str] | None = None,
    ) -> None:
        self.start = start or Position.initial()
        self.rules = rules or DrawRules()
        self.tags: dict[str, str] = dict(tags or {})
        self.moves: list[Move] = []
        self.positions: list[Position] = [self.start]
        self._seen: Counter[tuple[int, int, int, bool]] = Counter([self.start.key])
        #: plies since the last capture or man move (for the 40-move rule)
        self.quiet_plies = 0
        self.result: Result | None = None
        self.reason: str | None = None
        self._legal: list[Move] | None = None
        self._update_result()

    @classmethod
    def from_fen(cls, fen: str, *, rules: DrawRules | None = None) -> Game:
        return cls(Position.from_fen(fen), rules=rules)

    @property
    def position(self) -> Position:
        return self.positions[-1]

    @property
    def turn(self) -> Color:
        return self.position.turn

    @property
    def ply(self) -> int:
        return len(self.moves)

    @property
    def over(self) -> bool:
        return self.result is not None

    def legal_moves(self) -> list[Move]:
        """Legal moves now (none once the game is over)."""
        if self.over:
            return []
        if self._legal is None:
            self._legal = self.position.legal_moves()
        return list(self._legal)

    def parse_move(self, text: str) -> Move:
        if self.over:
            raise NotationError(f"the game is over ({self.result}, {self.reason})")
        return self.position.parse_move(text)

    def play(self, move: Move | str) -> Move:
        """Play a legal move (a :class:`Move` or its notation) and return it.

        Raises:
            NotationError: the game is over, or the move is unreadable or illegal.
        """
        if self.over:
            raise NotationError(f"the game is over ({self.result}, {self.reason})")
        if isinstance(move, str):
            move = self.position.parse_move(move)
        elif move not in self.legal_moves():
            raise NotationError(f"{move} is not a legal move in {self.position.fen()}")
        before = self.position
        after = before.apply(move)
        self.moves.append(move)
        self.positions.append(after)
        self._seen[after.key] += 1
        self._legal = None
        if move.captures or not move.king:
            self.quiet_plies = 0
            if move.captures:
                # No earlier position can recur after a capture: forget them (saves memory).
                self._seen = Counter([after.key])
        else:
            self.quiet_plies += 1
        self._update_result()
        return move

    def declare(self, result: Result, reason: str) -> None:
        """End the game by decision rather than by rule (resignation, adjudication)."""
        self.result = result
        self.reason = reason

    def repetitions(self) -> int:
        """How many times the current position has occurred (same side to move)."""
        return self._seen[self.position.key]

    def _update_result(self) -> None:
        pos = self.position
        if not self.legal_moves():
            self.result = "white" if pos.black_to_move else "black"
            self.reason = "no_moves"
            return
        if self.rules.repetitions and self._seen[pos.key] >= self.rules.repetitions:
            self.result, self.reason = "draw", "repetition"
        elif self.rules.quiet_moves_each and self.quiet_plies >= 2 * self.rules.quiet_moves_each:
            self.result, self.reason = "draw", "quiet_moves"
