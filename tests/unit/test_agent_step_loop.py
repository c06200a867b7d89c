"""The agent's protocol machine, driven through its events with a test clock (no Zenoh, no threads, no
sleeps): lockstep waiting, giving up, skipping ahead when the world went on without it, neighbours the
world named as skipped, fresh messages, realtime deadlines, fault waits, leaving."""

from __future__ import annotations

import numpy as np
import pytest
from agent_harness import STEPS, Harness

from itsobs_mesh.runtime.agent.core import FAULT_WAIT_S, Phase
from itsobs_mesh.runtime.fault_view import ArcFaults


@pytest.fixture
def agent(load):
    """AV c of fig1: hears a, b and d."""

    def make(**config) -> Harness:
        return Harness(load("paper-fig1"), "c", **config)

    return make


def test_a_step_waits_for_every_live_neighbour(agent):
    h = agent()
    h.tick(1)
    assert h.steps_sent == [1] and h.core.phase is Phase.NEIGHBOURS
    h.msg(1, "a", "b")
    assert h.core.k == 0 and h.core.awaited() == (1, frozenset({"d"}))
    assert h.core.next_deadline() == pytest.approx(10.0)  # the stall timeout, from the tick
    h.msg(1, "d")
    c = h.core.counters
    assert h.core.k == 1 and h.core.heard_last == ("a", "b", "d")
    assert (c.deadline_misses, c.received, c.published) == (0, 3, 1)


def test_a_silent_neighbour_is_given_up_on_after_the_stall_timeout(agent):
    h = agent(stall_timeout=0.3)
    h.tick(1)
    h.msg(1, "a", "b")
    h.advance(0.29)
    assert h.core.k == 0
    h.advance(0.02)
    c = h.core.counters
    assert h.core.k == 1 and (c.stalls, c.deadline_misses, h.core.missed_last) == (1, 1, ("d",))
    assert any("gave up on d" in w for w in h.warnings())


def test_a_gone_neighbour_is_not_waited_for(agent):
    h = agent()
    h.core.on_alive("av", "d", False, h.now)
    h.tick(1)
    h.msg(1, "a", "b")
    c = h.core.counters
    assert h.core.k == 1 and (c.skipped_gone, c.deadline_misses, c.stalls) == (1, 0, 0)


def test_a_neighbour_that_appeared_after_the_tick_is_not_waited_for(agent):
    h = agent(present=("a", "b", "c"))
    h.tick(1)
    h.advance(0.1)
    h.core.on_alive("av", "d", True, h.now)  # d (re)joined mid-step: it did not get this tick
    h.msg(1, "a", "b")
    assert h.core.k == 1 and h.core.counters.skipped_gone == 1


def test_when_the_world_went_on_without_it_the_av_skips_to_the_newest_tick(agent):
    h = agent()
    h.tick(1)
    h.msg(1, "a", "b", "d")
    h.tick(2)
    h.msg(2, "a", "b")
    assert h.steps_sent == [1, 2] and h.core.k == 1  # c is in step 2, waiting for d
    h.tick(4)  # d's message never comes, and the world is two ticks on: it went on without c
    assert h.steps_sent == [1, 2, 4]  # step 3 skipped, its tick never came
    h.msg(4, "a", "b", "d")
    c = h.core.counters
    assert h.core.k == 4 and h.steps_sent == [1, 2, 4]
    # d missed at step 2 and all three in step 3: misses, not stalls (nobody waited the stall timeout)
    assert (c.stalls, c.deadline_misses) == (0, 1 + 3)
    assert any("went on to step 4 without this AV" in w for w in h.warnings())


def test_a_neighbour_the_next_tick_names_as_skipped_is_not_waited_for(agent):
    h = agent()
    h.tick(1)
    h.msg(1, "a", "b")
    assert h.core.k == 0
    h.tick(2, skipped=("d",))  # the world went on without d's step 1
    c = h.core.counters
    assert h.core.k == 1 and (c.stalls, c.deadline_misses, c.skipped_gone) == (0, 0, 1)
    h.msg(2, "a", "b")
    assert h.core.k == 1 and h.core.awaited() == (2, frozenset({"d"}))  # at its next step d is awaited again


def test_joining_a_running_run_starts_fresh_and_a_fresh_message_is_heard_but_not_used(agent):
    """An AV whose first tick is of a later step joins the running run from its neighbours' estimates; a
    neighbour restarting so marks its message (its estimate is of this step, not of the step before)."""
    d, ref = agent(), agent()
    for x in (d, ref):
        x.tick(3)  # the run is at step 3: both join it, fresh
        assert x.core.fresh and x.steps_sent == []  # a fresh AV publishes after its step
        x.msg(3, "a", "b", value=1.0)
    d.msg(3, "d", value=50.0, fresh=True)
    ref.msg(3, "d", value=50.0, fresh=False)
    assert d.core.k == ref.core.k == 3
    assert d.core.counters.fresh_heard == 1 and ref.core.counters.fresh_heard == 0
    assert d.core.heard_last == ("a", "b") and ref.core.heard_last == ("a", "b", "d")
    assert not np.allclose(d.core.est, ref.core.est)  # d's 50s went into ref's estimate only
    assert [(m.step, m.fresh) for m in d.sent] == [(3, True)]  # after the fact, marked
    d.tick(4)
    d.msg(4, "a", "b", "d", value=1.0)
    assert [(m.step, m.fresh) for m in d.sent] == [(3, True), (4, False)]  # the step after, itself again


def test_a_fresh_av_that_heard_nobody_keeps_waiting(agent):
    h = agent(stall_timeout=0.5)
    h.tick(3)
    h.advance(0.6)
    assert h.core.k == 3 and h.core.fresh and np.array_equal(h.core.est, h.setup.initial)  # nothing taken in


def test_realtime_a_whole_step_deadline_lasts_until_the_next_tick(agent):
    """With a deadline of a whole step (the default), a neighbour's message counts until step k+1 starts,
    i.e. until its tick comes, however late the world sends it; a shorter deadline is a deadline."""
    h = agent()
    dt_ms = 1000 * h.setup.dt
    h.tick(1, deadline_ms=dt_ms)
    h.msg(1, "a", "b")
    h.advance(4 * h.setup.dt)  # the world is late with tick 2, and so is d's message: c has not finished
    assert h.core.k == 0
    h.msg(1, "d")
    assert h.core.k == 1 and h.core.counters.deadline_misses == 0 and h.core.heard_last == ("a", "b", "d")
    h.tick(2, deadline_ms=dt_ms)
    h.msg(2, "a", "b")
    h.tick(3, deadline_ms=dt_ms)  # step 3 starts: d's message of step 2 is missed
    assert h.core.k >= 2 and h.core.counters.deadline_misses == 1 and h.core.missed_last == ("d",)
    assert h.core.counters.stalls == 0


def test_realtime_a_shorter_deadline_is_kept(agent):
    h = agent()
    h.tick(1, deadline_ms=0.5 * 1000 * h.setup.dt)  # world --deadline-fraction 0.5
    h.msg(1, "a", "b")
    assert h.core.next_deadline() == pytest.approx(0.5 * h.setup.dt)
    h.advance(0.5 * h.setup.dt)
    assert h.core.k == 1 and h.core.counters.deadline_misses == 1 and h.core.missed_last == ("d",)


def test_realtime_a_late_message_is_counted_as_late(agent):
    h = agent()
    h.tick(1, deadline_ms=0.5 * 1000 * h.setup.dt)
    h.msg(1, "a", "b")
    h.advance(h.setup.dt)
    h.msg(1, "d")
    assert h.core.counters.late == 1 and h.core.counters.decode_errors == 0


def _fault(seq: int, at: int, down) -> dict:
    return {"at": at, "seq": seq, "state": ArcFaults(down=frozenset(down)).to_json(), "link": list(down[0])}


def test_a_tick_waits_for_the_fault_it_names_and_gives_up_once(agent):
    """A tick announces fault 1 before the ctl/fault carrying it arrived: the AV waits for it (so the step
    uses the same fault state as the world and simulate); one that never comes is given up on after
    FAULT_WAIT_S, counted once and not waited for again."""
    h = agent()
    h.tick(1, fault_seq=1)
    assert h.core.phase is Phase.FAULT and h.steps_sent == []
    h.advance(0.3)
    h.control("link-down", **_fault(1, 1, [("d", "c")]))
    assert h.steps_sent == [1] and h.core.counters.fault_lag == 0
    h.msg(1, "a", "b", "d")
    assert h.core.k == 1 and h.core.heard_last == ("a", "b") and h.core.counters.not_delivered == 1
    h.tick(2, fault_seq=2)  # never arrives
    h.advance(FAULT_WAIT_S - 0.01)
    assert h.steps_sent == [1]
    h.advance(0.02)
    assert h.steps_sent == [1, 2] and h.core.counters.fault_lag == 1
    h.msg(2, "a", "b", "d")  # d's link is down, but d is alive: its message is waited for, then not used
    h.tick(3, fault_seq=2)
    assert h.steps_sent == [1, 2, 3] and h.core.counters.fault_lag == 1  # not waited for again


def test_a_delayed_arc_holds_its_messages(agent):
    h = agent()
    h.control("delay", **{**_fault(0, 1, [("a", "c")]), "state": ArcFaults(delay_ms=((("a", "c"), 20.0),)).to_json()})
    h.tick(1)
    h.msg(1, "a", "b", "d")
    assert h.core.k == 0 and h.core.next_deadline() == pytest.approx(h.now + 0.02)
    h.advance(0.02)
    assert h.core.k == 1 and h.core.heard_last == ("a", "b", "d")  # 20 ms < dt: delivered


def test_the_last_step_publishes_the_final_posterior(agent):
    h = agent()
    h.tick(STEPS - 1)  # joins at the step before the last
    h.msg(STEPS - 1, "a", "b", "d", value=1.0)
    h.tick(STEPS)
    h.msg(STEPS, "a", "b", "d", value=1.0)
    assert h.core.done and len(h.finals) == 1
    assert h.finals[0].step == STEPS + 1 and np.array_equal(h.finals[0].estimate, h.core.est)


def test_a_compromised_vehicle_publishes_its_estimate_plus_the_offset(agent):
    h = agent(tamper=(2, 5.0))
    h.tick(1)
    h.msg(1, "a", "b", "d", value=1.0)
    h.tick(2)
    assert np.array_equal(h.sent[0].estimate, h.setup.initial)  # step 1 sends x̂_0 untouched
    assert np.array_equal(h.sent[1].estimate, h.core.est + 5.0)


def test_no_tick_within_the_join_timeout_stops_it(agent):
    h = agent(join_timeout=2.0)
    assert h.core.next_deadline() == pytest.approx(2.0)
    h.advance(1.99)
    assert not h.core.stopped
    h.advance(0.02)
    assert h.core.stopped and "join-timeout" in h.core.exit_reason


def test_the_world_may_come_back_within_the_world_timeout(agent):
    h = agent(world_timeout=5.0)
    h.tick(1)
    h.core.on_alive("world", "world", False, h.now)
    h.advance(1.0)
    assert h.core.lost_world and any("lost the world" in w for w in h.warnings())
    h.core.on_alive("world", "world", True, h.now)
    h.advance(4.5)
    assert not h.core.stopped
    h.core.on_alive("world", "world", False, h.now)
    h.advance(4.99)
    assert not h.core.stopped
    h.advance(0.02)
    assert h.core.stopped and "world's liveliness token went away" in h.core.exit_reason


def test_the_launcher_going_away_stops_it(agent):
    h = agent(launcher="L1")
    h.core.on_alive("launcher", "L1", True, h.now)
    h.core.on_alive("launcher", "other", False, h.now)
    h.advance(10.0)
    assert not h.core.stopped
    h.core.on_alive("launcher", "L1", False, h.now)
    h.advance(3.01)
    assert h.core.stopped


def test_ctl_stop_stops_it_and_garbage_on_ctl_is_counted(agent):
    h = agent()
    h.core.on_control(h.keys.ctl("stop"), b"\x00garbage", h.now)
    assert not h.core.stopped and h.core.counters.decode_errors == 1
    h.control("stop")
    assert h.core.stopped and h.core.exit_reason == "stopped by ctl/stop"


def test_status_reports_the_counters_and_presence(agent):
    h = agent()
    h.tick(1)
    h.msg(1, "a", "b", "d")
    st = h.core.status()
    assert st["step"] == 1 and st["ready"] and st["world_seen"] and st["received"] == 3
    assert st["mode"] == "lockstep" and st["heard_last"] == ["a", "b", "d"] and st["gate_flags"] == {}


@pytest.mark.parametrize("mode,deadline_ms,want", [("lockstep", 0.0, True), ("realtime", 50.0, False)])
def test_an_agent_left_to_the_default_runs_the_liar_detector_in_lockstep_only(load, mode, deadline_ms, want):
    """A hand-started agent without --isolate/--no-isolate (setup ``isolate=None``) learns the run's clock from
    its first tick: the detector in lockstep, none in realtime (its forecast follows the fault state's
    deliveries, not the clock's misses: measured, paper-fig1 realtime under load named honest AVs at the step
    of a miss).  An explicit choice is kept either way."""
    import dataclasses

    from itsobs_mesh.design import default_design
    from itsobs_mesh.runtime.agent.setup import AgentSetup

    scn = load("paper-fig1")
    params = default_design(scn).params(scn, liars=True)
    for isolate, expect in ((None, want), (True, True)):
        h = Harness(scn, "c")
        setup = dataclasses.replace(AgentSetup.from_scenario(scn, params), isolate=isolate)
        h.core = type(h.core)(setup, "c", h.keys, h.core.timeline, h.core.config, h.now)
        h.core.prepare()
        for av in scn.av_ids:
            h.core.on_alive("av", av, True, -1.0)
        h.core.on_alive("world", "world", True, -1.0)
        h.poll()
        h.tick(1, deadline_ms=deadline_ms)
        assert h.core.mode == mode and h.core.avstep.isolate is expect, (isolate, mode)
