"""``world`` and ``recorder``: the launcher's internal children (not listed in ``--help``).

``itsobs-mesh run`` starts them as ``python -m itsobs_mesh world|recorder …``; each handler builds the
runtime's typed options (``WorldOptions``, ``RecorderOptions``).
"""

from __future__ import annotations

from itsobs_mesh.cli.options import add_steps_seed, add_zenoh, endpoints_of


def add_world(sub) -> None:
    # no help=: internal, not listed in `itsobs-mesh --help` (the launcher starts it)
    p = sub.add_parser("world", description="The world process of a run (started by `itsobs-mesh run`).")
    p.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    p.add_argument("--run", "--run-id", dest="run", default=None, help="run id (default: the scenario's name)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep", help="the run's clock")
    add_steps_seed(p)
    add_zenoh(p, listen=True)
    p.add_argument("--result", metavar="FILE", help="write the result JSON here (and FILE's .npz beside it)")
    p.add_argument("--wait-start", action="store_true", help="start only on ctl/start")
    p.add_argument("--launcher", default=None, help="exit when this launcher's liveliness token goes")
    p.add_argument(
        "--stall-timeout",
        type=float,
        default=10.0,
        help="lockstep: seconds to wait for a live but silent AV before going on without it",
    )
    p.add_argument("--join-timeout", type=float, default=120.0, help="seconds to wait for every AV to join")
    p.add_argument(
        "--deadline-fraction",
        type=float,
        default=1.0,
        help="realtime: AVs wait at most this fraction of dt for their neighbours (and never past "
        "the next tick; default 1: a step-k message must arrive before step k+1 starts, "
        "however late the world sends its tick)",
    )
    p.add_argument(
        "--catch-up-gap",
        type=float,
        default=None,
        help="realtime: a world behind its clock sends its late ticks at least this fraction of dt "
        "apart (default: runtime.world_node.CATCH_UP_GAP; 0: back to back; 1: it never catches up, its "
        "schedule slips by the lateness)",
    )
    p.add_argument(
        "--clock-threads",
        type=int,
        default=None,
        help="realtime: clock threads, each on a CPU of its own, the first awake sending the due tick "
        "(default: runtime.world_node.CLOCK_THREADS; 1: one, on no CPU in particular)",
    )
    p.set_defaults(func=run_world_command)


def run_world_command(args) -> int:
    from itsobs_mesh.runtime.world_node import CATCH_UP_GAP, CLOCK_THREADS, WorldOptions, run_world

    return run_world(
        WorldOptions(
            scenario=args.scenario,
            endpoints=endpoints_of(args),
            run=args.run,
            mode=args.mode,
            steps=args.steps,
            seed=args.seed,
            result=args.result,
            wait_start=args.wait_start,
            launcher=args.launcher,
            stall_timeout=args.stall_timeout,
            join_timeout=args.join_timeout,
            deadline_fraction=args.deadline_fraction,
            catch_up_gap=CATCH_UP_GAP if args.catch_up_gap is None else args.catch_up_gap,
            clock_threads=CLOCK_THREADS if args.clock_threads is None else args.clock_threads,
        )
    )


def add_recorder(sub) -> None:
    p = sub.add_parser("recorder", description="Record one run into an .rrd file (started by `run --record`).")
    p.add_argument("--scenario", required=True, metavar="FILE", help="scenario TOML file")
    p.add_argument("--run", "--run-id", dest="run", default=None, help="run id (default: the scenario's name)")
    p.add_argument("--out", required=True, metavar="FILE.rrd", help="the recording to write")
    add_zenoh(p, listen=True)
    p.add_argument(
        "--settle",
        type=float,
        default=0.5,
        help="seconds to wait for a step's missing estimates before writing it without them",
    )
    p.add_argument("--launcher", default=None, help="exit when this launcher's liveliness token goes")
    p.set_defaults(func=run_recorder_command)


def run_recorder_command(args) -> int:
    from itsobs_mesh.runtime.recorder_node import RecorderOptions, run_recorder

    return run_recorder(
        RecorderOptions(
            scenario=args.scenario,
            out=args.out,
            endpoints=endpoints_of(args),
            run=args.run,
            settle=args.settle,
            launcher=args.launcher,
        )
    )
