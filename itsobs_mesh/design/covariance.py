"""The steady-state error covariance of a design, in closed form (two Lyapunov equations share one Schur form).

Error dynamics (from the observer step, docs/design.md §1; e_i = x̂_{i,k|k} − x_k, one HDV block, w_k its
process noise, μ_{j,k} sensor j's noise):

    e_k = (I − K D_C) [(W⊗A) e_{k−1} − 1⊗w_k] + K M μ_k,        (M μ)_i = Σ_{j∈N_i} C_jᵀ μ_j

so the steady-state covariance solves P = Φ P Φᵀ + Σ with Φ = (I − K D_C)(W⊗A) and
Σ = G (11ᵀ⊗Q) Gᵀ + K (M R̄ Mᵀ) Kᵀ, G = I − K D_C: every AV sees the same process noise, and AVs that
hear the same sensor get correlated errors.  MSE_i = Σ_h tr(P^h_ii) / (N·m).

``block_covariance`` (one HDV block) and ``steady_state`` (a whole design) are the public, stable entry
points: the runtime's neighbour gate reads its threshold from the per-block covariance.  Every solve is
split into the coordinate groups no matrix couples (``lyapunov``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from itsobs_mesh.analysis.decomposition import HdvBlock, hdv_blocks
from itsobs_mesh.design.certificate import Certificate, alive_index, block_closed_loop, groups_certificate
from itsobs_mesh.design.lyapunov import assemble, solve_groups, state_groups
from itsobs_mesh.graph.network import Network
from itsobs_mesh.scenario import Scenario

if TYPE_CHECKING:
    from itsobs_mesh.design.record import Design


def block_noise(block: HdvBlock, K: np.ndarray) -> np.ndarray:
    """Σ = G(11ᵀ⊗Q)Gᵀ + K M R̄ Mᵀ Kᵀ over the alive AVs (G = I − K D_C)."""
    a = alive_index(block)
    m = block.m
    D = block.D()[a]
    Ka = np.asarray(K, dtype=float)[a]
    G = np.eye(m)[None] - Ka @ D
    Gs = G.reshape(len(a) * m, m)  # stacked G_i, i.e. G (1⊗I)
    S = Gs @ block.Q @ Gs.T
    for j in block.sensing():
        if not block.alive[j]:
            continue
        Z = np.zeros((len(a) * m, block.C[j].shape[0]))
        for r, i in enumerate(a):
            if block.hears[i, j]:
                Z[r * m : (r + 1) * m] = Ka[r] @ block.C[j].T
        S += Z @ block.R[j] @ Z.T
    return 0.5 * (S + S.T)


def block_covariance(block: HdvBlock, K: np.ndarray) -> np.ndarray:
    """Steady-state error covariance of one HDV block over its alive AVs (inf-filled if unstable)."""
    return block_solution(block, K, certificate=False)[1]


def block_solution(block: HdvBlock, K: np.ndarray, certificate: bool = True) -> tuple[Certificate | None, np.ndarray]:
    """(certificate, steady-state covariance) of one HDV block over its alive AVs from one Lyapunov pair per
    uncoupled coordinate group (``lyapunov``): P = ΦPΦᵀ + Σ and the certificate's X = ΦᵀXΦ + I share a Schur
    form.  The covariance is inf-filled when ρ ≥ 1; the certificate is None unless asked for."""
    Phi = block_closed_loop(block, K)
    d = Phi.shape[0]
    if d == 0:
        return (Certificate(block.hdv, 0.0, 0.0, 0.0, True) if certificate else None), np.zeros((0, 0))
    if not np.all(np.isfinite(Phi)):
        cert = Certificate(block.hdv, float("inf"), float("inf"), float("inf"), False)
        return (cert if certificate else None), np.full((d, d), np.inf)
    Sigma = block_noise(block, K)
    solves = solve_groups(Phi, Sigma, state_groups(block.m, Phi, Sigma))
    if any(g.P is None for g in solves):
        P = np.full((d, d), np.inf)
    else:
        P = assemble(d, solves, "P")
        P = 0.5 * (P + P.T)
    return (groups_certificate(solves, block.hdv) if certificate else None), P


@dataclass(frozen=True)
class SteadyState:
    """Closed-form steady-state covariance of a design: per AV MSE and per AV per HDV (trace / m)."""

    av_ids: tuple[str, ...]
    hdv_ids: tuple[str, ...]
    mse: np.ndarray = field(repr=False)  # (n,) MSE_i; nan for dead AVs, inf if unstable
    mse_hdv: np.ndarray = field(repr=False)  # (n, N)
    covariance: tuple[np.ndarray, ...] = field(repr=False, default=())  # per HDV, (n_alive m)²


def steady_state(scenario: Scenario, design: "Design", net: Network | None = None) -> SteadyState:
    """P per HDV block (Lyapunov) for the design's weights and gains, on ``net`` (renormalised) if given."""
    blocks = hdv_blocks(scenario, design.weights, net)
    return blocks_steady_state(
        scenario, blocks, [block_covariance(b, design.gains[:, h]) for h, b in enumerate(blocks)]
    )


def blocks_steady_state(scenario: Scenario, blocks: list[HdvBlock], covs: list[np.ndarray]) -> SteadyState:
    """The ``SteadyState`` of per-block covariances over their alive AVs (``block_covariance``, ``block_solution``)."""
    n, N, m = blocks[0].n, len(blocks), blocks[0].m
    per = np.full((n, N), np.nan)
    for h, (b, P) in enumerate(zip(blocks, covs)):
        for r, i in enumerate(alive_index(b)):
            per[i, h] = float(np.trace(P[r * m : (r + 1) * m, r * m : (r + 1) * m])) / m
    return SteadyState(scenario.av_ids, scenario.hdv_ids, per.mean(axis=1), per, tuple(covs))


def per_av_error_covariance(scenario: Scenario, design: "Design") -> np.ndarray | None:
    """(n, N, m, m): each AV's predicted steady-state error covariance per HDV on the nominal network
    (the diagonal blocks of ``steady_state``'s P), or None when the design is not stable."""
    if not design.stable:
        return None
    ss = steady_state(scenario, design)
    n, N = len(scenario.avs), len(scenario.hdvs)
    m = ss.covariance[0].shape[0] // n
    out = np.zeros((n, N, m, m))
    for h, P in enumerate(ss.covariance):
        for i in range(n):
            out[i, h] = P[i * m : (i + 1) * m, i * m : (i + 1) * m]
    return out if np.all(np.isfinite(out)) else None
