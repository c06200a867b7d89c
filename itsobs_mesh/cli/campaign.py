"""``itsobs-mesh campaign``: run a fault-injection campaign, replay one of its runs, report a campaign directory.

Exit codes: 0 every invariant held; 1 some invariant failed (listed); 2 bad input (one line naming the
file and field; no run started).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from itsobs_mesh.cli.options import add_json
from itsobs_mesh.cli.progress import progress_for

EXIT_INVARIANTS_FAILED = 1
EXIT_TERMINATED = 143  # SIGTERM while the workers ran (128 + 15): they were stopped, the finished runs kept


def add_campaign(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="run many seeds × a parameter grid × fault schedules, check invariants, summarise (or: replay a run)",
        description="`campaign SPEC.toml [-o DIR] …` runs a campaign; `campaign replay DIR RUN [-o OUT.toml]` writes "
        "a plain scenario file that reproduces one run of it.",
    )
    p.add_argument("spec", metavar="SPEC.toml|replay", help="the campaign file, or `replay`")
    p.add_argument("rest", nargs="*", metavar="DIR RUN", help="with `replay`: the campaign directory and a run id")
    p.add_argument(
        "-o",
        "--out",
        metavar="DIR",
        help="campaign directory (default runs/campaign-<name>); "
        "with replay: the scenario file to write (default: print it)",
    )
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument(
        "--engine",
        choices=("sim", "runtime"),
        default="sim",
        help="sim: in-process, many seeds stepped at once (default); runtime: real processes over Zenoh",
    )
    p.add_argument("--resume", action="store_true", help="continue an interrupted campaign in DIR")
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="run on a Dask distributed scheduler (tcp://host:8786), or local:N for N local workers",
    )
    add_json(p)
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args: argparse.Namespace) -> int:
    from itsobs_mesh.campaign.results import CampaignDirError
    from itsobs_mesh.cli.output import CliError, print_json

    if args.spec == "replay":
        if len(args.rest) != 2:
            raise CliError("usage: itsobs-mesh campaign replay DIR RUN [-o OUT.toml]")
        from itsobs_mesh.campaign.driver import replay_scenario

        try:
            text = replay_scenario(args.rest[0], args.rest[1])
        except CampaignDirError as exc:
            raise CliError(str(exc)) from None
        if args.out:
            try:
                Path(args.out).write_text(text)
            except OSError as exc:
                raise CliError(f"{args.out}: cannot write: {exc.strerror or exc}") from None
            print(f"wrote {args.out}")
        else:
            sys.stdout.write(text)
        return 0
    if args.rest:
        raise CliError(f"unexpected arguments after {args.spec}: {' '.join(args.rest)}")
    if args.jobs < 1:
        raise CliError(f"--jobs must be ≥ 1, got {args.jobs}")
    from itsobs_mesh.campaign.driver import run_campaign
    from itsobs_mesh.campaign.spec import load_campaign
    from itsobs_mesh.campaign.summary import summary_table
    from itsobs_mesh.campaign.workers import CampaignTerminated

    spec = load_campaign(args.spec)
    out = Path(args.out or f"runs/campaign-{spec.name}")
    with progress_for(args, f"campaign {spec.name}", unit="run") as bar:

        def show(p) -> None:
            bar(p.runs_done, p.runs_total, f"failures {p.failures}")

        try:
            summary = run_campaign(
                spec, out, jobs=args.jobs, engine=args.engine, resume=args.resume, cluster=args.cluster, progress=show
            )
        except CampaignDirError as exc:
            raise CliError(str(exc)) from None
        except CampaignTerminated:
            print(
                f"campaign {spec.name}: terminated (SIGTERM); its workers were stopped, the finished runs are in "
                f"{out} (continue with --resume)",
                file=sys.stderr,
            )
            return EXIT_TERMINATED
    if args.json:
        print_json(summary)
    else:
        print(f"campaign {spec.name}: {summary['runs']} runs → {out}/results.parquet, {out}/summary.json")
        print("(campaign runs have no liar detector: simulate/run --no-isolate)")
        print(summary_table(summary))
        failed = summary["failed_invariants"]
        if failed:
            print(f"\n{len(failed)} invariant violation(s):")
            for v in failed[:20]:
                print(f"  {v['run']} seed {v['seed']} {v['check']}: {v['detail']}  [schedule: {v['schedule']}]")
            if len(failed) > 20:
                print(f"  … {len(failed) - 20} more in {out}/summary.json")
        else:
            print("\nevery invariant held on every run")
    return EXIT_INVARIANTS_FAILED if summary["failed_invariants"] else 0


def report_campaign(directory: str, png: str | None, as_json: bool) -> int:
    """``report DIR [--png OUT] [--json]`` for a campaign directory."""
    from itsobs_mesh.campaign.plots import campaign_report
    from itsobs_mesh.campaign.results import CampaignDirError
    from itsobs_mesh.cli.output import CliError, print_json

    try:
        summary, written = campaign_report(directory, png)
    except CampaignDirError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{png}: cannot write plots: {exc.strerror or exc}") from None
    if as_json:
        out = dict(summary)
        out["png"] = [str(p) for p in written]
        print_json(out)
        return 0
    from itsobs_mesh.campaign.summary import summary_table

    print(summary_table(summary))
    for p in written:
        print(f"  wrote {p}")
    return 0
