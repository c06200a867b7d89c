"""The agent's inbox: its network callback files a neighbour's message by the step it looks like it has
(``codec.peek_av_step``); the step loop decodes a step's messages together (``Agent._decode_heard``)."""

from __future__ import annotations

import numpy as np
import pytest

from itsobs_mesh.design import simple_design
from itsobs_mesh.runtime import agent as A
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.keys import Keys


@pytest.fixture
def agent_c(load):
    scn = load("paper-fig1")
    return A.Agent(A.AgentSetup.from_scenario(scn, simple_design(scn).params(scn)), "c", Keys("t"))  # hears a, b, d


def _msg(step: int, sender: str, dim: int, x: float = 1.0) -> bytes:
    return codec.encode_av_message(codec.AvMessage(step, sender, np.full(dim, x)))


def _nan_body(step: int, sender: str, dim: int) -> bytes:
    """A message laid out as ours, with the right step and sender, whose estimate is NaN."""
    import msgpack

    d = msgpack.unpackb(_msg(step, sender, dim), raw=False)
    d["x"] = codec.pack_array(np.full(dim, np.nan))
    return msgpack.packb(d, use_bin_type=True)


def test_a_bad_look_alike_filed_first_does_not_shadow_the_real_message(agent_c):
    ag, dim = agent_c, agent_c.dim
    bad = _nan_body(1, "a", dim)
    assert codec.peek_av_step(bad) == 1  # it looks like a's message of step 1
    ag._accept("k", "a", 1, bad)
    ag._accept("k", "a", 1, _msg(1, "a", dim, 2.0))
    ag._accept("k", "b", 1, _msg(1, "b", dim, 3.0))
    with ag.inbox.cond:
        got = ag._decode_heard(1)
    assert sorted(got) == ["a", "b"]
    assert np.all(got["a"].estimate == 2.0) and np.all(got["b"].estimate == 3.0)
    assert ag.counters.decode_errors == 1 and ag.counters.received == 2


def test_a_sender_with_only_bad_payloads_is_waited_for_again(agent_c):
    ag, dim = agent_c, agent_c.dim
    ag._accept("k", "a", 1, _nan_body(1, "a", dim))
    with ag.inbox.cond:
        assert ag._decode_heard(1) == {}  # a is not heard: the step loop keeps waiting for it
    ag._accept("k", "a", 1, _msg(1, "a", dim))
    with ag.inbox.cond:
        assert list(ag._decode_heard(1)) == ["a"]
    assert ag.counters.decode_errors == 1


def test_duplicates_and_step_mismatches_are_counted(agent_c):
    ag, dim = agent_c, agent_c.dim
    ag._accept("k", "a", 1, _msg(1, "a", dim, 1.0))
    ag._accept("k", "a", 1, _msg(1, "a", dim, 9.0))  # filed before decoding: dropped by _decode_heard
    ag._accept("k", "b", 1, _msg(2, "b", dim))  # filed under a step it does not have
    with ag.inbox.cond:
        got = ag._decode_heard(1)
    assert list(got) == ["a"] and np.all(got["a"].estimate == 1.0)
    ag._accept("k", "a", 1, _msg(1, "a", dim))  # after decoding: dropped on arrival
    assert ag.counters.decode_errors == 3 and ag.counters.received == 1


def test_a_flood_of_look_alikes_is_bounded(agent_c):
    ag, dim = agent_c, agent_c.dim
    bad = _nan_body(1, "a", dim)
    for _ in range(A.MAX_HELD + 5):
        ag._accept("k", "a", 1, bad)
    assert len(ag.inbox.msgs[1]["a"]) == A.MAX_HELD
    assert ag.counters.decode_errors == 5


def test_stale_and_future_steps_are_dropped_on_arrival(agent_c):
    ag, dim = agent_c, agent_c.dim
    ag.k = 5
    ag.started = True
    ag._accept("k", "a", 5, _msg(5, "a", dim))
    ag._accept("k", "a", 5 + A.LOCKSTEP_AHEAD + 1, _msg(5 + A.LOCKSTEP_AHEAD + 1, "a", dim))
    assert ag.inbox.msgs == {} and ag.counters.decode_errors == 2


class _Live:
    """Liveliness as the step loop's helpers read it: every AV's token present."""

    def __init__(self, ids):
        self.ids = set(ids)

    def present(self, role):
        return set(self.ids) if role == "av" else set()


def _tick(step: int, av: str = "c", steps: int = 100, deadline_ms: float = 0.0, skipped=()) -> codec.SensorReading:
    return codec.SensorReading(step, av, steps, None, 0.0, deadline_ms, -1, tuple(skipped))


def _started_lockstep(ag, k: int, steps: int = 100):
    ag.started, ag.mode, ag.k, ag.steps_total = True, "lockstep", k, steps
    ag.live = _Live(ag.ids)


def test_a_lockstep_av_left_behind_keeps_its_neighbours_newest_messages(agent_c):
    """Paused or cut off, an AV gets its neighbours' messages of the current step before the tick it skips to."""
    ag, dim = agent_c, agent_c.dim
    _started_lockstep(ag, k=10)
    for step in (50, 51, 52, 53, 54):
        ag._accept("k", "a", step, _msg(step, "a", dim))
    assert sorted(ag.inbox.msgs) == [52, 53, 54]  # the newest LOCKSTEP_AHEAD + 1 steps
    assert ag.counters.decode_errors == 0
    ag._accept("k", "a", 51, _msg(51, "a", dim))  # older than what is kept: not kept, and not an error
    assert sorted(ag.inbox.msgs) == [52, 53, 54] and ag.counters.decode_errors == 0
    ag._accept("k", "a", 101, _msg(101, "a", dim))  # past the run's last step: an error
    assert ag.counters.decode_errors == 1 and 101 not in ag.inbox.msgs


@pytest.mark.parametrize("state", ["not started", "realtime"])
def test_far_future_messages_are_dropped_otherwise(agent_c, state):
    ag, dim = agent_c, agent_c.dim
    _started_lockstep(ag, k=10)
    if state == "not started":
        ag.started = False
    else:
        ag.mode = "realtime"
    far = 10 + (A.REALTIME_AHEAD if state == "realtime" else A.LOCKSTEP_AHEAD) + 1
    ag._accept("k", "a", far, _msg(far, "a", dim))
    assert ag.inbox.msgs == {} and ag.counters.decode_errors == 1


def test_lockstep_skips_to_the_newest_tick_realtime_takes_the_oldest(agent_c):
    ag = agent_c
    ag.inbox.sensors.update({11: _tick(11), 12: _tick(12), 40: _tick(40)})
    assert ag._wait_sensor(11) is None  # the world went on without us: the step loop jumps to 40
    ag.inbox.sensors.clear()
    ag.inbox.sensors.update({11: _tick(11, deadline_ms=50.0), 12: _tick(12, deadline_ms=50.0)})
    assert ag._wait_sensor(11).step == 11  # realtime: each tick in turn (its step does not wait)
    ag.inbox.sensors.clear()
    ag.inbox.sensors.update({11: _tick(11), 12: _tick(12)})  # lockstep: tick 12 needs our message of step 11
    assert ag._wait_sensor(11) is None
    ag.inbox.sensors.clear()
    ag.inbox.sensors[11] = _tick(11)
    assert ag._wait_sensor(11).step == 11


def test_a_neighbour_the_world_went_on_without_is_not_waited_for(agent_c):
    ag = agent_c
    _started_lockstep(ag, k=10)
    ag._t_tick = 1e12  # every token appeared before this step's tick
    with ag.inbox.cond:
        assert ag._waiting(11, {}) == list(ag.in_nbrs)
        ag.inbox.sensors[12] = _tick(12, skipped=("a",))  # the next tick: the world went on without a's 11
        assert ag._waiting(11, {}) == [j for j in ag.in_nbrs if j != "a"]
        assert ag._waiting(12, {}) == list(ag.in_nbrs)  # at its next step a is waited for again
