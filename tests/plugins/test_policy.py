"""Policies and the policy handler."""

import json

import numpy as np
import pytest

from emobot import spaces
from emobot.errors import UserInputError
from emobot.events import RobotAction, SetDifficulty, ShowFace, StepStarted
from emobot.plugin import load
from emobot.testing import WAIT_S, EventProbe, make_context
from emobot.testing.conformance import check_component
from plugins.policy.handler import PolicyHandler, PolicyHandlerConfig


def step(ctx, state=7, step=0, terminal=False):
    gs, fe, pa = spaces.state_components(state)
    return ctx.make(StepStarted, subject="S01", game_id=0, step=step, state=state, gs=gs, fe=fe,
                    pa=pa, n_scr=1 if pa == "present" else 0, level=3, terminal=terminal)


def write_table(tmp_path, q):
    p = tmp_path / "q.json"
    p.write_text(json.dumps({"q": np.asarray(q).tolist()}))
    return str(p)


async def test_random_policy_is_uniform_seeded_and_logs_one_ninth():
    pol = load("emobot.policies", "random")
    a = pol(pol.Config(), seed=3)
    b = pol(pol.Config(), seed=3)
    draws = [a.act(0) for _ in range(9000)]
    assert draws == [b.act(0) for _ in range(9000)]
    counts = np.bincount([d for d, _ in draws], minlength=9)
    assert all(abs(c - 1000) < 150 for c in counts)
    assert {p for _, p in draws} == {1 / 9}


async def test_handler_emits_action_face_and_difficulty_consistently():
    ctx = make_context("policy", seed=1)
    probe = EventProbe(ctx.bus)
    h = PolicyHandler(PolicyHandlerConfig(), ctx)
    for i in range(30):
        await h.handle(step(ctx, state=i % 18, step=i))
    acts = probe.of(RobotAction)
    faces = probe.of(ShowFace)
    diffs = probe.of(SetDifficulty)
    assert len(acts) == len(faces) == len(diffs) == 30
    for a, f, d in zip(acts, faces, diffs, strict=True):
        assert (a.fd, a.da) == spaces.action_components(a.action)
        assert f.face == a.fd and d.change == a.da
        assert f.cause_id == a.event_id == d.cause_id
        assert a.behaviour_prob == pytest.approx(1 / 9)


async def test_terminal_steps_get_no_action():
    ctx = make_context("policy")
    probe = EventProbe(ctx.bus)
    await PolicyHandler(PolicyHandlerConfig(), ctx).handle(step(ctx, terminal=True))
    assert probe.events == [] or all(e.kind == "step_started" for e in probe.events)


async def test_table_policy_is_greedy_with_lowest_index_ties(tmp_path):
    q = np.zeros((18, 9))
    for s in range(18):
        q[s, (s * 5) % 9] = 1.0
    q[3] = 0.0  # all tied -> action 0
    cfg = PolicyHandlerConfig(policy="table", model=write_table(tmp_path, q))
    ctx = make_context("policy")
    probe = EventProbe(ctx.bus)
    h = PolicyHandler(cfg, ctx)
    for s in range(18):
        await h.handle(step(ctx, state=s, step=s))
    got = [a.action for a in probe.of(RobotAction)]
    assert got == [0 if s == 3 else (s * 5) % 9 for s in range(18)]
    assert {a.behaviour_prob for a in probe.of(RobotAction)} == {1.0}


def test_epsilon_greedy_logs_true_probabilities(tmp_path):
    pol = load("emobot.policies", "table")
    q = np.zeros((18, 9))
    q[:, 4] = 1
    p = pol(pol.Config(model=write_table(tmp_path, q), epsilon=0.3), seed=0)
    for _ in range(200):
        a, prob = p.act(0)
        assert prob == pytest.approx(0.7 + 0.3 / 9 if a == 4 else 0.3 / 9)


def test_bad_tables_are_clear_errors(tmp_path):
    pol = load("emobot.policies", "table")
    with pytest.raises(UserInputError, match="18×9"):
        pol(pol.Config(model=write_table(tmp_path, np.zeros((18, 8)))), seed=0)
    with pytest.raises(UserInputError, match="not found"):
        pol(pol.Config(model=str(tmp_path / "missing.json")), seed=0)
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(UserInputError, match="not JSON"):
        pol(pol.Config(model=str(bad)), seed=0)


def test_unknown_policy_is_refused_at_config_time():
    with pytest.raises(ValueError, match="no plugin named 'oracle'"):
        PolicyHandlerConfig(policy="oracle")


def test_onnx_policy_reads_a_real_onnx_graph(tmp_path):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = np.arange(8 * 9, dtype=np.float32).reshape(8, 9) % 7 - 3
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["q"])], "q",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 8])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", 9])],
        initializer=[numpy_helper.from_array(w, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    path = tmp_path / "p.onnx"
    onnx.save(model, path)
    pol = load("emobot.policies", "onnx")
    p = pol(pol.Config(model=str(path)), seed=0)
    expected = (spaces.all_observations() @ w).argmax(axis=1)
    assert [p.act(s)[0] for s in range(18)] == expected.tolist()


def test_mirror_policy_shows_the_users_face_back():
    pol = load("emobot.policies", "mirror")
    p = pol(pol.Config(), seed=0)
    for s in range(18):
        a, prob = p.act(s)
        assert spaces.action_components(a) == (spaces.state_components(s).fe, "constant")
        assert prob == 1.0


async def test_policy_handler_conformance():
    await check_component(PolicyHandler, {"policy": "random"}, feed=[lambda c: step(c)])


def test_onnx_policy_prefers_the_models_own_action_output(tmp_path):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = np.eye(8, 9, dtype=np.float32)
    chosen = np.array([(s * 7) % 9 for s in range(18)], dtype=np.int64)  # not argmax q
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "w"], ["q"]),
         helper.make_node("Constant", [], ["action"],
                          value=numpy_helper.from_array(chosen, "action_value"))],
        "p",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", 8])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", 9]),
         helper.make_tensor_value_info("action", TensorProto.INT64, [18])],
        initializer=[numpy_helper.from_array(w, "w")])
    path = tmp_path / "p.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    pol = load("emobot.policies", "onnx")
    p = pol(pol.Config(model=str(path)), seed=0)
    assert [p.act(s)[0] for s in range(18)] == chosen.tolist()


def _wizard_run(decide, timeout_s=WAIT_S):
    """Run a wizard-mode decision on the virtual clock; ``decide(ctx, proposal)`` answers it.

    The wizard's deadline is generous unless a test asserts that it fires."""
    import asyncio
    import time

    from emobot.events import ActionProposed
    from emobot.testing import run_virtual

    async def main(clock):
        ctx = make_context("policy", clock=clock, seed=2)
        probe = EventProbe(ctx.bus)
        h = PolicyHandler(PolicyHandlerConfig(wizard=True, wizard_timeout_s=timeout_s), ctx)
        listener = asyncio.create_task(h.run())
        await asyncio.sleep(0)
        t_virtual, t_wall = clock.now_ns(), time.monotonic()

        async def operator():
            while not probe.of(ActionProposed):
                await asyncio.sleep(0)
            decide(ctx, probe.of(ActionProposed)[0])

        op = asyncio.create_task(operator())
        await h.handle(step(ctx, state=5, step=4))
        listener.cancel()
        op.cancel()
        return probe, clock.now_ns() - t_virtual, time.monotonic() - t_wall

    return run_virtual(main)


def test_wizard_override_and_veto_are_flagged_with_probability_one():
    from emobot.events import OperatorDecision

    probe, _, wall = _wizard_run(lambda ctx, p: ctx.bus.publish(ctx.make(
        OperatorDecision, subject=p.subject, game_id=p.game_id, step=p.step,
        decision="override", action=(p.action + 1) % 9)))
    proposal = probe.of(__import__("emobot.events", fromlist=["ActionProposed"]).ActionProposed)[0]
    act = probe.of(RobotAction)[0]
    assert act.action == (proposal.action + 1) % 9 and act.chooser == "operator_override"
    assert act.behaviour_prob == 1.0 and wall < WAIT_S  # answered: the deadline did not run
    probe, _, _ = _wizard_run(lambda ctx, p: ctx.bus.publish(ctx.make(
        OperatorDecision, subject=p.subject, game_id=p.game_id, step=p.step, decision="veto")))
    act = probe.of(RobotAction)[0]
    assert (act.fd, act.da, act.chooser) == ("neutral", "constant", "operator_veto")


def test_wizard_timeout_keeps_the_proposal_and_virtual_time_stands_still():
    """No answer in 0.5 wall seconds: the proposal stands; the simulated world did not run on."""
    probe, virtual_ns, wall = _wizard_run(lambda ctx, p: None, timeout_s=0.5)
    act = probe.of(RobotAction)[0]
    assert act.chooser == "policy" and act.behaviour_prob == pytest.approx(1 / 9)
    assert 0.45 <= wall < WAIT_S and virtual_ns == 0
