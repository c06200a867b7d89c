"""Mean-square stability and the steady MSE of a design under i.i.d. arc loss (docs/design.md §3).

The fault-tolerant design certifies single link failures; heavy random loss is another regime.  With
each arc j→i losing its message independently with probability p at every step (the ``loss`` fault of
``delivery.py``), AV i's row of the error dynamics of HDV block h is the closed loop of the network in
which i hears only the set S ⊆ N_i that arrived (weights renormalised over S ∪ {i}, only their readings
used): Φ_i(S) = (I − K_i D_i(S)) [w̃_ij(S) A]_j, with P(S) = (1−p)^|S| p^(|N_i|−|S|), independent across
AVs.  The error's second moment then evolves by the positive linear map

    T(P)_{ii'} = E[Φ_i] P E[Φ_i']ᵀ (i ≠ i'),   T(P)_{ii} = Σ_S P(S) Φ_i(S) P Φ_i(S)ᵀ,

and the jump system is mean-square stable iff ρ(T) < 1 (its noise-driven second moment is then
bounded).  The error dynamics decouple per HDV (the gains are per-HDV block diagonal), so T is one map
per HDV block of n·m states.  Φ_i(S) touches only the m·(|N_i|+1) states of i and its in-neighbours, so
its second-moment term is one (m² × (m(|N_i|+1))²) matrix per AV, Σ_S P(S) Φ_i(S) ⊗ Φ_i(S), built in
one product over the 2^|N_i| heard sets; T is applied as an operator (no (n·m)⁴ matrix) and its
spectral radius found by Arnoldi iteration (``scipy.sparse.linalg.eigs``; power iteration converged too
slowly near ρ = 1: 1.002 after 400 steps on paper-fig1, where the exact value is 0.9975).  Small blocks
(``DENSE_STATES``) build T's matrix and take all its eigenvalues.  At p = 0 ρ(T) = ρ(Φ)² of the nominal
design.  In-degrees above ``MAX_DEGREE`` are refused (2^|N_i| heard sets).

The error's second moment is also *bounded*, not only stable: with G_i(S) = I − K_i D_i(S), AV i's error
is e_i = Φ_i(S) e − G_i(S) w + K_i Σ_{j∈S∪{i}} C_jᵀ μ_j (w the HDV's process noise, common to all AVs; μ_j
sensor j's noise, common to every AV that uses it), so P_k = T(P_{k−1}) + Σ(p) with Σ(p) the noise's
second moment over the heard sets (``_SecondMoment.noise``: E[G_i] Q E[G_i']ᵀ plus the readings i and i'
both used, off the diagonal; E_S[G_i Q G_iᵀ] plus each reading i uses, with its probability, on it).
``steady_mse`` solves the fixed point P = T(P) + Σ(p) per HDV block (GMRES on the operator, refined on the
true residual; small blocks directly): each AV's steady MSE under the loss, exact in expectation for the
linear jump system (the gate, which drops wild blocks, is outside it); at p = 0 it is the closed-form
steady state (``covariance.steady_state``).  Measured against ``simulate`` in tests/unit/test_loss_mse.py.

``max_tolerated_loss`` bisects p for the largest loss rate with ρ(T) < 1 (to ``LOSS_RESOLUTION``; it
assumes ρ(T) crosses 1 once on [0, 1], which it does on the shipped scenarios, docs/decisions/liars.md).
"""

from __future__ import annotations

import numpy as np

from itsobs_mesh.analysis.decomposition import hdv_blocks
from itsobs_mesh.design import Design
from itsobs_mesh.design.covariance import SteadyState
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario

MAX_DEGREE = 10  # 2^10 heard sets per AV: beyond that the enumeration is refused
DENSE_STATES = 8  # n·m of a block up to which T's (n·m)² square matrix is built and all its eigenvalues taken
LOSS_RESOLUTION = 0.01  # max_tolerated_loss's bisection stops at this width
STEADY_RTOL = 1e-13  # the steady second moment's true residual, relative to Σ(p) (I − T is ill-conditioned near ρ = 1)
GMRES_RESTART = 200
REFINEMENTS = 8  # GMRES solves on the true residual before giving up


def _local_rows(scenario: Scenario, design: Design, h: int, i: int, nbrs: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(2^|N_i|, m, m(|N_i|+1)): Φ_i(S) on the states of (i, *nbrs) for every heard set S (bit t of the
    index: neighbour t heard), weights renormalised over S ∪ {i} as the AVs do (``graph.renormalise``);
    and (2^|N_i|, m, m): G_i(S) = I − K_i D_i(S), the gain's share of the noise (``steady_mse``)."""
    from itsobs_mesh.graph.network import renormalise

    block = _block(scenario, design, h)
    m = block.m
    loc = [i] + nbrs
    A, K = block.A, design.gains[i, h]
    CtC = [block.C[j].T @ block.C[j] if block.C[j].shape[0] else np.zeros((m, m)) for j in loc]
    rows = np.zeros((2 ** len(nbrs), m, m * len(loc)))
    gains = np.zeros((2 ** len(nbrs), m, m))
    w_all = block.W[i, loc]
    for mask in range(2 ** len(nbrs)):
        keep = np.array([True] + [bool(mask >> t & 1) for t in range(len(nbrs))])
        w = renormalise(w_all[None], keep[None])[0]
        D = sum((CtC[t] for t in range(len(loc)) if keep[t]), np.zeros((m, m)))
        G = np.eye(m) - K @ D
        gains[mask] = G
        for t in range(len(loc)):
            if keep[t] and w[t] != 0.0:
                rows[mask, :, t * m : (t + 1) * m] = w[t] * (G @ A)
    return rows, gains


_BLOCKS: list = []  # [(scenario, design, blocks)]: the last design's nominal blocks (one map per HDV and p)


def _block(scenario: Scenario, design: Design, h: int):
    if not (_BLOCKS and _BLOCKS[0][0] is scenario and _BLOCKS[0][1] is design):
        _BLOCKS[:] = [(scenario, design, hdv_blocks(scenario, design.weights, Network.from_scenario(scenario)))]
    return _BLOCKS[0][2][h]


class _SecondMoment:
    """T of one HDV block at loss rate p (module docstring), as an operator on vec(P)."""

    def __init__(self, scenario: Scenario, design: Design, h: int, p: float):
        base = Network.from_scenario(scenario)
        ids = scenario.av_ids
        self.m = m = scenario.motion_model().m
        self.n = n = len(ids)
        self.d = n * m
        self.E = np.zeros((self.d, self.d))
        self.local: list[tuple[np.ndarray, np.ndarray]] = []  # per AV: (state indices, m² × L² map)
        self.p, self.h, self.nbrs = p, h, []
        self.gain_terms: list[tuple[np.ndarray, np.ndarray]] = []  # per AV: (E[G_i], E[G_i Q G_iᵀ])
        Q = _block(scenario, design, h).Q
        for i, me in enumerate(ids):
            nbrs = sorted(ids.index(u) for u, v in base.arcs if v == me and u != me)
            if len(nbrs) > MAX_DEGREE:
                raise ValueError(f"{me}: in-degree {len(nbrs)} > {MAX_DEGREE}: too many heard sets to enumerate")
            rows, gains = _local_rows(scenario, design, h, i, nbrs)
            heard = np.array([bin(s).count("1") for s in range(rows.shape[0])])
            q = (1.0 - p) ** heard * p ** (len(nbrs) - heard)
            sel = np.concatenate([np.arange(j * m, (j + 1) * m) for j in [i] + nbrs])
            self.E[i * m : (i + 1) * m, sel] = np.einsum("s,sab->ab", q, rows)
            self.nbrs.append(nbrs)
            self.gain_terms.append(
                (np.einsum("s,sab->ab", q, gains), np.einsum("s,sab,bc,sdc->ad", q, gains, Q, gains))
            )
            L = sel.size
            X = rows.reshape(rows.shape[0], m * L)
            M = ((X * q[:, None]).T @ X).reshape(m, L, m, L).transpose(0, 2, 1, 3).reshape(m * m, L * L)
            self.local.append((sel, M))

    def __call__(self, vecP: np.ndarray) -> np.ndarray:
        P = vecP.reshape(self.d, self.d)
        Q = self.E @ P @ self.E.T
        m = self.m
        for i, (sel, M) in enumerate(self.local):
            Q[i * m : (i + 1) * m, i * m : (i + 1) * m] = (M @ P[np.ix_(sel, sel)].reshape(-1)).reshape(m, m)
        return Q.reshape(-1)

    def spectral_radius(self) -> float:
        dd = self.d * self.d
        if self.d <= DENSE_STATES:
            cols = np.column_stack([self(np.eye(1, dd, k)[0]) for k in range(dd)])
            return float(np.max(np.abs(np.linalg.eigvals(cols))))
        from scipy.sparse.linalg import LinearOperator, eigs

        op = LinearOperator((dd, dd), matvec=self, dtype=float)
        start = np.eye(self.d).reshape(-1)  # a positive definite start: T is a positive map
        vals = eigs(op, k=1, which="LM", v0=start, tol=1e-10, return_eigenvectors=False, maxiter=20 * dd)
        return float(np.max(np.abs(vals)))

    def noise(self, scenario: Scenario, design: Design) -> np.ndarray:
        """Σ(p), the second moment the process and sensor noise add per step (module docstring):
        E[G_i] Q E[G_i']ᵀ + Σ_j π_ij π_i'j K_i C_jᵀ R_j C_j K_i'ᵀ off the diagonal, E_S[G_i Q G_iᵀ] +
        Σ_j π_ij K_i C_jᵀ R_j C_j K_iᵀ on it, π_ij the probability that AV i uses reading j (1 its own,
        1 − p a neighbour's, 0 otherwise)."""
        block = _block(scenario, design, self.h)
        m, n = self.m, self.n
        EG = np.concatenate([eg for eg, _ in self.gain_terms])  # (n·m, m): E[G_i] stacked
        S = EG @ block.Q @ EG.T
        sensed = np.zeros((n, m, m))  # per AV i, Σ_j π_ij K_i C_jᵀ R_j C_j K_iᵀ (its own diagonal block)
        for j in block.sensing():
            CRC = block.C[j].T @ block.R[j] @ block.C[j]
            pi = np.array([1.0 if i == j else (1.0 - self.p) if j in self.nbrs[i] else 0.0 for i in range(n)])
            Z = np.concatenate([pi[i] * design.gains[i, self.h] for i in range(n)])  # (n·m, m)
            S += Z @ CRC @ Z.T
            for i in range(n):
                if pi[i]:
                    K = design.gains[i, self.h]
                    sensed[i] += pi[i] * K @ CRC @ K.T
        for i, (_, GQG) in enumerate(self.gain_terms):
            S[i * m : (i + 1) * m, i * m : (i + 1) * m] = GQG + sensed[i]
        return 0.5 * (S + S.T)

    def steady(self, scenario: Scenario, design: Design) -> np.ndarray:
        """The fixed point P = T(P) + Σ(p): the steady second moment of the error (d × d); call only when
        ρ(T) < 1.  Small blocks solve T's matrix; others GMRES on (I − T) vec P = vec Σ, from the no-loss
        Lyapunov solution's scale (vec Σ itself)."""
        Sigma = self.noise(scenario, design)
        dd = self.d * self.d
        b = Sigma.reshape(-1)
        if self.d <= DENSE_STATES:
            cols = np.column_stack([self(np.eye(1, dd, k)[0]) for k in range(dd)])
            x = np.linalg.solve(np.eye(dd) - cols, b)
        else:
            from scipy.sparse.linalg import LinearOperator, gmres

            op = LinearOperator((dd, dd), matvec=lambda v: v - self(v), dtype=float)
            x, scale = np.zeros(dd), np.linalg.norm(b)
            for _ in range(REFINEMENTS):  # GMRES's own residual estimate drifts: restart on the true one
                r = b - op.matvec(x)
                if np.linalg.norm(r) <= STEADY_RTOL * scale:
                    break
                dx, _ = gmres(op, r, rtol=1e-6, atol=0.0, restart=min(dd, GMRES_RESTART), maxiter=20)
                x = x + dx
            else:
                raise ArithmeticError(f"GMRES did not reach {STEADY_RTOL} on HDV block {self.h} at p = {self.p}")
        P = x.reshape(self.d, self.d)
        return 0.5 * (P + P.T)


def steady_mse(scenario: Scenario, design: Design, p: float) -> tuple[float, SteadyState]:
    """(ρ(T) of the worst block, the steady state) under i.i.d. loss probability ``p`` on every arc:
    per AV the steady MSE Σ_h tr(P^h_ii) / (N·m) of the fixed point P = T(P) + Σ(p) (module docstring),
    ``covariance.SteadyState`` with inf where ρ(T) ≥ 1.  At p = 0 it is the design's closed-form steady
    state (``covariance.steady_state``)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"loss probability {p} outside [0, 1]")
    n, N = len(scenario.avs), len(scenario.hdvs)
    m = scenario.motion_model().m
    per = np.zeros((n, N))
    covs, rho = [], 0.0
    for h in range(N):
        T = _SecondMoment(scenario, design, h, p)
        r = T.spectral_radius()
        rho = max(rho, r)
        P = T.steady(scenario, design) if r < 1.0 else np.full((T.d, T.d), np.inf)
        covs.append(P)
        per[:, h] = [np.trace(P[i * m : (i + 1) * m, i * m : (i + 1) * m]) / m for i in range(n)]
    return rho, SteadyState(scenario.av_ids, scenario.hdv_ids, per.mean(axis=1), per, tuple(covs))


def ms_spectral_radius(scenario: Scenario, design: Design, p: float) -> float:
    """ρ(T) of the worst HDV block under i.i.d. loss probability ``p`` on every arc (module docstring);
    < 1: mean-square stable."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"loss probability {p} outside [0, 1]")
    return max(_SecondMoment(scenario, design, h, p).spectral_radius() for h in range(len(scenario.hdvs)))


def max_tolerated_loss(scenario: Scenario, design: Design) -> float:
    """The largest i.i.d. loss rate p on every arc (to ``LOSS_RESOLUTION``, rounded down) at which the
    design is mean-square stable, ρ(T) < 1; 1.0 if it is at p = 1 (every AV alone), 0.0 if not even at
    p = 0."""
    if ms_spectral_radius(scenario, design, 0.0) >= 1.0:
        return 0.0
    if ms_spectral_radius(scenario, design, 1.0) < 1.0:
        return 1.0
    lo, hi = 0.0, 1.0
    while hi - lo > LOSS_RESOLUTION:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ms_spectral_radius(scenario, design, mid) < 1.0 else (lo, mid)
    return float(np.floor(lo / LOSS_RESOLUTION) * LOSS_RESOLUTION)
