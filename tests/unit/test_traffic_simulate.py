"""End to end: `simulate` on the shipped highway merge (short) reports the traffic contract's fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from itsobs_mesh.cli import main
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.sim.simulate import simulate
from itsobs_mesh.traffic.simulate import simulate_traffic

MERGE = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "highway-merge.toml"
FOUR = ("coverage", "coverage_trackable", "trackable_fraction", "rmse_position")


def run_cli(capsys, *args) -> dict:
    assert main(["simulate", str(MERGE), "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def fraction(x) -> bool:
    return isinstance(x, float) and 0.0 <= x <= 1.0


def test_simulate_json_has_the_contract_fields(capsys):
    d = run_cli(capsys, "--steps", "60", "--baselines")
    assert d["traffic"] == "sumo" and d["steps"] == 60
    for block in (d, *d["baselines"].values()):
        for key in ("1m", "0.5m"):
            assert fraction(block["coverage"][key]) and fraction(block["coverage_trackable"][key])
        assert fraction(block["trackable_fraction"])
        assert block["rmse_position"] > 0
    assert set(d["baselines"]) == {"central", "local", "paper"}
    assert set(d["per_av"]) == {f"a{k}" for k in range(10)}
    assert all(v["rmse_position"] > 0 for v in d["per_av"].values())
    assert d["trackable_fraction"] == d["baselines"]["central"]["trackable_fraction"]
    # the limit is at least as good as the distributed filter on trackable steps; local-only is far below
    assert d["baselines"]["central"]["coverage_trackable"]["1m"] >= d["coverage_trackable"]["1m"] - 0.02
    assert d["baselines"]["local"]["coverage"]["1m"] < d["coverage"]["1m"]
    frozen = d["baselines"]["paper"]["frozen_topologies"]
    assert frozen["distinct_met"] >= 1 and frozen["spectral_radius_max"] >= frozen["spectral_radius_min"]
    red = d["redundancy"]
    assert fraction(red["fraction_2_link_connected"]) and fraction(red["fraction_2_node_connected"])
    t = d["trackability"]["a0"]["h0"]
    assert t["longest_blind_s"] >= 0.0
    # the tracked vehicles come on the road during the warm-up: reported as events of the start
    assert all(isinstance(e["step"], int) for e in d["events"])


def test_a_traffic_run_is_reproducible_from_file_and_seed():
    s = load_scenario(MERGE)
    a = simulate_traffic(s, steps=30).summary()
    b = simulate(s, steps=30).summary()  # simulate dispatches on [traffic] kind
    assert a == b
    c = simulate_traffic(s, steps=30, seed=8).summary()
    assert c["rmse_position"] != a["rmse_position"]


def test_text_report(capsys):
    assert main(["simulate", str(MERGE), "--steps", "20"]) == 0
    out = capsys.readouterr().out
    assert "highway-merge (SUMO)" in out and "ci" in out


def test_vehicles_that_leave_the_road_are_events_and_no_longer_scored():
    import dataclasses

    s = load_scenario(MERGE)
    # 85 s of warm-up: the leading vehicles reach the end of the 3.5 km road within the next 30 s
    s = dataclasses.replace(s, traffic=dataclasses.replace(s.traffic, start=85.0))
    r = simulate_traffic(s, steps=600)
    left = [(k, e.split()[0]) for k, e in r.events if e.endswith("left the road")]
    assert left, r.events[:5]
    err = r.scores["ci"].err
    for k, name in left:
        if name in s.hdv_ids:
            h = s.hdv_ids.index(name)
            assert np.isnan(err[k:, :, h]).all()  # an HDV that left is no longer scored
        else:
            i = s.av_ids.index(name)
            assert np.isnan(err[k:, i, :]).all()  # an AV that left is handled like a kill


def _with_faults(faults):
    import dataclasses

    from itsobs_mesh.scenario import FaultSpec

    return dataclasses.replace(
        load_scenario(MERGE), faults=tuple(FaultSpec(at, kind, av=av) for at, kind, av in faults)
    )


def test_a_restarted_av_starts_from_the_initial_belief_and_its_step_before_is_unscored():
    """Restart = a new process: its belief is the initial one again (the run's agents do the same), so it
    differs from an AV that kept its memory; the step before a kill, pause or restart is not scored."""
    steps = 40
    free = simulate_traffic(_with_faults([]), steps=steps)
    restarted = simulate_traffic(_with_faults([(20, "restart", "a3")]), steps=steps)
    paused = simulate_traffic(
        _with_faults([(10, "pause", "a1"), (15, "resume", "a1"), (30, "kill", "a2")]), steps=steps
    )
    a1, a2, a3 = (load_scenario(MERGE).av_ids.index(a) for a in ("a1", "a2", "a3"))
    e0, er, ep = (r.scores["ci"].err for r in (free, restarted, paused))
    assert np.isfinite(e0[19, a3]).any() and np.isnan(er[19, a3]).all()
    np.testing.assert_array_equal(er[:19], e0[:19])
    assert not np.allclose(er[20:, a3], e0[20:, a3], equal_nan=True)
    assert np.isnan(ep[9:15, a1]).all() and np.isfinite(ep[8, a1]).any() and np.isfinite(ep[15, a1]).any()
    assert np.isnan(ep[29:, a2]).all() and np.isfinite(ep[28, a2]).any()
