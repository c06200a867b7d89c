"""``design``: the observer's weights and gains, their certificate, and each AV's MSE against its bounds."""

from __future__ import annotations

from itsobs_mesh.cli.options import add_json, add_scenario, fixed_network, scenario_of
from itsobs_mesh.cli.output import fmt, print_json
from itsobs_mesh.cli.progress import progress_for


def add_design(sub) -> None:
    p = sub.add_parser("design", help="design weights and gains, certify them, compare each AV's MSE with its bounds")
    add_scenario(p)
    p.add_argument(
        "--weights",
        choices=("paper", "designed", "per-hdv"),
        help="paper: keep the scenario's W, design K; designed: one W and K; per-hdv: a W_h per HDV "
        '(default: per-hdv if the scenario says weights = "designed", else paper)',
    )
    p.add_argument(
        "--effort",
        choices=("fast", "full"),
        default="fast",
        help="fast (default; what simulate and run use on the fly): the nominal optimum blended towards local "
        "gains until every tolerated failure is stable; full: a tighter optimum redesigned for those failures",
    )
    p.add_argument("--no-faults", action="store_true", help="do not check or design for single failures")
    p.add_argument(
        "--loss-rate",
        action="store_true",
        help="also the largest i.i.d. loss rate on every arc the design tolerates in mean square "
        "(design/arc_loss.py; seconds on paper-fig1, minutes on highway-32)",
    )
    p.add_argument("-o", "--output", metavar="FILE", help="save the design (.npz) for `simulate/run --design FILE`")
    add_json(p)
    p.set_defaults(func=run_design)


def run_design(args) -> int:
    from itsobs_mesh.design import design_report, design_scenario, save_design

    scenario = fixed_network(scenario_of(args.scenario), "design")
    with progress_for(args, f"design {scenario.name}", unit="part") as bar:
        design = design_scenario(
            scenario,
            args.weights,
            effort=args.effort,
            fault_tolerant=False if args.no_faults else None,
            progress=lambda done, total, stage: bar(done, total, stage or f"optimising ({args.effort})"),
        )
        bar(0, 1, "report and single failures")
        report = design_report(scenario, design, with_faults=not args.no_faults)
        if args.loss_rate:
            bar(0, 1, "largest tolerated loss rate (mean square)")
            report["max_tolerated_loss"] = _loss_rate(scenario, design)
        bar(1, 1)
    if args.output:
        save_design(design, args.output, scenario)
        report["saved_to"] = args.output
    if args.json:
        print_json(report)
        return 0 if design.stable else 1
    verdict = "certified stable" if design.stable else "NOT STABLE — no certificate"
    print(
        f"Design of {scenario.name}: {design.method}, {verdict}, spectral radius {design.spectral_radius:.6f} "
        f"({design.seconds:.2f} s)"
    )
    for c in design.certificates:
        print(
            f"  {c.hdv}: ρ = {c.rho:.6f}, Lyapunov bound {fmt(c.lyapunov_bound, 6)}, "
            f"residual {c.residual:.1e}, {'certified' if c.certified else 'not certified'}"
        )
    if design.reason:
        print(f"  note: {design.reason}")
    print(f"  {'AV':8s} {'MSE':>11s} {'central':>11s} {'delay':>11s} {'MSE/delay':>10s}")
    for av, v in report["per_av"].items():
        print(
            f"  {av:8s} {fmt(v['mse']):>11s} {fmt(v['bound_central']):>11s} {fmt(v['bound_delay']):>11s} "
            f"{fmt(v['ratio_delay']):>10s}"
        )
    cases = report.get("fault_cases", [])
    if cases:
        print("  single failures that keep the network strongly connected:")
        for c in cases:
            state = "certified" if c["certified"] else "NOT STABLE"
            extra = f" — {c['reason']}" if c["reason"] else ""
            print(f"    {c['fault']:24s} ρ = {c['spectral_radius']:.6f} {state:10s} MSE max {fmt(c['mse_max'])}{extra}")
    loss = report.get("max_tolerated_loss")
    if loss is not None:
        if loss["p"] is None:
            print(f"  i.i.d. arc loss: not checked ({loss['reason']})")
        else:
            print(
                f"  i.i.d. arc loss: mean-square stable up to p = {loss['p']:.2f} on every arc "
                f"(ρ of the second-moment map < 1, to {loss['resolution']})"
            )
    if args.output:
        print(f"  saved to {args.output}")
    return 0 if design.stable else 1


def _loss_rate(scenario, design) -> dict:
    from itsobs_mesh.design.arc_loss import LOSS_RESOLUTION, max_tolerated_loss

    try:
        return {"p": max_tolerated_loss(scenario, design), "resolution": LOSS_RESOLUTION, "reason": ""}
    except ValueError as exc:  # an in-degree too large to enumerate its heard sets
        return {"p": None, "resolution": LOSS_RESOLUTION, "reason": str(exc)}
