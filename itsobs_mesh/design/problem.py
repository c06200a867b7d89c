"""The design cost and its exact gradient, and the optimisation problem over gains (and softmax weights).

The cost is Σ_i ω_i tr(P_ii) (ω_i: 1 / (AV i's information-delay bound · n), so the mean MSE/bound
ratio), with P the steady-state covariance of the error dynamics (``covariance``); its gradient comes
from two Lyapunov equations (P, and the adjoint Y = ΦᵀYΦ + Ω; ∂J/∂Φ = 2YΦP, ∂J/∂Σ = Y).  A point is
accepted only if Y ≻ 0 (Cholesky), which proves ρ(Φ) < 1: outside the stable set the cost is +inf.
"""

from __future__ import annotations

import numpy as np

from itsobs_mesh.design.lyapunov import dlyap_pair
from itsobs_mesh.design.subproblems import MIN_WEIGHT, Case, Sub, SubCase, sub_case


def evaluate(F, Q, sc: SubCase, K: np.ndarray, W: np.ndarray, gamma: float, grad: bool):
    """Cost Σ_i ω_i tr(P_ii) and its gradients w.r.t. K (na, r, r) and W (na, na); None if unstable."""
    na, r = K.shape[0], F.shape[0]
    I = np.eye(r)
    G = I[None] - K @ sc.D
    GF = G @ (gamma * F)
    Phi4 = W[:, None, :, None] * GF[:, :, None, :]
    Phi = Phi4.reshape(na * r, na * r)
    GQ = G @ Q
    d = na * r
    # (einsums of the (na, r, na, r) blocks written as matrix products: one BLAS call each)
    S4 = (GQ.reshape(d, r) @ G.reshape(d, r).T).reshape(na, r, na, r)  # G_i Q G_lᵀ
    T = np.matmul(K, sc.Rt.reshape(na, r, d))  # K_i Rt_i: (na, r, na·r)
    TK = np.matmul(T.reshape(na, r, na, r).transpose(2, 0, 1, 3).reshape(na, d, r), K.transpose(0, 2, 1))
    S4 = S4 + TK.reshape(na, na, r, r).transpose(1, 2, 0, 3)  # + K_i Rt_il K_lᵀ
    Sigma = S4.reshape(d, d)
    Sigma = 0.5 * (Sigma + Sigma.T)
    diag = np.arange(na)
    Sigma.reshape(na, r, na, r)[diag, :, diag, :] += sc.perturb  # I ⊗ perturbation; constant: gradients unchanged
    Om = np.kron(np.diag(sc.omega), I)
    try:
        P, Y = dlyap_pair(Phi, Sigma, Om)
        Y = 0.5 * (Y + Y.T)
        P = 0.5 * (P + P.T)
        if not (np.all(np.isfinite(Y)) and np.all(np.isfinite(P))):
            return None
        np.linalg.cholesky(Y)  # Y ≻ 0 with Ω ≻ 0 proves ρ(Φ) < 1
    except (np.linalg.LinAlgError, ValueError):
        return None
    J = float(np.sum(Y * Sigma))  # tr(ΩP) = tr(YΣ)
    if not np.isfinite(J) or J < 0:
        return None
    if not grad:
        return J, None, None
    gPhi = 2.0 * Y @ Phi @ P
    gPhi4 = gPhi.reshape(na, r, na, r)
    # ∂J/∂G_i: through Φ (Φ_ij = W_ij G_i γF) and through Σ (G_i Q G_lᵀ)
    gG = (gPhi4 * W[:, None, :, None]).sum(axis=2) @ (gamma * F).T
    gG += 2.0 * (Y @ G.reshape(d, r)).reshape(na, r, r) @ Q
    gK = -gG @ np.transpose(sc.D, (0, 2, 1))
    YK = np.matmul(Y.reshape(d, na, r).transpose(1, 0, 2), K)  # (l, i·a, c): Σ_b Y_{ia,lb} K_{l,bc}
    YK = YK.transpose(1, 0, 2).reshape(na, r, d)  # (i, a, l·c)
    gK += 2.0 * np.matmul(YK, sc.Rt.reshape(d, na, r).transpose(1, 0, 2))  # Σ_lc YK_{ia,lc} Rt_{lc,id}
    gW = (gPhi4 * GF[:, :, None, :]).sum(axis=(1, 3))
    return J, gK, gW


def rho_sub(F, sc: SubCase, K, W, gamma=1.0) -> float:
    na, r = K.shape[0], F.shape[0]
    G = np.eye(r)[None] - K @ sc.D
    GF = G @ (gamma * F)
    Phi = (W[:, None, :, None] * GF[:, :, None, :]).reshape(na * r, na * r)
    return float(np.max(np.abs(np.linalg.eigvals(Phi))))


class Problem:
    """Sub-problems sharing parameters: per-sub gains, and (unless weights are fixed) one softmax W."""

    def __init__(self, subs: list[Sub], cases: list[Case], adj: np.ndarray, free_weights: bool):
        self.subs = subs
        self.cases = cases
        self.free = free_weights
        self.adj = adj.astype(bool)
        self.supp = np.argwhere(self.adj)  # (k, 2)
        self.sc = [[sub_case(s, c) for c in cases] for s in subs]
        self.sizes = [[b.shape[1] for b in s.basis] for s in subs]
        self.offsets = []
        off = 0
        for s, qs in zip(subs, self.sizes):
            o = []
            for q in qs:
                o.append(off)
                off += s.r * q
            self.offsets.append(o)
        self.n_gain = off
        self.n = adj.shape[0]
        self.dim = off + (len(self.supp) if free_weights else 0)
        self._check_order: list[tuple[int, int]] = [(u, c) for c in range(len(cases)) for u in range(len(subs))]

    # -- packing
    def gains(self, x: np.ndarray) -> list[np.ndarray]:
        out = []
        for s, qs, os in zip(self.subs, self.sizes, self.offsets):
            K = np.zeros((self.n, s.r, s.r))
            for i, (q, o) in enumerate(zip(qs, os)):
                if q:
                    L = x[o : o + s.r * q].reshape(s.r, q)
                    K[i] = (s.scale[:, None] * L) @ s.basis[i].T
            out.append(K)
        return out

    def pack_gains(self, Ks: list[np.ndarray]) -> np.ndarray:
        x = np.zeros(self.n_gain)
        for s, qs, os, K in zip(self.subs, self.sizes, self.offsets, Ks):
            for i, (q, o) in enumerate(zip(qs, os)):
                if q:
                    x[o : o + s.r * q] = ((K[i] @ s.basis[i]) / s.scale[:, None]).ravel()
        return x

    def logits(self, x: np.ndarray) -> np.ndarray:
        Th = np.full((self.n, self.n), -np.inf)
        Th[self.supp[:, 0], self.supp[:, 1]] = x[self.n_gain :]
        return Th

    @staticmethod
    def softmax(Th: np.ndarray, mask: np.ndarray) -> np.ndarray:
        T = np.where(mask, Th, -np.inf)
        mx = np.max(T, axis=1, keepdims=True)
        mx = np.where(np.isfinite(mx), mx, 0.0)
        E = np.where(mask, np.exp(T - mx), 0.0)
        s = E.sum(axis=1, keepdims=True)
        return E / np.where(s > 0, s, 1.0)

    def floor(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row: the weight floor ε_i and the number k_i of links (self included) it applies to."""
        k = self.adj.sum(axis=1).astype(float)
        return np.minimum(MIN_WEIGHT, 0.5 / k), k

    def weights(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal W = ε + (1 − kε) softmax(θ) on the links (row-stochastic, every link ≥ ε), and softmax(θ)."""
        S = self.softmax(self.logits(x), self.adj)
        eps, k = self.floor()
        return np.where(self.adj, eps[:, None] + (1.0 - k * eps)[:, None] * S, 0.0), S

    def case_weights(self, x: np.ndarray, u: int, c: int) -> np.ndarray:
        """The weights the surviving AVs of case c use: the nominal W renormalised on what they still hear."""
        sc = self.sc[u][c]
        if not self.free:
            return sc.W
        Wn = self.weights(x)[0][np.ix_(sc.a, sc.a)]
        Wc = np.where(sc.support, Wn, 0.0)
        return Wc / Wc.sum(axis=1, keepdims=True)

    # -- cost
    def fun(self, x: np.ndarray, gamma: float = 1.0, grad: bool = True):
        Ks = self.gains(x)
        J = 0.0
        g = np.zeros(self.dim) if grad else None
        gWn = np.zeros((self.n, self.n))
        for u, s in enumerate(self.subs):
            gK_full = np.zeros((self.n, s.r, s.r))
            for c, case in enumerate(self.cases):
                sc = self.sc[u][c]
                W = self.case_weights(x, u, c)
                res = evaluate(s.F, s.Q, sc, Ks[u][sc.a], W, gamma, grad)
                if res is None:
                    return (np.inf, None) if grad else np.inf
                w = s.mult * case.weight
                if case.barrier:
                    J += w * np.log(res[0])
                    w = w / res[0]
                else:
                    J += w * res[0]
                if grad:
                    gK_full[sc.a] += w * res[1]
                    if self.free:
                        # through the renormalisation W_c = W|_kept / s (s: kept row sums of nominal W)
                        gW = w * res[2]
                        Wn = self.weights(x)[0][np.ix_(sc.a, sc.a)]
                        srow = np.where(sc.support, Wn, 0.0).sum(axis=1, keepdims=True)
                        inner = np.sum(W * gW, axis=1, keepdims=True)
                        gWn[np.ix_(sc.a, sc.a)] += np.where(sc.support, (gW - inner) / srow, 0.0)
            if grad:
                for i, (q, o) in enumerate(zip(self.sizes[u], self.offsets[u])):
                    if q:
                        g[o : o + s.r * q] = (s.scale[:, None] * (gK_full[i] @ s.basis[i])).ravel()
        if not grad:
            return J
        if self.free:
            _, S = self.weights(x)
            eps, k = self.floor()
            inner = np.sum(S * gWn, axis=1, keepdims=True)
            gTh = (1.0 - k * eps)[:, None] * S * (gWn - inner)
            g[self.n_gain :] = gTh[self.supp[:, 0], self.supp[:, 1]]
        return J, g

    def rho(self, x: np.ndarray, gamma: float = 1.0, cases: list[int] | None = None) -> float:
        Ks = self.gains(x)
        out = 0.0
        for u, s in enumerate(self.subs):
            for c in range(len(self.cases)) if cases is None else cases:
                sc = self.sc[u][c]
                out = max(out, rho_sub(s.F, sc, Ks[u][sc.a], self.case_weights(x, u, c), gamma))
        return out

    def all_stable(self, x: np.ndarray) -> bool:
        """ρ < 1 on every case; stops at the first unstable one (tried first next time)."""
        Ks = self.gains(x)
        order = self._check_order
        for pos, (u, c) in enumerate(order):
            sc = self.sc[u][c]
            if rho_sub(self.subs[u].F, sc, Ks[u][sc.a], self.case_weights(x, u, c)) >= 1.0:
                self._check_order = [order[pos]] + order[:pos] + order[pos + 1 :]
                return False
        return True

    def case_rhos(self, x: np.ndarray) -> np.ndarray:
        """ρ on each case (the largest over the subs)."""
        Ks = self.gains(x)
        out = np.zeros(len(self.cases))
        for u, s in enumerate(self.subs):
            for c in range(len(self.cases)):
                sc = self.sc[u][c]
                out[c] = max(out[c], rho_sub(s.F, sc, Ks[u][sc.a], self.case_weights(x, u, c)))
        return out

    def blend_uniform(self, x: np.ndarray, b: float) -> np.ndarray:
        """x with its weights replaced by (1 − b) W + b U (U uniform on the links)."""
        if not self.free or b == 0.0:
            return x
        Wn, _ = self.weights(x)
        U = self.adj / self.adj.sum(axis=1, keepdims=True)
        Wb = (1 - b) * Wn + b * U
        eps, k = self.floor()
        S = (Wb - eps[:, None]) / (1.0 - k * eps)[:, None]
        out = x.copy()
        out[self.n_gain :] = np.log(np.maximum(S[self.supp[:, 0], self.supp[:, 1]], 1e-300))
        return out

    def total_weight(self) -> float:
        return sum(s.mult for s in self.subs) * sum(c.weight for c in self.cases if not c.barrier)
