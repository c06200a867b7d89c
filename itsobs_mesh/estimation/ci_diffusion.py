"""The observer for a changing network: covariance-intersection diffusion Kalman filter, one AV's step.

Choice and comparison: docs/decisions/changing-network-observer.md.  Each AV keeps, per HDV, a
Gaussian belief in information form (Ω = P⁻¹, q = Ω x̂).  At step k AV i holds its own posterior of
k−1 and receives, from every neighbour j whose message arrives, j's posterior of k−1 and j's readings
of step k (docs/design.md §1 timing).  Its step uses only that:

1. fuse: Ω̄ = Σ_j π_j Ω_j, q̄ = Σ_j π_j q_j over itself and the neighbours that hold an estimate of
   the HDV, π_j ∝ 1/tr(P_j) (fast covariance intersection).  Any convex weights keep a consistent
   bound whatever the unknown correlations between the beliefs, so the step needs no knowledge of
   the network, its size or who else listens.
2. predict with the scenario's motion model, in information form (so an HDV not yet seen, Ω̄
   singular, is handled by the same formula):  M = A⁻ᵀ Ω̄ A⁻¹, L = M (M + Q⁻¹)⁻¹,
   Ω⁻ = (I − L) M, q⁻ = (I − L) A⁻ᵀ q̄.
3. update with every reading of step k it holds (its own and its neighbours'): Ω = Ω⁻ + Σ Cᵀ R⁻¹ C,
   q = q⁻ + Σ Cᵀ R⁻¹ y.  Those readings' noise is independent of everything fused in 1, so the
   posterior stays consistent.

With no neighbours it is the local Kalman filter; fed every reading it is the centralized one.
An AV *knows* an HDV once it has read it or fused a belief that knows it: from then on its Ω is
positive definite (the initial belief holds only weak zero-mean information on velocity and
acceleration, none on position; prediction with a full-rank Q keeps a definite Ω definite), until
its position standard deviation (per axis, RMS) passes FORGET_SIGMA: then the AV has no estimate of
the HDV any more and its belief goes back to the initial one (a dead-reckoned guess tens of metres
off is no estimate; the readings that would correct it stopped long ago).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:  # the agent of a traffic run imports this module and never scipy (model/motion.py does)
    from itsobs_mesh.model.motion import MotionModel

INITIAL_SIGMA_V = 40.0  # m/s: initial belief on each velocity component (zero mean)
INITIAL_SIGMA_A = 5.0  # m/s²: ... and on each acceleration component
FORGET_SIGMA = 10.0  # m: an estimate whose position σ passes this is dropped


@dataclass(frozen=True)
class FilterModel:
    """What every AV's filter assumes: one HDV's (A, Q) and the measured state indices."""

    A: np.ndarray = field(repr=False)
    Q: np.ndarray = field(repr=False)
    measured: tuple[int, ...]
    A_inv_T: np.ndarray = field(init=False, repr=False)
    Q_inv: np.ndarray = field(init=False, repr=False)
    initial_info: np.ndarray = field(init=False, repr=False)
    identity: np.ndarray = field(init=False, repr=False)
    _measured: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "A_inv_T", np.linalg.inv(self.A).T)
        object.__setattr__(self, "Q_inv", np.linalg.inv(self.Q))
        object.__setattr__(self, "identity", np.eye(self.A.shape[0]))
        object.__setattr__(self, "_measured", list(self.measured))

    @classmethod
    def from_model(cls, model: MotionModel, input_variance: float, measured: tuple[int, ...]) -> "FilterModel":
        Q = model.process_noise(input_variance)
        if np.linalg.matrix_rank(Q) < model.m:
            raise ValueError(
                f"model {model.kind!r} has a rank-deficient process noise; the traffic observers need a "
                "full-rank one (nca, ncv or singer)"
            )
        fm = cls(model.A, Q, tuple(measured))
        diag = np.zeros(model.m)
        for k, label in enumerate(model.labels):
            if label[0] == "v":
                diag[k] = 1.0 / INITIAL_SIGMA_V**2
            elif label[0] == "a":
                diag[k] = 1.0 / INITIAL_SIGMA_A**2
        object.__setattr__(fm, "initial_info", np.diag(diag))
        return fm

    @property
    def m(self) -> int:
        return self.A.shape[0]


@dataclass(frozen=True)
class Belief:
    """An AV's estimate of every HDV (N blocks); ``mean``/``cov`` are NaN where it knows nothing yet."""

    info: np.ndarray = field(repr=False)  # (N, m, m)
    vec: np.ndarray = field(repr=False)  # (N, m)
    known: np.ndarray = field(repr=False)  # (N,) bool: Ω positive definite
    mean: np.ndarray = field(init=False, repr=False)  # (N, m)
    cov: np.ndarray = field(init=False, repr=False)  # (N, m, m)
    trace: np.ndarray = field(init=False, repr=False)  # (N,) tr P (NaN where unknown): the CI weights

    def __post_init__(self) -> None:
        info = 0.5 * (self.info + np.swapaxes(self.info, 1, 2))
        object.__setattr__(self, "info", info)
        known = self.known
        if known.all():  # the common case, without the masked copies
            cov = np.linalg.inv(info)
            mean = np.einsum("hab,hb->ha", cov, self.vec)
        else:
            N, m = self.vec.shape
            cov = np.full((N, m, m), np.nan)
            mean = np.full((N, m), np.nan)
            if known.any():
                cov[known] = np.linalg.inv(info[known])
                mean[known] = np.einsum("hab,hb->ha", cov[known], self.vec[known])
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "trace", np.trace(cov, axis1=1, axis2=2))
        object.__setattr__(self, "mean", mean)

    @classmethod
    def initial(cls, model: FilterModel, N: int) -> "Belief":
        return cls(np.repeat(model.initial_info[None], N, axis=0), np.zeros((N, model.m)), np.zeros(N, dtype=bool))


def fuse(own: Belief, heard: Sequence[Belief]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 1: fast covariance intersection of the beliefs that know each HDV (own if none does).

    Of each belief it reads ``info``, ``vec``, ``known`` and ``trace`` only (a decoded wire message of a
    neighbour, ``codec.BeliefMessage``, carries exactly these).  ``heard`` may also be such arrays of
    every neighbour stacked already (an object with ``stacked`` = (info, vec, known, trace), as
    ``codec.BeliefBatch``): the same numbers, the same result bit for bit, without a copy per neighbour.

    Returns the fused (Ω̄, q̄) and which HDVs some source knows."""
    stacked = getattr(heard, "stacked", None)
    if stacked is not None:
        info, vec, known, tr = (
            np.concatenate([x[None], y]) for x, y in zip((own.info, own.vec, own.known, own.trace), stacked)
        )
    else:
        sources = [own, *heard]
        info = np.array([b.info for b in sources])  # (s, N, m, m)
        vec = np.array([b.vec for b in sources])  # (s, N, m)
        known = np.array([b.known for b in sources])  # (s, N)
        tr = np.array([b.trace for b in sources])
    w = np.where(known, 1.0 / np.where(known, tr, 1.0), 0.0)
    nobody = ~known.any(axis=0)
    w[0, nobody] = 1.0  # an HDV nobody knows yet: keep the AV's own (weak) belief
    w /= w.sum(axis=0, keepdims=True)
    return np.einsum("sh,shab->hab", w, info), np.einsum("sh,sha->ha", w, vec), ~nobody


def predict(model: FilterModel, info: np.ndarray, vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: the information-form prediction (valid for singular Ω̄)."""
    Ait = model.A_inv_T
    M = Ait @ info @ Ait.T  # (N, m, m)
    L = np.swapaxes(np.linalg.solve(M + model.Q_inv, np.swapaxes(M, 1, 2)), 1, 2)  # M (M + Q⁻¹)⁻¹
    I_L = model.identity - L
    return I_L @ M, np.einsum("hab,hb->ha", I_L, vec @ Ait.T)


def add_readings(
    model: FilterModel, info: np.ndarray, vec: np.ndarray, readings: np.ndarray, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3: add readings (r, N, p) with their σ (r, N); NaN readings are absent.

    Returns (Ω, q) and which HDVs had a reading."""
    if readings.size == 0:
        return info, vec, np.zeros(info.shape[0], dtype=bool)
    have = np.isfinite(readings[..., 0])  # (r, N)
    prec = np.where(have, 1.0 / np.where(have, sigma, 1.0) ** 2, 0.0)  # (r, N)
    total = prec.sum(axis=0)  # (N,)
    weighted = (np.where(have[..., None], readings, 0.0) * prec[..., None]).sum(axis=0)  # (N, p)
    idx = model._measured
    info = info.copy()
    vec = vec.copy()
    info[:, idx, idx] += total[:, None]  # the measured indices' diagonal entries
    vec[:, idx] += weighted
    return info, vec, total > 0


def ci_diffusion_step(
    model: FilterModel, own: Belief, heard: Sequence[Belief], readings: np.ndarray, sigma: np.ndarray
) -> Belief:
    """One AV's step: ``own`` and ``heard`` posteriors of k−1, ``readings`` (r, N, p) of step k it holds."""
    info, vec, known = fuse(own, heard) if heard is not None and len(heard) else (own.info, own.vec, own.known)
    info, vec = predict(model, info, vec)
    info, vec, read = add_readings(model, info, vec, readings, sigma)
    b = Belief(info, vec, known | read)
    idx = model._measured
    spread = b.cov[:, idx, idx].mean(axis=1)  # NaN where unknown: never lost
    lost = b.known & (spread > FORGET_SIGMA**2)
    if not lost.any():
        return b
    info, vec = info.copy(), vec.copy()
    info[lost], vec[lost] = model.initial_info, 0.0
    return Belief(info, vec, b.known & ~lost)
