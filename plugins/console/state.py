"""What the operator console shows, folded from bus events into JSON-ready sections.

:class:`ConsoleState` is pure (no I/O): :meth:`ConsoleState.apply` takes one event and returns
the messages that bring a page up to date (``{"type": "patch", "section": ..., "value": ...}``
for sections that are replaced, ``eda``/``scr``/``step``/``fault`` for appended rows), and
:meth:`ConsoleState.snapshot` the whole picture for a page that connects. Lists are bounded:
the EDA trace keeps ``eda_minutes``, the step log and faults their last rows.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from emobot import spaces
from emobot.checkers import parse_fen
from emobot.events import (
    ActionProposed,
    ArousalState,
    BoardObserved,
    DriverStatus,
    EdaSamples,
    Event,
    FaceEmotion,
    Fault,
    GameStarted,
    GameStatus,
    RobotAction,
    ScrPeak,
    SessionEnded,
    SessionStarted,
    ShownFace,
    StepStarted,
    Transition,
)

Message = dict[str, Any]
MAX_STEPS = 500
MAX_FAULTS = 100


def _pieces_of(fen: str) -> str | None:
    try:
        return parse_fen(fen).pieces()
    except Exception:  # a position the console cannot draw is shown as unknown
        return None


class ConsoleState:
    """The console's picture of the session, updated event by event."""

    def __init__(self, *, eda_minutes: float = 5.0) -> None:
        self.eda_window_s = eda_minutes * 60.0
        self.sections: dict[str, Any] = {
            "session": None, "game": None, "reading": None, "face_shown": None,
            "emotion": None, "arousal": None, "proposal": None, "mismatch": None,
            "drivers": {},
        }
        self.eda: deque[tuple[float, float]] = deque()
        self.scr: deque[tuple[float, float]] = deque()
        self.steps: deque[dict[str, Any]] = deque(maxlen=MAX_STEPS)
        self.faults: deque[dict[str, Any]] = deque(maxlen=MAX_FAULTS)
        self._pending_step: dict[tuple[int, int], dict[str, Any]] = {}
        self.now_s = 0.0

    # ------------------------------------------------------------------ queries

    def snapshot(self) -> dict[str, Any]:
        return {
            **self.sections,
            "eda": [list(p) for p in self.eda],
            "scr": [list(p) for p in self.scr],
            "steps": list(self.steps),
            "faults": list(self.faults),
            "now_s": self.now_s,
            "eda_window_s": self.eda_window_s,
        }

    # ------------------------------------------------------------------ updates

    def _patch(self, section: str, value: Any) -> Message:
        self.sections[section] = value
        return {"type": "patch", "section": section, "value": value}

    def _trim(self) -> None:
        cutoff = self.now_s - self.eda_window_s
        while self.eda and self.eda[0][0] < cutoff:
            self.eda.popleft()
        while self.scr and self.scr[0][0] < cutoff:
            self.scr.popleft()

    def apply(self, event: Event) -> list[Message]:
        """The messages that bring a page up to date with ``event`` (may be none)."""
        self.now_s = max(self.now_s, event.t_ns / 1e9)
        out: list[Message] = []
        match event:
            case SessionStarted(subject=subject, session_id=sid, t_ns=t):
                self.steps.clear()
                out.append(self._patch("session", {"subject": subject, "session_id": sid,
                                                   "started_s": t / 1e9, "ended": None}))
                out.append(self._patch("game", None))
                out.append({"type": "reset_steps"})
            case SessionEnded(reason=reason):
                sess = dict(self.sections["session"] or {})
                sess["ended"] = reason
                out.append(self._patch("session", sess))
                out.append(self._patch("proposal", None))
            case GameStarted(game_id=g, level=level, user_color=color, robot_first=rf):
                out.append(self._patch("game", {"game_id": g, "level": level, "user_color": color,
                                                "robot_first": rf, "ply": 0, "pieces": None,
                                                "last_move": None, "over": False}))
            case GameStatus():
                out.append(self._patch("game", self._game(event)))
                if event.last_mover == "user":
                    out.append(self._patch("mismatch", None))
            case BoardObserved(pieces=pieces, confidence=conf, method=method, t_ns=t):
                out.append(self._patch("reading", {
                    "pieces": pieces, "confidence": [round(c, 3) for c in conf],
                    "method": method, "t_s": t / 1e9,
                }))
            case ShownFace(face=face, message=msg):
                out.append(self._patch("face_shown", {"face": face, "message": msg}))
            case FaceEmotion(label=label, probs=probs, t_ns=t):
                if label is not None:
                    out.append(self._patch("emotion", {
                        "label": label, "probs": list(probs) if probs else None, "t_s": t / 1e9,
                    }))
            case ArousalState(present=present, n_scr=n, signal=signal):
                out.append(self._patch("arousal", {"present": present, "n_scr": n,
                                                   "signal": signal, "stale": signal != "ok"}))
            case EdaSamples():
                pts = [
                    (round(int(t) / 1e9, 3), round(v, 4))
                    for t, v in zip(event.sample_times_ns(), event.values_us, strict=True)
                    if math.isfinite(v)
                ]
                self.eda.extend(pts)
                self._trim()
                if pts:
                    out.append({"type": "eda", "points": [list(p) for p in pts]})
            case ScrPeak(peak_t_ns=t, amplitude_us=amp):
                peak = (round(t / 1e9, 3), round(amp, 4))
                self.scr.append(peak)
                out.append({"type": "scr", "peak": list(peak)})
            case StepStarted():
                gs, fe, pa = spaces.state_components(event.state)
                new_row: dict[str, Any] = {
                    "game": event.game_id, "step": event.step, "state": event.state,
                    "gs": gs, "fe": fe, "pa": pa, "n_scr": event.n_scr, "level": event.level,
                    "terminal": event.terminal, "flags": list(event.flags),
                    "action": None, "reward": None, "chooser": None, "t_s": event.t_ns / 1e9}
                self._pending_step[(event.game_id, event.step)] = new_row
                out.append({"type": "step", "row": new_row})
            case ActionProposed():
                # A proposal means Wizard-of-Oz is on, whoever switched it on (config or page).
                out.append({"type": "wizard", "enabled": True})
                fd, da = spaces.action_components(event.action)
                out.append(self._patch("proposal", {
                    "subject": event.subject, "game_id": event.game_id, "step": event.step,
                    "state": event.state, "action": event.action, "fd": fd, "da": da,
                    "behaviour_prob": event.behaviour_prob, "policy": event.policy,
                    "timeout_s": event.timeout_s,
                }))
            case RobotAction():
                row = self._pending_step.get((event.game_id, event.step))
                if row is not None:
                    row.update(action=event.action, fd=event.fd, da=event.da, chooser=event.chooser)
                    out.append({"type": "step", "row": row})
                prop = self.sections["proposal"]
                if prop and (prop["game_id"], prop["step"]) == (event.game_id, event.step):
                    out.append(self._patch("proposal", None))
            case Transition():
                row = self._pending_step.pop((event.game_id, event.step), None)
                if row is not None:
                    row.update(reward=round(event.reward, 4))
                    out.append({"type": "step", "row": row})
            case DriverStatus(driver=name, status=status, detail=detail):
                drivers = dict(self.sections["drivers"])
                drivers[name] = {"status": status, "detail": detail[:200]}
                out.append(self._patch("drivers", drivers))
            case Fault(code=code, message=msg, severity=sev, component=comp, t_ns=t):
                row = {"code": code, "message": msg[:300], "severity": sev, "component": comp,
                       "t_s": t / 1e9}
                self.faults.append(row)
                out.append({"type": "fault", "row": row})
                if code == "board_mismatch":
                    out.append(self._patch("mismatch", {"message": msg[:300], "t_s": t / 1e9}))
        for m in out:
            if m["type"] == "step":
                self._upsert_step(m["row"])
        return out

    def _upsert_step(self, row: dict[str, Any]) -> None:
        for i in range(len(self.steps) - 1, max(-1, len(self.steps) - 4), -1):
            old = self.steps[i]
            if (old["game"], old["step"]) == (row["game"], row["step"]):
                self.steps[i] = row
                return
        self.steps.append(row)

    def _game(self, st: GameStatus) -> dict[str, Any]:
        prev = self.sections["game"] or {}
        return {
            "game_id": st.game_id, "fen": st.fen, "pieces": _pieces_of(st.fen), "turn": st.turn,
            "user_color": st.user_color, "user_pieces": st.user_pieces,
            "robot_pieces": st.robot_pieces, "score": st.score, "situation": st.situation,
            "level": st.level, "ply": st.ply, "last_move": st.last_move,
            "last_mover": st.last_mover, "over": st.over, "result": st.result,
            "robot_first": prev.get("robot_first"),
        }
