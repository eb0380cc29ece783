"""The operator console: a page served by the daemon itself, live over a websocket.

Enabled by a ``[console]`` section (or ``emobot run --console [HOST:]PORT``); bound to
127.0.0.1 by default. It is an ``interface`` on the bus like any handler: it consumes what an
operator must see (:mod:`plugins.console.state` folds it into sections) and emits only the
commands an operator may give:

* ``SessionControl`` — start a session for a subject pseudonym (validated), pause, resume,
  acknowledge a board mismatch once the board was put right;
* ``Abort`` — end the game, end the session, or abort (the robot's safe stop);
* ``SetWizardMode`` and ``OperatorDecision`` — Wizard-of-Oz: accept, override or veto the
  policy's proposal (``ActionProposed``) before its timeout;
* ``ConsoleAction`` — every control used, carried out or refused, for the record.

Security: every request needs the console token — ``token`` in the config, or a random one
printed at start — as ``?token=`` (the page then keeps it in an HttpOnly cookie) or
``Authorization: Bearer``. Without it the page, the websocket and the API answer 401. The first
page connected holds control; any other page is a read-only view (it becomes the controller
when the first one leaves). Camera pixels of the participant's face are sent only with
``show_face_camera = true`` and are never stored by the console.

Server: aiohttp — it runs inside emobot's own event loop (``AppRunner`` + ``TCPSite``), so the
console shares the bus without a thread or a second process, and it brings websockets and
static files in one well-kept dependency (starlette would need uvicorn as a separate server).
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import re
import secrets
import sys
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, ClassVar

from pydantic import Field

from emobot.events import (
    Abort,
    ActionProposed,
    ArousalState,
    BoardObserved,
    ConsoleAction,
    DriverStatus,
    EdaSamples,
    Event,
    FaceEmotion,
    Fault,
    Frame,
    GameStarted,
    GameStatus,
    OperatorDecision,
    RobotAction,
    ScrPeak,
    SessionControl,
    SessionEnded,
    SessionStarted,
    SetWizardMode,
    ShownFace,
    StepStarted,
    Transition,
)
from emobot.plugin import Component, Context, PluginConfig
from plugins.console.state import ConsoleState

PSEUDONYM = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
COOKIE = "emobot_console"
_STATIC = ("index.html", "console.js", "console.css")


class ConsoleConfig(PluginConfig):
    """``[console]``."""

    host: str = Field(default="127.0.0.1", min_length=1, max_length=255)
    port: int = Field(default=8080, ge=0, le=65535, description="0: any free port")
    token: str | None = Field(
        default=None, min_length=16, max_length=200, description="default: a random one per start"
    )
    show_face_camera: bool = False
    eda_minutes: float = Field(default=5.0, gt=0, le=60, allow_inf_nan=False)
    camera_fps: float = Field(default=2.0, gt=0, le=30, allow_inf_nan=False)


@dataclass(eq=False)
class _Client:
    ws: Any
    operator: str
    role: str  # "control" | "view"
    queue: asyncio.Queue[list[dict[str, Any]]] = field(default_factory=lambda: asyncio.Queue(256))


class Console(Component[ConsoleConfig]):
    """Serves the operator console and turns its controls into commands."""

    Config: ClassVar[type[PluginConfig]] = ConsoleConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (
        SessionStarted, SessionEnded, GameStarted, GameStatus, BoardObserved, ShownFace,
        FaceEmotion, ArousalState, EdaSamples, ScrPeak, StepStarted, ActionProposed,
        RobotAction, Transition, DriverStatus, Fault, Frame,
    )
    emits: ClassVar[tuple[type[Event], ...]] = (
        SessionControl, Abort, SetWizardMode, OperatorDecision, ConsoleAction,
    )
    queue_size = 8192
    # Outlives sessions: one server/outlet set for the daemon's whole life.
    session_scoped = False
    #: camera pixels are optional here (only with show_face_camera): replay keeps the console
    needs_pixels: ClassVar[bool] = False
    # What the page shows is a view: under overload the oldest sensor packet is the thing to lose.
    overflow = "drop_oldest"

    def __init__(self, config: ConsoleConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        assert isinstance(config, ConsoleConfig)
        self.cfg = config
        self.token = config.token or secrets.token_urlsafe(18)
        self.state = ConsoleState(eda_minutes=config.eda_minutes)
        self.clients: list[_Client] = []
        self.wizard = False
        self.url: str | None = None
        self.port: int | None = None
        self._started = asyncio.Event()
        self._n_operators = 0
        self._last_frame_ns = 0

    # ------------------------------------------------------------------ bus side

    async def handle(self, event: Event) -> None:
        if isinstance(event, Frame):
            self._camera(event)
            return
        msgs = self.state.apply(event)
        if isinstance(event, ActionProposed):
            self.wizard = True
        if msgs:
            self._broadcast(msgs)

    def _camera(self, frame: Frame) -> None:
        if not self.cfg.show_face_camera or frame.camera != "head" or frame.image is None:
            return
        if frame.t_ns - self._last_frame_ns < 1e9 / self.cfg.camera_fps:
            return
        self._last_frame_ns = frame.t_ns
        import cv2

        ok, jpg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 70])
        if ok:
            data = "data:image/jpeg;base64," + base64.b64encode(jpg.tobytes()).decode()
            self._broadcast([{"type": "patch", "section": "face_camera", "value": data}])

    def _broadcast(self, msgs: list[dict[str, Any]]) -> None:
        for c in self.clients:
            try:
                c.queue.put_nowait(msgs)
            except asyncio.QueueFull:  # a stalled page: it resynchronises from a snapshot
                self._drain(c.queue)
                c.queue.put_nowait([{"type": "snapshot", "state": self.state.snapshot()}])

    @staticmethod
    def _drain(q: asyncio.Queue[Any]) -> None:
        while not q.empty():
            q.get_nowait()

    # ------------------------------------------------------------------ server side

    async def run(self) -> None:
        from aiohttp import web

        app = web.Application(client_max_size=64 * 1024)
        app.router.add_get("/", self._page)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/state", self._api_state)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, self.cfg.host, self.cfg.port)
        await site.start()
        try:
            addresses = runner.addresses  # the bound sockets' names (port 0: the one chosen)
            self.port = int(addresses[0][1]) if addresses else self.cfg.port
            host = self.cfg.host if ":" not in self.cfg.host else f"[{self.cfg.host}]"
            self.url = f"http://{host}:{self.port}/?token={self.token}"
            self.ctx.log.info("console.listening", url=f"http://{host}:{self.port}/")
            print(f"emobot console: {self.url}", file=sys.stderr, flush=True)
            self._started.set()
            await asyncio.Event().wait()
        finally:
            for c in list(self.clients):
                await c.ws.close()
            await runner.cleanup()

    async def started(self) -> str:
        """Wait until the server listens; returns the page's URL with the token."""
        await self._started.wait()
        assert self.url is not None
        return self.url

    def _authorised(self, request: Any) -> bool:
        given = request.query.get("token") or request.cookies.get(COOKIE) or ""
        auth = request.headers.get("Authorization", "")
        if not given and auth.startswith("Bearer "):
            given = auth[7:]
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _refuse(self) -> Any:
        from aiohttp import web

        return web.Response(
            status=401, text="emobot console: the console token is required (?token=...)\n"
        )

    async def _page(self, request: Any) -> Any:
        from aiohttp import web

        if not self._authorised(request):
            return self._refuse()
        html = resources.files("plugins.console").joinpath("static/index.html").read_text()
        resp = web.Response(text=html, content_type="text/html")
        resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict")
        resp.headers["Cache-Control"] = "no-store"
        return resp

    async def _static(self, request: Any) -> Any:
        from aiohttp import web

        if not self._authorised(request):
            return self._refuse()
        name = request.match_info["name"]
        if name not in _STATIC:
            raise web.HTTPNotFound()
        text = resources.files("plugins.console").joinpath(f"static/{name}").read_text()
        ctype = {"js": "application/javascript", "css": "text/css"}.get(
            name.rsplit(".", 1)[-1], "text/html"
        )
        return web.Response(text=text, content_type=ctype)

    async def _api_state(self, request: Any) -> Any:
        from aiohttp import web

        if not self._authorised(request):
            return self._refuse()
        return web.json_response({"wizard": self.wizard, "state": self.state.snapshot()})

    async def _ws(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        if not self._authorised(request):
            return self._refuse()
        ws = web.WebSocketResponse(heartbeat=None, max_msg_size=16 * 1024)
        await ws.prepare(request)
        self._n_operators += 1
        role = "view" if any(c.role == "control" for c in self.clients) else "control"
        client = _Client(ws, f"operator{self._n_operators}", role)
        self.clients.append(client)
        await ws.send_json([{"type": "hello", "role": role, "operator": client.operator,
                             "wizard": self.wizard, "state": self.state.snapshot()}])
        sender = asyncio.create_task(self._sender(client), name=f"console:{client.operator}")
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    reply = self._control(client, msg.data)
                    await ws.send_json([reply])
        finally:
            sender.cancel()
            self.clients.remove(client)
            if (
                role == "control"
                and self.clients
                and not any(c.role == "control" for c in self.clients)
            ):
                nxt = self.clients[0]
                nxt.role = "control"
                nxt.queue.put_nowait([{"type": "role", "role": "control"}])
        return ws

    async def _sender(self, client: _Client) -> None:
        while True:
            batch = await client.queue.get()
            while not client.queue.empty():  # coalesce whatever piled up into one frame
                batch = batch + client.queue.get_nowait()
            await client.ws.send_json(batch)

    # ------------------------------------------------------------------ controls

    def _control(self, client: _Client, text: str) -> dict[str, Any]:
        import json

        try:
            msg = json.loads(text) if len(text) < 4096 else None
        except ValueError:
            msg = None
        if not isinstance(msg, dict) or msg.get("type") != "control":
            return self._refused(client, "?", "not a control message")
        action = str(msg.get("action", ""))[:40]
        if client.role != "control":
            return self._refused(client, action, "this page is a read-only view")
        try:
            detail = self._execute(client, action, msg)
        except ValueError as err:
            return self._refused(client, action, str(err))
        self.ctx.emit(ConsoleAction, operator=client.operator, action=action, detail=detail,
                      accepted=True)
        return {"type": "ack", "action": action, "ok": True, "detail": detail}

    def _refused(self, client: _Client, action: str, why: str) -> dict[str, Any]:
        self.ctx.emit(ConsoleAction, operator=client.operator, action=action or "?",
                      detail=why, accepted=False)
        return {"type": "ack", "action": action, "ok": False, "detail": why}

    def _execute(self, client: _Client, action: str, msg: dict[str, Any]) -> str:
        emit = self.ctx.emit
        if action == "start":
            subject = str(msg.get("subject", ""))
            if not PSEUDONYM.match(subject):
                raise ValueError(
                    "a pseudonym is a letter then up to 31 letters, digits, '-' or '_' "
                    "(never a real name)"
                )
            if (self.state.sections["session"] or {}).get("ended", "") is None:
                raise ValueError("a session is running: end it first")
            emit(SessionControl, action="set_subject", subject=subject)
            return subject
        if action in ("pause", "resume", "ack_board"):
            emit(SessionControl, action=action)
            return ""
        if action in ("end_game", "end_session", "abort"):
            scope = "game" if action == "end_game" else "session"
            reason = {
                "end_game": "operator ended the game",
                "end_session": "operator ended the session",
                "abort": "operator abort",
            }[action]
            emit(Abort, scope=scope, reason=reason)
            return reason
        if action == "wizard":
            self.wizard = bool(msg.get("enabled"))
            emit(SetWizardMode, enabled=self.wizard)
            self._broadcast([{"type": "wizard", "enabled": self.wizard}])
            return "on" if self.wizard else "off"
        if action == "decide":
            prop = self.state.sections["proposal"]
            if not prop:
                raise ValueError("no proposal is waiting for a decision")
            decision = msg.get("decision")
            if decision not in ("accept", "override", "veto"):
                raise ValueError("decision must be accept, override or veto")
            act = msg.get("override")
            if decision == "override":
                if not isinstance(act, int) or isinstance(act, bool) or not 0 <= act < 9:
                    raise ValueError("override needs an action 0..8")
            else:
                act = None
            emit(OperatorDecision, subject=prop["subject"], game_id=prop["game_id"],
                 step=prop["step"], decision=decision, action=act, operator=client.operator)
            return f"{decision} {act if act is not None else ''}".strip()
        raise ValueError(f"unknown control {action!r}")
