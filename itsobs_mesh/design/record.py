"""The design record: per-HDV weights, per-AV gains and their certificates, and the error type of the package."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.design.certificate import Certificate, certify
from itsobs_mesh.estimation.observer import ObserverParams
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario, ScenarioError


class DesignError(ScenarioError):
    """A design file or request that cannot be used: ``DesignError(source, field, message)``."""


class DesignWarning(UserWarning):
    """A design is used although it is not certified stable (loaded with ``force``)."""


@dataclass(frozen=True)
class Design:
    """Per-HDV weights and per-AV gains with the spectral radius of each HDV block's error dynamics.

    Attributes
    ----------
    method : how it was made, e.g. ``"per-hdv-W+K+fault-blend"``, ``"local-kalman"``, or a loaded file's.
    weights : (N, n, n) array, W_h per HDV (row-stochastic, zero off the links, w_ii > 0).
    gains : (n, N, m, m) array, K_i per AV per HDV block.
    rho : per HDV, ρ((I − K D_C)(W_h⊗A_h)) on the nominal network.
    certificates : per HDV, the Lyapunov certificate (``certificate.Certificate``).
    reason : why no stabilising design was found, or notes (uncovered failures, …).
    objective : mean MSE / information-delay-bound ratio over AVs (the designed cost), if computed.
    seconds : wall time of the design.
    fault_tolerant : every tolerated single failure checked (and, if needed, designed for) stable.
    av_ids, hdv_ids : the scenario's ids, in the order of the array axes.

    Examples
    --------
    >>> from itsobs_mesh.scenario import load_scenario
    >>> from itsobs_mesh.design import simple_design, steady_state
    >>> s = load_scenario("deploy/scenarios/paper-fig1.toml")  # doctest: +SKIP
    >>> d = simple_design(s)  # doctest: +SKIP
    >>> d.stable, d.weights.shape, d.gains.shape  # doctest: +SKIP
    (True, (2, 4, 4), (4, 2, 6, 6))
    >>> steady_state(s, d).mse  # per-AV steady-state MSE  # doctest: +SKIP
    """

    method: str
    weights: np.ndarray = field(repr=False)
    gains: np.ndarray = field(repr=False)
    rho: tuple[float, ...]
    certificates: tuple[Certificate, ...] = ()
    reason: str = ""
    objective: float = float("nan")
    seconds: float = 0.0
    fault_tolerant: bool = False
    av_ids: tuple[str, ...] = ()
    hdv_ids: tuple[str, ...] = ()

    @property
    def spectral_radius(self) -> float:
        return max(self.rho) if self.rho else 0.0

    @property
    def certified(self) -> bool:
        return bool(self.certificates) and all(c.certified for c in self.certificates)

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and (self.certified if self.certificates else True)

    def params(self, scenario: Scenario, liars: bool = False) -> ObserverParams:
        """The observer parameters every AV runs with this design; with ``liars`` also the liar
        detector's yardstick (``design/liar_yardstick.py``: n + 1 steady states, 11 s each for
        highway-32 at load 15, so only on request)."""
        p = self._params(scenario)
        if not liars:
            return p
        from itsobs_mesh.design.liar_yardstick import (
            ErrorDynamics,
            initial_error_covariance,
            initial_truth_moment,
            liar_yardstick,
            rejoin_steps,
        )

        sd, isolable = liar_yardstick(scenario, self, p.A)
        return replace(
            p,
            disagreement_sd=sd,
            isolable=isolable,
            error_dynamics=ErrorDynamics(scenario, self) if sd is not None else None,
            initial_cov=initial_error_covariance(scenario),
            rejoin_steps=rejoin_steps(self),
            truth_moment=initial_truth_moment(scenario),
        )

    def _params(self, scenario: Scenario) -> ObserverParams:
        from itsobs_mesh.design.covariance import per_av_error_covariance  # (covariance needs Design)

        model = scenario.motion_model()
        N = len(scenario.hdvs)
        return ObserverParams(
            av_ids=scenario.av_ids,
            hdv_ids=scenario.hdv_ids,
            A=np.broadcast_to(model.A, (N,) + model.A.shape).copy(),
            W=self.weights,
            K=self.gains,
            hears=Network.from_scenario(scenario).adjacency().astype(bool),
            certificate=self.spectral_radius,
            error_cov=per_av_error_covariance(scenario, self),  # the neighbour gate's yardstick
            process_noise=np.broadcast_to(
                model.process_noise(scenario.model.input.variance), (N,) + model.A.shape
            ).copy(),
        )


def certified_design(scenario: Scenario, method: str, weights: np.ndarray, gains: np.ndarray, **extra) -> Design:
    """Wrap weights and gains into a Design, computing each HDV block's certificate from the explicit Φ."""
    blocks = hdv_blocks(scenario, weights)
    certs = tuple(certify(b, gains[:, h]) for h, b in enumerate(blocks))
    W = np.stack([b.W for b in blocks])
    return Design(
        method,
        W,
        np.asarray(gains, dtype=float),
        tuple(c.rho for c in certs),
        certs,
        **extra,
        av_ids=scenario.av_ids,
        hdv_ids=scenario.hdv_ids,
    )


def json_number(x: float | None) -> float | None:
    """A float for a JSON report: nan becomes None, ±inf stays a float (the JSON writer decides its spelling)."""
    if x is None:
        return None
    x = float(x)
    return None if np.isnan(x) else x
