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
        nargs="?",
        const=True,
        type=_probability,
        metavar="P",
        help="alone: also the largest i.i.d. loss rate on every arc the design tolerates in mean square; "
        "with P: each AV's predicted steady MSE when every arc loses its message with probability P, next "
        "to its no-loss MSE (design/arc_loss.py; seconds on paper-fig1, minutes on highway-32)",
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
        if args.loss_rate is True:
            bar(0, 1, "largest tolerated loss rate (mean square)")
            report["max_tolerated_loss"] = _loss_rate(scenario, design)
        elif args.loss_rate is not None:
            bar(0, 1, f"steady MSE under loss p = {args.loss_rate:g}")
            report["loss"] = _loss_mse(scenario, design, args.loss_rate, report["per_av"])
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
    _print_loss_mse(report.get("loss"))
    if args.output:
        print(f"  saved to {args.output}")
    return 0 if design.stable else 1


def _loss_rate(scenario, design) -> dict:
    from itsobs_mesh.design.arc_loss import LOSS_RESOLUTION, max_tolerated_loss

    try:
        return {"p": max_tolerated_loss(scenario, design), "resolution": LOSS_RESOLUTION, "reason": ""}
    except ValueError as exc:  # an in-degree too large to enumerate its heard sets
        return {"p": None, "resolution": LOSS_RESOLUTION, "reason": str(exc)}


def _probability(text: str) -> float:
    import argparse

    try:
        p = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"a loss probability is in [0, 1], not {text}")
    return p


def _loss_mse(scenario, design, p: float, nominal: dict) -> dict:
    """Each AV's steady MSE under i.i.d. loss ``p`` on every arc (arc_loss.steady_mse) beside its no-loss one."""
    from itsobs_mesh.design.arc_loss import steady_mse

    try:
        rho, ss = steady_mse(scenario, design, p)
    except ValueError as exc:  # an in-degree too large to enumerate its heard sets
        return {"p": p, "rho_ms": None, "reason": str(exc), "per_av": {}}
    per_av = {}
    for a, av in enumerate(scenario.av_ids):
        base = nominal[av]["mse"]
        at_p = float(ss.mse[a])
        per_av[av] = {
            "mse_no_loss": base,
            "mse_at_p": _finite(at_p),
            "ratio": _finite(at_p / base) if base else None,
        }
    reason = "" if rho < 1.0 else "not mean-square stable at this loss rate: the error's second moment grows"
    return {"p": p, "rho_ms": float(rho), "reason": reason, "per_av": per_av}


def _print_loss_mse(loss: dict | None) -> None:
    if loss is None:
        return
    if loss["rho_ms"] is None:
        print(f"  i.i.d. arc loss p = {loss['p']:g}: not computed ({loss['reason']})")
        return
    print(
        f"  i.i.d. arc loss p = {loss['p']:g} on every arc: ρ of the second-moment map {loss['rho_ms']:.6f}"
        + (f" — {loss['reason']}" if loss["reason"] else "; predicted steady MSE per AV:")
    )
    print(f"    {'AV':8s} {'no loss':>11s} {'at p':>11s} {'ratio':>8s}")
    for av, v in loss["per_av"].items():
        print(f"    {av:8s} {fmt(v['mse_no_loss']):>11s} {fmt(v['mse_at_p']):>11s} {fmt(v['ratio']):>8s}")


def _finite(x: float) -> float | None:
    import math

    return float(x) if math.isfinite(x) else None
