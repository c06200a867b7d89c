"""A real run (loopback, bounded): a hand-started lying agent is isolated exactly as in simulate and the
run's result names it (the isolations its neighbours declare reach the other AVs' forecasts in their
messages, as in simulate); an honest run with the default detector through a kill and a pause names
nobody; a realtime run whose world cannot hold its clock exits 4 and says so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from hand_started import run_with_hand_started_agent

from itsobs_mesh.design import default_design, save_design
from itsobs_mesh.runtime.launcher import EXIT_OVERLOADED
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
FIG1 = ROOT / "deploy" / "scenarios" / "paper-fig1.toml"


def test_a_hand_started_liar_is_isolated_by_its_neighbours_as_in_simulate(tmp_path):
    scn = load_scenario(FIG1)
    design = default_design(scn)
    dfile = tmp_path / "fig1-design.npz"
    save_design(design, dfile, scn)
    start = 3  # the detector judges from the first step (its threshold follows the initial transient)
    steps = start + 15
    b = scn.av_ids.index("b")
    sim = simulate(
        scn,
        design=design,
        steps=steps,
        isolate=True,
        tamper=lambda k, j, x: x + 500.0 if (j == b and k >= start) else x,
    )
    assert sim.summary()["liars"] == ["b"]
    res, _ = run_with_hand_started_agent(
        FIG1,
        "b",
        ["--design", str(dfile), "--tamper", str(start), "500"],
        steps=steps,
        design=dfile,
        join_timeout=60,
        run_timeout=240,
        isolate=True,
    )
    honest = [i for i in range(len(scn.av_ids)) if i != b]
    diff = np.abs(res.estimates[:, honest] - sim.estimates[:, honest])
    assert diff.max() <= 1e-9, diff.max()
    want = [r for r in sim.summary()["isolated"] if r["av"] != "b"]
    assert [r for r in res.summary["isolated"] if r["av"] != "b"] == want and want
    assert res.summary["liars"] == ["b"]


def test_a_realtime_run_whose_world_cannot_hold_its_clock_exits_4_and_names_the_steps(tmp_path):
    text = FIG1.read_text().replace("\ndt = 0.05\n", "\ndt = 0.0005\n").replace("\nsteps = 20000\n", "\nsteps = 300\n")
    assert "dt = 0.0005" in text and "steps = 300" in text
    scn_file = tmp_path / "tiny-dt.toml"
    scn_file.write_text(text)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [sys.executable, "-m", "itsobs_mesh", "run", str(scn_file), "--mode", "realtime", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert p.returncode == EXIT_OVERLOADED, p.stderr[-2000:]
    s = json.loads(p.stdout)
    assert s["overloaded"] is True and s["world_overruns"] > 0.05 * s["steps"] and s["world_overrun_spans"]
    assert "OVERLOADED: the world was late" in p.stderr


def test_a_lockstep_run_with_the_default_detector_and_a_kill_and_a_pause_names_nobody(tmp_path):
    """The detector is on by default: an honest lockstep ``run`` of paper-fig1 through a pause/resume of a
    and a kill of b gives no verdict and exits 0, and its estimates are simulate's (detector on too)."""
    faults = (
        '\n[[fault]]\nat = 12\nkind = "pause"\nav = "a"\n'
        '\n[[fault]]\nat = 20\nkind = "resume"\nav = "a"\n'
        '\n[[fault]]\nat = 30\nkind = "kill"\nav = "b"\n'
    )
    scn_file = tmp_path / "fig1-kill-pause.toml"
    scn_file.write_text(FIG1.read_text() + faults)
    steps = 45
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [sys.executable, "-m", "itsobs_mesh", "run", str(scn_file), "--steps", str(steps), "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout)
    assert s["isolated"] == [] and s["suspected"] == [] and s["liars"] == [] and s["liar_records"] == []
    assert "LIAR" not in p.stderr and "LIAR" not in p.stdout
    sim = simulate(load_scenario(scn_file), steps=steps).summary()
    assert sim["isolated"] == [] and sim["suspected"] == [] and sim["liars"] == []
