"""The runs of a campaign: the plan (scenario × grid point × seed × schedule, each with its fault-free twin),
and what one finished run becomes — its phases, one row per AV × HDV × phase, and its MSE series.

A *phase* is a maximal interval of steps with one fault state. Each phase is judged against what the
analysis and the design say of its topology (``TopologyVerdicts``): which AVs can track which HDV,
and — where the design is certified on that topology and no loss or delay degrades it — the closed-form
steady-state MSE the design predicts. A phase's *settled* part starts after the transient the design
predicts (``phase_transient``: the rule of simulate's steady-state figure), so the figures compare like
with like.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.analysis.observability import analyse_network
from itsobs_mesh.campaign.parameters import apply_parameter, design_options
from itsobs_mesh.campaign.schedules import active_kinds, generate_schedule
from itsobs_mesh.campaign.spec import CampaignSpec
from itsobs_mesh.faults import FaultState
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import FaultSpec, Scenario, scenario_from_dict, scenario_to_dict
from itsobs_mesh.sim.metrics import transient_steps
from itsobs_mesh.sim.world import initial_error_ms

SERIES_POINTS = 400  # an MSE series is stored at most this many points long (block means), for the report


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign.

    ``nominal`` runs have no faults: they are the fault-free twins (same scenario, grid point and seed)
    that the faulted runs' MSE ratios are taken against. ``faults`` is the schedule, written out so the
    run can be replayed alone (``campaign replay``).
    """

    run: str
    scenario: str
    seed: int
    point: tuple[tuple[str, Any], ...]
    schedule: str  # "scenario" | "generated" | "schedule-<i>" | "nominal"
    faults: tuple[FaultSpec, ...]
    twin: str | None  # the run id of the fault-free twin (None for a nominal run)

    @property
    def nominal(self) -> bool:
        return self.schedule == "nominal"

    def to_json(self) -> dict:
        return {
            "run": self.run,
            "scenario": self.scenario,
            "seed": self.seed,
            "point": dict(self.point),
            "schedule": self.schedule,
            "faults": [fault_to_dict(f) for f in self.faults],
            "twin": self.twin,
        }


def fault_to_dict(f: FaultSpec) -> dict:
    """A fault as its scenario-file table."""
    return {"at": f.at, "kind": f.kind, **f.to_fields()}


def grid_points(spec: CampaignSpec) -> list[tuple[tuple[str, Any], ...]]:
    """The Cartesian product of the grid axes (one empty point when there is no grid)."""
    if not spec.vary:
        return [()]
    return [tuple(zip([a.path for a in spec.vary], vals)) for vals in itertools.product(*(a.values for a in spec.vary))]


def point_label(point: tuple[tuple[str, Any], ...]) -> str:
    return ", ".join(f"{k}={v}" for k, v in point) if point else "-"


def scenario_at(base: Scenario, point: tuple[tuple[str, Any], ...]) -> Scenario:
    """The scenario with a grid point's parameters applied (``design.*`` ones do not change it)."""
    s = base
    for path, value in point:
        s = apply_parameter(s, path, value)
    return s


def with_faults(s: Scenario, faults: tuple[FaultSpec, ...]) -> Scenario:
    """The scenario with its schedule replaced (validated again by the scenario loader)."""
    d = scenario_to_dict(s)
    d.pop("fault", None)
    if faults:
        d["fault"] = [fault_to_dict(f) for f in faults]
    return scenario_from_dict(d, s.source)


def plan_runs(spec: CampaignSpec) -> list[RunSpec]:
    """Every run of the campaign in a fixed order (so run ids are stable across resumes)."""
    out: list[RunSpec] = []
    counter = itertools.count()

    def new_id() -> str:
        return f"r{next(counter):06d}"

    for base in spec.scenarios:
        for point in grid_points(spec):
            s = scenario_at(base, point)
            for seed in spec.seeds:
                twin_id = new_id()
                out.append(RunSpec(twin_id, base.name, seed, point, "nominal", (), None))
                if spec.generator is not None:
                    sched = generate_schedule(spec.generator, s, seed)
                    out.append(RunSpec(new_id(), base.name, seed, point, "generated", sched, twin_id))
                elif spec.schedules is not None:
                    for i, table in enumerate(spec.schedules):
                        faults = with_faults(s, faults_from_tables(table, s)).faults
                        out.append(RunSpec(new_id(), base.name, seed, point, f"schedule-{i}", faults, twin_id))
                elif s.faults:
                    out.append(RunSpec(new_id(), base.name, seed, point, "scenario", s.faults, twin_id))
    return out


def faults_from_tables(tables: tuple[dict, ...], s: Scenario) -> tuple[FaultSpec, ...]:
    """Fault tables (as ``plan.json`` and campaign files hold them) read and checked by the scenario loader."""
    d = scenario_to_dict(s)
    d["fault"] = list(tables)
    return scenario_from_dict(d, s.source).faults


# ------------------------------------------------------------------------------------------ phases


@dataclass(frozen=True)
class Phase:
    start: int
    end: int
    state: FaultState
    events: tuple[str, ...]

    @property
    def kind(self) -> str:
        return active_kinds(self.state)

    @property
    def degraded(self) -> bool:
        """Loss or delay is active: no closed-form prediction applies."""
        return bool(self.state.loss or self.state.delay_ms)


def run_phases(scenario: Scenario, faults: tuple[FaultSpec, ...], steps: int) -> list[Phase]:
    """The phases of a run: cut at every step where the fault state changes (faults at step k act from k)."""
    base = Network.from_scenario(scenario)
    state = FaultState()
    by_step: dict[int, list[FaultSpec]] = {}
    for f in faults:
        by_step.setdefault(f.at, []).append(f)
    out: list[Phase] = []
    start, events = 1, []
    for k in sorted(by_step):
        if k > steps:
            break
        new = state
        for f in by_step[k]:
            new = new.apply(f, base)
        if new == state and not any(f.kind == "restart" for f in by_step[k]):
            continue
        if k > start:
            out.append(Phase(start, k - 1, state, tuple(events)))
            start, events = k, []
        state = new
        events += [f.describe() for f in by_step[k]]
    out.append(Phase(start, steps, state, tuple(events)))
    return out


@dataclass
class TopologyVerdicts:
    """What analysis and design say of each topology a campaign meets (cached: topologies repeat)."""

    scenario: Scenario
    design: Any
    _cache: dict = field(default_factory=dict)

    def of(self, net: Network) -> dict:
        key = (net.arcs, net.alive)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        from itsobs_mesh.design import certify, steady_state

        report = analyse_network(self.scenario, net, with_pair=False)
        lost = report.lost()
        blocks = hdv_blocks(self.scenario, self.design.weights, net)
        certs = [certify(b, self.design.gains[:, h]) for h, b in enumerate(blocks)]
        rho = max(c.rho for c in certs)
        certified = all(c.certified for c in certs) and rho < 1.0
        predicted = steady_state(self.scenario, self.design, net).mse_hdv if certified else None
        out = {
            "lost": {h: set(avs) for h, avs in lost.items()},
            "certified": certified,
            "rho": rho,
            "predicted": predicted,  # (n, N) or None
            "alive": net.alive,
        }
        self._cache[key] = out
        return out


def phase_transient(scenario: Scenario, phase: Phase, verdict: dict, mse: np.ndarray) -> float:
    """The steps of the phase's transient the design predicts (``metrics.transient_steps``, the rule of
    simulate's steady-state figure, sim/prediction.py): from the error the prior implies in the first
    phase, else from the worst live AV's measured MSE at the phase's start, down to 1 % of the smallest
    predicted steady state; inf when the design does not certify the topology."""
    if not verdict["certified"]:
        return float("inf")
    per_av = verdict["predicted"]
    predicted = np.nanmean(per_av[np.isfinite(per_av).any(axis=1)], axis=1)  # a dead AV's row is all NaN
    finite = predicted[np.isfinite(predicted)]
    if not finite.size:
        return float("inf")
    if phase.start == 1:
        start_ms = initial_error_ms(scenario)
    else:
        row = mse[phase.start - 1]
        start_ms = float(np.nanmax(row)) if np.isfinite(row).any() else float("inf")
    return transient_steps(verdict["rho"], start_ms, float(finite.min()))


def settled_window(phase: Phase, transient: float, min_settled: int) -> tuple[int, int] | None:
    """The steps of a phase after its predicted transient, if at least ``min_settled`` remain."""
    if not np.isfinite(transient):
        return None
    first = phase.start + int(transient)
    if phase.end - first + 1 < min_settled:
        return None
    return first, phase.end


def downsample(series: np.ndarray, points: int = SERIES_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(steps, block means) of a (T, ...) series with NaNs kept as NaN where a whole block is NaN."""
    T = series.shape[0]
    size = max(1, math.ceil(T / points))
    idx = np.arange(0, T, size)
    padded = np.full((len(idx) * size,) + series.shape[1:], np.nan)  # the last block is short: NaN-padded
    padded[:T] = series
    blocks = padded.reshape((len(idx), size) + series.shape[1:])
    finite = np.isfinite(blocks)
    count = finite.sum(axis=1)
    with np.errstate(all="ignore"):  # an all-NaN block is NaN (0 / 0)
        means = np.where(finite, blocks, 0.0).sum(axis=1) / count
    return idx + 1, np.where(count > 0, means, np.nan)


def params_json(point: tuple[tuple[str, Any], ...]) -> str:
    return json.dumps(dict(point), sort_keys=True)


def design_key(scenario: Scenario, point: tuple[tuple[str, Any], ...]) -> str:
    """What a design depends on: the scenario without faults or seed, and the design options."""
    d = scenario_to_dict(with_faults(replace(scenario, seed=0), ()))
    return json.dumps([d, design_options(dict(point))], sort_keys=True, default=str)
