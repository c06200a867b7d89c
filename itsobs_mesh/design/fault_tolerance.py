"""How a design does on every single failure: the tolerated ones (after which the network stays strongly
connected and every HDV is still sensed) and the certificate and worst MSE of each.

The failures are ``analysis.failures.single_failures`` (the one enumeration); the surviving AVs
renormalise their weights over what they still hear and keep their gains, as the runtime does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.analysis.failures import SingleFailure, single_failures
from itsobs_mesh.design.blas import blas_threads
from itsobs_mesh.design.bounds import _detectable
from itsobs_mesh.design.covariance import block_solution, blocks_steady_state
from itsobs_mesh.design.record import Design, json_number
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario


@dataclass(frozen=True)
class FaultCase:
    """One single failure, the network that survives it, and how the design does on it.

    Attributes
    ----------
    failure : the failure (``analysis.failures.SingleFailure``); ``fault`` is its name.
    net : the surviving network.
    strongly_connected : whether ``net`` is strongly connected.
    tolerated : strongly connected and every HDV still sensed (detectably) by a surviving AV.
    spectral_radius : max over HDV blocks of ρ on ``net``, with the design's gains and renormalised weights.
    certified : every block's Lyapunov certificate holds.
    mse_max : the worst surviving AV's steady-state MSE (inf if not certified).
    reason : why the failure is not tolerated, if it is not.
    """

    failure: SingleFailure
    net: Network = field(repr=False)
    strongly_connected: bool
    tolerated: bool
    spectral_radius: float
    certified: bool
    mse_max: float
    reason: str = ""

    @property
    def fault(self) -> str:
        """The failure as `inject` spells it: ``link-down a<->b``, ``link-down a->b``, ``kill b``."""
        return self.failure.name

    def to_json(self) -> dict:
        return {
            "fault": self.fault,
            "strongly_connected": self.strongly_connected,
            "tolerated": self.tolerated,
            "spectral_radius": self.spectral_radius,
            "certified": self.certified,
            "mse_max": json_number(self.mse_max),
            "reason": self.reason,
        }


def failure_networks(scenario: Scenario) -> list[tuple[SingleFailure, Network]]:
    """Every single failure of the scenario's network and the network that survives it."""
    net = Network.from_scenario(scenario)
    return [(f, f.apply(net)) for f in single_failures(net, scenario.network.directed)]


def single_failure_networks(scenario: Scenario) -> list[tuple[str, Network]]:
    """Every single link failure (both arcs of an undirected link, each arc if directed) and AV failure, by name."""
    return [(f.name, fnet) for f, fnet in failure_networks(scenario)]


def hdvs_lost(scenario: Scenario, net: Network) -> list[str]:
    """HDVs that no surviving AV senses detectably on ``net`` (no design can track them)."""
    lost = []
    for b in hdv_blocks(scenario, None, net):
        sens = [j for j in b.sensing() if b.alive[j]]
        if not sens or not _detectable(b.A, [b.C[j] for j in sens]):
            lost.append(b.hdv)
    return lost


def tolerated_failure_networks(scenario: Scenario) -> list[tuple[SingleFailure, Network]]:
    """Single failures after which the network is strongly connected and every HDV is still sensed."""
    return [
        (f, fnet)
        for f, fnet in failure_networks(scenario)
        if fnet.is_strongly_connected() and not hdvs_lost(scenario, fnet)
    ]


def tolerated_failures(scenario: Scenario) -> list[tuple[str, Network]]:
    """``tolerated_failure_networks`` by name."""
    return [(f.name, fnet) for f, fnet in tolerated_failure_networks(scenario)]


def fault_cases(scenario: Scenario, design: Design, only_connected: bool = True) -> list[FaultCase]:
    """The design on every single failure that keeps the network strongly connected (all, if not ``only_connected``)."""
    with blas_threads(1):
        out = []
        for failure, fnet in failure_networks(scenario):
            sc = fnet.is_strongly_connected()
            if only_connected and not sc:
                continue
            out.append(_fault_case(scenario, design, failure, fnet, sc))
        return out


def _fault_case(scenario: Scenario, design: Design, failure: SingleFailure, fnet: Network, sc: bool) -> FaultCase:
    blocks = hdv_blocks(scenario, design.weights, fnet)
    lost = hdvs_lost(scenario, fnet)
    # one Lyapunov pair per uncoupled coordinate group gives each block's certificate and covariance
    solved = [block_solution(b, design.gains[:, h]) for h, b in enumerate(blocks)]
    certs = [c for c, _ in solved]
    rho = max(c.rho for c in certs)
    ok = all(c.certified for c in certs)
    mse_max = float("inf")
    if rho < 1.0 and ok:
        mse_max = float(np.nanmax(blocks_steady_state(scenario, blocks, [P for _, P in solved]).mse))
    reason = ""
    if not sc:
        reason = "network not strongly connected"
    elif lost:
        reason = f"no surviving AV senses {', '.join(lost)} detectably: no design can track it"
    return FaultCase(failure, fnet, sc, sc and not lost, rho, ok, mse_max, reason)
