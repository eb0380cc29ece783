"""Every event and command that travels on the bus.

Facts (nouns: ``EdaSamples``, ``BoardObserved``) and commands (imperatives: ``ShowFace``,
``ArmMove``) are distinct frozen pydantic models. Each has a ``kind`` literal that
discriminates the :data:`AnyEvent` union used to (de)serialise recordings, ``t_ns`` from the
injected clock, the ``source`` that emitted it, an ``event_id`` unique within a run and an
optional ``cause_id`` naming the event it answers.

Camera frames carry their pixels as an in-memory ``numpy`` reference that is never written
to JSON unless raw-frame recording asks for it (``context={"raw_frames": True}``).
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Any, ClassVar, Literal, TypeAlias

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    TypeAdapter,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

FaceLabel: TypeAlias = Literal["angry", "happy", "neutral"]
GameSituation: TypeAlias = Literal["winning", "losing", "drawing"]
DifficultyChange: TypeAlias = Literal["harder", "easier", "constant"]
GameResult: TypeAlias = Literal["user_win", "robot_win", "draw", "aborted"]
Side: TypeAlias = Literal["user", "robot"]


class Event(BaseModel):
    """Base of every bus message."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: True for commands (exactly one executor each); facts leave it False.
    is_command: ClassVar[bool] = False

    kind: str
    t_ns: int = Field(description="clock time (virtual or monotonic) in nanoseconds")
    source: str = Field(description="emitting component, e.g. 'drivers.e4'")
    event_id: str = Field(description="unique within a run, e.g. 'drivers.e4#17'")
    cause_id: str | None = None


class Command(Event):
    """Base of requests addressed to one executor."""

    is_command: ClassVar[bool] = True


# --------------------------------------------------------------------------- sensors


class SamplePacket(Event):
    """Base of sensor packets: consecutive samples of one stream at its nominal rate.

    Devices deliver samples in packets (the E4's BLE notifications hold 6-11 samples, its
    streaming server a burst of lines), so one event carries one packet rather than one sample.
    Sample ``i`` was taken at ``t0_ns + i * 1e9 / rate_hz`` on the emobot clock; ``device_t0_s``
    is the device's own time of the first sample where the link gives one. ``seq`` is the
    device's packet counter where the link has one, and ``gap_before`` the number of samples
    known lost immediately before this packet (from a counter gap), so consumers can tell a
    gap from a flat signal.
    """

    t0_ns: int = Field(description="clock time of the first sample, in nanoseconds")
    rate_hz: float = Field(gt=0, le=10_000, description="nominal sampling rate")
    device_t0_s: float | None = None
    seq: int | None = Field(default=None, ge=0)
    gap_before: int = Field(default=0, ge=0)

    # NaN marks an invalid sample; write it as the JSON constant so that it reads back as NaN.
    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    def sample_times_ns(self) -> np.ndarray:
        """Clock time of every sample of this packet (int64 nanoseconds)."""
        n = len(self.columns()[0])
        step = 1e9 / self.rate_hz
        times: np.ndarray = self.t0_ns + np.rint(np.arange(n) * step).astype(np.int64)
        return times

    def sample_times_list(self) -> list[int]:
        """:meth:`sample_times_ns` as Python ints, without numpy (the same values: ``round``
        rounds half to even, as ``np.rint`` does); cheaper for a short packet."""
        step = 1e9 / self.rate_hz
        t0 = self.t0_ns
        return [t0 + round(i * step) for i in range(len(self.columns()[0]))]

    def columns(self) -> tuple[tuple[float, ...], ...]:
        """The packet's channels, each a tuple of one value per sample (overridden per stream)."""
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.columns()[0])


class EdaSamples(SamplePacket):
    """Skin conductance (electrodermal activity) in µS, 4 Hz on the E4; NaN marks invalid."""

    kind: Literal["eda_samples"] = "eda_samples"
    values_us: tuple[float, ...] = Field(min_length=1, max_length=4096)

    def columns(self) -> tuple[tuple[float, ...], ...]:
        return (self.values_us,)


class BvpSamples(SamplePacket):
    """Blood volume pulse (photoplethysmograph), 64 Hz on the E4."""

    kind: Literal["bvp_samples"] = "bvp_samples"
    values: tuple[float, ...] = Field(min_length=1, max_length=4096)

    def columns(self) -> tuple[tuple[float, ...], ...]:
        return (self.values,)


class AccSamples(SamplePacket):
    """Three-axis acceleration in g, 32 Hz on the E4 (raw unit 1/64 g); equal-length axes."""

    kind: Literal["acc_samples"] = "acc_samples"
    x_g: tuple[float, ...] = Field(min_length=1, max_length=4096)
    y_g: tuple[float, ...] = Field(min_length=1, max_length=4096)
    z_g: tuple[float, ...] = Field(min_length=1, max_length=4096)

    @model_validator(mode="after")
    def _same_length(self) -> AccSamples:
        if not len(self.x_g) == len(self.y_g) == len(self.z_g):
            raise ValueError("x_g, y_g and z_g must have the same length")
        return self

    def columns(self) -> tuple[tuple[float, ...], ...]:
        return (self.x_g, self.y_g, self.z_g)


class TempSamples(SamplePacket):
    """Skin temperature in °C, 4 Hz on the E4."""

    kind: Literal["temp_samples"] = "temp_samples"
    values_c: tuple[float, ...] = Field(min_length=1, max_length=4096)

    def columns(self) -> tuple[tuple[float, ...], ...]:
        return (self.values_c,)


#: largest frame side and base64 PNG accepted from a recording (8K video is 7680 wide)
_MAX_SIDE = 16_384
_MAX_IMAGE_B64 = 64 << 20


class Frame(Event):
    """One camera image. ``image`` is an in-memory reference, excluded from JSON by default.

    ``sim_expression`` is set only by the simulator's head camera: the simulated user's true
    expression, which the face interpreter's sim mode passes through a confusion matrix.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    kind: Literal["frame"] = "frame"
    camera: str = Field(description="logical camera name, e.g. 'head' or 'arm'")
    seq: int = Field(ge=0)
    width: int = Field(ge=0, le=_MAX_SIDE)
    height: int = Field(ge=0, le=_MAX_SIDE)
    encoding: Literal["bgr8", "mono8"] = "bgr8"
    sim_expression: FaceLabel | None = None
    image: np.ndarray | None = None

    @field_validator("image", mode="before")
    @classmethod
    def _decode_image(cls, value: Any, info: ValidationInfo) -> Any:
        """Pixels as written by raw-frame recording (``{"png_b64": ...}``) or an in-memory array.

        Every way the recorded value can be wrong is a validation error (a bad line of the
        recording), never a ``TypeError``/``cv2.error`` from the decoder. In-memory arrays come
        from our own drivers and pass as they are (the interpreters cope with odd ones).
        """
        if value is None or isinstance(value, np.ndarray):
            return value
        if not isinstance(value, dict) or set(value) != {"png_b64"}:
            raise ValueError('image must be {"png_b64": "<base64 PNG>"} or null')
        b64 = value["png_b64"]
        if not isinstance(b64, str) or len(b64) > _MAX_IMAGE_B64:
            raise ValueError(
                f"image.png_b64 must be a base64 string of at most {_MAX_IMAGE_B64} chars"
            )
        try:
            png = base64.b64decode(b64, validate=True)
        except (binascii.Error, ValueError) as err:
            raise ValueError(f"image.png_b64 is not valid base64: {err}") from None
        if not png.startswith(b"\x89PNG\r\n\x1a\n"):
            raise ValueError("image.png_b64 does not hold a PNG")
        import cv2

        try:
            image = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        except cv2.error as err:
            raise ValueError(f"image.png_b64: PNG cannot be decoded ({err.msg})") from None
        if image is None or image.ndim not in (2, 3) or image.size == 0:
            raise ValueError("image.png_b64: PNG cannot be decoded")
        size = (info.data.get("height"), info.data.get("width"))
        if image.shape[:2] != size:
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]}, the frame says {size[1]}x{size[0]}"
            )
        return image

    @model_serializer(mode="wrap")
    def _serialise(
        self, handler: SerializerFunctionWrapHandler, info: SerializationInfo
    ) -> dict[str, Any]:
        image = self.image
        # The array itself must never reach pydantic's JSON encoder.
        data: dict[str, Any] = handler(
            self if image is None else self.model_copy(update={"image": None}))
        raw = bool(info.context and info.context.get("raw_frames"))
        if raw and image is not None:
            import cv2

            ok, png = cv2.imencode(".png", image)
            data["image"] = {"png_b64": base64.b64encode(png.tobytes()).decode()} if ok else None
        else:
            data.pop("image", None)
        return data


# --------------------------------------------------------------------------- interpretation


class ScrPeak(Event):
    """One skin-conductance response: its peak time and onset-to-peak amplitude."""

    kind: Literal["scr_peak"] = "scr_peak"
    peak_t_ns: int
    onset_t_ns: int
    amplitude_us: float = Field(ge=0)


class ArousalState(Event):
    """SCR count over one window of EDA and whether physiological arousal is present."""

    kind: Literal["arousal_state"] = "arousal_state"
    window_start_ns: int
    window_end_ns: int
    n_scr: int = Field(ge=0)
    present: bool
    signal: Literal["ok", "no_signal", "stale", "short"] = "ok"


class FaceEmotion(Event):
    """Facial expression read from one head-camera frame (``label`` None: no face found)."""

    kind: Literal["face_emotion"] = "face_emotion"
    camera: str = "head"
    frame_seq: int = Field(ge=0)
    label: FaceLabel | None
    probs: tuple[float, float, float] | None = Field(
        default=None, description="angry, happy, neutral"
    )
    box: tuple[int, int, int, int] | None = Field(default=None, description="x, y, w, h")


class BoardObserved(Event):
    """A stable arm-camera reading of the 32 playable squares.

    ``pieces`` has one character per square 1..32: ``.`` empty, ``b``/``B`` black man/king,
    ``w``/``W`` white man/king.
    """

    kind: Literal["board_observed"] = "board_observed"
    pieces: str = Field(min_length=32, max_length=32, pattern=r"^[.bBwW]{32}$")
    confidence: tuple[float, ...] = Field(min_length=32, max_length=32)
    method: Literal["aruco", "chessboard", "yolo", "sim"] = "aruco"


class BoardVerdict(Event):
    """Game control's judgement of a stable board reading on the user's turn.

    Game control alone owns the rules: it matches ``pieces`` (the ``BoardObserved`` reading,
    the cause) against the legal moves of the confirmed position ``fen``:

    * ``legal`` — a legal user move leads to the reading (``move``; several moves can only do so
      when they end identically, e.g. a king's jumps around a ring, and the first is taken);
      ``UserMoved`` and ``GameStatus`` follow;
    * ``illegal`` — no legal move does: the session reports a ``board_mismatch``;
    * ``unchanged`` — the reading is the confirmed position.
    """

    kind: Literal["board_verdict"] = "board_verdict"
    game_id: int = Field(ge=0)
    verdict: Literal["legal", "illegal", "unchanged"]
    pieces: str = Field(min_length=32, max_length=32, pattern=r"^[.bBwW]{32}$")
    fen: str
    move: str | None = None


class UserMoved(Event):
    """A legal user move (standard notation, e.g. ``22x15``): from game control when a board
    reading is a legal move, or from another source (an operator) for game control to check."""

    kind: Literal["user_moved"] = "user_moved"
    game_id: int = Field(ge=0)
    move: str
    fen_before: str
    fen_after: str


class GameStatus(Event):
    """The game after every change: position, score and situation from the user's side."""

    kind: Literal["game_status"] = "game_status"
    game_id: int = Field(ge=0)
    fen: str
    turn: Side
    user_color: Literal["black", "white"]
    user_pieces: int = Field(ge=0)
    robot_pieces: int = Field(ge=0)
    score: float = Field(description="user pieces - robot pieces, kings weighted")
    situation: GameSituation
    level: int = Field(ge=0)
    ply: int = Field(ge=0)
    last_move: str | None = None
    last_mover: Side | None = None
    captured: int = Field(default=0, ge=0, description="pieces captured by last_move")
    over: bool = False
    result: GameResult | None = None
    reason: str | None = None


class SessionStarted(Event):
    """A subject's session begins; the recorder opens a new file."""

    kind: Literal["session_started"] = "session_started"
    subject: str = Field(description="pseudonym, never a real name")
    session_id: str
    seeds: dict[str, int] = Field(default_factory=dict)
    #: counters the session starts from (e.g. ``first_game_id``), so its recording replays alone
    ids: dict[str, int] = Field(default_factory=dict)


class SessionEnded(Event):
    """A subject's session is over (all games played, aborted or stopped)."""

    kind: Literal["session_ended"] = "session_ended"
    subject: str
    session_id: str
    reason: str = "completed"


class GameStarted(Event):
    """A new game (episode) begins."""

    kind: Literal["game_started"] = "game_started"
    game_id: int = Field(ge=0)
    subject: str
    user_color: Literal["black", "white"]
    robot_first: bool
    level: int = Field(ge=0)


# --------------------------------------------------------------------------- decisions


class StepStarted(Event):
    """A decision point: the observed MDP state at the start of a robot turn."""

    kind: Literal["step_started"] = "step_started"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    state: int = Field(ge=0, lt=18)
    gs: GameSituation
    fe: FaceLabel
    pa: Literal["absent", "present"]
    n_scr: int = Field(ge=0)
    level: int = Field(ge=0)
    terminal: bool = False
    flags: tuple[str, ...] = ()
    #: the affect belief after this step's evidence (emobot.belief: 6 probabilities,
    #: emotion × arousal); None in recordings made before the belief filter existed
    belief: tuple[float, ...] | None = Field(default=None, min_length=6, max_length=6)


class RobotAction(Event):
    """The policy's choice at a decision point."""

    kind: Literal["robot_action"] = "robot_action"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    state: int = Field(ge=0, lt=18)
    action: int = Field(ge=0, lt=9)
    fd: FaceLabel
    da: DifficultyChange
    behaviour_prob: float = Field(gt=0, le=1)
    policy: str
    #: who chose: the policy alone, or the operator in Wizard-of-Oz mode (who accepted the
    #: proposal, replaced it, or vetoed it for the safe neutral/constant action)
    chooser: Literal["policy", "operator_accept", "operator_override", "operator_veto"] = "policy"


class ActionProposed(Event):
    """Wizard-of-Oz mode: the policy's proposal at a decision point, awaiting the operator."""

    kind: Literal["action_proposed"] = "action_proposed"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    state: int = Field(ge=0, lt=18)
    action: int = Field(ge=0, lt=9)
    behaviour_prob: float = Field(gt=0, le=1)
    policy: str
    timeout_s: float = Field(gt=0)


class Transition(Event):
    """One completed (s, a, r, s') of the MDP, logged for offline RL (DESIGN §9)."""

    kind: Literal["transition"] = "transition"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    state: int = Field(ge=0, lt=18)
    action: int = Field(ge=0, lt=9)
    reward: float = Field(ge=-1, le=1)
    next_state: int = Field(ge=0, lt=18)
    terminal: bool
    behaviour_prob: float = Field(gt=0, le=1)
    level: int = Field(ge=0)
    game_score: int
    fe_score: int
    n_scr: int = Field(ge=0)
    flags: tuple[str, ...] = ()
    #: the affect beliefs at ``state`` and ``next_state`` (see ``StepStarted.belief``)
    belief: tuple[float, ...] | None = Field(default=None, min_length=6, max_length=6)
    next_belief: tuple[float, ...] | None = Field(default=None, min_length=6, max_length=6)


# --------------------------------------------------------------------------- health


class DriverStatus(Event):
    """Lifecycle and health of a driver (or the robot behind it)."""

    kind: Literal["driver_status"] = "driver_status"
    driver: str
    status: Literal["starting", "running", "degraded", "restarting", "stopped", "failed"]
    detail: str = ""
    attempt: int = Field(default=0, ge=0)
    battery: float | None = None


class Fault(Event):
    """Something went wrong that an operator or a handler must know about."""

    kind: Literal["fault"] = "fault"
    code: str = Field(description="machine-readable, e.g. 'board_mismatch', 'queue_full'")
    message: str
    severity: Literal["warning", "error", "critical"] = "error"
    component: str = ""


class QueueStats(BaseModel):
    """One bus subscription at the time of a :class:`BusStats` report."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    overflow: Literal["drop_oldest", "never"]
    maxsize: int = Field(ge=1)
    queued: int = Field(ge=0)
    delivered: int = Field(ge=0)
    drops: int = Field(ge=0, description="dropped (drop_oldest) or refused (never) since start")
    new_drops: int = Field(ge=0, description="of those, since the previous report")


class BusStats(Event):
    """Periodic bus health: events published and, per subscription, depth and losses."""

    kind: Literal["bus_stats"] = "bus_stats"
    published: int = Field(ge=0)
    queues: tuple[QueueStats, ...] = ()


class ArmStatus(Event):
    """Progress of an ``ArmMove`` plan, confirmed from the robot's state topics."""

    kind: Literal["arm_status"] = "arm_status"
    move: str
    step_index: int = Field(ge=-1, description="-1: the plan as a whole")
    phase: str = Field(description="e.g. 'ik', 'approach', 'grip', 'release', 'done'")
    ok: bool
    detail: str = ""


class ShownFace(Event):
    """The face the robot's display is showing now (confirmation of ``ShowFace``)."""

    kind: Literal["shown_face"] = "shown_face"
    face: FaceLabel
    message: str = ""


class ExternalMarker(Event):
    """A marker from another tool of the lab (an LSL marker stream), kept for the record."""

    kind: Literal["external_marker"] = "external_marker"
    stream: str = Field(max_length=200, description="the marker stream's name")
    value: str = Field(max_length=10_000)
    device_t_s: float | None = Field(default=None, description="the marker's LSL time stamp")


class SimLatentAffect(Event):
    """**Simulator ground truth**, never produced by a real driver: the simulated user's latent
    affect at a decision point (``drivers.sim``'s user model), so that on simulated data the
    belief filter (:mod:`emobot.belief`) can be scored against the state it estimates.

    ``p_emotion`` is the distribution the simulator draws the user's expressions from at that
    instant (angry, happy, neutral); ``emotion`` its most probable label; ``arousal`` the
    latent arousal a ∈ [0, 1] (the SCR rate interpolates calm → aroused by a) and ``aroused``
    ``a >= 0.5``.
    """

    kind: Literal["sim_latent_affect"] = "sim_latent_affect"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    valence: float = Field(ge=-1, le=1)
    arousal: float = Field(ge=0, le=1)
    p_emotion: tuple[float, float, float]
    emotion: FaceLabel
    aroused: bool


# --------------------------------------------------------------------------- commands


class ShowFace(Command):
    """Display a facial expression and a short message on the robot's screen."""

    kind: Literal["show_face"] = "show_face"
    face: FaceLabel
    message: str = Field(default="", max_length=120)


class SetDifficulty(Command):
    """Change the game's difficulty by one level (clamped by game control)."""

    kind: Literal["set_difficulty"] = "set_difficulty"
    change: DifficultyChange


class ArmStep(BaseModel):
    """One pick or place of an arm plan; ``square`` None with ``bin`` True means the bin."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    action: Literal["pick", "place"]
    square: int | None = Field(default=None, ge=1, le=32)
    bin: bool = False
    piece: Literal["man", "king"] = "man"


class ArmMove(Command):
    """Carry out the robot's checkers move as a pick/place plan over board squares."""

    kind: Literal["arm_move"] = "arm_move"
    game_id: int = Field(ge=0)
    move: str = Field(description="standard notation, e.g. '11-15' or '30x23x16'")
    path: tuple[int, ...] = Field(min_length=2)
    captures: tuple[int, ...] = ()
    crown: bool = False
    steps: tuple[ArmStep, ...] = Field(min_length=2)
    fen_after: str = ""


class Abort(Command):
    """Stop what is going on now (the game, or the whole session) and make actuators safe."""

    kind: Literal["abort"] = "abort"
    reason: str = ""
    scope: Literal["game", "session"] = "game"


class SessionControl(Command):
    """Operator control of the session: pause, resume, set the next subject's pseudonym (which
    starts their session), or acknowledge a board mismatch once the board was put right."""

    kind: Literal["session_control"] = "session_control"
    action: Literal["pause", "resume", "set_subject", "ack_board"]
    subject: str | None = None


class OperatorDecision(Command):
    """Wizard-of-Oz: the operator's answer to an ``ActionProposed`` (executor: the policy)."""

    kind: Literal["operator_decision"] = "operator_decision"
    subject: str
    game_id: int = Field(ge=0)
    step: int = Field(ge=0)
    decision: Literal["accept", "override", "veto"]
    action: int | None = Field(default=None, ge=0, lt=9, description="override: the action")
    operator: str = Field(default="", max_length=100)


class SetWizardMode(Command):
    """Switch Wizard-of-Oz mode on or off (executor: the policy handler)."""

    kind: Literal["set_wizard_mode"] = "set_wizard_mode"
    enabled: bool


class ConsoleAction(Event):
    """A control used on the operator console, recorded whether it was carried out or refused."""

    kind: Literal["console_action"] = "console_action"
    operator: str = Field(max_length=100)
    action: str = Field(max_length=100)
    detail: str = Field(default="", max_length=1000)
    accepted: bool


AnyEvent = Annotated[
    EdaSamples
    | BvpSamples
    | AccSamples
    | TempSamples
    | Frame
    | ScrPeak
    | ArousalState
    | FaceEmotion
    | BoardObserved
    | BoardVerdict
    | UserMoved
    | GameStatus
    | SessionStarted
    | SessionEnded
    | GameStarted
    | StepStarted
    | RobotAction
    | ActionProposed
    | Transition
    | DriverStatus
    | Fault
    | BusStats
    | ArmStatus
    | ShownFace
    | ExternalMarker
    | SimLatentAffect
    | ShowFace
    | SetDifficulty
    | ArmMove
    | Abort
    | SessionControl
    | OperatorDecision
    | SetWizardMode
    | ConsoleAction,
    Field(discriminator="kind"),
]

EVENT_ADAPTER: TypeAdapter[Any] = TypeAdapter(AnyEvent)

#: kind string -> model class, for every event in :data:`AnyEvent`.
EVENT_TYPES: dict[str, type[Event]] = {
    cls.model_fields["kind"].default: cls
    for cls in (
        EdaSamples, BvpSamples, AccSamples, TempSamples, Frame, ScrPeak, ArousalState,
        FaceEmotion, BoardObserved, BoardVerdict, UserMoved, GameStatus, SessionStarted,
        SessionEnded,
        GameStarted, StepStarted, RobotAction, ActionProposed, Transition, DriverStatus, Fault,
        BusStats, ArmStatus, ShownFace, ExternalMarker, SimLatentAffect, ShowFace, SetDifficulty,
        ArmMove, Abort,
        SessionControl, OperatorDecision, SetWizardMode, ConsoleAction,
    )
}  # fmt: skip


#: kinds of older emobot versions that this one no longer reads, and what replaced them
RETIRED_KINDS: dict[str, str] = {
    "eda_sample": "eda_samples", "bvp_sample": "bvp_samples", "acc_sample": "acc_samples",
    "temp_sample": "temp_samples",
}


def to_json(event: Event, *, raw_frames: bool = False) -> str:
    """One JSON line for ``event`` (frames without pixels unless ``raw_frames``)."""
    return event.model_dump_json(context={"raw_frames": raw_frames})


def from_json(line: str | bytes) -> Event:
    """Parse one JSON event; raises ``pydantic.ValidationError`` on anything malformed."""
    event: Event = EVENT_ADAPTER.validate_json(line)
    return event
