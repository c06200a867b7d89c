"""`run` on moving traffic: a world process running SUMO and one Zenoh process per AV (loopback, scouting
off, unique ports and run ids, bounded timeouts, every process cleaned up by the launcher) equals
`simulate` of the same scenario and seed to 1e-9, with and without scheduled faults."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from itsobs_mesh.runtime.launcher import run_scenario
from itsobs_mesh.scenario import load_scenario, scenario_from_dict, scenario_to_toml
from itsobs_mesh.traffic.simulate import simulate_traffic

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from builders import SCENARIOS, scenario_dict  # noqa: E402

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
MERGE = SCENARIOS / "highway-merge.toml"
FIELDS = ("coverage", "coverage_trackable", "trackable_fraction", "rmse_position")


def _merge(tmp_path: Path, steps: int, faults: list[dict] | None = None) -> Path:
    """The shipped merge, shortened (and with ``faults``), written with absolute SUMO paths."""
    d = scenario_dict("highway-merge", steps=steps, faults=faults if faults is not None else [])
    for key in ("net", "routes"):
        d["traffic"][key] = str((SCENARIOS / d["traffic"][key]).resolve())
    out = tmp_path / f"merge-{steps}.toml"
    out.write_text(scenario_to_toml(scenario_from_dict(d, str(out))))
    return out


def _simulated(path: Path):
    """simulate_traffic of ``path``: its summary and every scored position estimate, as the world stores them."""
    sc = load_scenario(path)
    pos = list(sc.motion_model().position_indices)
    ref = np.full((sc.steps + 1, len(sc.av_ids), len(sc.hdv_ids), len(pos)), np.nan)

    def keep(f) -> None:
        for i, b in f.beliefs.items():
            scored = ~np.isnan(f.err[i])
            ref[f.k, i] = np.where((scored & b.known)[:, None], b.mean[:, pos], np.nan)

    return simulate_traffic(sc, on_step=keep).summary(), ref


def _run(path: Path, **kw):
    return run_scenario(path, join_timeout=60, run_timeout=240, **kw)


def _assert_same(est: np.ndarray, ref: np.ndarray) -> None:
    assert est.shape == ref.shape
    assert np.array_equal(np.isfinite(est), np.isfinite(ref)), "scored estimates at other (step, AV, HDV) than simulate"
    both = np.isfinite(est)
    assert both.sum() > 1000
    diff = np.abs(est[both] - ref[both]).max()
    assert diff <= 1e-9, diff


def test_lockstep_traffic_run_equals_simulate(tmp_path):
    path = _merge(tmp_path, 60)
    sim, ref = _simulated(path)
    res = _run(path)
    s = res.summary
    assert s["completed"] and s["steps"] == 60 and s["traffic"] == "sumo" and s["mode"] == "lockstep"
    _assert_same(res.estimates, ref)
    for key in FIELDS:
        assert s[key] == pytest.approx(sim[key], rel=1e-12), key
    for av in sim["per_av"]:
        assert s["per_av"][av]["rmse_position"] == pytest.approx(sim["per_av"][av]["rmse_position"], rel=1e-9)
        assert s["per_av"][av]["decode_errors"] == 0 and s["per_av"][av]["deadline_misses"] == 0, av
    assert s["alarms"] == sim["alarms"]  # the blind alarms are the world's, as in simulate
    assert s["deliveries_per_step"] > 10  # the AVs heard each other


def test_lockstep_traffic_run_with_scheduled_faults_equals_simulate(tmp_path):
    """A partition and its heal (the radio's arcs across it blocked) and a kill (handled by the launcher,
    the killed AV no longer active in the world): every survivor equals simulate to 1e-9."""
    faults = [
        {"at": 15, "kind": "partition", "avs": ["a0", "a1", "a2", "a3"]},
        {"at": 30, "kind": "kill", "av": "a5"},
        {"at": 40, "kind": "heal", "avs": ["a0", "a1", "a2", "a3"]},
    ]
    path = _merge(tmp_path, 60, faults)
    sim, ref = _simulated(path)
    res = _run(path)
    s = res.summary
    assert s["completed"], s["exit_reason"]
    killed = load_scenario(path).av_ids.index("a5")
    # a5's posterior of step 29 would have travelled with its message of step 30: it never reached the world
    assert np.isfinite(ref[29, killed]).any() and not np.isfinite(res.estimates[29, killed]).any()
    ref[29, killed] = np.nan
    _assert_same(res.estimates, ref)
    assert not np.isfinite(res.estimates[30:, killed]).any()
    texts = [e["event"] for e in s["events"]]
    assert "kill a5" in texts and any(t.startswith("partition") for t in texts) and any("heal" in t for t in texts)
    assert "a5" not in s["agents_reporting"]


def test_run_json_and_text_on_traffic_realtime(tmp_path):
    """`run --json` (realtime) reports simulate's traffic fields; the text report prints them."""
    path = _merge(tmp_path, 40)
    cmd = [sys.executable, "-m", "itsobs_mesh", "run", str(path), "--mode", "realtime", "--join-timeout", "60"]
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    assert out.returncode in (0, 4), out.stderr[-2000:]  # 4: the loaded host could not hold 20 Hz
    d = json.loads(out.stdout)
    assert d["mode"] == "realtime" and d["traffic"] == "sumo" and d["completed"]
    for key in ("1m", "0.5m"):
        assert 0.0 <= d["coverage"][key] <= 1.0 and 0.0 <= d["coverage_trackable"][key] <= 1.0
    assert 0.0 < d["trackable_fraction"] <= 1.0 and d["rmse_position"] > 0
    assert all(row["rmse_position"] > 0 for row in d["per_av"].values())
    assert "world_overruns" in d and "trackability" in d and "redundancy" in d
    text = subprocess.run(cmd[:-4] + ["--steps", "20"], capture_output=True, text=True, timeout=240, env=env)
    assert text.returncode == 0, text.stderr[-2000:]
    assert "(SUMO): 20 lockstep steps" in text.stdout and "trackable" in text.stdout and "RMSE" in text.stdout


def test_run_refuses_design_and_isolate_on_traffic(tmp_path):
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    for flag in (["--isolate"], ["--design", str(tmp_path / "d.json")]):
        out = subprocess.run(
            [sys.executable, "-m", "itsobs_mesh", "run", str(MERGE), *flag],
            capture_output=True,
            text=True,
            timeout=60,
            env=env,
        )
        assert out.returncode == 2 and out.stderr.startswith("error: ") and "Traceback" not in out.stderr, out.stderr


def test_run_record_writes_the_map_recording_of_simulate(tmp_path):
    """`run --record` on moving traffic: the recorder writes the layout of `simulate --record` (one writer),
    every step, with the same per-AV errors and the same blind alarms as simulate's recording."""
    from itsobs_mesh.cli import main
    from itsobs_mesh.runtime.recorder_node import launcher_extra
    from itsobs_mesh.runtime.recording import read_recording

    steps = 60  # the merge raises its first blind alarms at step 41
    path = _merge(tmp_path, steps)
    sim_file, run_file = tmp_path / "sim.rrd", tmp_path / "run.rrd"
    assert main(["simulate", str(path), "--record", str(sim_file), "--json"]) == 0
    res = _run(path, extra=[launcher_extra(run_file)])
    assert res.summary["recording"]["ok"], res.summary["recording"]
    sim, got = read_recording(sim_file), read_recording(run_file)
    assert got.has_blueprint and got.av_ids == sim.av_ids and got.hdv_ids == sim.hdv_ids
    every = np.arange(1, steps + 1)
    sc = load_scenario(path)
    for entity in ("map", "map/vehicles/av", "map/vehicles/hdv", "map/links", "map/rays"):
        assert entity in got.entity_steps, entity
    for entity in ("map/vehicles/av", "map/links", *(f"map/estimate/{a}" for a in sc.av_ids)):
        assert np.array_equal(got.entity_steps[entity], every), entity
    for a in sc.av_ids:
        assert np.array_equal(got.mse[a].steps, sim.mse[a].steps), a
        np.testing.assert_allclose(got.mse[a].values, sim.mse[a].values, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(
        got.scalars["traffic/trackable_fraction"].values, sim.scalars["traffic/trackable_fraction"].values
    )

    def alarms(rec) -> list:
        return sorted((e.step, e.data["hdv"], tuple(e.data["avs"])) for e in rec.events if e.kind == "alarm")

    assert alarms(got) == alarms(sim) and alarms(sim)
