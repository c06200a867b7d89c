"""The campaign's runtime engine: each run of a group as a real distributed run (one process per AV over
Zenoh, lockstep, recorded), checked against ``simulate`` of the same scenario, schedule and seed.

Two invariants only this engine can check (campaign/invariants.py): ``runtime-equals-simulate`` — the
distributed estimates equal the in-process ones to 1e-9 — and ``recording-complete`` — the recording
holds an MSE value of every live AV at every step. The run's scenario and design are written to the
campaign directory (``runtime/<run>.toml``, ``<run>.npz``) and its recording kept (``<run>.rrd``), so
a failed run can be looked at afterwards.
"""

from __future__ import annotations

from pathlib import Path

from itsobs_mesh.campaign.execute import Group, RunData
from itsobs_mesh.campaign.invariants import Violation, recording_gaps, runtime_mismatch, schedule_text
from itsobs_mesh.campaign.runs import with_faults
from itsobs_mesh.scenario import scenario_to_toml
from itsobs_mesh.sim.simulate import simulate

EQUAL_TOLERANCE = 1e-9


def runtime_group_data(group: Group, options: dict) -> tuple[dict[str, RunData], list[Violation]]:
    """Run every run of ``group`` on the runtime; (data by run id, runtime-only violations)."""
    from itsobs_mesh.design import save_design
    from itsobs_mesh.runtime.launcher import run_scenario
    from itsobs_mesh.runtime.recorder_node import launcher_extra
    from itsobs_mesh.runtime.recording import RecordingError, read_recording

    workdir = Path(options.get("workdir", "runs/campaign-runtime")) / "runtime"
    workdir.mkdir(parents=True, exist_ok=True)
    data: dict[str, RunData] = {}
    violations: list[Violation] = []
    for run in (group.twin, *group.runs):
        s = with_faults(group.scenario, run.faults).with_seed(run.seed).with_steps(group.steps)
        path = workdir / f"{run.run}.toml"
        path.write_text(scenario_to_toml(s))
        save_design(group.design, workdir / f"{run.run}.npz", s)
        rrd = workdir / f"{run.run}.rrd"
        sim = simulate(s, group.design, steps=group.steps, seed=run.seed, isolate=False)  # (campaigns: no detector)
        sim_alarms = [a.to_json() for a in sim.alarms]

        def fail(check: str, detail: str, run=run) -> None:
            violations.append(Violation(run.run, run.seed, check, detail, schedule_text(run)))

        try:
            res = run_scenario(
                path,
                design=group.design,
                steps=group.steps,
                seed=run.seed,
                isolate=False,
                extra=[launcher_extra(rrd)],
                join_timeout=float(options.get("join_timeout", 60.0)),
                run_timeout=float(options.get("run_timeout", 60.0 + group.steps * 0.05)),
            )
        except Exception as exc:  # a run that could not finish is a finding, not a crash of the campaign
            fail("runtime-equals-simulate", f"the distributed run failed: {exc}")
            data[run.run] = RunData(sim.hdv_error, sim.mse, sim_alarms)
            continue
        problem = runtime_mismatch(res.estimates, sim.estimates, s.av_ids, EQUAL_TOLERANCE)
        if problem:
            fail("runtime-equals-simulate", problem)
        try:
            gap = recording_gaps(read_recording(rrd).mse_matrix()[1], sim.mse, s.av_ids)
            if gap:
                fail("recording-complete", gap)
        except RecordingError as exc:
            fail("recording-complete", f"unreadable recording {rrd}: {exc}")
        # the runtime's own numbers are what the campaign reports for this engine
        N = len(s.hdvs)
        err = (res.estimates - res.truth[:, None, :]) ** 2
        hdv_error = err.reshape(err.shape[0], err.shape[1], N, -1).mean(axis=3)
        alarms = res.summary.get("alarms")
        if not isinstance(alarms, list) or not all(isinstance(a, dict) and "hdv" in a for a in alarms):
            alarms = sim_alarms
        data[run.run] = RunData(hdv_error, res.mse, alarms)
    return data, violations
