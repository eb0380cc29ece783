"""Every handler (and the simulator) loaded by entry point passes the conformance suite."""

import pytest

from emobot.plugin import load
from emobot.testing.conformance import check_component

HANDLERS = {
    "eda_arousal": {},
    "facial_emotion": {"mode": "sim"},
    "board_state": {},
    "session": {},
    "policy": {"policy": "random"},
    "game": {},
}


@pytest.mark.parametrize("name", sorted(HANDLERS))
async def test_handler_conformance(name):
    cls = load("emobot.handlers", name)
    await check_component(cls, HANDLERS[name])


async def test_simulator_conformance():
    cls = load("emobot.drivers", "sim")
    await check_component(cls, {"subjects": 1}, run_for_s=0.2)


def test_every_declared_plugin_imports():
    from importlib.metadata import entry_points

    for group in ("emobot.drivers", "emobot.handlers", "emobot.policies"):
        for ep in entry_points(group=group):
            cls = ep.load()
            assert hasattr(cls, "Config"), f"{group}:{ep.name}"
