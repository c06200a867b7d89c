"""``simulate``: the in-process reference run (the same math as the distributed run), faults at their steps."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from itsobs_mesh.cli.options import add_fallback, add_isolate, add_json, add_scenario, add_steps_seed, scenario_of
from itsobs_mesh.cli.output import CliError, fmt, print_json, print_story
from itsobs_mesh.cli.progress import progress_for

if TYPE_CHECKING:
    from itsobs_mesh.scenario import Scenario


def load_design_arg(scenario: Scenario, path: str | None, force: bool = False):
    """The design of ``--design FILE`` for ``scenario`` (None without it); one that is not certified stable
    is refused (exit 2) unless ``--force``, then a warning line on stderr."""
    if path is None:
        return None
    import sys
    import warnings

    from itsobs_mesh.design import DesignWarning, load_design

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DesignWarning)
        design = load_design(path, scenario, force=force)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    return design


FORCE_HELP = "use a --design file that is not certified stable (estimation errors may grow without bound)"


def add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="in-process reference run of the world and all AVs")
    add_scenario(p)
    add_steps_seed(p)
    p.add_argument(
        "--design", metavar="FILE", help="a design file written by `itsobs-mesh design -o` (default: design on the fly)"
    )
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording of the run")
    p.add_argument("--baselines", action="store_true", help="traffic scenarios: also central, local and paper")
    p.add_argument("--no-gate", action="store_true", help="run without the neighbour gate (estimation/gate.py)")
    add_isolate(p)
    add_fallback(p)
    add_json(p)
    p.set_defaults(func=run_simulate)


def run_simulate(args) -> int:
    from itsobs_mesh.sim.liar_report import liar_verdict
    from itsobs_mesh.sim.simulate import simulate

    scenario = scenario_of(args.scenario, args.steps, args.seed)
    if scenario.traffic.kind == "sumo":  # moving traffic has its own run: itsobs_mesh/traffic/simulate.py
        return _simulate_traffic(args, scenario)
    design = load_design_arg(scenario, args.design, args.force)
    with progress_for(args, f"simulate {scenario.name}") as bar:
        from itsobs_mesh.estimation.fallback import DEFAULT_RULE

        result = simulate(
            scenario,
            design,
            progress=bar,
            gate=not args.no_gate,
            isolate=args.isolate is not False,
            fallback=None if args.fallback is False else DEFAULT_RULE,  # on unless --no-fallback
        )
    if args.record:
        from itsobs_mesh.runtime.recording import record_simulation

        record_simulation(result, args.record)
    summary = result.summary()
    code, verdict = liar_verdict(summary["liar_records"])  # 5: a liar isolated, 6: one still used
    if summary["diverged"] or summary["diverged_earlier"]:
        code, verdict = EXIT_DIVERGED, verdict + [diverged_line(summary)]
    if args.json:
        print_json(summary)
        for line in verdict:
            print(line, file=sys.stderr)
        return code
    print(
        f"Simulated {scenario.name}: {summary['steps']} steps, seed {summary['seed']}, "
        f"design {summary['design']} (spectral radius {summary['spectral_radius']:.6f})"
    )
    print(f"  {'AV':8s} {'MSE steady':>12s} {'predicted':>12s} {'MSE final':>12s}")
    for av, v in summary["per_av"].items():
        print(f"  {av:8s} {fmt(v['mse_steady']):>12s} {fmt(v['mse_predicted']):>12s} {fmt(v['mse_final']):>12s}")
    print_story(summary)
    print_steady_state(summary)
    print(f"  diverged: {', '.join(summary['diverged']) or 'none'}")
    for rec in summary["isolated"]:
        print(f"  isolated: {rec['isolated']} by {rec['av']} from step {rec['step']}")
    for rec in summary["suspected"]:
        print(f"  suspected (still used): {rec['suspected']} by {rec['av']} from step {rec['step']}")
    print_fallback(summary)
    for line in verdict:
        print(line)
    return code


def print_fallback(summary: dict) -> None:
    """One line per span an AV ran alone (estimation/fallback.py), in the text reports of simulate and run."""
    for r in summary.get("fallback", []):
        end = "the end of the run" if r["end_step"] is None else f"step {r['end_step']}"
        predicted = f"; predicted only (no reading of its own): {', '.join(r['predicted_only'])}"
        print(
            f"  alone: {r['av']} from step {r['start_step']} to {end} (heard too little)"
            + (predicted if r["predicted_only"] else "")
        )


EXIT_DIVERGED = 3  # simulate: some AV's error diverged (README "Exit codes"; before a liar's 5 and 6)


def diverged_line(summary: dict) -> str:
    """One line naming the diverged AVs and the phases where their error was judged unbounded."""
    from itsobs_mesh.sim.metrics import diverged_text

    return diverged_text(summary["diverged"], summary["phases"], summary.get("diverged_earlier", []), EXIT_DIVERGED)


def _simulate_traffic(args, scenario) -> int:
    from itsobs_mesh.traffic.simulate import report_lines, simulate_traffic

    if args.design:
        raise CliError('--design is not supported on a [traffic] kind = "sumo" scenario (the observer needs no design)')
    if args.fallback is True:  # its CI-diffusion filter already runs on what each AV holds (docs/design.md §9)
        raise CliError(f'{scenario.source}: --fallback is not supported on a [traffic] kind = "sumo" scenario')
    recording = None
    if args.record:
        from itsobs_mesh.runtime.recording import RecordingError
        from itsobs_mesh.runtime.recording.traffic import TrafficRecording

        try:
            recording = TrafficRecording(args.record, scenario, scenario.seed)
        except RecordingError as exc:
            raise CliError(str(exc)) from None
    try:
        with progress_for(args, f"simulate {scenario.name}") as bar:
            traffic = simulate_traffic(
                scenario,
                progress=bar,
                baselines=args.baselines,
                on_step=recording.on_step if recording is not None else None,
            )
    finally:
        if recording is not None:
            recording.close()
    if args.json:
        print_json(traffic.summary())
    else:
        print("\n".join(report_lines(traffic.summary())))
    return 0


def print_steady_state(summary: dict) -> None:
    """Per phase, the MSE measured after the transient the design predicts, next to the prediction."""
    for ph, pred in zip(summary["phases"], summary.get("steady_state") or ()):
        where = f"  phase {ph['start_step']}–{ph['end_step']}"
        if pred["steady_from_step"] is None:
            why = "no steady state on this network" if pred["spectral_radius"] >= 1 else "it ends inside the transient"
            print(f"{where}: ρ = {pred['spectral_radius']:.6f}: {why} the design predicts")
        else:
            cells = ", ".join(
                f"{a} {fmt(v['mse_measured'])} vs {fmt(v['mse_predicted'])}"
                for a, v in pred["per_av"].items()
                if v["mse_measured"] is not None
            )
            print(
                f"{where}: MSE from step {pred['steady_from_step']} (after the predicted transient) vs predicted: {cells}"
            )
