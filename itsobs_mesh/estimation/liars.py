"""Isolating a lying neighbour: model-propagated consistency of neighbours' estimates (docs/design.md §10).

The neighbour gate (``gate.py``) judges a neighbour's estimate by the sensor readings AV i holds, so a
lie about what those readings do not measure (a velocity, an HDV nobody near i senses) passes it.  This
module judges what every estimate says, against what the design predicts for it.

The test.  At step k AV i holds its own x̂_{i,k-1} and neighbour j's x̂_{j,k-1}.  Propagated by the
model, both predict the HDVs' state of step k; in an honest run their difference

    δ_ij = A (x̂_{j,k-1} − x̂_{i,k-1}) = A (e_j − e_i)

has, per HDV, the covariance A (P_jj + P_ii − P_ij − P_ji) Aᵀ of the joint error covariance P_{k-1}
(cross terms included).  Its standard deviation σ_ij,c per component is the larger of

* the *forecast* (:class:`DisagreementForecast`): P_k = Φ_k P_{k-1} Φ_kᵀ + Σ_k, the time-varying
  Lyapunov recursion of the error covariance from the stated prior at step 0 (every AV starts from the
  same x̂_0, so P_0 = 11ᵀ⊗S₀), with Φ_k, Σ_k the design's error dynamics on the network of step k (the
  faults in force and the deliveries of that step, ``design.liar_yardstick.ErrorDynamics``); so the
  initial transient and the transient after a fault are judged with the covariance they are predicted
  to have, and a steady state is reached by the recursion itself (it stops iterating once it has);
* the *floor* ``sigma`` (``ObserverParams.disagreement_sd``, ``design.liar_yardstick``): the largest
  steady state over the nominal network and every network without one AV whose loss the design survives
  (``ObserverParams.isolable``), so that an isolation by the liar's neighbours — itself such a loss, which
  the other AVs' forecast does not know of — does not push honest pairs past it.

At the first step where some component has |δ_ij,c| > G σ_ij,c, G = ``LIAR_SIGMAS``, j is *isolated* if
it is isolable: AV i no longer uses anything j sends — neither its estimate nor the reading it carries —
for the rest of its life (:meth:`LiarDetector.restart` forgets): to AV i the liar is a failed in-link,
which the weights are renormalised over (``observer.StepPlans``) exactly as for a link down.  A
neighbour whose loss the design does not survive is *suspected* instead: named, still used (dropping it
would leave some honest error without a steady state).

A restarted AV starts from its neighbours' estimates: at that step its row of Φ mixes only what it
heard (``ErrorDynamics.of``'s ``restarted``), so the recursion carries it.  A resumed AV brings a stale
estimate: its block of P gets the HDVs' displacement over the pause (:meth:`DisagreementForecast._resume`),
but the neighbour gate drops that estimate at some receivers and not at others (measured on platoon-16:
five of six dropped it, the sixth then disagreed with them by 300 σ), which Φ does not model; so after a
resume the forecast judges nothing for ``rejoin`` steps (``design.liar_yardstick.rejoin_steps``: until the
design's slowest mode has shrunk an amplitude 10⁸-fold), the recursion going on meanwhile.

Why immediate, not over a window: a lie that is used once is averaged into AV i's estimate and then
into everyone's, and the contaminated honest AVs then disagree with their other neighbours too.  A
lie that crosses the threshold is dropped at the step it first does, by every neighbour of the liar at
once (all of them hold it), before anyone used it.  A lie that stays below G σ (a slow drift early on)
is averaged in; its effect on the honest AVs is bounded by that of a bias of G σ_ij (the drift is
isolated the step it crosses it).

False alarms.  For a Gaussian δ, P(|δ_c| > G σ_c) = erfc(G/√2): 1.5e-23 per component at G = 10, so
even highway-32 (a few thousand components per AV-step) stays many orders below the gate's stated
1e-6 per AV-step (``gate.FALSE_ALARM_RATE``).  A deterministic error (the zero prior's: x̂_0 = 0) is
carried as its second moment, which bounds it.  ``peak`` says how near an honest run came
(docs/decisions/liars.md).

Attacker model (docs/decisions/liars.md): any number of AVs may send any well-formed estimate on
their own key (the codec rejects the malformed); each honest AV judges its in-neighbours only and stops
judging after its first verdict (one liar per neighbourhood).  What a liar cannot hide is a lie larger
than G σ in one component, from step 1 on; what is not caught: lies in its readings (y and R are its own
claim; the gate's limit too), lies kept below G σ, lies within ``rejoin`` steps of a resume.  The honest
AVs stay on a stable observer when the isolated set is a failure the design tolerates (one AV for a
fault-tolerant design).

State, per AV (plain arrays, so a batched engine can mirror it):

* ``isolated_at`` — (n,) int64: the detector's step count at which AV j was isolated, −1 if not;
* ``peak`` — float: the largest max_c |δ_ij,c| / (G σ_ij,c) seen over the neighbours not isolated;
* ``calls`` — int: the steps seen so far (the clock of ``isolated_at``);
* ``suspended`` — bool: judging stopped for good once this AV isolated or suspected someone (without
  the liar the network is no longer the one the forecast follows: measured, fig1's honest AVs then
  isolated each other).

``sigma`` — (n, N·m) the floor of row i — is the design's and never changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

ROUNDING_TOL = 1e-6  # |δ_c| within this × (1 + |A x̂_i|_c) beyond G σ_c is rounding (σ_c ≈ 0: a state the design fixes)
LIAR_SIGMAS = 10.0  # G: P(|δ_c| > 10 σ_c) = 1.5e-23 per component of a Gaussian δ (module docstring)


def disagreement_sd(
    A: np.ndarray, joint_cov: tuple[np.ndarray, ...] | list[np.ndarray], n: int, alive: np.ndarray | None = None
) -> np.ndarray:
    """(n, n, N·m): the steady-state standard deviation of each component of A(x̂_j − x̂_i), [i, j, :].

    ``A`` (N, m, m) the per-HDV transition; ``joint_cov`` per HDV the joint error covariance of the AVs
    ``alive`` (their indices, in the covariance's order; default all n) — ``design.steady_state``'s
    ``covariance``.  Pairs with a dead AV, and the diagonal, are 0; a non-finite covariance gives inf."""
    N, m = A.shape[0], A.shape[1]
    alive = np.arange(n) if alive is None else np.asarray(alive)
    a = len(alive)
    out = np.zeros((n, n, N * m))
    for h in range(N):
        P = np.asarray(joint_cov[h])
        if not np.all(np.isfinite(P)):
            out[np.ix_(alive, alive)] = np.inf
            continue
        Ah = A[h]
        # δ = A (e_j − e_i): its covariance A (P_jj + P_ii − P_ij − P_ji) Aᵀ, for every pair at once
        blocks = P.reshape(a, m, a, m).transpose(0, 2, 1, 3)  # [r, s] = P_rs (m, m)
        Pii = blocks[np.arange(a), np.arange(a)]  # (a, m, m)
        S = Pii[:, None] + Pii[None, :] - blocks - blocks.transpose(1, 0, 3, 2)
        var = np.clip(np.sum((Ah @ S) * Ah, axis=-1), 0.0, None)  # the diagonal of A S Aᵀ per pair
        out[np.ix_(alive, alive, np.arange(h * m, (h + 1) * m))] = np.sqrt(var)
    out[np.arange(n), np.arange(n)] = 0.0
    return out


@dataclass
class LiarDetector:
    """AV ``me``'s verdict on its neighbours' estimates: who is isolated, from which of its steps.

    Parameters
    ----------
    me : int
        The AV's index.
    A : numpy.ndarray
        (N, m, m) per-HDV transition.
    sigma : numpy.ndarray
        (n, N·m): σ of A(x̂_j − x̂_me) per component for each j (row ``me`` of
        ``ObserverParams.disagreement_sd``).
    sigmas : float
        G, the threshold in units of σ.
    isolable : numpy.ndarray or None
        (n,) bool: the AVs whose loss the design survives (``ObserverParams.isolable``); a neighbour
        that crosses the threshold but is not isolable is *suspected* (named, still used: without it
        some honest error has no steady state).  None: all isolable.
    """

    me: int
    A: np.ndarray = field(repr=False)
    sigma: np.ndarray = field(repr=False)
    sigmas: float = LIAR_SIGMAS
    isolable: np.ndarray | None = field(default=None, repr=False)
    suspended: bool = False
    isolated_at: np.ndarray = field(init=False, repr=False)
    suspected_at: np.ndarray = field(init=False, repr=False)
    peak: float = 0.0
    calls: int = 0

    def __post_init__(self) -> None:
        self.isolated_at = np.full(self.sigma.shape[0], -1, dtype=np.int64)
        self.suspected_at = np.full(self.sigma.shape[0], -1, dtype=np.int64)
        if self.isolable is None:
            self.isolable = np.ones(self.sigma.shape[0], dtype=bool)

    def restart(self) -> None:
        """Forget every verdict (a new process)."""
        self.isolated_at[:] = -1
        self.suspected_at[:] = -1
        self.peak = 0.0
        self.calls = 0
        self.suspended = False

    def isolated(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self.isolated_at >= 0))

    def suspected(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self.suspected_at >= 0))

    def judge(
        self,
        own: np.ndarray,
        heard: Mapping[int, np.ndarray],
        forecast: np.ndarray | None | bool = True,
        survives=None,
    ) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Judge this step's ``heard`` = {j: x̂_{j,k-1}} against ``own`` = x̂_{me,k-1}; returns the
        neighbours isolated and those newly suspected at this step (neither is judged again).
        ``forecast``: (n, N·m) the forecast σ of row ``me`` for this step (the threshold is the larger of
        it and the floor ``sigma``), None while the forecast waits out a rejoin (nothing is judged), True:
        the floor alone.  ``survives(j)``: whether the design survives losing j on the network of this step
        (``DisagreementForecast.survives``; after a fault it may not); None: ``isolable``."""
        self.calls += 1
        js = [j for j in heard if j != self.me and self.isolated_at[j] < 0 and self.suspected_at[j] < 0]
        if not js or self.suspended or forecast is None:
            return (), ()
        N, m = self.A.shape[0], self.A.shape[1]
        D = np.array([heard[j] for j in js]) - own  # (J, N·m)
        delta = np.einsum("hab,jhb->jha", self.A, D.reshape(len(js), N, m)).reshape(len(js), -1)
        sd = self.sigma[js] if forecast is True else np.maximum(self.sigma[js], np.asarray(forecast)[js])
        # rounding is no lie: a component the design predicts (nearly) exactly gets a relative tolerance
        own_pred = np.einsum("hab,hb->ha", self.A, own.reshape(N, m)).reshape(-1)
        q = np.abs(delta) / (self.sigmas * sd + ROUNDING_TOL * (1.0 + np.abs(own_pred)))  # > 1: outside
        worst = q.max(axis=1)
        out = [j for j, w in zip(js, worst) if not w <= 1.0]  # (NaN is outside too)
        ok = {j: (self.isolable[j] if survives is None else survives(j)) for j in out}
        new = tuple(j for j in out if ok[j])
        sus = tuple(j for j in out if not ok[j])
        self.isolated_at[list(new)] = self.calls
        self.suspected_at[list(sus)] = self.calls
        if out:  # one liar per neighbourhood; a kept liar's lie is averaged in (module docstring)
            self.suspended = True
        honest = worst[[w <= 1.0 for w in worst]]
        if honest.size and float(honest.max()) > self.peak:
            self.peak = float(honest.max())
        return new, sus


Topology = tuple[frozenset, frozenset, frozenset]  # (silent AVs, blocked arcs among the others, AVs restarted)
NOMINAL: Topology = (frozenset(), frozenset(), frozenset())
CONVERGED_TOL = 1e-12  # the recursion stops iterating once a step changes P by less than this, relatively


def step_topology(
    state, silent: frozenset, arcs, step: int, seed: int, deadline_ms: float, restarted: frozenset = frozenset()
) -> Topology:
    """The network of one step as the forecast needs it: the ``silent`` AVs (dead, paused), the arcs among
    the others whose message of ``step`` the delivery rule ``state.delivered`` does not deliver, and the AVs
    that restart at this step (they rejoin with no estimate of their own)."""
    blocked = frozenset(
        a for a in arcs if a[0] not in silent and a[1] not in silent and not state.delivered(a, step, seed, deadline_ms)
    )
    return frozenset(silent), blocked, frozenset(restarted)


def _rejoins(before: Topology, after: Topology) -> bool:
    """Someone comes back at ``after`` with a stale estimate: silent before and not now, not restarted (a
    restarted AV starts from its neighbours' estimates: the dynamics of that step carry it)."""
    return bool(before[0] - after[0] - after[2])


class DisagreementForecast:
    """σ of each component of A(e_j − e_i) at every step, from the time-varying error covariance (module
    docstring): P_k = Φ_k P_{k−1} Φ_kᵀ + Σ_k from P_0, per HDV, over the alive AVs of each step.

    Parameters
    ----------
    dynamics : object
        ``of(silent, blocked)`` → per HDV (alive AV indices, Φ, Σ) (``design.liar_yardstick.ErrorDynamics``).
    A : numpy.ndarray
        (N, m, m) per-HDV transition.
    n : int
        Number of AVs.
    initial : sequence of numpy.ndarray
        Per HDV the (n·m)² second moment of the step-0 errors (``design.liar_yardstick.initial_error_covariance``).
    rejoin : int
        Steps judged by nobody after the forecast starts mid-run (``design.liar_yardstick.rejoin_steps``).
    start : int
        The step the forecast starts at; after step 0 (a process that joins a running run) it judges
        nothing for ``rejoin`` steps, its recursion started from ``initial``.
    truth, Q : sequence of numpy.ndarray
        Per HDV the second moment of the true state x_0 and the process noise: with them a resumed AV's
        stale error is carried (:meth:`_resume`); either way nothing is judged for ``rejoin`` steps after it.

    One forecast serves every AV of a run (it depends on the step and the faults only): ``simulate`` shares
    one, each agent process keeps its own.
    """

    def __init__(self, dynamics, A: np.ndarray, n: int, initial, rejoin: int, start: int = 0, truth=None, Q=None):
        self.dynamics, self.A, self.n, self.rejoin = dynamics, A, n, int(rejoin)
        self.m = A.shape[1]
        self.P = [np.array(p, dtype=float) for p in initial]
        self.k = int(start)
        self.topology: Topology = NOMINAL
        self.converged = False
        self.wait_until = self.k + self.rejoin if self.k > 0 else -1
        self._sd: np.ndarray | None = None
        self._sd_silent: frozenset = frozenset()
        self._judged: Topology | None = None
        # the truth's second moment X_k = A X_{k-1} Aᵀ + Q (when given), and per silent AV the step it went
        # silent at with X of the step before (its last estimate's)
        self.X = None if truth is None or Q is None else np.array(truth, dtype=float)
        self.Q = None if Q is None else np.asarray(Q, dtype=float)
        self._silent_since: dict[str, tuple[int, np.ndarray | None]] = {}
        self._resumed: set[tuple[str, int]] = set()

    def advance(self, k: int, topology_of) -> None:
        """Carry P to step ``k`` (``topology_of(step)`` → the :data:`Topology` of that step)."""
        while self.k < k:
            self.k += 1
            self._step(topology_of(self.k))

    def sd(self, k: int, topology_of) -> np.ndarray | None:
        """(n, n, N·m): σ of A(e_j − e_i) for judging step ``k`` (the errors of step k−1); None while waiting
        out a rejoin."""
        self.advance(k - 1, topology_of)
        nxt = topology_of(k)
        self._judged = nxt
        if _rejoins(self.topology, nxt):  # a stale estimate arrives at step k: carried in P_{k-1} and waited out
            if self.X is not None:
                self._resume(nxt, k)
            return None
        if self.k < self.wait_until:
            return None
        if self._sd is None or self._sd_silent != nxt[0]:  # the AVs that send at step k
            ids = getattr(self.dynamics, "av_ids", ())
            quiet = {ids.index(a) for a in nxt[0] if a in ids}
            alive = np.array([i for i in range(self.n) if i not in quiet], dtype=int)
            sel = self._sel(alive)
            self._sd = disagreement_sd(self.A, [P[np.ix_(sel, sel)] for P in self.P], self.n, alive)
            self._sd_silent = nxt[0]
        return self._sd

    def survives(self, j: int) -> bool:
        """Whether the design survives losing AV j on the network of the step last judged (every HDV
        block's error dynamics stable without it; ``ErrorDynamics.survives``)."""
        ids = getattr(self.dynamics, "av_ids", ())
        topo = self._judged if self._judged is not None else self.topology
        return bool(self.dynamics.survives(topo[0] | {ids[j]}, topo[1]))

    def _sel(self, alive: np.ndarray) -> np.ndarray:
        m = self.m
        return (alive[:, None] * m + np.arange(m)).ravel()

    def _resume(self, topology: Topology, k: int) -> None:
        """AVs silent before step ``k`` and back at it with their stale estimate x̂_{r,k0-1} (silent from step
        k0): its error at step k−1 is its error of step k0−1 plus the HDVs' displacement D = x_{k-1} −
        x_{k0-1} = (A^d − I) x_{k0-1} + Σ_s A^s w, d = k − k0, whose second moment (A^d − I) X (A^d − I)ᵀ +
        Σ_s A^s Q A^sᵀ is added to its block of P_{k-1}; its cross terms with the others (stale) are zeroed."""
        ids = getattr(self.dynamics, "av_ids", ())
        m = self.m
        for r in self.topology[0] - topology[0] - topology[2]:
            if (r, k) in self._resumed or r not in ids:
                continue
            self._resumed.add((r, k))
            k0, X0 = self._silent_since.pop(r, (k, None))
            d = k - k0
            i = ids.index(r)
            sl = slice(i * m, (i + 1) * m)
            for h, P in enumerate(self.P):
                A = self.A[h]
                Ad, noise = np.eye(m), np.zeros((m, m))
                for _ in range(d):
                    noise = A @ noise @ A.T + self.Q[h]
                    Ad = A @ Ad
                G = Ad - np.eye(m)
                drift = G @ X0[h] @ G.T if X0 is not None else np.zeros((m, m))
                stale = P[sl, sl] + drift + noise
                P[sl, :] = 0.0
                P[:, sl] = 0.0
                P[sl, sl] = stale
            self.converged, self._sd = False, None

    def _step(self, topology: Topology) -> None:
        if self.X is not None:
            if _rejoins(self.topology, topology):
                self._resume(topology, self.k)
            for r in topology[0] - self.topology[0]:
                self._silent_since[r] = (self.k, self.X.copy())  # X_{k-1}: its last estimate's step
            self.X = np.einsum("hab,hbc,hdc->had", self.A, self.X, self.A) + self.Q
        if topology != self.topology:
            if _rejoins(self.topology, topology):  # a stale error is waited out (module docstring)
                self.wait_until = self.k + self.rejoin
            self.topology, self.converged, self._sd = topology, False, None
        if self.converged:
            return
        dyn = self.dynamics.of(*topology)
        change = 0.0
        for h, (alive, Phi, S) in enumerate(dyn):
            sel = self._sel(alive)
            Pa = self.P[h][np.ix_(sel, sel)]
            Pn = Phi @ Pa @ Phi.T + S
            Pn = 0.5 * (Pn + Pn.T)
            scale = float(np.max(np.abs(Pn))) if Pn.size else 0.0
            if scale > 0:
                change = max(change, float(np.max(np.abs(Pn - Pa))) / scale)
            self.P[h][np.ix_(sel, sel)] = Pn
        self._sd = None
        self.converged = change < CONVERGED_TOL


def forecast_of(params, start: int = 0) -> DisagreementForecast | None:
    """The forecast of ``params`` (``ObserverParams`` with the detector's fields, else None) from ``start``."""
    if params.error_dynamics is None or params.initial_cov is None:
        return None
    return DisagreementForecast(
        params.error_dynamics,
        params.A,
        params.n,
        params.initial_cov,
        params.rejoin_steps,
        start,
        truth=params.truth_moment,
        Q=params.process_noise,
    )
