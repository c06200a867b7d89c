"""The stability certificate of a design: ρ of each HDV block's error dynamics and a Lyapunov proof.

Φ = (I − K D_C)(W_h⊗A_h) is built explicitly per block (over the alive AVs); ρ comes from its
eigenvalues and the proof from X = ΦᵀXΦ + I: X ≻ 0 by Cholesky, a small residual, and
ρ ≤ √(1 − 1/λ_max(X)) < 1 (docs/design.md §1 for the error dynamics).  Both are solved per coordinate
group that Φ does not couple (``lyapunov``); the checks run on the whole block's Φ and X.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from itsobs_mesh.analysis.decomposition import HdvBlock
from itsobs_mesh.design.lyapunov import GroupSolve, solve_groups, state_groups


@dataclass(frozen=True)
class Certificate:
    """Stability certificate of one HDV block's error dynamics Φ = (I − K D_C)(W_h⊗A_h)."""

    hdv: str
    rho: float  # max |eig(Φ)|
    lyapunov_bound: float  # √(1 − 1/λ_max(X)) from X = ΦᵀXΦ + I; inf when no X ≻ 0 exists
    residual: float  # ‖X − ΦᵀXΦ − I‖_F / ‖X‖_F
    certified: bool  # X ≻ 0 (Cholesky), residual small, bound < 1

    def to_json(self) -> dict:
        return {
            "hdv": self.hdv,
            "rho": self.rho,
            "lyapunov_bound": self.lyapunov_bound,
            "residual": self.residual,
            "certified": self.certified,
        }


def certify_matrix(Phi: np.ndarray, hdv: str = "", groups: list[np.ndarray] | None = None) -> Certificate:
    """Eigenvalues and a Lyapunov certificate of a square matrix Φ.

    ``groups``: index sets that no entry of Φ couples (``lyapunov.state_groups``); ρ, X and the checks are
    then computed group by group (identical groups once), the same certificate to rounding at a fraction
    of the cost.  By default Φ is one group.
    """
    Phi = np.asarray(Phi, dtype=float)
    if Phi.size == 0:
        return Certificate(hdv, 0.0, 0.0, 0.0, True)
    if not np.all(np.isfinite(Phi)):  # gains so large that Φ overflows: certainly not a stable design
        return Certificate(hdv, float("inf"), float("inf"), float("inf"), False)
    try:
        solves = solve_groups(Phi, None, groups if groups is not None else [np.arange(Phi.shape[0])])
    except (np.linalg.LinAlgError, ValueError):
        return Certificate(hdv, float(np.max(np.abs(np.linalg.eigvals(Phi)))), float("inf"), float("inf"), False)
    return groups_certificate(solves, hdv)


def groups_certificate(solves: list[GroupSolve], hdv: str = "") -> Certificate:
    """The certificate of a block from its groups' ρ and X = ΦᵀXΦ + I (``lyapunov.solve_groups``): X ≻ 0 by
    Cholesky, the relative residual ‖X − ΦᵀXΦ − I‖_F / max(‖X‖_F, 1) and the bound √(1 − 1/λ_max(X)) of the
    whole block (X is block-diagonal over the groups, so its norms and λ_max combine the groups')."""
    rho = max((g.rho for g in solves), default=0.0)
    fail = Certificate(hdv, rho, float("inf"), float("inf"), False)
    if rho >= 1.0 or any(g.X is None for g in solves):
        return fail
    res2 = norm2 = 0.0
    lmax = 0.0
    for g in solves:
        X = 0.5 * (g.X + g.X.T)
        if not np.all(np.isfinite(X)):
            return fail
        k = len(g.index)
        res2 += k * float(np.linalg.norm(X - g.Phi.T @ X @ g.Phi - np.eye(X.shape[0]))) ** 2
        norm2 += k * float(np.linalg.norm(X)) ** 2
        try:
            np.linalg.cholesky(X)
        except np.linalg.LinAlgError:
            return Certificate(hdv, rho, float("inf"), float(np.sqrt(res2) / max(np.sqrt(norm2), 1.0)), False)
        lmax = max(lmax, float(np.linalg.eigvalsh(X)[-1]))
    residual = float(np.sqrt(res2) / max(np.sqrt(norm2), 1.0))
    bound = float(np.sqrt(max(0.0, 1.0 - 1.0 / lmax)))
    return Certificate(hdv, rho, bound, residual, residual < 1e-6 and bound < 1.0)


def alive_index(block: HdvBlock) -> np.ndarray:
    """Indices of the block's alive AVs (the rows and columns of its error dynamics)."""
    return np.flatnonzero(block.alive)


def block_closed_loop(block: HdvBlock, K: np.ndarray) -> np.ndarray:
    """Φ of one block restricted to the alive AVs (a dead AV's frozen row is not part of the dynamics)."""
    a = alive_index(block)
    m = block.m
    Phi = block.closed_loop(K)
    sel = (a[:, None] * m + np.arange(m)).ravel()
    return Phi[np.ix_(sel, sel)]


def block_spectral_radius(block: HdvBlock, K: np.ndarray) -> float:
    """ρ((I − K D_C)(W_h⊗A_h)) of one HDV block over its alive AVs; K is (n, m, m).  The eigenvalues are
    those of its uncoupled coordinate groups (``lyapunov.state_groups``), identical groups once."""
    Phi = block_closed_loop(block, K)
    if not Phi.size:
        return 0.0
    seen: set[bytes] = set()
    rho = 0.0
    for idx in state_groups(block.m, Phi):
        sub = Phi[np.ix_(idx, idx)]
        key = sub.tobytes()
        if key not in seen:
            seen.add(key)
            rho = max(rho, float(np.max(np.abs(np.linalg.eigvals(sub)))))
    return rho


def certify(block: HdvBlock, K: np.ndarray) -> Certificate:
    """The certificate of one HDV block with gains K (n, m, m), over its alive AVs, solved per uncoupled
    coordinate group (``lyapunov.state_groups``)."""
    Phi = block_closed_loop(block, K)
    return certify_matrix(Phi, block.hdv, state_groups(block.m, Phi) if Phi.size else None)
