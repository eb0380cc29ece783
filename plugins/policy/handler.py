"""The policy handler: at each decision point, the policy's action as face and difficulty.

Consumes non-terminal ``StepStarted``; emits ``RobotAction`` (with the behaviour probability)
and the commands ``ShowFace`` (FD, with a short message) and ``SetDifficulty`` (DA). The policy
itself is a plugin of group ``emobot.policies``, loaded and validated with the handler's
config, before anything starts.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field, model_validator

from emobot import spaces
from emobot.events import Event, RobotAction, SetDifficulty, ShowFace, StepStarted
from emobot.errors import PluginError
from emobot.plugin import Component, Context, PluginConfig, load

DEFAULT_MESSAGES = {
    "happy": "Good game! Your move.",
    "angry": "Hmm. Watch out!",
    "neutral": "Your move.",
}


class PolicyHandlerConfig(PluginConfig):
    #: entry-point name in ``emobot.policies`` (random, table, onnx, mirror, ...)
    policy: str = "random"
    #: path of the Q table (JSON) or ONNX model, for the policies that need one
    model: str | None = None
    epsilon: float = Field(default=0.0, ge=0.0, le=1.0)
    messages: dict[str, str] = Field(default_factory=lambda: dict(DEFAULT_MESSAGES))

    @model_validator(mode="after")
    def _check_policy(self) -> PolicyHandlerConfig:
        try:
            cls = load("emobot.policies", self.policy)
        except PluginError as err:
            raise ValueError(str(err)) from None
        cls.Config.model_validate(self.policy_options(cls))
        unknown = set(self.messages) - set(spaces.FD)
        if unknown:
            raise ValueError(f"messages: unknown faces {sorted(unknown)}")
        return self

    def policy_options(self, cls: Any) -> dict[str, Any]:
        fields = cls.Config.model_fields
        opts: dict[str, Any] = {}
        if "model" in fields and self.model is not None:
            opts["model"] = self.model
        if "epsilon" in fields:
            opts["epsilon"] = self.epsilon
        return opts


class PolicyHandler(Component):
    """Turns decision points into the robot's face and difficulty commands."""

    Config: ClassVar[type[PluginConfig]] = PolicyHandlerConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (StepStarted,)
    emits: ClassVar[tuple[type[Event], ...]] = (RobotAction, ShowFace, SetDifficulty)

    def __init__(self, config: PluginConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        cfg: PolicyHandlerConfig = config  # type: ignore[assignment]
        self.cfg = cfg
        cls = load("emobot.policies", cfg.policy)
        self.policy = cls(cls.Config.model_validate(cfg.policy_options(cls)), seed=ctx.seed)
        self.messages = {**DEFAULT_MESSAGES, **cfg.messages}

    async def handle(self, event: Event) -> None:
        if not isinstance(event, StepStarted) or event.terminal:
            return
        action, prob = self.policy.act(event.state)
        fd, da = spaces.action_components(action)
        act = self.ctx.emit(RobotAction, subject=event.subject, game_id=event.game_id,
                            step=event.step, state=event.state, action=action, fd=fd, da=da,
                            behaviour_prob=prob, policy=self.cfg.policy, cause_id=event.event_id)
        self.ctx.emit(ShowFace, face=fd, message=self.messages.get(fd, ""), cause_id=act.event_id)
        self.ctx.emit(SetDifficulty, change=da, cause_id=act.event_id)
