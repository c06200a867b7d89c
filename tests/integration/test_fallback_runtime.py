"""A real lockstep run (loopback, bounded) with ``--fallback`` equals simulate with the same rule: the AVs
run alone at the same steps under heavy loss, and come back, to 1e-9 (estimation/fallback.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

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


def _cli_run(tmp_path, *extra):
    import json
    import os
    import subprocess

    scn, design, _ = consensus_reliant(loss=0.95, start=20, end=150)
    scn_file = tmp_path / "consensus-reliant.toml"
    scn_file.write_text(scenario_to_toml(scn))
    dfile = tmp_path / "consensus-reliant.npz"
    save_design(design, dfile, scn)
    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-m", "itsobs_mesh", "run", str(scn_file), "--design", str(dfile), "--steps", "260"]
    p = subprocess.run(
        [*cmd, "--json", *extra],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PYTHONPATH=str(root)),
        cwd=root,
    )
    return scn, design, p, (json.loads(p.stdout) if p.stdout.strip().startswith("{") else None)


def test_a_lockstep_run_that_diverged_under_loss_and_recovered_exits_3_naming_the_phase(tmp_path):
    scn, design, p, out = _cli_run(tmp_path, "--no-fallback")  # (the command line's default runs it)
    sim = simulate(scn, design, 260, scn.seed).summary()
    assert sim["diverged_earlier"] == [{"av": "a", "start_step": 20, "end_step": 149}]
    assert p.returncode == 3, p.stderr[-2000:]
    assert out["diverged_earlier"] == sim["diverged_earlier"] and out["fallback"] == []
    assert "DIVERGED: diverged in an earlier phase (bounded again later): a in 20–149 (exit 3)" in p.stderr


@pytest.mark.parametrize("flag", [(), ("--fallback",)], ids=["default", "explicit"])
def test_run_fallback_from_the_command_line_reports_the_spans_as_simulate(tmp_path, flag):
    scn, design, p, out = _cli_run(tmp_path, *flag)
    sim = simulate(scn, design, 260, scn.seed, fallback=DEFAULT_RULE).summary()
    assert p.returncode == 3, p.stderr[-2000:]  # c reads nothing: alone it only predicts, and diverges
    assert out["fallback"] == sim["fallback"] and out["diverged_earlier"] == sim["diverged_earlier"]
    assert [r["av"] for r in out["diverged_earlier"]] == ["c"]
