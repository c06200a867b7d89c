"""A real lockstep run (loopback, bounded) with ``--fallback`` equals simulate with the same rule: the AVs
run alone at the same steps under heavy loss, and come back, to 1e-9 (estimation/fallback.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from itsobs_mesh.design import save_design
from itsobs_mesh.estimation.fallback import DEFAULT_RULE
from itsobs_mesh.runtime.launcher import run_scenario
from itsobs_mesh.scenario import scenario_to_toml
from itsobs_mesh.sim.simulate import simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from builders_loss import consensus_reliant  # noqa: E402


def test_a_lockstep_run_with_the_fallback_equals_simulate(tmp_path):
    steps = 260
    scn, design, _ = consensus_reliant(loss=0.95, start=20, end=150)
    scn_file = tmp_path / "consensus-reliant.toml"
    scn_file.write_text(scenario_to_toml(scn))
    dfile = tmp_path / "consensus-reliant.npz"
    save_design(design, dfile, scn)
    sim = simulate(scn, design, steps, scn.seed, fallback=DEFAULT_RULE)
    spans = sim.summary()["fallback"]
    assert {r["av"] for r in spans} == {"a", "b", "c"} and all(r["end_step"] is not None for r in spans)
    res = run_scenario(scn_file, steps=steps, design=dfile, join_timeout=60, run_timeout=240, fallback=True)
    diff = np.abs(res.estimates - sim.estimates)
    assert diff.max() <= 1e-9, diff.max()
    assert res.summary["fallback"] == spans


def test_a_lockstep_run_that_diverged_under_loss_and_recovered_exits_3_naming_the_phase(tmp_path):
    from itsobs_mesh.runtime.launcher import EXIT_DIVERGED, run_verdict

    steps = 260
    scn, design, _ = consensus_reliant(loss=0.95, start=20, end=150)
    scn_file = tmp_path / "consensus-reliant.toml"
    scn_file.write_text(scenario_to_toml(scn))
    dfile = tmp_path / "consensus-reliant.npz"
    save_design(design, dfile, scn)
    sim = simulate(scn, design, steps, scn.seed).summary()
    assert sim["diverged_earlier"] == [{"av": "a", "start_step": 20, "end_step": 149}]
    res = run_scenario(scn_file, steps=steps, design=dfile, join_timeout=60, run_timeout=240)
    code, lines = run_verdict(res.summary, res.mse)
    assert code == EXIT_DIVERGED and res.summary["diverged_earlier"] == sim["diverged_earlier"]
    assert any("a in 20–149" in line for line in lines), lines
