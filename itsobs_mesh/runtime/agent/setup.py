"""What an agent process is given: its scenario's part (:class:`AgentSetup`) and its options (:class:`AgentOptions`).

The launcher pickles one ``AgentSetup`` for all its agents, so they skip parsing the scenario and
designing gains (and never import scipy or networkx); an agent started by hand builds it from the
scenario file (and a design file).  ``AgentOptions`` is what the ``agent`` command line says, typed;
the CLI builds it (argparse lives there), :func:`itsobs_mesh.runtime.agent.node.run_agent` runs it.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from itsobs_mesh.estimation.observer import ObserverParams

if TYPE_CHECKING:  # imported lazily: an agent started by the launcher never loads scipy/networkx
    from itsobs_mesh.scenario import Scenario

WORLD_TIMEOUT_S = 30.0  # mid-run, the world's token may stay away this long (a cut host link) before the agent leaves


@dataclass(frozen=True)
class AgentSetup:
    """What an agent needs of its scenario.

    Parameters
    ----------
    name : str
        The scenario's name (the default run id).
    av_ids : tuple[str, ...]
        Every AV of the scenario, in the order of ``params``.
    dt : float
        The step, s.
    seed : int
        The scenario's seed (the seeded loss of a lossy link, as in ``simulate``).
    params : ObserverParams
        Model blocks, weights and gains.
    sensors : dict[str, tuple[np.ndarray, np.ndarray]]
        Each sensing AV's (C, R) as the world sends them: the agent builds the step's caches before the
        clock starts instead of all AVs paying for it together at step 1.
    """

    name: str
    av_ids: tuple[str, ...]
    dt: float
    seed: int
    params: ObserverParams = field(repr=False)
    sensors: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    initial: np.ndarray | None = field(default=None, repr=False)  # x̂_{0|0}: sim/world.py initial_estimate
    isolate: bool | None = True  # run the liar detector (estimation/liars.py); None: unless the run is realtime
    fallback: bool = False  # run alone while it hears too little (estimation/fallback.py; opt-in, as in simulate)
    # the launcher's nominal forecast rows (.npz, liars.nominal_rows), or None: each agent computes its own
    forecast_rows: str | None = None

    @classmethod
    def from_scenario(cls, scenario: "Scenario", params: ObserverParams) -> "AgentSetup":
        from itsobs_mesh.sim.world import initial_estimate, sensor_models

        sensors = {av: (sm.C, sm.R) for av, sm in sensor_models(scenario).items()}
        return cls(
            scenario.name, scenario.av_ids, scenario.dt, scenario.seed, params, sensors, initial_estimate(scenario)
        )


# pickled under the package's public name (``itsobs_mesh.runtime.agent.AgentSetup``), which is also where a
# tree from before the agent package had it: the launcher's file does not depend on this module's path
AgentSetup.__module__ = "itsobs_mesh.runtime.agent"


def load_setup(path: str | Path):
    """The setup the launcher wrote (``--setup FILE``): an :class:`AgentSetup`, or a moving-traffic run's
    ``agent.traffic.TrafficSetup``."""
    from itsobs_mesh.runtime.agent.traffic import TrafficSetup

    with open(path, "rb") as f:
        setup = pickle.load(f)  # written by our own launcher into a 0700 temp dir
    if not isinstance(setup, (AgentSetup, TrafficSetup)):
        raise ValueError(f"{path}: not an agent setup written by the launcher")
    return setup


def write_forecast_rows(path: str | Path, params: ObserverParams) -> bool:
    """The liar detector's nominal forecast rows of every AV (``estimation/liars.nominal_rows``) into ``path``
    (.npz, one pair of arrays per AV, each agent reads its own); False when there is nothing to write."""
    from itsobs_mesh.estimation.liars import nominal_rows

    got = nominal_rows(params)
    if got is None:
        return False
    nbrs, rows = got
    arrays = {f"nbrs_{i}": a for i, a in enumerate(nbrs)} | {f"rows_{i}": r for i, r in enumerate(rows)}
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return True


def nominal_prefix(path: str | Path, params: ObserverParams, i: int):
    """AV i's :class:`estimation.liars.NominalPrefix` from the launcher's rows (``write_forecast_rows``)."""
    from itsobs_mesh.estimation.liars import NominalPrefix, forecast_of

    with np.load(path) as z:
        nbrs, rows = z[f"nbrs_{i}"], z[f"rows_{i}"]
    return NominalPrefix(
        i, nbrs, rows, params.n, lambda start: forecast_of(params, start), params.error_dynamics, params.av_ids
    )


def load_params(scenario: "Scenario", design_file: str | Path | None = None, liars: bool = True) -> ObserverParams:
    """Observer parameters from a ``--design`` file, or of the default design (as ``simulate``); design/ is
    imported here only: an agent started by the launcher gets its parameters and never loads scipy."""
    from itsobs_mesh.design import default_design, load_design

    design = default_design(scenario) if design_file is None else load_design(design_file, scenario)
    return design.params(scenario, liars=liars)


@dataclass(frozen=True)
class AgentOptions:
    """One agent process, as its command line describes it (``itsobs-mesh agent``).

    Parameters
    ----------
    av_id : str
        This AV's id in the scenario.
    scenario, design, setup : str | None
        The scenario file (and design file), or the launcher's pickled :class:`AgentSetup` (``setup``).
    run : str | None
        The run id whose keys to join (default: the scenario's name).
    connect, listen : tuple[str, ...]
        Zenoh endpoints; ``zenoh_config`` a JSON5 file replacing the loopback defaults.
    launcher : str | None
        Exit when this launcher's liveliness token goes away.
    rejoin : bool
        Started into a running run (a restart): before its first tick any step may be current.
    stall_timeout, join_timeout, world_timeout : float
        Lockstep: how long to wait for a silent live neighbour; how long for the world's first tick;
        how long the world may stay unreachable mid-run.
    tamper : tuple[int, float] | None
        Experiments: (from step, offset) — publish estimate + offset, a compromised vehicle.
    isolate : bool
        Run the liar detector (None, the default: unless the run is realtime; ``--no-isolate``, ``--isolate``; a
        launcher-started agent takes its setup's).
    fallback : bool
        Run alone while it hears too little (``--fallback``, ``estimation/fallback.py``; likewise).
    """

    av_id: str
    scenario: str | None = None
    design: str | None = None
    setup: str | None = None
    run: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: str | None = None
    launcher: str | None = None
    rejoin: bool = False
    stall_timeout: float = 10.0
    join_timeout: float = 120.0
    world_timeout: float = WORLD_TIMEOUT_S
    tamper: tuple[int, float] | None = None
    isolate: bool | None = None
    fallback: bool = False

    def __post_init__(self) -> None:
        for name in ("stall_timeout", "join_timeout", "world_timeout"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"--{name.replace('_', '-')}: expected a positive number of seconds, got {v!r}")
        if self.setup is None and self.scenario is None:
            raise ValueError("--scenario FILE is required")
