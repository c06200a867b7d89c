"""Arguments several commands share, declared once: the scenario, ``--json``, ``--steps``/``--seed``, and
how a process joins Zenoh (``--connect``, ``--listen``, ``--zenoh-config``, read back as an
:class:`itsobs_mesh.runtime.session.Endpoints`-shaped tuple by :func:`endpoints_of`).

Building the parser imports neither Zenoh nor scipy (``scenario.py`` does, through the motion models):
an agent or world process started by the launcher parses its command line here, so the runtime and the
scenario loader are imported by the command handlers only.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from itsobs_mesh.cli.output import CliError

if TYPE_CHECKING:
    from itsobs_mesh.scenario import Scenario


def add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file (see deploy/scenarios/)")


def add_json(p: argparse.ArgumentParser, what: str = "print one JSON object instead of the text report") -> None:
    p.add_argument("--json", action="store_true", help=what)


def add_isolate(p: argparse.ArgumentParser) -> None:
    """``--no-isolate``: no liar detector (estimation/liars.py), which every AV runs by default; ``--isolate``
    (the default) is accepted.  Moving traffic has no detector: it ignores both."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--no-isolate",
        dest="isolate",
        action="store_false",
        help="no liar detector; by default every AV runs it (estimation/liars.py): a neighbour whose estimate "
        "contradicts the AV's forecast is isolated and named (exit 5/6); moving traffic has none",
    )
    g.add_argument(
        "--isolate",
        dest="isolate",
        action="store_true",
        help="every AV runs its liar detector: the default, except in a realtime run (where it must be asked for)",
    )
    p.set_defaults(isolate=None)  # None: on, except in a realtime run (runtime/launcher.py)


def add_fallback(p: argparse.ArgumentParser) -> None:
    """``--no-fallback``: an AV that hears too little does not run alone (estimation/fallback.py), which it does
    by default on the command line; ``--fallback`` asks for it.  ``args.fallback`` is None (the default: on,
    except on moving traffic, whose filter needs none), True or False."""
    from itsobs_mesh.estimation.fallback import DEFAULT_RULE

    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--no-fallback",
        dest="fallback",
        action="store_false",
        help=f"no fallback; by default every AV runs on its own readings (a local Kalman filter) while it hears "
        f"too little: {DEFAULT_RULE.describe()} (estimation/fallback.py); moving traffic has none",
    )
    g.add_argument("--fallback", dest="fallback", action="store_true", help="the default on a model-world scenario")
    p.set_defaults(fallback=None)


def add_steps_seed(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, metavar="N", help="number of steps (default: the scenario's)")
    p.add_argument("--seed", type=int, metavar="S", help="seed of the world's randomness (default: the scenario's)")


def add_zenoh(
    p: argparse.ArgumentParser,
    *,
    connect: str = "Zenoh endpoint to connect to, repeatable (e.g. tcp/HOST:PORT of the launcher or a router)",
    listen: bool = False,
    config: str = "Zenoh JSON5 config replacing the loopback defaults (e.g. deploy/zenoh/agent-via-router.json5)",
) -> None:
    """``--connect`` (repeatable), optionally ``--listen`` (repeatable), and ``--zenoh-config FILE``."""
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help=connect)
    if listen:
        p.add_argument(
            "--listen",
            action="append",
            default=[],
            metavar="ENDPOINT",
            help="Zenoh endpoint to listen on, repeatable (default: none)",
        )
    p.add_argument("--zenoh-config", metavar="FILE", help=config)


def endpoints_of(args):
    """The :class:`~itsobs_mesh.runtime.session.Endpoints` of ``args`` (imports the runtime)."""
    from itsobs_mesh.runtime.session import Endpoints

    return Endpoints(
        listen=tuple(getattr(args, "listen", None) or ()),
        connect=tuple(args.connect or ()),
        config_file=args.zenoh_config,
    )


def scenario_of(path: str, steps: int | None = None, seed: int | None = None) -> Scenario:
    """Load a scenario (ScenarioError names the file and field) and apply ``--steps``/``--seed``."""
    from itsobs_mesh.scenario import load_scenario

    s = load_scenario(path)
    if steps is not None:
        if steps < 1:
            raise CliError(f"--steps must be ≥ 1, got {steps}")
        s = s.with_steps(steps)
    if seed is not None:
        s = s.with_seed(seed)
    return s


def fixed_network(scenario: Scenario, command: str) -> Scenario:
    """A moving-traffic scenario has no fixed network: of the commands, `simulate` and `run` run it."""
    if scenario.traffic.kind != "model":
        raise CliError(
            f'{scenario.source}: traffic.kind: `{command}` needs a fixed network ([traffic] kind = "model"); '
            "`simulate` and `run` run moving traffic"
        )
    return scenario


def moving_traffic_run(scenario: Scenario, args) -> Scenario:
    """`run` of a moving-traffic scenario: its observer needs no design and has no liar detector; SUMO
    must be importable (checked before any process starts)."""
    if getattr(args, "design", None):
        raise CliError(f'{scenario.source}: --design is not supported on a [traffic] kind = "sumo" scenario')
    if getattr(args, "fallback", None) is True:
        raise CliError(f'{scenario.source}: --fallback is not supported on a [traffic] kind = "sumo" scenario')
    from itsobs_mesh.traffic.sumo import import_libsumo

    import_libsumo(scenario)
    return scenario
