"""The world process's ticks: in lockstep each names the AVs whose message of the step before the world
went on without (``SensorReading.skipped``), so that their neighbours stop waiting for it too."""

from __future__ import annotations

import os
import threading
import time

import pytest

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.world_node import WorldProcess


class _Pub:
    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _publish_step(wp: WorldProcess) -> dict[str, codec.SensorReading]:
    pubs = {a: _Pub() for a in wp.ids}
    wp._publish(wp._prepare_step(), pubs, _Pub())
    return {a: codec.decode_sensor(p.sent[-1], av=a) for a, p in pubs.items()}


def test_a_lockstep_tick_names_the_avs_the_world_went_on_without(load):
    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="lockstep", steps=10)
    assert all(r.skipped == () for r in _publish_step(wp).values())  # step 1: no step before it
    wp.latest.update(a=1, b=0, c=1, d=1)  # b's message of step 1 never came (paused, cut off, given up on)
    ticks = _publish_step(wp)
    assert {r.step for r in ticks.values()} == {2} and all(r.skipped == ("b",) for r in ticks.values())
    wp.latest.update(a=2, b=2, c=2, d=2)
    assert all(r.skipped == () for r in _publish_step(wp).values())
    for k in (4, 5, 6):  # b stops for good (killed): every tick names it, as guessed when it was prepared
        wp.latest.update(a=k - 1, c=k - 1, d=k - 1)
        ticks = _publish_step(wp)
        assert all(r.step == k and r.skipped == ("b",) for r in ticks.values())


def test_realtime_ticks_name_nobody(load):
    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", steps=10)
    _publish_step(wp)
    assert all(r.skipped == () for r in _publish_step(wp).values())  # its AVs never wait past the next tick


def test_the_world_does_not_score_a_fresh_message_as_the_estimate_of_the_step_before(load):
    import numpy as np

    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="lockstep", steps=10)
    dim = wp.dim
    for av, fresh in (("a", False), ("b", True)):
        m = codec.AvMessage(3, av, np.full(dim, 7.0), fresh=fresh)
        wp._record(wp.keys.msg(av), "msg", codec.encode_av_message(m))
    assert np.all(wp.est[2, wp.idx["a"]] == 7.0)
    assert not np.any(wp.est[2, wp.idx["b"]] == 7.0)  # b restarts: its x̂_{3|3} is no x̂_{2|2}
    assert wp.latest["b"] == 3 and wp.per_step_msgs[3] == 2  # but it is b's message of step 3 all the same


def _late_world_ticks(wp: WorldProcess) -> dict[int, float]:
    """When ``wp`` published each tick of a realtime run in which it stalls 4 dt after tick 3."""
    import time

    dt = wp.scenario.dt
    sent: dict[int, float] = {}
    publish = wp._publish

    def timed(prepared, sensor_pubs, truth_pub):
        k = prepared[0]
        sent[k] = time.monotonic()
        publish(prepared, sensor_pubs, truth_pub)
        if k == 3:
            time.sleep(4 * dt)  # the world stalls after tick 3: ticks 4.. are due while it sleeps

    wp._publish = timed
    wp._steps({a: _Pub() for a in wp.ids}, _Pub())
    return sent


def test_a_late_realtime_world_catches_up_without_sending_its_ticks_back_to_back(load):
    """The AVs end a step's wait at the next tick: a world that fell behind its clock and sent the late
    ticks back to back would make every AV miss every neighbour.  It sends them CATCH_UP_GAP·dt apart."""
    from itsobs_mesh.runtime import world_node as W

    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", steps=16)
    dt = wp.scenario.dt
    sent = _late_world_ticks(wp)
    gaps = [sent[k + 1] - sent[k] for k in range(1, 16)]
    assert all(g >= W.CATCH_UP_GAP * dt - 0.002 for g in gaps), gaps
    assert gaps[3] < 0.9 * dt  # it does catch up: ticks 5.. come sooner than every dt ...
    behind = [sent[k] - (wp.t_start + (k - 1) * dt) for k in range(1, 17)]
    assert behind[4] > 2 * dt and behind[-1] < 0.5 * dt  # ... until it is back on its clock
    assert wp.overruns >= 3


def test_catch_up_gap_zero_sends_the_late_ticks_back_to_back(load):
    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", steps=8, catch_up_gap=0.0)
    sent = _late_world_ticks(wp)
    assert sent[5] - sent[4] < 0.25 * wp.scenario.dt  # ticks 4 and 5 were both overdue


def test_catch_up_gap_one_slips_the_clock_by_the_lateness(load):
    """At 1 the world never catches up: the late tick moves its schedule, and the ticks after it come every
    dt and on time again — one late tick for one stall, the run that much longer (``world_clock_slip_s``)."""
    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", steps=12, catch_up_gap=1.0)
    dt = wp.scenario.dt
    sent = _late_world_ticks(wp)
    gaps = [sent[k + 1] - sent[k] for k in range(4, 12)]
    assert all(g >= 0.8 * dt for g in gaps), gaps  # from the late tick 4 on, a dt each: no catching up
    assert sent[4] - sent[3] > 4 * dt
    assert wp.overruns == 1 and wp.overrun_spans == [[4, 4]]
    assert 3 * dt < wp.clock_slip_s < 5 * dt
    assert wp.result()["world_clock_slip_s"] == wp.clock_slip_s


class _LateTimer(threading.Event):
    """The world's stop event, whose timed waits on one thread oversleep by ``late`` s once, from ``after`` s on
    (as a timer on a vCPU the host stopped)."""

    def __init__(self, thread: str, after: float, late: float):
        super().__init__()
        self.thread, self.at, self.late, self.fired = thread, time.monotonic() + after, late, False

    def wait(self, timeout=None):
        got = super().wait(timeout)
        if not got and not self.fired and threading.current_thread().name == self.thread and time.monotonic() > self.at:
            self.fired = True
            return super().wait(self.late)
        return got


def _ticks_with_a_late_timer(load, clock_threads: int, thread: str) -> tuple[WorldProcess, dict[int, str]]:
    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", steps=24, clock_threads=clock_threads)
    wp.stop = _LateTimer(thread, after=0.3, late=4 * wp.scenario.dt)
    by: dict[int, str] = {}
    publish = wp._publish

    def named(prepared, sensor_pubs, truth_pub):
        by[prepared[0]] = threading.current_thread().name
        publish(prepared, sensor_pubs, truth_pub)

    wp._publish = named
    wp._steps({a: _Pub() for a in wp.ids}, _Pub())
    return wp, by


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_a_clock_thread_on_another_cpu_sends_the_tick_whose_timer_fired_late(load):
    """Realtime on two CPUs: a clock thread on each, the first awake sends the due tick.  One thread's timer
    firing 4 dt late (its vCPU stopped by the host) delays no tick; with one clock thread it does."""
    first = f"clock-{sorted(os.sched_getaffinity(0))[0]}"
    wp, by = _ticks_with_a_late_timer(load, 2, first)
    assert wp.stop.fired and sorted(by) == list(range(1, 25)) and wp.k == 24  # each tick once, in order
    assert set(by.values()) <= {f"clock-{c}" for c in sorted(os.sched_getaffinity(0))[:2]}
    assert wp.overruns == 0, wp.overrun_spans
    one, _ = _ticks_with_a_late_timer(load, 1, threading.current_thread().name)
    assert one.stop.fired and one.overruns >= 1


def test_clock_threads_must_be_at_least_one(load):
    with pytest.raises(ValueError, match="--clock-threads 0"):
        WorldProcess(load("paper-fig1"), Keys("t"), mode="realtime", clock_threads=0)


def test_a_forged_final_does_not_rewrite_the_worlds_score(load):
    """The attack (plain layout): a final on ``av/b/final`` that names b, carrying the truth (MSE
    0.0).  Before the last tick it is refused; after it, the first final of b is scored and a second,
    different one withdraws both (which one is forged cannot be told), and the result names b."""
    import numpy as np

    wp = WorldProcess(load("paper-fig1"), Keys("t"), mode="lockstep", steps=2)
    forged = codec.encode_av_message(codec.AvMessage(3, "b", np.zeros(wp.dim)))
    wp._record(wp.keys.final("b"), "final", forged)
    assert "b" not in wp.finals and wp.decode_errors == 1  # the run is not over
    for _ in range(2):
        _publish_step(wp)
    honest = codec.encode_av_message(codec.AvMessage(3, "a", np.full(wp.dim, 0.5)))
    wp._record(wp.keys.final("a"), "final", honest)
    wp._record(wp.keys.final("a"), "final", honest)  # the same final again: no conflict
    assert wp.finals == {"a"} and np.all(wp.est[2, wp.idx["a"]] == 0.5) and wp.decode_errors == 1
    wp._record(wp.keys.final("b"), "final", codec.encode_av_message(codec.AvMessage(3, "b", np.full(wp.dim, 0.7))))
    wp._record(wp.keys.final("b"), "final", forged)
    assert np.all(np.isnan(wp.est[2, wp.idx["b"]])) and wp.decode_errors == 2
    wp._record(wp.keys.final("b"), "final", forged)  # once withdrawn, no final of b is scored
    assert np.all(np.isnan(wp.est[2, wp.idx["b"]]))
    assert wp.result()["final_conflicts"] == ["b"]
    wp._record(wp.keys.final("c"), "final", codec.encode_av_message(codec.AvMessage(3, "a", np.zeros(wp.dim))))
    assert "c" not in wp.finals  # a final on c's key naming a: refused by the codec, as before
