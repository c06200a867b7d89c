"""In-process reference run: the world and every AV's observer step in one loop, faults at their steps.

Uses the very same ``World`` (truth, sensors), ``FaultState`` (what is delivered) and
AV step (``estimation/step.py``) as the distributed runtime, so a lockstep run over Zenoh reproduces it.
Message timing follows docs/design.md §1: at step k AV j's message carries x̂_{j,k-1|k-1} and y_{j,k}.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from itsobs_mesh.analysis.alarms import Alarm, AlarmTracker
from itsobs_mesh.design import Design, default_design
from itsobs_mesh.estimation.fallback import FallbackRule
from itsobs_mesh.estimation.liars import NOMINAL, ForecastPool, forecast_of, step_topology
from itsobs_mesh.estimation.observer import Measurement
from itsobs_mesh.estimation.step import AvStep
from itsobs_mesh.faults import FaultState, topology_changes
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario
from itsobs_mesh.sim.liar_report import liar_records, liars_named
from itsobs_mesh.sim.metrics import diverged_before_end, hdv_errors, last_phase_unbounded, mse, phases
from itsobs_mesh.sim.prediction import phase_predictions
from itsobs_mesh.sim.world import World, initial_estimate


@dataclass(frozen=True)
class SimulationResult:
    scenario: Scenario
    design: Design
    steps: int
    seed: int
    mse: np.ndarray = field(repr=False)  # (steps+1, n), NaN where the AV is dead
    hdv_error: np.ndarray = field(repr=False)  # (steps+1, n, N)
    estimates: np.ndarray = field(repr=False)  # (steps+1, n, Nm)
    truth: np.ndarray = field(repr=False)  # (steps+1, Nm)
    events: tuple[tuple[int, str], ...] = ()
    alarms: tuple[Alarm, ...] = ()
    gate_flags: dict = field(
        default_factory=dict
    )  # {av: {neighbour: steps with a block of its estimate not used}} (gate.py)
    gate_peak: dict = field(default_factory=dict)  # {av: largest ‖ν‖²/threshold its gate saw} (gate.py)
    # (step, av, neighbour it isolated from that step on) in order (liars.py)
    isolations: tuple[tuple[int, str, str], ...] = ()
    liar_peak: dict = field(default_factory=dict)  # {av: largest |δ|/(G σ) of a neighbour it kept} (liars.py)
    suspicions: tuple[tuple[int, str, str], ...] = ()  # (step, av, neighbour): past the threshold, not isolable
    # the spans an AV ran alone, as FallbackSpan.to_json gives them, in step order (estimation/fallback.py)
    fallbacks: tuple[dict, ...] = ()

    def liars(self) -> list[str]:
        """The AVs isolated or suspected, in step order, by an AV not named so far (a liar's own later
        verdicts do not count: the honest AVs it judges run a network the yardstick does not describe)."""
        return liars_named(self.isolations + self.suspicions, self.suspicions)

    def diverged(self) -> list[str]:
        """AVs whose error is growing at the end of the run: their last phase is judged unbounded on its own
        steps (``metrics.phases``: a significant trend and a 10× rise), so a run that merely ends inside a
        transient, or starts tighter than its steady state, is not called diverged."""
        return last_phase_unbounded(self.phases())

    def diverged_earlier(self) -> list[dict]:
        """Divergences in an earlier phase that the run recovered from, while the AV took every step and
        was not blind (``metrics.diverged_before_end``)."""
        av_faults = [(f.at, f.kind, f.av) for f in self.scenario.faults if f.av is not None and f.at <= self.steps]
        return diverged_before_end(self.phases(), [a.to_json() for a in self.alarms], av_faults)

    def phases(self) -> list[dict]:
        bounds: dict[int, list[str]] = {}
        for k, text in self.events:
            bounds.setdefault(k, []).append(text)
        return phases(self.mse, self.scenario.av_ids, sorted(bounds.items()), self.steps)

    def summary(self) -> dict:
        # the steady state is measured after the transient the design predicts (sim/prediction.py)
        predicted = phase_predictions(self.scenario, self.design, self.mse, self.steps)
        per_av = {}
        for a, av in enumerate(self.scenario.av_ids):
            col = self.mse[1:, a]
            finite = col[np.isfinite(col)]
            per_av[av] = {
                "mse_steady": predicted[0]["per_av"][av]["mse_measured"],  # the first (nominal) phase
                "mse_predicted": predicted[0]["per_av"][av]["mse_predicted"],
                "mse_final": float(finite[-1]) if finite.size else None,
                "alive_at_end": bool(np.isfinite(col[-1])),
            }
        isolated = [{"step": k, "av": av, "isolated": j} for k, av, j in self.isolations]
        suspected = [{"step": k, "av": av, "suspected": j} for k, av, j in self.suspicions]
        return {
            "scenario": self.scenario.name,
            "steps": self.steps,
            "seed": self.seed,
            "design": self.design.method,
            "spectral_radius": self.design.spectral_radius,
            "per_av": per_av,
            "diverged": self.diverged(),
            "diverged_earlier": self.diverged_earlier(),
            "phases": self.phases(),
            "steady_state": predicted,
            "events": [{"step": k, "event": e} for k, e in self.events],
            "alarms": [a.to_json() for a in self.alarms],
            "gate_flags": self.gate_flags,
            "gate_peak": self.gate_peak,
            "isolated": isolated,
            "suspected": suspected,
            "liars": self.liars(),
            "liar_records": liar_records(self.scenario, isolated, suspected),
            "liar_peak": self.liar_peak,
            "fallback": list(self.fallbacks),
        }


def simulate(
    scenario: Scenario,
    design: Design | None = None,
    steps: int | None = None,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    gate: bool = True,
    isolate: bool = True,
    tamper: Callable[[int, int, np.ndarray], np.ndarray] | None = None,
    fallback: FallbackRule | None = None,
) -> SimulationResult:
    """Run the scenario in-process: the world, every AV's observer step, the scheduled faults.

    ``gate``: each AV's neighbour gate (gate.py; on, as in the runtime).  ``isolate``: each AV's liar
    detector (liars.py; on by default, as in the runtime; docs/decisions/liars.md); an AV's isolations
    reach its neighbours' forecasts with its next message, as in the runtime (``AvStep.declared``).  ``tamper(k, j, x̂)``: for
    experiments with a compromised vehicle, what AV j's neighbours receive at step k instead of its
    estimate x̂ of step k−1 (its own estimate is not changed).  ``fallback``: each AV runs alone while it
    hears too little by this rule (estimation/fallback.py; opt-in, as in the runtime).
    """
    if scenario.traffic.kind == "sumo":  # moving traffic has its own run: itsobs_mesh/traffic/simulate.py
        from itsobs_mesh.traffic.simulate import simulate_traffic

        return simulate_traffic(scenario, steps, seed, progress)  # type: ignore[return-value]
    steps = scenario.steps if steps is None else steps
    seed = scenario.seed if seed is None else seed
    design = design or default_design(scenario)
    params = design.params(scenario, liars=isolate)
    world = World(scenario, seed)
    av_ids = scenario.av_ids
    n, N, dim = params.n, params.N, params.dim
    base = Network.from_scenario(scenario)
    idx = {a: i for i, a in enumerate(av_ids)}
    in_nbrs = [tuple(j for j in range(n) if j != i and params.hears[i, j]) for i in range(n)]
    deadline_ms = scenario.dt * 1000.0

    est: dict[int, np.ndarray] = {i: initial_estimate(scenario) for i in range(n)}
    # the liar detectors' error covariance forecasts: one per set of declared isolations an AV knows
    forecast = ForecastPool(lambda: forecast_of(params)) if isolate and forecast_of(params) is not None else None
    avs = [AvStep(params, i, gate, isolate, forecast, fallback) for i in range(n)]
    topologies: dict[int, tuple] = {}  # the network of each step, as the forecast reads it (liars.step_topology)
    isolations: list[tuple[int, str, str]] = []
    suspicions: list[tuple[int, str, str]] = []  # crossed the threshold, not isolable (liars.py)
    state = FaultState()
    schedule: dict[int, list] = {}
    for f in scenario.faults:
        schedule.setdefault(f.at, []).append(f)

    mse_out = np.full((steps + 1, n), np.nan)
    err_out = np.full((steps + 1, n, N), np.nan)
    est_out = np.full((steps + 1, n, dim), np.nan)
    truth_out = np.zeros((steps + 1, dim))
    truth_out[0] = world.x
    for i in range(n):
        est_out[0, i] = est[i]
        mse_out[0, i] = mse(est[i], world.x)
        err_out[0, i] = hdv_errors(est[i], world.x, N)
    events: list[tuple[int, str]] = []
    tracker = AlarmTracker(scenario)

    for k in range(1, steps + 1):
        for f in schedule.get(k, []):
            state = state.apply(f, base)
            events.append((k, f.describe()))
            if f.kind == "kill":
                est.pop(idx[f.av], None)
            elif f.kind == "restart":
                est.pop(idx[f.av], None)  # a restarted AV starts from its neighbours' estimates
                avs[idx[f.av]].restart()  # (a new process: it learns its gate again)
        if any(topology_changes(f) for f in schedule.get(k, [])):
            raised, cleared = tracker.update(k, state.network(base))
            events.extend((k, f"alarm: {a.describe()}") for a in raised)
            events.extend((k, f"alarm cleared: {a.describe()}") for a in cleared)
        _, truth, readings = world.step()
        if forecast is not None:
            silent = state.dead | state.paused
            if state == FaultState() and len(est) == n and k not in schedule:
                topologies[k] = NOMINAL
            else:  # an AV without an estimate (restarted, nobody heard yet) sends none either
                waiting = frozenset(av_ids[i] for i in range(n) if i not in est) - silent
                back = frozenset(f.av for f in schedule.get(k, []) if f.kind == "restart")
                quiet, blocked, back = step_topology(state, silent, base.arcs, k, seed, deadline_ms, back)
                blocked |= {a for a in base.arcs if a[0] in waiting and a[1] not in silent}
                topologies[k] = (quiet, blocked, back)
            # (every step's is kept: a declaration takes a forecast back, a resumed AV's may start afresh)
        # what each AV's message of this step declares (its isolations after its step k−1: docs/design.md §10)
        sent = {j: d for j in range(n) if (d := avs[j].declared())} if forecast is not None else {}
        new: dict[int, np.ndarray] = {}
        for i in range(n):
            me = av_ids[i]
            if me in state.dead or me in state.paused:
                continue
            heard: dict[int, np.ndarray] = {}
            meas: dict[int, Measurement] = {}
            if me in readings:
                meas[i] = readings[me]
            for j in in_nbrs[i]:
                if j not in est or not state.delivered((av_ids[j], me), k, seed, deadline_ms):
                    continue
                heard[j] = est[j] if tamper is None else tamper(k, j, est[j])
                if av_ids[j] in readings:
                    meas[j] = readings[av_ids[j]]
            avs[i].at_step(k, topologies.__getitem__, {j: sent[j] for j in heard if j in sent} if sent else None)
            post = avs[i].step(est.get(i), heard, meas)
            isolations.extend((k, me, av_ids[j]) for j in avs[i].last_isolated)
            suspicions.extend((k, me, av_ids[j]) for j in avs[i].last_suspected)
            if post is not None:  # None: a restarted AV that heard nobody yet waits
                new[i] = post
        est.update(new)
        truth_out[k] = truth
        for i, e in est.items():
            est_out[k, i] = e
            mse_out[k, i] = mse(e, truth)
            err_out[k, i] = hdv_errors(e, truth, N)
        if progress is not None:
            progress(k, steps)
    flags = {av_ids[i]: {av_ids[j]: c for j, c in s.gate_flags.items()} for i, s in enumerate(avs) if s.gate_flags}
    peaks = {av_ids[i]: s.gate_peak for i, s in enumerate(avs)} if gate else {}
    liar_peaks = {av_ids[i]: s.liar_peak for i, s in enumerate(avs)} if isolate else {}
    spans = [span.to_json(av_ids[i], scenario.hdv_ids) for i, s in enumerate(avs) for span in s.fallback_spans]
    spans.sort(key=lambda r: (r["start_step"], av_ids.index(r["av"])))
    return SimulationResult(
        scenario,
        design,
        steps,
        seed,
        mse_out,
        err_out,
        est_out,
        truth_out,
        tuple(events),
        tuple(tracker.alarms),
        flags,
        peaks,
        tuple(isolations),
        liar_peaks,
        tuple(suspicions),
        tuple(spans),
    )
