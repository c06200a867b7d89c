"""The discrete Lyapunov solves of an HDV block's error dynamics: the paired solver (one Schur form for
P = ΦPΦᵀ + Σ and its adjoint), and the split of a block into the coordinate groups its matrices do not
couple, each solved on its own and identical groups once.

Why the split (docs/design.md §1, "Separation per HDV"): for NCA, NCV and Singer with position sensors
and the design's gains, an HDV block of n AVs × m states is the x axis and the y axis, two problems of
size n·m/2 whose Φ and Σ are often equal bit for bit; one dense solve of the block costs 8× one of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from itsobs_mesh.graph.union_find import DisjointSets


def dlyap_pair(Phi: np.ndarray, S1: np.ndarray, S2: np.ndarray | None):
    """P = ΦPΦᵀ + S1 and Y = ΦᵀYΦ + S2 with one real Schur form (bilinear transform, LAPACK trsyl).

    With M = (Φ − I)(Φ + I)⁻¹ = U T Uᵀ both become continuous Lyapunov equations, M X + X Mᵀ = C₁ and
    Mᵀ Y + Y M = C₂, i.e. triangular Sylvester equations in T and Tᵀ.  Falls back to scipy if Φ + I is singular.
    """
    d = Phi.shape[0]
    I = np.eye(d)
    try:
        inv = np.linalg.inv(Phi + I)
    except np.linalg.LinAlgError:
        P = scipy.linalg.solve_discrete_lyapunov(Phi, S1)
        Y = scipy.linalg.solve_discrete_lyapunov(Phi.T, S2) if S2 is not None else None
        return P, Y
    M = (Phi - I) @ inv
    T, U = scipy.linalg.schur(M, output="real")
    trsyl = scipy.linalg.get_lapack_funcs("trsyl", (T,))
    C1 = U.T @ (-2.0 * inv @ S1 @ inv.T) @ U
    x, scale, info = trsyl(T, T, C1, trana="N", tranb="T")
    if info < 0:
        raise np.linalg.LinAlgError(f"trsyl failed ({info})")
    P = U @ (x / scale) @ U.T
    Y = None
    if S2 is not None:
        C2 = U.T @ (-2.0 * inv.T @ S2 @ inv) @ U
        y, scale, info = trsyl(T, T, C2, trana="T", tranb="N")
        if info < 0:
            raise np.linalg.LinAlgError(f"trsyl failed ({info})")
        Y = U @ (y / scale) @ U.T
    return P, Y


def state_groups(m: int, *mats: np.ndarray) -> list[np.ndarray]:
    """The rows/columns of (n·m)-square, AV-major matrices split by coordinate: states s and t of the m are
    joined when any entry between an (AV, s) and an (AV, t) is nonzero in any of ``mats``.  Each group is
    the index array of its states over every AV; one group of everything when the states all couple."""
    d = mats[0].shape[0]
    n = d // m
    coupling = np.zeros((m, m), dtype=bool)
    for M in mats:
        coupling |= (np.abs(M).reshape(n, m, n, m) > 0).any(axis=(0, 2))
    sets = DisjointSets(m)
    for s, t in zip(*np.nonzero(coupling)):
        sets.join(int(s), int(t))
    return [(np.arange(n)[:, None] * m + np.array(sorted(g))[None, :]).ravel() for g in sets.groups()]


@dataclass(frozen=True)
class GroupSolve:
    """One uncoupled coordinate group's Φ, ρ and Lyapunov solutions, shared by every group in ``index``
    (their Φ and Σ are equal bit for bit).  P and X are None when ρ ≥ 1 (or when not asked for, P)."""

    index: tuple[np.ndarray, ...]
    Phi: np.ndarray
    rho: float
    P: np.ndarray | None  # P = ΦPΦᵀ + Σ
    X: np.ndarray | None  # X = ΦᵀXΦ + I


def solve_groups(Phi: np.ndarray, S: np.ndarray | None, groups: list[np.ndarray]) -> list[GroupSolve]:
    """ρ, P = ΦPΦᵀ + S (not without S) and X = ΦᵀXΦ + I group by group; ``groups`` must be uncoupled in Φ
    and S, as ``state_groups`` returns them.  A group whose Φ and S equal an earlier one's is solved once."""
    solved: dict[bytes, GroupSolve] = {}
    for idx in groups:
        ix = np.ix_(idx, idx)
        Pg = Phi[ix]
        Sg = S[ix] if S is not None else None
        key = str(Pg.shape).encode() + Pg.tobytes() + (Sg.tobytes() if Sg is not None else b"")
        if key in solved:
            prev = solved[key]
            solved[key] = GroupSolve((*prev.index, idx), prev.Phi, prev.rho, prev.P, prev.X)
            continue
        rho = float(np.max(np.abs(np.linalg.eigvals(Pg))))
        P = X = None
        if rho < 1.0:
            eye = np.eye(len(idx))
            if Sg is None:
                X, _ = dlyap_pair(Pg.T, eye, None)
            else:
                P, X = dlyap_pair(Pg, Sg, eye)
        solved[key] = GroupSolve((idx,), Pg, rho, P, X)
    return list(solved.values())


def assemble(d: int, solves: list[GroupSolve], which: str) -> np.ndarray:
    """The (d, d) matrix whose groups hold each solve's ``which`` ("P" or "X"), zero between groups."""
    out = np.zeros((d, d))
    for g in solves:
        M = getattr(g, which)
        for idx in g.index:
            out[np.ix_(idx, idx)] = M
    return out
