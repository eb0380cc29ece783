"""Events are frozen, strict, and survive a JSON round trip through the union."""

import numpy as np
import pytest
from pydantic import ValidationError

from emobot import events as ev


def _base(**kw):
    return {"t_ns": 5, "source": "test", "event_id": "test#1", **kw}


def test_every_kind_is_in_the_union_exactly_once():
    kinds = [cls.model_fields["kind"].default for cls in ev.EVENT_TYPES.values()]
    assert len(kinds) == len(set(kinds))
    for kind, cls in ev.EVENT_TYPES.items():
        assert cls.model_config["frozen"] is True
        assert cls.model_config["extra"] == "forbid"
        assert kind == cls.model_fields["kind"].default


def test_commands_and_facts_are_distinct():
    assert ev.ShowFace.is_command and ev.ArmMove.is_command and ev.SetDifficulty.is_command
    assert not ev.EdaSamples.is_command and not ev.Transition.is_command


def test_round_trip_keeps_type_and_fields():
    e = ev.Transition(**_base(), subject="S01", game_id=0, step=3, state=4, action=5, reward=0.5,
                      next_state=6, terminal=False, behaviour_prob=1 / 9, level=3, game_score=1,
                      fe_score=0, n_scr=2, flags=("stale_eda",))
    back = ev.from_json(ev.to_json(e))
    assert type(back) is ev.Transition and back == e


def test_frozen_and_extra_forbidden():
    e = ev.EdaSamples(**_base(), t0_ns=1, rate_hz=4.0, values_us=(1.0,))
    with pytest.raises(ValidationError):
        e.values_us = (2.0,)  # type: ignore[misc]
    with pytest.raises(ValidationError):
        ev.EdaSamples(**_base(), t0_ns=1, rate_hz=4.0, values_us=(1.0,), unexpected=1)
    with pytest.raises(ValidationError):
        ev.from_json('{"kind": "no_such_kind", "t_ns": 1, "source": "x", "event_id": "x"}')


def test_frames_carry_pixels_in_memory_only_unless_asked():
    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    f = ev.Frame(**_base(), camera="arm", seq=1, width=5, height=4, image=img)
    plain = ev.to_json(f)
    assert "image" not in plain and "png" not in plain
    assert ev.from_json(plain).image is None
    raw = ev.from_json(ev.to_json(f, raw_frames=True))
    assert np.array_equal(raw.image, img)


def test_board_observed_validates_the_pieces_string():
    with pytest.raises(ValidationError):
        ev.BoardObserved(**_base(), pieces="x" * 32, confidence=(1.0,) * 32)
    ok = ev.BoardObserved(**_base(), pieces="b" * 12 + "." * 8 + "w" * 12, confidence=(1.0,) * 32)
    assert ev.from_json(ev.to_json(ok)) == ok


def test_sample_packets_round_trip_with_nan_and_give_sample_times() -> None:
    """A packet of samples survives JSON (NaN included) and spaces its samples by the rate."""
    import math

    from emobot.events import EdaSamples, from_json, to_json

    eda = EdaSamples(
        t_ns=5, source="drivers.e4", event_id="drivers.e4#1", t0_ns=1_000, rate_hz=4,
        values_us=(0.5, float("nan"), 0.7), seq=3, gap_before=6,
    )
    back = from_json(to_json(eda))
    assert isinstance(back, EdaSamples)
    assert back.values_us[0] == 0.5 and math.isnan(back.values_us[1])
    assert back.sample_times_ns().tolist() == [1_000, 250_001_000, 500_001_000]
    assert len(back) == 3 and back.gap_before == 6


def test_sample_times_list_equals_the_numpy_times() -> None:
    """The pure-Python sample times are numpy's, value for value, at the E4's rates and odd
    ones (ties in the rounding included: 1e9 / 3 * 3 is not an integer)."""
    import numpy as np

    from emobot.events import AccSamples, BvpSamples, EdaSamples

    rng = np.random.default_rng(15)
    for rate in (4.0, 32.0, 64.0, 3.0, 7.0, 1000.0, 0.5, 44.1, 9999.0):
        for _ in range(20):
            n = int(rng.integers(1, 700))
            t0 = int(rng.integers(0, 10**13))
            values = tuple(float(v) for v in rng.normal(size=n))
            for packet in (
                EdaSamples(t_ns=0, source="s", event_id="s#1", t0_ns=t0, rate_hz=rate,
                           values_us=values),
                BvpSamples(t_ns=0, source="s", event_id="s#1", t0_ns=t0, rate_hz=rate,
                           values=values),
                AccSamples(t_ns=0, source="s", event_id="s#1", t0_ns=t0, rate_hz=rate,
                           x_g=values, y_g=values, z_g=values),
            ):
                assert packet.sample_times_list() == packet.sample_times_ns().tolist()


def test_acc_packet_axes_must_have_equal_length() -> None:
    import pydantic

    from emobot.events import AccSamples

    with pytest.raises(pydantic.ValidationError, match="same length"):
        AccSamples(
            t_ns=0, source="s", event_id="s#1", t0_ns=0, rate_hz=32,
            x_g=(0.0, 1.0), y_g=(0.0,), z_g=(1.0,),
        )
