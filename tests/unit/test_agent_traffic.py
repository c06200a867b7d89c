"""The traffic agent's protocol machine (runtime/agent/traffic.py) driven directly, and its wire messages:
it waits for and uses exactly the senders its tick names, ignores every other AV's message, keeps its
belief while off the road, and takes lockstep ticks in order."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from itsobs_mesh.estimation.ci_diffusion import Belief, ci_diffusion_step
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent.core import CoreConfig, Publish, PublishFinal
from itsobs_mesh.runtime.agent.traffic import TrafficAgentCore, TrafficSetup
from itsobs_mesh.runtime.fault_view import FaultTimeline
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.scenario import load_scenario

MERGE = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "highway-merge.toml"
STEPS = 5


@pytest.fixture(scope="module")
def setup():
    return TrafficSetup.from_scenario(load_scenario(MERGE))


def _machine(setup, me="a0"):
    core = TrafficAgentCore(setup, me, Keys("t"), FaultTimeline(), CoreConfig(), 0.0)
    core.prepare()
    for a in setup.av_ids:
        core.on_alive("av", a, True, -1.0)
    core.on_alive("world", "world", True, -1.0)
    return core


def _readings(setup, seed: int, frac: float = 0.5):
    N, m, p = setup.shape
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 50, (N, p))
    y[rng.random(N) > frac] = np.nan
    return y, np.full(N, 0.5)


def _tick(setup, me, k, active=True, senders=(), seed=0, receivers=()):
    if active:
        y, s = _readings(setup, seed)
        t = codec.TrafficTick(True, tuple(senders), y, s, tuple(receivers))
    else:
        t = codec.TrafficTick(False)
    return codec.encode_sensor(codec.SensorReading(k, me, STEPS, None, 0.0, 0.0, -1, (), t))


def _neighbour(setup, who, k, belief, seed):
    y, s = _readings(setup, seed)
    return codec.encode_belief_message(
        codec.BeliefMessage(k, who, belief.info, belief.vec, belief.known, y, s, trace=belief.trace)
    ), (y, s)


def _known(setup) -> Belief:
    """A neighbour with some knowledge: one step of readings from the initial belief."""
    y1, s1 = _readings(setup, 7, frac=1.0)
    return ci_diffusion_step(setup.model, Belief.initial(setup.model, setup.shape[0]), [], y1[None], s1[None])


def _published(actions):
    return [a.message for a in actions if isinstance(a, (Publish, PublishFinal))]


def test_uses_exactly_the_senders_its_tick_names(setup):
    core = _machine(setup)
    keys = core.keys
    start = Belief.initial(setup.model, setup.shape[0])
    known = _known(setup)
    core.on_tick(keys.sensor("a0"), _tick(setup, "a0", 1, senders=("a1",), seed=1, receivers=("a1", "a3")), 0.0)
    out = core.poll(0.0)
    mine = _published(out)
    assert len(mine) == 1 and mine[0].step == 1  # its message of step 1 (its initial belief, its readings)
    assert mine[0].fresh  # no step taken yet: no posterior for the world to score (a new process's too)
    assert [a.to for a in out if isinstance(a, Publish)] == [("a1", "a3")]  # put to the AVs in range
    assert core.inbound_key("a1") == keys.to("a1", "a0")  # it hears only what others put to it
    assert core.awaited() == (1, frozenset({"a1"}))  # it waits for a1 only
    p1, (ya, sa) = _neighbour(setup, "a1", 1, known, 2)
    p2, _ = _neighbour(setup, "a2", 1, known, 3)  # in range of nobody's tick: ignored, not decoded
    core.on_message(keys.to("a2", "a0"), p2, 0.0)
    assert core.counters.unused == 1
    core.on_message(keys.to("a1", "a0"), p1, 0.0)
    core.poll(0.0)
    assert core.k == 1 and core.counters.decode_errors == 0
    y0, s0 = _readings(setup, 1)
    expect = ci_diffusion_step(setup.model, start, [known], np.stack([y0, ya]), np.stack([s0, sa]))
    np.testing.assert_allclose(core.belief.info, expect.info, rtol=0, atol=1e-12)
    np.testing.assert_allclose(core.belief.vec, expect.vec, rtol=0, atol=1e-9)
    assert core.heard_last == ("a1",) and core.missed_last == ()


def test_off_the_road_it_keeps_its_belief_and_sends_its_last_posterior_once(setup):
    core = _machine(setup)
    keys = core.keys
    core.on_tick(keys.sensor("a0"), _tick(setup, "a0", 1, seed=1), 0.0)
    core.poll(0.0)
    after1 = core.belief
    sent = []
    for k in (2, 3):  # off the road: no neighbours awaited, no step
        core.on_tick(keys.sensor("a0"), _tick(setup, "a0", k, active=False), 0.0)
        sent += _published(core.poll(0.0))
    assert core.k == 3 and core.belief is after1
    # the first idle tick carries the posterior of step 1 to the world; the second sends nothing
    assert [m.step for m in sent] == [2] and not sent[0].fresh
    np.testing.assert_array_equal(sent[0].info, after1.info)
    back = codec.decode_belief_message(codec.encode_belief_message(sent[0]), sender="a0")
    assert back.fresh is False
    fresh = codec.decode_belief_message(codec.encode_belief_message(dataclasses.replace(sent[0], fresh=True)))
    assert fresh.fresh is True


def test_lockstep_ticks_are_taken_in_order_and_the_final_is_sent(setup):
    core = _machine(setup)
    keys = core.keys
    for k in range(1, STEPS + 1):  # queued before the machine runs: none is skipped
        core.on_tick(keys.sensor("a0"), _tick(setup, "a0", k, active=k % 2 == 1, seed=k), 0.0)
    out = core.poll(0.0)
    assert core.k == STEPS and core.done and core.active_steps == 3
    finals = [a.message for a in out if isinstance(a, PublishFinal)]
    assert len(finals) == 1 and finals[0].step == STEPS + 1
    assert core.counters.deadline_misses == 0


def test_traffic_tick_and_snapshot_round_trip_and_reject_garbage(setup):
    N, m, p = setup.shape
    y, s = _readings(setup, 3)
    tick = codec.TrafficTick(True, ("a1", "a2"), y, s, ("a2", "a4"))
    r = codec.SensorReading(4, "a0", 9, None, 1.0, 0.0, 2, ("a3",), tick)
    back = codec.decode_sensor(codec.encode_sensor(r), av="a0", traffic=(N, p))
    assert back.traffic.senders == ("a1", "a2") and back.traffic.receivers == ("a2", "a4")
    assert back.skipped == ("a3",)
    np.testing.assert_array_equal(np.isnan(back.traffic.readings), np.isnan(y))
    np.testing.assert_array_equal(back.traffic.readings[~np.isnan(y)], y[~np.isnan(y)])
    with pytest.raises(codec.CodecError, match="traffic.y"):
        codec.decode_sensor(codec.encode_sensor(r), av="a0", traffic=(N + 1, p))
    dup = codec.SensorReading(4, "a0", 9, None, 0.0, 0.0, -1, (), codec.TrafficTick(True, ("a1", "a1"), y, s))
    with pytest.raises(codec.CodecError, match="distinct"):
        codec.decode_sensor(codec.encode_sensor(dup), av="a0", traffic=(N, p))
    n = 3
    snap = codec.TrafficSnapshot(
        5,
        (("hv0", 1.0, 2.0, 4.5, 1.8),),
        (("a0", "a1"),),
        np.array([True, False, True]),
        np.zeros((n, N), bool),
        np.ones((n, N), bool),
        np.full((n, N), np.inf),
        np.full((n, N, 2), np.nan),
        ("h1 entered the road",),
    )
    got = codec.decode_traffic_snapshot(codec.encode_traffic_snapshot(snap), avs=n, hdvs=N)
    assert got.step == 5 and got.vehicles == snap.vehicles and got.delivered == snap.delivered
    assert np.isinf(got.err).all() and got.active.tolist() == [True, False, True]
    with pytest.raises(codec.CodecError, match="active"):
        codec.decode_traffic_snapshot(codec.encode_traffic_snapshot(snap), avs=n + 1, hdvs=N)
    assert got.kappa is None
    with_kappa = dataclasses.replace(snap, kappa=(2, 1))
    assert codec.decode_traffic_snapshot(codec.encode_traffic_snapshot(with_kappa), avs=n, hdvs=N).kappa == (2, 1)
    with pytest.raises(codec.CodecError, match="kappa"):
        codec.decode_traffic_snapshot(
            codec.encode_traffic_snapshot(dataclasses.replace(snap, kappa=(-1, 0))), avs=n, hdvs=N
        )
    # a belief message whose CI weight is not positive is refused
    y1, s1 = _readings(setup, 7, frac=1.0)
    b = ci_diffusion_step(setup.model, Belief.initial(setup.model, N), [], y1[None], s1[None])
    assert b.known.all()
    good = codec.BeliefMessage(1, "a1", b.info, b.vec, b.known, y, s)
    back = codec.decode_belief_message(codec.encode_belief_message(good), sender="a1", hdvs=N, m=m, p=p)
    np.testing.assert_allclose(back.trace, b.trace, rtol=1e-12)  # computed on encoding when not given
    bad = codec.encode_belief_message(codec.BeliefMessage(1, "a1", b.info, b.vec, b.known, y, s, trace=np.zeros(N)))
    with pytest.raises(codec.CodecError, match="trace"):
        codec.decode_belief_message(bad, sender="a1", hdvs=N, m=m, p=p)


def test_a_message_whose_numbers_are_bad_is_named_and_the_others_are_used(setup):
    """The numbers of a step's messages are checked together when the step is taken (codec.decode_belief_batch):
    one sender's Ω that is not positive definite is a decode error naming its key; the other sender is fused."""
    core = _machine(setup)
    keys = core.keys
    start = Belief.initial(setup.model, setup.shape[0])
    known = _known(setup)
    core.on_tick(keys.sensor("a0"), _tick(setup, "a0", 1, senders=("a1", "a2"), seed=1), 0.0)
    core.poll(0.0)
    good, (ya, sa) = _neighbour(setup, "a1", 1, known, 2)
    info = known.info.copy()
    info[3] = -np.eye(info.shape[1])  # symmetric, finite, not positive definite, on a block it says it knows
    bad = codec.encode_belief_message(
        codec.BeliefMessage(1, "a2", info, known.vec, known.known, ya, sa, trace=np.where(known.known, 1.0, np.nan))
    )
    core.on_message(keys.to("a1", "a0"), good, 0.0)
    core.on_message(keys.to("a2", "a0"), bad, 0.0)  # its envelope is fine: filed, its numbers checked at the step
    logs = [a.text for a in core.poll(0.0) if hasattr(a, "text")]
    assert core.k == 1 and core.counters.decode_errors == 1
    assert any(keys.to("a2", "a0") in t and "not positive definite" in t for t in logs), logs
    assert core.heard_last == ("a1",)
    y0, s0 = _readings(setup, 1)
    expect = ci_diffusion_step(setup.model, start, [known], np.stack([y0, ya]), np.stack([s0, sa]))
    np.testing.assert_allclose(core.belief.info, expect.info, rtol=0, atol=1e-12)
    np.testing.assert_allclose(core.belief.vec, expect.vec, rtol=0, atol=1e-9)


def test_a_batch_decodes_as_its_messages_one_by_one_and_names_the_bad_ones(setup):
    N, m, p = setup.shape
    start = Belief.initial(setup.model, N)
    beliefs = [
        ci_diffusion_step(setup.model, start, [], _readings(setup, s, 1.0)[0][None], np.full((1, N), 0.5))
        for s in range(3)
    ]
    payloads = [_neighbour(setup, f"a{i}", 4, b, 10 + i)[0] for i, b in enumerate(beliefs)]
    envelopes = [codec.decode_belief_envelope(x, sender=f"a{i}", hdvs=N, m=m, p=p) for i, x in enumerate(payloads)]
    batch, errors = codec.decode_belief_batch(envelopes)
    assert errors == {} and len(batch) == 3
    for i, x in enumerate(payloads):
        one = codec.decode_belief_message(x, sender=f"a{i}", hdvs=N, m=m, p=p)
        got = batch.message(i)
        for name in ("info", "vec", "known", "trace", "readings", "sigma"):
            np.testing.assert_array_equal(getattr(got, name), getattr(one, name), err_msg=name)
    y, s = _readings(setup, 5)
    s = s.copy()
    s[np.isfinite(y[:, 0])] = -1.0  # a σ ≤ 0 where it read
    worse = codec.encode_belief_message(
        codec.BeliefMessage(4, "a1", beliefs[1].info, beliefs[1].vec, beliefs[1].known, y, s, trace=beliefs[1].trace)
    )
    envelopes[1] = codec.decode_belief_envelope(worse, sender="a1", hdvs=N, m=m, p=p)
    batch, errors = codec.decode_belief_batch(envelopes)
    assert list(errors) == [1] and "sigma" in errors[1]
    assert [e.sender for e in batch.envelopes] == ["a0", "a2"]
    np.testing.assert_array_equal(batch.info[1], beliefs[2].info)
    assert codec.decode_belief_batch([]) == (None, {})
    with pytest.raises(codec.CodecError, match="sigma"):
        codec.decode_belief_batch([envelopes[1]])
