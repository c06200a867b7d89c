"""`run` on moving traffic: a world process running SUMO and one Zenoh process per AV (loopback, scouting
off, unique ports and run ids, bounded timeouts, every process cleaned up by the launcher) equals
`simulate` of the same scenario and seed to 1e-9, with and without scheduled faults, with AVs leaving the
road and entering it late, restarted, and with faults injected live (``itsobs-mesh inject``)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hand_started import inject

from itsobs_mesh.runtime.launcher import run_scenario
from itsobs_mesh.scenario import load_scenario, scenario_from_dict, scenario_to_dict, scenario_to_toml
from itsobs_mesh.traffic.simulate import simulate_traffic

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from builders import SCENARIOS, scenario_dict, traffic_variant  # noqa: E402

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


def _simulated(path: Path, faults: list[dict] | None = None):
    """simulate_traffic of ``path`` (with ``faults`` as its schedule, if given): its summary and every scored
    position estimate, as the world stores them."""
    sc = load_scenario(path)
    if faults is not None:
        sc = scenario_from_dict({**scenario_to_dict(sc), "fault": faults}, str(path))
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
    differ = np.argwhere(np.isfinite(est) != np.isfinite(ref))
    assert not differ.size, (
        "scored estimates at other (step, AV, HDV) than simulate; (step, av, hdv, axis) run-only/simulate-only: "
        f"{[tuple(int(x) for x in d) + (bool(np.isfinite(est[tuple(d)])),) for d in differ[:12]]}"
    )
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
    # a5's posterior of step 29 would travel with its message of step 30, which a killed process never sends:
    # simulate leaves it unscored by the same rule (traffic/simulate.py)
    assert np.isfinite(ref[28, killed]).any() and not np.isfinite(ref[29, killed]).any()
    _assert_same(res.estimates, ref)
    assert not np.isfinite(res.estimates[30:, killed]).any()
    texts = [e["event"] for e in s["events"]]
    assert "kill a5" in texts and any(t.startswith("partition") for t in texts) and any("heal" in t for t in texts)
    assert "a5" not in s["agents_reporting"]


def test_lockstep_traffic_run_with_an_av_leaving_and_one_entering_late_equals_simulate(tmp_path):
    """The merge with a0 routed off the road before the end (its route stops on the acceleration lane) and a6
    departing a second after the warm-up: the run reports both events at simulate's steps and equals it to
    1e-9.  A0 is no longer scored once it left (its last posterior, sent with its first tick off the road, is);
    a6 is scored from the step it entered."""
    path = traffic_variant(
        tmp_path,
        "highway-merge",
        steps=60,
        routes={"r_short": "main_in accel"},
        vehicles={"av0": {"route": "r_short", "arrivalPos": "150"}, "av6": {"depart": "11.0"}},
    )
    sim, ref = _simulated(path)
    road = [(e["step"], e["event"]) for e in sim["events"] if "road" in e["event"]]
    assert [t for _, t in road] == ["a6 entered the road", "a0 left the road"], road
    (entered, _), (left, _) = road
    assert 1 < entered < left < 60
    res = _run(path)
    s = res.summary
    assert s["completed"], s["exit_reason"]
    assert [(e["step"], e["event"]) for e in s["events"] if "road" in e["event"]] == road
    _assert_same(res.estimates, ref)
    a0, a6 = (load_scenario(path).av_ids.index(a) for a in ("a0", "a6"))
    assert np.isfinite(res.estimates[left - 1, a0]).any() and not np.isfinite(res.estimates[left:, a0]).any()
    assert not np.isfinite(res.estimates[:entered, a6]).any() and np.isfinite(res.estimates[entered:, a6]).any()
    for key in FIELDS:
        assert s[key] == pytest.approx(sim[key], rel=1e-12), key
    assert s["per_av"]["a6"]["rmse_position"] == pytest.approx(sim["per_av"]["a6"]["rmse_position"], rel=1e-9)


def test_lockstep_traffic_restarts_and_pauses_equal_simulate(tmp_path):
    """A restarted AV is a new process that has lost its memory: it starts again from the initial belief,
    in the run as in simulate (a5 killed then restarted, a3 restarted while alive); a paused one (a1) keeps
    its belief.  Every (AV, step) equals simulate to 1e-9; the last step before each kill, pause or restart
    is unscored in both (a1's posterior of step 9 reaches the world late, after its resume: not scored)."""
    faults = [
        {"at": 10, "kind": "pause", "av": "a1"},
        {"at": 16, "kind": "resume", "av": "a1"},
        {"at": 20, "kind": "kill", "av": "a5"},
        {"at": 25, "kind": "restart", "av": "a3"},
        {"at": 35, "kind": "restart", "av": "a5"},
    ]
    path = _merge(tmp_path, 60, faults)
    sim, ref = _simulated(path)
    kept, _ = _simulated(path, faults=faults[:1])  # a3 keeping its memory would be another run
    res = _run(path)
    s = res.summary
    assert s["completed"], s["exit_reason"]
    assert [e["event"] for e in s["events"] if e["event"].split()[0] in ("kill", "restart", "pause", "resume")] == [
        "pause a1",
        "resume a1",
        "kill a5",
        "restart a3",
        "restart a5",
    ]
    _assert_same(res.estimates, ref)
    a3, a5 = (load_scenario(path).av_ids.index(a) for a in ("a3", "a5"))
    a1 = load_scenario(path).av_ids.index("a1")
    assert not np.isfinite(ref[9:16, a1]).any() and np.isfinite(ref[16, a1]).any()
    assert not np.isfinite(ref[24, a3]).any() and not np.isfinite(ref[19:35, a5]).any()
    assert np.isfinite(ref[25:, a3]).any() and np.isfinite(ref[35:, a5]).any()
    assert sim["rmse_position"] != kept["rmse_position"]
    assert sorted(s["agents_reporting"]) == sorted(load_scenario(path).av_ids)


def test_lockstep_traffic_run_with_live_link_down_and_kill(tmp_path):
    """``itsobs-mesh inject`` on a lockstep traffic run: a link-down, then a kill.  Each event reports the step
    the world's ticks first applied it (a live fault can land after the step announced); with the link-down
    scheduled at its step, simulate equals the run to 1e-9 until the kill.  The killed AV is gone from its
    event's step on: not scored, never named as a sender (nobody heard it at the last step), not reporting."""
    steps = 500
    path = _merge(tmp_path, steps)
    info: dict = {}
    step = {"k": 0}
    results: dict = {}

    def wait_for(k: int) -> None:
        deadline = time.monotonic() + 120
        while ("ep" not in info or step["k"] < k) and time.monotonic() < deadline:
            time.sleep(0.02)

    def driver():
        try:
            wait_for(40)
            results["down"] = inject(info["run"], info["ep"], "--json", "link-down", "a2", "a7")
            wait_for(step["k"] + 30)
            results["kill"] = inject(info["run"], info["ep"], "--json", "kill", "a4")
        except Exception as exc:  # reported by the assertions below
            results["error"] = exc

    from itsobs_mesh.runtime.recorder_node import launcher_extra
    from itsobs_mesh.runtime.recording import read_recording

    t = threading.Thread(target=driver, daemon=True)
    t.start()
    rrd = tmp_path / "live.rrd"
    res = _run(
        path,
        on_started=lambda i: info.update(run=i["run_id"], ep=i["endpoints"][0]),
        progress=lambda p: step.update(k=p.step),
        extra=[launcher_extra(rrd)],
    )
    t.join(60)
    assert "error" not in results, results.get("error")
    for k in ("down", "kill"):
        assert results[k].returncode == 0, results[k].stderr
    s = res.summary
    assert s["completed"], s["exit_reason"]
    ev = {e["event"]: e["step"] for e in s["events"]}
    k_down, k_kill = ev["link-down a2<->a7"], ev["kill a4"]
    assert 40 < k_down < k_kill < steps, ev
    announced = json.loads(results["kill"].stdout)["at"]
    assert json.loads(results["down"].stdout)["at"] <= k_down and announced <= k_kill
    print(
        f"link-down announced at {json.loads(results['down'].stdout)['at']}, in force from {k_down}; "
        f"kill announced at {announced}, in force from {k_kill}"
    )
    sim, ref = _simulated(path, faults=[{"at": k_down, "kind": "link-down", "link": ["a2", "a7"]}])
    # the kill is a SIGKILL at a moment of its own: until the world's tick says so, others may wait for a4 in
    # vain, so the run is simulate's (with the link-down) up to two steps before the step announced
    upto = announced - 2
    _assert_same(res.estimates[:upto], ref[:upto])
    _, free = _simulated(path, faults=[])  # the link-down changed the estimates: its arcs went unused
    a2 = load_scenario(path).av_ids.index("a2")
    assert np.nanmax(np.abs(free[k_down + 1 : upto, a2] - ref[k_down + 1 : upto, a2])) > 1e-6
    a4 = load_scenario(path).av_ids.index("a4")
    assert not np.isfinite(res.estimates[k_kill:, a4]).any()
    assert "a4" not in s["agents_reporting"]
    for av, st in res.statuses.items():
        assert "a4" not in st["heard_last"] and "a4" not in st["absent_last"], (av, st)
    # the recording has the faults at the same steps as run --json
    assert res.summary["recording"]["ok"], res.summary["recording"]
    faults = [(e.step, e.kind) for e in read_recording(rrd).events if e.kind in ("link-down", "kill")]
    assert faults == [(k_down, "link-down"), (k_kill, "kill")], faults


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


def test_run_refuses_design_on_traffic(tmp_path):
    """(``--isolate`` is the default now, a no-op alias that moving traffic ignores: no longer refused.)"""
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    for flag in (["--design", str(tmp_path / "d.json")],):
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
    faults = [
        {"at": 20, "kind": "partition", "avs": ["a0", "a1", "a2", "a3"]},
        {"at": 30, "kind": "heal", "avs": ["a0", "a1", "a2", "a3"]},
    ]
    path = _merge(tmp_path, steps, faults)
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
    for series in ("traffic/trackable_fraction", "traffic/kappa_link", "traffic/kappa_node"):
        np.testing.assert_array_equal(got.scalars[series].steps, sim.scalars[series].steps, err_msg=series)
        np.testing.assert_array_equal(got.scalars[series].values, sim.scalars[series].values, err_msg=series)
    assert np.array_equal(got.scalars["traffic/kappa_link"].steps, every)  # κ(k) of every step

    def alarms(rec) -> list:
        return sorted((e.step, e.data["hdv"], tuple(e.data["avs"])) for e in rec.events if e.kind == "alarm")

    assert alarms(got) == alarms(sim) and alarms(sim)

    def faults_of(rec) -> list:
        return [(e.step, e.kind) for e in rec.events if e.kind in ("partition", "heal")]

    assert faults_of(got) == faults_of(sim) == [(20, "partition"), (30, "heal")]
