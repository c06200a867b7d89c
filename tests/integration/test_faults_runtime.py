"""Fault injection on real processes over Zenoh (issue 6): loopback, unique ports, bounded timeouts.

Runs are short (300–500 steps) with the scenarios' faults moved accordingly (tmp scenarios).  In
lockstep a scheduled fault is applied exactly at its step, so those runs reproduce ``simulate``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from builders import write_scenario
from hand_started import inject as inject_cli

from itsobs_mesh.design import default_design, simple_design
from itsobs_mesh.runtime.launcher import run_scenario
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.sim.metrics import hdv_errors
from itsobs_mesh.sim.simulate import simulate

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SCN = ROOT / "deploy" / "scenarios"


def _shortened(tmp_path: Path, name: str, steps: int, faults: str | None = None) -> Path:
    """The shipped scenario with fewer steps; ``faults`` (TOML) replaces its [[fault]] entries."""
    return write_scenario(tmp_path, name, steps=steps, faults=faults)


def _run(path: Path, design, **kw):
    kw.setdefault("join_timeout", 60)
    kw.setdefault("run_timeout", 150)
    return run_scenario(path, design=design, **kw)


def _same(res, sim, avs_cols=None, upto=None):
    a = res.estimates if avs_cols is None else res.estimates[:, avs_cols]
    b = sim.estimates if avs_cols is None else sim.estimates[:, avs_cols]
    if upto is not None:
        a, b = a[:upto], b[:upto]
    assert np.array_equal(np.isfinite(a), np.isfinite(b)), "estimates missing at different steps than in simulate"
    diff = np.nanmax(np.abs(a - b))
    if not diff <= 1e-9:
        first = np.argwhere(np.abs(a - b) > 1e-9)[0]
        counters = {
            av: {k: st.get(k) for k in ("stalls", "deadline_misses", "decode_errors", "skipped_gone", "late")}
            for av, st in res.statuses.items()
        }
        raise AssertionError(
            f"max |runtime - simulate| = {diff:.3g}, first at (step, AV) {tuple(first[:2])}; "
            f"agents' counters {counters}; world stalls {res.summary.get('world_stalls')}"
        )


def test_fig4_link_bc_down_all_bounded_and_equal_to_simulate(tmp_path):
    path = _shortened(tmp_path, "paper-fig4-link-bc", 300, '[[fault]]\nat = 150\nkind = "link-down"\nlink = ["b", "c"]')
    scn = load_scenario(path)
    design = default_design(scn)
    res = _run(path, design)
    _same(res, simulate(scn, design=design))
    s = res.summary
    assert [e["event"] for e in s["events"]] == ["link-down b<->c"] and s["events"][0]["step"] == 150
    assert [(p["start_step"], p["end_step"]) for p in s["phases"]] == [(1, 149), (150, 300)]
    assert s["phases"][1]["events"] == ["link-down b<->c"]
    for av, row in s["phases"][1]["per_av"].items():
        assert row["bounded"], (av, row)
    assert s["alarms"] == []  # a-c keeps the network strongly connected: no HDV is lost
    assert s["per_av"]["b"]["received"] < s["per_av"]["a"]["received"] + 150  # b stopped hearing c
    assert s["phases"] == simulate(scn, design=design).summary()["phases"]


def test_fig5_kill_b_survivors_bounded_renormalised(tmp_path):
    path = _shortened(tmp_path, "paper-fig5-av-b", 300, '[[fault]]\nat = 150\nkind = "kill"\nav = "b"')
    scn = load_scenario(path)
    design = default_design(scn)
    res = _run(path, design)
    sim = simulate(scn, design=design)
    _same(res, sim, avs_cols=[0, 2, 3])  # a, c, d: exactly simulate's renormalised observer
    _same(res, sim, avs_cols=[1], upto=149)  # b until its last published estimate
    assert np.all(np.isnan(res.estimates[150:, 1])), "a killed AV published estimates"
    s = res.summary
    assert sorted(s["agents_reporting"]) == ["a", "c", "d"]
    for av in ("a", "c"):  # b's in-neighbours at the end: b is absent, the rest heard
        st = res.statuses[av]
        assert "b" in st["absent_last"] and "b" not in st["heard_last"], st
        assert st["heard_last"], st
    last = s["phases"][-1]
    assert last["events"] == ["kill b"] and last["per_av"]["b"]["mse_mean"] is None
    for av in ("a", "c", "d"):
        assert last["per_av"][av]["bounded"], (av, last)


def test_cd_failure_alarm_names_abc_error_grows_and_recovers(tmp_path):
    path = _shortened(
        tmp_path,
        "cd-failure",
        500,
        """
[[fault]]
at = 150
kind = "link-down"
link = ["c", "d"]

[[fault]]
at = 300
kind = "link-up"
link = ["c", "d"]
""",
    )
    scn = load_scenario(path)
    design = default_design(scn)
    res = _run(path, design)
    _same(res, simulate(scn, design=design))
    s = res.summary
    assert s["alarms"] == [
        {"step": 150, "hdv": "hdv1", "avs": ["a", "b", "c"], "cleared_step": 300},
        {"step": 150, "hdv": "hdv2", "avs": ["d"], "cleared_step": 300},
    ]
    err = np.array(
        [[hdv_errors(res.estimates[k, i], res.truth[k], 2)[0] for i in range(4)] for k in range(res.truth.shape[0])]
    )  # HDV-1 error per step and AV
    for i, av in enumerate("abc"):
        before = err[100:150, i].mean()
        during = err[250:300, i].mean()
        after = err[450:, i].mean()
        assert during > 10 * before, (av, before, during)  # unobservable: the error grows
        assert after < 3 * before, (av, before, after)  # repaired: back to the pre-fault level
    assert err[250:300, 3].mean() < 3 * err[100:150, 3].mean()  # d still measures HDV 1 itself
    assert s["alarms"] == simulate(scn, design=design).summary()["alarms"]


def test_kill_then_restart_reconverges(tmp_path):
    path = _shortened(
        tmp_path,
        "paper-fig5-av-b",
        450,
        """
[[fault]]
at = 150
kind = "kill"
av = "b"

[[fault]]
at = 250
kind = "restart"
av = "b"
""",
    )
    scn = load_scenario(path)
    design = default_design(scn)
    res = _run(path, design)
    sim = simulate(scn, design=design)
    _same(res, sim, avs_cols=[0, 2, 3])
    _same(res, sim, avs_cols=[1], upto=149)
    np.testing.assert_allclose(res.estimates[250:, 1], sim.estimates[250:, 1], rtol=0, atol=1e-9)
    s = res.summary
    assert sorted(s["agents_reporting"]) == ["a", "b", "c", "d"]
    assert [e["event"] for e in s["events"]] == ["kill b", "restart b"]
    b_before = res.mse[50:149, 1].mean()  # (b's estimate of step 149 was never published)
    b_after = res.mse[350:, 1].mean()
    assert b_after < 3 * b_before, (b_before, b_after)
    assert s["phases"][-1]["per_av"]["b"]["bounded"]


def test_loss_on_every_link_of_platoon16_keeps_every_mse_bounded(tmp_path):
    base = load_scenario(SCN / "platoon-16.toml")
    links = base.network.links
    faults = "\n".join(f'[[fault]]\nat = 1\nkind = "loss"\nlink = ["{u}", "{v}"]\np = 0.05\n' for u, v in links)
    path = _shortened(tmp_path, "platoon-16", 300, faults)
    scn = load_scenario(path)
    design = simple_design(scn)  # certified local-Kalman design (the default design takes ~25 s here)
    res = _run(path, design, run_timeout=200)
    sim = simulate(scn, design=design)
    _same(res, sim)  # the same messages are lost (seeded hash of step and arc) as in simulate
    s = res.summary
    dropped = sum(st["not_delivered"] for st in res.statuses.values())
    expected = 2 * len(links) * 300 * 0.05
    assert 0.6 * expected < dropped < 1.4 * expected, (dropped, expected)
    for av, row in s["phases"][-1]["per_av"].items():
        assert row["bounded"], (av, row)
    free = simulate(dataclasses.replace(scn, faults=()), design=design)
    ratio = np.nanmean(res.mse[150:]) / np.nanmean(free.mse[150:])
    print(f"platoon-16, 5% loss on every arc: mean MSE ratio to the loss-free run = {ratio:.3f}")


def _run_injecting(path: Path, design, at_step: int, inject, **kw):
    """``_run``, and once the world reports step ``at_step``, ``inject(run_id, endpoint, results)`` on a thread
    of its own (``itsobs-mesh inject`` from outside, as a user would).  Returns (run result, results); an
    exception in ``inject`` is kept as ``results["error"]``."""
    info: dict = {}
    step = {"k": 0}
    results: dict = {}

    def driver():
        try:
            while "ep" not in info or step["k"] < at_step:
                time.sleep(0.05)
            inject(info["run"], info["ep"], results)
        except Exception as exc:  # reported by the caller's assertions
            results["error"] = exc

    t = threading.Thread(target=driver, daemon=True)
    t.start()
    res = _run(
        path,
        design,
        on_started=lambda i: info.update(run=i["run_id"], ep=i["endpoints"][0]),
        progress=lambda p: step.update(k=p.step),
        **kw,
    )
    t.join(30)
    return res, results


def test_realtime_pause_detected_others_go_on_resume_catches_up_and_inject_errors(tmp_path):
    path = _shortened(tmp_path, "paper-fig1", 300)
    scn = load_scenario(path)
    design = default_design(scn)

    def inject(run_id, ep, results):
        results["unknown"] = inject_cli(run_id, ep, "kill", "zz")
        results["nolink"] = inject_cli(run_id, ep, "link-down", "b", "d")
        results["pause"] = inject_cli(run_id, ep, "pause", "b")
        time.sleep(3.0)
        results["resume"] = inject_cli(run_id, ep, "resume", "b")

    res, results = _run_injecting(path, design, 60, inject, mode="realtime")
    assert "error" not in results, results.get("error")
    u = results["unknown"]
    assert u.returncode == 2 and "unknown AV 'zz'" in u.stderr, (u.returncode, u.stderr)
    n = results["nolink"]
    assert n.returncode == 2 and "no link b -> d" in n.stderr, (n.returncode, n.stderr)
    for k in ("pause", "resume"):
        assert results[k].returncode == 0, results[k].stderr
    s = res.summary
    kinds = [e["kind"] for e in s["events"]]
    assert kinds.count("pause") == 1 and kinds.count("resume") == 1, s["events"]  # the refused ones changed nothing
    det = [d for d in s["detections"] if d["av"] == "b"]
    assert det and det[0]["detected_s"] <= 2.0, s["detections"]  # liveliness lease ~1 s
    k_pause = next(e["step"] for e in s["events"] if e["kind"] == "pause")
    k_resume = next(e["step"] for e in s["events"] if e["kind"] == "resume")
    assert k_resume - k_pause >= 40
    window = slice(k_pause + 5, k_resume - 5)
    for i, av in enumerate("abcd"):
        have = np.isfinite(res.estimates[window, i, 0]).mean()
        if av == "b":
            assert have < 0.5, have  # paused: it sends nothing (a gap in its series)
        else:
            assert have > 0.9, (av, have)  # the others do not stall
    assert np.isfinite(res.estimates[-30:, 1, 0]).mean() > 0.8  # b caught up after resume
    assert res.statuses["b"]["step"] == 300
    assert s["phases"][-1]["per_av"]["b"]["bounded"]
    for av, row in s["per_av"].items():  # the steps of the misses are reported with them
        ms = row["miss_steps"]
        assert (ms is None) == (row["deadline_misses"] == 0) and (ms is None or 1 <= ms[0] <= ms[1] <= 300), (av, row)


def test_delay_partition_heal_and_one_way_link_reproduce_simulate(tmp_path):
    path = _shortened(
        tmp_path,
        "paper-fig1",
        300,
        """
[[fault]]
at = 40
kind = "delay"
link = ["a", "b"]
direction = "forward"
ms = 80.0

[[fault]]
at = 80
kind = "delay"
link = ["a", "b"]
direction = "forward"
ms = 0.0

[[fault]]
at = 120
kind = "partition"
avs = ["a", "b"]

[[fault]]
at = 180
kind = "heal"
avs = ["a", "b"]

[[fault]]
at = 220
kind = "link-down"
link = ["d", "c"]
direction = "forward"
""",
    )
    scn = load_scenario(path)
    design = default_design(scn)
    res = _run(path, design)
    sim = simulate(scn, design=design)
    _same(res, sim)  # delay >= dt never arrives in time; the partition cuts a-c, b-c; d -> c only
    s = res.summary
    assert s["alarms"] == sim.summary()["alarms"] and s["alarms"], s["alarms"]
    assert {a["step"] for a in s["alarms"]} >= {120}
    assert [e["step"] for e in s["events"] if e["kind"] not in ("alarm", "alarm-cleared")] == [40, 80, 120, 180, 220]
    assert res.statuses["b"]["not_delivered"] >= 40  # a's delayed messages of steps 40..79


def test_recorder_logs_the_runtime_faults_and_alarms(tmp_path):
    from itsobs_mesh.runtime import recording as R
    from itsobs_mesh.runtime.recorder_node import launcher_extra

    path = _shortened(
        tmp_path,
        "cd-failure",
        300,
        """
[[fault]]
at = 100
kind = "link-down"
link = ["c", "d"]

[[fault]]
at = 200
kind = "link-up"
link = ["c", "d"]
""",
    )
    out = tmp_path / "run.rrd"
    res = _run(path, default_design(load_scenario(path)), extra=[launcher_extra(out)])
    rec = R.read_recording(out)
    assert [(e.step, e.kind) for e in rec.events if e.boundary] == [(100, "link-down"), (200, "link-up")]
    alarms = [(e.step, e.kind, e.target) for e in rec.events if e.kind.startswith("alarm")]
    assert (100, "alarm", "hdv1") in alarms and (200, "alarm-cleared", "hdv1") in alarms, alarms
    assert [g.step for g in rec.graph] == [0, 100, 200] and rec.graph[1].arcs[("c", "d")] == "down"
    rep = R.report(out)
    assert [(p["start_step"], p["end_step"]) for p in rep.phases] == [
        (p["start_step"], p["end_step"]) for p in res.summary["phases"]
    ]


def test_lockstep_run_survives_a_long_pause_of_an_av(tmp_path):
    """A paused AV in a fast lockstep run: the router's link to it fills up and is closed when its lease
    runs out.  The run must go on and finish with every AV (measured: a router whose sending tasks shared
    its receiving workers stopped keeping the other clients' links alive here, and AVs left the run)."""
    path = _shortened(tmp_path, "paper-fig1", 6000)
    scn = load_scenario(path)

    def inject(run_id, ep, results):
        results["pause"] = inject_cli(run_id, ep, "pause", "b")
        time.sleep(6.0)  # well past the 1 s lease, while the others run on at full speed
        results["resume"] = inject_cli(run_id, ep, "resume", "b")

    res, results = _run_injecting(path, simple_design(scn), 500, inject, run_timeout=240)
    assert "error" not in results, results.get("error")
    assert all(results[k].returncode == 0 for k in ("pause", "resume")), results
    s = res.summary
    assert s["completed"] and s["steps"] == 6000
    assert sorted(s["agents_reporting"]) == ["a", "b", "c", "d"]
    assert np.all(np.isfinite(res.estimates[-1])), "an AV has no estimate at the last step"
    # and nobody waited --stall-timeout: a resumed AV that did not get a tick is skipped by its neighbours
    # as by the world (SensorReading.skipped), and the neighbours' messages of the step it skips to, which
    # can come before its tick, are kept (runtime/agent/inbox.py, provisionally) — measured before both: 1 run in 3 stalled 10 s
    assert s["world_stalls"] == 0 and all(row["stalls"] == 0 for row in s["per_av"].values()), (
        s["world_stalls"],
        {av: row["stalls"] for av, row in s["per_av"].items()},
    )


def test_a_forged_fault_in_the_plain_layout_is_an_event_and_is_overridden(tmp_path):
    """The attack: in the plain layout anyone on the network can put a valid-looking ``ctl/fault``
    (here: link cd down, with a seq far above the launcher's).  It used to change every AV's fault
    state for the rest of the run and leave no event.  Now the launcher reports it as a
    ``forged-fault`` event and re-sends the true state with a higher seq, which every AV adopts."""
    from itsobs_mesh.runtime import codec
    from itsobs_mesh.runtime.fault_view import ArcFaults
    from itsobs_mesh.runtime.keys import Keys
    from itsobs_mesh.runtime.session import make_config, open_session

    # long enough that the forger (a session of its own, 0.8 s) puts while the run goes on: a lockstep fig1 run
    # steps ~360 times a second on a fast host, and 200 steps ended before the forged put
    path = _shortened(tmp_path, "paper-fig1", 3000, faults="")
    scn = load_scenario(path)
    design = simple_design(scn)
    seq = 10**6

    def forge(run_id, ep, results):
        state = ArcFaults(down=frozenset({("c", "d"), ("d", "c")})).to_json()
        args = {"at": 0, "id": "x", "seq": seq, "state": state, "link": ["c", "d"], "direction": "both"}
        with open_session(make_config((), [ep], mode="client")) as s:
            time.sleep(0.3)
            s.put(Keys(run_id).ctl("fault"), codec.encode_control(codec.Control("link-down", args)))
            time.sleep(0.5)
        results["sent"] = True

    res, results = _run_injecting(path, design, 60, forge)
    assert results.get("sent") and "error" not in results, results
    assert res.summary["completed"]
    forged = [e for e in res.summary["events"] if e["kind"] == "forged-fault"]
    assert len(forged) == 1 and "link-down" in forged[0]["event"], res.summary["events"]
    assert all(st["fault_seq"] > seq for st in res.statuses.values()), {
        a: st["fault_seq"] for a, st in res.statuses.items()
    }
    # every AV left the forged state: at the end the error is back near the fault-free run's
    sim = simulate(scn, design=design)
    assert np.nanmax(res.mse[-20:]) < 10 * np.nanmax(sim.mse[-20:]) + 1e-3
