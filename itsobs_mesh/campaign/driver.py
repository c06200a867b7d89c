"""Running a whole campaign: plan, design once per scenario × grid point, run the groups (here, in a pool
of worker processes, or on a Dask cluster), write each as it finishes, summarise.

``run_campaign`` is the library entry point behind ``itsobs-mesh campaign``; ``replay_scenario`` is the
one behind ``itsobs-mesh campaign replay``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from itsobs_mesh.campaign.execute import Group, GroupResult, run_group
from itsobs_mesh.campaign.parameters import design_options
from itsobs_mesh.campaign.results import (
    CampaignDirError,
    consolidate,
    done_groups,
    read_extras,
    read_plan,
    write_part,
    write_plan,
)
from itsobs_mesh.campaign.runs import RunSpec, design_key, plan_runs, scenario_at, with_faults
from itsobs_mesh.campaign.spec import CampaignSpec
from itsobs_mesh.campaign.summary import summarize
from itsobs_mesh.scenario import Scenario, load_scenario, scenario_from_dict, scenario_to_dict, scenario_to_toml

ENGINES = ("sim", "runtime")
CONSOLIDATE_EVERY_S = 2.0


@dataclass(frozen=True)
class Progress:
    """What a campaign reports as it goes (to a progress bar)."""

    groups_done: int
    groups_total: int
    runs_done: int
    runs_total: int
    failures: int
    elapsed_s: float


def _design(scenario: Scenario, point: tuple) -> Any:
    from itsobs_mesh.design import design_scenario

    opts = design_options(dict(point))
    weights = opts.get("weights")
    effort = opts.get("effort", "fast")
    return design_scenario(scenario, weights, effort=effort)


def build_groups(spec: CampaignSpec, steps_override: int | None = None) -> tuple[list[RunSpec], list[Group]]:
    """The runs and their groups, with one design per distinct scenario × grid point (computed here)."""
    runs = plan_runs(spec)
    by_name = {s.name: s for s in spec.scenarios}
    designs: dict[str, Any] = {}
    groups: list[Group] = []
    current: list[RunSpec] = []

    def close() -> None:
        if not current:
            return
        twin, rest = current[0], tuple(current[1:])
        s = with_faults(scenario_at(by_name[twin.scenario], twin.point), ())
        key = design_key(s, twin.point)
        if key not in designs:
            designs[key] = _design(s, twin.point)
        steps = steps_override or s.steps
        groups.append(Group(s, designs[key], twin, rest, spec.name, spec.invariants, steps))
        current.clear()

    for r in runs:
        if r.nominal:
            close()
        current.append(r)
    close()
    return runs, groups


def _plan_json(spec: CampaignSpec, runs: list[RunSpec], groups: list[Group], engine: str) -> dict:
    return {
        "campaign": spec.name,
        "source": str(Path(spec.source).resolve()) if spec.source != "<memory>" else spec.source,
        "scenarios": {s.name: str(Path(s.source).resolve()) for s in spec.scenarios},
        "steps": {s.name: s.steps for s in spec.scenarios},
        "engine": engine,
        "liar_detector": "off",  # campaigns run without it on every engine (README "Campaigns")
        "groups": [[g.twin.run, *(r.run for r in g.runs)] for g in groups],
        "runs": [r.to_json() for r in runs],
    }


def run_campaign(
    spec: CampaignSpec,
    out: str | Path,
    *,
    jobs: int = 1,
    engine: str = "sim",
    resume: bool = False,
    cluster: str | None = None,
    progress: Callable[[Progress], None] | None = None,
    runtime_options: dict | None = None,
) -> dict:
    """Run (or resume) a campaign into ``out``; returns its summary (also written to ``out/summary.json``)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    out = Path(out)
    runs, groups = build_groups(spec)
    plan = _plan_json(spec, runs, groups, engine)
    if (out / "plan.json").exists():
        if not resume:
            raise CampaignDirError(f"{out}: already holds a campaign (use --resume to continue it, or another -o)")
        old = read_plan(out)
        if old.get("runs") != plan["runs"]:
            raise CampaignDirError(f"{out}: holds a different campaign ({old.get('campaign')!r}); cannot resume")
    elif resume and out.exists() and any(out.iterdir()):
        raise CampaignDirError(f"{out}: not a campaign directory (no plan.json)")
    write_plan(out, plan)
    if engine == "runtime":
        runtime_options = {"workdir": str(out), **(runtime_options or {})}
    done = done_groups(out)
    pending = [(i, g) for i, g in enumerate(groups) if i not in done]
    t0 = time.monotonic()
    state = {"groups": len(done), "runs": sum(1 + len(groups[i].runs) for i in done), "failures": 0}
    for extra in read_extras(out):
        state["failures"] += len(extra["violations"])
    last = [0.0]

    def finished(index: int, result: GroupResult) -> None:
        write_part(out, index, result)
        state["groups"] += 1
        state["runs"] += len(result.runs)
        state["failures"] += len(result.violations)
        now = time.monotonic()
        if now - last[0] > CONSOLIDATE_EVERY_S:
            consolidate(out)
            last[0] = now
        if progress is not None:
            progress(Progress(state["groups"], len(groups), state["runs"], len(runs), state["failures"], now - t0))

    if progress is not None:
        progress(Progress(state["groups"], len(groups), state["runs"], len(runs), state["failures"], 0.0))
    _execute(pending, finished, jobs=jobs, engine=engine, cluster=cluster, runtime_options=runtime_options)
    table = consolidate(out)
    violations = [v for extra in read_extras(out) for v in extra["violations"]]
    summary = summarize(table, len(runs), violations)
    summary["campaign"] = spec.name
    summary["engine"] = engine
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
    return summary


def _execute(pending, finished, *, jobs: int, engine: str, cluster: str | None, runtime_options) -> None:
    if not pending:
        return
    if cluster is not None:
        from itsobs_mesh.campaign.cluster import run_on_cluster

        run_on_cluster(cluster, pending, finished, engine, runtime_options)
        return
    if engine == "sim":
        from itsobs_mesh.campaign.batch import run_batched

        run_batched(pending, finished, jobs=jobs)
        return
    if jobs <= 1:
        for i, g in pending:
            finished(i, run_group(g, engine, runtime_options))
        return
    from concurrent.futures import as_completed

    from itsobs_mesh.campaign.workers import worker_pool

    with worker_pool(jobs) as pool:
        futures = {pool.submit(run_group, g, engine, runtime_options): i for i, g in pending}
        for fut in as_completed(futures):
            finished(futures[fut], fut.result())


def replay_scenario(out: str | Path, run: str) -> str:
    """A plain scenario TOML that reproduces run ``run`` of the campaign in ``out`` alone (its grid point,
    schedule and seed)."""
    out = Path(out)
    plan = read_plan(out)
    match = [r for r in plan["runs"] if r["run"] == run]
    if not match:
        known = ", ".join(r["run"] for r in plan["runs"][:5])
        raise CampaignDirError(f"{out}: no run {run!r} in this campaign (runs are {known}, …)")
    r = match[0]
    path = plan["scenarios"].get(r["scenario"])
    if path is None:
        raise CampaignDirError(f"{out}/plan.json: run {run} names scenario {r['scenario']!r}, which the plan lacks")
    base = load_scenario(path)
    s = scenario_at(base, tuple(r["point"].items()))
    d = scenario_to_dict(s)
    d.pop("fault", None)
    if r["faults"]:
        d["fault"] = r["faults"]
    d["scenario"]["seed"] = r["seed"]
    d["scenario"]["steps"] = plan.get("steps", {}).get(r["scenario"], d["scenario"]["steps"])
    d["scenario"]["name"] = f"{plan['campaign']}-{run}"
    s = scenario_from_dict(d, f"{out}/plan.json:{run}")
    header = (
        f"# Run {run} of campaign {plan['campaign']!r} ({out}): scenario {r['scenario']}, seed {r['seed']}, "
        f"grid point {json.dumps(r['point'])}, schedule {r['schedule']}.\n"
    )
    opts = design_options(r["point"])
    if opts:
        flags = " ".join(f"--{k} {v}" for k, v in opts.items())
        header += f"# Its design: `itsobs-mesh design THIS.toml {flags} -o D.npz`, then simulate --design D.npz.\n"
    return header + scenario_to_toml(s)
