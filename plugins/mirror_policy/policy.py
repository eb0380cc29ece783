"""Naive emotion mirroring: show the user's own expression back, keep the difficulty.

This is the hand-written rule the paper argues against (a robot that only mirrors can reinforce
frustration: an angry user gets an angry face). It is here as an example of a policy plugin —
any package can register one in the ``emobot.policies`` entry-point group — and as a baseline
for off-policy evaluation. Options: ``difficulty`` (what DA to pair with the mirrored face).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from emobot import spaces
from emobot.plugin import PluginConfig


class MirrorConfig(PluginConfig):
    difficulty: Literal["harder", "easier", "constant"] = "constant"


class MirrorPolicy:
    """FD = the observed FE; DA fixed (constant by default); deterministic."""

    Config: ClassVar[type[PluginConfig]] = MirrorConfig

    def __init__(self, config: MirrorConfig, *, seed: int) -> None:
        self.cfg = config

    def act(self, state: int) -> tuple[int, float]:
        fe = spaces.state_components(state).fe
        return spaces.action_index(fe, self.cfg.difficulty), 1.0
