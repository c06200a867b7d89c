"""The distributed run: ``run`` (the launcher) and ``agent`` (one AV, started by the launcher or by hand).

The arguments are declared here, so building the parser never imports Zenoh; each handler turns them
into the runtime's typed options and imports the runtime only then.  The launcher starts its children
as ``python -m itsobs_mesh world|agent|recorder …`` (``cli/children.py``): one parser for every process.
"""

from __future__ import annotations

import argparse
import sys

from itsobs_mesh.cli.options import (
    add_fallback,
    add_isolate,
    add_json,
    add_scenario,
    add_steps_seed,
    add_zenoh,
    endpoints_of,
    moving_traffic_run,
    scenario_of,
)
from itsobs_mesh.cli.output import CliError, fmt, print_json, print_story
from itsobs_mesh.cli.progress import progress_for

# ---------------------------------------------------------------------- run


def add_run(sub) -> None:
    p = sub.add_parser(
        "run", help="run a scenario as a distributed system: a world process and one Zenoh process per AV"
    )
    add_scenario(p)
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: as fast as possible, step k+1 once every live AV published step k; "
        "realtime: the world ticks every dt",
    )
    add_steps_seed(p)
    p.add_argument("--run-id", metavar="RUN", help="run id prefixing every Zenoh key (default: unique)")
    p.add_argument(
        "--design",
        metavar="FILE",
        help="a design file written by `itsobs-mesh design -o` (default: the default design)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="use a --design file that is not certified stable (estimation errors may grow without bound)",
    )
    add_zenoh(
        p,
        connect="endpoint every process connects to instead of the loopback mesh, repeatable "
        "(e.g. tcp/HOST:PORT of a running `itsobs-mesh router`: every process is then its client)",
        config="Zenoh JSON5 config for every process (replaces the loopback mesh)",
    )
    p.add_argument(
        "--external",
        default="",
        metavar="IDS",
        help="comma-separated AV ids not spawned here; start them by hand with the `itsobs-mesh agent` "
        "command the launcher prints",
    )
    p.add_argument(
        "--topology",
        choices=("router", "mesh"),
        default="router",
        help="router: the launcher routes, every process is its client (default); mesh: peer-to-peer",
    )
    p.add_argument("--record", metavar="FILE.rrd", help="record the run into a Rerun file (a recorder process)")
    p.add_argument(
        "--join-timeout", type=float, default=60.0, metavar="S", help="seconds for every process to join (default 60)"
    )
    p.add_argument(
        "--agent-nice",
        type=int,
        default=0,
        metavar="N",
        help="the spawned agents lower their CPU priority by N (0-19, default 0): with 19 on a host that runs "
        "nothing else, an agent short of CPU misses deadlines (counted) rather than the world sending late ticks",
    )
    add_json(p)
    add_isolate(p)
    add_fallback(p)
    p.set_defaults(func=run_run)


def _announce(info: dict) -> None:
    remote = " ".join(info["remote_args"])
    print(
        f"itsobs-mesh run: run id {info['run_id']}; status/faults from another terminal:\n"
        f"  itsobs-mesh status --run {info['run_id']} {remote}\n"
        f"  itsobs-mesh inject --run {info['run_id']} {remote} KIND ARGS...",
        file=sys.stderr,
        flush=True,
    )


def run_run(args) -> int:
    from itsobs_mesh.runtime.launcher import RunError, RunOptions, launch, run_verdict

    scenario = scenario_of(args.scenario, args.steps)  # exit 2 before any process starts
    if scenario.traffic.kind == "sumo":
        moving_traffic_run(scenario, args)
    external = tuple(a for a in args.external.split(",") if a)
    unknown = sorted(set(external) - set(scenario.av_ids))
    if unknown:
        raise CliError(f"--external: {', '.join(unknown)} not AVs of {args.scenario} ({', '.join(scenario.av_ids)})")
    design = None
    if args.design is not None:
        from itsobs_mesh.cli.simulate import load_design_arg

        # a bad or uncertified (without --force) design file is exit 2 too; the launcher takes the Design
        design = load_design_arg(scenario, args.design, args.force)
    options = RunOptions(
        scenario=args.scenario,
        mode=args.mode,
        steps=args.steps,
        seed=args.seed,
        run_id=args.run_id,
        design=design,
        endpoints=endpoints_of(args),
        external=external,
        topology=args.topology,
        record=args.record,
        join_timeout=args.join_timeout,
        quiet_zenoh=args.json,
        isolate=args.isolate,
        fallback=args.fallback is not False and scenario.traffic.kind != "sumo",  # on unless --no-fallback
        agent_nice=args.agent_nice,
    )
    n = len(scenario.av_ids)
    with progress_for(args, f"run {scenario.name}") as bar:

        def on_progress(p) -> None:
            bar(p.step, p.steps, f"live AVs {len(p.live)}/{n}, worst MSE {fmt(p.worst_mse)}")

        try:
            res = launch(options, on_started=_announce, progress=on_progress)
        except KeyboardInterrupt:
            print("\nitsobs-mesh run: interrupted, every process stopped", file=sys.stderr)
            return 130
        except RunError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except ValueError as exc:
            raise CliError(str(exc)) from None
    s = res.summary
    code, verdict = run_verdict(s, res.mse)  # 3: diverged, 4: the world could not hold its clock
    if args.json:
        print_json(s)
    else:
        print_run_summary(s)
    rec = s.get("recording")
    if rec is not None and not rec["ok"]:
        print(
            f"recording: {rec['file']} is incomplete ({rec['error']}); {rec['hint']}",
            file=sys.stderr if args.json else sys.stdout,
        )
    elif args.record:
        print(
            f"recording: {args.record}  (itsobs-mesh view {args.record}; itsobs-mesh report {args.record})",
            file=sys.stderr if args.json else sys.stdout,
        )
    for line in verdict:
        print(line, file=sys.stderr if args.json else sys.stdout)
    return code


def print_run_summary(s: dict) -> None:
    """The text report of a run: throughput, per-AV MSE and counters, then its phases and alarms."""
    if s.get("traffic") == "sumo":
        return print_traffic_run_summary(s)
    print(
        f"{s['scenario']}: {s['steps']} {s['mode']} steps in {fmt(s['wall_s'], 3)} s "
        f"({fmt(s['steps_per_s'], 3)} steps/s), run id {s['run_id']}"
    )
    print(
        f"  messages per step {fmt(s['messages_per_step'], 3)} (n = {s['n_avs']}), deliveries per step "
        f"{fmt(s['deliveries_per_step'], 3)} (arcs = {s['arcs']})"
    )
    print(f"  {'AV':8s} {'MSE steady':>12s} {'MSE final':>12s} {'misses':>7s} {'decode err':>10s}")
    for av, row in s["per_av"].items():
        misses = "—" if row.get("deadline_misses") is None else str(row["deadline_misses"])
        errors = "—" if row.get("decode_errors") is None else str(row["decode_errors"])
        print(
            f"  {av:8s} {fmt(row.get('mse_steady')):>12s} {fmt(row.get('mse_final')):>12s} {misses:>7s} {errors:>10s}"
        )
    print_story(s)
    if "diverged" in s:
        print(f"  diverged: {', '.join(s['diverged']) or 'none'}")
    for r in s.get("isolated", []):
        print(f"  isolated: {r['isolated']} by {r['av']} from step {r['step']}")
    for r in s.get("suspected", []):
        print(f"  suspected (still used): {r['suspected']} by {r['av']} from step {r['step']}")
    from itsobs_mesh.cli.simulate import print_fallback

    print_fallback(s)


def print_traffic_run_summary(s: dict) -> None:
    """The text report of a moving-traffic run: throughput, the score as `simulate` prints it, per-AV RMSE
    and counters, the world's clock, the events."""
    from itsobs_mesh.traffic.simulate import report_lines

    print(
        f"{s['scenario']} (SUMO): {s['steps']} {s['mode']} steps in {fmt(s['wall_s'], 3)} s "
        f"({fmt(s['steps_per_s'], 3)} steps/s), run id {s['run_id']}"
    )
    print(
        f"  messages per step {fmt(s['messages_per_step'], 3)} (n = {s['n_avs']}), deliveries per step "
        f"{fmt(s['deliveries_per_step'], 3)}"
    )
    if s["mode"] == "realtime":
        print(f"  world: {s['world_overruns']} late ticks (> dt/2), fan-out max {fmt(s['world_fanout_max_ms'], 3)} ms")
    for line in report_lines(s)[1:]:
        print(line)
    print(f"  {'AV':8s} {'<1 m':>8s} {'<0.5 m':>8s} {'RMSE':>10s} {'misses':>7s} {'decode err':>10s}")
    for av, row in s["per_av"].items():
        cov = row.get("coverage") or {}
        pct = ["—" if cov.get(k) is None else f"{100 * cov[k]:.1f} %" for k in ("1m", "0.5m")]
        rmse = "—" if row.get("rmse_position") is None else f"{row['rmse_position']:.3f} m"
        misses = "—" if row.get("deadline_misses") is None else str(row["deadline_misses"])
        errors = "—" if row.get("decode_errors") is None else str(row["decode_errors"])
        print(f"  {av:8s} {pct[0]:>8s} {pct[1]:>8s} {rmse:>10s} {misses:>7s} {errors:>10s}")
    faults = [e for e in s.get("events", []) if "the road" not in e["event"] and not e["event"].startswith("alarm")]
    for e in faults:
        print(f"  step {e['step']}: {e['event']}")


# ---------------------------------------------------------------------- agent


def add_agent(sub) -> None:
    p = sub.add_parser("agent", help="run one AV as its own Zenoh process (joins a run started elsewhere)")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML file")
    p.add_argument("--id", required=True, dest="av_id", metavar="ID", help="this AV's id in the scenario")
    p.add_argument(
        "--run",
        "--run-id",
        dest="run",
        default=None,
        metavar="RUN",
        help="run id whose keys to join (default: the scenario's name)",
    )
    add_zenoh(p, listen=True)
    p.add_argument(
        "--design",
        metavar="FILE",
        help="observer design file from `itsobs-mesh design -o` (default: compute the default design, "
        "which can take minutes for large scenarios; use the same design as the rest of the run)",
    )
    p.add_argument("--setup", metavar="FILE", help=argparse.SUPPRESS)  # launcher's private hand-over
    p.add_argument("--launcher", default=None, help=argparse.SUPPRESS)  # exit when this launcher's token goes
    p.add_argument("--rejoin", action="store_true", help=argparse.SUPPRESS)  # launcher's restart of a running AV
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="lower this agent's CPU priority by N (1-19; its threads and its autogroup) before it starts: "
        "`run --agent-nice N` passes it to the agents it spawns, to keep a realtime world's clock on time",
    )
    p.add_argument(
        "--stall-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="lockstep: seconds to wait for a live but silent neighbour before going on without it",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="seconds to wait for the world's first reading before giving up",
    )
    p.add_argument(
        "--world-timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds the world may stay unreachable mid-run (a cut link heals) before the agent leaves "
        "(default: runtime.agent.WORLD_TIMEOUT_S, 30)",
    )
    p.add_argument(
        "--tamper",
        nargs=2,
        metavar=("FROM_STEP", "OFFSET"),
        default=None,
        help="experiments: play a compromised vehicle, publishing estimate + OFFSET from FROM_STEP on "
        "(as simulate's tamper; its neighbours' gates should contain it)",
    )
    add_isolate(p)
    add_fallback(p)
    p.set_defaults(func=run_agent_command)


def run_agent_command(args) -> int:
    from itsobs_mesh.runtime.agent.node import run_agent
    from itsobs_mesh.runtime.agent.setup import WORLD_TIMEOUT_S, AgentOptions
    from itsobs_mesh.runtime.process import lower_priority

    try:
        tamper = None if args.tamper is None else (int(args.tamper[0]), float(args.tamper[1]))
        options = AgentOptions(
            av_id=args.av_id,
            scenario=args.scenario,
            design=args.design,
            setup=args.setup,
            run=args.run,
            connect=tuple(args.connect),
            listen=tuple(args.listen),
            zenoh_config=args.zenoh_config,
            launcher=args.launcher,
            rejoin=args.rejoin,
            stall_timeout=args.stall_timeout,
            join_timeout=args.join_timeout,
            world_timeout=WORLD_TIMEOUT_S if args.world_timeout is None else args.world_timeout,
            tamper=tamper,
            isolate=args.isolate,
            fallback=args.fallback is not False,  # on unless --no-fallback (a traffic agent has none)
        )
        why_not = lower_priority(args.nice) if args.nice else None
    except ValueError as exc:
        print(f"itsobs-mesh agent {args.av_id}: error: {exc}", file=sys.stderr)
        return 2
    if why_not:
        print(f"itsobs-mesh agent {args.av_id}: --nice {args.nice}: {why_not}", file=sys.stderr)
    return run_agent(options, on_joined=_print_agent_joined, on_finished=_print_agent_summary)


def _names(ids) -> str:
    return ", ".join(ids) or "none"


def _print_agent_joined(st: dict) -> None:
    """One line once the agent takes its first step of the run."""
    print(
        f"itsobs-mesh agent {st['av']}: joined the run ({st['mode']}, {st['steps']} steps); "
        f"in-neighbours: {_names(st['in_neighbours'])}",
        flush=True,
    )


def _print_agent_summary(st: dict) -> None:
    """The agent's summary when it leaves: steps done, what it heard and missed, its error counters."""
    n_in = len(st["in_neighbours"])
    print(
        f"itsobs-mesh agent {st['av']}: {'done' if st['done'] else 'left'} at step {st['step']} of {st['steps']}"
        + (f" ({st['exit_reason']})" if st.get("exit_reason") and not st["done"] else "")
        + f"; received {st['received']} neighbour messages ({n_in} in-neighbours); last step heard "
        f"{_names(st['heard_last'])}, missed {_names(st['missed_last'])}; stalls {st['stalls']}, "
        f"late {st['late']}, decode errors {st['decode_errors']}, deadline misses {st['deadline_misses']}",
        flush=True,
    )
