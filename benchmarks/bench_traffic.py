"""Moving-traffic benchmark: the CI-diffusion observer next to the paper's fixed-gain observer, a local
Kalman filter per AV and a centralized Kalman filter, on the shipped SUMO scenarios, in one run.

    python benchmarks/bench_traffic.py                 # highway-merge and dense-32, 80 s each
    python benchmarks/bench_traffic.py --only merge --steps 400
    python benchmarks/bench_traffic.py --only realtime --steps 400   # `run --mode realtime` of dense-32
    python benchmarks/bench_traffic.py --only agent     # one dense-32 agent's protocol machine, no Zenoh

For each method: position coverage (fraction of scored AV×HDV×steps with error < 1 m / < 0.5 m) over
every scored step and over trackable ones, position RMSE (over estimates held) and its ratio to the
centralized filter's, per-HDV and per-AV RMSE spread, and NEES (mean of eᵀP⁻¹e/m) for the filters that
carry covariances.  Then the speed of `simulate` on the merge scenario without baselines: steps/s
(wall and this process's CPU time: on a shared host the CPU figure is the one to compare),
its ratio to the 200 steps/s target and to real time (20 Hz), and SUMO's own share measured alone.
Then (``realtime``) the distributed run of dense-32 at 20 Hz (a world process and 32 AV processes over
Zenoh, ``run --mode realtime --agent-nice 19``: the agents after the world, as on a host that runs
nothing else; ``--agent-nice N`` to compare): the ticks the world sent late by more than dt/2 (its overruns) and how many of them followed
CPU time the hypervisor took from this machine (``world_overruns_after_steal``), the rate its clock held
against 20 Hz, the senders' messages the AVs missed at their deadline against every delivery the radio
made, and the CPU time per step of the world (and of its clock alone) and of all agents (read from /proc)
and of the launcher (its Zenoh router routes every message) against the 100 ms two cores have per 50 ms step.
Targets (issue 18.8): on trackable steps coverage within 5 % of central and RMSE ≤ 1.5× central;
far above local-only; ≥ 200 steps/s on the merge scenario; realtime 20 Hz on dense-32 with zero
world overruns.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from itsobs_mesh.scenario import load_scenario  # noqa: E402
from itsobs_mesh.traffic.simulate import simulate_traffic  # noqa: E402
from itsobs_mesh.traffic.sumo import SumoSource  # noqa: E402

SCENARIOS = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"
FILES = {"merge": "highway-merge.toml", "dense": "dense-32.toml"}


def pct(x) -> str:
    return "    —" if x is None else f"{100 * x:5.1f}"


def quality(name: str, steps: int | None) -> None:
    s = load_scenario(SCENARIOS / FILES[name])
    t0 = time.perf_counter()
    d = simulate_traffic(s, steps=steps, baselines=True).summary()
    wall = time.perf_counter() - t0
    print(f"\n== {s.name}: {len(s.avs)} AVs, {len(s.hdvs)} HDVs, {d['steps']} steps, seed {d['seed']} ({wall:.1f} s)")
    red = d["redundancy"]
    print(
        f"   trackable {pct(d['trackable_fraction'])} % of scored AV×HDV×steps; G_W(k) 2-link-connected "
        f"{pct(red['fraction_2_link_connected'])} %, 2-node-connected {pct(red['fraction_2_node_connected'])} %; "
        f"{len(d['alarms'])} blind alarms"
    )
    rows = [("ci-diffusion", d), *((k, d["baselines"][k]) for k in ("paper", "local", "central"))]
    central = d["baselines"]["central"]
    print(
        f"   {'method':13s} {'<1m':>6s} {'<0.5m':>6s} {'<1m trk':>8s} {'<0.5m trk':>9s} {'RMSE':>9s} {'RMSE trk':>9s}"
        f" {'×central':>9s} {'HDV RMSE max':>12s} {'NEES':>6s}"
    )
    for label, b in rows:
        rt, ct = b["rmse_position_trackable"], central["rmse_position_trackable"]
        hdv = [v["rmse_position"] for v in b["per_hdv"].values() if v["rmse_position"] is not None]
        nees = f"{b['nees']:6.2f}" if "nees" in b else "     —"
        print(
            f"   {label:13s} {pct(b['coverage']['1m']):>6s} {pct(b['coverage']['0.5m']):>6s} "
            f"{pct(b['coverage_trackable']['1m']):>8s} {pct(b['coverage_trackable']['0.5m']):>9s} "
            f"{b['rmse_position']:9.3f} {rt:9.3f} {rt / ct:9.2f} {max(hdv):12.3f} {nees}"
        )
    ci_t, c_t = d["coverage_trackable"], central["coverage_trackable"]
    print(
        f"   ci vs central on trackable steps: coverage <1 m {ci_t['1m'] / c_t['1m']:.3f}×, <0.5 m "
        f"{ci_t['0.5m'] / c_t['0.5m']:.3f}× (target ≥ 0.95), RMSE "
        f"{d['rmse_position_trackable'] / central['rmse_position_trackable']:.2f}× (target ≤ 1.5)"
    )
    per_av = [v["rmse_position"] for v in d["per_av"].values() if v["rmse_position"] is not None]
    print(f"   ci per-AV RMSE: min {min(per_av):.3f} m, median {np.median(per_av):.3f} m, max {max(per_av):.3f} m")
    fr = d["baselines"]["paper"]["frozen_topologies"]
    print(
        f"   paper observer, spectral radius of the frozen topologies met (first {fr['distinct_met']} distinct, "
        f"per HDV): min {fr['spectral_radius_min']:.4f}, median {fr['spectral_radius_median']:.4f}, "
        f"max {fr['spectral_radius_max']:.4f}; ρ ≥ 1 in {pct(fr['fraction_unstable'])} %"
    )


def speed(steps: int | None) -> None:
    s = load_scenario(SCENARIOS / FILES["merge"])
    n = steps or s.steps
    t0, c0 = time.perf_counter(), time.process_time()
    simulate_traffic(s, steps=n)
    sim, sim_cpu = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    with SumoSource(s) as src:
        for _ in range(n):
            src.step()
    sumo, sumo_cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"\n== speed: simulate {s.name}, {n} steps (observer only, with SUMO start and warm-up)")
    for label, t, u in (("wall", sim, sumo), ("CPU", sim_cpu, sumo_cpu)):
        print(
            f"   {label:4s} {n / t:7.1f} steps/s = {n / t / 200:.2f}× the 200 steps/s target, {n / t / 20:.1f}× real "
            f"time (20 Hz); SUMO alone {n / u:7.1f} steps/s ({100 * u / t:.0f} % of the run)"
        )
    with open("/proc/loadavg") as f:
        print(f"   host load average (1 min) during the run: {f.read().split()[0]} on {os.cpu_count()} CPUs")


def realtime(steps: int | None, agent_nice: int = 19, gap: float | None = None, clocks: int | None = None) -> None:
    """One realtime dense-32 run (``run --mode realtime --agent-nice``); ``gap``, ``clocks``: the world's
    ``--catch-up-gap`` (1: its clock slips instead of catching up) and ``--clock-threads`` (None: its defaults)."""
    from child_cpu import ChildCpu
    from host_steal import STALL_MS, StealSampler, stalls

    from itsobs_mesh.runtime.launcher import run_scenario

    path = SCENARIOS / FILES["dense"]
    s = load_scenario(path)
    n = steps or s.steps
    children = ChildCpu()
    first: dict[str, float] = {}

    def ready(info: dict) -> None:  # the clock starts now: CPU spent joining is not the step's
        first["start"] = time.monotonic()
        children.ready(info)
        first["launcher"] = time.process_time()  # this process: the launcher and its Zenoh router

    sampler = StealSampler().start()
    res = run_scenario(
        path,
        mode="realtime",
        steps=n,
        join_timeout=120,
        run_timeout=300 + 3 * n * s.dt,
        on_ready=ready,
        agent_nice=agent_nice,
        world_args=[*([] if gap is None else ["--catch-up-gap", str(gap)])]
        + ([] if clocks is None else ["--clock-threads", str(clocks)]),
    )
    launcher = time.process_time() - first.get("launcher", time.process_time())
    host = stalls(sampler.stop(), first.get("start", 0.0), time.monotonic())
    d = res.summary
    misses = sum(r.get("deadline_misses") or 0 for r in d["per_av"].values())
    delivered = sum(r.get("received") or 0 for r in d["per_av"].values()) + misses
    world = children.spent("world")
    agents = children.total() - world
    print(
        f"\n== realtime: run {s.name} --mode realtime, {d['steps']} steps at {1 / s.dt:.0f} Hz, {len(s.av_ids)} AV processes "
        f"(agents at nice +{res.summary['agent_nice']}, world --catch-up-gap {'default' if gap is None else gap}, "
        f"--clock-threads {'default' if clocks is None else clocks})"
    )
    print(
        f"   world overruns (ticks late by > dt/2): {d['world_overruns']} of {d['steps']} "
        f"({100 * d['world_overruns'] / max(d['steps'], 1):.1f} %), {d['world_overruns_after_steal']} of them after the "
        f"hypervisor took >= 20 ms of CPU from this VM just before their span; its clock held {d['ticks_per_s']:.1f} Hz = "
        f"{d['ticks_per_s'] * s.dt:.2f}× 20 Hz (first tick to last; its schedule slipped {1000 * d['world_clock_slip_s']:.0f} ms); fan-out max {d['world_fanout_max_ms']:.1f} ms; "
        f"late spans {d['world_overrun_spans'][:8]}"
    )
    print(
        f"   AV deadline misses: {misses} of {delivered} deliveries ({100 * misses / max(delivered, 1):.1f} %); "
        f"coverage <1 m {pct(d['coverage']['1m'])} (trackable {pct(d['coverage_trackable']['1m'])}), "
        f"RMSE {d['rmse_position']:.3f} m"
    )
    print(
        f"   CPU per step: world {1000 * world / max(d['steps'], 1):.1f} ms ("
        f"{1000 * d['cpu_s_ticks'] / max(d['steps'] - 1, 1):.1f} ms between its first and last tick), all agents "
        f"{1000 * agents / max(d['steps'], 1):.1f} ms, launcher + router {1000 * launcher / max(d['steps'], 1):.1f} ms "
        f"= {(world + agents + launcher) / max(d['steps'], 1) / (2 * s.dt):.2f}× the {2000 * s.dt:.0f} ms two cores "
        "have per step"
    )
    print(
        f"   the host's stalls in the run (a vCPU stopped >= {STALL_MS:g} ms, /proc/stat steal): {host['stalls']} "
        f"({host['stalls_all_cpus']} of every vCPU at once); steal {100 * (host['steal_fraction'] or 0):.1f} % of "
        f"the vCPUs' time"
    )
    with open("/proc/loadavg") as f:
        print(f"   host load average (1 min) at the end: {f.read().split()[0]} on {os.cpu_count()} CPUs")


def agent(steps: int | None) -> None:
    """One dense-32 agent's protocol machine without Zenoh (``TrafficAgentCore`` driven directly, as its node
    drives it): per step a tick naming 12 senders, their 12 BeliefMessages, the poll, its own message
    encoded.  Its CPU per step against what one of the run's 34 processes has of two cores per 50 ms step
    (100 / 34 ms), and the codec's share."""
    from itsobs_mesh.estimation.ci_diffusion import Belief, ci_diffusion_step
    from itsobs_mesh.runtime import codec
    from itsobs_mesh.runtime.agent.core import CoreConfig, Publish
    from itsobs_mesh.runtime.agent.node import _encoded
    from itsobs_mesh.runtime.agent.traffic import TrafficAgentCore, TrafficSetup
    from itsobs_mesh.runtime.fault_view import FaultTimeline
    from itsobs_mesh.runtime.keys import Keys

    s = load_scenario(SCENARIOS / FILES["dense"])
    setup = TrafficSetup.from_scenario(s)
    N, m, p = setup.shape
    n = steps or 200
    ids = setup.av_ids
    core = TrafficAgentCore(setup, ids[0], Keys("bench"), FaultTimeline(), CoreConfig(), 0.0)
    core.prepare()
    for a in ids:
        core.on_alive("av", a, True, -1.0)
    core.on_alive("world", "world", True, -1.0)
    rng = np.random.default_rng(0)
    b = Belief.initial(setup.model, N)
    for _ in range(30):  # a belief that knows every HDV, as in the run
        b = ci_diffusion_step(setup.model, b, [], rng.normal(size=(1, N, p)), np.full((1, N), 0.5))
    senders, y, sg = ids[1:13], rng.normal(size=(N, p)), np.full(N, 0.5)
    total = n + 20

    def tick(k: int) -> bytes:
        t = codec.TrafficTick(True, tuple(senders), y, sg, tuple(senders))
        return codec.encode_sensor(codec.SensorReading(k, ids[0], total, None, 0.0, 0.0, -1, (), t))

    ticks = [tick(k) for k in range(1, total + 1)]
    msgs = [
        [
            codec.encode_belief_message(codec.BeliefMessage(k, j, b.info, b.vec, b.known, y, sg, trace=b.trace))
            for j in senders
        ]
        for k in range(1, total + 1)
    ]
    tk, mk = core.keys.sensor(ids[0]), [core.inbound_key(j) for j in senders]

    def run(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            core.on_tick(tk, ticks[k - 1], 0.0)
            for a in core.poll(0.0):
                if type(a) is Publish:
                    _encoded(a.message)
            for key, payload in zip(mk, msgs[k - 1]):
                core.on_message(key, payload, 0.0)
            for a in core.poll(0.0):
                if type(a) is Publish:
                    _encoded(a.message)

    run(1, 21)
    t0 = time.process_time()
    run(21, total + 1)
    per_step = (time.process_time() - t0) / n
    assert core.k == total and core.counters.decode_errors == 0
    payload = msgs[0][0]
    t0 = time.process_time()
    for _ in range(2000):
        codec.decode_belief_message(payload, sender=senders[0], hdvs=N, m=m, p=p)
    decode = (time.process_time() - t0) / 2000
    t0 = time.process_time()
    for _ in range(200):  # what the agent does of a step's 12 messages: each envelope, then the numbers at once
        codec.decode_belief_batch(
            [codec.decode_belief_envelope(x, sender=j, hdvs=N, m=m, p=p) for j, x in zip(senders, msgs[0])]
        )
    batch = (time.process_time() - t0) / 200
    budget = 2 * s.dt / (len(ids) + 2)
    print(f"\n== one {s.name} agent's protocol machine, no Zenoh ({n} steps, 12 senders a step)")
    print(
        f"   CPU per step {1000 * per_step:.3f} ms = {per_step / budget:.2f}× its share of two cores at 20 Hz "
        f"({1000 * budget:.2f} ms); decoding a step's 12 BeliefMessages ({len(payload)} bytes each) "
        f"{1e6 * batch:.0f} µs = {batch / per_step:.0%} of the step (one alone, envelope and numbers: "
        f"{1e6 * decode:.1f} µs)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("merge", "dense", "speed", "agent", "realtime"), action="append")
    ap.add_argument("--steps", type=int, help="steps per scenario (default: the scenario's, 80 s)")
    ap.add_argument(
        "--agent-nice",
        type=int,
        default=19,
        help="realtime: run --agent-nice (default 19: this host runs nothing else)",
    )
    ap.add_argument(
        "--catch-up-gap",
        type=float,
        action="append",
        help="realtime: the world's --catch-up-gap; given more than once, runs alternate between them (--reps each)",
    )
    ap.add_argument(
        "--clock-threads",
        type=int,
        action="append",
        help="realtime: the world's --clock-threads; given more than once, runs alternate between them",
    )
    ap.add_argument("--reps", type=int, default=1, help="realtime: runs per --catch-up-gap and --clock-threads")
    args = ap.parse_args()
    parts = args.only or ["merge", "dense", "speed", "agent", "realtime"]
    for name in ("merge", "dense"):
        if name in parts:
            quality(name, args.steps)
    if "speed" in parts:
        speed(args.steps)
    if "agent" in parts:
        agent(args.steps)
    if "realtime" in parts:
        for _ in range(args.reps):
            for gap in args.catch_up_gap or [None]:
                for clocks in args.clock_threads or [None]:
                    realtime(args.steps, args.agent_nice, gap, clocks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
