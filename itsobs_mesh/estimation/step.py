"""One AV's observer step: what it heard → the liar detector → the neighbour gate → its posterior
(docs/design.md §1).

The one implementation of an AV's step, called by the in-process simulator (``sim/simulate.py``) and by
the Zenoh agent (``runtime/agent/core.py``), so a lockstep run reproduces ``simulate`` exactly.

Inputs of step k of AV i, all explicit (no globals, no clock, no I/O):

* ``own`` — x̂_{i,k-1|k-1}, AV i's own posterior of the step before, or None when it has none (it
  restarts from its neighbours' estimates: restarted, joined a running run, cut off for long);
* ``heard`` — {j: x̂_{j,k-1|k-1}} the in-neighbours' posteriors that reached AV i (the caller decides
  what is delivered: links down, loss, delay, a restarting neighbour's fresh message — none of that
  is in here);
* ``readings`` — {l: Measurement} the readings of step k AV i holds: its own (l = i) and those its
  heard neighbours' messages carry.

AV indices are those of ``ObserverParams.av_ids``.  The weights are renormalised over who was heard
(``observer.StepPlans``).  With ``gate=True`` the neighbours' estimates first pass AV i's
:class:`~itsobs_mesh.estimation.gate.NeighbourGate` (not when ``own`` is None: a restarting AV has no
yardstick).  Before the gate, with ``isolate=True`` (the default), AV i's
:class:`~itsobs_mesh.estimation.liars.LiarDetector` judges each heard estimate against its own,
propagated by the model, with the threshold the error covariance forecast of that step gives
(:meth:`AvStep.at_step` hands it the step and its network); a neighbour it isolates is, from that step
on, not heard at all (neither its estimate nor the reading its message carries).  On an honest run
neither fires, and the step is exactly the certified observer's.  The gate and the detector keep state (its innovation scales, the flag counts), so one :class:`AvStep`
belongs to one AV for its whole life (a restarted AV gets a new one, or :meth:`AvStep.restart`).

Example
-------
>>> import numpy as np
>>> from itsobs_mesh.estimation.observer import ObserverParams
>>> A = np.array([[[1.0]]]); W = np.full((1, 2, 2), 0.5); K = np.full((2, 1, 1, 1), 0.5)
>>> params = ObserverParams(("a", "b"), ("h",), A, W, K, np.ones((2, 2), bool))
>>> step = AvStep(params, 0)
>>> step.step(np.array([1.0]), {1: np.array([3.0])}, {})   # nobody measures: the weighted prior
array([2.])
>>> step.last_flagged, step.gate_flags
((), {})
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from itsobs_mesh.estimation.fallback import Fallback, FallbackRule, FallbackSpan, LocalFilter
from itsobs_mesh.estimation.gate import NeighbourGate
from itsobs_mesh.estimation.liars import DisagreementForecast, ForecastPool, LiarDetector, forecast_of
from itsobs_mesh.estimation.observer import Measurement, ObserverParams, StepPlans


@dataclass
class _GateState:
    """What an AvStep changes as it runs: its gate (None when off) and the gate's last verdict."""

    gate: NeighbourGate | None = None
    last_flagged: tuple[int, ...] = ()
    liars: LiarDetector | None = None
    last_isolated: tuple[int, ...] = ()
    last_suspected: tuple[int, ...] = ()
    forecast: DisagreementForecast | None = None
    forecast_row: object = True  # the forecast σ of this AV's row for the coming step (LiarDetector.judge)
    k: int = 0  # the step about to be taken (at_step)
    cuts: dict = field(default_factory=dict)  # the isolations this AV knows: arc (liar, isolator) → first step
    first_cut: dict = field(default_factory=dict)  # isolator → the step of its (one) verdict, as declared
    fallback: Fallback | None = None  # running alone when it hears too little (fallback.py)


@dataclass(frozen=True)
class AvStep:
    """AV ``i``'s observer step with its gate.

    Parameters
    ----------
    params : ObserverParams
        The model blocks, weights W and gains K of the run (AV i uses row i).
    i : int
        The AV's index in ``params.av_ids``.
    gate : bool
        Gate the neighbours' estimates (``NeighbourGate``; on in the runtime and by default in simulate).
    isolate : bool
        Isolate neighbours whose estimates disagree with AV i's beyond what the design predicts
        (``LiarDetector``; on by default, never on without ``params.disagreement_sd``: ``Design.params``
        with ``liars=True`` computes it).
    forecast : ForecastPool, DisagreementForecast or None
        The run's error covariance forecasts, shared by the AVs of an in-process run that know the same
        declared isolations (a pool); None: this AvStep makes its own (an agent process) at its first
        :meth:`at_step`.
    fallback : FallbackRule or None
        Run alone (``estimation/fallback.py``: a local Kalman filter on the AV's own readings) while it
        hears too little by this rule; None (the default): never.  Needs :meth:`at_step` before each step.

    Attributes
    ----------
    last_flagged : tuple[int, ...]
        The neighbours of which a block was not used at the last step (the gate's verdict).
    gate_flags : dict[int, int]
        Per neighbour, how many steps it was flagged so far.
    last_isolated : tuple[int, ...]
        The neighbours isolated at the last step.
    last_suspected : tuple[int, ...]
        The neighbours that crossed the threshold at the last step but whose loss the design does not
        survive: named, still used.
    isolated : dict[int, int]
        Every neighbour isolated so far → the step (this AvStep's count of steps judged) it was.
    """

    params: ObserverParams = field(repr=False)
    i: int
    gate: bool = True
    isolate: bool = True
    forecast: ForecastPool | DisagreementForecast | None = field(default=None, repr=False, compare=False)
    fallback: FallbackRule | None = None
    _plans: StepPlans = field(init=False, repr=False, compare=False)
    _state: _GateState = field(init=False, repr=False, compare=False)
    _index: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_plans", StepPlans(self.params, self.i))
        object.__setattr__(self, "_state", _GateState())
        object.__setattr__(self, "_index", {a: i for i, a in enumerate(self.params.av_ids)})
        self.restart()

    def restart(self) -> None:
        """Forget what the gate learnt (a new process: it learns its yardstick again)."""
        # the one place the gate is made: its threshold's inputs go here
        self._state.gate = NeighbourGate.for_params(self.params) if self.gate else None
        self._state.last_flagged = ()
        sd = self.params.disagreement_sd
        self._state.liars = (
            LiarDetector(self.i, self.params.A, sd[self.i], isolable=self.params.isolable)
            if self.isolate and sd is not None
            else None
        )
        self._state.last_isolated = self._state.last_suspected = ()
        self._state.forecast = None if isinstance(self.forecast, ForecastPool) else self.forecast
        self._state.forecast_row = True
        self._state.cuts, self._state.first_cut = {}, {}
        rule, nbrs = self.fallback, int(self.params.hears[self.i].sum()) - int(self.params.hears[self.i, self.i])
        before = self._state.fallback
        self._state.fallback = None if rule is None else Fallback(rule, nbrs, LocalFilter(self.params, self.i))
        if before is not None and self._state.fallback is not None:  # a restart: its window starts again,
            if before.alone:  # the spans so far stay (one ends at the step before the restart)
                before.spans[-1].end = self._state.k
            self._state.fallback.spans = before.spans

    def at_step(self, k: int, topology_of, declared: Mapping[int, tuple] | None = None) -> None:
        """The step about to be taken, the network of every step so far (``topology_of(step)`` →
        ``liars.Topology``) and the isolations the messages of this step declare (``declared``: {j: the
        ``declared()`` of the message AV j sent at this step} of the neighbours heard): the detector's
        threshold of step k is the forecast's (``liars.py``) on the network as those declarations cut it.
        A declaration changes nothing but the forecast: it never isolates or drops anyone."""
        st, p = self._state, self.params
        st.k = k
        if st.liars is None or p.error_dynamics is None or p.initial_cov is None:
            return
        if declared:
            self._learn(declared)
        if isinstance(self.forecast, ForecastPool):
            st.forecast = self.forecast.get(st.cuts, k)
        else:
            if st.forecast is None:  # a process of its own: a forecast of its own, from the step it starts at
                st.forecast = forecast_of(p, max(k - 1, 0))
            if st.cuts:
                st.forecast.declare(st.cuts)
        sd = st.forecast.sd(k, topology_of)
        if sd is not None and p.av_ids[self.i] in topology_of(k)[0]:
            sd = None  # silent by the fault timeline (a paused agent finishing its step late): nothing is judged
        st.forecast_row = None if sd is None else sd[self.i]

    def declared(self) -> tuple[tuple[str, str, int], ...]:
        """The isolations this AV's next message declares: (liar, isolator, first step cut) of its own
        verdicts and of those its neighbours declared to it (``codec.AvMessage.cuts``)."""
        return tuple(sorted((a, b, s) for (a, b), s in self._state.cuts.items()))

    def _learn(self, declared: Mapping[int, tuple]) -> None:
        """Take in the isolations neighbours declare (not those of a neighbour this AV isolated): an arc of the
        scenario's network, from a step before the current one; per isolator only the cuts of its earliest
        declared step (an honest detector gives its verdicts at one step, then stops judging)."""
        st, p = self._state, self.params
        index = self._index
        mine = st.liars.isolated() if st.liars is not None else ()
        for j, cuts in declared.items():
            if j in mine or not cuts:
                continue
            for a, b, s in cuts:
                ia, ib = index.get(a), index.get(b)
                if ia is None or ib is None or ia == ib or not p.hears[ib, ia] or not 0 < s < st.k:
                    continue
                first = st.first_cut.get(b)
                if first is not None and s > first:
                    continue
                if first is not None and s < first:  # an earlier verdict of b: its later claims go
                    st.cuts = {arc: t for arc, t in st.cuts.items() if arc[1] != b}
                st.first_cut[b] = s
                st.cuts[(a, b)] = s

    @property
    def alone(self) -> bool:
        """Whether the last step ran alone (``fallback.py``)."""
        fb = self._state.fallback
        return fb is not None and fb.alone

    @property
    def fallback_spans(self) -> list[FallbackSpan]:
        """The steps this AvStep ran alone (``fallback.py``), in order (kept through a restart)."""
        fb = self._state.fallback
        return [] if fb is None else list(fb.spans)

    @property
    def last_flagged(self) -> tuple[int, ...]:
        return self._state.last_flagged

    @property
    def gate_peak(self) -> float:
        """The largest ‖ν‖² / threshold the gate has seen (how near an honest run came to being gated)."""
        g = self._state.gate
        return g.peak if g is not None else 0.0

    @property
    def gate_flags(self) -> dict[int, int]:
        g = self._state.gate
        return dict(g.flagged) if g is not None else {}

    @property
    def last_isolated(self) -> tuple[int, ...]:
        return self._state.last_isolated

    @property
    def last_suspected(self) -> tuple[int, ...]:
        return self._state.last_suspected

    @property
    def isolated(self) -> dict[int, int]:
        d = self._state.liars
        return {} if d is None else {j: int(d.isolated_at[j]) for j in d.isolated()}

    @property
    def liar_peak(self) -> float:
        d = self._state.liars
        return d.peak if d is not None else 0.0

    def cached(self) -> dict[str, tuple]:
        """What the step has built and cached so far, by identity ({"plans": …, "gate": …}): two equal
        results mean nothing was rebuilt in between (see :meth:`prepare`)."""
        g = self._state.gate
        return {
            "plans": tuple((k, id(v)) for k, v in self._plans._plans.items()),
            "gate": tuple((k, id(v)) for k, v in g._cache.items()) if g is not None else (),
        }

    def step(
        self,
        own: np.ndarray | None,
        heard: Mapping[int, np.ndarray],
        readings: Mapping[int, Measurement],
    ) -> np.ndarray | None:
        """x̂_{i,k|k} from ``own`` = x̂_{i,k-1|k-1} (or None), ``heard`` = {j: x̂_{j,k-1|k-1}} and ``readings``
        of step k (see the module docstring); None when there is nothing to predict from (no estimate of
        its own and nobody heard: the AV keeps waiting)."""
        st = self._state
        st.last_flagged = ()
        st.last_isolated = st.last_suspected = ()
        fb = st.fallback
        if fb is not None and fb.observe(st.k, sum(1 for j in heard if j != self.i), own is not None):
            return fb.step(own, readings.get(self.i))  # alone: its own readings through the model
        if st.liars is not None:
            if own is not None:
                survives = None if st.forecast is None or st.forecast_row is True else st.forecast.survives
                st.last_isolated, st.last_suspected = st.liars.judge(own, heard, st.forecast_row, survives)
                if st.last_isolated:  # declared in this AV's messages from the next step on (at_step)
                    me = self.params.av_ids[self.i]
                    for j in st.last_isolated:
                        st.cuts[(self.params.av_ids[j], me)] = st.k
                    st.first_cut[me] = st.k
            out = st.liars.isolated()
            if out:  # an isolated neighbour is not heard: neither its estimate nor its reading
                heard = {j: x for j, x in heard.items() if j not in out}
                readings = {l: q for l, q in readings.items() if l not in out}
        estimates = self._estimates(own, heard)
        if not estimates:
            return None
        if st.gate is not None and own is not None:
            estimates, flagged = st.gate.filter(self.params.A, self.i, estimates, readings)
            st.last_flagged = tuple(flagged)
        return self._plans.posterior(estimates, readings)

    def prepare(
        self, own: np.ndarray | None, heard: Mapping[int, np.ndarray], readings: Mapping[int, Measurement]
    ) -> None:
        """Build the caches :meth:`step` will use for these senders and sensors (the observer's plan, the
        gate's structure) without judging anyone or changing any state; values do not matter, only who
        is in ``heard``/``readings`` and the readings' (C, R) objects."""
        estimates = self._estimates(own, heard)
        if not estimates:
            return
        g = self._state.gate
        if g is not None and own is not None:
            g.prepare(self.params.A, self.i, estimates, readings)
        self._plans.step(estimates, readings)

    def _estimates(self, own: np.ndarray | None, heard: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        estimates: dict[int, np.ndarray] = {} if own is None else {self.i: own}
        for j, x in heard.items():
            if j != self.i:
                estimates[j] = x
        return estimates
