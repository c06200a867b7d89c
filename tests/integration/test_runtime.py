"""The distributed runtime on real processes over Zenoh (loopback, unique ports, bounded timeouts)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hand_started import run_with_hand_started_agent

from itsobs_mesh.design import default_design
from itsobs_mesh.runtime.launcher import ExtraProcess, RunError, run_scenario
from itsobs_mesh.scenario import load_scenario
from itsobs_mesh.sim.simulate import simulate

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
FIG1 = ROOT / "deploy" / "scenarios" / "paper-fig1.toml"
INJECTOR = Path(__file__).with_name("garbage_injector.py")
STEPS = 200


@pytest.fixture(scope="module")
def reference():
    scn = load_scenario(FIG1)
    design = default_design(scn)
    return design, simulate(scn, design=design, steps=STEPS)


def _assert_same_estimates(res, sim):
    assert res.estimates.shape == sim.estimates.shape
    assert np.all(np.isfinite(res.estimates)), "some AV estimate never reached the world"
    diff = np.abs(res.estimates - sim.estimates)
    assert diff.max() <= 1e-9, (
        f"max |distributed - simulate| = {diff.max():.3g} at {np.unravel_index(diff.argmax(), diff.shape)}"
    )
    assert np.array_equal(res.truth, sim.truth)


@pytest.mark.parametrize("topology", ["router", "mesh"])
def test_lockstep_run_matches_simulate(reference, topology):
    design, sim = reference
    pools = {}

    def ready(info):  # the Zenoh thread pools of each child (session.zenoh_runtime_for)
        for name, pid in info["pids"].items():
            tasks = Path(f"/proc/{pid}/task")
            pools[name] = set()
            for t in os.listdir(tasks):
                try:
                    pools[name].add((tasks / t / "comm").read_text().strip().split("-")[0])
                except OSError:  # a thread that just ended
                    pass

    res = run_scenario(
        FIG1, steps=STEPS, design=design, join_timeout=60, run_timeout=120, topology=topology, on_ready=ready
    )
    _assert_same_estimates(res, sim)
    assert sorted(pools) == ["av-a", "av-b", "av-c", "av-d", "world"]
    if "ZENOH_RUNTIME" not in os.environ:
        # clients of the launcher's router run every Zenoh task on its application pool; peers keep
        # Zenoh's own receiving, sending and accepting pools
        for name, pool in pools.items():
            assert ("rx" in pool and "tx" in pool) == (topology == "mesh") and "app" in pool, (name, pool)
    s = res.summary
    assert s["steps"] == STEPS and s["mode"] == "lockstep" and s["completed"]
    assert s["messages_per_step"] == 4.0 and s["messages_per_step_min"] == 4  # one message per AV per step
    assert s["deliveries_per_step"] == s["arcs"] == 8  # each message reaches exactly its out-neighbours
    assert sorted(s["agents_reporting"]) == ["a", "b", "c", "d"]
    for av, row in s["per_av"].items():
        assert row["deadline_misses"] == 0 and row["decode_errors"] == 0, (av, row)
        np.testing.assert_allclose(row["mse_final"], sim.mse[-1, "abcd".index(av)], rtol=1e-9)


def test_garbage_on_an_av_key_is_counted_and_ignored(reference):
    design, sim = reference
    scn = load_scenario(FIG1)
    dim = sim.estimates.shape[2]
    out_nbrs = ["b", "c"]  # AV a's messages reach b and c (links ab, ac)
    injector = ExtraProcess(
        "injector",
        (sys.executable, str(INJECTOR), "{run}", "a", ",".join(out_nbrs), str(dim), "{connect...}"),
        token=("tool", "injector"),
    )
    res = run_scenario(FIG1, steps=STEPS, design=design, extra=[injector], join_timeout=60, run_timeout=120)
    from garbage_injector import garbage  # noqa: E402  (tests/integration is on sys.path under pytest)

    n_bad = len(garbage("a", dim))
    per_av = res.summary["per_av"]
    for av in out_nbrs:
        assert per_av[av]["decode_errors"] == n_bad, (av, per_av[av])
    for av in ("a", "d"):  # they do not subscribe to a's key
        assert per_av[av]["decode_errors"] == 0
    assert res.summary["world_decode_errors"] == n_bad
    _assert_same_estimates(res, sim)  # and the run is unharmed
    assert scn.av_ids == ("a", "b", "c", "d")


def _procs_with(tag: str) -> list[tuple[int, str]]:
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if tag in cmd:
            out.append((int(pid), cmd))
    return out


def _wait_gone(tag: str, timeout: float) -> list[tuple[int, str]]:
    deadline = time.monotonic() + timeout
    left = _procs_with(tag)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = _procs_with(tag)
    return left


def _start_launcher(run_id: str, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "itsobs_mesh",
            "run",
            str(FIG1),
            "--run-id",
            run_id,
            "--mode",
            "realtime",
            "--steps",
            "2000",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        start_new_session=True,
    )


def _wait_children(run_id: str, count: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if len([p for p in _procs_with(run_id) if " itsobs_mesh run " not in p[1]]) >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"the launcher's {count} children did not appear: {_procs_with(run_id)}")


def _reap(proc: subprocess.Popen, run_id: str) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(5)
    for pid, _ in _procs_with(run_id):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.parametrize("sigint_ignored", [False, True], ids=["terminal", "background-job"])
def test_ctrl_c_of_the_launcher_leaves_no_process_behind(sigint_ignored):
    # a non-interactive shell's background job (``cmd &``, CI runners) starts with SIGINT ignored: the
    # launcher must still stop on it
    run_id = f"sigint-{os.getpid()}-{time.monotonic_ns()}"
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if sigint_ignored else None
    try:
        proc = _start_launcher(run_id)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    try:
        _wait_children(run_id, 5, 30.0)  # world + 4 agents
        time.sleep(2.0)  # well into the run
        assert proc.poll() is None
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err.decode(errors="replace")
        assert b"interrupted" in err
        left = _wait_gone(run_id, 5.0)
        assert not left, f"processes left behind: {left}"
    finally:
        _reap(proc, run_id)


def test_a_crashed_child_stops_the_whole_run():
    run_id = f"crash-{os.getpid()}-{time.monotonic_ns()}"
    proc = _start_launcher(run_id)
    try:
        _wait_children(run_id, 5, 30.0)
        time.sleep(1.5)
        victims = [pid for pid, cmd in _procs_with(run_id) if " itsobs_mesh agent " in cmd and "--id c" in cmd]
        assert len(victims) == 1
        os.kill(victims[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 1
        assert b"av-c exited unexpectedly" in err, err.decode(errors="replace")
        kept = re.search(rb"logs of run \S+ kept in (\S+)", err)
        assert kept, "a crashed run keeps its logs and says where"
        shutil.rmtree(kept.group(1).decode(), ignore_errors=True)
        left = _wait_gone(run_id, 5.0)
        assert not left, f"processes left behind: {left}"
    finally:
        _reap(proc, run_id)


def test_unknown_external_av_is_a_clear_error():
    with pytest.raises(ValueError, match="--external: zz not AVs"):
        run_scenario(FIG1, steps=5, external=["zz"])
    assert RunError  # exported for callers


def _cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "itsobs_mesh", *args], capture_output=True, text=True, timeout=timeout, env=env
    )


def test_status_command_queries_every_live_agent():
    results: dict = {}

    def query(info):
        ep = info["endpoints"][0]
        results["json"] = _cli("status", "--run", info["run_id"], "--connect", ep, "--json")
        results["table"] = _cli("status", "--run", info["run_id"], "--connect", ep)

    threads = []

    def on_ready(info):
        t = threading.Thread(target=query, args=(info,))
        t.start()
        threads.append(t)

    res = run_scenario(FIG1, mode="realtime", steps=400, on_ready=on_ready, join_timeout=60, run_timeout=120)
    for t in threads:
        t.join(60)
    j = results["json"]
    assert j.returncode == 0 and j.stdout.strip(), (j.returncode, j.stdout, j.stderr)
    st = json.loads(j.stdout)
    assert sorted(st) == ["a", "b", "c", "d"]
    assert st["c"]["in_neighbours"] == ["a", "b", "d"] and st["a"]["ready"] is True
    assert all(s["run"] == res.summary["run_id"] for s in st.values())
    table = results["table"]
    assert table.returncode == 0, table.stderr
    lines = table.stdout.splitlines()
    assert lines[0].split()[:3] == ["av", "step", "steps"] and [ln.split()[0] for ln in lines[1:5]] == [
        "a",
        "b",
        "c",
        "d",
    ]
    assert res.summary["mode"] == "realtime" and res.summary["steps"] == 400
    # the world times each tick's fan-out; slow ones are listed by step (a cause of misses to rule out)
    assert 0 < res.summary["world_fanout_max_ms"] < 60_000
    assert all(1 <= k <= 400 for k in res.summary["world_fanout_slow_steps"])
    assert (res.summary["world_fanout_max_ms"] > 250 * res.summary["dt"]) >= bool(
        res.summary["world_fanout_slow_steps"]
    )


def test_status_of_an_unknown_run_fails_cleanly():
    r = _cli("status", "--run", f"nobody-{os.getpid()}", "--connect", "tcp/127.0.0.1:1", "--timeout", "0.5")
    assert r.returncode == 1 and "no agent" in r.stderr


def test_an_agent_started_by_hand_joins_the_run(reference, tmp_path):
    from itsobs_mesh.design import load_design, save_design

    design, _ = reference
    scn = load_scenario(FIG1)
    dfile = tmp_path / "fig1-design.npz"
    save_design(design, dfile, scn)
    sim = simulate(scn, design=load_design(dfile, scn), steps=STEPS)
    res, out = run_with_hand_started_agent(
        FIG1, "c", ["--design", str(dfile)], steps=STEPS, design=dfile, join_timeout=60, run_timeout=120
    )
    _assert_same_estimates(res, sim)
    assert res.summary["external"] == ["c"] and res.summary["per_av"]["c"]["decode_errors"] == 0
    # it says it joined, and its summary at the end (steps done, what it heard, its error counters)
    lines = [x for x in out.splitlines() if x.startswith("itsobs-mesh agent c:")]
    assert len(lines) == 2, out
    assert lines[0].startswith("itsobs-mesh agent c: joined the run (lockstep, %d steps)" % STEPS), lines[0]
    nbrs = res.statuses["c"]["in_neighbours"]
    assert f"in-neighbours: {', '.join(nbrs)}" in lines[0]
    assert lines[1].startswith(f"itsobs-mesh agent c: done at step {STEPS} of {STEPS};"), lines[1]
    assert f"received {res.statuses['c']['received']} neighbour messages ({len(nbrs)} in-neighbours)" in lines[1]
    assert "decode errors 0" in lines[1]


def test_a_compromised_vehicle_is_gated_exactly_as_in_simulate(reference, tmp_path):
    """AV b runs as a compromised vehicle (``agent --tamper 40 500``: estimate + 500 m from step 40).
    Its neighbours' gates flag it and the honest AVs' estimates equal simulate's with the same
    tamper — the gate is one implementation (gate.py) on both sides.  The liar detector (on by default)
    would isolate b before any gate saw it, so this run is without it (``isolate=False``)."""
    from itsobs_mesh.design import save_design

    design, _ = reference
    scn = load_scenario(FIG1)
    dfile = tmp_path / "fig1-design.npz"
    save_design(design, dfile, scn)
    b = scn.av_ids.index("b")
    sim = simulate(
        scn, design=design, steps=STEPS, tamper=lambda k, j, x: x + 500.0 if (j == b and k >= 40) else x, isolate=False
    )
    assert sim.gate_flags["c"]["b"] > 0
    res, _ = run_with_hand_started_agent(
        FIG1,
        "b",
        ["--design", str(dfile), "--tamper", "40", "500", "--no-isolate"],
        steps=STEPS,
        design=dfile,
        join_timeout=60,
        run_timeout=120,
        isolate=False,
    )
    honest = [i for i in range(len(scn.av_ids)) if i != b]
    diff = np.abs(res.estimates[:, honest] - sim.estimates[:, honest])
    assert diff.max() <= 1e-9, diff.max()
    assert res.summary["gate_flags"]["c"]["b"] == sim.gate_flags["c"]["b"]
    assert res.summary["gate_flags"]["a"]["b"] == sim.gate_flags["a"]["b"]
