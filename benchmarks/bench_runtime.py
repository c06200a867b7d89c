"""Runtime benchmark: lockstep speed vs a bare Zenoh lockstep round, realtime misses/RSS/CPU, messages per step.

    python benchmarks/bench_runtime.py                 # everything (several minutes on 2 cores)
    python benchmarks/bench_runtime.py --only lockstep --reps 2
    python benchmarks/bench_runtime.py --only realtime --rt-steps 1200
    python benchmarks/bench_runtime.py --only budget --reps 3    # why the lockstep ratio is what it is
    python benchmarks/bench_runtime.py --only stalls --reps 4    # a late world's catch-up, A/B

*Lockstep*: ``run_scenario(mode="lockstep")`` of the 4-, 16- and 32-AV scenarios, next to a *bare
round* measured in the same invocation: the same processes (a hub, a world, one per AV) on the same
loopback mesh, the same subscriptions (each AV to its in-neighbours and its sensor key, the world to
every AV message; the AVs' data callbacks on Zenoh's receiving thread, as the runtime's), the same
message sizes (those the codec produces for that scenario) and the same clock (the world publishes
step k+1 once every AV published step k; an AV publishes on its sensor tick and waits for its
in-neighbours) — but no codec, no observer math, no bookkeeping.  Its steps/s is the transport's own limit for this protocol; the ratio runtime/bare is the target
(≥ 0.7).  Runs alternate bare/runtime ``--reps`` times and the best of each is kept (the machine is
shared; the best is the least disturbed).

*Realtime*: 32 AVs (highway-32) at dt = 0.05 s for ``--rt-steps`` steps: deadline misses (and the
first and last step each AV missed at: a start-up transient or a burst mid-run), the world's overruns,
each agent's peak RSS and CPU time (sampled from /proc).

*Budget* (``--only budget``, not in the default run): where the lockstep ratio goes.  Both the bare round
and the runtime are CPU-bound on 2 cores, so their steps/s follow their CPU per step (every process's, the
router's included, read from /proc over the steady middle of alternating runs).  Next to them, the work a
run must do per step (the world's and every AV's codec and math, ``hot_work``) timed in one thread: in a
tight loop, and in bursts each after a 0.5 ms wait, as in a run, where each process works a fraction of a
millisecond between waits while others run.  ``bare / (bare + work)`` bounds the ratio for a runtime whose
plumbing cost no more than the bare round's: the target 0.7 needs the runtime's extra CPU per step within
0.43 x the bare round's.

*Stalls* (``--only stalls``, not in the default run): realtime highway-32 with the world stopped 5 times
(SIGSTOP, ``--stall-ms``), its late ticks sent back to back (``--catch-up-gap 0``), 0.5 dt apart (the
default) or not caught up at all (``1``: its schedule slips by the lateness), alternating: the deadline
misses a late world causes.

*Messages*: measured messages per step (world-side count) and deliveries per step (sum of what the
agents accepted) beside the paper's Table 1 (links × communication rate per step).

The design is ``simple_design`` (local Kalman gains): speed does not depend on the gains, and the
default design of a 32-AV scenario takes ~20 s to compute.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENARIOS = {"paper-fig1": 1000, "platoon-16": 400, "highway-32": 200}  # name -> lockstep steps
# --only budget: (bare, runtime) steps for runs of ~5-10 s each on 2 cores (CPU is read over their middle)
BUDGET_STEPS = {"paper-fig1": (6000, 3000), "platoon-16": (1500, 800), "highway-32": (700, 350)}
BURST_GAP_S = 0.0005  # --only budget: the wait before each process's burst of work in the bursty hot loop


# ----------------------------------------------------------------------------- bare processes


def _bare_agent(a) -> int:
    import zenoh

    from itsobs_mesh.runtime.keys import Keys
    from itsobs_mesh.runtime.session import Liveliness, make_config, on_network_thread, open_session

    zenoh.init_log_from_env_or("error")
    keys = Keys(a.run)
    ins = [x for x in a.ins.split(",") if x]
    outs = [x for x in a.outs.split(",") if x]
    cond = threading.Condition()
    got: dict[int, set] = {}
    sensors: set[int] = set()
    stop = threading.Event()
    pad = bytes(max(0, a.size - 4))

    def on_msg(sample):
        b = sample.payload.to_bytes()
        k = struct.unpack_from("<I", b)[0]
        who = str(sample.key_expr).split("/")[-2]
        with cond:
            got.setdefault(k, set()).add(who)
            cond.notify_all()

    def on_sensor(sample):
        k = struct.unpack_from("<I", sample.payload.to_bytes())[0]
        with cond:
            sensors.add(k)
            cond.notify_all()

    def on_ctl(_sample):
        stop.set()
        with cond:
            cond.notify_all()

    with open_session(make_config(a.listen, a.connect, a.zenoh_config)) as s:  # Zenoh's pools as the runtime's
        subs = [
            s.declare_subscriber(keys.sensor(a.id), on_network_thread(on_sensor)),
            s.declare_subscriber(keys.all_ctl, on_ctl),
        ]
        subs += [s.declare_subscriber(keys.msg(j), on_network_thread(on_msg)) for j in ins]
        pub = s.declare_publisher(keys.msg(a.id))
        live = Liveliness(s, keys)
        tok = s.liveliness().declare_token(keys.alive("av", a.id))
        if live.wait_for({("world", "world"), *(("av", j) for j in set(ins) | set(outs))}, 60.0):
            return 1
        ready = s.liveliness().declare_token(keys.alive("ready", a.id))
        k = 1
        while not stop.is_set():
            with cond:
                while k not in sensors and not stop.is_set():
                    cond.wait(0.2)
                sensors.discard(k)
            if stop.is_set():
                break
            pub.put(struct.pack("<I", k) + pad)
            with cond:
                while not stop.is_set() and not set(ins) <= got.get(k, set()):
                    cond.wait(0.2)
                got.pop(k, None)
            k += 1
        ready.undeclare()
        tok.undeclare()
        live.close()
        pub.undeclare()
        for x in subs:
            x.undeclare()
    return 0


def _bare_world(a) -> int:
    import zenoh

    from itsobs_mesh.runtime.keys import Keys
    from itsobs_mesh.runtime.session import Liveliness, make_config, open_session

    zenoh.init_log_from_env_or("error")
    keys = Keys(a.run)
    sizes = json.loads(a.sizes)  # {av: sensor payload size}
    ids = list(sizes)
    cond = threading.Condition()
    count: dict[int, int] = {}

    def on_msg(sample):
        k = struct.unpack_from("<I", sample.payload.to_bytes())[0]
        with cond:
            count[k] = count.get(k, 0) + 1
            cond.notify_all()

    with open_session(make_config(a.listen, a.connect, a.zenoh_config)) as s:  # Zenoh's pools as the runtime's
        sub = s.declare_subscriber(keys.all_msgs, on_msg)  # as the runtime's world
        pubs = {av: s.declare_publisher(keys.sensor(av)) for av in ids}
        truth = s.declare_publisher(keys.truth)
        live = Liveliness(s, keys)
        tok = s.liveliness().declare_token(keys.alive("world", "world"))
        if live.wait_for({("ready", av) for av in ids}, 120.0):
            return 1
        pads = {av: bytes(max(0, n - 4)) for av, n in sizes.items()}
        tpad = bytes(max(0, a.truth_size - 4))
        t0 = time.monotonic()
        for k in range(1, a.steps + 1):
            head = struct.pack("<I", k)
            truth.put(head + tpad)
            for av in ids:
                pubs[av].put(head + pads[av])
            with cond:
                while count.get(k, 0) < len(ids):
                    if not cond.wait(10.0):
                        print(json.dumps({"error": f"stalled at step {k}"}), flush=True)
                        return 1
        wall = time.monotonic() - t0
        print(json.dumps({"steps": a.steps, "wall_s": wall, "steps_per_s": a.steps / wall, "t0_mono": t0}), flush=True)
        s.put(keys.ctl("stop"), b"stop")
        time.sleep(0.2)
        tok.undeclare()
        live.close()
        truth.undeclare()
        for p in pubs.values():
            p.undeclare()
        sub.undeclare()
    return 0


def _role_main(argv) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=("agent", "world"))
    p.add_argument("--run", required=True)
    p.add_argument("--id", default="world")
    p.add_argument("--ins", default="")
    p.add_argument("--outs", default="")
    p.add_argument("--size", type=int, default=0)
    p.add_argument("--sizes", default="{}")
    p.add_argument("--truth-size", type=int, default=0)
    p.add_argument("--steps", type=int, default=0)
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--zenoh-config", default=None)
    a = p.parse_args(argv)
    return _bare_agent(a) if a.role == "agent" else _bare_world(a)


# ----------------------------------------------------------------------------- bare round driver


def message_sizes(scn, params):
    """Payload sizes the codec produces for this scenario: AV message, sensor reading per AV, truth."""
    import numpy as np

    from itsobs_mesh.runtime import codec
    from itsobs_mesh.sim.world import World

    w = World(scn, 0)
    _, x, readings = w.step()
    msg = {
        a: len(codec.encode_av_message(codec.AvMessage(1, a, np.zeros(params.dim), readings.get(a), time.time())))
        for a in scn.av_ids
    }
    sensor = {
        a: len(codec.encode_sensor(codec.SensorReading(1, a, 1000, readings.get(a), time.time(), 0.0)))
        for a in scn.av_ids
    }
    truth = len(codec.encode_truth(codec.Truth(1, x)))
    return msg, sensor, truth


def bare_round(path: Path, steps: int, topology: str = "router", cpu: "_CpuSeries | None" = None) -> dict:
    import tempfile

    import zenoh

    from itsobs_mesh.design import simple_design
    from itsobs_mesh.runtime.keys import new_run_id
    from itsobs_mesh.runtime.launcher import _Children
    from itsobs_mesh.runtime.session import default_config, free_ports, make_config, open_session
    from itsobs_mesh.scenario import load_scenario

    scn = load_scenario(path)
    params = simple_design(scn).params(scn)
    msg, sensor, truth = message_sizes(scn, params)
    ids = scn.av_ids
    ins = {a: [ids[j] for j in range(params.n) if j != i and params.hears[i, j]] for i, a in enumerate(ids)}
    outs = {a: [ids[j] for j in range(params.n) if j != i and params.hears[j, i]] for i, a in enumerate(ids)}
    run = new_run_id("bare")
    ports = free_ports(2 + len(ids))
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    me = [sys.executable, str(Path(__file__).resolve())]
    workdir = Path(tempfile.mkdtemp(prefix="itsobs-bare-"))
    children = _Children(workdir)

    client = workdir / "client.json5"
    client.write_text(json.dumps(default_config(connect=[ep[0]], mode="client")))

    def net(i):
        if topology == "router":
            return ["--zenoh-config", str(client)]
        out = ["--listen", ep[i]]
        for t in ep[:i]:
            out += ["--connect", t]
        return out

    zenoh.init_log_from_env_or("error")
    with open_session(make_config([ep[0]], [], mode="router" if topology == "router" else "peer")):
        try:
            world = children.spawn(
                "world",
                [
                    *me,
                    "--bare-role",
                    "world",
                    "--run",
                    run,
                    "--sizes",
                    json.dumps(sensor),
                    "--truth-size",
                    str(truth),
                    "--steps",
                    str(steps),
                    *net(1),
                ],
            )
            for i, a in enumerate(ids, start=2):
                children.spawn(
                    f"av-{a}",
                    [
                        *me,
                        "--bare-role",
                        "agent",
                        "--run",
                        run,
                        "--id",
                        a,
                        "--ins",
                        ",".join(ins[a]),
                        "--outs",
                        ",".join(outs[a]),
                        "--size",
                        str(msg[a]),
                        *net(i),
                    ],
                )
            if cpu is not None:
                cpu.watch({c.name: c.proc.pid for c in children.items})
            world.proc.wait(timeout=120 + steps)
            children.wait_all(10.0)
        finally:
            children.shutdown(grace=2.0)
    lines = [ln for ln in world.log_path.read_text().splitlines() if ln.startswith("{")]
    out = json.loads(lines[-1]) if lines else {"error": world.tail()}
    out["msg_bytes"] = max(msg.values())
    return out


# ----------------------------------------------------------------------------- measurements


def runtime_lockstep(path: Path, steps: int, topology: str = "router", cpu: "_CpuSeries | None" = None) -> dict:
    from itsobs_mesh.design import simple_design
    from itsobs_mesh.runtime.launcher import run_scenario
    from itsobs_mesh.scenario import load_scenario

    scn = load_scenario(path)
    started = {}

    def ready(info):
        if cpu is not None:
            cpu.watch({n: pid for n, pid in info["pids"].items()})
        started["t0"] = time.monotonic()  # ctl/start follows: the world's clock starts within ~0.1 s

    res = run_scenario(
        path, steps=steps, design=simple_design(scn), run_timeout=60 + steps, topology=topology, on_ready=ready
    )
    return {**res.summary, "t0_mono": started.get("t0")}


_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """CPU time (user + system, s) of process ``pid`` so far, from /proc (OSError once it is gone)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / _TICK


class _CpuSeries(threading.Thread):
    """CPU time of a run's processes (the children, and this process: it hosts the router), sampled from /proc
    every 0.1 s, for the CPU each process spends per step in the steady part of a run."""

    def __init__(self):
        super().__init__(daemon=True)
        self.pids: dict[str, int] = {"router": os.getpid()}
        self.samples: list[tuple[float, dict[str, float]]] = []
        self.halt = threading.Event()

    def watch(self, pids: dict[str, int]) -> None:
        self.pids.update(pids)

    def run(self):
        while not self.halt.wait(0.1):
            now, cpu = time.monotonic(), {}
            for name, pid in list(self.pids.items()):
                try:
                    cpu[name] = _cpu_s(pid)
                except (OSError, IndexError, ValueError):
                    pass
            self.samples.append((now, cpu))

    def per_step(self, t0: float, wall: float, steps: int) -> dict[str, float]:
        """ms of CPU per step of each process over the middle of the run (20 %..85 % of its wall time: no
        start-up, no shutdown), from the samples that bracket that window."""
        lo, hi = t0 + 0.2 * wall, t0 + 0.85 * wall
        inside = [(t, c) for t, c in self.samples if lo <= t <= hi]
        if len(inside) < 2:
            return {}
        (ta, a), (tb, b) = inside[0], inside[-1]
        rate = steps / wall  # steps per second of the whole run (steady: start-up is not in wall)
        return {n: 1000 * (b[n] - a[n]) / (tb - ta) / rate for n in b if n in a}


def hot_work(path: Path, steps: int, gap_s: float = 0.0) -> dict:
    """The per-step work of a run done in one process, one thread, in a tight loop (warm caches, no Zenoh, no
    threads): the world's step, its ticks and truth encoded, the AVs' messages decoded as the world does;
    each AV's protocol machine fed its tick and its neighbours' messages (decoding, the gate, the
    posterior) and its message encoded.  A floor: a real run does all of this and its plumbing, in 2 + n processes.

    With ``gap_s`` > 0 each process's part of a step (the world's tick, an AV's publishing, the world's
    recording, an AV's update) is one burst after a wait of ``gap_s``, as in a run, where every process
    waits between its bursts and others run meanwhile; the waits are not timed, only the work after them."""
    from itsobs_mesh.design import simple_design
    from itsobs_mesh.runtime import codec
    from itsobs_mesh.runtime.agent.core import AgentCore, CoreConfig, Publish
    from itsobs_mesh.runtime.agent.setup import AgentSetup
    from itsobs_mesh.runtime.fault_view import FaultTimeline
    from itsobs_mesh.runtime.keys import Keys
    from itsobs_mesh.scenario import load_scenario
    from itsobs_mesh.sim.world import World

    scn = load_scenario(path)
    params = simple_design(scn).params(scn)
    setup = AgentSetup.from_scenario(scn, params)
    keys = Keys("hot")
    agents = {a: AgentCore(setup, a, keys, FaultTimeline(), CoreConfig(), 0.0) for a in scn.av_ids}
    for ag in agents.values():
        ag.prepare()
        for a in scn.av_ids:
            ag.on_alive("av", a, True, -1.0)
    world = World(scn, scn.seed)
    spent = {"world": 0.0, "agents": 0.0}

    def burst(who, work):
        """One process's burst of work, timed (after a wait of ``gap_s``, untimed)."""
        if gap_s > 0:
            time.sleep(gap_s)
        t = time.process_time()
        out = work()
        spent[who] += time.process_time() - t
        return out

    def tick(k, total):
        _, x, readings = world.step()
        codec.encode_truth(codec.Truth(k, x))
        return readings, {
            a: codec.encode_sensor(codec.SensorReading(k, a, total, readings.get(a), 0.0, 0.0, -1)) for a in scn.av_ids
        }

    def publish(k, ag, tick_payload):
        """An AV's tick as its node hands it to the machine, and the message it publishes."""
        ag.on_tick(keys.sensor(ag.me), tick_payload, 0.0)
        (msg,) = [a.message for a in ag.poll(0.0) if type(a) is Publish]
        return None, codec.encode_av_message(msg)

    def record(msgs):
        for a, b in msgs.items():
            codec.decode_av_message(b, sender=a, dim=world.x.size, measurement=False)

    def update(ag, own, msgs):
        """Its neighbours' messages as its node hands them over: decoding, the gate, the posterior."""
        for j in ag.in_nbrs:
            codec.peek_av_step(msgs[j])  # the node's wake filter
            ag.on_message(keys.msg(j), msgs[j], 0.0)
        ag.poll(0.0)

    warm = steps // 5  # not counted: the first steps fill the caches (gate scales, plans, matrix records)
    for k in range(1, warm + steps + 1):
        if k == warm + 1:
            spent.update(world=0.0, agents=0.0)
        _, ticks = burst("world", lambda: tick(k, warm + steps))
        sent = {a: burst("agents", lambda ag=ag: publish(k, ag, ticks[ag.me])) for a, ag in agents.items()}
        msgs = {a: b for a, (_, b) in sent.items()}
        burst("world", lambda: record(msgs))
        for a, ag in agents.items():
            burst("agents", lambda ag=ag: update(ag, sent[ag.me][0], msgs))
    t_world, t_agents = spent["world"], spent["agents"]
    return {
        "world_ms": 1000 * t_world / steps,
        "agents_ms": 1000 * t_agents / steps,
        "agent_ms": 1000 * t_agents / steps / len(agents),
    }


def cpu_budget(path: Path, bare_steps: int, rt_steps: int, reps: int, topology: str) -> dict:
    """Where the runtime's CPU goes next to the bare round's, in the same invocation: each process's CPU per
    step in the steady part of alternating bare and runtime runs (the median of ``reps`` runs each), and the
    hot-loop floor of the work.  Both are CPU-bound on 2 cores, so steps/s follows CPU per step: the ratio
    could reach at most bare / (bare + floor) even if the runtime's work ran as in the hot loop and its
    plumbing cost what the bare round's does."""
    import statistics

    runs = {"bare": [], "runtime": []}
    for _ in range(reps):
        for kind in ("bare", "runtime"):
            cpu = _CpuSeries()
            cpu.start()
            try:
                if kind == "bare":
                    out = bare_round(path, bare_steps, topology, cpu)
                else:
                    out = runtime_lockstep(path, rt_steps, topology, cpu)
            finally:
                cpu.halt.set()
                cpu.join()
            if "steps_per_s" not in out or out.get("t0_mono") is None:
                continue
            per = cpu.per_step(out["t0_mono"], out["wall_s"], out["steps"])
            if per:
                runs[kind].append((out["steps_per_s"], per))
    res = {}
    for kind, rs in runs.items():
        if not rs:
            return {"error": f"no {kind} run gave CPU samples"}
        med = lambda xs: statistics.median(xs)  # noqa: E731
        names = set.intersection(*(set(p) for _, p in rs))
        per = {n: med([p[n] for _, p in rs]) for n in names}
        avs = [v for n, v in per.items() if n not in ("world", "router")]
        res[kind] = {
            "steps_per_s": med([s for s, _ in rs]),
            "total_ms": sum(per.values()),
            "agent_ms": sum(avs) / len(avs),
            "world_ms": per.get("world", float("nan")),
            "router_ms": per.get("router", float("nan")),
            "runs": len(rs),
        }
    res["hot"] = hot_work(path, max(200, rt_steps))
    res["bursts"] = hot_work(path, max(100, rt_steps // 3), BURST_GAP_S)
    bare = res["bare"]["total_ms"]
    for kind in ("hot", "bursts"):
        res[kind]["total_ms"] = res[kind]["world_ms"] + res[kind]["agents_ms"]
        res[kind]["bound"] = bare / (bare + res[kind]["total_ms"])
    return res


def _steal_s() -> float:
    """CPU time the hypervisor gave other guests while this machine's CPUs wanted to run (all CPUs, s)."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / _TICK
    except (OSError, IndexError, ValueError):
        return float("nan")


class _Sampler(threading.Thread):
    """Peak RSS and latest CPU time of each child, from /proc, every 0.5 s; and the host's steal time."""

    def __init__(self):
        super().__init__(daemon=True)
        self.pids: dict[str, int] = {}
        self.rss: dict[str, int] = {}
        self.cpu: dict[str, float] = {}
        self.stop = threading.Event()
        self.steal0 = self.steal_last = _steal_s()
        self.steal_worst = 0.0  # the most steal time in one 0.5 s sample (all CPUs)

    def run(self):
        while not self.stop.wait(0.5):
            steal = _steal_s()
            self.steal_worst = max(self.steal_worst, steal - self.steal_last)
            self.steal_last = steal
            for name, pid in list(self.pids.items()):
                try:
                    st = Path(f"/proc/{pid}/status").read_text()
                    rss = int(st.split("VmRSS:")[1].split()[0]) // 1024
                    cpu = _cpu_s(pid)
                except (OSError, IndexError, ValueError):
                    continue
                self.rss[name] = max(self.rss.get(name, 0), rss)
                self.cpu[name] = cpu


def runtime_realtime(path: Path, steps: int) -> dict:
    from itsobs_mesh.design import simple_design
    from itsobs_mesh.runtime.launcher import run_scenario
    from itsobs_mesh.scenario import load_scenario

    scn = load_scenario(path)
    sampler = _Sampler()
    sampler.start()
    t0 = {}

    def ready(info):
        sampler.pids.update(info["pids"])
        sampler.pids["launcher+router"] = os.getpid()
        t = os.times()
        t0["launcher_cpu"] = t.user + t.system  # this process also ran the lockstep part: count from here
        t0["t"] = time.monotonic()

    res = run_scenario(
        path,
        mode="realtime",
        steps=steps,
        design=simple_design(scn),
        on_ready=ready,
        run_timeout=120 + steps * scn.dt * 2,
    )
    sampler.stop.set()
    s = res.summary
    agents = [n for n in sampler.rss if n.startswith("av-")]
    misses = {av: row["deadline_misses"] for av, row in s["per_av"].items()}
    return {
        "steps": s["steps"],
        "dt": s["dt"],
        "wall_s": s["wall_s"],
        "deadline_misses_total": sum(v or 0 for v in misses.values()),
        "deadline_misses_max_av": max(misses.items(), key=lambda kv: kv[1] or 0),
        "late_total": sum(row["late"] or 0 for row in s["per_av"].values()),
        # per AV: first and last step with a miss — start-up transients vs misses mid-run
        "miss_steps": {av: row["miss_steps"] for av, row in s["per_av"].items() if row.get("miss_steps")},
        "decode_errors_total": sum(row["decode_errors"] or 0 for row in s["per_av"].values()),
        "arc_steps": s["arcs"] * s["steps"],
        "world_overruns": s["world_overruns"],
        "world_fanout_max_ms": s.get("world_fanout_max_ms"),
        "world_fanout_slow_steps": s.get("world_fanout_slow_steps"),
        "agent_rss_mb_max": max(sampler.rss[n] for n in agents),
        "agent_rss_mb_mean": sum(sampler.rss[n] for n in agents) / len(agents),
        "world_rss_mb": sampler.rss.get("world"),
        "agent_cpu_s_mean": sum(sampler.cpu[n] for n in agents) / len(agents),
        "agent_cpu_pct_mean": 100 * sum(sampler.cpu[n] for n in agents) / len(agents) / s["wall_s"],
        "world_cpu_s": sampler.cpu.get("world"),
        "launcher_cpu_s": sum(os.times()[:2]) - t0["launcher_cpu"],
        "launcher_rss_mb": sampler.rss.get("launcher+router"),
        "messages_per_step": s["messages_per_step"],
        "deliveries_per_step": s["deliveries_per_step"],
        "arcs": s["arcs"],
        "n": s["n_avs"],
        "steal_s": sampler.steal_last - sampler.steal0,
        "steal_worst_half_s": sampler.steal_worst,
    }


def runtime_stalls(path: Path, steps: int, stalls: int, stall_ms: float, gap: float) -> dict:
    """A realtime run whose world is stopped (SIGSTOP) ``stalls`` times for ``stall_ms``, evenly over the
    middle of the run, with the world's ``--catch-up-gap`` ``gap``: the deadline misses the stalls cause."""
    import signal

    from itsobs_mesh.design import simple_design
    from itsobs_mesh.runtime.launcher import run_scenario
    from itsobs_mesh.scenario import load_scenario

    scn = load_scenario(path)
    done = []

    def ready(info):
        pid = info["pids"]["world"]
        span = steps * scn.dt

        def stall():
            time.sleep(1.0 + 0.15 * span)  # ~1 s from ready to the first tick; then clear of start-up
            for _ in range(stalls):
                try:
                    os.kill(pid, signal.SIGSTOP)
                    time.sleep(stall_ms / 1000)
                finally:
                    os.kill(pid, signal.SIGCONT)
                done.append(time.monotonic())
                time.sleep(0.7 * span / stalls)

        threading.Thread(target=stall, daemon=True).start()

    res = run_scenario(
        path,
        mode="realtime",
        steps=steps,
        design=simple_design(scn),
        on_ready=ready,
        run_timeout=120 + steps * scn.dt * 2,
        world_args=["--catch-up-gap", str(gap)],
    )
    rows = res.summary["per_av"].values()
    return {
        "misses": sum(r["deadline_misses"] or 0 for r in rows),
        "late": sum(r["late"] or 0 for r in rows),
        "avs_with_misses": sum(1 for r in rows if r["deadline_misses"]),
        "stalls": len(done),
        "overruns": res.summary["world_overruns"],
        "slip_ms": 1000.0 * res.summary["world_clock_slip_s"],
    }


def table1(n: int, arcs: int, measured_msgs: float, measured_deliv: float, diameter: int) -> str:
    return (
        f"  Table 1 (links x rate per step), n = {n}: [26] n(n-1)x1 = {n * (n - 1)}; [27-29] 3n x1 = {3 * n}; "
        f"[30,31] n x L, L > diameter {diameter}: > {n * diameter}; this work n x1 = {n}\n"
        f"  measured: messages per step {measured_msgs:.2f} (= n), deliveries per step {measured_deliv:.2f} "
        f"(arcs = {arcs})"
    )


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--bare-role":
        return _role_main(argv[1:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--only",
        choices=("lockstep", "realtime", "budget", "stalls"),
        help="one section (budget and stalls are not in the default run: they diagnose the lockstep "
        "ratio and realtime misses)",
    )
    p.add_argument("--stall-ms", type=float, default=60.0, help="--only stalls: how long each stop of the world lasts")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--scale", type=float, default=1.0, help="multiply the lockstep step counts")
    p.add_argument("--rt-steps", type=int, default=1200)
    p.add_argument("--json", metavar="FILE", help="also write all numbers here")
    p.add_argument(
        "--topology",
        choices=("router", "mesh"),
        default="router",
        help="topology of both the runtime and the bare round (default: the runtime's default)",
    )
    a = p.parse_args(argv)
    import networkx as nx

    from itsobs_mesh.graph.network import Network
    from itsobs_mesh.scenario import load_scenario

    out: dict = {}
    if a.only in (None, "lockstep"):
        print(
            f"Lockstep ({a.topology}): runtime vs bare Zenoh round (same processes, topology, subscriptions, "
            f"message sizes, clock); load average before: {os.getloadavg()[0]:.1f}"
        )
        for name, steps in SCENARIOS.items():
            path = ROOT / "deploy" / "scenarios" / f"{name}.toml"
            steps = max(20, int(steps * a.scale))
            bare, rt = [], []
            last = None
            for _ in range(a.reps):
                b = bare_round(path, steps, a.topology)
                if "steps_per_s" in b:
                    bare.append(b["steps_per_s"])
                last = runtime_lockstep(path, steps, a.topology)
                rt.append(last["steps_per_s"])
            best_b, best_r = max(bare) if bare else float("nan"), max(rt)
            scn = load_scenario(path)
            net = Network.from_scenario(scn)
            diam = nx.diameter(net.graph()) if net.is_strongly_connected() else -1
            print(
                f"  {name:11s} n={len(scn.av_ids):2d} steps={steps:4d}: runtime {best_r:7.1f} steps/s, bare {best_b:7.1f} "
                f"steps/s, ratio {best_r / best_b:.2f} (target >= 0.7)   [all runtime {', '.join(f'{x:.1f}' for x in rt)}; "
                f"bare {', '.join(f'{x:.1f}' for x in bare)}; msg {b.get('msg_bytes')} B]"
            )
            print(table1(len(scn.av_ids), last["arcs"], last["messages_per_step"], last["deliveries_per_step"], diam))
            out[name] = {
                "steps": steps,
                "runtime_steps_per_s": rt,
                "bare_steps_per_s": bare,
                "ratio": best_r / best_b,
                "messages_per_step": last["messages_per_step"],
                "deliveries_per_step": last["deliveries_per_step"],
                "arcs": last["arcs"],
            }
    if a.only == "budget":
        print(
            f"CPU budget ({a.topology}): ms of CPU per step, steady part of each run, median of {a.reps} "
            f"alternating bare/runtime runs; hot = the same work in one thread (benchmarks/bench_runtime.py hot_work)"
        )
        for name, (bare_steps, rt_steps) in BUDGET_STEPS.items():
            path = ROOT / "deploy" / "scenarios" / f"{name}.toml"
            r = cpu_budget(path, int(bare_steps * a.scale), int(rt_steps * a.scale), a.reps, a.topology)
            if "error" in r:
                print(f"  {name}: {r['error']}")
                continue
            b, t = r["bare"], r["runtime"]
            print(
                f"  {name:11s} bare    {b['steps_per_s']:7.1f} steps/s, CPU {b['total_ms']:6.2f} ms/step "
                f"(agent {b['agent_ms']:.3f}, world {b['world_ms']:.3f}, router {b['router_ms']:.3f})"
            )
            print(
                f"  {'':11s} runtime {t['steps_per_s']:7.1f} steps/s, CPU {t['total_ms']:6.2f} ms/step "
                f"(agent {t['agent_ms']:.3f}, world {t['world_ms']:.3f}, router {t['router_ms']:.3f}); "
                f"ratio {t['steps_per_s'] / b['steps_per_s']:.2f}, CPU ratio {b['total_ms'] / t['total_ms']:.2f}; "
                f"runtime - bare = {t['total_ms'] - b['total_ms']:.2f} ms/step"
            )
            for kind, what in (
                ("hot", "work, hot loop   "),
                ("bursts", f"work in bursts ({1000 * BURST_GAP_S:g} ms waits)"),
            ):
                h = r[kind]
                print(
                    f"  {'':11s} {what} {h['total_ms']:6.2f} ms/step (agent {h['agent_ms']:.3f}, world "
                    f"{h['world_ms']:.3f}): ratio bound bare / (bare + work) = {h['bound']:.2f}"
                )
            out.setdefault("budget", {})[name] = r
    if a.only == "stalls":
        from itsobs_mesh.runtime.world_node import CATCH_UP_GAP

        path = ROOT / "deploy" / "scenarios" / "highway-32.toml"
        steps = min(a.rt_steps, 600)
        print(
            f"Stalls: highway-32 realtime, {steps} steps, the world stopped 5 times for {a.stall_ms:g} ms each "
            f"(SIGSTOP), late ticks sent back to back (--catch-up-gap 0), 0.5 dt apart, or none caught up (1: the "
            f"clock slips); the default {CATCH_UP_GAP}; {a.reps} alternating runs each"
        )
        got: dict[float, list[dict]] = {g: [] for g in sorted({0.0, 0.5, 1.0, CATCH_UP_GAP})}
        for _ in range(a.reps):
            for gap in got:
                r = runtime_stalls(path, steps, 5, a.stall_ms, gap)
                got[gap].append(r)
                print(
                    f"  gap {gap:4.2f} dt: deadline misses {r['misses']:5d} (AVs with misses {r['avs_with_misses']:2d}), "
                    f"late messages {r['late']}, world overruns {r['overruns']} (clock slipped {r['slip_ms']:.0f} ms), "
                    f"stalls {r['stalls']}",
                    flush=True,
                )
        for gap, rs in got.items():
            ms = sorted(r["misses"] for r in rs)
            late = sorted(r["overruns"] for r in rs)
            print(
                f"  gap {gap:4.2f} dt: runs with misses {sum(1 for m in ms if m)} of {len(ms)}, misses {ms}, "
                f"late ticks {late}"
            )
        out["stalls"] = {str(g): rs for g, rs in got.items()}
    if a.only in (None, "realtime"):
        path = ROOT / "deploy" / "scenarios" / "highway-32.toml"
        print(f"Realtime: highway-32, dt = 0.05 s, {a.rt_steps} steps; load average before: {os.getloadavg()[0]:.1f}")
        r = runtime_realtime(path, a.rt_steps)
        print(
            f"  deadline misses {r['deadline_misses_total']} of {r['arc_steps']} arc-steps (worst AV "
            f"{r['deadline_misses_max_av']}), late messages {r['late_total']}, decode errors "
            f"{r['decode_errors_total']}, world overruns {r['world_overruns']}, wall {r['wall_s']:.1f} s"
        )
        print(
            f"  the world's tick fan-out (first to last sensor put): longest {r['world_fanout_max_ms']:.1f} ms; "
            f"steps over dt/4: {r['world_fanout_slow_steps']}"
        )
        ms = r["miss_steps"]
        if ms:
            late_start = sorted(av for av, (f, l) in ms.items() if l > 20)
            print(
                f"  AVs with misses: {len(ms)}; misses between steps {min(f for f, _ in ms.values())} and "
                f"{max(l for _, l in ms.values())}; AVs with a miss after step 20: {len(late_start)} "
                f"({', '.join(f'{av} {ms[av][0]}-{ms[av][1]}' for av in late_start) or 'none'})"
            )
        print(
            f"  agent RSS peak max {r['agent_rss_mb_max']} MB, mean {r['agent_rss_mb_mean']:.1f} MB (target <= 80); "
            f"world {r['world_rss_mb']} MB"
        )
        print(
            f"  agent CPU mean {r['agent_cpu_s_mean']:.2f} s ({r['agent_cpu_pct_mean']:.1f} % of one core); "
            f"world CPU {r['world_cpu_s']:.2f} s; launcher (hosts the router) CPU {r['launcher_cpu_s']:.2f} s, "
            f"RSS {r['launcher_rss_mb']} MB"
        )
        print(
            f"  messages per step {r['messages_per_step']:.2f} (n = {r['n']}), deliveries per step "
            f"{r['deliveries_per_step']:.2f} (arcs = {r['arcs']})"
        )
        print(
            f"  host steal time (CPU the hypervisor gave other guests, /proc/stat): {r['steal_s']:.2f} s in the run, "
            f"at most {r['steal_worst_half_s']:.2f} s in one 0.5 s sample ({os.cpu_count()} CPUs)"
        )
        out["realtime"] = r
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
