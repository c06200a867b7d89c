"""Observer design: weights W_h and gains K_i per HDV block, and the stability certificate of the result.

A ``Design`` is never produced without its certificate: the spectral radius of the error dynamics
(I − K D_C)(W⊗A) of every HDV block (DESIGN.md §1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from itsobs_mesh.decomposition import HdvBlock, hdv_blocks
from itsobs_mesh.network import Network
from itsobs_mesh.observer import ObserverParams
from itsobs_mesh.scenario import Scenario


@dataclass(frozen=True)
class Design:
    """Per-HDV weights and per-AV gains with the spectral radius of each HDV block's error dynamics."""

    method: str
    weights: np.ndarray = field(repr=False)  # (N, n, n)
    gains: np.ndarray = field(repr=False)  # (n, N, m, m)
    rho: tuple[float, ...]  # per HDV

    @property
    def spectral_radius(self) -> float:
        return max(self.rho)

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def params(self, scenario: Scenario) -> ObserverParams:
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
        )


def block_spectral_radius(block: HdvBlock, K: np.ndarray) -> float:
    """ρ((I − K D_C)(W_h⊗A_h)) of one HDV block; K is (n, m, m)."""
    return float(np.max(np.abs(np.linalg.eigvals(block.closed_loop(K)))))


def local_kalman_gains(block: HdvBlock) -> np.ndarray:
    """A simple stabilising-in-practice gain: each AV runs the steady-state Kalman gain of the sensors it hears.

    For AV i with heard sensor rows C (stacked over j∈N_i) and noise R, the posterior Kalman gain
    L = P Cᵀ (C P Cᵀ + R)⁻¹ of (A, C, Q, R) is mapped to the observer's innovation form
    K_i Cᵀ (y − C x) = L (y − C x), i.e. K_i = L (C Cᵀ)⁻¹ C.  AVs hearing no sensor get K_i = 0 and
    follow their neighbours.  No stability guarantee: the certificate says whether it worked.
    """
    n, m = block.n, block.m
    K = np.zeros((n, m, m))
    Qr = block.Q + 1e-9 * np.eye(m)
    for i in range(n):
        rows = [j for j in range(n) if block.hears[i, j] and block.alive[j] and block.C[j].shape[0]]
        if not rows or not block.alive[i]:
            continue
        C = np.vstack([block.C[j] for j in rows])
        R = scipy.linalg.block_diag(*[block.R[j] for j in rows])
        try:
            P = scipy.linalg.solve_discrete_are(block.A.T, C.T, Qr, R)
        except (np.linalg.LinAlgError, ValueError):
            continue  # (A, C) not detectable from what AV i hears: it relies on its neighbours
        L = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        K[i] = L @ np.linalg.pinv(C @ C.T) @ C
    return K


def simple_design(scenario: Scenario, weights: np.ndarray | None = None) -> Design:
    """The foundation's design: the scenario's weights (paper setting) and local Kalman gains, certified."""
    blocks = hdv_blocks(scenario, weights)
    n, m, N = blocks[0].n, blocks[0].m, len(blocks)
    gains = np.zeros((n, N, m, m))
    rho = []
    for h, b in enumerate(blocks):
        K = local_kalman_gains(b)
        gains[:, h] = K
        rho.append(block_spectral_radius(b, K))
    W = np.stack([b.W for b in blocks])
    return Design("local-kalman", W, gains, tuple(rho))
