"""The single time-scale distributed observer (paper eqs. 5–6 as corrected in docs/design.md §1): one AV's step.

    prior_i     = Σ_{j∈N_i} w̃_ij A x̂_{j,k-1|k-1}                           (eq. 5)
    posterior_i = prior_i + K_i Σ_{j∈N_i} C_jᵀ (y_{j,k} − C_j prior_i)       (eq. 6)

w̃ are AV i's weights renormalised over the neighbours it actually heard from (docs/design.md §1), so
W stays row-stochastic on the surviving graph.  Weights and gains may differ per HDV (W_h, K_i^h);
the estimate is the stacked vector of all N HDV states.  ``observer_step`` is a pure function, the
equations as written.

:class:`StepPlans` is the same step for one AV folded into one affine map per (who was heard, whose
measurement is used): posterior = M [x̂_j]_j + G [y_l]_l with M = (I − K Σ_l C_lᵀC_l) [w̃_hj A_h]_j and
G = [K C_lᵀ]_l, built once and reused while the heard set and the sensors stay the same (every step
of a fault-free run).  The in-process simulator and the Zenoh agents both step through it, so their
estimates agree exactly; it equals ``observer_step`` to rounding (tests/property/test_step_plans.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """What sensing AV j reports at step k: y = C x + μ, μ ~ N(0, R)."""

    y: np.ndarray
    C: np.ndarray  # p × Nm
    R: np.ndarray  # p × p


@dataclass(frozen=True)
class ObserverParams:
    """Everything an AV needs to run the observer: per-HDV model blocks, weights and gains."""

    av_ids: tuple[str, ...]
    hdv_ids: tuple[str, ...]
    A: np.ndarray = field(repr=False)  # (N, m, m)  per-HDV transition
    W: np.ndarray = field(repr=False)  # (N, n, n)  per-HDV row-stochastic weights (all equal in the paper)
    K: np.ndarray = field(repr=False)  # (n, N, m, m) per-AV, per-HDV gain blocks
    hears: np.ndarray = field(repr=False)  # (n, n) bool: [i, j] when i listens to j (i == j included)
    certificate: float = float("nan")  # spectral radius of the nominal error dynamics, if computed
    # what the design predicts, for the neighbour gate (gate.py): each AV's steady-state error covariance
    # of x̂_{j,k|k} per HDV, and the per-HDV process noise Q; None when not computed
    error_cov: np.ndarray | None = field(default=None, repr=False)  # (n, N, m, m)
    process_noise: np.ndarray | None = field(default=None, repr=False)  # (N, m, m)
    # for the liar detector (liars.py): σ of each component of A(x̂_j − x̂_i) in steady state, [i, j]
    # (the largest over the nominal network and those without one isolable AV), and the isolable AVs
    disagreement_sd: np.ndarray | None = field(default=None, repr=False)  # (n, n, N·m)
    isolable: np.ndarray | None = field(default=None, repr=False)  # (n,) bool
    # the detector's forecast of the error covariance (liars.DisagreementForecast): the design's error
    # dynamics on any network (design.liar_yardstick.ErrorDynamics), the step-0 second moment per HDV, and
    # the steps nobody is judged after an AV rejoins
    error_dynamics: object | None = field(default=None, repr=False, compare=False)
    initial_cov: tuple | None = field(default=None, repr=False, compare=False)
    rejoin_steps: int = 0
    truth_moment: np.ndarray | None = field(default=None, repr=False, compare=False)  # (N, m, m) E[x_0 x_0ᵀ]

    @property
    def n(self) -> int:
        return len(self.av_ids)

    @property
    def N(self) -> int:
        return len(self.hdv_ids)

    @property
    def m(self) -> int:
        return self.A.shape[1]

    @property
    def dim(self) -> int:
        return self.N * self.m


@dataclass(frozen=True)
class StepResult:
    prior: np.ndarray
    posterior: np.ndarray
    heard: tuple[int, ...]  # AV indices whose estimate entered the prior (i itself included if present)
    measured: tuple[int, ...]  # AV indices whose measurement entered the update
    weights: np.ndarray = field(repr=False)  # (N, len(heard)) renormalised weights used


def neighbours(params: ObserverParams, i: int) -> tuple[int, ...]:
    """In-neighbours of AV i in the nominal network (excluding i)."""
    return tuple(int(j) for j in np.flatnonzero(params.hears[i]) if j != i)


def renormalised_weights(params: ObserverParams, i: int, usable: tuple[int, ...]) -> np.ndarray:
    """(N, len(usable)): AV i's weights over the AVs it heard, renormalised to sum 1 per HDV."""
    if not usable:
        raise ValueError(f"AV {params.av_ids[i]} has no estimate to predict from (not even its own)")
    w = params.W[:, i, list(usable)]  # (N, k)
    s = w.sum(axis=1, keepdims=True)
    # an HDV whose every surviving weight is zero (only possible with designed zero weights) falls back
    # to the plain average of what was heard
    return np.where(s > 0, w / np.where(s > 0, s, 1.0), 1.0 / len(usable))


def predict(
    params: ObserverParams, i: int, estimates: Mapping[int, np.ndarray]
) -> tuple[np.ndarray, tuple[int, ...], np.ndarray]:
    """Eq. 5 over the estimates available (keys: AV indices, i itself normally among them)."""
    N, m = params.N, params.m
    usable = tuple(sorted(j for j in estimates if params.hears[i, j]))
    w = renormalised_weights(params, i, usable)
    X = np.stack([np.asarray(estimates[j], dtype=float).reshape(N, m) for j in usable])  # (k, N, m)
    mixed = np.einsum("hk,khm->hm", w, X)
    prior = np.einsum("hab,hb->ha", params.A, mixed).reshape(N * m)
    return prior, usable, w


def update(
    params: ObserverParams, i: int, prior: np.ndarray, measurements: Mapping[int, Measurement]
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Eq. 6 with the measurements of AV i and its in-neighbours (others are ignored)."""
    N, m = params.N, params.m
    allowed = set(neighbours(params, i)) | {i}
    used = tuple(sorted(j for j in measurements if j in allowed))
    if not used:
        return prior.copy(), used
    g = np.zeros(N * m)
    for j in used:
        meas = measurements[j]
        g += meas.C.T @ (meas.y - meas.C @ prior)
    post = prior + np.einsum("hab,hb->ha", params.K[i], g.reshape(N, m)).reshape(N * m)
    return post, used


def observer_step(
    params: ObserverParams,
    i: int,
    estimates: Mapping[int, np.ndarray],
    measurements: Mapping[int, Measurement],
) -> StepResult:
    """One step of AV i: ``estimates`` are posteriors of step k−1 (own and heard), ``measurements`` of step k."""
    prior, heard, w = predict(params, i, estimates)
    post, measured = update(params, i, prior, measurements)
    return StepResult(prior, post, heard, measured, w)


def block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """(N, m, m) blocks -> the (Nm, Nm) block-diagonal matrix."""
    N, m, _ = blocks.shape
    out = np.zeros((N * m, N * m))
    for h in range(N):
        out[h * m : (h + 1) * m, h * m : (h + 1) * m] = blocks[h]
    return out


@dataclass(frozen=True)
class _Plan:
    heard: tuple[int, ...]
    measured: tuple[int, ...]
    matrices: tuple[np.ndarray, ...]  # the C of each measured AV (identity-checked: a plan is for those sensors)
    weights: np.ndarray  # (N, len(heard))
    P: np.ndarray  # (Nm, len(heard)·Nm): the prior as one map of the stacked estimates
    M: np.ndarray  # (Nm, len(heard)·Nm): the posterior's map of the stacked estimates
    G: np.ndarray  # (Nm, Σ p_l): the posterior's map of the stacked measurements


class StepPlans:
    """AV i's observer step (eqs. 5–6) with the affine map of each (heard, measured) case cached."""

    MAX_PLANS = 64  # fault states come and go: keep the cache small

    def __init__(self, params: ObserverParams, i: int):
        self.params = params
        self.i = i
        self._K = block_diagonal(params.K[i])
        self._A = block_diagonal(params.A)
        self._allowed = frozenset(neighbours(params, i)) | {i}
        self._plans: dict[tuple, _Plan] = {}

    def _plan(self, usable: tuple[int, ...], used: tuple[int, ...], measurements: Mapping[int, Measurement]) -> _Plan:
        key = (usable, used)
        plan = self._plans.get(key)
        if plan is not None and all(c is measurements[j].C for c, j in zip(plan.matrices, used)):
            return plan
        p, dim = self.params, self.params.dim
        w = renormalised_weights(p, self.i, usable)
        # P's block t is blockdiag(A)·diag(w[:, t] per state), so F·P is (F·blockdiag(A)) scaled column-wise:
        # one (dim, dim) product per case, not one per heard AV.  A case not seen lately (messages missed at
        # random) then costs a fraction of what it did (docs/decisions/traffic-runtime.md)
        scale = np.repeat(w.T, p.m, axis=1)  # (len(usable), dim): w[h, t] on HDV h's states
        Cs = [measurements[j].C for j in used]
        FA = self._A
        if Cs:
            FA = FA - self._K @ (sum(C.T @ C for C in Cs) @ self._A)
        P = (self._A[:, None, :] * scale[None]).reshape(dim, -1)
        M = (FA[:, None, :] * scale[None]).reshape(dim, -1)
        G = np.hstack([self._K @ C.T for C in Cs]) if Cs else np.zeros((dim, 0))
        plan = _Plan(usable, used, tuple(Cs), w, P, M, G)
        if len(self._plans) >= self.MAX_PLANS:
            self._plans.clear()
        self._plans[key] = plan
        return plan

    def step(self, estimates: Mapping[int, np.ndarray], measurements: Mapping[int, Measurement]) -> StepResult:
        """``observer_step(params, i, estimates, measurements)``, to rounding."""
        plan, X, post = self._posterior(estimates, measurements)
        return StepResult(plan.P @ X, post, plan.heard, plan.measured, plan.weights)

    def posterior(self, estimates: Mapping[int, np.ndarray], measurements: Mapping[int, Measurement]) -> np.ndarray:
        """Only x̂_{i,k|k} of :meth:`step` (what the simulator and the agents use: no prior computed)."""
        return self._posterior(estimates, measurements)[2]

    def _posterior(self, estimates: Mapping[int, np.ndarray], measurements: Mapping[int, Measurement]):
        hears = self.params.hears[self.i]
        usable = tuple(sorted(j for j in estimates if hears[j]))
        used = tuple(sorted(j for j in measurements if j in self._allowed))
        plan = self._plan(usable, used, measurements)
        X = np.concatenate([estimates[j] for j in usable])
        post = plan.M @ X
        if used:
            post += plan.G @ np.concatenate([measurements[j].y for j in used])
        return plan, X, post
