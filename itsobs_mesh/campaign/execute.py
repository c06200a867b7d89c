"""Running a campaign's runs and turning each into results: rows, a downsampled MSE series, violations.

The unit of work is a *group*: one fault-free twin and the faulted runs that are compared with it (same
scenario, grid point and seed), so every ratio to nominal is computed where both runs are at hand. A
group runs on the in-process engine (``sim``: ``simulate`` of each run; many groups at once are stepped
together by campaign/batch.py) or on the Zenoh runtime (``runtime``: campaign/runtime_engine.py).
Groups are independent: a pool of worker processes or a Dask cluster can run them in any order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from itsobs_mesh.campaign.invariants import Violation, check_run
from itsobs_mesh.campaign.runs import (
    RunSpec,
    TopologyVerdicts,
    downsample,
    params_json,
    phase_transient,
    point_label,
    run_phases,
    settled_window,
    with_faults,
)
from itsobs_mesh.campaign.spec import InvariantSettings
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario


@dataclass(frozen=True)
class RunData:
    """What an engine hands back for one run: the per-HDV error series, the MSE series, the alarms."""

    hdv_error: np.ndarray  # (steps+1, n, N), NaN where the AV is dead
    mse: np.ndarray  # (steps+1, n)
    alarms: list[dict]
    estimates: np.ndarray | None = None  # (steps+1, n, Nm), kept only when an engine needs to compare


@dataclass(frozen=True)
class Group:
    """One fault-free twin and the runs compared with it; everything a worker needs to run them."""

    scenario: Scenario  # with the grid point applied, no faults
    design: Any
    twin: RunSpec
    runs: tuple[RunSpec, ...]  # faulted runs (may be empty)
    campaign: str
    settings: InvariantSettings
    steps: int


@dataclass(frozen=True)
class GroupResult:
    rows: list[dict]
    series: dict[str, dict]  # run id -> {"steps": [...], "mse": [[...] per AV]}
    violations: list[Violation]
    runs: list[dict]  # RunSpec.to_json of each run of the group


def simulate_run(scenario: Scenario, design: Any, run: RunSpec, steps: int) -> RunData:
    """The in-process engine: ``simulate`` of the run's scenario, schedule and seed."""
    from itsobs_mesh.sim.simulate import simulate

    # campaigns run without the liar detector, as the batched engine does (README "Campaigns")
    r = simulate(with_faults(scenario, run.faults), design, steps=steps, seed=run.seed, isolate=False)
    return RunData(r.hdv_error, r.mse, [a.to_json() for a in r.alarms])


def evaluate_group(group: Group, data: dict[str, RunData], verdicts: TopologyVerdicts | None = None) -> GroupResult:
    """Rows, series and invariant violations of a finished group (``data`` by run id); ``verdicts``: a cache
    of the group's scenario and design shared with other groups of them (topologies recur)."""
    s = group.scenario
    if verdicts is None:
        verdicts = TopologyVerdicts(s, group.design)
    base = Network.from_scenario(s)
    rows: list[dict] = []
    series: dict[str, dict] = {}
    violations: list[Violation] = []
    twin = data[group.twin.run]
    for run in (group.twin, *group.runs):
        d = data[run.run]
        phases = run_phases(s, run.faults, group.steps)
        vs = [verdicts.of(ph.state.network(base)) for ph in phases]
        violations += check_run(s, run, phases, vs, d.hdv_error, d.mse, d.alarms, group.settings)
        for ph, v in zip(phases, vs):
            win = settled_window(ph, phase_transient(s, ph, v, d.mse), 1)
            lo, hi = win if win is not None else (ph.start + (ph.end - ph.start) // 2, ph.end)
            means = _finite_means(d.hdv_error[lo : hi + 1])
            nominals = means if d is twin else _finite_means(twin.hdv_error[lo : hi + 1])
            for a, av in enumerate(s.av_ids):
                for h, hdv in enumerate(s.hdv_ids):
                    alive = av in v["alive"]
                    value = means[a][h] if alive else None
                    nominal = nominals[a][h]
                    pred = v["predicted"]
                    rows.append(
                        {
                            "campaign": group.campaign,
                            "run": run.run,
                            "scenario": run.scenario,
                            "seed": run.seed,
                            "params": params_json(run.point),
                            "point": point_label(run.point),
                            "schedule": run.schedule,
                            "phase": phases.index(ph),
                            "start_step": ph.start,
                            "end_step": ph.end,
                            "settled_from": lo,
                            "settled": win is not None,
                            "fault_kind": ph.kind,
                            "events": "; ".join(ph.events),
                            "av": av,
                            "hdv": hdv,
                            "alive": alive,
                            "trackable": alive and av not in v["lost"].get(hdv, set()),
                            "mse": value,
                            "mse_nominal": nominal,
                            "ratio_to_nominal": (value / nominal) if value is not None and nominal else None,
                            "predicted": float(pred[a, h]) if pred is not None and alive else None,
                            "rho": float(v["rho"]),
                        }
                    )
        steps_axis, mse_ds = downsample(d.mse[1:])
        series[run.run] = {"steps": steps_axis.tolist(), "mse": mse_ds.T.tolist()}
    return GroupResult(rows, series, violations, [r.to_json() for r in (group.twin, *group.runs)])


def _finite_means(seg: np.ndarray) -> list[list[float | None]]:
    """Per (AV, HDV) of a (T, n, N) window: the mean of its finite values, None where it has none."""
    finite = np.isfinite(seg)
    count = finite.sum(axis=0)
    total = np.where(finite, seg, 0.0).sum(axis=0)
    with np.errstate(all="ignore"):
        mean = total / count
    return [[float(x) if c else None for x, c in zip(row, crow)] for row, crow in zip(mean, count)]


def run_group(group: Group, engine: str = "sim", runtime_options: dict | None = None) -> GroupResult:
    """Run one group on an engine and evaluate it (what a pool worker or a Dask task executes)."""
    if engine == "runtime":
        from itsobs_mesh.runtime.campaign_engine import runtime_group_data

        data, extra = runtime_group_data(group, runtime_options or {})
        result = evaluate_group(group, data)
        return GroupResult(result.rows, result.series, result.violations + extra, result.runs)
    data = {r.run: simulate_run(group.scenario, group.design, r, group.steps) for r in (group.twin, *group.runs)}
    return evaluate_group(group, data)
