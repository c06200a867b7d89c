"""The liar detector's yardstick from a design (``estimation/liars.py``, docs/design.md §5): per pair of
AVs the steady-state σ of A(x̂_j − x̂_i), the largest over the nominal network and every network without
one AV whose loss the design survives, which AVs those are, and the initial transient it waits out."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.design.covariance import steady_state
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario

if TYPE_CHECKING:
    from itsobs_mesh.design.record import Design


def liar_yardstick(scenario: Scenario, design: "Design", A: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """``computed_liar_yardstick``, kept in the design cache (``design/cache.py``'s directory, keyed by what
    it reads of the scenario, the design's weights and gains, and the code): n + 1 steady states are
    minutes on highway-32, and the detector is on in every run."""
    import hashlib
    import os
    import tempfile

    from itsobs_mesh.design.cache import cache_dir, design_key

    directory = cache_dir()
    if directory is None:
        return computed_liar_yardstick(scenario, design, A)
    h = hashlib.sha256(design_key(scenario, "liar-yardstick").encode())
    for arr in (design.weights, design.gains, A):
        h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
    path = directory / f"yardstick-{h.hexdigest()[:32]}.npz"
    n = len(scenario.avs)
    try:
        with np.load(path, allow_pickle=False) as z:
            sd, isolable = z["sd"], z["isolable"].astype(bool)
        if isolable.shape == (n,) and (sd.size == 0 or sd.shape[:2] == (n, n)):
            return (sd if sd.size else None), isolable
    except (OSError, ValueError, KeyError):
        pass  # absent or unreadable: recompute and replace it
    sd, isolable = computed_liar_yardstick(scenario, design, A)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=directory, suffix=".npz")
        os.close(fd)
        try:
            np.savez(tmp, sd=np.zeros(0) if sd is None else sd, isolable=isolable)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError:
        pass  # a read-only or full disk costs the next run a recomputation, nothing else
    return sd, isolable


def computed_liar_yardstick(
    scenario: Scenario, design: "Design", A: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray]:
    """The liar detector's inputs (``estimation/liars.py``): σ of each component of A(x̂_j − x̂_i),
    (n, n, N·m), the largest over the nominal network and every network without one AV whose loss the
    design survives (so an isolation, itself such a loss, does not push honest pairs past it), and
    which AVs those are, (n,) bool — only they may be isolated.  (None, all False) when not stable."""
    from itsobs_mesh.estimation.liars import disagreement_sd

    n = len(scenario.avs)
    isolable = np.zeros(n, dtype=bool)
    if not design.stable:
        return None, isolable
    sd = disagreement_sd(A, steady_state(scenario, design).covariance, n)
    if not np.all(np.isfinite(sd)):
        return None, isolable
    base = Network.from_scenario(scenario)
    for f, av in enumerate(scenario.av_ids):
        ss = steady_state(scenario, design, base.without_avs([av]))
        alive = np.array([i for i in range(n) if i != f])
        sd_f = disagreement_sd(A, ss.covariance, n, alive)
        if np.all(np.isfinite(sd_f)):
            isolable[f] = True
            sd = np.maximum(sd, sd_f)
    return sd, isolable


SETTLE_TOL = 1.0  # the liar detector judges once the prior's error is predicted down to the steady state


def initial_transient_steps(scenario: Scenario, design: "Design") -> int:
    """Steps until an error of the prior's mean square, decaying as ρ^k, is predicted down to the
    smallest steady-state MSE (``sim/metrics.transient_steps``; 0 when not stable)."""
    from itsobs_mesh.sim.metrics import transient_steps
    from itsobs_mesh.sim.world import initial_error_ms

    if not design.stable:
        return 0
    steady = float(steady_state(scenario, design).mse.min())
    k = transient_steps(design.spectral_radius, initial_error_ms(scenario), steady, tol=SETTLE_TOL)
    return int(k) if np.isfinite(k) else 0


class ErrorDynamics:
    """Per HDV block the error dynamics of the design on a network: the alive AVs' indices, Φ and the noise Σ
    (``design/covariance.py``: e_k = Φ e_{k−1} + ζ_k, cov ζ = Σ), for the liar detector's forecast of the
    error covariance step by step (``estimation/liars.DisagreementForecast``).  Picklable (an agent gets it
    with its ``ObserverParams``); one network's dynamics are built once and kept (``MAX_CACHED``)."""

    MAX_CACHED = 64

    def __init__(self, scenario: Scenario, design: "Design"):
        self.scenario, self.design = scenario, design
        self.av_ids = scenario.av_ids
        self._base = Network.from_scenario(scenario)
        self._cache: dict = {}

    def __getstate__(self) -> dict:
        return {"scenario": self.scenario, "design": self.design}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["scenario"], state["design"])

    def of(
        self, silent: frozenset, blocked: frozenset, restarted: frozenset = frozenset()
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
        """(alive AV indices, Φ, Σ) per HDV on the nominal network without the ``silent`` AVs and the
        ``blocked`` arcs, the weights renormalised over what survives (as the AVs do); an AV that
        ``restarted`` at this step has no estimate of its own: its row mixes only what it heard."""
        key = (silent, blocked, restarted)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        from itsobs_mesh.design.certificate import alive_index, block_closed_loop
        from itsobs_mesh.design.covariance import block_noise

        b = self._base
        net = Network(b.av_ids, frozenset(a for a in b.arcs if a not in blocked), b.alive - silent)
        rows = [self.av_ids.index(a) for a in restarted if a in self.av_ids]
        out = []
        for h, bl in enumerate(hdv_blocks(self.scenario, self.design.weights, net)):
            if rows:
                W = bl.W.copy()
                for r in rows:
                    W[r, r] = 0.0
                    total = W[r].sum()
                    if total > 0:
                        W[r] /= total
                bl = bl.with_weights(W)
            K = self.design.gains[:, h]
            out.append((alive_index(bl), block_closed_loop(bl, K), block_noise(bl, K)))
        out = tuple(out)
        if len(self._cache) >= self.MAX_CACHED:
            self._cache.clear()
        self._cache[key] = out
        return out

    def survives(self, silent: frozenset, blocked: frozenset) -> bool:
        """The design's error dynamics on the network without ``silent`` and ``blocked`` are stable in every
        HDV block (ρ < 1): the loss the liar detector would add is one the design survives there."""
        key = ("survives", silent, blocked)
        hit = self._cache.get(key)
        if hit is None:
            hit = all(
                Phi.size == 0 or float(np.max(np.abs(np.linalg.eigvals(Phi)))) < 1.0
                for _, Phi, _ in self.of(silent, blocked)
            )
            self._cache[key] = hit
        return hit


def initial_error_covariance(scenario: Scenario) -> tuple[np.ndarray, ...]:
    """Per HDV the joint (n·m)² second moment of the step-0 errors e_{i,0} = x̂_0 − x_0: every AV starts from
    the same x̂_0 (``sim/world.initial_estimate``), so it is 11ᵀ ⊗ S₀ with S₀ the stated prior's covariance,
    or, from the zero prior, x₀x₀ᵀ of the stated initial states (a deterministic error: its second moment)."""
    from itsobs_mesh.sim.world import initial_truth

    n, N, m = len(scenario.avs), len(scenario.hdvs), scenario.motion_model().m
    ones = np.ones((n, n))
    if scenario.prior.kind == "stated":
        S0 = np.diag(np.square(np.asarray(scenario.prior.sigma, dtype=float)))
        return tuple(np.kron(ones, S0) for _ in range(N))
    x0 = initial_truth(scenario).reshape(N, m)
    return tuple(np.kron(ones, np.outer(x0[h], x0[h])) for h in range(N))


def initial_truth_moment(scenario: Scenario) -> np.ndarray:
    """(N, m, m): E[x_0 x_0ᵀ] per HDV — the stated initial states' outer product, plus the stated prior's
    covariance when the truth is drawn around them (``sim/world.World``)."""
    from itsobs_mesh.sim.world import initial_truth

    N, m = len(scenario.hdvs), scenario.motion_model().m
    x0 = initial_truth(scenario).reshape(N, m)
    out = np.einsum("ha,hb->hab", x0, x0)
    if scenario.prior.kind == "stated":
        out = out + np.diag(np.square(np.asarray(scenario.prior.sigma, dtype=float)))[None]
    return out


REJOIN_DECAY = 1e-16  # after a resume, ρ^{2k} shrinks what the forecast does not model by this much


def rejoin_steps(design: "Design") -> int:
    """Steps the liar detector waits after an AV resumes (the neighbour gate drops its stale estimate at some
    receivers only, ``estimation/liars.py``) and in a process that joins a running run (its forecast starts
    from the prior, not the run's history): as long as the design's slowest mode takes to shrink a mean
    square by ``REJOIN_DECAY`` (an amplitude 10⁸-fold; fig1: 14,735 steps, platoon-16: 110, highway-32: 314)."""
    rho = design.spectral_radius
    if not 0.0 < rho < 1.0:
        return 0
    return int(np.ceil(np.log(REJOIN_DECAY) / (2.0 * np.log(rho))))
