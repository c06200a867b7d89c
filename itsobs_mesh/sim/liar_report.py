"""What a run's result says about liars (``estimation/liars.py``'s verdicts), the same for ``simulate`` and
``run``: which AVs were named and by whom, from which step, whether they were cut off or — when the design
does not survive losing them — still used, and then which AVs would lose which HDV if they were cut; the
run's exit code for it (README "Exit codes").
"""

from __future__ import annotations

from itsobs_mesh.scenario import Scenario

EXIT_LIAR_ISOLATED = 5  # a liar was named and every verdict on it isolated it: the rest of the run is certified
EXIT_LIAR_KEPT = 6  # a liar was named that the design cannot lose: it is still used (its cut would blind someone)


def liars_named(verdicts, kept=()) -> list[str]:
    """From (step, av, neighbour) verdicts: the neighbours named, in step order, by an AV that no
    verdict of an earlier step named (the one rule of simulate's and run's ``liars``).  ``kept``: the
    verdicts among them that are suspicions (the liar still used): from the step after the first of them
    nothing more is named — its lie is averaged into honest estimates, which then disagree with each other
    (measured: fig1's honest c and d name each other one step after b is kept)."""
    named: set[str] = set()
    by_step: dict[int, list[tuple[str, str]]] = {}
    for k, av, j in verdicts:
        by_step.setdefault(k, []).append((av, j))
    first_kept = min((k for k, _, _ in kept), default=None)
    for k in sorted(by_step):
        if first_kept is not None and k > first_kept:
            break
        named |= {j for av, j in by_step[k] if av not in named}
    return sorted(named)


def cut_blinds(scenario: Scenario, liar: str) -> dict[str, list[str]]:
    """HDV → the AVs that could no longer track it on the nominal network without ``liar`` (none: the
    design's loss of ``liar`` is one it survives in trackability; the AV itself is not counted)."""
    from itsobs_mesh.analysis.observability import analyse_network
    from itsobs_mesh.graph.network import Network

    net = Network.from_scenario(scenario).without_avs([liar])
    lost = analyse_network(scenario, net, with_pair=False).lost()
    return {h: sorted(a for a in avs if a != liar) for h, avs in sorted(lost.items()) if set(avs) - {liar}}


def liar_records(scenario: Scenario, isolated: list[dict], suspected: list[dict]) -> list[dict]:
    """Per liar named (``liars_named``): {liar, first_step, isolated_by, suspected_by, kept, cut_blinds}.
    ``isolated``/``suspected`` are the result's rows ({step, av, isolated|suspected})."""
    kept = [(r["step"], r["av"], r["suspected"]) for r in suspected]
    verdicts = [(r["step"], r["av"], r["isolated"]) for r in isolated] + kept
    out = []
    for liar in liars_named(verdicts, kept):
        iso = sorted({r["av"] for r in isolated if r["isolated"] == liar and r["av"] != liar})
        sus = sorted({r["av"] for r in suspected if r["suspected"] == liar and r["av"] != liar})
        first = min(k for k, av, j in verdicts if j == liar and av != liar)
        out.append(
            {
                "liar": liar,
                "first_step": first,
                "isolated_by": iso,
                "suspected_by": sus,
                "kept": bool(sus),
                "cut_blinds": cut_blinds(scenario, liar) if sus else {},
            }
        )
    return out


def liar_verdict(records: list[dict]) -> tuple[int, list[str]]:
    """The exit code for a run's liars (0 none, ``EXIT_LIAR_KEPT`` if one is still used, else
    ``EXIT_LIAR_ISOLATED``) and one ``LIAR:`` line per liar."""
    lines, code = [], 0
    for r in records:
        if r["kept"]:
            blinds = "; ".join(f"{', '.join(avs)} would lose {h}" for h, avs in r["cut_blinds"].items())
            why = f"cut, {blinds}" if blinds else "cut, no AV loses an HDV but the design is not certified without it"
            lines.append(
                f"LIAR: {r['liar']} from step {r['first_step']}, suspected by {', '.join(r['suspected_by'])} and "
                f"still used: the design does not survive its loss ({why}) (exit {EXIT_LIAR_KEPT})"
            )
            code = EXIT_LIAR_KEPT
        else:
            lines.append(
                f"LIAR: {r['liar']} isolated from step {r['first_step']} by {', '.join(r['isolated_by'])} "
                f"(exit {EXIT_LIAR_ISOLATED})"
            )
            code = max(code, EXIT_LIAR_ISOLATED)
    return code, lines
