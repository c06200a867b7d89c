"""The minimiser of the design: L-BFGS with a backtracking line search that never leaves the stable set,
and the discount homotopy that finds a first stabilising point.

Why the L-BFGS is hand-written and not ``scipy.optimize.minimize(method="L-BFGS-B")``: the cost is
+inf outside the set of stabilising gains (``problem``), and the design starts on that set's edge
(local Kalman gains, a delay-line tree).  Backtracking from an infeasible trial point is the whole
line search here; scipy's L-BFGS-B (a Moré–Thuente search on a cubic model) needs finite values and
gradients at its trial points, and measured against this one it ends earlier with a worse cost
(docs/decisions/design-lbfgs.md, with the command).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from itsobs_mesh.design.problem import Problem


def lbfgs(
    fun,
    x0: np.ndarray,
    maxiter: int,
    ftol: float = 1e-10,
    memory: int = 12,
    stall: tuple[int, float] | None = None,
):
    """L-BFGS with Armijo backtracking; ``fun`` returns (inf, None) outside the feasible (stable) set.

    Stops after ``maxiter`` iterations, after three in a row that each improve f by less than ``ftol``
    (relative), or, with ``stall = (w, tol)``, once the last w iterations together improved it by less than
    tol (relative): a slow crawl whose remaining gain is not worth its Lyapunov solves.
    """
    x = x0.copy()
    f, g = fun(x)
    if not np.isfinite(f):
        return x, f, 0
    history = [f]
    Ss: list[np.ndarray] = []
    Ys: list[np.ndarray] = []
    small = 0
    it = 0
    for it in range(1, maxiter + 1):
        q = g.copy()
        alphas = []
        for s, y in zip(reversed(Ss), reversed(Ys)):
            a = (s @ q) / (y @ s)
            alphas.append(a)
            q -= a * y
        if Ss:
            q *= (Ss[-1] @ Ys[-1]) / (Ys[-1] @ Ys[-1])
        else:
            q *= 1.0 / max(np.linalg.norm(g), 1e-300) * min(1.0, 0.1 * max(1.0, np.linalg.norm(x)))
        for (s, y), a in zip(zip(Ss, Ys), reversed(alphas)):
            b = (y @ q) / (y @ s)
            q += (a - b) * s
        d = -q
        slope = g @ d
        if not slope < 0:
            Ss.clear()
            Ys.clear()
            d = -g / max(np.linalg.norm(g), 1e-300)
            slope = g @ d
        t = 1.0
        while True:
            xn = x + t * d
            fn, gn = fun(xn)
            if np.isfinite(fn) and fn <= f + 1e-4 * t * slope:
                break
            t *= 0.5
            if t < 1e-14:
                return x, f, it
        s, y = xn - x, gn - g
        if s @ y > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            Ss.append(s)
            Ys.append(y)
            if len(Ss) > memory:
                Ss.pop(0)
                Ys.pop(0)
        rel = (f - fn) / max(abs(f), 1e-300)
        x, f, g = xn, fn, gn
        small = small + 1 if rel < ftol else 0
        if small >= 3 or np.linalg.norm(g, np.inf) < 1e-12:
            break
        if stall is not None:
            history.append(f)
            w, tol = stall
            if len(history) > w and history[-1 - w] - f < tol * max(abs(f), 1e-300):
                break
    return x, f, it


@dataclass(frozen=True)
class Solve:
    x: np.ndarray
    J: float
    rho: float
    stable: bool
    reason: str = ""
    iterations: int = 0


def solve(
    prob: Problem,
    x0: np.ndarray,
    maxiter: int,
    stage_iter: int = 40,
    max_stages: int = 200,
    ftol: float = 1e-10,
    stall: tuple[int, float] | None = None,
) -> Solve:
    """Discount homotopy to a stabilising point (if x0 is not), then L-BFGS on the true cost (``stall``: its
    window stop, ``lbfgs``).

    Stage: minimise the cost of the discounted dynamics γΦ (stable at the start of the stage), then raise
    γ so that the stability slack 1 − γρ(Φ) halves — γ grows at every stage while ρ(γΦ) < 1 holds.
    """
    x = x0.copy()
    rho = prob.rho(x)
    total = 0
    if rho >= 1.0:
        gamma = 0.99 / rho
        for _ in range(max_stages):
            x, _, it = lbfgs(lambda z: prob.fun(z, gamma), x, stage_iter, ftol)
            total += it
            rho = prob.rho(x)
            if rho < 1.0:
                break
            new = min(1.0, (1.0 + gamma * rho) / (2.0 * rho))
            if new - gamma < 1e-6:
                return Solve(
                    x,
                    np.inf,
                    rho,
                    False,
                    f"discount homotopy stalled at γ = {gamma:.5f}: the best block-diagonal gain found "
                    f"leaves ρ = {rho:.5f} ≥ 1 (stabilising structured gains may not exist for these "
                    "weights; designed weights (--weights designed or per-hdv) usually help)",
                    total,
                )
            gamma = new
        else:
            return Solve(
                x,
                np.inf,
                rho,
                False,
                f"discount homotopy did not reach γ = 1 in {max_stages} stages (ρ = {rho:.5f} ≥ 1)",
                total,
            )
    x, J, it = lbfgs(prob.fun, x, maxiter, ftol, stall=stall)
    total += it
    rho = prob.rho(x)
    return Solve(x, J, rho, bool(np.isfinite(J) and rho < 1.0), "", total)
