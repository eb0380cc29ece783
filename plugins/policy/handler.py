"""The policy handler: at each decision point, the policy's action as face and difficulty.

Consumes non-terminal ``StepStarted``; emits ``RobotAction`` (with the behaviour probability)
and the commands ``ShowFace`` (FD, with a short message) and ``SetDifficulty`` (DA). The policy
itself is a plugin of group ``emobot.policies``, loaded and validated with the handler's
config, before anything starts.

**Wizard-of-Oz mode** (``wizard = true``, or ``SetWizardMode`` from the operator console): at
each decision point the handler publishes the policy's proposal as ``ActionProposed`` and waits
up to ``wizard_timeout_s`` (wall-clock; virtual time stands still meanwhile, see
``Clock.hold``) for the operator's ``OperatorDecision``:

* ``accept`` → the proposal, ``chooser = "operator_accept"``, the policy's probability;
* ``override`` with an action → that action, ``chooser = "operator_override"``;
* ``veto`` → the safe neutral face at constant difficulty, ``chooser = "operator_veto"``;
* no answer in time → the proposal stands (``chooser = "policy"``).

An operator's own choice has no probability anyone logged: such steps carry behaviour
probability 1 and their ``chooser`` as a transition flag, so off-policy evaluation excludes them
and ``emobot dataset build --exclude-operator`` drops them.
"""

from __future__ import annotations

import asyncio
import functools
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, model_validator

from emobot import belief, spaces
from emobot.checks import Check, DoctorContext, check_file, check_onnx_model
from emobot.errors import PluginError, UserInputError
from emobot.events import (
    ActionProposed,
    Event,
    OperatorDecision,
    RobotAction,
    SetDifficulty,
    SetWizardMode,
    ShowFace,
    StepStarted,
)
from emobot.plugin import Component, Context, PluginConfig, Policy, load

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
    #: Wizard-of-Oz: the operator confirms, overrides or vetoes each action (console)
    wizard: bool = False
    wizard_timeout_s: float = Field(default=15.0, gt=0, le=600, allow_inf_nan=False)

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


class PolicyHandler(Component[PolicyHandlerConfig]):
    """Turns decision points into the robot's face and difficulty commands."""

    Config: ClassVar[type[PluginConfig]] = PolicyHandlerConfig
    consumes: ClassVar[tuple[type[Event], ...]] = (StepStarted,)
    emits: ClassVar[tuple[type[Event], ...]] = (
        RobotAction,
        ActionProposed,
        ShowFace,
        SetDifficulty,
    )

    @classmethod
    def doctor_checks(cls, doctor: DoctorContext) -> Sequence[Check]:
        """``policy model <where>``: the configured model file is there (and loads, if ONNX)."""
        cfg = doctor.config
        if not isinstance(cfg, PolicyHandlerConfig) or not cfg.model:
            return []
        path = Path(cfg.model).expanduser()
        fix = "export a policy (`emobot policy export ...`) or fix [policy] model"
        check = check_onnx_model if path.suffix == ".onnx" else check_file
        probe = functools.partial(check, path, fix)
        return [doctor.check("policy model", str(path), probe, device=False)]

    def __init__(self, config: PolicyHandlerConfig, ctx: Context) -> None:
        super().__init__(config, ctx)
        cfg = config
        self.cfg = cfg
        cls = load("emobot.policies", cfg.policy)
        self.policy: Policy = cls(cls.Config.model_validate(cfg.policy_options(cls)), seed=ctx.seed)
        #: ``state.encoding``: what a learned policy observes (see emobot.belief)
        self.encoding: str = ctx.run_info.get("state_encoding", "onehot")
        trained = getattr(self.policy, "encoding", None)
        if trained is not None and trained != self.encoding:
            raise UserInputError(
                f"policy {cfg.policy} ({cfg.model}) was trained on the {trained} encoding but "
                f"state.encoding is {self.encoding}: set [state] encoding = \"{trained}\""
            )
        self._act_obs: Callable[[Any], tuple[int, float]] | None = (
            getattr(self.policy, "act_observation", None) if self.encoding == "belief" else None
        )
        self.messages = {**DEFAULT_MESSAGES, **cfg.messages}
        self.wizard = cfg.wizard
        self._waiting: dict[tuple[str, int, int], asyncio.Future[OperatorDecision | None]] = {}

    async def run(self) -> None:
        """Listen for the operator's decisions and Wizard-of-Oz toggles (own subscription)."""
        sub = self.ctx.bus.subscribe(
            (OperatorDecision, SetWizardMode), maxsize=256, overflow="drop_oldest",
            name=f"{self.ctx.name}:operator",
        )
        async for event in sub:
            if isinstance(event, SetWizardMode):
                self.wizard = event.enabled
                self.ctx.log.info("policy.wizard", enabled=event.enabled)
            elif isinstance(event, OperatorDecision):
                fut = self._waiting.get((event.subject, event.game_id, event.step))
                if fut is not None and not fut.done():
                    fut.set_result(event)

    async def _ask_operator(
        self, step: StepStarted, action: int, prob: float
    ) -> OperatorDecision | None:
        loop = asyncio.get_running_loop()
        key = (step.subject, step.game_id, step.step)
        fut: asyncio.Future[OperatorDecision | None] = loop.create_future()
        self._waiting[key] = fut

        def expire() -> None:
            if not fut.done():
                fut.set_result(None)

        # A wall-clock timer: on the virtual clock, loop time stands still while we hold it.
        timer = threading.Timer(self.cfg.wizard_timeout_s, loop.call_soon_threadsafe, (expire,))
        timer.daemon = True
        with self.ctx.clock.hold():
            self.ctx.emit(ActionProposed, subject=step.subject, game_id=step.game_id,
                          step=step.step, state=step.state, action=action, behaviour_prob=prob,
                          policy=self.cfg.policy, timeout_s=self.cfg.wizard_timeout_s,
                          cause_id=step.event_id)
            timer.start()
            try:
                return await fut
            finally:
                timer.cancel()
                self._waiting.pop(key, None)

    def _act(self, step: StepStarted) -> tuple[int, float]:
        """The policy's action on the configured observation (one-hot state or belief)."""
        if self._act_obs is None:
            return self.policy.act(step.state)
        b = step.belief
        if b is None:  # a replayed recording from before the filter: nothing is known
            b = (1.0 / belief.N_LATENT,) * belief.N_LATENT
        return self._act_obs(belief.observation(spaces.GS.index(step.gs), b))

    async def handle(self, event: Event) -> None:
        if not isinstance(event, StepStarted) or event.terminal:
            return
        action, prob = self._act(event)
        chooser = "policy"
        if self.wizard:
            decision = await self._ask_operator(event, action, prob)
            if decision is not None and decision.decision == "accept":
                chooser = "operator_accept"
            elif (
                decision is not None
                and decision.decision == "override"
                and decision.action is not None
            ):
                action, prob, chooser = decision.action, 1.0, "operator_override"
            elif decision is not None and decision.decision == "veto":
                action, prob, chooser = (
                    spaces.action_index("neutral", "constant"),
                    1.0,
                    "operator_veto",
                )
        fd, da = spaces.action_components(action)
        act = self.ctx.emit(RobotAction, subject=event.subject, game_id=event.game_id,
                            step=event.step, state=event.state, action=action, fd=fd, da=da,
                            behaviour_prob=prob, policy=self.cfg.policy, chooser=chooser,
                            cause_id=event.event_id)
        self.ctx.emit(ShowFace, face=fd, message=self.messages.get(fd, ""), cause_id=act.event_id)
        self.ctx.emit(SetDifficulty, change=da, cause_id=act.event_id)
