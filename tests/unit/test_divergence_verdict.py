"""A run whose error diverged says so and exits 3, also when it diverged in an earlier phase and recovered
(sim/metrics.diverged_before_end), unless the AV was silent or blind there."""

from __future__ import annotations

from builders_loss import consensus_reliant

from itsobs_mesh.cli import main
from itsobs_mesh.design import save_design
from itsobs_mesh.runtime.launcher import EXIT_DIVERGED, run_verdict
from itsobs_mesh.scenario import scenario_to_toml
from itsobs_mesh.sim.metrics import diverged_before_end


def _phase(start, end, **bounded):
    return {"start_step": start, "end_step": end, "per_av": {av: {"bounded": b} for av, b in bounded.items()}}


def test_an_earlier_unbounded_phase_counts_unless_the_av_was_silent_or_blind():
    phases = [_phase(1, 99, a=True, b=True), _phase(100, 199, a=False, b=False, c=False), _phase(200, 300, a=True)]
    assert diverged_before_end(phases, [], []) == [
        {"av": av, "start_step": 100, "end_step": 199} for av in ("a", "b", "c")
    ]
    paused = [(100, "pause", "b"), (200, "resume", "b")]
    alarm = [{"step": 100, "hdv": "h", "avs": ["c"], "cleared_step": 200}]
    assert diverged_before_end(phases, alarm, paused) == [{"av": "a", "start_step": 100, "end_step": 199}]
    lost_mid_phase = [(150, "av-lost", "a")]
    assert [r["av"] for r in diverged_before_end(phases, [], lost_mid_phase)] == ["b", "c"]
    old_alarm = [{"step": 10, "hdv": "h", "avs": ["a"], "cleared_step": 50}]  # cleared before the phase
    assert [r["av"] for r in diverged_before_end(phases, old_alarm, [])] == ["a", "b", "c"]
    assert diverged_before_end(phases[-1:], [], []) == []  # the last phase is the end-of-run verdict's


def test_simulate_exits_3_naming_a_divergence_the_run_recovered_from(tmp_path, capsys):
    s, d, _ = consensus_reliant(loss=0.95, start=20, end=150)
    scn_file, dfile = tmp_path / "cr.toml", tmp_path / "cr.npz"
    scn_file.write_text(scenario_to_toml(s))
    save_design(d, dfile, s)
    argv = ["simulate", str(scn_file), "--design", str(dfile), "--steps", "260"]
    assert main(argv + ["--no-fallback"]) == EXIT_DIVERGED
    out = capsys.readouterr().out
    assert "DIVERGED: diverged in an earlier phase (bounded again later): a in 20–149 (exit 3)" in out
    assert main(argv) == EXIT_DIVERGED  # the fallback (the default): c reads nothing, alone it only predicts
    out = capsys.readouterr().out
    assert "DIVERGED: diverged in an earlier phase (bounded again later): c in 20–149 (exit 3)" in out


def test_run_verdict_reads_the_earlier_phases_and_the_runs_events():
    phases = [_phase(1, 99, a=True), _phase(100, 199, a=False, b=False), _phase(200, 300, a=True, b=True)]
    events = [{"step": 100, "kind": "pause", "target": "b", "event": "pause b"}]
    s = {"steps": 300, "mode": "lockstep", "phases": phases, "alarms": [], "events": events}
    code, lines = run_verdict(s, None)
    assert (
        code == EXIT_DIVERGED
        and s["diverged"] == []
        and s["diverged_earlier"] == [{"av": "a", "start_step": 100, "end_step": 199}]
    )
    assert lines == ["DIVERGED: diverged in an earlier phase (bounded again later): a in 100–199 (exit 3)"]
