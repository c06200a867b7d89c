"""One AV of a moving-traffic run: the protocol machine of ``core.py`` with the CI-diffusion step.

What differs from a fixed network (docs/design.md §9): any other AV may be in range, so the AV listens
to every other AV's ``av/<j>/msg``, but at step k it waits for and uses exactly the senders its tick
names (the world's radio: the arcs that deliver this step, faults applied) and ignores every other
message.  Its message of step k is a :class:`codec.BeliefMessage` (its CI posterior of k−1 and its
range readings of step k); its step is ``estimation/ci_diffusion.ci_diffusion_step``, the function
``simulate`` calls, on its own posterior, the senders' posteriors and every reading it holds.  A tick
that says it is not on the road (not yet, no more, or paused by a fault) makes it keep its belief; the
first such tick after a step it took still carries its posterior to the world, which scores it.  Until
it has taken a step (a restarted process, or one not yet on the road) its messages say they are ``fresh``:
its belief is the initial one, no posterior for the world to score.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from itsobs_mesh.estimation.ci_diffusion import Belief, FilterModel, ci_diffusion_step
from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.agent.core import Action, AgentCore, Phase, Publish, PublishFinal, _Heard
from itsobs_mesh.runtime.agent.inbox import STALE_KEEP, Inbox

if TYPE_CHECKING:
    from itsobs_mesh.scenario import Scenario


@dataclass(frozen=True)
class TrafficSetup:
    """What an agent of a moving-traffic run needs of its scenario.

    Parameters
    ----------
    name : str
        The scenario's name (the default run id).
    av_ids, hdv_ids : tuple[str, ...]
        Every AV and tracked HDV, in scenario order.
    dt : float
        The step, s.
    seed : int
        The scenario's seed.
    model : FilterModel
        The motion model every AV's filter assumes and the measured state indices.
    """

    name: str
    av_ids: tuple[str, ...]
    hdv_ids: tuple[str, ...]
    dt: float
    seed: int
    model: FilterModel = field(repr=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(N, m, p): HDVs, state size per HDV, readings per HDV."""
        return len(self.hdv_ids), self.model.m, len(self.model.measured)

    @classmethod
    def from_scenario(cls, scenario: "Scenario") -> "TrafficSetup":
        from itsobs_mesh.scenario import ScenarioError
        from itsobs_mesh.traffic.sensing import sensing_plan

        try:
            plan = sensing_plan(scenario)
            fm = FilterModel.from_model(scenario.motion_model(), scenario.model.input.variance, plan.indices)
        except ValueError as exc:
            raise ScenarioError(scenario.source, "model.kind", str(exc)) from None
        return cls(scenario.name, scenario.av_ids, scenario.hdv_ids, scenario.dt, scenario.seed, fm)


TrafficSetup.__module__ = "itsobs_mesh.runtime.agent"  # pickled under the package's public name


class TrafficAgentCore(AgentCore):
    """:class:`AgentCore` on a moving-traffic run (see the module docstring); ``setup`` a :class:`TrafficSetup`."""

    def _init_observer(self, setup: TrafficSetup) -> None:
        N, m, p = setup.shape
        self.fm = setup.model
        self.in_nbrs = tuple(a for a in self.ids if a != self.me)  # whoever comes in range
        self.out_nbrs = self.in_nbrs
        self.dim = None
        self.params = None
        self.belief = Belief.initial(self.fm, N)
        self._no_readings = np.full((N, p), np.nan)
        self._no_sigma = np.ones(N)
        self._stepped = False  # took the step before: its next message carries a posterior the world scores
        self._took_step = False  # took any step (or predicted one): its belief is a posterior, not the initial one
        self.active_steps = 0

        def decode(payload: bytes, sender: str) -> codec.BeliefEnvelope:  # its numbers: at the step, all at once
            return codec.decode_belief_envelope(payload, sender=sender, hdvs=N, m=m, p=p)

        self.inbox = Inbox(self.me, None, traffic=(N, p), decode=decode, in_order=True)

    def on_message(self, key: str, payload: bytes, now: float) -> None:
        """As :meth:`AgentCore.on_message`, but a message its tick of that step does not name (its arc does not
        deliver), or of a step already finished (in lockstep the AV waits for every sender it names), is
        counted as ``unused`` and not even decoded: an AV hears every other AV, most of them out of range."""
        step = codec.peek_av_step(payload)
        sender = self._sender_of.get(key)
        if step is not None and sender is not None:
            if self.k - STALE_KEEP < step <= self.k:
                self.counters.unused += 1
                return
            st = self._step
            tick = st.reading if st is not None and st.reading.step == step else self.inbox.ticks.get(step)
            if tick is not None and sender not in tick.traffic.senders:  # not decoded: its arc does not deliver
                self.counters.unused += 1
                return
        super().on_message(key, payload, now)

    def inbound_key(self, j: str) -> str:
        """Only the messages j puts to this AV (when its radio reaches it), not j's to the world."""
        return self.keys.to(j, self.me)

    def _observer_status(self) -> dict:
        # no fallback: the CI filter with no neighbour is the local Kalman filter already
        return {"certificate": None, "gate_flags": {}, "fallback": [], "active_steps": self.active_steps}

    def _candidates(self) -> tuple[str, ...]:
        return self._step.reading.traffic.senders

    def _catch_up(self, step: int, nxt: int) -> None:
        """Realtime, behind the world's clock: skip to the tick of ``nxt``.  The steps skipped that the AV
        was on the road in are predicted without readings or neighbours (its belief stays on the world's
        clock), and their misses are the senders those ticks named (not every other AV)."""
        skipped = [self.inbox.ticks.get(s) for s in range(step, nxt)]
        named = sum(len(t.traffic.senders) for t in skipped if t is not None and t.traffic.active)
        super()._catch_up(step, nxt)
        self.fresh = False  # a CI belief needs no neighbour to start from: a (re)joining AV has its own
        if not self.started:
            return
        c = self.counters
        c.deadline_misses += named - (nxt - step) * len(self.in_nbrs)
        for t in skipped:
            if t is not None and t.traffic.active:
                self.belief = ci_diffusion_step(self.fm, self.belief, [], self._no_readings[:0], self._no_sigma[:0])
                self.counters.predicted_only += 1
                self._took_step = True

    def _message(self, r: codec.SensorReading, fresh: bool = False) -> codec.BeliefMessage:
        t = r.traffic
        y, sigma = (t.readings, t.sigma) if t.active else (self._no_readings, self._no_sigma)
        b = self.belief
        # no step taken yet (on the road late, or a restarted process): its initial belief is no posterior
        return codec.BeliefMessage(
            r.step, self.me, b.info, b.vec, b.known, y, sigma, trace=b.trace, fresh=not self._took_step
        )

    def _begin_wait(self, now: float, out: list[Action]) -> None:
        st = self._step
        r = st.reading
        if r.traffic.active or self._stepped:  # to the world, and to every AV in range
            out.append(Publish(self._message(r), to=r.traffic.receivers))
            self.counters.published += 1
        wait = self._realtime_wait(r) if r.deadline_ms > 0 else self.config.stall_timeout
        st.deadline = st.t_tick + wait
        st.t_wait = now
        self.phase = Phase.NEIGHBOURS

    def _finish_step(self, now: float, out: list[Action]) -> None:
        st = self._step
        r, step, t = st.reading, st.reading.step, st.reading.traffic
        self.counters.wait_nbrs_s += max(0.0, now - st.t_wait)
        used = _Heard()
        unheard = set(st.unheard)
        if t.active:
            envelopes = []
            for j in t.senders:  # in scenario order, as simulate stacks them
                e = st.got.get(j)
                if e is None:  # not heard in time: awaited and missed, or not awaited (its token went)
                    if j in unheard:
                        used.missed.append(j)
                    else:
                        used.gone += 1
                    continue
                envelopes.append(e)
            batch, errors = codec.decode_belief_batch(envelopes)  # every sender's numbers checked at once
            for i, why in errors.items():
                self._bad(self.inbound_key(envelopes[i].sender), why)
            used.heard.extend(e.sender for i, e in enumerate(envelopes) if i not in errors)
            if batch is None:
                readings, sigma = t.readings[None], t.sigma[None]
            else:
                readings = np.concatenate([t.readings[None], batch.readings])
                sigma = np.concatenate([t.sigma[None], batch.sigma])
            # the batch: what fusion reads of a Belief (tr P as each sender computed it), stacked
            self.belief = ci_diffusion_step(self.fm, self.belief, batch, readings, sigma)
            self.active_steps += 1
            self._took_step = True
        self._stepped = t.active
        self.k = step
        self.inbox.drop_messages_through(step)
        self._account(st, used)
        self.absent_last = tuple(j for j in t.senders if j not in used.heard)
        if step == r.steps:
            b = self.belief
            out.append(
                PublishFinal(
                    codec.BeliefMessage(
                        step + 1, self.me, b.info, b.vec, b.known, self._no_readings, self._no_sigma, trace=b.trace
                    )
                )
            )
            self.done = True
        self._step = None
        self.phase = Phase.TICK
        self._idle_since = now

    def prepare(self) -> None:
        """Every codec path and the CI step once before the clock starts (as ``AgentCore.prepare``);
        changes no state the run uses."""
        N, m, p = self.setup.shape
        b = self.belief
        payload = codec.encode_belief_message(
            codec.BeliefMessage(1, self.me, b.info, b.vec, b.known, self._no_readings, self._no_sigma)
        )
        batch, _ = codec.decode_belief_batch([self.inbox.decode(payload, self.me)])
        ci_diffusion_step(self.fm, b, batch, self._no_readings[None], self._no_sigma[None])
        tick = codec.SensorReading(
            1, self.me, 1, None, 0.0, 0.0, 0, (), codec.TrafficTick(True, (), self._no_readings, self._no_sigma)
        )
        codec.decode_sensor(codec.encode_sensor(tick), av=self.me, traffic=(N, p))
